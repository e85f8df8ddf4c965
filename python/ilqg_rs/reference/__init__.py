"""Plain NumPy reference implementation of the ``ilqg_rs`` core.

What it is for
--------------
This package is an independent, readable NumPy twin of the Rust core of ``ilqg_rs``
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

from .eta import ETA_MAX, ETA_MIN, solve_eta, update
from .kl import kl_divergence
from .lqr import NotPositiveDefinite, backward
from .model import RefLinearGaussian, RefLocalModel, RefUpdate
from .regression import fit, quad_fit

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
