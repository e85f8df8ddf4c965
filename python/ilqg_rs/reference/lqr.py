"""The backward pass: LQR on the surrogate cost ``l / eta - log p_old(u | x)`` (:func:`backward`)."""

from __future__ import annotations

import numpy as np

from ._checks import _chol_inverse
from .model import RefLinearGaussian, RefLocalModel


class NotPositiveDefinite(ValueError):
    """``Q_uu`` (or a covariance that must be PD) is not positive definite.

    ``step`` is the time step at which the backward pass failed (``None`` when unknown).
    """

    def __init__(self, message: str, step: int | None = None):
        super().__init__(message)
        self.step = step


class _Problem:
    """Everything of (model, prev) that does not depend on eta, computed once (for the backward
    pass here and the KL of :mod:`.kl`).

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
