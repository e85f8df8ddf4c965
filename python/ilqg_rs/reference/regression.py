"""Regression: per-step linear dynamics and quadratic cost fitted from samples (:func:`fit`)."""

from __future__ import annotations

import numpy as np

from ._checks import _array, _sym
from .model import RefLocalModel

_EIG_REL_TOL = 1e-10  # kept directions of the whitening: lam_i > _EIG_REL_TOL * max(lam)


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
