"""The learning loop: drive a ``Learner`` against an environment until the tolerance.

Notation: state ``x`` (n), action ``u`` (m), horizon ``T``, samples ``N``.

The environment is an :class:`ilqg_rs.Environment` (``state_dim``, ``action_dim``, ``reset()``,
``step(u)``, ``distance(x)``), optionally with ``tool_points(x)``, ``joint_limits`` and a
batched ``rollouts(controller, noise)`` (:mod:`ilqg_rs.environment`).

Every rollout counts: the batches and every noise-free evaluation of a candidate.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import itertools
import math
import os
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from ilqg_rs import _core
from ilqg_rs.confirm import Confirmation, confirm
from ilqg_rs.environment import (
    Environment,
    action_is_next_state,
    action_units,
    check_environment,
    declares_exact_measurements,
    has_batched_rollouts,
    joint_limits,
    motion_time,
    reports_tool_points,
)
from ilqg_rs.history import History
from ilqg_rs.runlog import Recorder, RunLog
from ilqg_rs.trajectories import Trajectories

__all__ = [
    "before_first_batch",
    "bounds_from_environment",
    "cost_settings",
    "defaults_from_environment",
    "learn",
    "run_settings",
    "stalled",
]

Row = dict[str, Any]

#: On noisy measurements secant steps go on below the tolerance until the measured distance
#: is below this fraction of it (or they end on their own): a success measured just below the
#: tolerance seldom survives its confirmation, and a refuted one costs up to
#: ``max_confirmations`` rollouts and a batch, one more secant step a single rollout
#: (arm-like noise, 60 seeds, median rollouts S / R: 1.0: 40 / 36, 0.7: 40 / 34.5, 0.5: 39 /
#: 34.5, 0.3: 41 / 36.5).
NOISY_SECANT_END = 0.5

#: A run has stalled when each of its last ``STALL_ITERATIONS`` iterations kept the distance
#: above ``STALL_SHRINK`` of the one before, all of them above ``STALL_FLOOR`` times the
#: tolerance: held in a local minimum, typically a path that drove a joint to its limit with
#: the target beyond it. Measured on the kinematic iiwa, task model, 500 seeds each of S and
#: R: the 17 runs of S held at joint 1's limit (60 mm from the target) are found stalled after
#: 4 to 8 iterations, and no run that reaches the tolerance on its own stalls first; with one
#: iteration instead of two, 22 runs of S's first 200 stalled, 15 of them on their way. On the
#: full pose (three tool points, 60 seeds) 0.95 spared one slow run of R a restart and
#: restarted two of S later, for 56 and 46 more rollouts.
STALL_ITERATIONS = 2
STALL_SHRINK = 0.9
STALL_FLOOR = 10.0


def learn(
    env: Environment,
    learner: _core.Learner,
    *,
    v: float | None = None,
    alpha: float | None = None,
    tolerance: float = 0.1,
    max_iterations: int = 16,
    progress: bool = True,
    callback: Callable[[Row], None] | None = None,
    bounds_from_env: bool = True,
    log: str | os.PathLike[str] | RunLog | None = None,
    start_tolerance: float | None = None,
    confirm: bool | None = None,
    confidence: float = 0.99,
    max_confirmations: int = 8,
    restarts: int | None = None,
    horizon_cost: Any = None,
) -> History:
    """Runs ``learner`` on ``env`` until the noise-free distance is below ``tolerance`` (mm)
    or ``max_iterations`` iterations.

    The measured cost is ``l(d) = d^2 + v log(d^2 + alpha)`` of each visited state's distance
    (``ilqg_rs.distance_cost``); ``v`` and ``alpha`` default to the paper's
    ``ilqg_rs.DEFAULT_V = 0.1`` and ``ilqg_rs.DEFAULT_ALPHA = 1e-7``, or to the task model's own
    (``Learner(..., cost_model="task", v=..., alpha=...)``). With ``step_rule="line_search"``
    every candidate is evaluated by one noise-free rollout (stopping early once one reaches the
    tolerance); with the other rules the new controller gets one noise-free rollout per
    iteration to measure its distance. All of them count in ``History.rollouts``.

    The objective is the learner's ``horizon_cost``: by default the cost at the end of the
    horizon, what success is judged by (the distance there); ``horizon_cost="sum"`` counts every
    step alike, an array ``(T+1,)`` weighs them. Given here, it is set on the learner (before its
    first step) and recorded in the history and the run log.

    When the learner has no ``bounds`` and the environment has ``joint_limits`` (an ``(m, 2)``
    array of ``[low, high]``), the learner gets them (unless ``bounds_from_env=False``): its
    mean commands then stay ``learner.bound_margin`` inside the joints' range. A learner whose
    ``action_unit`` was not given takes the environment's (``defaults_from_environment``): its
    exploration, bound margin and reuse width then follow the action space's units or range.

    A step that fails on its batch's numbers (a fit, the eta search) is a rejected iteration
    whose row says why (``failure``); the run ends after ``ilqg_rs.MAX_FAILED_STEPS`` of them
    in a row, or when the KL bound reaches its floor (``History.stop_reason``). An exception
    that escapes (from the environment, say) carries the history so far as its ``history``
    attribute: the rows, the best controller's distance and every rollout spent.

    A success is confirmed, not taken from one measurement: when the measured noise-free
    distance of the controller kept falls below ``tolerance``, the same controller is rolled out
    again (noise-free), at least 3 times, until a one-sided ``confidence`` bound on its distance
    from these fresh measurements is below the tolerance (converged), or its lower bound is not,
    or ``max_confirmations`` rollouts are spent (not converged: learning goes on). These
    rollouts count too. With ``confirm=None`` (default) an environment that declares
    ``exact_measurements = True`` (the simulation without a noise model) needs no repeat;
    ``confirm=True`` always repeats, ``False`` never (one measurement decides). :mod:`ilqg_rs.confirm` has the rule.

    Measurements not declared exact (or ``confirm=True``) are noisy ones: the learner is told so
    (``learner.noisy_measurements = True``), and a batch size it was left to recommend grows to
    the one for noisy measurements (the scalar cost models: 60 instead of 40).

    Measured starts may differ from ``learner.x0`` (a real arm does not return exactly to the
    same pose; its encoders are noisy): every rollout's measured start must lie within
    ``start_tolerance`` of ``x0`` in every coordinate (the state's units: degrees for the
    iiwa), and the regressions use the measured starts. ``start_tolerance=None`` (default) is
    0.1, or any start for an environment that stays where the last rollout ended
    (``env.between_rollouts == "stay"``).

    A run that has stalled far from the target (see ``STALL_ITERATIONS``) begins anew, at most
    ``restarts`` times: the learner restarts from ``x0`` with another seed
    (``Learner.restart``), derived from its own, so the run stays reproducible, and explores
    another first batch; that iteration's row has ``restart = True``, and the rollouts before
    it still count. ``restarts=None`` (default) is 1 for the "task" model with the line
    search, 0 otherwise (the scalar-cost models reject whole batches, which keep the distance
    where it was, on their way).

    With ``log=path``, every completed rollout is appended to the run log at ``path`` as it
    ends, and the learner's state after each update (``ilqg_rs.runlog``). If ``path`` already
    holds a run of the same environment, settings and learner (after a crash or a dropped
    link), the run resumes: the learner takes the logged state, the completed iterations become
    the first rows, and the rollouts already done are not repeated. A log of any other run is
    refused before the first ``env.reset()``, naming what differs; a torn last line is removed
    (``ilqg_rs.runlog.RunLogRepaired`` warning); the log is locked from before the first
    ``env.reset()`` until the run ends, so a second run on it moves nothing.

    Args:
        env: the environment (an ``ilqg_rs.Environment``).
        learner: an ``ilqg_rs.Learner`` whose ``x0`` is the environment's start state (within
            ``start_tolerance``).
        callback: called with each iteration's row.
        log: a run log to write, or to resume from (a path, or an ``ilqg_rs.runlog.RunLog``
            opened to write, whose lock the caller holds and releases).

    Raises:
        TypeError: ``env`` lacks a part of the environment protocol.
        ValueError: bad arguments, the environment's sizes disagree with the learner's, a
            measured start lies farther than ``start_tolerance`` from ``x0``, or the log is not
            a run log or holds another run.
        ilqg_rs.runlog.RunLogLocked: another run is writing the log.
    """
    _check_arguments(env, learner, tolerance, max_iterations)
    restarts = _check_restarts(learner, restarts)
    confirmation = _ConfirmationRule.of(env, confirm, confidence, max_confirmations)
    start_tolerance = _check_start_tolerance(start_tolerance, env)
    if horizon_cost is not None:
        learner.horizon_cost = horizon_cost
    if not confirmation.exact:
        learner.noisy_measurements = True
    defaults_from_environment(learner, env, bounds=bounds_from_env)
    v, alpha = cost_settings(learner, v, alpha)
    _check_task_needs(env, learner)
    settings = _settings(learner, v, alpha)
    # The run log is locked (until the loop ends) and must hold nothing but this run before
    # anything moves; a run it holds gives its rows, rollouts and learner state.
    recorder = Recorder(env, learner, log, settings)
    try:
        start = _start_state(env, learner, start_tolerance)
        initial_distance = float(env.distance(start))
        recorder.begin(initial_distance)
    except BaseException:
        recorder.close()
        raise
    at_start = _staying_at_start(env, learner, start, initial_distance)
    run = _Run(env, learner, recorder, v, alpha, tolerance, at_start, start_tolerance, confirmation)

    rows = recorder.rows
    total = rows[-1]["total_rollouts"] if rows else 0
    distance = rows[-1]["distance"] if rows else initial_distance
    converged = bool(rows) and _converged(rows[-1], tolerance)

    def history(stop_reason: str | None) -> History:
        return History(
            rows=rows,
            converged=converged,
            tolerance=tolerance,
            initial_distance=initial_distance,
            settings=settings,
            stop_reason=stop_reason,
        )

    stop_reason = "converged" if converged else None
    try:
        with recorder, _progress_bar(progress, max_iterations) as report:
            while stop_reason is None and len(rows) < max_iterations:
                iteration = len(rows) + 1
                restart = _restart_seed(rows, initial_distance, tolerance, restarts, settings["seed"])
                # Resumed past this iteration's tell, the learner then takes the logged state.
                if restart is not None:
                    learner.restart(restart)
                row = run.iteration(iteration, distance, total)
                row["restart"] = restart is not None
                row["total_motion_time"] = _total_motion_time(rows, row)
                total, distance = row["total_rollouts"], row["distance"]
                converged = _converged(row, tolerance)
                rows.append(row)
                recorder.record_update(iteration, row)
                if callback is not None:
                    callback(row)
                report(row)
                stop_reason = _stop_reason(learner, converged)
    except BaseException as exc:
        # Nothing spent is lost: the rows so far travel with the exception.
        _attach_history(exc, history("error"))
        raise
    return history(stop_reason or "max_iterations")


def _stop_reason(learner: _core.Learner, converged: bool) -> str | None:
    """Why the run ends after an iteration, or None: a confirmed success, failed steps in a
    row, or the KL bound at its floor with nothing pending."""
    if converged:
        return "converged"
    if learner.failed_steps >= _core.MAX_FAILED_STEPS:
        return "failed_steps"
    if not learner.awaits_evaluation and learner.epsilon <= _core.EPSILON_MIN:
        return "epsilon_floor"
    return None


def _attach_history(exc: BaseException, history: History) -> None:
    """Gives an exception escaping ``learn`` the ``history`` of the run so far (and says so in
    its notes), unless an inner ``learn`` already did."""
    if getattr(exc, "history", None) is not None:
        return
    try:
        exc.history = history  # type: ignore[attr-defined]
    except AttributeError:  # an exception type with __slots__
        return
    if hasattr(exc, "add_note"):
        exc.add_note(
            f"ilqg_rs.learn: the run so far is in the exception's .history ({history.iterations} iterations, "
            f"{history.rollouts} rollouts, best distance {history.best_distance:.6g} mm)"
        )


# ---------------------------------------------------------------- the steps before the loop


def _check_arguments(env: Environment, learner: _core.Learner, tolerance: float, max_iterations: int) -> None:
    """Refuses bad arguments before any rollout."""
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance: expected a positive number of mm, got {tolerance}")
    if max_iterations < 0:
        raise ValueError(f"max_iterations: expected >= 0, got {max_iterations}")
    check_environment(env)
    if (env.state_dim, env.action_dim) != (learner.state_dim, learner.action_dim):
        raise ValueError(
            f"env: state_dim/action_dim = ({env.state_dim}, {env.action_dim}) differ from the "
            f"learner's ({learner.state_dim}, {learner.action_dim})"
        )


def _check_restarts(learner: _core.Learner, restarts: int | None) -> int:
    if restarts is None:
        return int(learner.cost_model == "task" and learner.step_rule == "line_search")
    if not (isinstance(restarts, int) and not isinstance(restarts, bool) and restarts >= 0):
        raise ValueError(f"restarts: expected None or an integer >= 0, got {restarts!r}")
    return restarts


def stalled(distances: Any, tolerance: float) -> bool:
    """Whether a run whose kept distances (mm, the first before its first iteration) are
    ``distances`` has stalled: each of the last ``STALL_ITERATIONS`` iterations kept the
    distance above ``STALL_SHRINK`` of the one before, every one of them above ``STALL_FLOOR``
    times the ``tolerance``.

    Raises:
        ValueError: ``distances`` is not a 1-D sequence of finite numbers >= 0, or
            ``tolerance`` is not a positive number."""
    expected = f"distances: expected a 1-D sequence of finite numbers >= 0 (mm), got {distances!r}"
    try:
        values = np.asarray(distances, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(expected) from None
    if values.ndim != 1 or not np.all(np.isfinite(values)) or np.any(values < 0):
        raise ValueError(expected)
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance: expected a positive number of mm, got {tolerance}")
    last = values[-(STALL_ITERATIONS + 1) :]
    if len(last) < STALL_ITERATIONS + 1:
        return False
    floor = STALL_FLOOR * tolerance
    return all(after > STALL_SHRINK * before and after > floor for before, after in itertools.pairwise(last))


def _restart_seed(rows: list[Row], initial_distance: float, tolerance: float, restarts: int, seed: int) -> int | None:
    """The seed the next iteration restarts the learner with, or None: the run has stalled
    since its last restart and has restarts left. The ``k``-th restart's seed is derived from
    the run's ``seed`` and ``k`` (reproducible, and unlike ``seed + k`` not another run's)."""
    begun = [i for i, row in enumerate(rows) if row.get("restart")]
    if len(begun) >= restarts:
        return None
    since = rows[begun[-1] :] if begun else rows
    # A restarted learner's first step is measured against the start, like the first one.
    distances = [initial_distance] + [row["distance"] for row in since]
    if not stalled(distances, tolerance):
        return None
    derived = np.random.SeedSequence([seed, len(begun) + 1]).generate_state(1, dtype=np.uint64)[0]
    return int(derived)


def bounds_from_environment(learner: _core.Learner, env: object) -> bool:
    """Gives a learner without ``bounds`` the environment's ``joint_limits``.

    The learner's mean commands then stay ``learner.bound_margin`` inside the joints' range
    (``Learner(bounds=...)``). Nothing changes when the learner has bounds or the environment
    has no joint limits.

    Returns:
        whether the learner's bounds were set.
    """
    limits = joint_limits(env)
    if learner.bounds is not None or limits is None:
        return False
    learner.bounds = limits
    return True


def defaults_from_environment(learner: _core.Learner, env: object, *, bounds: bool = True) -> None:
    """Gives a learner the defaults its environment implies, before its first step: the
    ``joint_limits`` as ``bounds`` (:func:`bounds_from_environment`, unless ``bounds=False``)
    and, when its ``action_unit`` was not given, the environment's action units
    (:func:`ilqg_rs.environment.action_units`: declared, or from the actions' range), in which
    its exploration ``cov_ini``, ``bound_margin`` and ``reuse_width`` are measured.

    Raises:
        ValueError: the environment declares an ``action_unit`` that is not positive.
    """
    if not learner.action_unit_given and learner.iteration == 0 and not learner.awaits_evaluation:
        units = action_units(env, learner.action_dim)
        if units is not None:
            learner.action_unit = units
    if bounds:
        bounds_from_environment(learner, env)


def cost_settings(learner: _core.Learner, v: float | None, alpha: float | None) -> tuple[float, float]:
    """The distance cost's ``(v, alpha)``: the task model's own, else the given values, else the
    paper's ``DEFAULT_V`` and ``DEFAULT_ALPHA``.

    Raises:
        ValueError: a value that differs from the task model's, or a bad ``v`` or ``alpha``.
    """
    if learner.cost_model != "task":
        v = _core.DEFAULT_V if v is None else v
        alpha = _core.DEFAULT_ALPHA if alpha is None else alpha
    else:
        for name, given, known in (("v", v, learner.v), ("alpha", alpha, learner.alpha)):
            if given is not None and given != known:
                raise ValueError(
                    f"{name}: {given} differs from the task model's {name} = {known} (set it on the Learner)"
                )
        assert learner.v is not None and learner.alpha is not None  # a task learner has both
        v, alpha = learner.v, learner.alpha
    _core.distance_cost(np.zeros(1), v, alpha)  # validates v and alpha before any rollout
    return v, alpha


def _check_task_needs(env: Environment, learner: _core.Learner) -> None:
    if learner.cost_model == "task" and not (has_batched_rollouts(env) or reports_tool_points(env)):
        raise ValueError("env: cost_model='task' needs an environment that reports tool_points")


#: The default ``start_tolerance`` of ``learn`` (state units) for an environment that goes
#: back to the start between rollouts.
START_TOLERANCE = 0.1


def _check_start_tolerance(start_tolerance: float | None, env: object) -> float:
    if start_tolerance is None:
        return math.inf if getattr(env, "between_rollouts", None) == "stay" else START_TOLERANCE
    if not (isinstance(start_tolerance, (int, float)) and not math.isnan(start_tolerance) and start_tolerance >= 0):
        raise ValueError(
            "start_tolerance: expected a number >= 0 (the state's units; math.inf admits any start), "
            f"got {start_tolerance!r}"
        )
    return float(start_tolerance)


def _start_state(env: Environment, learner: _core.Learner, start_tolerance: float) -> np.ndarray:
    """``env.reset()``, which must lie within ``start_tolerance`` of the learner's ``x0``."""
    start = np.asarray(env.reset(), dtype=np.float64)
    _check_starts(start[None], learner.x0, start_tolerance)
    return start


def _check_starts(starts: np.ndarray, x0: np.ndarray, start_tolerance: float) -> None:
    """Every measured start ``(N, n)`` within ``start_tolerance`` of ``x0``, or a ValueError
    naming both."""
    if starts.shape[1:] != x0.shape:
        raise ValueError(f"env: measured starts of shape {starts.shape[1:]}, expected {x0.shape} like x0")
    offsets = np.abs(starts - x0)
    if not np.all(offsets <= start_tolerance):
        row, joint = np.unravel_index(int(np.argmax(np.where(np.isfinite(offsets), offsets, np.inf))), offsets.shape)
        raise ValueError(
            f"learner: x0 = {np.round(x0, 6).tolist()} differs from the environment's measured start "
            f"{np.round(starts[row], 6).tolist()} by {offsets[row, joint]:.4g} at coordinate {joint}, more than "
            f"start_tolerance = {start_tolerance:g}"
        )


def _total_motion_time(rows: list[Row], row: Row) -> float | None:
    """The seconds of motion up to and including ``row`` (None when the environment does not
    report its motion time)."""
    if row["motion_time"] is None:
        return None
    before = rows[-1].get("total_motion_time") if rows else 0.0
    return (before or 0.0) + row["motion_time"]


def _converged(row: Row, tolerance: float) -> bool:
    """Whether an iteration ended the run: its success confirmed (rows of older run logs have
    no confirmation: their distance decides)."""
    if "confirmed" in row:
        return bool(row["confirmed"])
    return row["distance"] < tolerance


@dataclasses.dataclass(frozen=True)
class _ConfirmationRule:
    """How ``learn`` confirms a success (see :mod:`ilqg_rs.confirm`)."""

    exact: bool
    confidence: float
    max_measurements: int

    @classmethod
    def of(cls, env: Environment, confirm: bool | None, confidence: float, max_confirmations: int) -> _ConfirmationRule:
        if confirm not in (None, True, False):
            raise ValueError(f"confirm: expected None, True or False, got {confirm!r}")
        if not (
            isinstance(max_confirmations, int) and not isinstance(max_confirmations, bool) and max_confirmations >= 3
        ):
            raise ValueError(f"max_confirmations: expected an integer >= 3, got {max_confirmations!r}")
        if not (isinstance(confidence, float) and 0.5 < confidence < 1.0):
            raise ValueError(f"confidence: expected a number in (0.5, 1), got {confidence!r}")
        exact = declares_exact_measurements(env) if confirm is None else not confirm
        return cls(exact, confidence, max_confirmations)


def run_settings(learner: _core.Learner, v: float | None = None, alpha: float | None = None) -> dict[str, Any]:
    """The settings ``learn(env, learner, v=v, alpha=alpha)`` records in its history and run
    log (a run log resumes only a run with the same ones)."""
    return _settings(learner, *cost_settings(learner, v, alpha))


def _settings(learner: _core.Learner, v: float, alpha: float) -> dict[str, Any]:
    """The learner and cost settings of the run, recorded in the history and the run log."""
    return {
        "horizon": learner.horizon,
        "n_samples": learner.n_samples,
        "cov_ini": learner.cov_ini,
        "epsilon": learner.epsilon_ini,
        "step_rule": learner.step_rule,
        "cost_model": learner.cost_model,
        "seed": learner.seed,
        "v": v,
        "alpha": alpha,
        "horizon_cost": _json_value(learner.horizon_cost),
        "action_unit": [float(u) for u in learner.action_unit],
    }


def _json_value(value: Any) -> Any:
    """A setting as plain JSON (arrays as lists)."""
    return value.tolist() if isinstance(value, np.ndarray) else value


def _staying_at_start(
    env: Environment, learner: _core.Learner, start: np.ndarray, initial_distance: float
) -> Trajectories | None:
    """The noise-free rollout of commanding the start pose at every step, known without
    moving where the action is the next state (``env.action_is_next_state``); for the task
    model with the tool points ``(1, T+1, P, 3)``, so None when the environment does not report
    them, or when the action is not the next state."""
    if not (action_is_next_state(env) and learner.action_dim == learner.state_dim):
        return None  # only a commanded start pose is known to keep the arm where it is
    horizon = learner.horizon
    tool_points = None
    if learner.cost_model == "task":
        if not reports_tool_points(env):
            return None
        points = np.asarray(env.tool_points(start), dtype=np.float64)
        tool_points = np.repeat(points[None, None], horizon + 1, axis=1)
    return Trajectories(
        states=np.repeat(start[None, None], horizon + 1, axis=1),
        actions=np.repeat(start[None, None], horizon, axis=1),
        distances=np.full((1, horizon + 1), initial_distance),
        tool_points=tool_points,
    )


@contextlib.contextmanager
def _progress_bar(enabled: bool, iterations: int) -> Iterator[Callable[[Row], None]]:
    """A tqdm bar over the iterations when ``enabled``; yields the function that reports a row."""
    if not enabled:
        yield lambda row: None
        return
    from tqdm.auto import tqdm

    bar = tqdm(total=iterations, desc="learning", unit="it", leave=False)

    def report(row: Row) -> None:
        bar.update(1)
        bar.set_postfix(distance=f"{row['distance']:.3g} mm", rollouts=row["total_rollouts"])

    try:
        yield report
    finally:
        bar.close()


# ---------------------------------------------------------------- one iteration


def _observe_start(
    learner: _core.Learner, at_start: Trajectories | None, costs: Callable[[np.ndarray], np.ndarray]
) -> None:
    """Tells a fresh learner with sample reuse the start pose's rollout, known without moving:
    one sample of its first fit, one rollout less in its first batch."""
    if at_start is not None and learner.reuse > 0 and _is_fresh(learner):
        states, actions, points = at_start.states, at_start.actions, at_start.tool_points
        learner.observe(states, actions, costs(at_start.distances), tool_points=points)


def before_first_batch(env: Environment, learner: _core.Learner, start: np.ndarray) -> _core.Learner:
    """A copy of ``learner`` as ``learn(env, learner)`` has it when it samples its first batch
    from the measured ``start`` (with sample reuse, the start pose's rollout observed), for a
    driver that predicts that batch (``python -m ilqg_rs arm --dry-run``). Moves nothing.

    Raises:
        ValueError: ``start`` is not a finite ``(n,)`` state like ``learner.x0``."""
    start = np.asarray(start, dtype=np.float64)
    if start.shape != learner.x0.shape or not np.all(np.isfinite(start)):
        got = np.round(start, 6).tolist()
        raise ValueError(f"start: expected a finite state of shape {learner.x0.shape}, got {got}")
    prepared = copy.deepcopy(learner)
    v, alpha = cost_settings(prepared, None, None)
    at_start = _staying_at_start(env, prepared, start, float(env.distance(start)))
    _observe_start(prepared, at_start, lambda d: _core.distance_cost(d, v, alpha))
    return prepared


def _is_fresh(learner: _core.Learner) -> bool:
    """Whether the learner has taken no step and keeps no samples, and its controller
    commands the start pose."""
    unused = learner.iteration == 0 and len(learner.reuse_weights) == 0
    return unused and _stays_at_start(learner.controller, learner.x0)


def _stays_at_start(controller: _core.LinearGaussian, x0: np.ndarray) -> bool:
    """Whether the controller's mean commands exactly the start pose at every step from it
    (and its envelope, if any, lets that command through unchanged)."""
    envelope = controller.envelope
    if envelope is not None and not envelope.contains(x0, x0):
        return False
    return bool(np.all(controller.K == 0.0) and np.all(controller.k == x0[None, :]))


@dataclasses.dataclass
class _Run:
    """What every iteration of one ``learn`` call shares."""

    env: Environment
    learner: _core.Learner
    recorder: Recorder
    v: float
    alpha: float
    tolerance: float
    #: The noise-free rollout of a controller that keeps the start pose (None: run it).
    at_start: Trajectories | None
    start_tolerance: float
    confirmation: _ConfirmationRule

    @property
    def task(self) -> bool:
        return self.learner.cost_model == "task"

    def costs(self, distances: np.ndarray) -> np.ndarray:
        return _core.distance_cost(distances, self.v, self.alpha)

    def iteration(self, iteration: int, distance: float, total: int) -> Row:
        """Runs iteration ``iteration`` from a controller at noise-free ``distance`` (mm) after
        ``total`` rollouts: the batch, then the candidates (line search) or one evaluation;
        returns its row."""
        clock, credit = motion_time(self.env), self.recorder.motion_credit
        batch, update = self.batch(iteration)
        measured = None  # a new measurement of the kept controller's distance, if any
        secant = (0, 0)
        if self.learner.step_rule == "line_search":
            if self.learner.awaits_evaluation:
                update, measured, evaluations = self.candidates(iteration)
                measured, secant = self.secant_steps(iteration, measured)
                evaluations += secant[0]
            else:  # the step failed: no candidates, the controller and its distance stay
                evaluations = 0
        elif getattr(update, "failure", None) is not None:
            evaluations = 0  # the controller stays: its distance is known
        else:
            measured, evaluations = self.evaluation(iteration), 1
        outcome = None
        if measured is not None:
            distance = measured
            if measured < self.tolerance:
                outcome = self.confirm(iteration, measured)
                distance = outcome.distance
                evaluations += outcome.rollouts
        if self.learner.step_rule == "line_search" and not self.confirmation.exact:
            # On noisy measurements the kept score is a lucky one: measure it afresh next time.
            self.learner.remeasure_baseline()
        used = len(batch.states) + evaluations
        row = _row(iteration, used, total + used, update, distance, batch)
        row["secant_steps"], row["secant_accepted"] = secant
        # The moves made now, and those of the rollouts read back from the run log.
        moved = None if clock is None else motion_time(self.env)
        reused = self.recorder.motion_credit - credit
        row["motion_time"] = None if clock is None or moved is None else moved - clock + reused
        row.update(
            outcome.as_row()
            if outcome is not None
            else {
                "confirmed": False,
                "confirmed_distance": None,
                "distance_bound": None,
                "confirmations": 0,
                "confirmation": None,
            }
        )
        return row

    def confirm(self, iteration: int, first: float) -> Confirmation:
        """Confirms (or refutes) that the kept controller, measured at ``first`` mm, is within
        the tolerance: more noise-free rollouts of it as the rule asks."""
        repeats = iter(range(self.confirmation.max_measurements))

        def measure() -> float:
            index = next(repeats)
            traj = self.noise_free(self.learner.controller, iteration, "confirmation", index)
            return float(traj.distances[0, -1])

        rule = self.confirmation
        return confirm(
            first,
            measure,
            self.tolerance,
            exact=rule.exact,
            confidence=rule.confidence,
            max_measurements=rule.max_measurements,
        )

    def batch(self, iteration: int) -> tuple[Trajectories, Any]:
        """The batch of the current controller and the learner's ``tell`` on it (or both from
        the run log, when it holds this iteration past ``tell``)."""
        told = self.recorder.told(iteration)
        if told is not None:
            return told  # resumed after tell: the learner holds its state
        learner = self.learner
        _observe_start(learner, self.at_start, self.costs)
        batch = self.rollouts(learner.controller, learner.sample_noise(), iteration, "batch")
        update = learner.tell(
            batch.states,
            batch.actions,
            self.costs(batch.distances),
            tool_points=batch.tool_points if self.task else None,
        )
        self.recorder.record_told(iteration, update)
        return batch, update

    def candidates(self, iteration: int) -> tuple[_core.Update, float | None, int]:
        """Line search: one noise-free rollout of each candidate, in order, until the learner
        has enough or one reaches the tolerance. Returns the update, the noise-free distance of
        the candidate kept (None when none is) and the rollouts run."""
        learner = self.learner
        evaluated: list[Trajectories] = []
        costs: list[np.ndarray] = []
        evaluations = 0
        for index, candidate in enumerate(learner.candidates):
            is_baseline = index == 0 and learner.baseline_cost is None
            if is_baseline and self.at_start is not None and _stays_at_start(candidate, learner.x0):
                # Commanding the start pose keeps the arm where it is: its noise-free
                # rollout is known without moving.
                traj = self.at_start
            else:
                traj = self.noise_free(candidate, iteration, "candidate", index)
                evaluations += 1
            evaluated.append(traj)
            costs.append(self.costs(traj.distances[0]))
            if not is_baseline and traj.distances[0, -1] < self.tolerance:
                break  # the goal is reached: the remaining candidates need no rollout
            if learner.evaluation_complete(np.array(costs)):
                break
        kept = Trajectories.concatenate(evaluated)
        update = learner.evaluate(
            np.array(costs),
            states=kept.states if self.task else None,
            tool_points=kept.tool_points if self.task else None,
        )
        distance = None if update.selected is None else float(kept.distances[update.selected, -1])
        return update, distance, evaluations

    def secant_steps(self, iteration: int, measured: float | None) -> tuple[float | None, tuple[int, int]]:
        """The secant steps the learner proposes after its line search, one noise-free rollout
        each, until it proposes none or one reaches the tolerance (on noisy measurements
        ``NOISY_SECANT_END`` of it). Returns the noise-free distance of the controller kept
        (``measured`` if no step was accepted) and the steps run and accepted."""
        learner = self.learner
        steps = accepted = 0
        goal = self.tolerance if self.confirmation.exact else NOISY_SECANT_END * self.tolerance
        while learner.awaits_evaluation:
            if measured is not None and measured < goal:
                learner.end_secant_steps()
                break
            (candidate,) = learner.candidates
            traj = self.noise_free(candidate, iteration, "secant", steps)
            steps += 1
            update = learner.evaluate(
                self.costs(traj.distances[0])[None],
                states=traj.states if self.task else None,
                tool_points=traj.tool_points if self.task else None,
            )
            if update.accepted:
                accepted += 1
                measured = float(traj.distances[0, -1])
        return measured, (steps, accepted)

    def evaluation(self, iteration: int) -> float:
        """The other step rules: the noise-free final distance of the new controller."""
        return float(self.noise_free(self.learner.controller, iteration, "evaluation", 0).distances[0, -1])

    def noise_free(self, controller: _core.LinearGaussian, iteration: int, phase: str, index: int) -> Trajectories:
        noise = np.zeros((1, self.learner.horizon, self.learner.action_dim))
        return self.rollouts(controller, noise, iteration, phase, index)

    def rollouts(
        self, controller: _core.LinearGaussian, noise: np.ndarray, iteration: int, phase: str, first: int = 0
    ) -> Trajectories:
        """The rollouts (run, or read back from the run log), their measured starts checked."""
        trajectories = self.recorder.run(controller, noise, iteration, phase, first)
        _check_starts(trajectories.states[:, 0], self.learner.x0, self.start_tolerance)
        return trajectories


def _row(iteration: int, used: int, total: int, update: Any, distance: float, batch: Trajectories) -> Row:
    """The history row of an iteration (see ``History.rows``)."""
    return {
        "iteration": iteration,
        "rollouts": used,
        "total_rollouts": total,
        "epsilon": update.epsilon,
        "next_epsilon": update.next_epsilon,
        "eta": update.eta,
        "kl": update.kl,
        "accepted": update.accepted,
        "mean_cost": update.batch_cost,
        "distance": distance,
        "batch_size": int(batch.states.shape[0]),
        "batch_distance": float(np.median(batch.distances[:, -1])),
        "spread": batch.spread(),
        "cost_r2": float(np.mean(update.cost_r2)) if update.cost_r2 else None,
        "message": update.message,
        "failure": getattr(update, "failure", None),
    }
