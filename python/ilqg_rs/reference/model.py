"""The reference's types: the linear-Gaussian controller, the local model and an update's result."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from ._checks import _array, _check_psd, _check_symmetric


@dataclasses.dataclass(frozen=True, eq=False)
class RefLinearGaussian:
    """Time-varying linear-Gaussian controller ``u_t ~ N(K_t x_t + k_t, cov_t)``.

    Shapes: ``K (T, m, n)``, ``k (T, m)``, ``cov (T, m, m)`` symmetric positive definite.
    """

    K: np.ndarray
    k: np.ndarray
    cov: np.ndarray

    def __post_init__(self):
        K = _array("K", self.K, (None, None, None), "(T, m, n)")
        T, m, n = K.shape
        if T < 1 or m < 1 or n < 1:
            raise ValueError(f"K: expected shape (T, m, n) with T, m, n >= 1, got {K.shape}")
        k = _array("k", self.k, (T, m), f"(T, m) = ({T}, {m})")
        cov = _array("cov", self.cov, (T, m, m), f"(T, m, m) = ({T}, {m}, {m})")
        _check_symmetric("cov", cov)
        try:
            np.linalg.cholesky(cov)
        except np.linalg.LinAlgError as exc:
            raise ValueError("cov: not positive definite") from exc
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "k", k)
        object.__setattr__(self, "cov", cov)

    @classmethod
    def _trusted(cls, K, k, cov) -> RefLinearGaussian:
        """Build without validation (internal: arrays produced by this module)."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "K", K)
        object.__setattr__(obj, "k", k)
        object.__setattr__(obj, "cov", cov)
        return obj

    @property
    def T(self) -> int:
        return self.K.shape[0]

    @property
    def m(self) -> int:
        return self.K.shape[1]

    @property
    def n(self) -> int:
        return self.K.shape[2]

    def act(self, t: int, x, noise=None) -> np.ndarray:
        """Action at step ``t``: ``u = K_t x + k_t + chol(cov_t) @ noise``.

        ``x`` is (n,) or (B, n); ``noise`` standard normal of shape (m,) or (B, m), or None
        for the mean action. Returns (m,) or (B, m).
        """
        if not 0 <= t < self.T:
            raise ValueError(f"t: expected 0 <= t < {self.T}, got {t}")
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1:] != (self.n,) or x.ndim > 2:
            raise ValueError(f"x: expected shape (n,) or (B, n) with n = {self.n}, got {x.shape}")
        u = x @ self.K[t].T + self.k[t]
        if noise is not None:
            noise = np.asarray(noise, dtype=np.float64)
            if noise.shape != u.shape:
                raise ValueError(f"noise: expected shape {u.shape}, got {noise.shape}")
            u = u + noise @ np.linalg.cholesky(self.cov[t]).T
        return u


@dataclasses.dataclass(frozen=True, eq=False)
class RefLocalModel:
    """Fitted local model, absolute coordinates.

    Shapes (d = n + m): ``F (T, n, d)``, ``f (T, n)``, ``dyn_cov (T, n, n)``,
    ``cost_zz (T, d, d)``, ``cost_z (T, d)``, ``final_xx (n, n)``, ``final_x (n,)``,
    ``x0_mean (n,)``, ``x0_cov (n, n)``. Optional fit diagnostics ``cost_r2 (T,)`` and
    ``cost_rmse (T,)`` (in the order the cost steps were fitted), ``None`` when not fitted.
    """

    F: np.ndarray
    f: np.ndarray
    dyn_cov: np.ndarray
    cost_zz: np.ndarray
    cost_z: np.ndarray
    final_xx: np.ndarray
    final_x: np.ndarray
    x0_mean: np.ndarray
    x0_cov: np.ndarray
    cost_r2: np.ndarray | None = None
    cost_rmse: np.ndarray | None = None

    def __post_init__(self):
        F = _array("F", self.F, (None, None, None), "(T, n, n+m)")
        T, n, d = F.shape
        m = d - n
        if T < 1 or n < 1 or m < 1:
            raise ValueError(f"F: expected shape (T, n, n+m) with T, n, m >= 1, got {F.shape}")
        vals = {
            "F": F,
            "f": _array("f", self.f, (T, n), f"(T, n) = ({T}, {n})"),
            "dyn_cov": _array("dyn_cov", self.dyn_cov, (T, n, n), f"(T, n, n) = ({T}, {n}, {n})"),
            "cost_zz": _array("cost_zz", self.cost_zz, (T, d, d), f"(T, n+m, n+m) = ({T}, {d}, {d})"),
            "cost_z": _array("cost_z", self.cost_z, (T, d), f"(T, n+m) = ({T}, {d})"),
            "final_xx": _array("final_xx", self.final_xx, (n, n), f"(n, n) = ({n}, {n})"),
            "final_x": _array("final_x", self.final_x, (n,), f"(n,) = ({n},)"),
            "x0_mean": _array("x0_mean", self.x0_mean, (n,), f"(n,) = ({n},)"),
            "x0_cov": _array("x0_cov", self.x0_cov, (n, n), f"(n, n) = ({n}, {n})"),
        }
        for name in ("dyn_cov", "cost_zz", "final_xx", "x0_cov"):
            _check_symmetric(name, vals[name])
        _check_psd("dyn_cov", vals["dyn_cov"])
        _check_psd("x0_cov", vals["x0_cov"])
        for name in ("cost_r2", "cost_rmse"):
            v = getattr(self, name)
            if v is not None:
                vals[name] = _array(name, v, (T,), f"(T,) = ({T},)")
        for name, v in vals.items():
            object.__setattr__(self, name, v)

    @classmethod
    def _trusted(cls, **kw) -> RefLocalModel:
        """Build without validation (internal: arrays produced by :func:`fit`)."""
        obj = object.__new__(cls)
        for field in dataclasses.fields(cls):
            object.__setattr__(obj, field.name, kw.get(field.name))
        return obj

    @property
    def T(self) -> int:
        return self.F.shape[0]

    @property
    def n(self) -> int:
        return self.F.shape[1]

    @property
    def m(self) -> int:
        return self.F.shape[2] - self.F.shape[1]


class RefUpdate(NamedTuple):
    """Result of :func:`update`: the fitted model, the new controller, its eta and KL."""

    model: RefLocalModel
    controller: RefLinearGaussian
    eta: float
    kl: float
