"""The backward pass against textbook LQR.

For exactly affine dynamics and exactly quadratic costs the KL-regularised backward pass
``ilqg_rs.backward(model, prev, eta)`` minimises ``E[l]/eta - E[log p_old(u|x)] - H(p)``.
As ``eta -> 0`` the old controller's influence vanishes and the gains/offsets must be those of
the finite-horizon discrete Riccati recursion (with affine terms), and the covariance
``Q_uu^-1`` of the surrogate problem is ``eta * Q_uu_lqr^-1`` to leading order. As
``eta -> inf`` the old controller comes back. Everything here is recomputed in NumPy from
textbook formulas (and, for one case, from a brute-force stacked quadratic program).
"""

import numpy as np
import pytest

import ilqg_rs
from problems import random_controller, random_model, spd

# ---------------------------------------------------------------------------------------------
# problems
# ---------------------------------------------------------------------------------------------


def random_problem(seed, n, m, T):
    """A random affine time-varying system with quadratic costs (full Hessian blocks: x-u cross
    terms included) and a random previous controller."""
    rng = np.random.default_rng(seed)
    fields = random_model(rng, T, n, m, noise=0.01)
    model = ilqg_rs.LocalModel(**fields)
    prev = ilqg_rs.LinearGaussian(*random_controller(rng, T, n, m, gain=0.5, floor=0.5))
    arrays = {name: fields[name] for name in ("F", "f", "cost_zz", "cost_z", "final_xx", "final_x")}
    return model, prev, arrays


def riccati(F, f, cost_zz, cost_z, final_xx, final_x):
    """Finite-horizon discrete LQR with affine terms (textbook form).

    Cost sum_t 1/2 z'C z + c'z + 1/2 x_T'C_T x_T + c_T'x_T, x_{t+1} = F_x x + F_u u + f.
    Returns gains K (T,m,n), offsets k (T,m) and the Q_uu (T,m,m) of each step.
    """
    T, n, nm = F.shape
    m = nm - n
    V, v = final_xx.copy(), final_x.copy()
    K = np.zeros((T, m, n))
    k = np.zeros((T, m))
    Quu_all = np.zeros((T, m, m))
    for t in reversed(range(T)):
        Fx, Fu = F[t][:, :n], F[t][:, n:]
        C, c = cost_zz[t], cost_z[t]
        Cxx, Cux, Cuu = C[:n, :n], C[n:, :n], C[n:, n:]
        cx, cu = c[:n], c[n:]
        b = V @ f[t] + v
        Qxx = Cxx + Fx.T @ V @ Fx
        Qux = Cux + Fu.T @ V @ Fx
        Quu = Cuu + Fu.T @ V @ Fu
        qx = cx + Fx.T @ b
        qu = cu + Fu.T @ b
        K[t] = -np.linalg.solve(Quu, Qux)
        k[t] = -np.linalg.solve(Quu, qu)
        Quu_all[t] = Quu
        # Value function: minimise the quadratic Q over u (Schur complement).
        V = Qxx - Qux.T @ np.linalg.solve(Quu, Qux)
        V = 0.5 * (V + V.T)
        v = qx - Qux.T @ np.linalg.solve(Quu, qu)
    return K, k, Quu_all


def stacked_qp_policy(F, f, cost_zz, cost_z, final_xx, final_x, start):
    """Brute force: the optimal first action of the problem starting at step ``start`` as an
    affine function u = K x + k of x_start, from one big quadratic program over all actions."""
    T, n, nm = F.shape
    m = nm - n
    steps = T - start
    dim = n + m * steps + 1  # w = [x_start; u_start..u_{T-1}; 1]
    # x_s = X @ w, tracked as an (n, dim) matrix; u_s = U_s @ w.
    X = np.zeros((n, dim))
    X[:, :n] = np.eye(n)
    H = np.zeros((dim, dim))

    def add_quadratic(Z, C, c):
        # 1/2 z'Cz + c'z with z = Z w, and w[-1] = 1.
        nonlocal H
        H = H + Z.T @ C @ Z
        e = np.zeros(dim)
        e[-1] = 1.0
        lin = Z.T @ c
        H = H + np.outer(lin, e) + np.outer(e, lin)

    for i, t in enumerate(range(start, T)):
        U = np.zeros((m, dim))
        U[:, n + i * m : n + (i + 1) * m] = np.eye(m)
        Z = np.vstack([X, U])
        add_quadratic(Z, cost_zz[t], cost_z[t])
        X = F[t] @ Z
        X[:, -1] += f[t]
    add_quadratic(X, final_xx, final_x)
    u_idx = slice(n, dim - 1)
    Huu = H[u_idx, u_idx]
    Hux = H[u_idx, :n]
    Hu1 = H[u_idx, -1]
    Kall = -np.linalg.solve(Huu, Hux)
    kall = -np.linalg.solve(Huu, Hu1)
    return Kall[:m], kall[:m]


def assert_close(got, expected, rtol):
    got, expected = np.asarray(got), np.asarray(expected)
    assert got.shape == expected.shape
    scale = np.max(np.abs(expected))
    err = np.max(np.abs(got - expected))
    assert err <= rtol * scale, f"max error {err:.3e} > {rtol:.1e} * scale {scale:.3e}"


CASES = [(3, 2, 5, 11), (7, 7, 3, 12)]


# ---------------------------------------------------------------------------------------------
# small eta: LQR
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n,m,T,seed", CASES)
def test_small_eta_gives_riccati_gains_and_offsets(n, m, T, seed):
    model, prev, a = random_problem(seed, n, m, T)
    K_ref, k_ref, _ = riccati(a["F"], a["f"], a["cost_zz"], a["cost_z"], a["final_xx"], a["final_x"])
    new = ilqg_rs.backward(model, prev, 1e-9)
    assert new.K.shape == (T, m, n) and new.k.shape == (T, m) and new.cov.shape == (T, m, m)
    for t in range(T):
        assert_close(new.K[t], K_ref[t], 1e-6)
        assert_close(new.k[t], k_ref[t], 1e-6)


def test_riccati_reference_agrees_with_stacked_qp():
    """Guards the test's own Riccati code with a brute-force QP (independent derivation)."""
    n, m, T, seed = CASES[0]
    _, _, a = random_problem(seed, n, m, T)
    K_ref, k_ref, _ = riccati(a["F"], a["f"], a["cost_zz"], a["cost_z"], a["final_xx"], a["final_x"])
    for start in range(T):
        K_qp, k_qp = stacked_qp_policy(a["F"], a["f"], a["cost_zz"], a["cost_z"], a["final_xx"], a["final_x"], start)
        assert_close(K_ref[start], K_qp, 1e-9)
        assert_close(k_ref[start], k_qp, 1e-9)


def test_small_eta_matches_stacked_qp_directly():
    n, m, T, seed = CASES[0]
    model, prev, a = random_problem(seed, n, m, T)
    new = ilqg_rs.backward(model, prev, 1e-9)
    for start in range(T):
        K_qp, k_qp = stacked_qp_policy(a["F"], a["f"], a["cost_zz"], a["cost_z"], a["final_xx"], a["final_x"], start)
        assert_close(new.K[start], K_qp, 1e-6)
        assert_close(new.k[start], k_qp, 1e-6)


@pytest.mark.parametrize("n,m,T,seed", CASES)
def test_small_eta_covariance_is_eta_times_inverse_quu(n, m, T, seed):
    model, prev, a = random_problem(seed, n, m, T)
    _, _, Quu = riccati(a["F"], a["f"], a["cost_zz"], a["cost_z"], a["final_xx"], a["final_x"])
    eta = 1e-9
    new = ilqg_rs.backward(model, prev, eta)
    for t in range(T):
        assert_close(new.cov[t] / eta, np.linalg.inv(Quu[t]), 1e-6)
        np.testing.assert_array_equal(new.cov[t], new.cov[t].T)


@pytest.mark.parametrize("n,m,T,seed", CASES)
def test_old_controller_influence_vanishes_as_eta_goes_to_zero(n, m, T, seed):
    model, prev, _ = random_problem(seed, n, m, T)
    rng = np.random.default_rng(seed + 100)
    other = ilqg_rs.LinearGaussian(
        rng.standard_normal((T, m, n)),
        3.0 * rng.standard_normal((T, m)),
        np.stack([spd(rng, m, 0.2, 4.0) for _ in range(T)]),
    )
    a = ilqg_rs.backward(model, prev, 1e-9)
    b = ilqg_rs.backward(model, other, 1e-9)
    assert_close(a.K, b.K, 1e-6)
    assert_close(a.k, b.k, 1e-6)


# ---------------------------------------------------------------------------------------------
# any eta: LQR on the surrogate cost l/eta - log p_old(u|x), derived independently
# ---------------------------------------------------------------------------------------------


def surrogate_problem(a, prev, eta):
    """-log N(u; K_old x + k_old, S) = 1/2 (u - K_old x - k_old)' P (u - K_old x - k_old) + const
    expanded into a quadratic in z = [x; u]."""
    K_old, k_old, S = prev.K, prev.k, prev.cov
    T, m, _ = K_old.shape
    C = a["cost_zz"] / eta
    c = a["cost_z"] / eta
    C2 = np.zeros_like(C)
    c2 = np.zeros_like(c)
    for t in range(T):
        P = np.linalg.inv(S[t])
        # residual r = D z - k_old with D = [-K_old, I]
        D = np.hstack([-K_old[t], np.eye(m)])
        C2[t] = C[t] + D.T @ P @ D
        c2[t] = c[t] - D.T @ P @ k_old[t]
    return C2, c2, a["final_xx"] / eta, a["final_x"] / eta


@pytest.mark.parametrize("eta", [0.3, 1.0, 25.0])
@pytest.mark.parametrize("n,m,T,seed", CASES)
def test_backward_is_lqr_on_the_surrogate_cost(n, m, T, seed, eta):
    model, prev, a = random_problem(seed, n, m, T)
    C2, c2, fxx, fx = surrogate_problem(a, prev, eta)
    K_ref, k_ref, Quu = riccati(a["F"], a["f"], C2, c2, fxx, fx)
    new = ilqg_rs.backward(model, prev, eta)
    for t in range(T):
        assert_close(new.K[t], K_ref[t], 1e-8)
        assert_close(new.k[t], k_ref[t], 1e-8)
        # maximum-entropy covariance
        assert_close(new.cov[t], np.linalg.inv(Quu[t]), 1e-8)


# ---------------------------------------------------------------------------------------------
# large eta: the old controller
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n,m,T,seed", CASES)
def test_large_eta_returns_the_old_controller(n, m, T, seed):
    model, prev, _ = random_problem(seed, n, m, T)
    new = ilqg_rs.backward(model, prev, 1e12)
    assert_close(new.K, prev.K, 1e-6)
    assert_close(new.k, prev.k, 1e-6)
    assert_close(new.cov, prev.cov, 1e-6)


# ---------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------


def indefinite_problem():
    n, m, T, seed = CASES[0]
    model, prev, a = random_problem(seed, n, m, T)
    cost_zz = a["cost_zz"].copy()
    cost_zz[1, n:, n:] -= 50.0 * np.eye(m)  # stage 1 strongly concave in u
    model = ilqg_rs.LocalModel(
        a["F"], a["f"], model.dyn_cov, cost_zz, a["cost_z"], a["final_xx"], a["final_x"], model.x0_mean, model.x0_cov
    )
    return model, prev


def test_indefinite_cost_raises_not_positive_definite_with_step_and_eta():
    model, prev = indefinite_problem()
    eta = 1e-6
    with pytest.raises(ilqg_rs.NotPositiveDefinite) as info:
        ilqg_rs.backward(model, prev, eta)
    err = info.value
    assert isinstance(err, ValueError)
    # Steps T-1..2 are PD; the backward pass meets the indefinite stage 1 first.
    assert err.step == 1
    assert err.eta == eta
    # Large eta makes it PD again (the old controller's precision dominates).
    ilqg_rs.backward(model, prev, 1e6)


@pytest.mark.parametrize("eta", [0.0, -1.0, -1e-12, float("nan"), float("inf"), float("-inf")])
def test_invalid_eta_is_a_value_error(eta):
    model, prev, _ = random_problem(11, 3, 2, 5)
    with pytest.raises(ValueError, match="eta") as info:
        ilqg_rs.backward(model, prev, eta)
    assert not isinstance(info.value, ilqg_rs.NotPositiveDefinite)


def test_backward_controller_acts_with_its_triangular_square_root():
    """Controllers from backward() add sqrt_cov @ noise, sqrt_cov = L^-T of Q_uu = L L' (one
    factorisation): an upper-triangular square root of cov, so the action law is N(Kx + k, cov)."""
    model, prev, _ = random_problem(11, 3, 2, 5)
    new = ilqg_rs.backward(model, prev, 1.0)
    rng = np.random.default_rng(5)
    x = rng.standard_normal((4, 3))
    noise = rng.standard_normal((4, 2))
    for t in range(5):
        A = new.sqrt_cov[t]
        np.testing.assert_allclose(A @ A.T, new.cov[t], rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(np.tril(A, -1), 0.0, atol=0.0)  # upper triangular
        expected = x @ new.K[t].T + new.k[t] + noise @ A.T
        np.testing.assert_allclose(new.act(t, x, noise), expected, rtol=1e-10, atol=1e-12)
        # the mean action
        np.testing.assert_allclose(new.act(t, x), x @ new.K[t].T + new.k[t], rtol=1e-12, atol=1e-12)


def test_user_built_controller_acts_with_the_lower_cholesky_factor():
    rng = np.random.default_rng(6)
    T, m, n = 2, 3, 2
    K = rng.standard_normal((T, m, n))
    k = rng.standard_normal((T, m))
    cov = np.stack([spd(rng, m, 0.5) for _ in range(T)])
    c = ilqg_rs.LinearGaussian(K, k, cov)
    x = rng.standard_normal(n)
    e = rng.standard_normal(m)
    for t in range(T):
        np.testing.assert_allclose(c.act(t, x, e), K[t] @ x + k[t] + np.linalg.cholesky(cov[t]) @ e, rtol=1e-12)
