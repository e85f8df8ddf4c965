"""The KL divergence of two controllers' trajectory distributions under a local model (:func:`kl_divergence`)."""

from __future__ import annotations

import numpy as np

from .lqr import _Problem
from .model import RefLinearGaussian, RefLocalModel


def _trajectory_kl(prob: _Problem, new: RefLinearGaussian) -> float:
    """``KL(p_new(tau) || p_old(tau))`` (see :func:`kl_divergence`)."""
    model, prev, n, m, T = prob.model, prob.prev, prob.n, prob.m, prob.T
    try:
        L_new = np.linalg.cholesky(new.cov)
    except np.linalg.LinAlgError as exc:
        raise ValueError("new.cov: not positive definite") from exc
    logdet_new = 2.0 * np.sum(np.log(np.diagonal(L_new, axis1=1, axis2=2)), axis=1)
    # closed-loop propagation x' = A x + b + noise, A = Fx + Fu K, b = Fu k + f,
    # noise covariance Fu cov Fu' + dyn_cov (equal to F Sig_z F' + dyn_cov)
    A = prob.Fx + prob.Fu @ new.K
    b = np.einsum("tij,tj->ti", prob.Fu, new.k) + model.f
    W = prob.Fu @ new.cov @ np.swapaxes(prob.Fu, 1, 2) + model.dyn_cov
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
    P = prob.P
    dK = new.K - prev.K
    dmu = np.einsum("tij,tj->ti", dK, mus) + new.k - prev.k
    PdK = P @ dK
    terms = (
        np.einsum("tij,tji->t", P, new.cov)
        - m
        + prob.logdet_old
        - logdet_new
        + np.einsum("ti,tij,tj->t", dmu, P, dmu)
        + np.einsum("tij,tij->t", PdK @ Sigs, dK)
    )
    return max(0.0, 0.5 * float(np.sum(terms)))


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
    return _trajectory_kl(prob, new)
