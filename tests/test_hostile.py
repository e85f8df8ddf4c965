"""Hostile input at the public functions: only the allowed outcomes, never a panic, a crash or
a NaN; and one test for each guarantee of the core (sizes, overflow, dtypes, exploration,
threads, saved states).

The sites, the catalogue of hostile values and the allowed outcomes are in
``tests/hostile_cases.py`` (see its docstring); here they run as a catalogue at every site and
as hypothesis property tests (``max_examples`` modest by default; ``-m slow`` runs a bigger
sweep).
"""

from __future__ import annotations

import copy
import json
import math
import pickle
import threading
import warnings
from collections import Counter
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import hostile_cases as H
import ilqg_rs
from problems import MODEL_FIELDS

ARRAY_SITES = [s for s in H.SITES if s.family == "array"]
NUMBER_SITES = [s for s in H.SITES if s.family != "array"]

FAST = settings(max_examples=12, deadline=None, database=None, suppress_health_check=list(HealthCheck))
SWEEP = settings(FAST, max_examples=400)


def ids(sites: list[H.Site]) -> list[str]:
    return [site.name for site in sites]


# ---------------------------------------------------------------------------------------------
# The catalogue
# ---------------------------------------------------------------------------------------------


def test_every_public_array_argument_is_a_site():
    """The sites cover the documented array arguments of every public call."""
    names = {site.name for site in ARRAY_SITES}
    expected = (
        [f"LinearGaussian({a})" for a in H.CONTROLLER_FIELDS]
        + [f"LocalModel({a})" for a in MODEL_FIELDS]
        + [f"fit({a})" for a in ("states", "actions", "costs")]
        + [f"fit (task, {a})" for a in ("tool_points", "targets", "reference_states", "reference_points")]
        + ["distance_cost(d)", "LinearGaussian.act(x)", "LinearGaussian.act(noise)"]
        + [f"SafetyEnvelope({a})" for a in ("low", "high", "max_step", "center", "max_distance")]
        + [f"SafetyEnvelope.{f}({a})" for f in ("apply", "contains") for a in ("u", "x")]
        + ["Learner(x0)", "Learner(u0)", "Learner(bounds)", "Learner (task, targets)", "Learner.bounds(bounds)"]
        + [f"Learner.tell({a})" for a in ("states", "actions", "costs")]
        + ["Learner.tell (task, tool_points)", "Learner.evaluate(costs)", "Learner.evaluation_complete(costs)"]
        + [f"Learner.evaluate (task, {a})" for a in ("states", "tool_points")]
        + [f"{f}({a})" for f in ("backward", "kl_divergence", "solve_eta") for a in H.CONTROLLER_FIELDS + MODEL_FIELDS]
    )
    assert set(expected) <= names


@pytest.mark.parametrize("site", H.SITES, ids=ids(H.SITES))
def test_the_catalogue_gets_only_allowed_outcomes(site):
    outcomes = [H.outcome(site, value) for _, value in H.cases(site)]
    assert outcomes


@pytest.mark.parametrize("site", H.SITES, ids=ids(H.SITES))
def test_the_valid_call_succeeds(site):
    """The baseline of every site is a valid call (so the hostile cases test what they say)."""
    assert H.outcome(site, site.valid()) == "result"


def same(a: Any, b: Any) -> bool:
    if isinstance(a, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return bool(np.array_equal(a, b))
    if isinstance(a, ilqg_rs.Update):
        return a.to_dict() == b.to_dict()
    return bool(a == b)


@pytest.mark.parametrize("site", ARRAY_SITES, ids=ids(ARRAY_SITES))
def test_memory_layout_and_containers_do_not_change_the_result(site):
    """Fortran order, strided, read-only, unaligned, byte-swapped arrays and nested lists of
    the same numbers give exactly the result of the C-order array."""
    args = site.call.args()
    expected = site.call.invoke(args)
    for kind, value in H.cases(site):
        if kind.same_values:
            assert same(site.call.invoke({**args, site.arg: value}), expected), kind.label


@pytest.mark.parametrize("site", ARRAY_SITES, ids=ids(ARRAY_SITES))
@pytest.mark.parametrize("dtype", [np.complex128, np.complex64, object])
def test_complex_and_object_arrays_are_refused_naming_the_argument(site, dtype):
    valid = np.asarray(site.valid(), dtype=float)
    value = (valid + 1j).astype(dtype) if dtype is not object else valid.astype(object)
    args = {**site.call.args(), site.arg: value}
    with pytest.raises(ValueError, match=rf"^{site.arg}: expected an array of real numbers, got dtype"):
        site.call.invoke(args)


def test_the_complex_command_of_the_issue_is_refused():
    envelope = ilqg_rs.SafetyEnvelope([-1] * 3, [1] * 3)
    with pytest.raises(ValueError, match="u: expected an array of real numbers, got dtype complex128"):
        envelope.apply(np.array([0.5 + 9j, 0, 0]), np.zeros(3))


# ---------------------------------------------------------------------------------------------
# Property tests: random hostile arrays
# ---------------------------------------------------------------------------------------------

SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1.79e308, -1.79e308, 5e-324, 1e-300, 1e154, -1e154, 1e300]
DTYPES = [
    "float64",
    "float64",
    "float64",
    "float32",
    "float16",
    ">f8",
    "int64",
    "int8",
    "uint8",
    "bool",
    "complex128",
    "complex64",
    "object",
    "str",
]
LAYOUTS = ["C", "C", "Fortran", "strided", "reversed", "read-only", "unaligned", "list"]


@st.composite
def near_shapes(draw: st.DrawFn, shape: tuple[int, ...]) -> tuple[int, ...]:
    """``shape`` with sizes changed (0, 1, one less or one more), an axis added or removed."""
    dims = [draw(st.sampled_from(sorted({0, 1, max(s - 1, 0), s, s + 1}))) for s in shape]
    change = draw(st.sampled_from(["keep", "add", "drop"]))
    if change == "add":
        dims.insert(draw(st.integers(0, len(dims))), draw(st.integers(0, 3)))
    elif change == "drop" and dims:
        dims.pop(draw(st.integers(0, len(dims) - 1)))
    return tuple(dims)


def cast(values: np.ndarray, dtype: str, imaginary: float) -> np.ndarray:
    # Casting NaN or huge values warns; the values are what the test wants.
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if dtype.startswith("complex"):
            return (values + 1j * imaginary).astype(dtype)
        if dtype == "bool":
            return values != 0
        if dtype.startswith(("int", "uint")):
            info = np.iinfo(dtype)
            return np.clip(np.nan_to_num(values), info.min, info.max).astype(dtype)
        return values.astype(dtype)


def arrange(value: np.ndarray, layout: str) -> Any:
    if layout == "Fortran":
        return np.asfortranarray(value)
    if layout == "strided" and value.dtype != object:
        return np.repeat(value[..., None], 2, axis=-1)[..., 0] if value.ndim else value
    if layout == "reversed" and value.ndim:
        return value[::-1]
    if layout == "read-only":
        value = value.copy()
        value.setflags(write=False)
        return value
    if layout == "unaligned" and value.dtype.kind in "biuf" and value.dtype.isnative:
        buffer = bytearray(value.nbytes + 1)
        buffer[1:] = np.ascontiguousarray(value).tobytes()
        return np.frombuffer(buffer, dtype=value.dtype, count=value.size, offset=1).reshape(value.shape)
    if layout == "list":
        return value.tolist()
    return value


@st.composite
def hostile_arrays(draw: st.DrawFn, valid: Any) -> Any:
    """A hostile stand-in for ``valid``: its numbers scaled by 10^k, or random floats (NaN,
    Inf, subnormals, 1.79e308 included), in its shape or a near one, with special values
    planted, in another dtype and memory layout."""
    valid = np.asarray(valid, dtype=float)
    shape = draw(st.one_of(st.just(valid.shape), near_shapes(valid.shape)))
    if shape == valid.shape and draw(st.booleans()):
        with np.errstate(all="ignore"):
            values = valid * np.power(10.0, draw(st.integers(-330, 310)))
    else:
        elements = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(SPECIAL))
        values = draw(hnp.arrays(np.float64, shape, elements=elements))
    values = np.array(values, dtype=float)
    for _ in range(draw(st.integers(0, 2))):
        if values.size:
            values.flat[draw(st.integers(0, values.size - 1))] = draw(st.sampled_from(SPECIAL))
    dtype = draw(st.sampled_from(DTYPES))
    value = cast(values, dtype, draw(st.sampled_from([0.0, 1.0, math.nan])))
    return arrange(value, draw(st.sampled_from(LAYOUTS)))


@pytest.mark.parametrize("site", ARRAY_SITES, ids=ids(ARRAY_SITES))
@FAST
@given(data=st.data())
def test_random_hostile_arrays_get_only_allowed_outcomes(site, data):
    H.outcome(site, data.draw(hostile_arrays(site.valid()), label=site.arg))


NUMBERS = st.one_of(
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([*SPECIAL, None, "1", True, 1 + 1j, np.float32(2.5), np.int64(3), np.uint64(2**64 - 1)]),
)


@pytest.mark.parametrize("site", NUMBER_SITES, ids=ids(NUMBER_SITES))
@FAST
@given(value=NUMBERS)
def test_random_hostile_numbers_get_only_allowed_outcomes(site, value):
    H.outcome(site, value)


@pytest.mark.parametrize("call", H.CALLS, ids=[c.name for c in H.CALLS])
@FAST
@given(data=st.data())
def test_several_hostile_arguments_at_once(call, data):
    """Every array argument of the call replaced (or not) at once; the outcome of the whole
    call is checked as for one argument."""
    args = call.args()
    for name in call.arrays:
        if data.draw(st.booleans(), label=f"replace {name}"):
            args[name] = data.draw(hostile_arrays(args[name]), label=name)
    site = H.Site(call, call.arrays[0] if call.arrays else next(iter(args)))
    H.outcome_of_args(site, args)


@pytest.mark.slow
@pytest.mark.parametrize("site", ARRAY_SITES, ids=ids(ARRAY_SITES))
@SWEEP
@given(data=st.data())
def test_a_bigger_sweep_of_hostile_arrays(site, data):
    H.outcome(site, data.draw(hostile_arrays(site.valid()), label=site.arg))


# ---------------------------------------------------------------------------------------------
# The core's guarantees, one test each
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda: ilqg_rs.Learner(np.zeros(3), seed=0).sample_noise(10**10), "count"),
        (lambda: ilqg_rs.Learner(np.zeros(3), seed=0).sample_noise(10**30), "count"),
        (lambda: ilqg_rs.Learner(np.zeros(3), horizon=10**9), "horizon"),
        (lambda: ilqg_rs.Learner(np.zeros(3), horizon=2**64), "horizon"),
        (lambda: ilqg_rs.Learner(np.zeros(3), n_samples=10**9), "n_samples"),
        (lambda: ilqg_rs.Learner(np.zeros(10**5)), "horizon"),
    ],
)
def test_sizes_are_checked_before_allocation(make, name):
    """A size the core would abort on allocating is a MemoryError naming the argument."""
    with pytest.raises(MemoryError, match=rf"^{name}: "):
        make()


def test_a_learners_own_seed_is_accepted_back():
    """Seeds are 64-bit: a drawn seed >= 2**63 makes the same learner again."""
    seed = 2**64 - 1
    learner = ilqg_rs.Learner(np.zeros(3), seed=seed)
    assert learner.seed == seed
    assert ilqg_rs.Learner(np.zeros(3), seed=learner.seed) == learner
    with pytest.raises(ValueError, match=r"seed: expected an integer 0 <= seed < 2\*\*64"):
        ilqg_rs.Learner(np.zeros(3), seed=2**64)
    with pytest.raises(TypeError, match="seed: expected an integer, got float"):
        ilqg_rs.Learner(np.zeros(3), seed=1.0)


def test_an_interrupt_while_converting_an_argument_is_not_turned_into_a_value_error():
    class Interrupting:
        def __array__(self, *args: Any, **kwargs: Any) -> np.ndarray:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ilqg_rs.distance_cost(Interrupting())


def test_a_failed_conversion_keeps_numpys_reason_as_the_cause():
    with pytest.raises(ValueError, match="d: expected an array of real numbers, got list") as info:
        ilqg_rs.distance_cost([[1.0], [1.0, 2.0]])
    assert info.value.__cause__ is not None


def batch() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = H.problem()
    return p["states"], p["actions"], p["costs"]


def test_overflowing_fits_are_value_errors_never_nan():
    X, U, C = batch()
    huge = U.copy()
    huge[3, 0, 1] = 1.79e308
    for args, what in [
        ((X * 1e300, U, C), "dynamics fit"),
        ((X, huge, C), "dynamics fit"),
        ((X, U * 1e300, C), "dynamics fit"),
        ((X, U, np.full_like(C, 1.79e308)), "fit"),
    ]:
        with pytest.raises(ValueError, match=rf"^{what}: the result overflows float64"):
            ilqg_rs.fit(*args)
    assert np.all(np.isfinite(ilqg_rs.fit(X, U, C * 1e300).cost_r2))


def test_the_cost_fit_quality_does_not_depend_on_the_costs_scale():
    """R² and the relative RMSE are scale-free: costs * 1e160 fit as well as the costs."""
    X, U, C = batch()
    C = C + np.random.default_rng(1).standard_normal(C.shape)  # an imperfect fit
    plain, scaled = ilqg_rs.fit(X, U, C), ilqg_rs.fit(X, U, C * 1e160)
    assert np.all(np.isfinite(scaled.cost_r2)) and np.all(plain.cost_r2 < 1)
    np.testing.assert_allclose(scaled.cost_r2, plain.cost_r2, rtol=1e-9)
    np.testing.assert_allclose(scaled.cost_rmse, plain.cost_rmse * 1e160, rtol=1e-9)
    np.testing.assert_allclose(scaled.final_xx, plain.final_xx * 1e160, rtol=1e-6)


def test_a_fitted_model_always_pickles():
    X, U, C = batch()
    for states in (X, X * 1e150, X * 1e-150):
        model = ilqg_rs.fit(states, U, C)
        assert pickle.loads(pickle.dumps(model)) == model


def test_distance_costs_that_overflow_are_refused():
    with pytest.raises(ValueError, match=r"^d: .*overflows float64"):
        ilqg_rs.distance_cost(1e200)
    assert np.isfinite(ilqg_rs.distance_cost(1e150))


def test_costs_whose_sum_overflows_are_refused_by_the_learner():
    """The batch cost (mean of sum_t c_t, for the objective summed over the horizon) and the
    line search's total score of costs near 1.79e308 would be Inf: a ValueError naming costs,
    the learner unchanged."""
    p = H.problem()
    learner = H.task_learner(horizon_cost="sum")
    before = copy.deepcopy(learner)
    with pytest.raises(ValueError, match=r"^costs: .*overflows float64"):
        learner.tell(p["states"], p["actions"], np.full_like(p["costs"], 1.79e308), p["tool_points"])
    assert learner == before
    learner = H.state_learner(horizon_cost="sum")  # the score follows: the total
    learner.tell(p["states"], p["actions"], p["costs"])
    count = len(learner.candidates)
    pending = copy.deepcopy(learner)
    huge = np.full((count, H.T + 1), 1.7e308)
    with pytest.raises(ValueError, match=r"^costs: .*overflows float64"):
        learner.evaluation_complete(huge)
    with pytest.raises(ValueError, match=r"^costs: .*overflows float64"):
        learner.evaluate(huge)
    assert learner == pending  # the candidates still await evaluation
    learner.evaluate(np.ones((count, H.T + 1)))


def test_an_action_beyond_float64_is_refused():
    c = ilqg_rs.LinearGaussian(np.full((1, 1, 1), 10.0), np.zeros((1, 1)), np.ones((1, 1, 1)))
    np.testing.assert_array_equal(c.act(0, [2.0]), [20.0])
    with pytest.raises(ValueError, match=r"^action: .*overflows float64"):
        c.act(0, [1e308])


def test_a_covariance_whose_inverse_overflows_is_refused():
    cov = np.eye(2)[None] * 1e-320
    with pytest.raises(ValueError, match=r"cov\[0\]: too close to singular"):
        ilqg_rs.LinearGaussian(np.zeros((1, 2, 2)), np.zeros((1, 2)), cov)
    with pytest.raises(ValueError, match=r"^cov_ini: expected at least 1e-290"):
        ilqg_rs.Learner(np.zeros(2), cov_ini=1e-300)
    assert ilqg_rs.Learner(np.zeros(2), cov_ini=1e-290).cov_ini == 1e-290


def test_every_controller_the_core_builds_reads_back():
    """An ill-conditioned covariance (condition number 1e14, from a user or from the backward
    pass at a small eta) round-trips: the reader's check of its stored parts allows the
    rounding float64 makes (a finding of the property tests: a gain of -1e7 in ``prev`` gave
    a controller that did not unpickle)."""
    rotation = np.array([[0.6, -0.8], [0.8, 0.6]])
    ill = rotation @ np.diag([1.0, 1e-14]) @ rotation.T
    c = ilqg_rs.LinearGaussian(np.zeros((1, 2, 2)), np.zeros((1, 2)), ((ill + ill.T) / 2)[None])
    assert pickle.loads(pickle.dumps(c)) == c
    args = H.controller_and_model("eta")
    built = 0
    for gain in (1e5, 1e6, 1e7, 3e7, 1e8):
        args["K"] = np.zeros((H.T, H.m, H.n))
        args["K"][1, 1, 0] = -gain
        try:
            controller = ilqg_rs.backward(H.lm(args), H.lg(args), 1.0)
        except ilqg_rs.NotPositiveDefinite:
            continue
        built += 1
        assert pickle.loads(pickle.dumps(controller)) == controller, gain
    assert built >= 4


@pytest.mark.parametrize("N", [2, H.N])
def test_a_batch_without_exploration_is_refused(N):
    X, U, C = (a[:N] for a in batch())
    U = U.copy()
    U[:, 1] = U[0, 1]  # every sample takes the same action at step 1
    for cost_model in ("state", "state_action"):
        with pytest.raises(ValueError, match=r"^actions: every sample has the same action at step 1"):
            ilqg_rs.fit(X, U, C, cost_model)
    # The learner's own batch size; the refusal does not depend on it.
    learner = ilqg_rs.Learner(H.problem()["x0"], horizon=H.T, seed=1)
    with pytest.raises(ValueError, match=r"^actions: every sample has the same action at step 1"):
        learner.tell(X, U, C)
    assert learner.iteration == 0 and learner.candidates == []


# ---------------------------------------------------------------------------------------------
# One learner, several threads
# ---------------------------------------------------------------------------------------------

TARGET = np.array([1.0, -2.0, 0.5])


def rollout(controller: ilqg_rs.LinearGaussian, noise: np.ndarray | None, count: int):
    X = np.zeros((count, H.T + 1, H.n))
    U = np.zeros((count, H.T, H.m))
    for t in range(H.T):
        U[:, t] = controller.act(t, X[:, t], None if noise is None else noise[:, t])
        X[:, t + 1] = U[:, t]
    return X, U, np.sum((X - TARGET) ** 2, axis=2)


def candidate_costs(learner: ilqg_rs.Learner) -> np.ndarray:
    return np.stack([rollout(c, None, 1)[2][0] for c in learner.candidates])


def threaded_learner() -> ilqg_rs.Learner:
    return ilqg_rs.Learner(np.zeros(3), horizon=H.T, n_samples=20, seed=5, epsilon=10.0)


ITERATIONS = 8


def test_two_threads_drive_one_learner_to_completion_while_a_third_reads():
    """A sampling thread tells, an evaluating thread evaluates, handing the learner to each
    other; a third reads, copies and pickles it throughout. The run is exactly the
    single-threaded run, and every copy the reader took reads back as a valid learner."""
    alone = threaded_learner()
    for _ in range(ITERATIONS):
        alone.tell(*rollout(alone.controller, alone.sample_noise(), 20))
        alone.evaluate(candidate_costs(alone))

    shared = threaded_learner()
    told, evaluated, done = threading.Semaphore(0), threading.Semaphore(1), threading.Event()
    read = threading.Event()  # the reader has read since the last tell
    errors: list[BaseException] = []
    copies: list[dict] = []

    def guard(work):
        def run():
            try:
                work()
            except BaseException as e:  # reported by the test, not lost in the thread
                errors.append(e)
                done.set()
                read.set()
                told.release()
                evaluated.release()

        return run

    def sampler():
        for _ in range(ITERATIONS):
            evaluated.acquire()
            read.wait()
            read.clear()
            if done.is_set():
                return
            shared.tell(*rollout(shared.controller, shared.sample_noise(), 20))
            told.release()

    def evaluator():
        for _ in range(ITERATIONS):
            told.acquire()
            if done.is_set():
                return
            shared.evaluate(candidate_costs(shared))
            evaluated.release()
        done.set()

    def reader():
        while not done.is_set():
            copies.append(shared.__getstate__())
            copy.deepcopy(shared)
            pickle.dumps(shared)
            _ = (shared.epsilon, shared.iteration, shared.controller, shared.candidates, shared.eta)
            read.set()

    threads = [threading.Thread(target=guard(f)) for f in (sampler, evaluator, reader)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert shared == alone and shared.iteration == ITERATIONS
    assert len(copies) >= ITERATIONS
    for state in copies[:: max(1, len(copies) // 20)]:
        restored = ilqg_rs.Learner(np.zeros(3))
        restored.__setstate__(state)


def test_two_threads_telling_at_once_are_served_one_at_a_time():
    """Both tell a fresh learner at the same moment: one call takes the step, the other waits
    for it and then meets the protocol (candidates await evaluation), never a borrow error."""
    for _ in range(5):
        learner = threaded_learner()
        batch_ = rollout(learner.controller, learner.sample_noise(), 20)
        start = threading.Barrier(2)
        outcomes: list[str] = []

        def tell(learner=learner, batch_=batch_, start=start, outcomes=outcomes):
            start.wait()
            try:
                learner.tell(*batch_)
                outcomes.append("told")
            except RuntimeError as e:
                outcomes.append(str(e))

        threads = [threading.Thread(target=tell) for _ in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert sorted(outcomes)[1] == "told", outcomes
        assert "candidates await evaluate(costs)" in sorted(outcomes)[0], outcomes
        assert learner.iteration == 0 and len(learner.candidates) >= 2


# ---------------------------------------------------------------------------------------------
# Saved states: every field checked on reading
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def states() -> dict[str, dict]:
    """Valid states of a task learner with candidates pending and of a state learner after a
    full iteration (every optional part of a state present in one of them)."""
    pending = copy.deepcopy(H.told("task"))
    learner = copy.deepcopy(H.told("state"))
    learner.evaluate(H.evaluation("state")["costs"])
    return {"task, pending": pending.__getstate__(), "state, evaluated": learner.__getstate__()}


@pytest.mark.parametrize(
    "change, fragment",
    [
        (lambda s: s.update(epsilon=-5), "epsilon"),
        (lambda s: s.update(epsilon=math.nan), "non-finite number (NaN)"),
        (lambda s: s.update(baseline_cost=math.nan), "non-finite number (NaN)"),
        (lambda s: s.update(baseline_cost="cheap"), 'invalid type: string "cheap", expected f64'),
        (lambda s: s.update(unknown=1), "unknown field `unknown`"),
        (lambda s: s.pop("controller"), "missing field `controller`"),
        (lambda s: s.update(version=99), "version 99 is not supported"),
        (lambda s: s["config"].update(horizon=s["config"]["horizon"] + 1), "like the configuration"),
        (lambda s: s["config"].update(x0=[0.0]), "like the configuration"),
        (lambda s: s["controller"].update(K=[]), "K: expected (T, m, n)"),
        (lambda s: s.update(iteration=-1), "invalid value: integer `-1`"),
        (lambda s: s.update(draws=2**64), "an integer out of range"),
    ],
)
def test_a_bad_field_in_a_state_is_a_value_error_naming_it(states, change, fragment):
    for state in states.values():
        bad = copy.deepcopy(state)
        change(bad)
        learner = ilqg_rs.Learner(np.zeros(3))
        before = copy.deepcopy(learner)
        with pytest.raises(ValueError, match=r"^state: ") as info:
            learner.__setstate__(bad)
        assert fragment in str(info.value)
        assert learner == before  # untouched


def test_a_state_nested_without_end_is_refused_not_a_crash(states):
    """A value nested deeper than any state (or containing itself) is refused before the
    recursion overflows the stack."""
    deep: list = []
    inner = deep
    for _ in range(100_000):
        inner.append([])
        inner = inner[0]
    loop: list = []
    loop.append(loop)
    for value in (deep, loop):
        state = {**states["state, evaluated"], "unknown": value}
        with pytest.raises(ValueError, match="nested deeper than"):
            ilqg_rs.Learner(np.zeros(3)).__setstate__(state)


HOSTILE_VALUES = [
    None,
    -1,
    0,
    2**70,
    -(2**70),
    1e308,
    -1e308,
    5e-324,
    math.nan,
    math.inf,
    "x",
    [],
    {},
    [[]],
    [None],
    True,
]


def paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path to a dict entry or list item of a state."""
    found = []
    if isinstance(value, dict):
        for key, item in value.items():
            found.append((*prefix, key))
            found += paths(item, (*prefix, key))
    elif isinstance(value, list) and value:
        found.append((*prefix, 0))
        found += paths(value[0], (*prefix, 0))
        if len(value) > 1:
            found.append((*prefix, len(value) - 1))
    return found


@st.composite
def mutated_states(draw: st.DrawFn, states: dict[str, dict]) -> dict:
    state = copy.deepcopy(states[draw(st.sampled_from(sorted(states)))])
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths(state)))
        *head, last = path
        holder = state
        for key in head:
            holder = holder[key]
        action = draw(st.sampled_from(["replace", "replace", "drop", "duplicate"]))
        if action == "drop":
            holder.pop(last)
        elif action == "duplicate" and isinstance(holder, list):
            holder.append(copy.deepcopy(holder[last]))
        else:
            # A copy: a later mutation inside a drawn [] or {} must not change HOSTILE_VALUES
            # (that made the strategy depend on earlier examples, and grew without bound).
            holder[last] = copy.deepcopy(draw(st.sampled_from(HOSTILE_VALUES)))
        if not paths(state):
            break
    return state


def test_random_corruptions_of_a_state_are_value_errors_or_working_learners(states):
    @settings(FAST, max_examples=150)
    @given(data=st.data())
    def check(data):
        state = data.draw(mutated_states(states))
        learner = ilqg_rs.Learner(np.zeros(3))
        try:
            learner.__setstate__(state)
        except ValueError as error:
            assert str(error).startswith("state: "), error
            return
        # Accepted: then it is a learner like any other.
        H.check_learner(learner)
        noise = learner.sample_noise(2)
        assert noise.shape == (2, learner.horizon, learner.action_dim)
        H.finite("sample_noise", noise)

    check()


def test_a_saved_state_is_strict_json(states):
    for state in states.values():
        assert json.loads(json.dumps(state, allow_nan=False)) == state


# ------------------------------------------------------------------ corrupted files


@pytest.fixture(scope="module")
def saved_files(tmp_path_factory):
    """A run log and the history of its run, as written."""
    directory = tmp_path_factory.mktemp("files")
    from ilqg_rs.envs import IiwaPositioning

    env = IiwaPositioning.situation("S")
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=5)
    history = ilqg_rs.learn(env, learner, progress=False, log=directory / "run.jsonl", max_iterations=2)
    history.save(directory / "history.json")
    return {name: (directory / name).read_bytes() for name in ("run.jsonl", "history.json")}


def test_corrupted_histories_are_read_or_value_errors_naming_the_file(saved_files, tmp_path):
    path = str(tmp_path / "history.json")
    outcomes = Counter()
    for kind, data in H.corrupted(saved_files["history.json"]):
        try:
            outcomes[H.file_outcome(ilqg_rs.History.load, path, data)] += 1
        except AssertionError as error:
            raise AssertionError(f"{kind}: {error}") from None
    # Some corruptions stay valid histories (a digit of a setting, a letter of a message).
    assert outcomes[H.FILE_OUTCOMES[1]] > 0 and outcomes[H.FILE_OUTCOMES[0]] > 0, outcomes


def test_corrupted_run_logs_are_value_errors_naming_the_file_before_anything_moves(saved_files, tmp_path):
    from ilqg_rs.runlog import RunLog

    path = str(tmp_path / "run.jsonl")
    outcomes = Counter()
    for kind, data in H.corrupted(saved_files["run.jsonl"]):
        try:
            outcome = H.file_outcome(RunLog, path, data)
        except AssertionError as error:
            raise AssertionError(f"{kind}: {error}") from None
        outcomes[outcome] += 1
        if outcome == H.FILE_OUTCOMES[0]:
            # Read: only a cut inside the last line (a torn line, ignored) or an empty file
            assert kind.startswith(("truncated", "empty")) or RunLog(path).torn, kind
    assert outcomes[H.FILE_OUTCOMES[1]] > 0, outcomes
