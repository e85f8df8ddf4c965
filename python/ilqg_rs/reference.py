"""Plain NumPy reference implementation of the ``ilqg_rs`` core.

What it is for
--------------
This module is an independent, readable NumPy twin of the Rust core of ``ilqg_rs``
(``src/regression.rs``, ``src/lqr.rs``, ``src/kl.rs``, ``src/eta.rs``). It follows the
conventions of the core specification exactly, so that on the same inputs the two
implementations agree to about 1e-9. It is used

* by the tests, which check this module against textbook computations (a Riccati recursion,
  exact regressions, Monte Carlo KL estimates) and then check the Rust core against it, and
* by the benchmarks, as the "same math in NumPy" baseline the Rust core is timed against.

It depends on NumPy only (``numpy.linalg``: ``cholesky``, ``eigh``, ``svd``, ``solve``). The
work is vectorised over the N samples and, where the recursion allows it, over the time steps
too; only the genuinely sequential recursions (the backward pass, the forward propagation of
the state marginals) loop over t.

Notation
--------
State ``x`` (n), action ``u`` (m), ``z = [x; u]`` (d = n + m), horizon ``T``, samples ``N``.
A trajectory is ``x_0, u_0, x_1, ..., u_{T-1}, x_T``; ``costs[:, t]`` is the cost measured at
``x_t`` (t = 0..T; column 0 is the fixed start and carries no information).

* Controller (:class:`RefLinearGaussian`): ``u_t ~ N(K_t x_t + k_t, S_t)`` with
  ``K (T, m, n)``, ``k (T, m)``, ``cov = S (T, m, m)`` symmetric positive definite.
* Local model (:class:`RefLocalModel`), in absolute coordinates:
  dynamics ``x_{t+1} = F_t z_t + f_t + w``, ``w ~ N(0, dyn_cov_t)``;
  stage cost ``1/2 z' cost_zz[t] z + cost_z[t]' z`` for t = 0..T-1;
  final cost ``1/2 x_T' final_xx x_T + final_x' x_T``; start ``x_0 ~ N(x0_mean, x0_cov)``.

Functions
---------
* :func:`fit` -- per-step linear dynamics and quadratic cost regression from samples.
* :func:`backward` -- LQR backward pass on the surrogate cost ``l / eta - log p_old(u | x)``.
* :func:`kl_divergence` -- ``KL(p_new(tau) || p_old(tau))`` under the fitted dynamics.
* :func:`solve_eta` -- the eta search that puts that KL at ``epsilon``.
* :func:`update` -- one "paper" update: :func:`fit` then :func:`solve_eta`.

Errors: bad input raises :class:`ValueError` naming the argument and the expected shape; a
non positive definite ``Q_uu`` in the backward pass raises :class:`NotPositiveDefinite` (a
``ValueError`` subclass). Nothing returns NaN silently.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

__all__ = [
    "ETA_MAX",
    "ETA_MIN",
    "NotPositiveDefinite",
    "RefLinearGaussian",
    "RefLocalModel",
    "RefUpdate",
    "backward",
    "fit",
    "kl_divergence",
    "quad_fit",
    "solve_eta",
    "update",
]

ETA_MIN = 1e-8
ETA_MAX = 1e16

_EIG_REL_TOL = 1e-10  # kept directions of the whitening: lam_i > _EIG_REL_TOL * max(lam)
_SYM_TOL = 1e-8  # relative tolerance of the symmetry checks on inputs


class NotPositiveDefinite(ValueError):
    """``Q_uu`` (or a covariance that must be PD) is not positive definite.

    ``step`` is the time step at which the backward pass failed (``None`` when unknown).
    """

    def __init__(self, message: str, step: int | None = None):
        super().__init__(message)
        self.step = step


# ----------------------------------------------------------------------------------------
# validation helpers
# ----------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------
# types
# ----------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------
# regression
# ----------------------------------------------------------------------------------------


def _quad_features(W: np.ndarray) -> np.ndarray:
    """Quadratic features of whitened points ``W (B, N, r)`` -> ``Phi (B, N, r + r(r+1)/2)``.

    First the r linear columns ``w_i``, then for ``i <= j`` in row-major order
    ``0.5 w_i^2`` (i == j) or ``w_i w_j`` (i < j).
    """
    r = W.shape[-1]
    iu, ju = np.triu_indices(r)
    scale = np.where(iu == ju, 0.5, 1.0)
    return np.concatenate([W, W[..., iu] * W[..., ju] * scale], axis=-1)


def quad_fit(X, c, lam: float | str):
    """Quadratic regression ``c ~ const + g'(x - xbar) + 1/2 (x - xbar)' H (x - xbar)``.

    Batched: ``X (B, N, dim)``, ``c (B, N)``; ``lam`` a ridge (>= 0) on the coefficients of
    the whitened features, or ``"gcv"`` to choose it per batch by generalised
    cross-validation on the grid ``s_max^2 * 10^(-12 + 0.25 k)``, k = 0..48.

    Returns ``H (B, dim, dim)`` (symmetric, *not* PSD-projected), ``g (B, dim)``,
    ``xbar (B, dim)``, ``r2 (B,)``, ``rmse (B,)``.
    """
    return _quad_fit(X, c, lam)[:5]


def _quad_fit(X, c, lam, min_samples_check=False):
    """:func:`quad_fit` plus the kept-direction counts ``r (B,)``; with
    ``min_samples_check`` raise ValueError when N < p + 1 for some batch."""
    X = np.asarray(X, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    Bt, N, dim = X.shape
    xbar = X.mean(axis=1)
    Xc = X - xbar[:, None, :]
    Sigma = _sym(np.swapaxes(Xc, 1, 2) @ Xc / N)
    evals, evecs = np.linalg.eigh(Sigma)  # ascending
    lmax = evals[:, -1]
    keep = (evals > _EIG_REL_TOL * lmax[:, None]) & (lmax[:, None] > 0)
    rs = keep.sum(axis=1)  # kept directions form a suffix (ascending eigenvalues)
    if min_samples_check:
        p_max = int(np.max(rs + rs * (rs + 1) // 2))
        if N < p_max + 1:
            raise ValueError(
                f"states: the 'state' cost fit needs N >= {p_max + 1} samples "
                f"for {int(np.max(rs))} state directions, got N = {N}"
            )

    cbar = c.mean(axis=1)
    cc = c - cbar[:, None]
    H = np.zeros((Bt, dim, dim))
    g = np.zeros((Bt, dim))
    resid = cc.copy()

    for r in np.unique(rs):
        r = int(r)
        if r == 0:
            continue
        idx = np.nonzero(rs == r)[0]
        Vk = evecs[idx][:, :, dim - r :]  # (b, dim, r)
        isq = 1.0 / np.sqrt(evals[idx][:, dim - r :])  # (b, r)
        W = (Xc[idx] @ Vk) * isq[:, None, :]  # Xc A', A = diag(isq) Vk'
        Phi = _quad_features(W)
        Phi_c = Phi - Phi.mean(axis=1, keepdims=True)
        ccb = cc[idx]
        U, s, Vt = np.linalg.svd(Phi_c, full_matrices=False)
        Uc = np.einsum("bnk,bn->bk", U, ccb)
        s2 = s * s
        if isinstance(lam, str):
            if lam != "gcv":
                raise ValueError(f"lam: expected a float or 'gcv', got {lam!r}")
            perp = ccb - np.einsum("bnk,bk->bn", U, Uc)
            ss_perp = np.einsum("bn,bn->b", perp, perp)
            grid = s2[:, :1] * 10.0 ** (-12.0 + 0.25 * np.arange(49))  # (b, 49)
            f = s2[:, None, :] / (s2[:, None, :] + grid[:, :, None])  # (b, 49, k)
            df = f.sum(axis=2)
            ss = ss_perp[:, None] + np.sum(((1.0 - f) * Uc[:, None, :]) ** 2, axis=2)
            den = N - 1.0 - df
            with np.errstate(divide="ignore", invalid="ignore"):
                gcv = np.where(den > 0, N * ss / np.where(den > 0, den, 1.0) ** 2, np.inf)
            if not np.all(np.isfinite(gcv.min(axis=1))):
                raise ValueError("quad_fit: no admissible ridge on the GCV grid")
            lam_b = grid[np.arange(len(idx)), np.argmin(gcv, axis=1)]
        else:
            lam_b = np.full(len(idx), float(lam))
        with np.errstate(divide="ignore", invalid="ignore"):
            filt = np.where(s2 + lam_b[:, None] > 0, s / (s2 + lam_b[:, None]), 0.0)
        beta = np.einsum("bkp,bk->bp", Vt, filt * Uc)
        resid[idx] = ccb - np.einsum("bnp,bp->bn", Phi_c, beta)
        g_w = beta[:, :r]
        iu, ju = np.triu_indices(r)
        H_w = np.zeros((len(idx), r, r))
        H_w[:, iu, ju] = beta[:, r:]
        H_w[:, ju, iu] = beta[:, r:]
        A = isq[:, :, None] * np.swapaxes(Vk, 1, 2)  # (b, r, dim)
        g[idx] = np.einsum("brd,br->bd", A, g_w)
        H[idx] = _sym(np.swapaxes(A, 1, 2) @ H_w @ A)

    ss_res = np.einsum("bn,bn->b", resid, resid)
    ss_tot = np.einsum("bn,bn->b", cc, cc)
    rmse = np.sqrt(ss_res / N)
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.where(ss_res == 0, 1.0, 0.0))
    return H, g, xbar, r2, rmse, rs


def _psd_project(H: np.ndarray) -> np.ndarray:
    """Projection of symmetric ``H (..., k, k)`` on the PSD cone: ``V max(L, 0) V'``."""
    ev, V = np.linalg.eigh(H)
    return _sym((V * np.maximum(ev, 0.0)[..., None, :]) @ np.swapaxes(V, -1, -2))


_GRAM_SINGULAR_TOL = 1e-12  # absolute: singular values of a singular Gram matrix below it are 0


def _solve_gram(G: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``G^-1 rhs`` for symmetric PSD ``G (T, d, d)``, ``rhs (T, d, k)``.

    Regular case (Cholesky succeeds): the exact solve. A singular ``G`` (possible only with
    ``ridge = 0``, e.g. the x_0 columns of a fixed start) gets the minimum-norm solution,
    singular values ``<= 1e-12`` treated as zero: unexcited directions get coefficient 0.
    """
    try:
        np.linalg.cholesky(G)
        return np.linalg.solve(G, rhs)
    except np.linalg.LinAlgError:
        pass
    out = np.empty(rhs.shape)
    for t in range(G.shape[0]):
        try:
            np.linalg.cholesky(G[t])
            out[t] = np.linalg.solve(G[t], rhs[t])
        except np.linalg.LinAlgError:
            U, sv, Vt = np.linalg.svd(G[t])
            inv = np.where(sv > _GRAM_SINGULAR_TOL, 1.0 / np.where(sv > 0, sv, 1.0), 0.0)
            out[t] = Vt.T @ (inv[:, None] * (U.T @ rhs[t]))
    return out


def fit(states, actions, costs, cost_model: str = "state", ridge: float = 1e-6, psd: bool = True) -> RefLocalModel:
    """Fit the local model from N sampled trajectories.

    Parameters: ``states (N, T+1, n)``, ``actions (N, T, m)``, ``costs (N, T+1)``
    (``costs[:, t]`` measured at ``x_t``); ``cost_model`` ``"state"`` (quadratic in ``x_t``
    fitted to ``costs[:, t]``, t = 1..T; stage 0 cost zero) or ``"state_action"``
    (quadratic in ``z_t`` fitted to ``costs[:, t+1]``, t = 0..T-1, ridge by GCV; final cost
    zero); ``ridge`` the diagonal ridge of the dynamics Gram matrix (and of the ``"state"``
    cost fit); ``psd`` to project each fitted Hessian on the PSD cone.

    Dynamics, per t: least squares of ``x_{t+1}`` on ``[x_t; u_t; 1]`` in centred
    coordinates, ``B = (G + ridge diag(G))^-1 Zc'Yc`` with ``G = Zc'Zc`` over the columns with
    variance (the others get 0), ``F_t = B'``, ``f_t = ybar - F_t zbar``,
    ``dyn_cov_t = R'R / N`` with ``R = Yc - Zc B``; a singular Gram matrix (``ridge = 0``
    and an unexcited direction, such as a fixed start) gets the minimum-norm solution.

    Returns a :class:`RefLocalModel` (shapes in its docstring) with ``cost_r2 (T,)`` and
    ``cost_rmse (T,)``.
    """
    states = _array("states", states, (None, None, None), "(N, T+1, n)")
    N, T1, n = states.shape
    T = T1 - 1
    if N < 2 or T < 1 or n < 1:
        raise ValueError(f"states: expected shape (N, T+1, n) with N >= 2, T >= 1, n >= 1, got {states.shape}")
    actions = _array("actions", actions, (N, T, None), f"(N, T, m) = ({N}, {T}, m)")
    m = actions.shape[2]
    if m < 1:
        raise ValueError(f"actions: expected shape (N, T, m) with m >= 1, got {actions.shape}")
    costs = _array("costs", costs, (N, T1), f"(N, T+1) = ({N}, {T1})")
    if cost_model not in ("state", "state_action"):
        raise ValueError(f"cost_model: expected 'state' or 'state_action', got {cost_model!r}")
    ridge = float(ridge)
    if not np.isfinite(ridge) or ridge < 0:
        raise ValueError(f"ridge: expected a finite number >= 0, got {ridge}")
    d = n + m

    # --- dynamics, all t at once: Z (T, N, d), Y (T, N, n)
    Z = np.concatenate([states[:, :-1, :], actions], axis=2).transpose(1, 0, 2)
    Y = states[:, 1:, :].transpose(1, 0, 2)
    zbar = Z.mean(axis=1)
    ybar = Y.mean(axis=1)
    Zc = Z - zbar[:, None, :]
    Yc = Y - ybar[:, None, :]
    ZcT = np.swapaxes(Zc, 1, 2)
    G = ZcT @ Zc
    # Columns without variance (e.g. a fixed start) are dropped; the ridge is relative,
    # ridge * diag(G), i.e. a ridge on standardised columns.
    diag = np.diagonal(G, axis1=1, axis2=2)
    kept = diag > 1e-12 * diag.max(axis=1, keepdims=True)  # (T, d)
    mask = kept[:, :, None] & kept[:, None, :]
    G = np.where(mask, G, 0.0) + np.eye(d) * np.where(kept, ridge * diag, 1.0)[:, None, :]
    Bm = _solve_gram(G, np.where(kept[:, :, None], ZcT @ Yc, 0.0))  # (T, d, n)
    F = np.ascontiguousarray(np.swapaxes(Bm, 1, 2))
    f = ybar - np.einsum("tij,tj->ti", F, zbar)
    R = Yc - Zc @ Bm
    dyn_cov = _sym(np.swapaxes(R, 1, 2) @ R / N)

    # --- cost
    cost_zz = np.zeros((T, d, d))
    cost_z = np.zeros((T, d))
    final_xx = np.zeros((n, n))
    final_x = np.zeros(n)
    c_fit = costs[:, 1:].T  # (T, N): costs at x_1..x_T
    if cost_model == "state":
        # x_t for t = 1..T is Y; needs N >= p + 1 (p from the kept directions, r = n
        # in the regular case: 36 samples for n = 7)
        H, g, xbar, r2, rmse, _ = _quad_fit(Y, c_fit, ridge, min_samples_check=True)
        if psd:
            H = _psd_project(H)
        lin = g - np.einsum("tij,tj->ti", H, xbar)
        cost_zz[1:, :n, :n] = H[:-1]
        cost_z[1:, :n] = lin[:-1]
        final_xx = H[-1].copy()
        final_x = lin[-1].copy()
    else:
        H, g, zb, r2, rmse, _ = _quad_fit(Z, c_fit, "gcv")
        if psd:
            H = _psd_project(H)
        cost_zz = np.ascontiguousarray(H)
        cost_z = g - np.einsum("tij,tj->ti", H, zb)

    x0 = states[:, 0, :]
    x0_mean = x0.mean(axis=0)
    x0c = x0 - x0_mean
    x0_cov = _sym(x0c.T @ x0c / N)
    return RefLocalModel._trusted(
        F=F,
        f=f,
        dyn_cov=dyn_cov,
        cost_zz=cost_zz,
        cost_z=cost_z,
        final_xx=final_xx,
        final_x=final_x,
        x0_mean=x0_mean,
        x0_cov=x0_cov,
        cost_r2=r2,
        cost_rmse=rmse,
    )


# ----------------------------------------------------------------------------------------
# backward pass, KL, eta search
# ----------------------------------------------------------------------------------------


class _Problem:
    """Everything of (model, prev) that does not depend on eta, computed once.

    ``P (T, m, m)`` = prev.cov^-1, ``MPM (T, d, d)`` = M'PM and ``MPk (T, d)`` = M'P k_old
    with ``M = [-K_old, I]``, ``logdet_old (T,)``; and the model arrays.
    """

    def __init__(self, model: RefLocalModel, prev: RefLinearGaussian):
        if not isinstance(model, RefLocalModel):
            raise ValueError("model: expected a RefLocalModel")
        if not isinstance(prev, RefLinearGaussian):
            raise ValueError("prev: expected a RefLinearGaussian")
        T, n, m = model.T, model.n, model.m
        if prev.K.shape != (T, m, n):
            raise ValueError(
                f"prev.K: expected shape (T, m, n) = ({T}, {m}, {n}) to match the model, got {prev.K.shape}"
            )
        self.model = model
        self.prev = prev
        self.T, self.n, self.m = T, n, m
        P, self.logdet_old = _chol_inverse(prev.cov, "prev.cov")
        PK = P @ prev.K  # (T, m, n)
        Pk = np.einsum("tij,tj->ti", P, prev.k)
        d = n + m
        MPM = np.empty((T, d, d))
        MPM[:, :n, :n] = np.swapaxes(prev.K, 1, 2) @ PK
        MPM[:, :n, n:] = -np.swapaxes(PK, 1, 2)
        MPM[:, n:, :n] = -PK
        MPM[:, n:, n:] = P
        MPk = np.concatenate([-np.einsum("tji,tj->ti", prev.K, Pk), Pk], axis=1)
        self.P, self.MPM, self.MPk = P, MPM, MPk
        F = model.F
        self.FT = np.ascontiguousarray(np.swapaxes(F, 1, 2))
        self.Fx = F[:, :, :n]
        self.Fu = F[:, :, n:]

    def backward(self, eta: float) -> RefLinearGaussian:
        """LQR backward pass on ``l / eta - log p_old`` (see :func:`backward`)."""
        model, n, m, T = self.model, self.n, self.m, self.T
        inv_eta = 1.0 / eta
        Czz = model.cost_zz * inv_eta + self.MPM
        cz = model.cost_z * inv_eta - self.MPk
        F, FT, f = model.F, self.FT, model.f
        V = model.final_xx * inv_eta
        v = model.final_x * inv_eta
        K = np.empty((T, m, n))
        k = np.empty((T, m))
        cov = np.empty((T, m, m))
        for t in range(T - 1, -1, -1):
            Qzz = Czz[t] + FT[t] @ (V @ F[t])
            qz = cz[t] + FT[t] @ (V @ f[t] + v)
            Quu = Qzz[n:, n:]
            try:
                L = np.linalg.cholesky(0.5 * (Quu + Quu.T))
            except np.linalg.LinAlgError:
                raise NotPositiveDefinite(
                    f"Q_uu is not positive definite at step {t} (eta = {eta:g})", step=t
                ) from None
            # everything from the one factor Q_uu = L L': with Y = L^-1 [Q_ux, q_u],
            # [K, k] = -L^-T Y, cov = L^-T L^-1, V = Q_xx + Q_ux' K = Q_xx - Y_x' Y_x
            Linv = np.linalg.inv(L)
            Y = Linv @ np.column_stack((Qzz[n:, :n], qz[n:]))
            Kk = -(Linv.T @ Y)
            S = Linv.T @ Linv
            K[t] = Kk[:, :n]
            k[t] = Kk[:, n]
            cov[t] = 0.5 * (S + S.T)
            Qux = Qzz[n:, :n]
            V = Qzz[:n, :n] + Qux.T @ Kk[:, :n]
            V = 0.5 * (V + V.T)
            v = qz[:n] + Qux.T @ Kk[:, n]
        if not (np.isfinite(K).all() and np.isfinite(k).all() and np.isfinite(cov).all()):
            raise NotPositiveDefinite(f"backward pass produced non-finite values (eta = {eta:g})")
        return RefLinearGaussian._trusted(K, k, cov)

    def kl(self, new: RefLinearGaussian) -> float:
        """``KL(p_new(tau) || p_old(tau))`` (see :func:`kl_divergence`)."""
        model, prev, n, m, T = self.model, self.prev, self.n, self.m, self.T
        try:
            L_new = np.linalg.cholesky(new.cov)
        except np.linalg.LinAlgError as exc:
            raise ValueError("new.cov: not positive definite") from exc
        logdet_new = 2.0 * np.sum(np.log(np.diagonal(L_new, axis1=1, axis2=2)), axis=1)
        # closed-loop propagation x' = A x + b + noise, A = Fx + Fu K, b = Fu k + f,
        # noise covariance Fu cov Fu' + dyn_cov (equal to F Sig_z F' + dyn_cov)
        A = self.Fx + self.Fu @ new.K
        b = np.einsum("tij,tj->ti", self.Fu, new.k) + model.f
        W = self.Fu @ new.cov @ np.swapaxes(self.Fu, 1, 2) + model.dyn_cov
        AT = np.swapaxes(A, 1, 2)
        mus = np.empty((T, n))
        Sigs = np.empty((T, n, n))
        mu, Sig = model.x0_mean, model.x0_cov
        for t in range(T):
            mus[t] = mu
            Sigs[t] = Sig
            if t + 1 < T:
                mu = A[t] @ mu + b[t]
                Sig = A[t] @ Sig @ AT[t] + W[t]
                Sig = 0.5 * (Sig + Sig.T)
        P = self.P
        dK = new.K - prev.K
        dmu = np.einsum("tij,tj->ti", dK, mus) + new.k - prev.k
        PdK = P @ dK
        terms = (
            np.einsum("tij,tji->t", P, new.cov)
            - m
            + self.logdet_old
            - logdet_new
            + np.einsum("ti,tij,tj->t", dmu, P, dmu)
            + np.einsum("tij,tij->t", PdK @ Sigs, dK)
        )
        return max(0.0, 0.5 * float(np.sum(terms)))


def _check_eta(eta) -> float:
    eta = float(eta)
    if not np.isfinite(eta) or eta <= 0:
        raise ValueError(f"eta: expected a finite number > 0, got {eta}")
    return eta


def backward(model: RefLocalModel, prev: RefLinearGaussian, eta: float) -> RefLinearGaussian:
    """LQR backward pass on the surrogate cost ``l / eta - log p_old(u | x)``.

    ``model`` a :class:`RefLocalModel` (T, n, m), ``prev`` the old controller
    ``K (T, m, n)``, ``k (T, m)``, ``cov (T, m, m)``, ``eta > 0``. With ``P = prev.cov^-1``
    and ``M = [-K_old, I]``, from ``V = final_xx / eta``, ``v = final_x / eta`` backwards:
    ``Q_zz = cost_zz/eta + M'PM + F'VF``, ``q_z = cost_z/eta - M'P k_old + F'(V f + v)``,
    ``K = -Q_uu^-1 Q_ux``, ``k = -Q_uu^-1 q_u``, ``cov = Q_uu^-1``, ``V = Q_xx + Q_xu K``,
    ``v = q_x + Q_xu k``.

    Returns the new :class:`RefLinearGaussian` (K (T, m, n), k (T, m), cov (T, m, m)).
    Raises :class:`NotPositiveDefinite` when a ``Q_uu`` is not PD (``.step`` tells where).
    """
    return _Problem(model, prev).backward(_check_eta(eta))


def kl_divergence(new: RefLinearGaussian, prev: RefLinearGaussian, model: RefLocalModel) -> float:
    """``KL(p_new(tau) || p_old(tau))`` of the trajectory distributions under ``model``.

    ``new``, ``prev``: controllers with ``K (T, m, n)``, ``k (T, m)``, ``cov (T, m, m)``.
    The state marginals ``N(mu_t, Sig_t)`` of ``new`` are propagated through the fitted
    dynamics from ``N(x0_mean, x0_cov)`` (including ``dyn_cov``); the result is
    ``max(0, sum_t E_x KL(N(K_new x + k_new, cov_new) || N(K_old x + k_old, cov_old)))``.
    """
    if not isinstance(new, RefLinearGaussian):
        raise ValueError("new: expected a RefLinearGaussian")
    prob = _Problem(model, prev)
    if new.K.shape != prev.K.shape:
        raise ValueError(f"new.K: expected shape {prev.K.shape} like prev.K, got {new.K.shape}")
    return prob.kl(new)


def solve_eta(model: RefLocalModel, prev: RefLinearGaussian, epsilon: float):
    """Find eta so that ``KL(new || prev)`` is within 10% of ``epsilon``.

    1. PD boundary: the smallest eta (in ``[ETA_MIN, ETA_MAX]``, grow by 10 then bisect in
       log space to a ratio of 1.01) for which every ``Q_uu`` is PD.
    2. If the KL there is ``<= 1.1 epsilon``, return that eta.
    3. Otherwise bisect in log space between it and ``ETA_MAX`` until
       ``|KL - epsilon| <= 0.1 epsilon`` (at most 200 steps, or until the bracket ratio is
       below ``1 + 1e-9``; then the upper end is returned).

    Returns ``(controller, eta, kl)``: a :class:`RefLinearGaussian` (K (T, m, n),
    k (T, m), cov (T, m, m)), the eta and the KL of that controller.
    Raises :class:`NotPositiveDefinite` when no eta up to ``ETA_MAX`` is admissible.
    """
    epsilon = float(epsilon)
    if not np.isfinite(epsilon) or epsilon <= 0:
        raise ValueError(f"epsilon: expected a finite number > 0, got {epsilon}")
    prob = _Problem(model, prev)

    def attempt(eta):
        try:
            return prob.backward(eta)
        except NotPositiveDefinite:
            return None

    # 1. PD boundary
    eta = ETA_MIN
    sol = attempt(eta)
    if sol is None:
        lo = eta
        while True:
            eta = eta * 10.0
            if eta > ETA_MAX:
                raise NotPositiveDefinite(f"Q_uu is not positive definite for any eta <= {ETA_MAX:g}")
            sol = attempt(eta)
            if sol is not None:
                break
            lo = eta
        hi = eta
        while hi / lo >= 1.01:
            mid = np.sqrt(lo * hi)
            s = attempt(mid)
            if s is None:
                lo = mid
            else:
                hi, sol = mid, s
        eta_pd = float(hi)
    else:
        eta_pd = ETA_MIN

    # 2. constraint already holds at the boundary
    kl_pd = prob.kl(sol)
    if kl_pd <= 1.1 * epsilon:
        return sol, eta_pd, kl_pd

    # 3. bracketing search in log space
    lo, hi = eta_pd, ETA_MAX
    sol_hi = attempt(ETA_MAX)
    if sol_hi is None:
        raise NotPositiveDefinite(f"Q_uu is not positive definite at eta = {ETA_MAX:g}")
    kl_hi = prob.kl(sol_hi)
    if kl_hi > 1.1 * epsilon:
        raise ValueError(f"epsilon: KL {kl_hi:g} at eta = {ETA_MAX:g} still exceeds 1.1 * epsilon = {1.1 * epsilon:g}")
    for _ in range(200):
        if hi / lo < 1.0 + 1e-9:
            break
        eta = float(np.sqrt(lo * hi))
        s = attempt(eta)
        if s is None:
            lo = eta
            continue
        kl = prob.kl(s)
        if abs(kl - epsilon) <= 0.1 * epsilon:
            return s, eta, kl
        if kl > epsilon:
            lo = eta
        else:
            hi, sol_hi, kl_hi = eta, s, kl
    return sol_hi, float(hi), kl_hi


def update(
    states,
    actions,
    costs,
    prev: RefLinearGaussian,
    epsilon: float,
    cost_model: str = "state",
    ridge: float = 1e-6,
    psd: bool = True,
) -> RefUpdate:
    """One "paper" update: :func:`fit` then :func:`solve_eta` from ``prev``.

    ``states (N, T+1, n)``, ``actions (N, T, m)``, ``costs (N, T+1)`` sampled with the
    controller ``prev`` (K (T, m, n), k (T, m), cov (T, m, m)); ``epsilon`` the KL bound.
    Returns :class:`RefUpdate` ``(model, controller, eta, kl)``.
    """
    model = fit(states, actions, costs, cost_model=cost_model, ridge=ridge, psd=psd)
    controller, eta, kl = solve_eta(model, prev, epsilon)
    return RefUpdate(model, controller, eta, kl)
