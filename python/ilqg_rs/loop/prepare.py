"""The preparation of a run: everything ``learn`` checks and decides before the first rollout.

:func:`prepare` refuses bad arguments and settings that cannot work, gives the learner the
defaults its environment implies (bounds, action units, noisy measurements, the objective) and
returns a :class:`RunSetup`: the run's distance cost, tolerances, confirmation rule, restarts
and the settings the history and the run log record. ``learn`` starts with it; so does the
command line's arm session, which must know the run's settings (to check its log) before the
arm is asked to move.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ilqg_rs import _core
from ilqg_rs.environment import (
    Environment,
    action_is_next_state,
    action_units,
    check_environment,
    declares_exact_measurements,
    has_batched_rollouts,
    joint_limits,
    reports_tool_points,
)

__all__ = [
    "START_TOLERANCE",
    "ConfirmationRule",
    "RunSetup",
    "bounds_from_environment",
    "cost_settings",
    "defaults_from_environment",
    "prepare",
    "run_settings",
]

#: The default ``start_tolerance`` of ``learn`` (state units) for an environment that goes
#: back to the start between rollouts.
START_TOLERANCE = 0.1


@dataclasses.dataclass(frozen=True)
class ConfirmationRule:
    """How ``learn`` confirms a success (see :mod:`ilqg_rs.confirm`).

    Attributes:
        exact: one measurement is the truth (no rollout is repeated).
        confidence: of the one-sided bound.
        max_measurements: the most repeated rollouts a confirmation runs.
    """

    exact: bool
    confidence: float
    max_measurements: int

    @classmethod
    def of(cls, env: object, confirm: bool | None, confidence: float, max_confirmations: int) -> ConfirmationRule:
        """The rule of ``learn(env, confirm=..., confidence=..., max_confirmations=...)``.

        Raises:
            ValueError: a bad argument, named."""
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


@dataclasses.dataclass(frozen=True)
class RunSetup:
    """A prepared run (:func:`prepare`): what its iterations share besides the environment and
    the learner.

    Attributes:
        v: the distance cost's ``v``.
        alpha: the distance cost's ``alpha``.
        tolerance: mm.
        max_iterations: the most iterations the run takes.
        start_tolerance: how far (state units, per coordinate) a measured start may lie from
            the learner's ``x0`` (``math.inf``: any start).
        restarts: how many times a stalled run may begin anew.
        confirmation: how a success is confirmed.
        settings: the learner and cost settings the history and the run log record (a log
            resumes only a run with the same ones).
    """

    v: float
    alpha: float
    tolerance: float
    max_iterations: int
    start_tolerance: float
    restarts: int
    confirmation: ConfirmationRule
    settings: dict[str, Any]

    def costs(self, distances: np.ndarray) -> np.ndarray:
        """The distance cost of each distance (mm)."""
        return _core.distance_cost(distances, self.v, self.alpha)


def prepare(
    env: Environment,
    learner: _core.Learner,
    *,
    v: float | None = None,
    alpha: float | None = None,
    tolerance: float = 0.1,
    max_iterations: int = 16,
    bounds_from_env: bool = True,
    start_tolerance: float | None = None,
    confirm: bool | None = None,
    confidence: float = 0.99,
    max_confirmations: int = 8,
    restarts: int | None = None,
    horizon_cost: Any = None,
) -> RunSetup:
    """Checks a run of ``learner`` on ``env`` and prepares the learner for it, moving nothing:
    what ``learn`` does before its first ``env.reset()`` (its arguments mean the same).

    The learner is changed as ``learn`` changes it: it takes ``horizon_cost`` when given, is
    told its measurements are noisy unless they are exact (a batch size it was left to
    recommend grows), and takes the environment's defaults (:func:`defaults_from_environment`).
    Preparing the same learner again changes nothing more.

    Raises:
        TypeError: ``env`` lacks a part of the environment protocol.
        ValueError: a bad argument (named), the environment's sizes disagree with the
            learner's, or the task model on an environment without tool points.
    """
    _check_arguments(env, learner, tolerance, max_iterations)
    restarts = _check_restarts(learner, restarts)
    confirmation = ConfirmationRule.of(env, confirm, confidence, max_confirmations)
    start_tolerance = _check_start_tolerance(start_tolerance, env)
    if horizon_cost is not None:
        learner.horizon_cost = horizon_cost
    if not confirmation.exact:
        learner.noisy_measurements = True
    defaults_from_environment(learner, env, bounds=bounds_from_env)
    v, alpha = cost_settings(learner, v, alpha)
    _check_task_needs(env, learner)
    return RunSetup(
        v=v,
        alpha=alpha,
        tolerance=float(tolerance),
        max_iterations=max_iterations,
        start_tolerance=start_tolerance,
        restarts=restarts,
        confirmation=confirmation,
        settings=_settings(learner, v, alpha),
    )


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
    its exploration ``cov_ini``, ``bound_margin`` and ``reuse_width`` are measured; and, when
    its ``feedback`` was not given, the step rule is the line search and the action is not the
    next state (:func:`ilqg_rs.environment.action_is_next_state`: torques, velocities),
    open-loop steps (``feedback = False``).

    Raises:
        ValueError: the environment declares an ``action_unit`` that is not positive.
    """
    fresh = learner.iteration == 0 and not learner.awaits_evaluation
    if not learner.action_unit_given and fresh:
        units = action_units(env, learner.action_dim)
        if units is not None:
            learner.action_unit = units
    # Judged by noise-free rollouts, the line search needs no feedback against its own
    # exploration; the other rules judge the batch, whose spread feedback keeps small.
    line_search = learner.step_rule == "line_search"
    if not learner.feedback_given and fresh and line_search and not action_is_next_state(env):
        learner.feedback = False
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


def _check_start_tolerance(start_tolerance: float | None, env: object) -> float:
    if start_tolerance is None:
        return math.inf if getattr(env, "between_rollouts", None) == "stay" else START_TOLERANCE
    if not (isinstance(start_tolerance, (int, float)) and not math.isnan(start_tolerance) and start_tolerance >= 0):
        raise ValueError(
            "start_tolerance: expected a number >= 0 (the state's units; math.inf admits any start), "
            f"got {start_tolerance!r}"
        )
    return float(start_tolerance)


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
