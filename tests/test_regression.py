"""ilqg_rs.fit: dynamics and quadratic cost regressions on exact and noisy synthetic data.

Layout of the fitted model: the "state" cost model fits c_t as a quadratic in x_t for t = 1..T;
t = 1..T-1 go to stage t's x block (cost_zz[t][:n, :n], cost_z[t][:n], action blocks 0),
t = T goes to final_xx/final_x, stage 0 is 0. "state_action" fits c_{t+1} as a quadratic in
z_t = [x_t; u_t] into stage t, final cost 0. The linear terms are absolute:
cost_z = g - H xbar, i.e. the model is 1/2 x'Hx + cost_z'x + const.
"""

import numpy as np
import pytest

import ilqg_rs
from problems import spd


def symmetric(rng, k):
    a = rng.standard_normal((k, k))
    return 0.5 * (a + a.T)


def indefinite(rng, k):
    h = symmetric(rng, k) + 0.5 * np.eye(k)
    w = np.linalg.eigvalsh(h)
    assert w.min() < -0.1 and w.max() > 0.1
    return h


def random_states(rng, N, T, n):
    """States with random means and anisotropic, correlated spreads (exercises whitening)."""
    X = np.zeros((N, T + 1, n))
    for t in range(T + 1):
        L = rng.standard_normal((n, n)) * rng.uniform(0.2, 3.0, size=n)
        X[:, t] = rng.standard_normal(n) * 2.0 + rng.standard_normal((N, n)) @ L.T
    return X


def quad(x, H, b, c0):
    return c0 + x @ b + 0.5 * np.einsum("...i,ij,...j->...", x, H, x)


def assert_close(got, expected, rtol, atol=0.0):
    got, expected = np.asarray(got, dtype=float), np.asarray(expected, dtype=float)
    assert got.shape == expected.shape, (got.shape, expected.shape)
    scale = max(np.max(np.abs(expected)), 1.0) if expected.size else 1.0
    err = np.max(np.abs(got - expected)) if expected.size else 0.0
    assert err <= rtol * scale + atol, f"max error {err:.3e} > {rtol:.1e} * {scale:.3e} + {atol:.1e}"


def nearest_psd(h):
    w, v = np.linalg.eigh(0.5 * (h + h.T))
    return (v * np.maximum(w, 0.0)) @ v.T


# ---------------------------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------------------------


def linear_system_batch(seed, N, T, n, m, noise_cov=None):
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.3 * rng.standard_normal((T, n, n))
    B = rng.standard_normal((T, n, m))
    c = rng.standard_normal((T, n))
    X = np.zeros((N, T + 1, n))
    U = np.zeros((N, T, m))
    X[:, 0] = rng.standard_normal(n) + 0.5 * rng.standard_normal((N, n))
    for t in range(T):
        U[:, t] = rng.standard_normal(m) + rng.standard_normal((N, m))
        X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ B[t].T + c[t]
        if noise_cov is not None:
            X[:, t + 1] += rng.multivariate_normal(np.zeros(n), noise_cov, size=N)
    costs = rng.standard_normal((N, T + 1))
    return X, U, costs, np.concatenate([A, B], axis=2), c


# The ridge is relative (ridge * diag(Zc'Zc)): its bias is about ridge times the conditioning.
@pytest.mark.parametrize("ridge,rtol", [(0.0, 1e-9), (1e-6, 1e-5)])
def test_fit_recovers_exact_linear_dynamics(ridge, rtol):
    N, T, n, m = 30, 3, 3, 2
    X, U, costs, F_true, f_true = linear_system_batch(1, N, T, n, m)
    model = ilqg_rs.fit(X, U, costs, ridge=ridge)
    assert model.F.shape == (T, n, n + m)
    assert model.f.shape == (T, n)
    assert model.dyn_cov.shape == (T, n, n)
    assert_close(model.F, F_true, rtol)
    assert_close(model.f, f_true, rtol)
    assert np.max(np.abs(model.dyn_cov)) < 1e-10
    # x0 statistics: the mean and the covariance divided by N
    assert_close(model.x0_mean, X[:, 0].mean(axis=0), 1e-12)
    assert_close(model.x0_cov, np.cov(X[:, 0].T, bias=True), 1e-10)


def test_residual_covariance_equals_the_noise_covariance_on_a_large_sample():
    N, T, n, m = 20000, 2, 2, 1
    W = np.array([[0.04, 0.015], [0.015, 0.09]])
    X, U, costs, F_true, f_true = linear_system_batch(2, N, T, n, m, noise_cov=W)
    model = ilqg_rs.fit(X, U, costs)
    # Standard error of a sample covariance entry: sqrt((W_ii W_jj + W_ij^2) / N).
    se = np.sqrt((np.outer(np.diag(W), np.diag(W)) + W**2) / N)
    for t in range(T):
        err = np.abs(model.dyn_cov[t] - W)
        assert np.all(err <= 5 * se + (n + m + 1) / N * np.abs(W)), (model.dyn_cov[t], W)
        np.testing.assert_array_equal(model.dyn_cov[t], model.dyn_cov[t].T)
    # and the dynamics themselves are estimated to sampling precision
    assert_close(model.F, F_true, 0.02)
    assert_close(model.f, f_true, 0.02)


def test_residual_covariance_formula_on_a_small_noisy_sample():
    """dyn_cov_t = R'R/N with R the least-squares residual (ridge 0), computed here with lstsq."""
    N, T, n, m = 25, 2, 3, 2
    W = 0.1 * np.eye(n)
    X, U, costs, _, _ = linear_system_batch(3, N, T, n, m, noise_cov=W)
    model = ilqg_rs.fit(X, U, costs, ridge=0.0)
    for t in range(T):
        Z = np.hstack([X[:, t], U[:, t], np.ones((N, 1))])
        coef, *_ = np.linalg.lstsq(Z, X[:, t + 1], rcond=None)
        R = X[:, t + 1] - Z @ coef
        assert_close(model.F[t], coef[:-1].T, 1e-9)
        assert_close(model.f[t], coef[-1], 1e-9)
        assert_close(model.dyn_cov[t], R.T @ R / N, 1e-9)


# ---------------------------------------------------------------------------------------------
# "state" cost model
# ---------------------------------------------------------------------------------------------


def exact_state_cost_batch(seed, N, T, n, m, hessians):
    rng = np.random.default_rng(seed)
    X = random_states(rng, N, T, n)
    U = rng.standard_normal((N, T, m))
    b = rng.standard_normal((T + 1, n))
    c0 = rng.standard_normal(T + 1)
    costs = np.zeros((N, T + 1))
    costs[:, 0] = 123.0  # column 0 carries no information
    for t in range(1, T + 1):
        costs[:, t] = quad(X[:, t], hessians[t], b[t], c0[t])
    return X, U, costs, b


@pytest.mark.parametrize("N", [40, 60])
def test_state_cost_fit_recovers_an_exact_quadratic_layout(N):
    n, m, T = 7, 7, 3
    rng = np.random.default_rng(10 + N)
    hessians = [None] + [indefinite(rng, n) for _ in range(T)]
    X, U, costs, b = exact_state_cost_batch(N, N, T, n, m, hessians)
    model = ilqg_rs.fit(X, U, costs, cost_model="state", ridge=0.0, psd=False)
    assert model.cost_zz.shape == (T, n + m, n + m)
    assert model.cost_z.shape == (T, n + m)
    assert model.final_xx.shape == (n, n) and model.final_x.shape == (n,)
    # stage 0 carries nothing
    assert np.all(model.cost_zz[0] == 0) and np.all(model.cost_z[0] == 0)
    for t in range(1, T):
        assert_close(model.cost_zz[t][:n, :n], hessians[t], 1e-7)
        assert_close(model.cost_z[t][:n], b[t], 1e-7)
        assert np.all(model.cost_zz[t][n:, :] == 0) and np.all(model.cost_zz[t][:, n:] == 0)
        assert np.all(model.cost_z[t][n:] == 0)
    assert_close(model.final_xx, hessians[T], 1e-7)
    assert_close(model.final_x, b[T], 1e-7)
    assert model.cost_r2.shape == (T,) and model.cost_rmse.shape == (T,)
    assert np.all(model.cost_r2 > 1 - 1e-10)
    assert np.all(model.cost_rmse < 1e-8 * np.abs(costs).max())


def spec_quad_fit(x, c, lam):
    """The core's quadratic cost fit with a fixed ridge, written out in NumPy: whiten, quadratic
    features, centred ridge regression, back to x coordinates. Returns (H, g, xbar)."""
    N, _ = x.shape
    xbar = x.mean(axis=0)
    xc = x - xbar
    w, V = np.linalg.eigh(xc.T @ xc / N)
    kept = w > 1e-10 * w.max()
    A = (V[:, kept] / np.sqrt(w[kept])).T
    W = xc @ A.T
    r = W.shape[1]
    cols = [W[:, i] for i in range(r)]
    for i in range(r):
        for j in range(i, r):
            cols.append(0.5 * W[:, i] ** 2 if i == j else W[:, i] * W[:, j])
    Phi = np.stack(cols, axis=1)
    Phi_c = Phi - Phi.mean(axis=0)
    cc = c - c.mean()
    beta = np.linalg.solve(Phi_c.T @ Phi_c + lam * np.eye(Phi.shape[1]), Phi_c.T @ cc)
    Hw = np.zeros((r, r))
    q = r
    for i in range(r):
        for j in range(i, r):
            Hw[i, j] = Hw[j, i] = beta[q]
            q += 1
    H = A.T @ Hw @ A
    return 0.5 * (H + H.T), A.T @ beta[:r], xbar


def test_state_cost_fit_with_the_default_ridge_follows_the_spec():
    n, m, T, N = 7, 2, 2, 40
    rng = np.random.default_rng(20)
    hessians = [None] + [indefinite(rng, n) for _ in range(T)]
    X, U, costs, b = exact_state_cost_batch(21, N, T, n, m, hessians)
    model = ilqg_rs.fit(X, U, costs, psd=False)  # ridge = 1e-6 in whitened coordinates
    for t, (H_fit, lin_fit) in {
        1: (model.cost_zz[1][:n, :n], model.cost_z[1][:n]),
        T: (model.final_xx, model.final_x),
    }.items():
        H, g, xbar = spec_quad_fit(X[:, t], costs[:, t], 1e-6)
        assert_close(H_fit, H, 1e-7)
        assert_close(lin_fit, g - H @ xbar, 1e-7)
        # and the ridge bias is small
        assert_close(H_fit, hessians[t], 1e-2)
    # with more samples the bias all but disappears
    X, U, costs, b = exact_state_cost_batch(22, 200, T, n, m, hessians)
    model = ilqg_rs.fit(X, U, costs, psd=False)
    assert_close(model.final_xx, hessians[T], 1e-4)
    assert_close(model.final_x, b[T], 1e-4)


def test_psd_projection_is_the_nearest_psd_matrix():
    n, m, T, N = 7, 3, 2, 60
    rng = np.random.default_rng(30)
    hessians = [None] + [indefinite(rng, n) for _ in range(T)]
    X, U, costs, b = exact_state_cost_batch(31, N, T, n, m, hessians)
    model = ilqg_rs.fit(X, U, costs, ridge=0.0, psd=True)
    for t, (H_fit, lin_fit) in {
        1: (model.cost_zz[1][:n, :n], model.cost_z[1][:n]),
        T: (model.final_xx, model.final_x),
    }.items():
        H_psd = nearest_psd(hessians[t])
        assert_close(H_fit, H_psd, 1e-7)
        assert np.linalg.eigvalsh(H_fit).min() > -1e-9
        # absolute linear term: gradient at xbar minus the (projected) H times xbar
        xbar = X[:, t].mean(axis=0)
        g = b[t] + hessians[t] @ xbar
        assert_close(lin_fit, g - H_psd @ xbar, 1e-6)
    # a PSD Hessian is left as it is
    pos = [None] + [spd(rng, n, 0.5) for _ in range(T)]
    X, U, costs, b = exact_state_cost_batch(32, N, T, n, m, pos)
    model = ilqg_rs.fit(X, U, costs, ridge=0.0, psd=True)
    assert_close(model.final_xx, pos[T], 1e-7)
    assert_close(model.final_x, b[T], 1e-7)


def test_psd_projection_differs_from_unprojected_fit():
    """psd must actually do something on an indefinite Hessian (guards the test above)."""
    n, m, T, N = 7, 3, 1, 40
    rng = np.random.default_rng(40)
    hessians = [None, indefinite(rng, n)]
    X, U, costs, _ = exact_state_cost_batch(41, N, T, n, m, hessians)
    a = ilqg_rs.fit(X, U, costs, ridge=0.0, psd=True).final_xx
    b = ilqg_rs.fit(X, U, costs, ridge=0.0, psd=False).final_xx
    assert np.max(np.abs(a - b)) > 0.05


def test_cost_r2_is_below_one_on_noisy_costs():
    n, m, T, N = 3, 2, 2, 200
    rng = np.random.default_rng(50)
    hessians = [None] + [spd(rng, n, 0.5) for _ in range(T)]
    X, U, costs, _ = exact_state_cost_batch(51, N, T, n, m, hessians)
    clean = ilqg_rs.fit(X, U, costs)
    assert np.all(clean.cost_r2 > 1 - 1e-9)
    noisy_costs = costs + rng.standard_normal(costs.shape) * costs[:, 1:].std()
    noisy = ilqg_rs.fit(X, U, noisy_costs)
    assert np.all(noisy.cost_r2 < 0.9) and np.all(noisy.cost_r2 > 0.0)
    # rmse: sqrt(mean resid^2) of an ordinary least-squares fit with the same features
    for t in range(1, T + 1):
        x = X[:, t]
        iu = np.triu_indices(n)
        feats = np.hstack([np.ones((N, 1)), x, (x[:, :, None] * x[:, None, :])[:, iu[0], iu[1]]])
        coef, *_ = np.linalg.lstsq(feats, noisy_costs[:, t], rcond=None)
        resid = noisy_costs[:, t] - feats @ coef
        rmse = np.sqrt(np.mean(resid**2))
        ss_tot = np.sum((noisy_costs[:, t] - noisy_costs[:, t].mean()) ** 2)
        assert noisy.cost_rmse[t - 1] == pytest.approx(rmse, rel=1e-4)
        assert noisy.cost_r2[t - 1] == pytest.approx(1 - np.sum(resid**2) / ss_tot, rel=1e-4)


# ---------------------------------------------------------------------------------------------
# "state_action" cost model
# ---------------------------------------------------------------------------------------------


def test_state_action_fit_recovers_an_exact_quadratic_in_z():
    n, m, T, N = 3, 2, 2, 80
    rng = np.random.default_rng(60)
    X = random_states(rng, N, T, n)
    U = rng.standard_normal((N, T, m)) * 1.5 + rng.standard_normal(m)
    H = [symmetric(rng, n + m) + 2 * np.eye(n + m) for _ in range(T)]
    bz = rng.standard_normal((T, n + m))
    costs = np.zeros((N, T + 1))
    costs[:, 0] = 5.0
    for t in range(T):
        z = np.hstack([X[:, t], U[:, t]])
        costs[:, t + 1] = quad(z, H[t], bz[t], 1.0 + t)
    model = ilqg_rs.fit(X, U, costs, cost_model="state_action", psd=False)
    for t in range(T):
        assert_close(model.cost_zz[t], H[t], 1e-4)
        assert_close(model.cost_z[t], bz[t], 1e-4)
    assert np.all(model.final_xx == 0) and np.all(model.final_x == 0)
    assert np.all(model.cost_r2 > 1 - 1e-8)


# ---------------------------------------------------------------------------------------------
# zero-variance directions
# ---------------------------------------------------------------------------------------------


def test_fixed_start_state_is_handled():
    N, T, n, m = 40, 2, 3, 3
    rng = np.random.default_rng(70)
    A = np.eye(n) + 0.2 * rng.standard_normal((T, n, n))
    B = rng.standard_normal((T, n, m))
    c = rng.standard_normal((T, n))
    x0 = np.array([0.5, -1.0, 2.0])
    X = np.zeros((N, T + 1, n))
    U = rng.standard_normal((N, T, m))
    X[:, 0] = x0
    for t in range(T):
        X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ B[t].T + c[t]
    H = spd(rng, n, 0.5)
    costs = np.zeros((N, T + 1))
    for t in range(T + 1):
        costs[:, t] = quad(X[:, t], H, np.zeros(n), 0.0)
    model = ilqg_rs.fit(X, U, costs, ridge=1e-6)
    for arr in (model.F, model.f, model.dyn_cov, model.cost_zz, model.cost_z, model.final_xx, model.final_x):
        assert np.all(np.isfinite(arr))
    np.testing.assert_array_equal(model.x0_mean, x0)
    np.testing.assert_array_equal(model.x0_cov, np.zeros((n, n)))
    # t = 0: x_0 has no variance; its columns are dropped, coefficients 0,
    # the action part is exact and the offset absorbs A_0 x0 + c_0.
    assert np.max(np.abs(model.F[0][:, :n])) < 1e-12
    assert_close(model.F[0][:, n:], B[0], 1e-5)
    assert_close(model.f[0], A[0] @ x0 + c[0] + (B[0] - model.F[0][:, n:]) @ U[:, 0].mean(axis=0), 1e-5)
    pred = X[:, 0] @ model.F[0][:, :n].T + U[:, 0] @ model.F[0][:, n:].T + model.f[0]
    assert_close(pred, X[:, 1], 1e-5)
    assert_close(model.F[1], np.concatenate([A[1], B[1]], axis=1), 1e-5)
    assert_close(model.final_xx, H, 1e-5)


def test_a_joint_held_constant_is_dropped_from_the_cost_fit():
    n, m, T, N = 7, 7, 2, 40
    held, value = 2, 5.0
    rng = np.random.default_rng(80)
    X = random_states(rng, N, T, n)
    X[:, :, held] = value
    U = rng.standard_normal((N, T, m))
    U[:, :, held] = value
    H = [None] + [symmetric(rng, n) for _ in range(T)]
    b = rng.standard_normal((T + 1, n))
    costs = np.zeros((N, T + 1))
    for t in range(1, T + 1):
        costs[:, t] = quad(X[:, t], H[t], b[t], 0.3)
    model = ilqg_rs.fit(X, U, costs, ridge=0.0, psd=False)
    keep = [i for i in range(n) if i != held]
    for t, (H_fit, lin_fit) in {
        1: (model.cost_zz[1][:n, :n], model.cost_z[1][:n]),
        T: (model.final_xx, model.final_x),
    }.items():
        assert np.all(np.isfinite(H_fit)) and np.all(np.isfinite(lin_fit))
        # the held joint's row and column carry nothing
        assert np.max(np.abs(H_fit[held])) < 1e-9 and np.max(np.abs(H_fit[:, held])) < 1e-9
        assert abs(lin_fit[held]) < 1e-8
        # the rest is exact: H restricted, linear term with the held joint folded in
        assert_close(H_fit[np.ix_(keep, keep)], H[t][np.ix_(keep, keep)], 1e-7)
        assert_close(lin_fit[keep], b[t][keep] + H[t][keep, held] * value, 1e-7)
        # on the samples the model equals the cost up to a constant
        diff = quad(X[:, t], H_fit, lin_fit, 0.0) - costs[:, t]
        assert np.std(diff) < 1e-7 * np.abs(costs[:, t]).max()
    assert np.all(model.cost_r2 > 1 - 1e-10)
    # dynamics at a held joint: no NaN, prediction exact for the held coordinate
    assert np.all(np.isfinite(model.F)) and np.all(np.isfinite(model.dyn_cov))


def test_held_joint_lowers_the_sample_requirement():
    """With one of 7 joints held constant, r = 6 directions vary: 1 + 6 + 21 = 28 samples do."""
    n, m, T, N = 7, 7, 1, 30
    rng = np.random.default_rng(90)
    X = random_states(rng, N, T, n)
    X[:, :, 4] = -1.0
    U = rng.standard_normal((N, T, m))
    H = spd(rng, n, 0.5)
    costs = np.stack([quad(X[:, t], H, np.zeros(n), 0.0) for t in range(T + 1)], axis=1)
    model = ilqg_rs.fit(X, U, costs, ridge=0.0, psd=False)
    keep = [i for i in range(n) if i != 4]
    assert_close(model.final_xx[np.ix_(keep, keep)], H[np.ix_(keep, keep)], 1e-7)
    # all 7 varying: 36 needed, 30 is too few
    X2 = random_states(rng, N, T, n)
    with pytest.raises(ValueError, match="samples"):
        ilqg_rs.fit(X2, U, costs)


def test_constant_cost_gives_a_zero_model_and_r2_one():
    n, m, T, N = 3, 2, 2, 30
    rng = np.random.default_rng(100)
    X = random_states(rng, N, T, n)
    U = rng.standard_normal((N, T, m))
    costs = np.full((N, T + 1), 7.0)
    model = ilqg_rs.fit(X, U, costs)
    assert np.max(np.abs(model.final_xx)) < 1e-9 and np.max(np.abs(model.final_x)) < 1e-9
    assert np.max(np.abs(model.cost_zz)) < 1e-9 and np.max(np.abs(model.cost_z)) < 1e-9
    np.testing.assert_allclose(model.cost_r2, 1.0)


def test_all_states_identical_is_handled():
    """No direction varies at all: nothing to fit, but no NaN and no panic."""
    n, m, T, N = 3, 2, 1, 10
    X = np.ones((N, T + 1, n))
    U = np.random.default_rng(110).standard_normal((N, T, m))
    costs = np.full((N, T + 1), 2.0)
    model = ilqg_rs.fit(X, U, costs)
    for arr in (model.F, model.f, model.dyn_cov, model.final_xx, model.final_x):
        assert np.all(np.isfinite(arr))
    np.testing.assert_array_equal(model.final_xx, np.zeros((n, n)))


def test_state_action_fit_with_a_fixed_start_and_few_samples_stays_finite():
    """n = m = 7, N = 40: 119 features from 40 samples (GCV ridge), x_0 fixed."""
    n, m, T, N = 7, 7, 2, 40
    rng = np.random.default_rng(120)
    X = random_states(rng, N, T, n)
    X[:, 0] = 1.5
    U = rng.standard_normal((N, T, m))
    costs = np.sum((X - 2.0) ** 2, axis=2)
    for psd in (True, False):
        model = ilqg_rs.fit(X, U, costs, cost_model="state_action", psd=psd)
        for arr in (model.cost_zz, model.cost_z, model.F, model.f, model.dyn_cov):
            assert np.all(np.isfinite(arr))
        # at t = 0 the state part does not vary: its blocks are zero
        assert np.max(np.abs(model.cost_zz[0][:n, :])) < 1e-9
        if psd:
            for t in range(T):
                assert np.linalg.eigvalsh(model.cost_zz[t]).min() > -1e-9
        assert np.all(model.final_xx == 0)


def test_fitted_model_pickles_with_its_fit_quality():
    import pickle

    n, m, T, N = 3, 2, 2, 30
    rng = np.random.default_rng(130)
    X = random_states(rng, N, T, n)
    U = rng.standard_normal((N, T, m))
    costs = rng.standard_normal((N, T + 1))
    model = ilqg_rs.fit(X, U, costs)
    clone = pickle.loads(pickle.dumps(model))
    assert clone == model
    np.testing.assert_array_equal(clone.cost_r2, model.cost_r2)
    np.testing.assert_array_equal(clone.cost_rmse, model.cost_rmse)
