"""NumPy values to and from JSON, for every file the package writes.

Two ways, for two kinds of file:

* exact round trips (saved learners, run logs): :func:`to_json` tags each array with its shape
  (``{"__array__": [...], "shape": [...]}``) and :func:`from_json` turns the tags back into
  float64 arrays, so an empty or multi-dimensional array comes back as it was;
* plain rows (histories, study files): :func:`plain` makes arrays and tuples lists, NumPy
  scalars Python numbers and non-finite floats None, for readers that know nothing of NumPy.

:func:`json_default` is the ``default`` hook of ``json.dump`` for NumPy values left in a
document.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["from_json", "json_default", "plain", "to_json"]

_ARRAY = "__array__"


def to_json(value: Any) -> Any:
    """``value`` with every array replaced by ``{"__array__": list, "shape": list}``
    (recursively through dicts, lists and tuples; tuples become lists)."""
    if isinstance(value, np.ndarray):
        return {_ARRAY: value.tolist(), "shape": list(value.shape)}
    if isinstance(value, dict):
        return {key: to_json(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(item) for item in value]
    return value


def from_json(value: Any) -> Any:
    """The inverse of :func:`to_json`: tagged arrays become float64 arrays of their shape.

    Raises:
        ValueError: a tagged array that is not one (other keys, a shape that is not a list of
            sizes, values that are not numbers or do not fill the shape).
    """
    if isinstance(value, dict):
        if _ARRAY in value:
            return _array(value)
        return {key: from_json(item) for key, item in value.items()}
    if isinstance(value, list):
        return [from_json(item) for item in value]
    return value


def _array(tagged: dict[str, Any]) -> np.ndarray:
    if set(tagged) != {_ARRAY, "shape"}:
        raise ValueError(f"a tagged array has the keys {_ARRAY!r} and 'shape', got {sorted(tagged)}")
    shape = tagged["shape"]
    if not (isinstance(shape, list) and all(type(size) is int and size >= 0 for size in shape)):
        raise ValueError(f"a tagged array's shape is a list of sizes, got {shape!r}")
    try:
        array = np.asarray(tagged[_ARRAY], dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"a tagged array holds numbers: {error}") from None
    if array.size != math.prod(shape):
        raise ValueError(f"a tagged array of shape {shape} holds {array.size} numbers")
    return array.reshape(shape)


def json_default(value: Any) -> Any:
    """``json.dump``'s ``default`` for NumPy values: arrays become lists, scalars numbers.

    Raises:
        TypeError: ``value`` is neither an array nor a NumPy scalar.
    """
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def plain(value: Any) -> Any:
    """JSON-compatible plain Python values: arrays and tuples become lists, NumPy scalars
    Python numbers, dict keys strings, non-finite floats None (recursively)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [plain(item) for item in value]
    if isinstance(value, dict):
        return {str(key): plain(item) for key, item in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
