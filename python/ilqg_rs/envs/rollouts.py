"""A batch of rollouts (:class:`Rollouts`) and the checks of the controller that makes it."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ilqg_rs._core import LinearGaussian


@dataclasses.dataclass(frozen=True, eq=False)
class Rollouts:
    """A batch of ``N`` rollouts of horizon ``T`` (``n`` joints, ``P`` tool points).

    ``states``, ``distances`` and ``tool_points`` are what the arm reports (with the
    environment's measurement noise, if any): the learner's view. The ``true_`` fields are the
    simulation's truth, for tests and benchmarks; without noise they equal the measured ones.

    Attributes:
        states: (N, T+1, n) measured joint angles, degrees; ``states[:, 0]`` is the start pose.
        actions: (N, T, m) commanded joint angles, degrees.
        distances: (N, T+1) mean measured tool-point-to-target distance of each state, mm.
        tool_points: (N, T+1, P, 3) measured tool points in the base frame, mm.
        true_states: (N, T+1, n) the joint angles reached, degrees.
        true_tool_points: (N, T+1, P, 3) the tool points reached, mm.
        true_distances: (N, T+1) their mean distance to the targets, mm.
        durations: (N,) seconds of motion of each rollout on one arm: the move back to the
            start from where the previous rollout ended, then its T moves
            (:meth:`IiwaPositioning.move_duration`).
    """

    states: np.ndarray
    actions: np.ndarray
    distances: np.ndarray
    tool_points: np.ndarray
    true_states: np.ndarray
    true_tool_points: np.ndarray
    true_distances: np.ndarray
    durations: np.ndarray


def controller_horizon(controller: Any, n: int, m: int) -> tuple[int, bool]:
    """The horizon ``T`` of ``controller`` for ``n`` joints and ``m`` actions, and whether it is
    the core's ``LinearGaussian`` (which knows its sizes and never acts with NaN/Inf: its
    actions need no checks); any other controller's ``K``, ``k`` and ``cov`` must have the
    shapes (T, m, n), (T, m) and (T, m, m).

    Raises:
        ValueError: the sizes do not match (the message names the controller's field).
    """
    if isinstance(controller, LinearGaussian):
        if (controller.action_dim, controller.state_dim) != (m, n):
            raise ValueError(
                f"controller: expected (T, {m}, {n}), got (T, {controller.action_dim}, {controller.state_dim})"
            )
        return controller.horizon, True
    gains = np.asarray(controller.K)
    if gains.ndim != 3 or gains.shape[1:] != (m, n) or gains.shape[0] < 1:
        raise ValueError(f"controller.K: expected shape (T, {m}, {n}), got {gains.shape}")
    horizon = gains.shape[0]
    for attr, shape in (("k", (horizon, m)), ("cov", (horizon, m, m))):
        if np.shape(getattr(controller, attr)) != shape:
            raise ValueError(f"controller.{attr}: expected shape {shape}, got {np.shape(getattr(controller, attr))}")
    return horizon, False
