"""Rollouts of a controller in an environment, as arrays.

Notation: state ``x`` (n), action ``u`` (m), horizon ``T``, samples ``N``, ``P`` tool points.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ilqg_rs import _core
from ilqg_rs.environment import Environment, has_batched_rollouts, reports_tool_points

__all__ = ["Trajectories", "run_rollouts"]


@dataclasses.dataclass
class Trajectories:
    """Rollouts of one controller: ``states (N, T+1, n)``, ``actions (N, T, m)``,
    ``distances (N, T+1)`` mm, ``tool_points (N, T+1, P, 3)`` mm or None."""

    states: np.ndarray
    actions: np.ndarray
    distances: np.ndarray
    tool_points: np.ndarray | None = None

    def select(self, i: int) -> Trajectories:
        """Rollout ``i`` alone (``N = 1``)."""
        return Trajectories(
            self.states[i : i + 1],
            self.actions[i : i + 1],
            self.distances[i : i + 1],
            None if self.tool_points is None else self.tool_points[i : i + 1],
        )

    @classmethod
    def concatenate(cls, parts: list[Trajectories]) -> Trajectories:
        """The rollouts of ``parts`` one after the other; tool points when every part has them."""
        tool_points = [p.tool_points for p in parts if p.tool_points is not None]
        return cls(
            np.concatenate([p.states for p in parts]),
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.distances for p in parts]),
            np.concatenate(tool_points) if len(tool_points) == len(parts) else None,
        )

    def spread(self) -> float:
        """Standard deviation of the final tool positions (mm), or of the final distances."""
        if self.tool_points is not None:
            final = self.tool_points[:, -1].reshape(len(self.states), -1)
            return float(np.sqrt(np.sum(np.var(final, axis=0))))
        return float(np.std(self.distances[:, -1]))


def run_rollouts(env: Environment, controller: _core.LinearGaussian, noise: np.ndarray) -> Trajectories:
    """Rolls ``controller`` out ``N`` times from ``env.reset()`` with ``noise (N, T, m)``.

    Uses the environment's batched ``rollouts`` when it has one, else ``reset``/``step``.
    """
    noise = np.asarray(noise, dtype=np.float64)
    if has_batched_rollouts(env):
        r = env.rollouts(controller, noise)
        tool_points = getattr(r, "tool_points", None)
        return Trajectories(
            np.asarray(r.states, dtype=np.float64),
            np.asarray(r.actions, dtype=np.float64),
            np.asarray(r.distances, dtype=np.float64),
            None if tool_points is None else np.asarray(tool_points, dtype=np.float64),
        )
    n_rollouts, horizon, _ = noise.shape
    states = np.empty((n_rollouts, horizon + 1, env.state_dim))
    actions = np.empty((n_rollouts, horizon, env.action_dim))
    for i in range(n_rollouts):
        x = np.asarray(env.reset(), dtype=np.float64)
        states[i, 0] = x
        for t in range(horizon):
            # The executed command: act() applies the controller's envelope, if any.
            actions[i, t] = controller.act(t, x, noise[i, t])
            x = np.asarray(env.step(actions[i, t]), dtype=np.float64)
            states[i, t + 1] = x
    distances = np.array([[env.distance(x) for x in traj] for traj in states])
    tool_points = None
    if reports_tool_points(env):
        tool_points = np.array([[env.tool_points(x) for x in traj] for traj in states])
    return Trajectories(states, actions, distances, tool_points)
