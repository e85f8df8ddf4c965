"""Bad input everywhere: a ValueError that names the argument and the expected shape, never a
Rust panic (``pyo3_runtime.PanicException``, a BaseException), never a silent NaN.
Lists, integer and non-contiguous arrays are accepted (converted to float64)."""

import functools
import math

import numpy as np
import pytest

import ilqg_rs
from problems import MODEL_FIELDS, random_controller, random_model, spd

NAN, INF = float("nan"), float("inf")


def expect(exc, call, *fragments):
    """Runs ``call``; it must raise ``exc`` (not a panic) with every fragment in its message."""
    try:
        call()
    except BaseException as e:  # a PanicException is a BaseException
        assert type(e).__name__ != "PanicException", f"Rust panic: {e}"
        assert isinstance(e, exc), f"expected {exc}, got {type(e).__name__}: {e}"
        message = str(e)
        for fragment in fragments:
            assert fragment in message, f"{fragment!r} not in {message!r}"
        return e
    pytest.fail(f"no exception (expected {exc.__name__} with {fragments})")


# ---------------------------------------------------------------------------------------------
# LinearGaussian
# ---------------------------------------------------------------------------------------------

T, m, n = 2, 2, 3


def lg_args():
    return dict(zip(("K", "k", "cov"), random_controller(np.random.default_rng(1), T, n, m, gain=1.0), strict=True))


def make_lg(**changes):
    args = lg_args()
    args.update(changes)
    return ilqg_rs.LinearGaussian(args["K"], args["k"], args["cov"])


@pytest.mark.parametrize(
    "name,value,fragments",
    [
        ("K", np.zeros((m, n)), ["K", "(T, m, n)", "(2, 3)"]),
        ("K", np.zeros((T, m, n, 1)), ["K", "(T, m, n)"]),
        ("K", np.zeros((0, m, n)), ["K", "(T, m, n)"]),
        ("K", np.zeros((T, 0, n)), ["K", "(T, m, n)"]),
        ("K", np.zeros((T, m, 0)), ["K", "(T, m, n)"]),
        ("k", np.zeros((T, m + 1)), ["k: expected (T, m) = (2, 2), got (2, 3)"]),
        ("k", np.zeros((T + 1, m)), ["k: expected (T, m) = (2, 2), got (3, 2)"]),
        ("k", np.zeros(m), ["k: expected (T, m) = (2, 2), got (2,)"]),
        ("cov", np.stack([np.eye(3)] * T), ["cov: expected (T, m, m) = (2, 2, 2), got (2, 3, 3)"]),
        ("cov", np.eye(m), ["cov: expected (T, m, m) = (2, 2, 2), got (2, 2)"]),
        ("cov", np.zeros((T, m, m + 1)), ["cov: expected (T, m, m) = (2, 2, 2), got (2, 2, 3)"]),
    ],
)
def test_linear_gaussian_shapes(name, value, fragments):
    expect(ValueError, lambda: make_lg(**{name: value}), *fragments)


@pytest.mark.parametrize("name", ["K", "k", "cov"])
@pytest.mark.parametrize("bad", [NAN, INF, -INF])
def test_linear_gaussian_non_finite(name, bad):
    value = lg_args()[name].copy()
    value.flat[1] = bad
    if name == "cov":
        value[0] = np.array([[1.0, bad], [bad, 1.0]])
    expect(ValueError, lambda: make_lg(**{name: value}), name, "NaN or Inf")


@pytest.mark.parametrize(
    "cov,fragment",
    [
        (np.array([[1.0, 0.5], [0.0, 1.0]]), "symmetric"),
        (np.array([[1.0, 2.0], [2.0, 1.0]]), "positive definite"),
        (np.array([[1.0, 0.0], [0.0, 0.0]]), "positive definite"),  # PSD but singular: not a valid cov
        (np.array([[-1.0, 0.0], [0.0, -1.0]]), "positive definite"),
        (np.zeros((2, 2)), "positive definite"),
    ],
)
def test_linear_gaussian_bad_covariance(cov, fragment):
    covs = np.stack([np.eye(m), cov])
    e = expect(ValueError, lambda: make_lg(cov=covs), "cov")
    assert fragment in str(e)
    assert "[1]" in str(e)  # the offending step


def test_linear_gaussian_non_array_argument():
    expect(ValueError, lambda: make_lg(K="not an array"), "K")
    expect(ValueError, lambda: make_lg(k=None), "k")
    expect(ValueError, lambda: make_lg(cov=[[1, 2], [3]]), "cov")


def test_linear_gaussian_accepts_lists_integers_and_non_contiguous_arrays():
    ref = ilqg_rs.LinearGaussian(np.ones((T, m, n)), np.ones((T, m)), np.stack([2.0 * np.eye(m)] * T))
    from_lists = ilqg_rs.LinearGaussian(
        np.ones((T, m, n), dtype=int).tolist(), [[1, 1], [1, 1]], [[[2, 0], [0, 2]], [[2, 0], [0, 2]]]
    )
    from_ints = ilqg_rs.LinearGaussian(
        np.ones((T, m, n), dtype=np.int64),
        np.ones((T, m), dtype=np.int32),
        np.stack([2 * np.eye(m, dtype=np.int64)] * T),
    )
    from_f32 = ilqg_rs.LinearGaussian(
        np.ones((T, m, n), dtype=np.float32), np.ones((T, m)), np.stack([2.0 * np.eye(m)] * T).astype(np.float32)
    )
    assert from_lists == ref and from_ints == ref and from_f32 == ref
    for c in (from_lists, from_ints):
        assert c.K.dtype == np.float64 and c.K.flags["C_CONTIGUOUS"]
    rng = np.random.default_rng(2)
    K = rng.standard_normal((T, m, 2 * n))[:, :, ::2]  # strided view
    k = np.asfortranarray(rng.standard_normal((T, m)))
    cov = np.stack([spd(rng, m, 0.5) for _ in range(T)]).transpose(0, 2, 1)  # symmetric anyway
    c = ilqg_rs.LinearGaussian(K, k, cov)
    np.testing.assert_array_equal(c.K, K)
    np.testing.assert_array_equal(c.k, k)
    np.testing.assert_array_equal(c.cov, cov)


# ---------------------------------------------------------------------------------------------
# act
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("t", [T, T + 5, -1, -T, 10**30, np.int64(-1)])
def test_act_t_out_of_range_is_an_index_error(t):
    c = make_lg()
    expect(IndexError, lambda: c.act(t, np.zeros(n)), f"t: expected 0 <= t < T = {T}, got {t}")


def test_act_t_must_be_an_integer():
    c = make_lg()
    expect(TypeError, lambda: c.act(0.0, np.zeros(n)), "t: expected an integer, got float")
    np.testing.assert_array_equal(c.act(np.int64(1), np.zeros(n)), c.act(1, np.zeros(n)))


@pytest.mark.parametrize(
    "x,noise,fragments",
    [
        (np.zeros(n + 1), None, ["x: expected (n) = (3), got (4,)"]),
        (np.zeros((4, n + 1)), None, ["x: expected (B, n) = (4, 3), got (4, 4)"]),
        (np.zeros((2, 4, n)), None, ["x", "(B, n)"]),
        (np.zeros(n), np.zeros(m + 1), ["noise: expected (m) = (2), got (3,)"]),
        (np.zeros(n), np.zeros((1, m)), ["noise", "(m)"]),
        (np.zeros((4, n)), np.zeros((5, m)), ["noise: expected (B, m) = (4, 2), got (5, 2)"]),
        (np.zeros((4, n)), np.zeros(m), ["noise", "(B, m)"]),
        (np.array([0.0, NAN, 0.0]), None, ["x", "NaN or Inf"]),
        (np.zeros(n), np.array([INF, 0.0]), ["noise", "NaN or Inf"]),
        ("x", None, ["x"]),
    ],
)
def test_act_bad_inputs(x, noise, fragments):
    c = make_lg()
    expect(ValueError, lambda: c.act(0, x, noise), *fragments)


def test_act_accepts_lists_and_integers():
    a = lg_args()
    c = make_lg()
    x = [1, 2, 3]
    e = [1, -1]
    expected = a["K"][1] @ np.array(x, float) + a["k"][1] + np.linalg.cholesky(a["cov"][1]) @ np.array(e, float)
    np.testing.assert_allclose(c.act(1, x, e), expected, rtol=1e-12)
    np.testing.assert_allclose(c.act(1, np.array(x), np.array(e)), expected, rtol=1e-12)
    batch = c.act(1, [x, x], [e, e])
    assert batch.shape == (2, m)
    np.testing.assert_allclose(batch, [expected, expected], rtol=1e-12)
    assert c.act(0, np.zeros((0, n))).shape == (0, m)


# ---------------------------------------------------------------------------------------------
# LocalModel
# ---------------------------------------------------------------------------------------------


def lm_args():
    return random_model(np.random.default_rng(3), T, n, m)


def make_lm(**changes):
    args = lm_args()
    args.update(changes)
    return ilqg_rs.LocalModel(*[args[k] for k in MODEL_FIELDS])


@pytest.mark.parametrize(
    "name,shape,fragments",
    [
        ("F", (n, n + m), ["F", "(T, n, n+m)"]),
        ("F", (T, n, n), ["F", "(T, n, n+m)"]),  # m = 0
        ("F", (T, n, n - 1), ["F", "(T, n, n+m)"]),
        ("F", (0, n, n + m), ["F", "(T, n, n+m)"]),
        ("f", (T, n + 1), ["f: expected (T, n) = (2, 3), got (2, 4)"]),
        ("f", (n,), ["f: expected (T, n) = (2, 3), got (3,)"]),
        ("dyn_cov", (T, n, n + 1), ["dyn_cov: expected (T, n, n) = (2, 3, 3), got (2, 3, 4)"]),
        ("dyn_cov", (T + 1, n, n), ["dyn_cov: expected (T, n, n) = (2, 3, 3), got (3, 3, 3)"]),
        ("cost_zz", (T, n, n), ["cost_zz: expected (T, n+m, n+m) = (2, 5, 5), got (2, 3, 3)"]),
        ("cost_z", (T, n), ["cost_z: expected (T, n+m) = (2, 5), got (2, 3)"]),
        ("final_xx", (n + m, n + m), ["final_xx: expected (n, n) = (3, 3), got (5, 5)"]),
        ("final_xx", (T, n, n), ["final_xx: expected (n, n) = (3, 3), got (2, 3, 3)"]),
        ("final_x", (n + m,), ["final_x: expected (n) = (3), got (5,)"]),
        ("x0_mean", (n, 1), ["x0_mean: expected (n) = (3), got (3, 1)"]),
        ("x0_cov", (n,), ["x0_cov: expected (n, n) = (3, 3), got (3,)"]),
    ],
)
def test_local_model_shapes(name, shape, fragments):
    expect(ValueError, lambda: make_lm(**{name: np.zeros(shape)}), *fragments)


@pytest.mark.parametrize("name", MODEL_FIELDS)
@pytest.mark.parametrize("bad", [NAN, INF])
def test_local_model_non_finite(name, bad):
    value = lm_args()[name].copy()
    value.flat[0] = bad
    expect(ValueError, lambda: make_lm(**{name: value}), name, "NaN or Inf")


@pytest.mark.parametrize("name", ["dyn_cov", "x0_cov"])
def test_local_model_covariances_psd_allowed_non_psd_rejected(name):
    args = lm_args()
    singular = np.diag([1.0, 0.0, 0.0])
    zero = np.zeros((n, n))
    for ok in (singular, zero):
        value = np.stack([ok] * T) if name == "dyn_cov" else ok
        make_lm(**{name: value})  # PSD is fine
    indefinite = np.diag([1.0, -0.5, 0.2])
    nonsym = np.array([[1.0, 0.3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    for bad, fragment in ((indefinite, "positive semi-definite"), (nonsym, "symmetric")):
        if name == "dyn_cov":
            value = args["dyn_cov"].copy()
            value[1] = bad
        else:
            value = bad
        e = expect(ValueError, functools.partial(make_lm, **{name: value}), name, fragment)
        if name == "dyn_cov":
            assert "[1]" in str(e)


@pytest.mark.parametrize("name", ["cost_zz", "final_xx"])
def test_local_model_non_symmetric_cost_hessian(name):
    value = lm_args()[name].copy()
    if name == "cost_zz":
        value[0, 0, 1] += 1.0
    else:
        value[0, 1] += 1.0
    expect(ValueError, lambda: make_lm(**{name: value}), name, "symmetric")


def test_local_model_accepts_lists_and_integers():
    args = {k: np.round(v * 10).astype(np.int64) for k, v in lm_args().items()}
    # integer covariances/Hessians must stay symmetric PSD: use identities
    args["dyn_cov"] = np.stack([np.eye(n, dtype=int)] * T)
    args["x0_cov"] = np.eye(n, dtype=int)
    args["cost_zz"] = np.stack([np.eye(n + m, dtype=int)] * T)
    args["final_xx"] = np.eye(n, dtype=int)
    from_ints = ilqg_rs.LocalModel(*[args[k] for k in MODEL_FIELDS])
    from_lists = ilqg_rs.LocalModel(*[args[k].tolist() for k in MODEL_FIELDS])
    from_floats = ilqg_rs.LocalModel(*[args[k].astype(float) for k in MODEL_FIELDS])
    assert from_ints == from_floats and from_lists == from_floats
    assert from_ints.F.dtype == np.float64


# ---------------------------------------------------------------------------------------------
# fit
# ---------------------------------------------------------------------------------------------


def batch(N=40, T=2, n=7, m=7, seed=4):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((N, T + 1, n)), rng.standard_normal((N, T, m)), rng.standard_normal((N, T + 1))


@pytest.mark.parametrize(
    "which,shape,fragments",
    [
        ("states", (40, 3), ["states", "(N, T+1, n)", "got (40, 3)"]),
        ("states", (40, 3, 7, 1), ["states", "(N, T+1, n)"]),
        ("states", (40, 1, 7), ["states", "T, n >= 1"]),  # T = 0
        ("states", (40, 3, 0), ["states"]),
        ("actions", (39, 2, 7), ["actions: expected (N, T, m) = (40, 2, 7), got (39, 2, 7)"]),
        ("actions", (40, 3, 7), ["actions: expected (N, T, m) = (40, 2, 7), got (40, 3, 7)"]),
        ("actions", (40, 2), ["actions: expected (N, T, m)", "got (40, 2)"]),
        ("actions", (40, 2, 0), ["actions", "m"]),
        ("costs", (40, 2), ["costs: expected (N, T+1) = (40, 3), got (40, 2)"]),
        ("costs", (40,), ["costs: expected (N, T+1) = (40, 3), got (40,)"]),
        ("costs", (41, 3), ["costs: expected (N, T+1) = (40, 3), got (41, 3)"]),
    ],
)
def test_fit_shapes(which, shape, fragments):
    arrays = dict(zip(["states", "actions", "costs"], batch(), strict=True))
    arrays[which] = np.zeros(shape)
    expect(ValueError, lambda: ilqg_rs.fit(arrays["states"], arrays["actions"], arrays["costs"]), *fragments)


@pytest.mark.parametrize("which", ["states", "actions", "costs"])
@pytest.mark.parametrize("bad", [NAN, INF, -INF])
def test_fit_non_finite(which, bad):
    arrays = dict(zip(["states", "actions", "costs"], batch(), strict=True))
    arrays[which].flat[17] = bad
    expect(ValueError, lambda: ilqg_rs.fit(arrays["states"], arrays["actions"], arrays["costs"]), which, "NaN or Inf")


def test_fit_too_few_samples_for_the_state_cost():
    X, U, C = batch(N=20)
    e = expect(ValueError, lambda: ilqg_rs.fit(X, U, C), "samples", "36", "20")
    assert not isinstance(e, ilqg_rs.NotPositiveDefinite)
    X, U, C = batch(N=35)
    expect(ValueError, lambda: ilqg_rs.fit(X, U, C), "36", "35")
    X, U, C = batch(N=36)
    ilqg_rs.fit(X, U, C)  # exactly enough
    X, U, C = batch(N=1)
    expect(ValueError, lambda: ilqg_rs.fit(X, U, C), "samples")


def test_fit_bad_options():
    X, U, C = batch()
    expect(ValueError, lambda: ilqg_rs.fit(X, U, C, cost_model="quadratic"), "cost_model", "quadratic")
    expect(ValueError, lambda: ilqg_rs.fit(X, U, C, cost_model=""), "cost_model")
    for ridge in (-1e-6, NAN, INF):
        expect(ValueError, functools.partial(ilqg_rs.fit, X, U, C, ridge=ridge), "ridge")


def test_fit_accepts_lists_and_integers():
    rng = np.random.default_rng(5)
    X = rng.integers(-5, 6, size=(30, 2, 3))
    U = rng.integers(-5, 6, size=(30, 1, 2))
    C = rng.integers(0, 10, size=(30, 2))
    ref = ilqg_rs.fit(X.astype(float), U.astype(float), C.astype(float))
    assert ilqg_rs.fit(X, U, C) == ref
    assert ilqg_rs.fit(X.tolist(), U.tolist(), C.tolist()) == ref
    assert ilqg_rs.fit(np.asfortranarray(X), U.astype(np.float32), C) == ref


# ---------------------------------------------------------------------------------------------
# backward / kl / solve_eta / state_marginals / distance_cost
# ---------------------------------------------------------------------------------------------


def test_core_functions_reject_wrong_types_and_mismatched_controllers():
    model, ctrl = make_lm(), make_lg()
    other = ilqg_rs.LinearGaussian(np.zeros((T, m + 1, n)), np.zeros((T, m + 1)), np.stack([np.eye(m + 1)] * T))
    for call in (
        lambda: ilqg_rs.backward(model, other, 1.0),
        lambda: ilqg_rs.kl_divergence(other, ctrl, model),
        lambda: ilqg_rs.kl_divergence(ctrl, other, model),
        lambda: ilqg_rs.solve_eta(model, other, 1.0),
        lambda: ilqg_rs.state_marginals(model, other),
        lambda: ilqg_rs.expected_cost(model, other),
    ):
        expect(ValueError, call, "(T, m, n)")
    for call in (
        lambda: ilqg_rs.backward(np.zeros(3), ctrl, 1.0),
        lambda: ilqg_rs.backward(model, np.zeros(3), 1.0),
        lambda: ilqg_rs.kl_divergence(ctrl, ctrl, None),
        lambda: ilqg_rs.solve_eta(model, ctrl, "big"),
    ):
        expect(TypeError, call)
    for eps in (0.0, -1.0, NAN, INF):
        expect(ValueError, functools.partial(ilqg_rs.solve_eta, model, ctrl, eps), "epsilon")


def test_distance_cost_inputs():
    np.testing.assert_allclose(
        ilqg_rs.distance_cost([0, 1, 2], 0.1, 1e-7),
        [d * d + 0.1 * math.log(d * d + 1e-7) for d in (0, 1, 2)],
        rtol=1e-12,
    )
    expect(ValueError, lambda: ilqg_rs.distance_cost([-1.0], 0.1, 1e-7), "d")
    expect(ValueError, lambda: ilqg_rs.distance_cost([NAN], 0.1, 1e-7), "d")
    expect(ValueError, lambda: ilqg_rs.distance_cost([1.0], -0.1, 1e-7), "v")
    expect(ValueError, lambda: ilqg_rs.distance_cost([1.0], 0.1, 0.0), "alpha")
    expect(ValueError, lambda: ilqg_rs.distance_cost([1.0], NAN, 1e-7), "v")


# ---------------------------------------------------------------------------------------------
# Learner
# ---------------------------------------------------------------------------------------------


def learner(**kw):
    args = dict(horizon=2, n_samples=40, seed=1, epsilon=10.0)
    args.update(kw)
    return ilqg_rs.Learner(np.zeros(7), **args)


@pytest.mark.parametrize(
    "kw,fragments",
    [
        (dict(step_rule="newton"), ["step_rule", "newton"]),
        (dict(step_rule="Paper"), ["step_rule"]),
        (dict(cost_model="task_space"), ["cost_model", "task_space"]),
        (dict(cov_ini=0.0), ["cov_ini"]),
        (dict(cov_ini=-1.0), ["cov_ini"]),
        (dict(cov_ini=NAN), ["cov_ini"]),
        (dict(cov_ini=INF), ["cov_ini"]),
        (dict(epsilon=0.0), ["epsilon"]),
        (dict(epsilon=-5.0), ["epsilon"]),
        (dict(epsilon=NAN), ["epsilon"]),
        (dict(epsilon=INF), ["epsilon"]),
        (dict(horizon=0), ["horizon"]),
        (dict(n_samples=1), ["n_samples"]),
        (dict(ridge=-1.0), ["ridge"]),
        (dict(margin=-1.0), ["margin"]),
        (dict(u0=np.array([0.0, NAN])), ["u0"]),
        (dict(u0=np.zeros((2, 2))), ["u0"]),
    ],
)
def test_learner_bad_settings(kw, fragments):
    expect(ValueError, lambda: learner(**kw), *fragments)


def test_learner_bad_x0():
    expect(ValueError, lambda: ilqg_rs.Learner(np.array([0.0, NAN])), "x0")
    expect(ValueError, lambda: ilqg_rs.Learner(np.zeros((2, 2))), "x0")
    expect(ValueError, lambda: ilqg_rs.Learner(np.zeros(0)), "x0")
    expect(ValueError, lambda: ilqg_rs.Learner("abc"), "x0")
    expect(ValueError, functools.partial(learner, horizon=-1), "horizon: expected an integer >= 1, got -1")
    expect(ValueError, functools.partial(learner, n_samples=-3), "n_samples: expected an integer >= 2, got -3")
    expect(TypeError, functools.partial(learner, horizon=2.0), "horizon: expected an integer, got float")
    expect(MemoryError, functools.partial(learner, n_samples=10**30), "n_samples: ")
    expect(ValueError, functools.partial(learner, seed=-1), "seed: expected an integer 0 <= seed < 2**64")


def test_learner_accepts_lists_and_integers():
    a = ilqg_rs.Learner([0, 1, 2], horizon=2, n_samples=10, seed=3)
    b = ilqg_rs.Learner(np.array([0.0, 1.0, 2.0]), horizon=2, n_samples=10, seed=3)
    assert a == b
    assert a.x0.dtype == np.float64


def tell_batch(N=40, T=2, n=7, m=7):
    rng = np.random.default_rng(6)
    X = rng.standard_normal((N, T + 1, n))
    U = rng.standard_normal((N, T, m))
    C = np.sum(X**2, axis=2)
    return X, U, C


def test_learner_tell_message_names_the_argument_and_the_expected_shape():
    L = learner()
    X, U, C = tell_batch()
    expect(ValueError, lambda: L.tell(X[:, :2], U, C), "states: expected (N, T+1, n) = (40, 3, 7), got (40, 2, 7)")


@pytest.mark.parametrize(
    "which,shape,fragments",
    [
        ("states", (40, 3, 6), ["states: expected (N, T+1, n) = (40, 3, 7), got (40, 3, 6)"]),
        ("states", (40, 4, 7), ["states: expected (N, T+1, n) = (40, 4, 7)", "got (40, 4, 7)"]),
        ("states", (40, 21), ["states", "(N, T+1, n)"]),
        ("actions", (40, 2, 6), ["actions: expected (N, T, m) = (40, 2, 7), got (40, 2, 6)"]),
        ("actions", (39, 2, 7), ["actions: expected (N, T, m) = (40, 2, 7), got (39, 2, 7)"]),
        ("actions", (40, 14), ["actions", "(N, T, m)"]),
        ("costs", (40, 2), ["costs: expected (N, T+1) = (40, 3), got (40, 2)"]),
        ("costs", (40, 3, 1), ["costs: expected (N, T+1) = (40, 3), got (40, 3, 1)"]),
    ],
)
def test_learner_tell_shapes(which, shape, fragments):
    if which == "states" and shape == (40, 4, 7):
        fragments = ["states: expected (N, T+1, n) = (40, 3, 7), got (40, 4, 7)"]
    L = learner()
    arrays = dict(zip(["states", "actions", "costs"], tell_batch(), strict=True))
    arrays[which] = np.zeros(shape)
    expect(ValueError, lambda: L.tell(arrays["states"], arrays["actions"], arrays["costs"]), *fragments)
    assert L.iteration == 0 and L.candidates == []


@pytest.mark.parametrize("which", ["states", "actions", "costs"])
def test_learner_tell_non_finite(which):
    L = learner()
    arrays = dict(zip(["states", "actions", "costs"], tell_batch(), strict=True))
    arrays[which].flat[3] = NAN
    expect(ValueError, lambda: L.tell(arrays["states"], arrays["actions"], arrays["costs"]), which, "NaN or Inf")
    assert L.iteration == 0


def test_learner_tell_too_few_samples():
    # A batch size too small for the fits is refused before any rollout, naming it.
    expect(ValueError, lambda: learner(n_samples=20), "n_samples", "36", "20")


def test_learner_tell_accepts_lists_and_integers():
    X, U, C = tell_batch()
    a, b = learner(), learner()
    Xi, Ui, Ci = (np.round(v * 100).astype(np.int64) for v in (X, U, C))
    a.tell(Xi, Ui, Ci)
    b.tell(Xi.tolist(), Ui.tolist(), Ci.tolist())
    assert a == b


def test_learner_evaluate_bad_costs():
    L = learner()
    X, U, C = tell_batch()
    L.tell(X, U, C)
    count = len(L.candidates)
    assert count >= 2
    good = np.ones((count, 3))
    expect(ValueError, lambda: L.evaluate(np.ones((count, 2))), "costs: expected (C, T+1) = (", ", 3), got (")
    expect(ValueError, lambda: L.evaluate(np.ones(3)), "costs", "(C, T+1)")
    expect(ValueError, lambda: L.evaluate(np.ones((0, 3))), "costs")
    expect(ValueError, lambda: L.evaluate(np.ones((count + 1, 3))), "costs")
    bad = good.copy()
    bad[1, 2] = NAN
    expect(ValueError, lambda: L.evaluate(bad), "costs", "NaN or Inf")
    expect(ValueError, lambda: L.evaluate("abc"), "costs")
    assert len(L.candidates) == count  # still pending
    L.evaluate(good.astype(int).tolist())  # lists of integers are fine
    assert L.candidates == []


def test_learner_sample_noise_argument():
    L = learner()
    assert L.sample_noise(0).shape == (0, 2, 7)
    assert L.sample_noise(np.int64(3)).shape == (3, 2, 7)
    expect(ValueError, lambda: L.sample_noise(-1), "count: expected an integer >= 0, got -1")
    expect(TypeError, lambda: L.sample_noise(2.5), "count: expected an integer, got float")
    expect(MemoryError, lambda: L.sample_noise(10**10), "count: needs 140000000000 numbers")
