"""Hostile input at every argument of the public API, and the only outcomes allowed.

Notation: state ``x`` (n), action ``u`` (m), horizon ``T``, samples ``N``, tool points ``P``.

A *call* is one public function or method with valid arguments built from a small seeded
problem (n = m = 3, T = 2, N = 12, P = 2). A *site* is one argument of one call
(``fit(states)``, ``SafetyEnvelope.apply(u)``, ``backward(model.F)``: the model built from a
hostile ``F``, then passed on). A *case* is a site with its argument replaced by a hostile
value of one *kind*: another dtype (complex, object, bool, integers, float16, strings, ...),
NaN/Inf, a huge or tiny magnitude, another shape (empty, extra or missing axes), another
memory layout (Fortran order, strided, reversed, broadcast, read-only, byte-swapped,
unaligned) or no array at all.

:func:`outcome` runs a case and names what it got. Allowed are only

* a result of the documented shape whose numbers are all finite, that pickles back to an
  equal object (a ``Learner`` also writes its state as strict JSON), leaving the arguments
  unchanged; or
* a ``ValueError``, ``TypeError``, ``MemoryError`` or ``IndexError`` (and the documented
  ``EtaSearchError`` of ``solve_eta`` and ``Learner.tell``; at a real-number argument also
  Python's ``OverflowError`` for an int beyond float64) whose message or notes name an
  argument of the call or the call, or say which result overflows float64.

Anything else fails with an ``AssertionError``: a Rust panic (``pyo3_runtime.PanicException``),
another exception, NaN or Inf in a result, a warning, an argument changed in place. A crash
would end the process.

``tests/test_hostile.py`` runs the whole catalogue at every site and hypothesis property tests
of random hostile arrays. Run as a script from the checkout, ``python tests/hostile_cases.py``
tries the catalogue and prints how many cases of each kind were tried and what they got (the
figures of the docs' "Reliability" page).
"""

from __future__ import annotations

import copy
import functools
import json
import math
import pickle
import re
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

import ilqg_rs
from problems import MODEL_FIELDS, random_controller, random_model

n = m = 3
T = 2
N = 12
P = 2

#: The exceptions a bad argument may raise (subclasses included: NotPositiveDefinite and
#: EnvelopeViolation are ValueErrors).
ALLOWED = (ValueError, TypeError, MemoryError, IndexError)

CONTROLLER_FIELDS = ("K", "k", "cov")


# ---------------------------------------------------------------------------------------------
# The valid problem
# ---------------------------------------------------------------------------------------------


@functools.cache
def problem() -> dict[str, Any]:
    """Valid arrays of every kind the API takes (each call's ``args`` copies them): a batch
    of a damped linear system explored around ``x0``, its squared distance to a goal as cost,
    linear tool points, a random controller and a random local model."""
    rng = np.random.default_rng(0)
    x0 = np.array([10.0, -20.0, 30.0])
    goal = x0 + np.array([5.0, -3.0, 2.0])
    J = rng.standard_normal((P, 3, n))  # tool point p = J_p x + c_p
    c = rng.standard_normal((P, 3))
    X = np.zeros((N, T + 1, n))
    U = np.zeros((N, T, m))
    X[:, 0] = x0
    for t in range(T):
        U[:, t] = x0 + rng.standard_normal((N, m))
        X[:, t + 1] = X[:, t] + 0.5 * (U[:, t] - X[:, t]) + 0.01 * rng.standard_normal((N, n))
    points = np.einsum("pin,stn->stpi", J, X) + c
    targets = np.einsum("pin,n->pi", J, goal) + c
    K, k, cov = random_controller(rng, T, n, m)
    return dict(
        x0=x0,
        states=X,
        actions=U,
        costs=np.sum((X - goal) ** 2, axis=2),
        tool_points=points,
        targets=targets,
        controller=dict(K=K, k=k, cov=cov),
        model=random_model(rng, T, n, m),
        limits=np.stack([x0 - 90.0, x0 + 90.0], axis=1),
    )


def task_learner(**kw: Any) -> ilqg_rs.Learner:
    p = problem()
    return ilqg_rs.Learner(
        p["x0"], cost_model="task", targets=p["targets"], horizon=T, n_samples=N, seed=1, epsilon=10.0, **kw
    )


def state_learner(**kw: Any) -> ilqg_rs.Learner:
    return ilqg_rs.Learner(problem()["x0"], horizon=T, n_samples=N, seed=1, epsilon=10.0, **kw)


@functools.cache
def told(cost_model: str) -> ilqg_rs.Learner:
    """A line-search learner whose candidates await evaluation (copied before each use)."""
    p = problem()
    learner = task_learner() if cost_model == "task" else state_learner()
    if cost_model == "task":
        learner.tell(p["states"], p["actions"], p["costs"], p["tool_points"])
    else:
        learner.tell(p["states"], p["actions"], p["costs"])
    assert len(learner.candidates) >= 2
    return learner


def evaluation(cost_model: str) -> dict[str, np.ndarray]:
    """Noise-free rollouts of the pending candidates, as ``evaluate`` takes them."""
    p = problem()
    count = len(told(cost_model).candidates)
    rows = np.arange(count) % N
    return dict(costs=p["costs"][rows], states=p["states"][rows], tool_points=p["tool_points"][rows])


# ---------------------------------------------------------------------------------------------
# Checks of results
# ---------------------------------------------------------------------------------------------


def finite(what: str, value: Any) -> None:
    """Every number in ``value`` (arrays, floats, lists, dicts, None) is finite."""
    if value is None or isinstance(value, (bool, str)):
        return
    if isinstance(value, dict):
        for key, item in value.items():
            finite(f"{what}.{key}", item)
        return
    if isinstance(value, (list, tuple)):
        for item in value:
            finite(what, item)
        return
    array = np.asarray(value)
    assert array.dtype.kind in "biuf", f"{what}: dtype {array.dtype}"
    assert np.all(np.isfinite(array)), f"{what}: NaN or Inf in a result"


def check_controller(c: Any, what: str = "controller") -> None:
    assert isinstance(c, ilqg_rs.LinearGaussian), what
    t, a, s = c.horizon, c.action_dim, c.state_dim
    assert c.K.shape == (t, a, s) and c.k.shape == (t, a), what
    assert c.cov.shape == (t, a, a) and c.sqrt_cov.shape == (t, a, a), what
    for name in ("K", "k", "cov", "sqrt_cov"):
        finite(f"{what}.{name}", getattr(c, name))
    assert pickle.loads(pickle.dumps(c)) == c, f"{what}: pickling changed it"


def check_model(model: Any, what: str = "model") -> None:
    assert isinstance(model, ilqg_rs.LocalModel), what
    t, a, s = model.horizon, model.action_dim, model.state_dim
    shapes = dict(
        F=(t, s, s + a),
        f=(t, s),
        dyn_cov=(t, s, s),
        cost_zz=(t, s + a, s + a),
        cost_z=(t, s + a),
        final_xx=(s, s),
        final_x=(s,),
        x0_mean=(s,),
        x0_cov=(s, s),
    )
    for name, shape in shapes.items():
        value = getattr(model, name)
        assert value.shape == shape, f"{what}.{name}: {value.shape} != {shape}"
        finite(f"{what}.{name}", value)
    for name in ("cost_r2", "cost_rmse"):
        value = getattr(model, name)
        if value is not None:
            assert value.shape == (t,), f"{what}.{name}"
            finite(f"{what}.{name}", value)
    assert pickle.loads(pickle.dumps(model)) == model, f"{what}: pickling changed it"


#: Every field of an iteration's record (its attributes; ``to_dict`` would show NaN as None).
UPDATE_FIELDS = tuple(name for name in vars(ilqg_rs.Update) if not name.startswith("_") and name != "to_dict")


def check_update(update: Any) -> None:
    assert isinstance(update, ilqg_rs.Update)
    for name in UPDATE_FIELDS:
        finite(f"update.{name}", getattr(update, name))


def check_learner(learner: Any) -> None:
    assert isinstance(learner, ilqg_rs.Learner)
    check_controller(learner.controller)
    for i, c in enumerate(learner.candidates):
        check_controller(c, f"candidates[{i}]")
    json.dumps(learner.__getstate__(), allow_nan=False)  # raises on NaN or Inf
    assert copy.deepcopy(learner) == learner, "the state did not read back"


def shape_of(value: Any) -> tuple[int, ...]:
    return np.asarray(value, dtype=float).shape


# ---------------------------------------------------------------------------------------------
# The calls
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Call:
    """One public call: its valid arguments, how to make it, and how to check its result."""

    name: str
    args: Callable[[], dict[str, Any]]
    invoke: Callable[[dict[str, Any]], Any]
    check: Callable[[Any, dict[str, Any]], None]
    #: The arguments hostile arrays replace (keys of ``args()``).
    arrays: tuple[str, ...]
    #: Integer and real-number arguments (keys of ``args()``), replaced by hostile numbers.
    integers: tuple[str, ...] = ()
    reals: tuple[str, ...] = ()
    #: Further exceptions the call documents.
    also: tuple[type[BaseException], ...] = ()
    #: Words an error message may use instead of an argument's name.
    words: tuple[str, ...] = ()


def lg(a: dict[str, Any]) -> ilqg_rs.LinearGaussian:
    return ilqg_rs.LinearGaussian(a["K"], a["k"], a["cov"])


def lm(a: dict[str, Any]) -> ilqg_rs.LocalModel:
    return ilqg_rs.LocalModel(*[a[name] for name in MODEL_FIELDS])


def controller_and_model(scalar: str | None) -> dict[str, Any]:
    p = problem()
    args = {**copy.deepcopy(p["controller"]), **copy.deepcopy(p["model"])}
    if scalar:
        args[scalar] = 1.0
    return args


def fit_args(task: bool) -> Callable[[], dict[str, Any]]:
    def make() -> dict[str, Any]:
        p = problem()
        args: dict[str, Any] = {name: p[name].copy() for name in ("states", "actions", "costs")}
        args["ridge"] = 1e-6
        if task:
            args.update(
                tool_points=p["tool_points"].copy(),
                targets=p["targets"].copy(),
                reference_states=p["states"][0].copy(),
                reference_points=p["tool_points"][0].copy(),
                v=0.1,
                alpha=1e-7,
            )
        return args

    return make


def invoke_fit(a: dict[str, Any]) -> Any:
    a = dict(a)
    model = "task" if "targets" in a else "state"
    return ilqg_rs.fit(a.pop("states"), a.pop("actions"), a.pop("costs"), model, a.pop("ridge"), **a)


def check_distance_cost(result: Any, a: dict[str, Any]) -> None:
    assert result.shape == shape_of(a["d"])
    finite("distance_cost", result)


def check_act(result: Any, a: dict[str, Any]) -> None:
    assert result.shape == (*shape_of(a["x"])[:-1], m)
    finite("act", result)


def check_apply(result: Any, a: dict[str, Any]) -> None:
    assert result.shape == shape_of(a["u"])
    finite("apply", result)


def check_contains(result: Any, a: dict[str, Any]) -> None:
    shape = shape_of(a["u"])
    if len(shape) == 1:
        assert isinstance(result, bool)
    else:
        assert result.shape == shape[:1] and result.dtype == bool


def check_envelope(result: Any, a: dict[str, Any]) -> None:
    assert isinstance(result, ilqg_rs.SafetyEnvelope)
    for name in ("low", "high", "max_step", "center", "max_distance"):
        value = getattr(result, name)
        if value is not None:
            assert value.shape == (result.dim,)
            finite(name, value)
    assert pickle.loads(pickle.dumps(result)) == result


def envelope_args() -> dict[str, Any]:
    x0 = problem()["x0"]
    return dict(
        low=x0 - 90.0, high=x0 + 90.0, max_step=np.full(m, 30.0), center=x0.copy(), max_distance=np.full(m, 60.0)
    )


def make_envelope(a: dict[str, Any]) -> ilqg_rs.SafetyEnvelope:
    return ilqg_rs.SafetyEnvelope(a["low"], a["high"], a["max_step"], a["center"], a["max_distance"])


def commands(batch: bool) -> Callable[[], dict[str, Any]]:
    def make() -> dict[str, Any]:
        x0 = problem()["x0"]
        u, x = x0 + np.array([40.0, -5.0, 0.5]), x0 + 1.0
        if batch:
            return dict(u=np.stack([u, x0, x0 - 100.0]), x=np.stack([x, x0, x0]))
        return dict(u=u, x=x)

    return make


def act_args(batch: bool) -> Callable[[], dict[str, Any]]:
    def make() -> dict[str, Any]:
        x = problem()["x0"].copy()
        noise = np.array([0.5, -1.0, 2.0])
        if batch:
            return dict(t=1, x=np.stack([x, x + 1.0]), noise=np.stack([noise, -noise]))
        return dict(t=1, x=x, noise=noise)

    return make


#: The Learner's real-number settings (and those of the task model), with valid values.
LEARNER_REALS = dict(cov_ini=1.0, epsilon=10.0, ridge=1e-6, margin=0.0, line_search_grow=4.0, bound_margin=1.0)
TASK_REALS = dict(v=0.1, alpha=1e-7, exploration_distance=100.0)


def learner_args(task: bool) -> Callable[[], dict[str, Any]]:
    def make() -> dict[str, Any]:
        p = problem()
        args: dict[str, Any] = dict(x0=p["x0"].copy(), horizon=T, n_samples=N, seed=1, **LEARNER_REALS)
        if task:
            args.update(targets=p["targets"].copy(), **TASK_REALS)
        else:
            args.update(u0=p["x0"] + 1.0, bounds=p["limits"].copy())
        return args

    return make


def make_learner(a: dict[str, Any]) -> ilqg_rs.Learner:
    a = dict(a)
    if "targets" in a:
        a["cost_model"] = "task"
    return ilqg_rs.Learner(**a)


def checked_learner(result: Any, a: dict[str, Any]) -> None:
    check_learner(result)
    noise = result.sample_noise()
    assert noise.shape == (result.n_samples, result.horizon, result.action_dim)
    finite("sample_noise", noise)


def check_noise(result: Any, a: dict[str, Any]) -> None:
    count = N if a["count"] is None else int(a["count"])
    assert result.shape == (count, T, m)
    finite("sample_noise", result)


def tell_args(task: bool) -> Callable[[], dict[str, Any]]:
    def make() -> dict[str, Any]:
        p = problem()
        args = {name: p[name].copy() for name in ("states", "actions", "costs")}
        if task:
            args["tool_points"] = p["tool_points"].copy()
        return args

    return make


def invoke_tell(task: bool) -> Callable[[dict[str, Any]], Any]:
    def run(a: dict[str, Any]) -> Any:
        learner = task_learner() if task else state_learner()
        update = learner.tell(*[a[name] for name in ("states", "actions", "costs") if name in a], a.get("tool_points"))
        return learner, update

    return run


def check_told(result: Any, a: dict[str, Any]) -> None:
    learner, update = result
    check_update(update)
    check_learner(learner)


def evaluate_args(cost_model: str) -> Callable[[], dict[str, Any]]:
    def make() -> dict[str, Any]:
        rollouts = evaluation(cost_model)
        return rollouts if cost_model == "task" else {"costs": rollouts["costs"]}

    return make


def invoke_evaluate(cost_model: str) -> Callable[[dict[str, Any]], Any]:
    def run(a: dict[str, Any]) -> Any:
        learner = copy.deepcopy(told(cost_model))
        return learner, learner.evaluate(a["costs"], a.get("states"), a.get("tool_points"))

    return run


def invoke_evaluation_complete(a: dict[str, Any]) -> Any:
    return copy.deepcopy(told("state")).evaluation_complete(a["costs"])


def set_bounds(a: dict[str, Any]) -> Any:
    learner = state_learner()
    learner.bounds = a["bounds"]
    return learner


def check_bounds(result: Any, a: dict[str, Any]) -> None:
    check_learner(result)
    if a["bounds"] is None:
        assert result.bounds is None
    else:
        assert result.bounds.shape == (m, 2)
        finite("bounds", result.bounds)


def downstream(function: str) -> Callable[[dict[str, Any]], Any]:
    """A function of a model and controllers, both built from (possibly hostile) arrays."""

    def run(a: dict[str, Any]) -> Any:
        model, prev = lm(a), lg(a)
        if function == "backward":
            return ilqg_rs.backward(model, prev, a["eta"])
        if function == "kl_divergence":
            new = ilqg_rs.LinearGaussian(prev.K * 0.5, prev.k + 1.0, prev.cov)
            return ilqg_rs.kl_divergence(new, prev, model), ilqg_rs.kl_divergence(prev, new, model)
        if function == "solve_eta":
            return ilqg_rs.solve_eta(model, prev, a["epsilon"])
        if function == "state_marginals":
            return ilqg_rs.state_marginals(model, prev)
        return ilqg_rs.expected_cost(model, prev)

    return run


def check_downstream(function: str) -> Callable[[Any, dict[str, Any]], None]:
    def check(result: Any, a: dict[str, Any]) -> None:
        if function == "backward":
            check_controller(result)
        elif function == "solve_eta":
            controller, eta, kl = result
            check_controller(controller)
            assert eta > 0 and kl >= 0
            finite("solve_eta", [eta, kl])
        elif function == "state_marginals":
            means, covs = result
            t, s = len(means) - 1, means.shape[1]
            assert means.shape == (t + 1, s) and covs.shape == (t + 1, s, s)
            finite("state_marginals", [means, covs])
        elif function == "kl_divergence":
            assert all(kl >= 0 for kl in result)
            finite("kl_divergence", list(result))
        else:
            assert isinstance(result, float)
            finite("expected_cost", result)

    return check


def _calls() -> list[Call]:
    fields = CONTROLLER_FIELDS + MODEL_FIELDS
    calls = [
        Call(
            "LinearGaussian",
            lambda: copy.deepcopy(problem()["controller"]),
            lg,
            lambda r, a: check_controller(r),
            CONTROLLER_FIELDS,
        ),
        Call(
            "LinearGaussian.act",
            act_args(False),
            lambda a: lg(problem()["controller"]).act(a["t"], a["x"], a["noise"]),
            check_act,
            ("x", "noise"),
            integers=("t",),
        ),
        Call(
            "LinearGaussian.act (batch)",
            act_args(True),
            lambda a: lg(problem()["controller"]).act(a["t"], a["x"], a["noise"]),
            check_act,
            ("x", "noise"),
        ),
        Call(
            "LinearGaussian.act (envelope)",
            act_args(True),
            lambda a: make_envelope_controller().act(a["t"], a["x"], a["noise"]),
            check_act,
            ("x", "noise"),
            words=("safety envelope",),
        ),
        Call(
            "LocalModel",
            lambda: copy.deepcopy(problem()["model"]),
            lm,
            lambda r, a: check_model(r),
            MODEL_FIELDS,
        ),
        Call(
            "fit",
            fit_args(False),
            invoke_fit,
            lambda r, a: check_model(r),
            ("states", "actions", "costs"),
            reals=("ridge",),
        ),
        Call(
            "fit (task)",
            fit_args(True),
            invoke_fit,
            lambda r, a: check_model(r),
            ("states", "actions", "costs", "tool_points", "targets", "reference_states", "reference_points"),
            reals=("v", "alpha"),
        ),
        Call(
            "distance_cost",
            lambda: dict(d=np.array([0.0, 0.5, 3.0, 1e3]), v=0.1, alpha=1e-7),
            lambda a: ilqg_rs.distance_cost(a["d"], a["v"], a["alpha"]),
            check_distance_cost,
            ("d",),
            reals=("v", "alpha"),
        ),
        Call(
            "SafetyEnvelope",
            envelope_args,
            make_envelope,
            check_envelope,
            ("low", "high", "max_step", "center", "max_distance"),
        ),
    ]
    for batch in (False, True):
        suffix = " (batch)" if batch else ""
        calls += [
            Call(
                f"SafetyEnvelope.apply{suffix}",
                commands(batch),
                lambda a: make_envelope(envelope_args()).apply(a["u"], a["x"]),
                check_apply,
                ("u", "x"),
                words=("safety envelope",),
            ),
            Call(
                f"SafetyEnvelope.contains{suffix}",
                commands(batch),
                lambda a: make_envelope(envelope_args()).contains(a["u"], a["x"]),
                check_contains,
                ("u", "x"),
            ),
        ]
    calls += [
        Call(
            "Learner",
            learner_args(False),
            make_learner,
            checked_learner,
            ("x0", "u0", "bounds"),
            integers=("horizon", "n_samples", "seed"),
            reals=tuple(LEARNER_REALS),
        ),
        Call(
            "Learner (task)",
            learner_args(True),
            make_learner,
            checked_learner,
            ("x0", "targets"),
            reals=tuple(TASK_REALS),
        ),
        Call(
            "Learner.sample_noise",
            lambda: dict(count=5),
            lambda a: state_learner().sample_noise(a["count"]),
            check_noise,
            (),
            integers=("count",),
        ),
        Call(
            "Learner.tell",
            tell_args(False),
            invoke_tell(False),
            check_told,
            ("states", "actions", "costs"),
            also=(ilqg_rs.EtaSearchError,),
            words=("epsilon", "eta"),
        ),
        Call(
            "Learner.tell (task)",
            tell_args(True),
            invoke_tell(True),
            check_told,
            ("states", "actions", "costs", "tool_points"),
            also=(ilqg_rs.EtaSearchError,),
            words=("epsilon", "eta"),
        ),
        Call("Learner.evaluate", evaluate_args("state"), invoke_evaluate("state"), check_told, ("costs",)),
        Call(
            "Learner.evaluate (task)",
            evaluate_args("task"),
            invoke_evaluate("task"),
            check_told,
            ("costs", "states", "tool_points"),
        ),
        Call(
            "Learner.evaluation_complete",
            evaluate_args("state"),
            invoke_evaluation_complete,
            check_bool,
            ("costs",),
        ),
        Call("Learner.bounds", lambda: dict(bounds=problem()["limits"].copy()), set_bounds, check_bounds, ("bounds",)),
    ]
    scalars = {"backward": "eta", "solve_eta": "epsilon"}
    for function in ("backward", "kl_divergence", "solve_eta", "state_marginals", "expected_cost"):
        scalar = scalars.get(function)
        calls.append(
            Call(
                function,
                functools.partial(controller_and_model, scalar),
                downstream(function),
                check_downstream(function),
                fields,
                reals=(scalar,) if scalar else (),
                also=(ilqg_rs.EtaSearchError,) if function == "solve_eta" else (),
                words=("model", "controller", "prev", "new", "eta", "epsilon"),
            )
        )
    return calls


def make_envelope_controller() -> ilqg_rs.LinearGaussian:
    return lg(problem()["controller"]).with_envelope(make_envelope(envelope_args()))


def check_bool(result: Any, a: dict[str, Any]) -> None:
    assert isinstance(result, bool)


CALLS: list[Call] = _calls()


@dataclass(frozen=True)
class Site:
    call: Call
    arg: str

    @property
    def family(self) -> str:
        """``"array"``, ``"integer"`` or ``"real"``: which catalogue applies."""
        if self.arg in self.call.integers:
            return "integer"
        return "real" if self.arg in self.call.reals else "array"

    @property
    def name(self) -> str:
        call = self.call.name
        return f"{call}({self.arg})" if "(" not in call else call.replace(")", f", {self.arg})")

    def valid(self) -> Any:
        return self.call.args()[self.arg]


SITES: list[Site] = [Site(call, arg) for call in CALLS for arg in call.arrays + call.integers + call.reals]


# ---------------------------------------------------------------------------------------------
# Outcomes
# ---------------------------------------------------------------------------------------------


#: An overflow names the quantity that overflowed (``"state marginals: the result overflows
#: float64 ..."``): no single argument is to blame.
OVERFLOW = "the result overflows float64"


def names_an_argument(error: BaseException, call: Call) -> bool:
    """Whether the message (or a note) names an argument of the call or the call itself, or
    says that a result overflows."""
    text = " ".join([str(error), *getattr(error, "__notes__", [])])
    if OVERFLOW in text:
        return True
    words = {*call.args(), *call.words, *re.findall(r"\w+", call.name.split(" ")[0])}
    return any(re.search(rf"(?<![\w.]){re.escape(word)}(?!\w)", text) for word in words)


def snapshot(value: Any) -> Any:
    return value.copy() if isinstance(value, np.ndarray) else None


def unchanged(before: Any, after: Any) -> bool:
    """The same bytes (NaN included; for object arrays the same objects)."""
    if isinstance(before, np.ndarray):
        return before.shape == after.shape and before.tobytes() == np.ascontiguousarray(after).tobytes()
    return True


def outcome(site: Site, value: Any) -> str:
    """Runs ``site`` with ``value`` as its argument; returns ``"result"`` or the exception's
    class name, and fails (AssertionError) on any outcome not allowed."""
    return outcome_of_args(site, {**site.call.args(), site.arg: value})


def outcome_of_args(site: Site, args: dict[str, Any]) -> str:
    """:func:`outcome` for the site's call with all of ``args`` given (several may be
    hostile)."""
    call = site.call
    before = {name: snapshot(value) for name, value in args.items()}
    # A real-number argument beyond float64 (an int of 400 digits) is Python's OverflowError.
    numbers = (OverflowError,) if call.reals else ()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            result = call.invoke(args)
    except ALLOWED + call.also + numbers as error:
        assert names_an_argument(error, call), f"{site.name}: the error names no argument: {error!r}"
        return type(error).__name__
    except BaseException as error:  # a PanicException is a BaseException
        raise AssertionError(f"{site.name}: not an allowed outcome: {type(error).__name__}: {error}") from error
    finally:
        for name, value in args.items():
            assert unchanged(before[name], value), f"{site.name}: {name} was changed in place"
    call.check(result, args)
    return "result"


# ---------------------------------------------------------------------------------------------
# The catalogue of hostile values
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Kind:
    family: str
    label: str
    make: Callable[[np.ndarray], Any]
    #: Applies only to arrays of at least this many dimensions.
    min_ndim: int = 0
    #: The same numbers in the same shape (only their memory or container differs).
    same_values: bool = False


def _one(valid: np.ndarray, value: float) -> np.ndarray:
    out = valid.astype(float).copy()
    if out.size:
        out.flat[out.size // 2] = value
    return out


def _scaled(factor: float) -> Callable[[np.ndarray], np.ndarray]:
    def make(valid: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            return valid * factor

    return make


def _unaligned(valid: np.ndarray) -> np.ndarray:
    data = np.ascontiguousarray(valid, dtype=np.float64)
    buffer = bytearray(data.nbytes + 1)
    buffer[1:] = data.tobytes()
    return np.frombuffer(buffer, dtype=np.float64, count=data.size, offset=1).reshape(valid.shape)


def _strided(valid: np.ndarray) -> np.ndarray:
    wide = np.repeat(valid[..., None], 2, axis=-1)
    return wide[..., 0] if valid.ndim else wide[0]


def _grow(axis: int) -> Callable[[np.ndarray], np.ndarray]:
    def make(valid: np.ndarray) -> np.ndarray:
        return np.concatenate([valid, np.take(valid, [0], axis=axis)], axis=axis)

    return make


def _readonly(valid: np.ndarray) -> np.ndarray:
    out = valid.copy()
    out.setflags(write=False)
    return out


class _Raises:
    """An object whose conversion to an array fails."""

    def __array__(self, *args: Any, **kwargs: Any) -> np.ndarray:
        raise ValueError("this object is not an array")


class _ComplexInside:
    """An object that converts to a complex array."""

    def __array__(self, *args: Any, **kwargs: Any) -> np.ndarray:
        return np.array([1.0 + 2.0j, 3.0])


KINDS: list[Kind] = [
    # dtype
    Kind("dtype", "complex128", lambda v: v + 1j),
    Kind("dtype", "complex128, zero imaginary part", lambda v: v.astype(complex)),
    Kind("dtype", "complex64", lambda v: (v + 1j).astype(np.complex64)),
    Kind("dtype", "object of floats", lambda v: v.astype(object)),
    Kind("dtype", "object of None", lambda v: np.full(v.shape, None, dtype=object)),
    Kind("dtype", "str", lambda v: v.astype(str)),
    Kind("dtype", "bytes", lambda v: v.astype("S")),
    Kind("dtype", "datetime64", lambda v: np.zeros(v.shape, dtype="M8[s]")),
    Kind("dtype", "timedelta64", lambda v: np.zeros(v.shape, dtype="m8[s]")),
    Kind("dtype", "structured", lambda v: np.zeros(v.shape, dtype=[("a", "f8")])),
    Kind("dtype", "bool", lambda v: v > 0),
    Kind("dtype", "int8", lambda v: np.clip(np.round(v), -128, 127).astype(np.int8)),
    Kind("dtype", "int64", lambda v: np.round(v).astype(np.int64)),
    Kind("dtype", "uint8", lambda v: np.clip(np.round(v), 0, 255).astype(np.uint8)),
    Kind("dtype", "uint64 maximum", lambda v: np.full(v.shape, 2**64 - 1, dtype=np.uint64)),
    Kind("dtype", "int64 minimum", lambda v: np.full(v.shape, -(2**63), dtype=np.int64)),
    Kind("dtype", "float16", lambda v: v.astype(np.float16)),
    Kind("dtype", "float32", lambda v: v.astype(np.float32)),
    Kind("dtype", "longdouble beyond float64", lambda v: np.full(v.shape, np.longdouble("1e4000"))),
    Kind("dtype", "big-endian float64", lambda v: v.astype(">f8"), same_values=True),
    # non-finite
    Kind("non-finite", "one NaN", lambda v: _one(v, math.nan)),
    Kind("non-finite", "one +Inf", lambda v: _one(v, math.inf)),
    Kind("non-finite", "one -Inf", lambda v: _one(v, -math.inf)),
    Kind("non-finite", "all NaN", lambda v: np.full(v.shape, math.nan)),
    Kind("non-finite", "NaN in float32", lambda v: _one(v, math.nan).astype(np.float32)),
    # magnitude
    Kind("magnitude", "x 1e300", _scaled(1e300)),
    Kind("magnitude", "x 1e154 (squares overflow)", _scaled(1e154)),
    Kind("magnitude", "x 1e-300", _scaled(1e-300)),
    Kind("magnitude", "x 1e-320 (subnormal)", _scaled(1e-320)),
    Kind("magnitude", "one 1.79e308", lambda v: _one(v, 1.79e308)),
    Kind("magnitude", "all 1.79e308", lambda v: np.full(v.shape, 1.79e308)),
    Kind("magnitude", "all -1.79e308", lambda v: np.full(v.shape, -1.79e308)),
    Kind("magnitude", "all 5e-324", lambda v: np.full(v.shape, 5e-324)),
    Kind("magnitude", "all zero", lambda v: np.zeros(v.shape)),
    Kind("magnitude", "negated", lambda v: -v),
    Kind("magnitude", "plus 1e300", lambda v: v + 1e300),
    # shape
    Kind("shape", "empty first axis", lambda v: v[:0], min_ndim=1),
    Kind("shape", "empty last axis", lambda v: v[..., :0], min_ndim=1),
    Kind("shape", "size 0 on every axis", lambda v: np.zeros((0,) * max(v.ndim, 1))),
    Kind("shape", "0-d array", lambda v: np.array(1.0)),
    Kind("shape", "Python float", lambda v: 1.0),
    Kind("shape", "extra leading axis", lambda v: v[None]),
    Kind("shape", "extra trailing axis", lambda v: v[..., None]),
    Kind("shape", "first axis removed", lambda v: v[0], min_ndim=1),
    Kind("shape", "flattened", lambda v: v.ravel()),
    Kind("shape", "first axis + 1", _grow(0), min_ndim=1),
    Kind("shape", "last axis + 1", _grow(-1), min_ndim=1),
    Kind("shape", "transposed", lambda v: v.T),
    # layout
    Kind("layout", "Fortran order", np.asfortranarray, same_values=True),
    Kind("layout", "strided view", _strided, same_values=True),
    Kind("layout", "reversed (negative strides)", lambda v: v[::-1], min_ndim=1),
    Kind("layout", "broadcast (zero strides)", lambda v: np.broadcast_to(v[:1], v.shape), min_ndim=1),
    Kind("layout", "read-only", _readonly, same_values=True),
    Kind("layout", "unaligned", _unaligned, same_values=True),
    Kind("layout", "nested lists", lambda v: v.tolist(), same_values=True),
    # not an array
    Kind("not an array", "None", lambda v: None),
    Kind("not an array", "a string", lambda v: "abc"),
    Kind("not an array", "a dict", lambda v: {"a": 1.0}),
    Kind("not an array", "an object", lambda v: object()),
    Kind("not an array", "ragged lists", lambda v: [[1.0], [1.0, 2.0]]),
    Kind("not an array", "a list with a string", lambda v: [1.0, "a"]),
    Kind("not an array", "a generator", lambda v: (x for x in [1.0, 2.0])),
    Kind("not an array", "__array__ raises", lambda v: _Raises()),
    Kind("not an array", "__array__ gives complex", lambda v: _ComplexInside()),
]

FAMILIES = (*dict.fromkeys(kind.family for kind in KINDS), "integer", "real number")


#: Hostile integers (sizes, seeds, time steps).
INTEGER_KINDS: list[Kind] = [
    Kind("integer", label, lambda v, value=value: value)
    for label, value in [
        ("-1", -1),
        ("0", 0),
        ("1", 1),
        ("2**31", 2**31),
        ("10**10", 10**10),
        ("2**63", 2**63),
        ("2**64", 2**64),
        ("10**30", 10**30),
        ("-10**30", -(10**30)),
        ("numpy int64", np.int64(2)),
        ("numpy uint64 maximum", np.uint64(2**64 - 1)),
        ("True", True),
        ("1.5", 1.5),
        ("numpy float64", np.float64(2.0)),
        ("'3'", "3"),
        ("None", None),
        ("3+0j", 3 + 0j),
        ("an array of one", np.array([2])),
    ]
]

#: Hostile real numbers (eta, epsilon, ridge, v, alpha and the Learner's settings).
REAL_KINDS: list[Kind] = [
    Kind("real number", label, lambda v, value=value: value)
    for label, value in [
        ("NaN", math.nan),
        ("+Inf", math.inf),
        ("-Inf", -math.inf),
        ("-1", -1.0),
        ("0", 0.0),
        ("5e-324", 5e-324),
        ("1e-300", 1e-300),
        ("1e300", 1e300),
        ("1.79e308", 1.79e308),
        ("10**400 (an int)", 10**400),
        ("numpy NaN", np.float64(math.nan)),
        ("numpy float32", np.float32(2.0)),
        ("True", True),
        ("'a'", "a"),
        ("None", None),
        ("1+1j", 1 + 1j),
        ("an array of one", np.array([2.0])),
    ]
]


def cases(site: Site) -> Iterator[tuple[Kind, Any]]:
    """The catalogue's hostile values for one site."""
    if site.family != "array":
        yield from ((kind, kind.make(None)) for kind in (INTEGER_KINDS if site.family == "integer" else REAL_KINDS))
        return
    valid = np.asarray(site.valid())
    for kind in KINDS:
        if valid.ndim >= kind.min_ndim:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore")
                value = kind.make(valid)
            yield kind, value


# ------------------------------------------------------------------ corrupted files

#: What a file corruption may give: the file read as a valid object, or a ValueError naming it.
FILE_OUTCOMES = ("read", "ValueError naming the file")


def corrupted(data: bytes) -> Iterator[tuple[str, bytes]]:
    """Corruptions of the file ``data`` (a JSON document or JSON lines), each with its kind:
    truncations, bytes flipped, digits changed, non-UTF-8 bytes, non-finite and huge numbers,
    numbers turned into strings, deep nesting, keys dropped, an empty or binary file."""
    text = data.decode("utf-8")
    yield "empty file", b""
    yield "binary", bytes(range(256))
    yield "a BOM and garbage", b"\xef\xbb\xbf\x00\x01"
    yield "not UTF-8 inside", data[: len(data) // 2] + b"\xff\xfe" + data[len(data) // 2 :]
    for fraction in (0.1, 0.25, 0.5, 0.75, 0.9, 0.99):
        yield f"truncated at {fraction:g}", data[: int(len(data) * fraction)]
    digits = [i for i, c in enumerate(text) if c.isdigit()]
    for k in range(0, len(digits), max(1, len(digits) // 12))[:12]:
        i = digits[k]
        yield f"digit {k} changed", (text[:i] + str((int(text[i]) + 1) % 10) + text[i + 1 :]).encode()
    for k, position in enumerate(range(0, len(data), max(1, len(data) // 10))[:10]):
        flipped = bytearray(data)
        flipped[position] ^= 0x20
        yield f"byte {k} flipped", bytes(flipped)
    numbers = list(re.finditer(r"(?<![\w.])-?\d+\.\d+(?:[eE][-+]?\d+)?", text))
    for replacement in ("NaN", "Infinity", "-Infinity", "1e300", "1e999", "-5.0", '"1.0"', "null", "true", "[]"):
        for which in (0, len(numbers) // 2, len(numbers) - 1):
            if numbers:
                found = numbers[which]
                changed = text[: found.start()] + replacement + text[found.end() :]
                yield f"number {which} -> {replacement}", changed.encode()
    yield "nested 100000 deep", ("[" * 100000 + "]" * 100000).encode()
    yield "a nested value 100000 deep", text.replace("{", '{"deep": ' + "[" * 100000 + "]" * 100000 + ", ", 1).encode()
    for key in sorted(set(re.findall(r'"(\w+)":', text)))[:12]:
        yield f"key {key!r} renamed", text.replace(f'"{key}":', f'"{key}_":', 1).encode()


def file_outcome(read: Callable[[str], Any], path: str, data: bytes) -> str:
    """Writes ``data`` to ``path`` and reads it: ``"read"``, or ``"ValueError naming the
    file"``; anything else (another exception, a ValueError that does not name the file) is an
    ``AssertionError``."""
    with open(path, "wb") as handle:
        handle.write(data)
    try:
        read(path)
    except ValueError as error:
        if repr(path) not in str(error) and path not in str(error):
            raise AssertionError(f"a ValueError that does not name the file: {error}") from error
        return FILE_OUTCOMES[1]
    except Exception as error:
        raise AssertionError(f"{type(error).__name__} reading a corrupted file: {error}") from error
    return FILE_OUTCOMES[0]


def tally() -> tuple[Counter[tuple[str, str]], Counter[str]]:
    """Every case of the catalogue: counts per (family, outcome) and cases per family."""
    outcomes: Counter[tuple[str, str]] = Counter()
    tried: Counter[str] = Counter()
    for site in SITES:
        for kind, value in cases(site):
            outcomes[kind.family, outcome(site, value)] += 1
            tried[kind.family] += 1
    return outcomes, tried


#: The columns of the printed table: outcomes grouped by the class callers catch.
COLUMNS = {
    "finite result": ("result",),
    "ValueError": ("ValueError", "NotPositiveDefinite", "EnvelopeViolation"),
    "TypeError": ("TypeError",),
    "MemoryError": ("MemoryError",),
    "IndexError": ("IndexError",),
    "EtaSearchError": ("EtaSearchError",),
    "OverflowError": ("OverflowError",),
}


def main() -> None:
    """Prints the catalogue's figures as a Markdown table (the docs' reliability page)."""
    outcomes, tried = tally()
    kinds = Counter(kind.family for kind in KINDS + INTEGER_KINDS + REAL_KINDS)
    known = set().union(*COLUMNS.values())
    assert all(name in known for _, name in outcomes), "an outcome outside the table"
    print(f"{len(SITES)} sites in {len(CALLS)} calls, {sum(kinds.values())} kinds, {sum(tried.values())} cases")
    print("| input | kinds | cases | " + " | ".join(COLUMNS) + " |")
    print("|---|---:|---:|" + "---:|" * len(COLUMNS))
    for family in (*FAMILIES, "all"):
        families = FAMILIES if family == "all" else (family,)
        cells = [sum(outcomes[f, name] for f in families for name in group) for group in COLUMNS.values()]
        counts = [sum(kinds[f] for f in families), sum(tried[f] for f in families), *cells]
        print(f"| {family} | " + " | ".join(f"{c:,}" for c in counts) + " |")


if __name__ == "__main__":
    main()
