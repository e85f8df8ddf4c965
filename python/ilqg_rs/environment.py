"""What :func:`ilqg_rs.learn` needs from an environment, as typing protocols.

Notation: state ``x`` (n), action ``u`` (m), horizon ``T``, samples ``N``, ``P`` tool points.

Required (:class:`Environment`): ``state_dim`` (n), ``action_dim`` (m), ``reset() -> x0 (n,)``,
``step(u (m,)) -> x (n,)`` and ``distance(x) -> float`` (mm). Optional, each its own protocol:

* :class:`ReportsToolPoints`: ``tool_points(x) -> (P, 3)`` mm; the task-space cost model
  (``Learner(cost_model="task")``) needs it (or tool points in the batched rollouts);
* :class:`HasJointLimits`: ``joint_limits``, ``(m, 2)`` rows ``[low, high]``; ``learn`` hands
  them to a learner without ``bounds``;
* :class:`BatchedRollouts`: ``rollouts(controller, noise (N, T, m)) -> RolloutBatch``, the fast
  path that replaces ``N`` loops of ``reset``/``step``;
* :class:`DeclaresExactMeasurements`: ``exact_measurements = True`` says that every number the
  environment reports is the truth (a simulation without a measurement model), so ``learn``
  confirms a success from one noise-free rollout; without it (a real arm), it repeats them;
* :class:`ReportsMotionTime`: ``motion_time``, the seconds of motion of every move so far (the
  robot's time: a simulation's estimate, a real arm's measurement); ``learn`` records it per
  iteration;
* :class:`DeclaresActionUnit`: ``action_unit``, a number or ``(m,)``: the size of a small, safe
  change of each action (a degree for the iiwa's joint targets), the unit of the learner's
  exploration, bound margin and reuse width; without it ``learn`` takes
  ``1 / ACTION_RANGE_UNITS`` of each action's range from ``joint_limits``;
* :class:`DeclaresActionIsNextState`: ``action_is_next_state = True`` says that the action is
  the state to go to (joint targets of a position-controlled arm whose state is its joints):
  commanding the start keeps the arm there, so ``learn`` knows that rollout without moving.

A real arm's measured start differs a little from ``x0`` every time; ``learn`` accepts
starts within its ``start_tolerance`` of ``x0``.

``ilqg_rs.envs.IiwaPositioning`` and ``ilqg_rs.arm.KstArm`` are environments. The protocols
are ``runtime_checkable``; the package itself tests for the optional parts with the functions
below (by attribute, so a wrapper that forwards attributes through ``__getattr__`` keeps them:
``isinstance`` on a protocol looks attributes up statically from Python 3.12 on).
"""

from __future__ import annotations

from typing import Protocol, TypeGuard, runtime_checkable

import numpy as np

from ilqg_rs._core import LinearGaussian

__all__ = [
    "ACTION_RANGE_UNITS",
    "BatchedRollouts",
    "DeclaresActionIsNextState",
    "DeclaresActionUnit",
    "DeclaresExactMeasurements",
    "Environment",
    "HasJointLimits",
    "ReportsMotionTime",
    "ReportsToolPoints",
    "RolloutBatch",
    "action_is_next_state",
    "action_units",
    "check_environment",
    "declares_exact_measurements",
    "has_batched_rollouts",
    "joint_limits",
    "motion_time",
    "reports_tool_points",
]


@runtime_checkable
class Environment(Protocol):
    """The required part: sizes, a reset to the start state, one step, the task's distance."""

    @property
    def state_dim(self) -> int:
        """n, the size of a state."""
        ...

    @property
    def action_dim(self) -> int:
        """m, the size of an action."""
        ...

    def reset(self) -> np.ndarray:
        """Goes back to the start state and returns it as measured, ``(n,)``; it must lie within
        ``learn``'s ``start_tolerance`` of the learner's ``x0``."""
        ...

    def step(self, u: np.ndarray) -> np.ndarray:
        """Executes the action ``u (m,)`` and returns the state reached, ``(n,)``."""
        ...

    def distance(self, x: np.ndarray) -> float:
        """The task's distance (mm) at state ``x (n,)``: what the tolerance is compared with."""
        ...


@runtime_checkable
class ReportsToolPoints(Protocol):
    """The positions of the tool points at a state (the task-space cost model needs them)."""

    def tool_points(self, x: np.ndarray) -> np.ndarray:
        """``(P, 3)`` mm at state ``x (n,)``."""
        ...


@runtime_checkable
class HasJointLimits(Protocol):
    """The range of each action (joint limits)."""

    @property
    def joint_limits(self) -> np.ndarray | None:
        """``(m, 2)`` rows ``[low, high]``, or None."""
        ...


class RolloutBatch(Protocol):
    """What a batched ``rollouts`` returns; it may also carry ``tool_points (N, T+1, P, 3)``
    (mm, or None)."""

    @property
    def states(self) -> np.ndarray:
        """``(N, T+1, n)``, ``states[:, 0]`` the start state."""
        ...

    @property
    def actions(self) -> np.ndarray:
        """``(N, T, m)``, the actions executed."""
        ...

    @property
    def distances(self) -> np.ndarray:
        """``(N, T+1)`` mm, the distance of each state."""
        ...


@runtime_checkable
class BatchedRollouts(Protocol):
    """``N`` rollouts at once, each equal to a ``reset`` and ``T`` steps of
    ``controller.act(t, x, noise[i, t])``."""

    def rollouts(self, controller: LinearGaussian, noise: np.ndarray) -> RolloutBatch:
        """``noise (N, T, m)`` standard normal; zeros give noise-free rollouts."""
        ...


@runtime_checkable
class DeclaresExactMeasurements(Protocol):
    """Whether every measurement is the truth (a repeated noise-free rollout reports the same)."""

    @property
    def exact_measurements(self) -> bool: ...


@runtime_checkable
class ReportsMotionTime(Protocol):
    """How long the environment's moves have taken so far."""

    @property
    def motion_time(self) -> float:
        """Seconds of motion of every move so far (it only grows)."""
        ...


@runtime_checkable
class DeclaresActionUnit(Protocol):
    """The size of a small, safe change of each action, in its own units."""

    @property
    def action_unit(self) -> float | np.ndarray:
        """A number for every action, or ``(m,)``: positive and finite."""
        ...


@runtime_checkable
class DeclaresActionIsNextState(Protocol):
    """Whether the action is the state to go to (a position-commanded arm)."""

    @property
    def action_is_next_state(self) -> bool: ...


#: Without a declared ``action_unit``, an action's unit is its range over this: the iiwa's
#: narrowest joint range (±120°) spans 240 of its units, the degrees its defaults are made for.
ACTION_RANGE_UNITS = 240.0

_REQUIRED = ("state_dim", "action_dim", "reset", "step", "distance")


def check_environment(env: object) -> None:
    """Raises ``TypeError`` naming what ``env`` lacks of :class:`Environment`."""
    missing = [name for name in _REQUIRED if not hasattr(env, name)]
    if missing:
        raise TypeError(
            f"env: {type(env).__name__} has no {', '.join(missing)}; an environment needs "
            f"{', '.join(_REQUIRED)} (see ilqg_rs.Environment)"
        )


def has_batched_rollouts(env: object) -> TypeGuard[BatchedRollouts]:
    """Whether ``env`` has the batched ``rollouts`` fast path."""
    return hasattr(env, "rollouts")


def reports_tool_points(env: object) -> TypeGuard[ReportsToolPoints]:
    """Whether ``env`` reports ``tool_points(x)``."""
    return hasattr(env, "tool_points")


def declares_exact_measurements(env: object) -> bool:
    """Whether ``env`` says its measurements are exact (:class:`DeclaresExactMeasurements`)."""
    return getattr(env, "exact_measurements", False) is True


def motion_time(env: object) -> float | None:
    """``env.motion_time`` in seconds, or None when the environment does not report it."""
    value = getattr(env, "motion_time", None)
    return None if value is None else float(value)


def joint_limits(env: object) -> np.ndarray | None:
    """``env.joint_limits`` as a float64 ``(m, 2)`` array, or None when it has none."""
    limits = getattr(env, "joint_limits", None)
    return None if limits is None else np.asarray(limits, dtype=np.float64)


def action_is_next_state(env: object) -> bool:
    """Whether ``env`` says its action is the next state (:class:`DeclaresActionIsNextState`)."""
    return getattr(env, "action_is_next_state", False) is True


def action_units(env: object, action_dim: int) -> np.ndarray | None:
    """The unit of each of the ``action_dim`` actions ``(m,)``: ``env.action_unit`` when it
    declares one, else ``1 / ACTION_RANGE_UNITS`` of each action's range from
    ``env.joint_limits`` (1 where a range is unbounded), or None when neither is known.

    Raises:
        ValueError: a declared ``action_unit`` that is not a positive finite number or ``(m,)``
            of them.
    """
    declared = getattr(env, "action_unit", None)
    if declared is not None:
        try:
            unit = np.broadcast_to(np.asarray(declared, dtype=np.float64), (action_dim,)).copy()
        except (TypeError, ValueError):
            unit = None
        if unit is None or not np.all(np.isfinite(unit) & (unit > 0)):
            raise ValueError(
                f"env: action_unit must be a positive finite number or ({action_dim},) of them, got {declared!r}"
            )
        return unit
    limits = joint_limits(env)
    if limits is None or limits.shape != (action_dim, 2):
        return None
    width = limits[:, 1] - limits[:, 0]
    bounded = np.isfinite(width) & (width > 0)
    if not np.any(bounded):
        return None
    return np.where(bounded, width / ACTION_RANGE_UNITS, 1.0)
