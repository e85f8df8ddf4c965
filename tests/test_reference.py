"""Tests of the NumPy reference (``ilqg_rs/reference/``) against independent computations.

They need NumPy only, not the Rust core: the package is loaded by path, so these tests run
whether or not ``ilqg_rs._core`` has been built.

* backward pass == textbook finite-horizon LQR (Riccati recursion, and a dense QP over the
  whole action sequence) on exactly linear dynamics and exactly quadratic costs;
* fit recovers exact linear dynamics and exact quadratic costs from noise-free samples;
* kl_divergence == a Monte Carlo estimate of E_new[log p_new(tau) - log p_old(tau)];
* solve_eta meets its contract (KL within 10% of epsilon, or the PD boundary).
"""

import importlib.util
import itertools
import pathlib
import sys

import numpy as np
import pytest

import problems
from problems import kinematic_problem, monte_carlo_kl, spd

_PATH = pathlib.Path(__file__).resolve().parent.parent / "python" / "ilqg_rs" / "reference"


def _load_reference():
    name = "_ilqg_rs_reference_standalone"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, _PATH / "__init__.py", submodule_search_locations=[str(_PATH)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


ref = _load_reference()


# ----------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------


def random_controller(rng, T, n, m, **options):
    return ref.RefLinearGaussian(*problems.random_controller(rng, T, n, m, **options))


class LQRProblem:
    """Time-varying affine LQR: x' = A_t x + B_t u + c_t,
    stage cost 1/2 x'Q_t x + q_t'x + 1/2 u'R_t u + r_t'u, final 1/2 x'Qf x + qf'x."""

    def __init__(self, rng, T, n, m):
        self.T, self.n, self.m = T, n, m
        self.A = np.eye(n) + 0.3 * rng.standard_normal((T, n, n))
        self.B = rng.standard_normal((T, n, m))
        self.c = rng.standard_normal((T, n))
        self.Q = np.stack([spd(rng, n, 0.1) for _ in range(T)])
        self.q = rng.standard_normal((T, n))
        self.R = np.stack([spd(rng, m, 0.5) for _ in range(T)])
        self.r = rng.standard_normal((T, m))
        self.Qf = spd(rng, n, 0.1)
        self.qf = rng.standard_normal(n)

    def model(self, x0_mean=None):
        T, n, m = self.T, self.n, self.m
        d = n + m
        cost_zz = np.zeros((T, d, d))
        cost_zz[:, :n, :n] = self.Q
        cost_zz[:, n:, n:] = self.R
        return ref.RefLocalModel(
            F=np.concatenate([self.A, self.B], axis=2),
            f=self.c,
            dyn_cov=np.zeros((T, n, n)),
            cost_zz=cost_zz,
            cost_z=np.concatenate([self.q, self.r], axis=1),
            final_xx=self.Qf,
            final_x=self.qf,
            x0_mean=np.zeros(n) if x0_mean is None else x0_mean,
            x0_cov=np.zeros((n, n)),
        )

    def riccati(self, R=None, r=None):
        """Textbook discrete Riccati recursion for V(x) = 1/2 x'P x + p'x.

        P_t = Q + A'P A - A'P B (R + B'P B)^-1 B'P A,
        u_t = -(R + B'P B)^-1 (B'P A x + B'(P c + p) + r).
        Returns gains K (T,m,n), offsets k (T,m), H_uu^-1 (T,m,m)."""
        R = self.R if R is None else R
        r = self.r if r is None else r
        T, n, m = self.T, self.n, self.m
        P, p = self.Qf.copy(), self.qf.copy()
        K = np.zeros((T, m, n))
        k = np.zeros((T, m))
        Hinv = np.zeros((T, m, m))
        for t in reversed(range(T)):
            A, B, c = self.A[t], self.B[t], self.c[t]
            H = R[t] + B.T @ P @ B
            Hi = np.linalg.inv(H)
            K[t] = -Hi @ B.T @ P @ A
            k[t] = -Hi @ (B.T @ (P @ c + p) + r[t])
            Hinv[t] = Hi
            P_new = self.Q[t] + A.T @ P @ A - A.T @ P @ B @ Hi @ B.T @ P @ A
            p_new = self.q[t] + A.T @ (P @ c + p) + A.T @ P @ B @ k[t]
            P, p = 0.5 * (P_new + P_new.T), p_new
        return K, k, Hinv

    def open_loop_optimum(self, x0, R=None, r=None):
        """Minimise the total cost over the stacked actions U = (u_0..u_{T-1}) as one dense
        QP: each x_t is an affine function of U; solve H U = -g."""
        R = self.R if R is None else R
        r = self.r if r is None else r
        T, n, m = self.T, self.n, self.m
        Xm = np.zeros((n, T * m))
        xv = np.asarray(x0, dtype=float).copy()
        H = np.zeros((T * m, T * m))
        g = np.zeros(T * m)
        for t in range(T):
            E = np.zeros((m, T * m))
            E[:, t * m : (t + 1) * m] = np.eye(m)
            H += Xm.T @ self.Q[t] @ Xm + E.T @ R[t] @ E
            g += Xm.T @ (self.Q[t] @ xv + self.q[t]) + E.T @ r[t]
            Xm = self.A[t] @ Xm + self.B[t] @ E
            xv = self.A[t] @ xv + self.c[t]
        H += Xm.T @ self.Qf @ Xm
        g += Xm.T @ (self.Qf @ xv + self.qf)
        return np.linalg.solve(H, -g).reshape(T, m)

    def mean_rollout(self, ctrl, x0):
        x = np.asarray(x0, dtype=float).copy()
        us = []
        for t in range(self.T):
            u = ctrl.K[t] @ x + ctrl.k[t]
            us.append(u)
            x = self.A[t] @ x + self.B[t] @ u + self.c[t]
        return np.array(us)


# ----------------------------------------------------------------------------------------
# (a) backward pass == LQR
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("T,n,m", [(1, 2, 1), (5, 3, 2), (12, 4, 4)])
def test_backward_tiny_eta_is_lqr(T, n, m):
    rng = np.random.default_rng(100 + T)
    lqr = LQRProblem(rng, T, n, m)
    prev = random_controller(rng, T, n, m)
    eta = 1e-9
    new = ref.backward(lqr.model(), prev, eta)
    K, k, Hinv = lqr.riccati()
    # the old controller enters with weight eta relative to the cost
    np.testing.assert_allclose(new.K, K, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(new.k, k, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(new.cov / eta, Hinv, rtol=1e-6, atol=1e-7)
    for x0 in rng.standard_normal((3, n)):
        np.testing.assert_allclose(lqr.mean_rollout(new, x0), lqr.open_loop_optimum(x0), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("eta", [0.05, 1.0, 30.0])
def test_backward_any_eta_is_lqr_with_prior_on_u(eta):
    # with K_old = 0 the term -log p_old(u) = 1/2 (u - k_old)' P (u - k_old) + const has no
    # cross term: the surrogate problem is an LQR with Q/eta, R/eta + P, r/eta - P k_old.
    rng = np.random.default_rng(7)
    T, n, m = 6, 3, 2
    lqr = LQRProblem(rng, T, n, m)
    prev = random_controller(rng, T, n, m)
    prev = ref.RefLinearGaussian(np.zeros_like(prev.K), prev.k, prev.cov)
    P = np.linalg.inv(prev.cov)
    scaled = LQRProblem.__new__(LQRProblem)
    scaled.__dict__.update(lqr.__dict__)
    scaled.Q, scaled.q = lqr.Q / eta, lqr.q / eta
    scaled.Qf, scaled.qf = lqr.Qf / eta, lqr.qf / eta
    R_eff = lqr.R / eta + P
    r_eff = lqr.r / eta - np.einsum("tij,tj->ti", P, prev.k)
    K, k, Hinv = scaled.riccati(R=R_eff, r=r_eff)
    new = ref.backward(lqr.model(), prev, eta)
    np.testing.assert_allclose(new.K, K, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(new.k, k, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(new.cov, Hinv, rtol=1e-9, atol=1e-12)
    x0 = rng.standard_normal(n)
    np.testing.assert_allclose(
        scaled.mean_rollout(new, x0), scaled.open_loop_optimum(x0, R=R_eff, r=r_eff), rtol=1e-8, atol=1e-9
    )


def test_backward_matches_crocoddyl_ddp():
    """Third-party check: crocoddyl's DDP backward pass on the same surrogate LQR (K_old = 0,
    so the prior only adds P to R and -P k_old to r) gives the same feedback."""
    import crocoddyl  # in the test extra

    rng = np.random.default_rng(8)
    T, n, m, eta = 6, 4, 3, 0.5
    lqr = LQRProblem(rng, T, n, m)
    lqr.A *= 0.5  # keep the rollout tame
    prev = random_controller(rng, T, n, m)
    prev = ref.RefLinearGaussian(np.zeros_like(prev.K), prev.k, prev.cov)
    new = ref.backward(lqr.model(), prev, eta)
    P = np.linalg.inv(prev.cov)
    nodes = [
        crocoddyl.ActionModelLQR(
            lqr.A[t],
            lqr.B[t],
            lqr.Q[t] / eta,
            lqr.R[t] / eta + P[t],
            np.zeros((n, m)),
            lqr.c[t],
            lqr.q[t] / eta,
            lqr.r[t] / eta - P[t] @ prev.k[t],
        )
        for t in range(T)
    ]
    # the terminal node only contributes its state cost
    terminal = crocoddyl.ActionModelLQR(
        np.eye(n), np.zeros((n, m)), lqr.Qf / eta, np.eye(m), np.zeros((n, m)), np.zeros(n), lqr.qf / eta, np.zeros(m)
    )
    x0 = rng.standard_normal(n)
    problem = crocoddyl.ShootingProblem(x0, nodes, terminal)
    solver = crocoddyl.SolverDDP(problem)
    us = [rng.standard_normal(m) for _ in range(T)]
    xs = problem.rollout(us)
    solver.setCandidate(xs, us, True)
    solver.calcDiff()
    solver.backwardPass()
    for t in range(T):
        Kc, kc = np.asarray(solver.K[t]), np.asarray(solver.k[t])
        np.testing.assert_allclose(new.K[t], -Kc, rtol=1e-7, atol=1e-9)
        x = rng.standard_normal(n)  # u = us - k - K (x - xs)
        np.testing.assert_allclose(new.K[t] @ x + new.k[t], us[t] - kc - Kc @ (x - xs[t]), rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(new.cov[t], np.linalg.inv(np.asarray(solver.Quu[t])), rtol=1e-7, atol=1e-10)


def test_backward_huge_eta_returns_prev():
    rng = np.random.default_rng(3)
    T, n, m = 4, 3, 3
    lqr = LQRProblem(rng, T, n, m)
    prev = random_controller(rng, T, n, m)
    new = ref.backward(lqr.model(), prev, 1e14)
    np.testing.assert_allclose(new.K, prev.K, atol=1e-9)
    np.testing.assert_allclose(new.k, prev.k, atol=1e-9)
    np.testing.assert_allclose(new.cov, prev.cov, atol=1e-9)


def test_backward_not_positive_definite():
    rng = np.random.default_rng(4)
    T, n, m = 3, 2, 2
    lqr = LQRProblem(rng, T, n, m)
    lqr.R = -lqr.R  # concave in u
    prev = random_controller(rng, T, n, m)
    with pytest.raises(ref.NotPositiveDefinite) as info:
        ref.backward(lqr.model(), prev, 1e-3)
    assert isinstance(info.value, ValueError)
    assert info.value.step == T - 1
    ref.backward(lqr.model(), prev, 1e6)  # large eta: the prior dominates, PD again


@pytest.mark.parametrize("T", [1, 10])
def test_backward_ill_conditioned_psd_cost_stays_pd(T):
    # PSD costs, K_old = 0: Q_uu = F_u'V F_u + R/eta + P >= P is PD for every eta, and the
    # backward pass must see that even at ETA_MIN, where Q_uu has condition number ~1e10
    # (rank-3 cost scaled by 1/eta next to the unit prior). The gains of the exact pass
    # then drive the rank-3 task error of the mean to ~0 at every step.
    rng = np.random.default_rng(17)
    n = m = 7
    J = 10.0 * rng.standard_normal((3, n))
    target = rng.standard_normal(n)
    H = 2.0 * J.T @ J
    d = n + m
    cost_zz = np.zeros((T, d, d))
    cost_z = np.zeros((T, d))
    cost_zz[1:, :n, :n] = H
    cost_z[1:, :n] = -H @ target
    F = np.tile(np.hstack([np.zeros((n, n)), np.eye(n)]), (T, 1, 1))
    model = ref.RefLocalModel(
        F,
        np.zeros((T, n)),
        np.tile(1e-4 * np.eye(n), (T, 1, 1)),
        cost_zz,
        cost_z,
        H,
        -H @ target,
        np.zeros(n),
        np.zeros((n, n)),
    )
    prev = ref.RefLinearGaussian(np.zeros((T, m, n)), np.zeros((T, m)), np.tile(np.eye(m), (T, 1, 1)))
    for eta in (1e-8, 1e-6, 1e-3):
        new = ref.backward(model, prev, eta)
        # x_{t+1} = u_t: the mean action's task error J (u - target) is ~eta-small
        for t in range(T):
            u = new.k[t] + new.K[t] @ target
            assert np.max(np.abs(J @ (u - target))) < 1e-4 * np.max(np.abs(J @ target)) + 1e-9


@pytest.mark.parametrize("T", [3, 10])
def test_backward_fitted_kinematic_model_pd_at_eta_min(T):
    # the same property on a fitted model (PSD-projected Hessians with exact-zero eigenvalues,
    # fitted dynamics): Q_uu >= P stays PD down to ETA_MIN, and the gains stay accurate enough
    # that the KL is a smooth function of eta (1/eta scaling of the cost-driven part)
    n = 7
    X, U, costs, x0 = kinematic_problem(T, seed=18 + T, n=n)
    model = ref.fit(X, U, costs)
    prev = ref.RefLinearGaussian(np.zeros((T, n, n)), np.tile(x0, (T, 1)), np.tile(np.eye(n), (T, 1, 1)))
    kls = []
    for eta in (1e-8, 1e-7, 1e-6):
        kls.append(ref.kl_divergence(ref.backward(model, prev, eta), prev, model))
    # KL ~ c / eta^2 for small eta (mean shift ~ 1/eta through Q_uu^-1 ~ eta): ratios ~100
    np.testing.assert_allclose(kls[0] / kls[1], kls[1] / kls[2], rtol=1e-3)


def test_backward_rejects_bad_input():
    rng = np.random.default_rng(5)
    lqr = LQRProblem(rng, 3, 2, 2)
    prev = random_controller(rng, 3, 2, 2)
    with pytest.raises(ValueError, match="eta"):
        ref.backward(lqr.model(), prev, 0.0)
    with pytest.raises(ValueError, match="eta"):
        ref.backward(lqr.model(), prev, float("nan"))
    other = random_controller(rng, 4, 2, 2)
    with pytest.raises(ValueError, match="prev"):
        ref.backward(lqr.model(), other, 1.0)
    with pytest.raises(ValueError, match="cov"):
        ref.RefLinearGaussian(prev.K, prev.k, -prev.cov)
    with pytest.raises(ValueError, match="k"):
        ref.RefLinearGaussian(prev.K, prev.k[:, :1], prev.cov)
    bad = prev.K.copy()
    bad[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="K"):
        ref.RefLinearGaussian(bad, prev.k, prev.cov)


# ----------------------------------------------------------------------------------------
# (b) fit recovers exact models
# ----------------------------------------------------------------------------------------


def exact_samples(rng, N, T, n, m, spread=1.0):
    """Noise-free samples of x' = A_t x + B_t u + c_t with random states and actions."""
    A = np.eye(n) + 0.3 * rng.standard_normal((T, n, n))
    B = rng.standard_normal((T, n, m))
    c = rng.standard_normal((T, n))
    X = np.zeros((N, T + 1, n))
    U = spread * rng.standard_normal((N, T, m))
    X[:, 0] = rng.standard_normal(n) + spread * rng.standard_normal((N, n))
    for t in range(T):
        X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ B[t].T + c[t]
    return X, U, A, B, c


def quadratic(x, H, g, c0):
    return 0.5 * np.einsum("ni,ij,nj->n", x, H, x) + x @ g + c0


def psd_part(H):
    ev, V = np.linalg.eigh(H)
    return (V * np.maximum(ev, 0)) @ V.T


@pytest.mark.parametrize("N,n,m", [(60, 3, 3), (40, 7, 7)])
@pytest.mark.parametrize("psd", [True, False])
@pytest.mark.parametrize("ridge", [0.0, 1e-6])
def test_fit_recovers_exact_dynamics_and_state_cost(N, n, m, psd, ridge):
    rng = np.random.default_rng(N + n)
    T = 4
    X, U, A, B, c = exact_samples(rng, N, T, n, m)
    Hs = [spd(rng, n, 0.1) if psd else rng.standard_normal((n, n)) for _ in range(T + 1)]
    Hs = [0.5 * (H + H.T) for H in Hs]
    gs = rng.standard_normal((T + 1, n))
    costs = np.stack([quadratic(X[:, t], Hs[t], gs[t], 3.0 * t) for t in range(T + 1)], axis=1)
    model = ref.fit(X, U, costs, cost_model="state", ridge=ridge, psd=psd)
    # ridge = 0: exact to rounding. ridge = 1e-6 biases the fit by about ridge / s_min^2 of
    # the (whitened) feature matrix: ~1e-5 at N = 40 for the 35 features of n = 7.
    tol = 1e-8 if ridge == 0 else 1e-4

    np.testing.assert_allclose(model.F, np.concatenate([A, B], axis=2), rtol=0, atol=tol)
    np.testing.assert_allclose(model.f, c, rtol=0, atol=tol)
    # The ridge (relative: ridge * diag(G)) leaves a residual of the order of its bias.
    np.testing.assert_allclose(model.dyn_cov, 0.0, atol=1e-10 if ridge == 0 else 1e-6)
    np.testing.assert_allclose(model.cost_zz[0], 0.0)
    np.testing.assert_allclose(model.cost_z[0], 0.0)
    for t in range(1, T):
        np.testing.assert_allclose(model.cost_zz[t][:n, :n], Hs[t], rtol=0, atol=tol)
        np.testing.assert_allclose(model.cost_z[t][:n], gs[t], rtol=0, atol=tol)
        assert np.all(model.cost_zz[t][n:, :] == 0) and np.all(model.cost_zz[t][:, n:] == 0)
        assert np.all(model.cost_z[t][n:] == 0)
    np.testing.assert_allclose(model.final_xx, Hs[T], rtol=0, atol=tol)
    np.testing.assert_allclose(model.final_x, gs[T], rtol=0, atol=tol)
    np.testing.assert_allclose(model.x0_mean, X[:, 0].mean(axis=0))
    np.testing.assert_allclose(model.x0_cov, np.cov(X[:, 0].T, bias=True), atol=1e-12)
    assert model.cost_r2.shape == (T,) and model.cost_rmse.shape == (T,)
    np.testing.assert_allclose(model.cost_r2, 1.0, atol=1e-9)
    np.testing.assert_allclose(model.cost_rmse, 0.0, atol=10 * tol)


def test_fit_fixed_start_without_ridge_is_minimum_norm():
    # x_0 identical in every sample: its columns carry no information; with ridge = 0 the
    # Gram matrix is singular and the fit is the minimum-norm one (F_x = 0 at t = 0)
    rng = np.random.default_rng(16)
    N, T, n, m = 40, 2, 3, 3
    X, U, A, B, c = exact_samples(rng, N, T, n, m)
    X[:, 0] = X[0, 0]
    for t in range(T):
        X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ B[t].T + c[t]
    costs = rng.standard_normal((N, T + 1))
    model = ref.fit(X, U, costs, ridge=0.0)
    np.testing.assert_allclose(model.F[0][:, :n], 0.0, atol=1e-12)
    np.testing.assert_allclose(model.F[0][:, n:], B[0], atol=1e-9)
    np.testing.assert_allclose(model.f[0], A[0] @ X[0, 0] + c[0], atol=1e-9)
    np.testing.assert_allclose(model.F[1], np.hstack([A[1], B[1]]), atol=1e-9)


def test_fit_psd_projection_of_indefinite_state_cost():
    rng = np.random.default_rng(11)
    N, T, n, m = 60, 2, 3, 3
    X, U, *_ = exact_samples(rng, N, T, n, m)
    H = np.diag([2.0, -1.0, 0.5])
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    H = Q @ H @ Q.T
    g = rng.standard_normal(n)
    costs = np.stack([quadratic(X[:, t], H, g, 0.0) for t in range(T + 1)], axis=1)
    model = ref.fit(X, U, costs, psd=True)
    Hp = psd_part(H)
    xbar = X[:, 1].mean(axis=0)
    grad = H @ xbar + g  # gradient at the data mean, kept by the projection
    np.testing.assert_allclose(model.cost_zz[1][:n, :n], Hp, atol=1e-6)
    np.testing.assert_allclose(model.cost_z[1][:n], grad - Hp @ xbar, atol=1e-6)
    assert np.min(np.linalg.eigvalsh(model.final_xx)) >= -1e-12


def test_fit_drops_zero_variance_directions():
    rng = np.random.default_rng(12)
    N, T, n, m = 40, 1, 3, 2
    X = rng.standard_normal((N, T + 1, n))
    X[:, 1, 2] = 5.0  # x_1[2] constant: its curvature is not identifiable
    U = rng.standard_normal((N, T, m))
    H = spd(rng, n, 0.1)
    g = rng.standard_normal(n)
    costs = np.zeros((N, T + 1))
    costs[:, 1] = quadratic(X[:, 1], H, g, 1.0)
    model = ref.fit(X, U, costs, psd=False)
    np.testing.assert_allclose(model.final_xx[:2, :2], H[:2, :2], atol=1e-6)
    np.testing.assert_allclose(model.final_xx[2], 0.0, atol=1e-9)
    # the model reproduces the cost on the data (up to the constant)
    pred = 0.5 * np.einsum("ni,ij,nj->n", X[:, 1], model.final_xx, X[:, 1]) + X[:, 1] @ model.final_x
    resid = pred - costs[:, 1]
    np.testing.assert_allclose(resid - resid.mean(), 0.0, atol=1e-6)
    assert np.all(np.isfinite(model.final_x))


def test_fit_state_action_recovers_exact_quadratic():
    rng = np.random.default_rng(13)
    N, T, n, m = 80, 3, 3, 3
    d = n + m
    X, U, *_ = exact_samples(rng, N, T, n, m)
    Z = np.concatenate([X[:, :-1], U], axis=2)
    Hs = [0.5 * (M + M.T) for M in rng.standard_normal((T, d, d))]
    gs = rng.standard_normal((T, d))
    costs = np.zeros((N, T + 1))
    for t in range(T):
        costs[:, t + 1] = quadratic(Z[:, t], Hs[t], gs[t], 2.0)
    model = ref.fit(X, U, costs, cost_model="state_action", psd=False)
    for t in range(T):
        np.testing.assert_allclose(model.cost_zz[t], Hs[t], atol=1e-6)
        np.testing.assert_allclose(model.cost_z[t], gs[t], atol=1e-6)
    np.testing.assert_allclose(model.final_xx, 0.0)
    np.testing.assert_allclose(model.final_x, 0.0)
    np.testing.assert_allclose(model.cost_r2, 1.0, atol=1e-9)


def test_quad_fit_gcv_regularises_underdetermined_fit():
    # more features than samples: GCV must pick a finite ridge and give a finite fit
    rng = np.random.default_rng(14)
    N, d = 40, 14
    X = rng.standard_normal((1, N, d))
    c = np.sum(X**2, axis=2) + 0.1 * rng.standard_normal((1, N))
    H, g, _, r2, rmse = ref.quad_fit(X, c, "gcv")
    assert np.all(np.isfinite(H)) and np.all(np.isfinite(g))
    assert 0.0 <= r2[0] <= 1.0 and rmse[0] > 0.0


def test_fit_rejects_bad_input():
    rng = np.random.default_rng(15)
    X, U, *_ = exact_samples(rng, 30, 2, 7, 7)
    costs = rng.standard_normal((30, 3))
    with pytest.raises(ValueError, match="N >= 36"):
        ref.fit(X, U, costs)
    X, U, *_ = exact_samples(rng, 40, 2, 3, 3)
    costs = rng.standard_normal((40, 3))
    with pytest.raises(ValueError, match="actions"):
        ref.fit(X, U[:, :1], costs)
    with pytest.raises(ValueError, match="costs"):
        ref.fit(X, U, costs[:, :2])
    bad = costs.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="costs"):
        ref.fit(X, U, bad)
    with pytest.raises(ValueError, match="cost_model"):
        ref.fit(X, U, costs, cost_model="nope")
    with pytest.raises(ValueError, match="ridge"):
        ref.fit(X, U, costs, ridge=-1.0)


# ----------------------------------------------------------------------------------------
# (c) KL against Monte Carlo
# ----------------------------------------------------------------------------------------


def random_model(rng, T, n, m, **options):
    return ref.RefLocalModel(**problems.random_model(rng, T, n, m, **options))


@pytest.mark.parametrize("T,n,m,seed", [(1, 2, 2, 0), (4, 3, 2, 1), (8, 4, 3, 2)])
def test_kl_matches_monte_carlo(T, n, m, seed):
    rng = np.random.default_rng(200 + seed)
    model = random_model(rng, T, n, m)
    prev = random_controller(rng, T, n, m)
    new = random_controller(rng, T, n, m, cov_scale=0.7)
    kl = ref.kl_divergence(new, prev, model)
    est, se = monte_carlo_kl(rng, model, new, prev, 40000)
    assert kl > 0
    assert abs(est - kl) < 4 * se, (kl, est, se)


def test_kl_matches_monte_carlo_for_backward_controller():
    rng = np.random.default_rng(300)
    T, n, m = 5, 3, 3
    model = random_model(rng, T, n, m)
    prev = random_controller(rng, T, n, m)
    new = ref.backward(model, prev, 2.0)
    kl = ref.kl_divergence(new, prev, model)
    est, se = monte_carlo_kl(rng, model, new, prev, 40000)
    assert abs(est - kl) < 4 * se, (kl, est, se)


def test_kl_zero_for_same_controller_and_fixed_start():
    rng = np.random.default_rng(301)
    T, n, m = 3, 2, 2
    model = random_model(rng, T, n, m, x0_spread=0.0)
    prev = random_controller(rng, T, n, m)
    assert ref.kl_divergence(prev, prev, model) == pytest.approx(0.0, abs=1e-12)
    # pure mean shift at t = 0 from a fixed start: closed form 1/2 dk' P dk
    k = prev.k.copy()
    k[0] += 1.0
    shifted = ref.RefLinearGaussian(prev.K, k, prev.cov)
    dk = np.ones(m)
    expect = 0.5 * dk @ np.linalg.solve(prev.cov[0], dk)
    assert ref.kl_divergence(shifted, prev, model) == pytest.approx(expect, rel=1e-12)


# ----------------------------------------------------------------------------------------
# (d) solve_eta
# ----------------------------------------------------------------------------------------


def sampled_problem(rng, N=40, T=5, n=4, m=4, noise=0.05):
    """Noisy samples of a random linear-Gaussian system under a random controller, with a
    quadratic-plus-noise cost; returns (states, actions, costs, prev)."""
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = 0.5 * rng.standard_normal((n, m))
    prev = random_controller(rng, T, n, m, gain=0.1, cov_scale=0.5)
    X = np.zeros((N, T + 1, n))
    U = np.zeros((N, T, m))
    X[:, 0] = rng.standard_normal(n)
    for t in range(T):
        U[:, t] = prev.act(t, X[:, t], rng.standard_normal((N, m)))
        X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T + noise * rng.standard_normal((N, n))
    target = rng.standard_normal(n)
    costs = np.sum((X - target) ** 2, axis=2) + noise * rng.standard_normal((N, T + 1))
    return X, U, costs, prev


@pytest.mark.parametrize("epsilon", [0.01, 0.3, 3.0, 30.0])
def test_solve_eta_hits_epsilon(epsilon):
    rng = np.random.default_rng(400)
    X, U, costs, prev = sampled_problem(rng)
    model = ref.fit(X, U, costs)
    new, eta, kl = ref.solve_eta(model, prev, epsilon)
    assert ref.ETA_MIN <= eta <= ref.ETA_MAX
    if abs(kl - epsilon) > 0.1 * epsilon:
        # only allowed at the PD boundary with the constraint already met
        assert kl <= 1.1 * epsilon
        assert eta == ref.ETA_MIN or _fails(model, prev, eta / 1.02)
    again = ref.backward(model, prev, eta)
    np.testing.assert_allclose(new.K, again.K, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(new.k, again.k, rtol=1e-12, atol=1e-12)
    assert kl == pytest.approx(ref.kl_divergence(new, prev, model), rel=1e-12)


def test_solve_eta_kl_decreases_with_eta():
    rng = np.random.default_rng(401)
    X, U, costs, prev = sampled_problem(rng)
    model = ref.fit(X, U, costs)
    kls = [ref.kl_divergence(ref.backward(model, prev, eta), prev, model) for eta in np.logspace(-2, 6, 9)]
    assert all(a >= b for a, b in itertools.pairwise(kls))


def _fails(model, prev, eta):
    try:
        ref.backward(model, prev, eta)
    except ref.NotPositiveDefinite:
        return True
    return False


def concave_model(rng, T, n, m, curvature):
    """A model whose stage cost is concave in u (u-block -curvature * I)."""
    base = random_model(rng, T, n, m)
    cost_zz = base.cost_zz.copy()
    cost_zz[:, n:, n:] = -curvature * np.eye(m)
    cost_zz[:, :n, n:] = 0.0
    cost_zz[:, n:, :n] = 0.0
    return ref.RefLocalModel(
        base.F, base.f, base.dyn_cov, cost_zz, base.cost_z, base.final_xx, base.final_x, base.x0_mean, base.x0_cov
    )


def test_solve_eta_stops_at_pd_boundary():
    rng = np.random.default_rng(402)
    T, n, m = 4, 3, 2
    model = concave_model(rng, T, n, m, curvature=5.0)
    prev = random_controller(rng, T, n, m)
    assert _fails(model, prev, 1.0)
    _, eta, kl = ref.solve_eta(model, prev, 1e8)
    assert kl <= 1.1e8
    assert not _fails(model, prev, eta)
    assert _fails(model, prev, eta / 1.02)
    # a small epsilon is still met exactly, above the boundary
    _, eta2, kl2 = ref.solve_eta(model, prev, 0.05)
    assert eta2 > eta and abs(kl2 - 0.05) <= 0.005


def test_solve_eta_never_pd_raises():
    rng = np.random.default_rng(403)
    model = concave_model(rng, 2, 2, 2, curvature=1e22)
    prev = random_controller(rng, 2, 2, 2)
    with pytest.raises(ref.NotPositiveDefinite):
        ref.solve_eta(model, prev, 1.0)
    with pytest.raises(ValueError, match="epsilon"):
        ref.solve_eta(model, prev, -1.0)


def test_update_is_fit_then_solve_eta():
    rng = np.random.default_rng(404)
    X, U, costs, prev = sampled_problem(rng, T=3)
    res = ref.update(X, U, costs, prev, 1.0)
    model = ref.fit(X, U, costs)
    new, eta, kl = ref.solve_eta(model, prev, 1.0)
    assert res.eta == eta and res.kl == kl
    np.testing.assert_array_equal(res.controller.K, new.K)
    np.testing.assert_array_equal(res.model.F, model.F)


def test_act_uses_lower_cholesky_factor():
    rng = np.random.default_rng(405)
    c = random_controller(rng, 2, 3, 2)
    x = rng.standard_normal((5, 3))
    e = rng.standard_normal((5, 2))
    L = np.linalg.cholesky(c.cov[1])
    np.testing.assert_allclose(c.act(1, x, e), x @ c.K[1].T + c.k[1] + e @ L.T)
    np.testing.assert_allclose(c.act(0, x[0]), c.K[0] @ x[0] + c.k[0])
