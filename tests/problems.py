"""Seeded test problems shared by the test files, in NumPy only.

Notation: state ``x`` (n), action ``u`` (m), horizon ``T``, samples ``N``.

The generators return arrays (a tuple or a dict of fields) so that each test builds the type it
checks: ``ilqg_rs.LinearGaussian(*controller)``, ``ilqg_rs.LocalModel(**model)`` or the NumPy
reference's ``RefLinearGaussian``/``RefLocalModel``. Nothing here imports ``ilqg_rs``, so
``tests/test_reference.py`` runs the reference without the compiled core. The test files import
these functions (``from problems import ...``; pytest puts ``tests/`` on ``sys.path``, and so does
running ``python tests/hostile_cases.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

Rng = np.random.Generator

#: The fields of a LocalModel, in the constructor's order.
MODEL_FIELDS = ("F", "f", "dyn_cov", "cost_zz", "cost_z", "final_xx", "final_x", "x0_mean", "x0_cov")


def spd(rng: Rng, k: int, floor: float, scale: float = 1.0) -> np.ndarray:
    """A random symmetric positive definite ``(k, k)`` matrix, ``scale (A A'/k + floor I)``."""
    a = rng.standard_normal((k, k))
    return scale * (a @ a.T / k + floor * np.eye(k))


def random_controller(
    rng: Rng, T: int, n: int, m: int, *, gain: float = 0.3, floor: float = 0.1, cov_scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K (T, m, n), k (T, m), cov (T, m, m))`` of a random linear-Gaussian controller:
    ``gain``-scaled standard normal gains, standard normal offsets, :func:`spd` covariances."""
    K = gain * rng.standard_normal((T, m, n))
    k = rng.standard_normal((T, m))
    cov = np.stack([spd(rng, m, floor, cov_scale) for _ in range(T)])
    return K, k, cov


def random_model(rng: Rng, T: int, n: int, m: int, *, x0_spread: float = 0.5, noise: float = 0.1) -> dict[str, Any]:
    """The fields of a random local model (:data:`MODEL_FIELDS`): dynamics
    ``x' = [I + 0.2 G, 0.5 G] [x; u] + f + w`` with ``w ~ N(0, noise SPD)``, SPD cost Hessians,
    and a start ``x0 ~ N(mean, S S')`` with ``S = x0_spread G`` (0: a fixed start)."""
    d = n + m
    F = np.concatenate([np.eye(n) + 0.2 * rng.standard_normal((T, n, n)), 0.5 * rng.standard_normal((T, n, m))], axis=2)
    dyn_cov = np.stack([noise * spd(rng, n, 0.1) for _ in range(T)])
    cost_zz = np.stack([spd(rng, d, 0.1) for _ in range(T)])
    x0c = rng.standard_normal((n, n)) * x0_spread
    return dict(
        F=F,
        f=rng.standard_normal((T, n)),
        dyn_cov=dyn_cov,
        cost_zz=cost_zz,
        cost_z=rng.standard_normal((T, d)),
        final_xx=spd(rng, n, 0.1),
        final_x=rng.standard_normal(n),
        x0_mean=rng.standard_normal(n),
        x0_cov=x0c @ x0c.T,
    )


def sample_trajectories(rng: Rng, model: Any, controller: Any, N: int) -> tuple[np.ndarray, np.ndarray]:
    """``states (N, T+1, n)``, ``actions (N, T, m)`` of ``controller`` (``K``, ``k``, ``cov``)
    through the linear-Gaussian dynamics of ``model`` (``F``, ``f``, ``dyn_cov``, ``x0_mean``,
    ``x0_cov``; these covariances may be singular)."""
    T, n, m = np.shape(controller.K)[0], len(model.x0_mean), np.shape(controller.K)[1]
    X = np.zeros((N, T + 1, n))
    U = np.zeros((N, T, m))
    X[:, 0] = rng.multivariate_normal(model.x0_mean, model.x0_cov, size=N, method="eigh")
    for t in range(T):
        mean = X[:, t] @ np.asarray(controller.K[t]).T + controller.k[t]
        U[:, t] = mean + rng.standard_normal((N, m)) @ np.linalg.cholesky(controller.cov[t]).T
        z = np.hstack([X[:, t], U[:, t]])
        noise = rng.multivariate_normal(np.zeros(n), model.dyn_cov[t], size=N, method="eigh")
        X[:, t + 1] = z @ np.asarray(model.F[t]).T + model.f[t] + noise
    return X, U


def log_gaussian(u: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``log N(u; mean, cov)`` for rows ``u (N, m)``, ``mean (N, m)``."""
    L = np.linalg.cholesky(cov)
    r = np.linalg.solve(L, (u - mean).T)
    return -0.5 * np.sum(r**2, axis=0) - np.sum(np.log(np.diag(L))) - 0.5 * cov.shape[0] * np.log(2 * np.pi)


def monte_carlo_kl(rng: Rng, model: Any, new: Any, old: Any, N: int) -> tuple[float, float]:
    """Monte Carlo estimate of ``KL(p_new(tau) || p_old(tau))`` through ``model``'s dynamics:
    the mean of ``sum_t log p_new(u_t|x_t) - log p_old(u_t|x_t)`` over ``N`` trajectories of
    ``new``, and its standard error."""
    X, U = sample_trajectories(rng, model, new, N)
    total = np.zeros(N)
    for t in range(U.shape[1]):
        total += log_gaussian(U[:, t], X[:, t] @ np.asarray(new.K[t]).T + new.k[t], new.cov[t])
        total -= log_gaussian(U[:, t], X[:, t] @ np.asarray(old.K[t]).T + old.k[t], old.cov[t])
    return float(total.mean()), float(total.std(ddof=1) / np.sqrt(N))


def kinematic_problem(T: int, seed: int, N: int = 40, n: int = 7) -> tuple[np.ndarray, ...]:
    """A batch of the kinematic arm's shape: ``x_{t+1} = u_t`` plus small noise from a fixed
    start ``x0`` (degrees), the "no move" exploration ``u ~ N(x0, I)``, and a rank-3 squared
    task-space distance as cost. At small eta its ``Q_uu`` has a condition number of ~1e10.

    Returns ``states (N, T+1, n)``, ``actions (N, T, n)``, ``costs (N, T+1)`` and ``x0``.
    """
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-30.0, 30.0, n)
    target = x0 + rng.uniform(-10.0, 10.0, n)
    J = 10.0 * rng.standard_normal((3, n))
    X = np.zeros((N, T + 1, n))
    U = np.zeros((N, T, n))
    X[:, 0] = x0
    for t in range(T):
        U[:, t] = x0 + rng.standard_normal((N, n))
        X[:, t + 1] = U[:, t] + 0.01 * rng.standard_normal((N, n))
    d = (X - target) @ J.T
    costs = np.sum(d * d, axis=2) + 1e-3 * rng.standard_normal((N, T + 1))
    return X, U, costs, x0


class PointMass:
    """A point mass in a plane commanded by accelerations: the state is its position (mm) and
    velocity (mm per step), n = 4; the action its two accelerations, m = 2. The goal is
    exactly reachable in 2 steps and more; the tool point is the position."""

    state_dim, action_dim = 4, 2
    exact_measurements = True

    def __init__(self, goal=(60.0, -30.0), limits=None):
        self.A = np.array([[1.0, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1]])
        self.B = np.array([[0.5, 0], [0, 0.5], [1, 0], [0, 1]])
        self.goal = np.array(goal, dtype=float)
        self.x = np.zeros(4)
        if limits is not None:
            self.joint_limits = np.array(limits, dtype=float)

    def reset(self):
        self.x = np.zeros(4)
        return self.x.copy()

    def step(self, u):
        self.x = self.A @ self.x + self.B @ np.asarray(u, dtype=float)
        return self.x.copy()

    def distance(self, x):
        return float(np.linalg.norm(x[:2] - self.goal))

    def tool_points(self, x):
        return np.array([[x[0], x[1], 0.0]])

    @property
    def target_points(self):
        return np.array([[*self.goal, 0.0]])

    def final_distance(self, learner):
        """The true distance at the end of the horizon of the learner's controller, rolled out
        afresh without noise."""
        x = self.reset()
        for t in range(learner.horizon):
            x = self.step(learner.controller.act(t, x))
        return self.distance(x)
