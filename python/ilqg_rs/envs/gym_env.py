"""The bundled iiwa positioning task as a Gymnasium environment (needs ``gymnasium``).

``import ilqg_rs`` registers it as ``"ilqg_rs/IiwaPositioning-v0"``::

    env = gymnasium.make("ilqg_rs/IiwaPositioning-v0", situation="R", mode="kinematic")

It wraps :class:`ilqg_rs.envs.IiwaPositioning`; what an RL agent sees:

* **action**: the 7 commanded joint angles, by default normalised: ``Box(-1, 1, (7,),
  float32)``, ``-1`` and ``1`` the joint's lower and upper limit (linear between). With
  ``action_units="degrees"`` the Box is the joint limits themselves, in degrees. Actions
  outside the Box are clipped to it (in kinematic mode the arm would go anywhere it is told).
* **observation**: ``Box((13,), float64)``: the 7 measured joint angles (degrees), then the
  measured tool point (TCP) and the target, both in mm in the robot's base frame. Its bounds:
  the joint limits widened by 10 degrees, and for the positions the arm's reach (the sum of
  the model's link offsets and the tool's, about 1.4 m for the iiwa) or the target's farthest
  coordinate, whichever is more.
* **reward**: minus the measured distance of the tool point to the target, in mm.
* **episode**: ``reset()`` puts the arm back at the start pose ``x0``; each step is one move
  of the arm. ``terminated`` when the distance is below ``tolerance`` (default 0.1 mm),
  ``truncated`` after ``max_episode_steps`` steps: registered with 1, the learner's horizon of
  one move (``gymnasium.make(..., max_episode_steps=k)`` changes it, Gymnasium's ``TimeLimit``
  truncates); the class itself has no limit unless given one.
* **info**: ``"distance"`` (measured, mm, what the reward is minus), ``"true_distance"`` (the
  simulation's truth, mm: equal without a noise model) and ``"is_success"`` (the distance is
  below the tolerance), at ``reset`` and every step.

Seeding: ``reset(seed=s)`` reseeds the measurement noise (``noise=``); without a noise model
the environment is deterministic.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from ilqg_rs._gym_registration import ENV_ID, register
from ilqg_rs.envs.iiwa import IiwaPositioning
from ilqg_rs.envs.noise import MeasurementNoise

__all__ = ["ENV_ID", "IiwaPositioningEnv"]

_ACTION_UNITS = ("normalized", "degrees")

#: Degrees by which the observed joints may pass the joint limits.
_JOINT_MARGIN = 10.0


def _reach_mm(task: IiwaPositioning) -> float:
    """A bound on the distance of any tool point from the base origin, mm: every body offset
    of the model and the flange site's, end to end, plus the longest tool offset."""
    model = task.model
    site = model.site(task.site).id
    offsets = np.linalg.norm(model.body_pos[1:], axis=1).sum() + np.linalg.norm(model.site_pos[site])
    return 1000.0 * float(offsets) + float(np.max(np.linalg.norm(task.tool_offsets, axis=1)))


class IiwaPositioningEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """Move the bundled iiwa's tool point onto a Cartesian target (see the module docstring).

    Args:
        situation: ``"S"`` or ``"R"``, the paper's situations
            (:meth:`IiwaPositioning.situation`): start pose, target and tool.
        mode: ``"kinematic"`` (the arm goes where it is told) or ``"physics"`` (simulated
            servos, the settled joints are measured).
        target: (3,) mm, a target other than the situation's.
        x0: (7,) degrees, a start pose other than the situation's (inside the joint limits).
        tolerance: mm, the distance below which an episode terminates (default 0.1).
        noise: an :class:`ilqg_rs.envs.MeasurementNoise`, or None for exact measurements.
        max_episode_steps: steps after which an episode is truncated (an integer >= 1), or None
            (default) for no limit here: ``gymnasium.make`` truncates with its ``TimeLimit``
            wrapper instead (after 1 step unless told otherwise).
        action_units: ``"normalized"`` (default, ``[-1, 1]`` over each joint's range) or
            ``"degrees"``.
        render_mode: None (the environment does not render).

    Attributes:
        task: the :class:`IiwaPositioning` behind it (``task.distance(x)`` is the reward's
            distance).
        tolerance, max_episode_steps, action_units: as given.

    Raises:
        ValueError: an argument out of its domain, named.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 (gymnasium.Env's own attribute)

    def __init__(
        self,
        situation: str = "S",
        mode: str = "kinematic",
        *,
        target=None,
        x0=None,
        tolerance: float = 0.1,
        noise: MeasurementNoise | None = None,
        max_episode_steps: int | None = None,
        action_units: str = "normalized",
        render_mode: str | None = None,
    ):
        if situation not in ("S", "R"):
            raise ValueError(f"situation: expected 'S' or 'R', got {situation!r}")
        if (
            isinstance(tolerance, bool)
            or not isinstance(tolerance, numbers.Real)
            or not math.isfinite(tolerance)
            or tolerance <= 0
        ):
            raise ValueError(f"tolerance: expected a finite distance > 0 (mm), got {tolerance!r}")
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool)
            or not isinstance(max_episode_steps, numbers.Integral)
            or max_episode_steps < 1
        ):
            raise ValueError(f"max_episode_steps: expected an integer >= 1 or None, got {max_episode_steps!r}")
        if action_units not in _ACTION_UNITS:
            raise ValueError(f"action_units: expected one of {_ACTION_UNITS}, got {action_units!r}")
        if render_mode is not None:
            raise ValueError(f"render_mode: this environment does not render, expected None, got {render_mode!r}")
        if noise is not None and not isinstance(noise, MeasurementNoise):
            raise ValueError(f"noise: expected an ilqg_rs.envs.MeasurementNoise or None, got {type(noise).__name__}")
        options: dict[str, Any] = {"mode": mode, "noise": noise, "n_threads": 1}
        if target is not None:
            options["target"] = target
        if x0 is not None:
            options["x0"] = x0
        self.task: IiwaPositioning = IiwaPositioning.situation(situation, **options)
        self.situation: str = situation
        self.tolerance: float = float(tolerance)
        self.max_episode_steps: int | None = None if max_episode_steps is None else int(max_episode_steps)
        self.action_units: str = action_units
        self.render_mode = render_mode

        limits = self.task.joint_limits
        self._low: np.ndarray = limits[:, 0].copy()
        self._high: np.ndarray = limits[:, 1].copy()
        n = self.task.action_dim
        self._n: int = n
        if action_units == "normalized":
            self.action_space = spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)
        else:
            self.action_space = spaces.Box(
                self._low.astype(np.float32), self._high.astype(np.float32), shape=(n,), dtype=np.float32
            )
        # Bounds a reported state cannot leave: the joint limits widened by _JOINT_MARGIN (a
        # servo pressed on a limit passes it a little, and measurements have noise), the
        # positions within the arm's reach (and the target's coordinates).
        bound = max(_reach_mm(self.task), float(np.max(np.abs(self.task.target_points)))) + 1.0
        low = np.concatenate([self._low - _JOINT_MARGIN, np.full(6, -bound)])
        high = np.concatenate([self._high + _JOINT_MARGIN, np.full(6, bound)])
        self.observation_space = spaces.Box(low, high, shape=(n + 6,), dtype=np.float64)
        self._action_low: np.ndarray = np.asarray(self.action_space.low, dtype=np.float64)
        self._action_high: np.ndarray = np.asarray(self.action_space.high, dtype=np.float64)
        self._steps: int = 0
        self._state: np.ndarray = self.task.x0.copy()

    # ---------------------------------------------------------------- Gymnasium's API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Back to the start pose; ``seed`` reseeds the measurement noise. ``options`` are not
        used (None or empty)."""
        super().reset(seed=seed)
        if options:
            raise ValueError(f"options: this environment takes none, got {sorted(options)}")
        if seed is not None:
            self.task.seed_noise(int(self.np_random.integers(2**63)))
        self._steps = 0
        self._state = self.task.reset()
        observation, info = self._observe(self._state)
        return observation, info

    def step(self, action):
        """One move of the arm to the commanded joints; returns Gymnasium's five values."""
        command = self.joint_command(action)
        self._state = self.task.step(command)
        self._steps += 1
        observation, info = self._observe(self._state)
        distance = info["distance"]
        terminated = bool(info["is_success"])
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        return observation, -distance, terminated, bool(truncated), info

    def close(self) -> None:
        self.task.close()

    # ---------------------------------------------------------------- conversions

    def joint_command(self, action) -> np.ndarray:
        """The joint angles (7,) degrees an ``action`` commands (clipped to the action space).

        Raises:
            ValueError: ``action`` is not 7 finite numbers.
        """
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self._n,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action: expected {self._n} finite numbers, got shape {a.shape}")
        a = np.clip(a, self._action_low, self._action_high)
        if self.action_units == "degrees":
            return a
        return self._low + (a + 1.0) * 0.5 * (self._high - self._low)

    def action_for(self, joints) -> np.ndarray:
        """The action (7,) float32 that commands the joint angles ``joints`` (7,) degrees."""
        q = np.asarray(joints, dtype=np.float64)
        if q.shape != (self._n,) or not np.all(np.isfinite(q)):
            raise ValueError(f"joints: expected {self._n} finite numbers, got shape {q.shape}")
        if self.action_units == "degrees":
            return q.astype(np.float32)
        return (2.0 * (q - self._low) / (self._high - self._low) - 1.0).astype(np.float32)

    def _observe(self, x: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        point = self.task.tool_points(x)[0]
        target = self.task.target_points[0]
        distance = self.task.distance(x)
        true = self.task.true_state
        true_distance = float(self.task.distances(true))
        observation = np.concatenate([x, point, target]).astype(np.float64)
        info = {"distance": distance, "true_distance": true_distance, "is_success": distance < self.tolerance}
        return observation, info

    def __repr__(self) -> str:
        return (
            f"IiwaPositioningEnv(situation={self.situation!r}, mode={self.task.mode!r}, "
            f"tolerance={self.tolerance:g}, action_units={self.action_units!r})"
        )


register()
