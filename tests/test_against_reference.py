"""The Rust core (``ilqg_rs``) against the NumPy reference (``ilqg_rs.reference``).

Both follow the same written conventions, so on the same inputs they must agree to rounding:
fit outputs, backward outputs, KL and solve_eta to a relative 1e-8 of each array's scale
(eta to 1e-6). The problems are seeded random ones at the paper's size (n = m = 7, N = 40)
and T in {1, 3, 10}: noisy samples of a random linear-Gaussian system under a random
linear-Gaussian controller, with a quadratic-plus-noise cost, and the kinematic arm's shape
(``problems.kinematic_problem``).
"""

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs import reference as ref
from problems import MODEL_FIELDS, kinematic_problem, random_controller, spd

N, n, m = 40, 7, 7
HORIZONS = [1, 3, 10]
RTOL = 1e-8


# ----------------------------------------------------------------------------------------
# problems and conversions
# ----------------------------------------------------------------------------------------


def make_problem(T, seed, random_start=False, noise=0.05):
    """Samples (states (N,T+1,n), actions (N,T,m), costs (N,T+1)) and the controller
    ``prev`` (a RefLinearGaussian) that produced them."""
    rng = np.random.default_rng(1000 * T + seed)
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = 0.5 * rng.standard_normal((n, m))
    c = 0.1 * rng.standard_normal(n)
    prev = ref.RefLinearGaussian(*random_controller(rng, T, n, m, gain=0.1, floor=0.2, cov_scale=0.5))
    X = np.zeros((N, T + 1, n))
    U = np.zeros((N, T, m))
    X[:, 0] = rng.standard_normal(n)
    if random_start:
        X[:, 0] += 0.3 * rng.standard_normal((N, n))
    for t in range(T):
        U[:, t] = prev.act(t, X[:, t], rng.standard_normal((N, m)))
        X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T + c + noise * rng.standard_normal((N, n))
    target = rng.standard_normal(n)
    Wc = spd(rng, n, 0.2)
    dx = X - target
    costs = np.einsum("nti,ij,ntj->nt", dx, Wc, dx) + noise * rng.standard_normal((N, T + 1))
    return X, U, costs, prev


def rust_lg(c):
    return ilqg_rs.LinearGaussian(c.K, c.k, c.cov)


def ref_lg(c):
    return ref.RefLinearGaussian(np.asarray(c.K), np.asarray(c.k), np.asarray(c.cov))


def rust_model(mo):
    return ilqg_rs.LocalModel(*(getattr(mo, name) for name in MODEL_FIELDS))


def close(actual, desired, rtol=RTOL, what=""):
    """Elementwise agreement to ``rtol`` relative to each entry, with an absolute floor of
    ``rtol`` times the array's largest magnitude (entries near zero are rounding noise)."""
    actual = np.asarray(actual, dtype=float)
    desired = np.asarray(desired, dtype=float)
    assert actual.shape == desired.shape, (what, actual.shape, desired.shape)
    scale = max(float(np.max(np.abs(desired))) if desired.size else 0.0, 1e-300)
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=rtol * scale, err_msg=what)


def close_lg(rust, refc, rtol=RTOL, what=""):
    close(rust.K, refc.K, rtol, f"{what} K")
    close(rust.k, refc.k, rtol, f"{what} k")
    close(rust.cov, refc.cov, rtol, f"{what} cov")


# ----------------------------------------------------------------------------------------
# fit
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("T", HORIZONS)
@pytest.mark.parametrize("psd", [True, False])
@pytest.mark.parametrize("random_start", [False, True])
def test_fit_state_agrees(T, psd, random_start):
    X, U, costs, _ = make_problem(T, seed=1, random_start=random_start)
    got = ilqg_rs.fit(X, U, costs, cost_model="state", ridge=1e-6, psd=psd)
    want = ref.fit(X, U, costs, cost_model="state", ridge=1e-6, psd=psd)
    for name in MODEL_FIELDS:
        close(getattr(got, name), getattr(want, name), what=name)
    for name in ("cost_r2", "cost_rmse"):
        if hasattr(got, name):
            close(getattr(got, name), getattr(want, name), what=name)


@pytest.mark.parametrize("T", HORIZONS)
def test_fit_state_action_agrees(T):
    # 119 features from 40 samples: the GCV-chosen ridge does the work
    X, U, costs, _ = make_problem(T, seed=2)
    got = ilqg_rs.fit(X, U, costs, cost_model="state_action")
    want = ref.fit(X, U, costs, cost_model="state_action")
    for name in MODEL_FIELDS:
        close(getattr(got, name), getattr(want, name), what=name)
    for name in ("cost_r2", "cost_rmse"):
        if hasattr(got, name):
            close(getattr(got, name), getattr(want, name), what=name)


@pytest.mark.parametrize("ridge", [0.0, 1e-3, 1.0])
def test_fit_ridge_agrees(ridge):
    # random start: ridge = 0 leaves a regular Gram matrix (a fixed x_0 would make it singular)
    X, U, costs, _ = make_problem(3, seed=3, random_start=True)
    got = ilqg_rs.fit(X, U, costs, ridge=ridge)
    want = ref.fit(X, U, costs, ridge=ridge)
    for name in MODEL_FIELDS:
        close(getattr(got, name), getattr(want, name), what=name)


# ----------------------------------------------------------------------------------------
# backward, KL, solve_eta on the same model
# ----------------------------------------------------------------------------------------


def fitted(T, seed, psd=True):
    X, U, costs, prev = make_problem(T, seed)
    model = ref.fit(X, U, costs, psd=psd)
    return model, prev


def backward_both(model, prev, eta):
    """(rust result or exception type, reference result or exception type)."""
    out = []
    for call in (
        lambda: ilqg_rs.backward(rust_model(model), rust_lg(prev), eta),
        lambda: ref.backward(model, prev, eta),
    ):
        try:
            out.append(call())
        except (ilqg_rs.NotPositiveDefinite, ref.NotPositiveDefinite) as exc:
            out.append(type(exc))
    return out


@pytest.mark.parametrize("T", HORIZONS)
@pytest.mark.parametrize("eta", [1e-3, 0.1, 1.0, 10.0, 1e3, 1e6])
def test_backward_agrees(T, eta):
    model, prev = fitted(T, seed=4)
    got, want = backward_both(model, prev, eta)
    if isinstance(want, type):
        assert got is ilqg_rs.NotPositiveDefinite, f"reference raised, Rust returned {got}"
        return
    assert not isinstance(got, type), "Rust raised NotPositiveDefinite, reference did not"
    close_lg(got, want, what=f"backward eta={eta}")


@pytest.mark.parametrize("T", HORIZONS)
def test_backward_indefinite_cost_same_pd_verdict(T):
    # psd=False keeps the fitted indefinite curvature: small eta must fail on both sides
    model, prev = fitted(T, seed=5, psd=False)
    for eta in np.logspace(-6, 4, 21):
        got, want = backward_both(model, prev, float(eta))
        if isinstance(want, type):
            assert got is ilqg_rs.NotPositiveDefinite, f"eta={eta}: only the reference raised"
        else:
            assert not isinstance(got, type), f"eta={eta}: only Rust raised"
            close_lg(got, want, what=f"backward eta={eta}")


@pytest.mark.parametrize("T", [1, 3])
def test_singular_dynamics_fit_is_minimum_norm(T):
    # fixed start and no ridge: the x_0 columns of the Gram matrix vanish (to rounding);
    # both sides return the minimum-norm solution, F_x = 0 at t = 0
    X, U, costs, _ = make_problem(T, seed=3)
    got = ilqg_rs.fit(X, U, costs, ridge=0.0)
    want = ref.fit(X, U, costs, ridge=0.0)
    assert np.max(np.abs(got.F[0][:, :n])) < 1e-12
    for name in MODEL_FIELDS:
        close(getattr(got, name), getattr(want, name), what=name)


@pytest.mark.parametrize("bad", ["nan", "shape"])
def test_bad_input_is_value_error(bad):
    X, U, costs, _ = make_problem(3, seed=12)
    if bad == "nan":
        costs = costs.copy()
        costs[0, 1] = np.nan
    else:
        costs = costs[:, :-1]
    with pytest.raises(ValueError, match="costs"):
        ilqg_rs.fit(X, U, costs)
    with pytest.raises(ValueError, match="costs"):
        ref.fit(X, U, costs)


def test_not_positive_definite_is_value_error():
    assert issubclass(ilqg_rs.NotPositiveDefinite, ValueError)
    T = 2
    model, prev = fitted(T, seed=6)
    cost_zz = model.cost_zz.copy()
    cost_zz[:, n:, n:] -= 10.0 * np.eye(m)
    concave = ref.RefLocalModel(
        model.F,
        model.f,
        model.dyn_cov,
        cost_zz,
        model.cost_z,
        model.final_xx,
        model.final_x,
        model.x0_mean,
        model.x0_cov,
    )
    with pytest.raises(ilqg_rs.NotPositiveDefinite):
        ilqg_rs.backward(rust_model(concave), rust_lg(prev), 1e-3)
    with pytest.raises(ref.NotPositiveDefinite):
        ref.backward(concave, prev, 1e-3)


@pytest.mark.parametrize("T", HORIZONS)
@pytest.mark.parametrize("eta", [0.3, 30.0, 3e4])
def test_kl_agrees(T, eta):
    model, prev = fitted(T, seed=7)
    new = ref.backward(model, prev, eta)
    want = ref.kl_divergence(new, prev, model)
    got = ilqg_rs.kl_divergence(rust_lg(new), rust_lg(prev), rust_model(model))
    assert isinstance(got, float)
    assert got == pytest.approx(want, rel=RTOL, abs=1e-14)


@pytest.mark.parametrize("T", HORIZONS)
def test_kl_agrees_random_controllers_and_random_start(T):
    X, U, costs, prev = make_problem(T, seed=8, random_start=True)
    model = ref.fit(X, U, costs)
    rng = np.random.default_rng(T)
    new = ref.RefLinearGaussian(
        prev.K + 0.1 * rng.standard_normal(prev.K.shape),
        prev.k + rng.standard_normal(prev.k.shape),
        np.stack([spd(rng, m, 0.2) for _ in range(T)]),
    )
    want = ref.kl_divergence(new, prev, model)
    got = ilqg_rs.kl_divergence(rust_lg(new), rust_lg(prev), rust_model(model))
    assert got == pytest.approx(want, rel=RTOL)


@pytest.mark.parametrize("T", HORIZONS)
def test_one_paper_update_agrees(T):
    """The benchmarked work: fit then solve_eta, each side on its own outputs."""
    X, U, costs, prev = make_problem(T, seed=11)
    model_r = ilqg_rs.fit(X, U, costs)
    new_r, eta_r, kl_r = ilqg_rs.solve_eta(model_r, rust_lg(prev), 10.0)
    res = ref.update(X, U, costs, prev, 10.0)
    assert eta_r == pytest.approx(res.eta, rel=1e-6)
    assert kl_r == pytest.approx(res.kl, rel=RTOL)
    close_lg(new_r, res.controller, what="update")


def kinematic(T, seed):
    """``problems.kinematic_problem`` fitted by the reference, with the "no move" controller
    (K = 0, k = x0, cov = I) that explored it: at small eta Q_uu has a condition number of
    ~1e10, which tests the numerics of both backward passes."""
    X, U, costs, x0 = kinematic_problem(T, seed, N=N, n=n)
    prev = ref.RefLinearGaussian(np.zeros((T, m, n)), np.tile(x0, (T, 1)), np.tile(np.eye(m), (T, 1, 1)))
    return ref.fit(X, U, costs), prev


def solve_eta_problem(kind, T):
    """The model and previous controller of a solve_eta comparison."""
    if kind == "fitted":
        return fitted(T, seed=9)
    if kind == "indefinite":  # the fitted cost keeps its negative curvature: the PD boundary search runs
        return fitted(T, seed=10, psd=False)
    return kinematic(T, seed=20 + T)


SOLVE_ETA_CASES = (
    [("fitted", epsilon) for epsilon in (0.1, 1.0, 10.0, 100.0, 1e4)]
    + [("indefinite", epsilon) for epsilon in (0.1, 1e3)]
    + [("kinematic", epsilon) for epsilon in (1.0, 10.0, 100.0)]
)


@pytest.mark.parametrize("T", HORIZONS)
@pytest.mark.parametrize("kind,epsilon", SOLVE_ETA_CASES)
def test_solve_eta_agrees(T, kind, epsilon):
    model, prev = solve_eta_problem(kind, T)
    new_r, eta_r, kl_r = ilqg_rs.solve_eta(rust_model(model), rust_lg(prev), epsilon)
    new_p, eta_p, kl_p = ref.solve_eta(model, prev, epsilon)
    assert eta_r == pytest.approx(eta_p, rel=1e-6)
    assert kl_r == pytest.approx(kl_p, rel=RTOL, abs=1e-14)
    close_lg(new_r, new_p, what=f"solve_eta {kind} eps={epsilon}")


@pytest.mark.parametrize("T", HORIZONS)
def test_backward_small_eta_both_pd_kinematic(T):
    # PSD costs and K_old = 0: Q_uu is PD for every eta; both sides must see it at ETA_MIN and
    # agree there, to the accuracy a condition number of ~1e10 leaves (measured: 4e-5 of each
    # array's scale at worst)
    model, prev = kinematic(T, seed=30 + T)
    got, want = backward_both(model, prev, ilqg_rs.ETA_MIN)
    assert not isinstance(got, type), "Rust raised NotPositiveDefinite"
    assert not isinstance(want, type), "the reference raised NotPositiveDefinite"
    close_lg(got, want, rtol=3e-4, what="backward at ETA_MIN")
