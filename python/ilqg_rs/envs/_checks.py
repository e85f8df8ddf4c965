"""The array checks of the environments' arguments."""

from __future__ import annotations

import numpy as np


def _finite_array(name: str, value, shape: tuple) -> np.ndarray:
    """A float64 C-order copy of ``value`` of the given shape, or a ``ValueError`` naming ``name``.

    ``shape`` holds sizes, ``None`` for any size, and may start with ``...`` for any number
    of leading dimensions.
    """
    leading = shape[:1] == (Ellipsis,)
    fixed = shape[1:] if leading else shape
    expected = "(" + ", ".join(["..."] * leading + ["any" if s is None else str(s) for s in fixed])
    expected += ",)" if len(shape) == 1 else ")"
    try:
        arr = np.array(value, dtype=np.float64, order="C")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a float array of shape {expected}") from exc
    ndim_ok = arr.ndim >= len(fixed) if leading else arr.ndim == len(fixed)
    tail = arr.shape[arr.ndim - len(fixed) :] if ndim_ok else ()
    if not ndim_ok or any(s is not None and s != d for s, d in zip(fixed, tail, strict=True)):
        raise ValueError(f"{name}: expected shape {expected}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return arr
