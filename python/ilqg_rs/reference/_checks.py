"""Input checks and small linear-algebra helpers of the NumPy reference."""

from __future__ import annotations

import numpy as np

_SYM_TOL = 1e-8  # relative tolerance of the symmetry checks on inputs


def _array(name: str, value, shape: tuple, expected: str) -> np.ndarray:
    """Float64 C-order copy-free view of ``value``; ``shape`` entries of ``None`` are free."""
    try:
        a = np.ascontiguousarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a float array of shape {expected}") from exc
    if a.ndim != len(shape) or any(s is not None and s != a.shape[i] for i, s in enumerate(shape)):
        raise ValueError(f"{name}: expected shape {expected}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return a


def _check_symmetric(name: str, a: np.ndarray) -> None:
    """``a`` (..., k, k) must be symmetric to a relative tolerance."""
    if a.size == 0:
        return
    scale = max(1.0, float(np.max(np.abs(a))))
    if np.max(np.abs(a - np.swapaxes(a, -1, -2))) > _SYM_TOL * scale:
        raise ValueError(f"{name}: not symmetric")


def _check_psd(name: str, a: np.ndarray) -> None:
    """``a`` (..., k, k) symmetric must be positive semi-definite (to rounding)."""
    if a.size == 0:
        return
    ev = np.linalg.eigvalsh(a)
    scale = max(1.0, float(np.max(np.abs(ev))))
    if np.min(ev) < -1e-9 * scale:
        raise ValueError(f"{name}: not positive semi-definite")


def _sym(a: np.ndarray) -> np.ndarray:
    """Symmetric part of ``a`` (..., k, k)."""
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def _chol_inverse(a: np.ndarray, name: str):
    """Cholesky of SPD ``a`` (..., k, k) -> (inverse (..., k, k), logdet (...)).

    Both come from the one factorisation ``a = L L'``: ``a^-1 = L^-T L^-1``.
    Raises :class:`ValueError` naming ``name`` when ``a`` is not PD.
    """
    try:
        L = np.linalg.cholesky(a)
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"{name}: not positive definite") from exc
    Linv = np.linalg.inv(L)
    inv = _sym(np.swapaxes(Linv, -1, -2) @ Linv)
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    return inv, logdet
