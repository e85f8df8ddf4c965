"""Trajectory KL, state marginals and the eta search.

KL(p_new(tau) || p_old(tau)) under the model's linear-Gaussian dynamics is checked two ways,
both in NumPy: a Monte Carlo estimate (``problems.monte_carlo_kl``: trajectories sampled from
the new controller, averaging log p_new(u|x) - log p_old(u|x)), and the closed-form KL between
the two joint Gaussians of the whole trajectory (x_0, u_0, ..., x_T), written here.
"""

import numpy as np
import pytest

import ilqg_rs
import problems
from problems import monte_carlo_kl, sample_trajectories, spd

T, n, m = 3, 3, 2
N_MC = 200_000


def random_model(rng):
    return ilqg_rs.LocalModel(**problems.random_model(rng, T, n, m))


def random_controller(rng, base=None, spread=0.3):
    """A random controller, or one ``spread`` away from ``base``."""
    if base is None:
        return ilqg_rs.LinearGaussian(*problems.random_controller(rng, T, n, m, gain=0.4, floor=0.5))
    K = base.K + spread * rng.standard_normal((T, m, n))
    k = base.k + spread * rng.standard_normal((T, m))
    cov = np.stack([c @ (np.eye(m) + spread * spd(rng, m, 0.1)) for c in base.cov])
    cov = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
    cov = np.stack([c + 0.05 * np.eye(m) for c in cov])
    return ilqg_rs.LinearGaussian(K, k, cov)


def joint_gaussian(model, ctrl):
    """Mean and covariance of tau = (x_0, u_0, x_1, ..., u_{T-1}, x_T) as a linear map of
    independent standard normals (start, then per step action noise and dynamics noise)."""
    dim_e = n + T * (m + n)
    mean_x = np.array(model.x0_mean, dtype=float)
    Lx = np.zeros((n, dim_e))
    Lx[:, :n] = np.linalg.cholesky(model.x0_cov)
    means, maps = [mean_x], [Lx]
    col = n
    for t in range(T):
        A = np.linalg.cholesky(ctrl.cov[t])
        mean_u = ctrl.K[t] @ mean_x + ctrl.k[t]
        Lu = ctrl.K[t] @ Lx
        Lu[:, col : col + m] += A
        col += m
        W = np.linalg.cholesky(model.dyn_cov[t])
        Fx, Fu = model.F[t][:, :n], model.F[t][:, n:]
        mean_x = Fx @ mean_x + Fu @ mean_u + model.f[t]
        Lx = Fx @ Lx + Fu @ Lu
        Lx[:, col : col + n] += W
        col += n
        means += [mean_u, mean_x]
        maps += [Lu, Lx]
    mu = np.concatenate(means)
    L = np.vstack(maps)
    return mu, L @ L.T


def joint_kl(model, new, old):
    mu1, S1 = joint_gaussian(model, new)
    mu2, S2 = joint_gaussian(model, old)
    d = mu1.size
    S2inv = np.linalg.inv(S2)
    dm = mu2 - mu1
    _, ld1 = np.linalg.slogdet(S1)
    _, ld2 = np.linalg.slogdet(S2)
    return 0.5 * (np.trace(S2inv @ S1) - d + dm @ S2inv @ dm + ld2 - ld1)


# ---------------------------------------------------------------------------------------------
# KL
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_kl_matches_monte_carlo(seed):
    rng = np.random.default_rng(seed)
    model = random_model(rng)
    old = random_controller(rng)
    new = random_controller(rng, base=old)
    kl = ilqg_rs.kl_divergence(new, old, model)
    est, se = monte_carlo_kl(np.random.default_rng(seed + 1000), model, new, old, N_MC)
    assert kl > 0.05  # a non-trivial case
    assert abs(kl - est) <= 4 * se, f"kl {kl} vs Monte Carlo {est} +- {se}"


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_kl_matches_the_joint_gaussian_kl(seed):
    rng = np.random.default_rng(seed)
    model = random_model(rng)
    old = random_controller(rng)
    new = random_controller(rng, base=old, spread=0.5)
    assert ilqg_rs.kl_divergence(new, old, model) == pytest.approx(joint_kl(model, new, old), rel=1e-8)
    # not symmetric: the other direction is another number, also exact
    assert ilqg_rs.kl_divergence(old, new, model) == pytest.approx(joint_kl(model, old, new), rel=1e-8)


def test_kl_of_a_backward_pass_result_matches_the_joint_gaussian_kl():
    rng = np.random.default_rng(7)
    model = random_model(rng)
    old = random_controller(rng)
    for eta in [0.1, 1.0, 10.0]:
        new = ilqg_rs.backward(model, old, eta)
        assert ilqg_rs.kl_divergence(new, old, model) == pytest.approx(joint_kl(model, new, old), rel=1e-7)


def test_kl_of_a_controller_with_itself_is_zero():
    rng = np.random.default_rng(8)
    model = random_model(rng)
    p = random_controller(rng)
    assert ilqg_rs.kl_divergence(p, p, model) == 0.0
    q = ilqg_rs.LinearGaussian(p.K.copy(), p.k.copy(), p.cov.copy())
    assert abs(ilqg_rs.kl_divergence(q, p, model)) < 1e-12


# ---------------------------------------------------------------------------------------------
# state marginals
# ---------------------------------------------------------------------------------------------


def exact_marginals(model, ctrl):
    mu = np.array(model.x0_mean)
    S = np.array(model.x0_cov)
    means, covs = [mu], [S]
    for t in range(T):
        K, k, C = ctrl.K[t], ctrl.k[t], ctrl.cov[t]
        mz = np.concatenate([mu, K @ mu + k])
        Sz = np.block([[S, S @ K.T], [K @ S, K @ S @ K.T + C]])
        mu = model.F[t] @ mz + model.f[t]
        S = model.F[t] @ Sz @ model.F[t].T + model.dyn_cov[t]
        means.append(mu)
        covs.append(S)
    return np.array(means), np.array(covs)


def test_state_marginals_match_monte_carlo():
    rng = np.random.default_rng(11)
    model = random_model(rng)
    ctrl = random_controller(rng)
    means, covs = ilqg_rs.state_marginals(model, ctrl)
    assert means.shape == (T + 1, n) and covs.shape == (T + 1, n, n)
    X, _ = sample_trajectories(np.random.default_rng(12), model, ctrl, N_MC)
    for t in range(T + 1):
        mc_mean = X[:, t].mean(axis=0)
        mc_cov = np.cov(X[:, t].T, bias=True)
        se_mean = np.sqrt(np.diag(covs[t]) / N_MC)
        d = np.diag(covs[t])
        se_cov = np.sqrt((np.outer(d, d) + covs[t] ** 2) / N_MC)
        assert np.all(np.abs(means[t] - mc_mean) <= 4.5 * se_mean), t
        assert np.all(np.abs(covs[t] - mc_cov) <= 4.5 * se_cov), t


def test_state_marginals_match_exact_propagation():
    rng = np.random.default_rng(13)
    model = random_model(rng)
    ctrl = ilqg_rs.backward(model, random_controller(rng), 0.5)
    means, covs = ilqg_rs.state_marginals(model, ctrl)
    ref_means, ref_covs = exact_marginals(model, ctrl)
    np.testing.assert_allclose(means, ref_means, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(covs, ref_covs, rtol=1e-10, atol=1e-12)
    # also the diagonal blocks of the joint trajectory Gaussian
    mu, S = joint_gaussian(model, ctrl)
    for t in range(T + 1):
        i = t * (n + m)
        np.testing.assert_allclose(means[t], mu[i : i + n], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(covs[t], S[i : i + n, i : i + n], rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# solve_eta
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("epsilon", [0.05, 0.5, 5.0])
@pytest.mark.parametrize("seed", [21, 22])
def test_solve_eta_meets_an_active_bound(seed, epsilon):
    rng = np.random.default_rng(seed)
    model = random_model(rng)
    old = random_controller(rng)
    # the bound is active: at the smallest eta the KL is far above epsilon
    assert ilqg_rs.kl_divergence(ilqg_rs.backward(model, old, ilqg_rs.ETA_MIN), old, model) > 10 * epsilon
    ctrl, eta, kl = ilqg_rs.solve_eta(model, old, epsilon)
    assert abs(kl - epsilon) <= 0.1 * epsilon
    assert ilqg_rs.ETA_MIN <= eta <= ilqg_rs.ETA_MAX
    # the returned controller is the backward pass at the returned eta, and kl its KL
    again = ilqg_rs.backward(model, old, eta)
    np.testing.assert_allclose(ctrl.K, again.K, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ctrl.k, again.k, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ctrl.cov, again.cov, rtol=1e-12, atol=1e-15)
    assert kl == pytest.approx(joint_kl(model, ctrl, old), rel=1e-7)


def test_solve_eta_inactive_bound_returns_eta_min():
    rng = np.random.default_rng(31)
    model = random_model(rng)
    old = random_controller(rng)
    kl_min = ilqg_rs.kl_divergence(ilqg_rs.backward(model, old, ilqg_rs.ETA_MIN), old, model)
    epsilon = 2 * kl_min
    _, eta, kl = ilqg_rs.solve_eta(model, old, epsilon)
    assert eta == ilqg_rs.ETA_MIN
    assert kl <= 1.1 * epsilon
    assert kl == pytest.approx(kl_min, rel=1e-12)


def indefinite_model(rng, concavity):
    base = random_model(rng)
    cost_zz = base.cost_zz.copy()
    cost_zz[T - 1][n:, n:] -= concavity * np.eye(m)
    return ilqg_rs.LocalModel(
        base.F, base.f, base.dyn_cov, cost_zz, base.cost_z, base.final_xx, base.final_x, base.x0_mean, base.x0_cov
    )


def test_solve_eta_inactive_bound_returns_the_pd_boundary():
    rng = np.random.default_rng(32)
    model = indefinite_model(rng, 30.0)
    old = random_controller(rng)
    with pytest.raises(ilqg_rs.NotPositiveDefinite):
        ilqg_rs.backward(model, old, ilqg_rs.ETA_MIN)
    _, eta, kl = ilqg_rs.solve_eta(model, old, 1e6)
    assert eta > ilqg_rs.ETA_MIN
    assert kl <= 1.1e6
    ilqg_rs.backward(model, old, eta)  # PD at eta
    with pytest.raises(ilqg_rs.NotPositiveDefinite):  # and not 1 % below it
        ilqg_rs.backward(model, old, eta * 0.99)


def test_pd_boundary_of_a_scalar_problem():
    """x_1 = x_0 + u_0, final cost -x_1^2 (final_xx = -2), old S = 1: Q_uu = -2/eta + 1,
    PD exactly for eta > 2."""
    model = ilqg_rs.LocalModel(
        np.array([[[1.0, 1.0]]]),
        np.zeros((1, 1)),
        np.zeros((1, 1, 1)),
        np.zeros((1, 2, 2)),
        np.zeros((1, 2)),
        np.array([[-2.0]]),
        np.zeros(1),
        np.zeros(1),
        np.zeros((1, 1)),
    )
    old = ilqg_rs.LinearGaussian(np.zeros((1, 1, 1)), np.zeros((1, 1)), np.ones((1, 1, 1)))
    _, eta, kl = ilqg_rs.solve_eta(model, old, 1e9)
    assert 2.0 < eta <= 2.0 * 1.0101
    assert kl <= 1.1e9


def test_kl_decreases_monotonically_in_eta():
    rng = np.random.default_rng(41)
    model = random_model(rng)
    old = random_controller(rng)
    etas = np.logspace(-6, 8, 43)
    kls = np.array([ilqg_rs.kl_divergence(ilqg_rs.backward(model, old, e), old, model) for e in etas])
    assert kls[0] > 10.0 and kls[-1] < 1e-6
    assert np.all(np.diff(kls) <= 1e-12 * kls[:-1] + 1e-14), kls


@pytest.mark.parametrize("epsilon", [0.0, -1.0, float("nan"), float("inf")])
def test_solve_eta_rejects_a_bad_epsilon(epsilon):
    rng = np.random.default_rng(51)
    model = random_model(rng)
    old = random_controller(rng)
    with pytest.raises(ValueError, match="epsilon"):
        ilqg_rs.solve_eta(model, old, epsilon)


def test_controller_model_mismatch_is_a_value_error():
    rng = np.random.default_rng(52)
    model = random_model(rng)
    other = ilqg_rs.LinearGaussian(np.zeros((T + 1, m, n)), np.zeros((T + 1, m)), np.stack([np.eye(m)] * (T + 1)))
    good = random_controller(rng)
    for call in (
        lambda: ilqg_rs.kl_divergence(other, good, model),
        lambda: ilqg_rs.kl_divergence(good, other, model),
        lambda: ilqg_rs.state_marginals(model, other),
        lambda: ilqg_rs.backward(model, other, 1.0),
        lambda: ilqg_rs.solve_eta(model, other, 1.0),
    ):
        with pytest.raises(ValueError):
            call()


def test_kl_and_marginals_with_a_fixed_start_and_noise_free_dynamics():
    """x0_cov = 0 and dyn_cov = 0 (PSD, singular): only the action noise spreads the states."""
    rng = np.random.default_rng(61)
    base = random_model(rng)
    model = ilqg_rs.LocalModel(
        base.F,
        base.f,
        np.zeros((T, n, n)),
        base.cost_zz,
        base.cost_z,
        base.final_xx,
        base.final_x,
        base.x0_mean,
        np.zeros((n, n)),
    )
    old = random_controller(rng)
    new = random_controller(rng, base=old)
    kl = ilqg_rs.kl_divergence(new, old, model)
    est, se = monte_carlo_kl(np.random.default_rng(62), model, new, old, N_MC)
    assert abs(kl - est) <= 4 * se
    means, covs = ilqg_rs.state_marginals(model, new)
    ref_means, ref_covs = exact_marginals(model, new)
    np.testing.assert_allclose(means, ref_means, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(covs, ref_covs, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(covs[0], np.zeros((n, n)))
    np.testing.assert_array_equal(means[0], model.x0_mean)


def test_expected_cost_matches_monte_carlo():
    rng = np.random.default_rng(71)
    model = random_model(rng)
    ctrl = random_controller(rng)
    X, U = sample_trajectories(np.random.default_rng(72), model, ctrl, N_MC)
    total = np.zeros(N_MC)
    for t in range(T):
        z = np.hstack([X[:, t], U[:, t]])
        total += 0.5 * np.einsum("ni,ij,nj->n", z, model.cost_zz[t], z) + z @ model.cost_z[t]
    x = X[:, T]
    total += 0.5 * np.einsum("ni,ij,nj->n", x, model.final_xx, x) + x @ model.final_x
    est, se = total.mean(), total.std() / np.sqrt(N_MC)
    assert abs(ilqg_rs.expected_cost(model, ctrl) - est) <= 4 * se
