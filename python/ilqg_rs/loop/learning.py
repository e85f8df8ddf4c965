"""``learn``: drive a ``Learner`` against an environment until the tolerance.

Notation: state ``x`` (n), action ``u`` (m), horizon ``T``, samples ``N``.

The environment is an :class:`ilqg_rs.Environment` (``state_dim``, ``action_dim``, ``reset()``,
``step(u)``, ``distance(x)``), optionally with ``tool_points(x)``, ``joint_limits`` and a
batched ``rollouts(controller, noise)`` (:mod:`ilqg_rs.environment`).

Every rollout counts: the batches and every noise-free evaluation of a candidate.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import Any

from ilqg_rs import _core
from ilqg_rs.environment import Environment
from ilqg_rs.history import History, Row
from ilqg_rs.loop.iteration import Run, start_state, staying_at_start
from ilqg_rs.loop.prepare import RunSetup, prepare
from ilqg_rs.loop.recorder import Recorder
from ilqg_rs.loop.stall import restart_seed
from ilqg_rs.runlog import RunLog

__all__ = ["learn", "run_prepared"]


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

    Everything refused is refused before the first ``env.reset()``: ``learn`` begins with
    :func:`ilqg_rs.prepare` (which a driver can call itself, to know the run's settings before
    anything moves) and goes on with :func:`run_prepared`.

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
    setup = prepare(
        env,
        learner,
        v=v,
        alpha=alpha,
        tolerance=tolerance,
        max_iterations=max_iterations,
        bounds_from_env=bounds_from_env,
        start_tolerance=start_tolerance,
        confirm=confirm,
        confidence=confidence,
        max_confirmations=max_confirmations,
        restarts=restarts,
        horizon_cost=horizon_cost,
    )
    return run_prepared(env, learner, setup, log=log, progress=progress, callback=callback)


def run_prepared(
    env: Environment,
    learner: _core.Learner,
    setup: RunSetup,
    *,
    log: str | os.PathLike[str] | RunLog | None = None,
    progress: bool = True,
    callback: Callable[[Row], None] | None = None,
) -> History:
    """``learn`` after its preparation: runs the iterations of a run that :func:`prepare`
    set up for ``learner`` on ``env`` (the same arguments as ``learn``'s)."""
    # The run log is locked (until the loop ends) and must hold nothing but this run before
    # anything moves; a run it holds gives its rows, rollouts and learner state.
    recorder = Recorder(env, learner, log, setup.settings)
    try:
        start = start_state(env, learner, setup.start_tolerance)
        initial_distance = float(env.distance(start))
        recorder.begin(initial_distance)
    except BaseException:
        recorder.close()
        raise
    at_start = staying_at_start(env, learner, start, initial_distance)
    run = Run(env, learner, recorder, setup, at_start)

    rows = recorder.rows
    converged = bool(rows) and rows[-1].converged(setup.tolerance)

    def history(stop_reason: str | None) -> History:
        return History(
            rows=rows,
            converged=converged,
            tolerance=setup.tolerance,
            initial_distance=initial_distance,
            settings=setup.settings,
            stop_reason=stop_reason,
        )

    stop_reason = "converged" if converged else None
    try:
        with recorder, _progress_bar(progress, setup.max_iterations) as report:
            while stop_reason is None and len(rows) < setup.max_iterations:
                iteration = len(rows) + 1
                restart = restart_seed(rows, initial_distance, setup.tolerance, setup.restarts, setup.settings["seed"])
                # Resumed past this iteration's tell, the learner then takes the logged state.
                if restart is not None:
                    learner.restart(restart)
                before = rows[-1] if rows else None
                distance = before.distance if before else initial_distance
                row = run.iteration(iteration, distance, before, restart=restart is not None)
                converged = row.converged(setup.tolerance)
                rows.append(row)
                recorder.record_update(row)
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
        bar.set_postfix(distance=f"{row.distance:.3g} mm", rollouts=row.total_rollouts)

    try:
        yield report
    finally:
        bar.close()
