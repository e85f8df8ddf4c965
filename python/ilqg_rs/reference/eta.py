"""The eta search that puts the KL at epsilon (:func:`solve_eta`), and one update (:func:`update`)."""

from __future__ import annotations

import numpy as np

from .kl import _trajectory_kl
from .lqr import NotPositiveDefinite, _Problem
from .model import RefLinearGaussian, RefLocalModel, RefUpdate
from .regression import fit

ETA_MIN = 1e-8
ETA_MAX = 1e16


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
    kl_pd = _trajectory_kl(prob, sol)
    if kl_pd <= 1.1 * epsilon:
        return sol, eta_pd, kl_pd

    # 3. bracketing search in log space
    lo, hi = eta_pd, ETA_MAX
    sol_hi = attempt(ETA_MAX)
    if sol_hi is None:
        raise NotPositiveDefinite(f"Q_uu is not positive definite at eta = {ETA_MAX:g}")
    kl_hi = _trajectory_kl(prob, sol_hi)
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
        kl = _trajectory_kl(prob, s)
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
