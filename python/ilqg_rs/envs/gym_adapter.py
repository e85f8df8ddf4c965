"""Any Gymnasium environment with a ``Box`` action space as an ``ilqg_rs`` environment.

:func:`from_gymnasium` wraps a ``gymnasium.Env`` so that :func:`ilqg_rs.learn` and
:func:`ilqg_rs.study.run` can drive it. What the wrapper does:

* ``reset()`` calls the Gymnasium ``reset(seed=reset_seed)`` every time, so that every rollout
  starts from the same state (the learner has one ``x0``), and returns the observation,
  flattened and scaled;
* ``step(u)`` calls the Gymnasium ``step(u / action_scale)``, drops the reward and the flags
  (it keeps the reward for the distance) and returns the next observation the same way;
* ``distance(x)`` is your ``distance(observation)`` (mm) of the observation as Gymnasium gave
  it, or by default ``-reward * reward_scale`` of the step that reached ``x``;
* ``joint_limits`` are the action space's bounds (in the learner's units), which ``learn``
  hands to a learner without ``bounds``.

Units: the learner explores with a standard deviation of ``sqrt(cov_ini)`` action units per
action, and ``learn`` takes an action's unit from its range (1/240 of it,
``ilqg_rs.environment.ACTION_RANGE_UNITS``: a degree of a joint with a range of ±120°), so the
defaults fit radians, degrees or torques alike. ``action_scale`` converts: the learner's action
is ``action_scale`` times the Gymnasium action (``180 / np.pi`` lets the learner work in
degrees). ``observation_scale`` does the same for the states (``learn``'s ``start_tolerance``
is in the state's units). An unbounded action space has no range: give the learner an
``action_unit`` then.
"""

from __future__ import annotations

import collections
import math
import numbers
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["GymnasiumEnvironment", "from_gymnasium", "reacher_v5"]

# States whose reward-based distance is remembered (the rollouts of a few batches).
_REMEMBERED = 4096


def _positive_scale(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


class GymnasiumEnvironment:
    """A ``gymnasium.Env`` seen as an :class:`ilqg_rs.Environment`; made by :func:`from_gymnasium`.

    Attributes:
        env: the wrapped Gymnasium environment.
        state_dim, action_dim: n (the flattened observation's size) and m.
        x0: the start state (the scaled observation of ``reset(seed=reset_seed)``), ``(n,)``.
        joint_limits: ``(m, 2)`` rows ``[low, high]`` of the action space, in the learner's
            units (``action_scale`` times Gymnasium's); infinite where the space is unbounded.
        action_scale, observation_scale, reward_scale: the unit conversions.
        exact_measurements: what you declared (``learn`` confirms a success by repeated
            rollouts unless it is True).
    """

    def __init__(
        self,
        env: Any,
        *,
        distance: Callable[[Any], float] | None,
        reward_scale: float,
        action_scale: float,
        observation_scale: float,
        reset_seed: int | None,
        start_distance: float | None,
        tool_points: Callable[[Any], Any] | None,
        exact_measurements: bool,
        action_is_next_state: bool,
    ):
        import gymnasium
        from gymnasium import spaces

        if not isinstance(env, gymnasium.Env):
            raise TypeError(f"env: expected a gymnasium.Env, got {type(env).__name__}")
        if not isinstance(env.action_space, spaces.Box):
            raise TypeError(
                f"env: the action space must be a gymnasium.spaces.Box (continuous actions), "
                f"got {type(env.action_space).__name__}"
            )
        if distance is not None and not callable(distance):
            raise TypeError(f"distance: expected a function of the observation (mm), got {type(distance).__name__}")
        if tool_points is not None and not callable(tool_points):
            raise TypeError(
                f"tool_points: expected a function of the observation -> (P, 3) mm, got {type(tool_points).__name__}"
            )
        if reset_seed is not None and (
            isinstance(reset_seed, bool) or not isinstance(reset_seed, numbers.Integral) or reset_seed < 0
        ):
            raise ValueError(f"reset_seed: expected an integer >= 0 or None, got {reset_seed!r}")
        if not isinstance(exact_measurements, bool):
            raise ValueError(f"exact_measurements: expected True or False, got {exact_measurements!r}")
        if not isinstance(action_is_next_state, bool):
            raise ValueError(f"action_is_next_state: expected True or False, got {action_is_next_state!r}")
        self.env = env
        self.reward_scale = _positive_scale("reward_scale", reward_scale)
        self.observation_scale = _positive_scale("observation_scale", observation_scale)
        self.action_scale = _positive_scale("action_scale", action_scale)
        self.reset_seed = None if reset_seed is None else int(reset_seed)
        self.exact_measurements = exact_measurements
        self.action_is_next_state = action_is_next_state
        self._distance = distance
        self._tool_points = tool_points
        self._space = env.observation_space
        self._action_shape = tuple(env.action_space.shape)
        self.action_dim = int(np.prod(self._action_shape))
        low = np.asarray(env.action_space.low, dtype=np.float64).reshape(-1) * self.action_scale
        high = np.asarray(env.action_space.high, dtype=np.float64).reshape(-1) * self.action_scale
        self.joint_limits = np.column_stack([low, high])
        self._remembered: collections.OrderedDict[bytes, tuple[Any, float | None]] = collections.OrderedDict()
        self._steps = 0
        observation, info = env.reset(seed=self.reset_seed)
        self.x0 = self._state(observation)
        self.state_dim = int(self.x0.size)
        if distance is None:
            known = start_distance if start_distance is not None else info.get("distance") if info else None
            if known is None:
                raise ValueError(
                    "distance: Gymnasium gives a reward only for a step, so the start's distance is unknown; "
                    "pass distance=function(observation) -> mm, or start_distance= (mm), or have reset() "
                    "report it in info['distance'] (in reward units times reward_scale: mm)"
                )
            start = float(known) if start_distance is not None else float(known) * self.reward_scale
            if not math.isfinite(start) or start < 0:
                raise ValueError(f"start_distance: expected a finite distance >= 0 (mm), got {known!r}")
            self._start_distance: float | None = start
        else:
            if start_distance is not None:
                raise ValueError("start_distance: only with the reward-based distance (distance=None)")
            self._start_distance = None
        self._remember(self.x0, observation, self._start_distance)

    # ---------------------------------------------------------------- the protocol

    def reset(self) -> np.ndarray:
        """Gymnasium's ``reset(seed=reset_seed)``; the scaled, flattened observation ``(n,)``."""
        observation, _ = self.env.reset(seed=self.reset_seed)
        self._steps = 0
        x = self._state(observation)
        self._remember(x, observation, self._start_distance)
        return x

    def step(self, u) -> np.ndarray:
        """Gymnasium's ``step(u / action_scale)``; the next state ``(n,)``.

        Raises:
            ValueError: ``u`` is not ``(m,)`` finite numbers.
            RuntimeError: the episode ended (``terminated`` or ``truncated``) before the
                learner's horizon: a horizon must fit within one episode.
        """
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.action_dim,) or not np.all(np.isfinite(u)):
            raise ValueError(f"u: expected {self.action_dim} finite numbers, got shape {u.shape}")
        action = (u / self.action_scale).reshape(self._action_shape).astype(self.env.action_space.dtype)
        observation, reward, terminated, truncated, _ = self.env.step(action)
        self._steps += 1
        x = self._state(observation)
        self._remember(x, observation, -float(reward) * self.reward_scale)
        if terminated or truncated:
            raise RuntimeError(
                f"env: the Gymnasium episode ended ({'terminated' if terminated else 'truncated'}) after "
                f"{self._steps} steps; the learner's horizon must fit within one episode"
            )
        return x

    def distance(self, x) -> float:
        """The distance (mm) at state ``x``: ``distance(observation)``, or ``-reward *
        reward_scale`` of the step that reached ``x`` (a state this wrapper reported).

        Raises:
            ValueError: with the reward-based distance, ``x`` is not a state this wrapper
                reported recently.
        """
        observation, reward_distance = self._lookup(x)
        if self._distance is not None:
            return float(self._distance(observation))
        if reward_distance is None:
            raise ValueError("x: not a state reached by a step of this environment (its reward is unknown)")
        return reward_distance

    @property
    def tool_points(self) -> Callable[[Any], np.ndarray]:
        """``tool_points(x) -> (P, 3)`` mm when you passed ``tool_points=`` (the task-space
        cost model needs it); without it the attribute is missing."""
        if self._tool_points is None:
            raise AttributeError("tool_points: pass from_gymnasium(..., tool_points=function(observation) -> (P, 3))")
        points = self._tool_points

        def at(x) -> np.ndarray:
            return np.asarray(points(self._lookup(x)[0]), dtype=np.float64).reshape(-1, 3)

        return at

    def close(self) -> None:
        self.env.close()

    def __repr__(self) -> str:
        return (
            f"GymnasiumEnvironment({self.env!r}, n={self.state_dim}, m={self.action_dim}, "
            f"action_scale={self.action_scale:g}, observation_scale={self.observation_scale:g}, "
            f"distance={'function' if self._distance is not None else f'-reward * {self.reward_scale:g}'})"
        )

    # ---------------------------------------------------------------- internals

    def _state(self, observation: Any) -> np.ndarray:
        from gymnasium import spaces

        flat = np.asarray(spaces.flatten(self._space, observation), dtype=np.float64).reshape(-1)
        return flat * self.observation_scale

    def _remember(self, x: np.ndarray, observation: Any, reward_distance: float | None) -> None:
        self._remembered[x.tobytes()] = (observation, reward_distance)
        self._remembered.move_to_end(x.tobytes())
        while len(self._remembered) > _REMEMBERED:
            self._remembered.popitem(last=False)

    def _lookup(self, x) -> tuple[Any, float | None]:
        from gymnasium import spaces

        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.state_dim,):
            raise ValueError(f"x: expected shape ({self.state_dim},), got {x.shape}")
        known = self._remembered.get(x.tobytes())
        if known is not None:
            return known
        return spaces.unflatten(self._space, x / self.observation_scale), None


def from_gymnasium(
    env: Any,
    *,
    distance: Callable[[Any], float] | None = None,
    reward_scale: float = 1.0,
    action_scale: float = 1.0,
    observation_scale: float = 1.0,
    reset_seed: int | None = 0,
    start_distance: float | None = None,
    tool_points: Callable[[Any], Any] | None = None,
    exact_measurements: bool = False,
    action_is_next_state: bool = False,
) -> GymnasiumEnvironment:
    """Wraps a ``gymnasium.Env`` with a ``Box`` action space for :func:`ilqg_rs.learn`.

    Args:
        env: the Gymnasium environment (``gymnasium.make(...)`` or your own ``gymnasium.Env``).
        distance: ``distance(observation) -> mm``, of the observation as Gymnasium gives it
            (before flattening and scaling). None: ``-reward * reward_scale`` of the step that
            reached the state (then the start's distance comes from ``start_distance`` or from
            ``reset()``'s ``info["distance"]``).
        reward_scale: mm per unit of ``-reward`` (1000 when the reward is minus metres).
        action_scale: the learner's units per Gymnasium action unit (``180 / np.pi``: the
            learner works in degrees, Gymnasium receives radians; default 1). The learner's
            defaults follow the action range whatever the units.
        observation_scale: the same for the states (``180 / np.pi`` for joint angles in radians).
        reset_seed: the seed of every ``reset``, so that every rollout starts from the same
            state (None: Gymnasium's own, only for environments whose start is fixed).
        start_distance: the start's distance (mm) for the reward-based distance.
        tool_points: ``tool_points(observation) -> (P, 3)`` mm, for ``Learner(cost_model="task")``.
        exact_measurements: True when every observation is exact (a deterministic simulation):
            ``learn`` then confirms a success from one noise-free rollout.
        action_is_next_state: True when the action is the observation to go to (joint targets
            of a position-controlled arm observed by its joints, in the same scaled units):
            ``learn`` then knows the start pose's rollout without running it.

    Returns:
        a :class:`GymnasiumEnvironment`; its ``x0`` is the learner's start state. When the
        actions are not the next state (``m != n``, or a torque), give the learner ``u0``
        (its initial mean action), e.g. ``Learner(env.x0, u0=np.zeros(env.action_dim))``.

    Raises:
        ImportError: gymnasium is not installed (``pip install "gymnasium[mujoco]"``).
        TypeError: ``env`` is not a ``gymnasium.Env`` or its actions are not a ``Box``.
        ValueError: a scale that is not a positive number; no way to know the start's distance.
    """
    try:
        import gymnasium  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise ImportError('from_gymnasium needs gymnasium: pip install "gymnasium[mujoco]"') from exc
    return GymnasiumEnvironment(
        env,
        distance=distance,
        reward_scale=reward_scale,
        action_scale=action_scale,
        observation_scale=observation_scale,
        reset_seed=reset_seed,
        start_distance=start_distance,
        tool_points=tool_points,
        exact_measurements=exact_measurements,
        action_is_next_state=action_is_next_state,
    )


def _fingertip_distance(observation: Any) -> float:
    """Reacher-v5's fingertip-to-target distance, mm (the observation's last two entries)."""
    return 1000.0 * float(np.linalg.norm(observation[8:10]))


def _fingertip_point(observation: Any) -> np.ndarray:
    """Reacher-v5's fingertip-to-target vector as a tool point (1, 3) mm, whose target is 0."""
    return 1000.0 * np.array([[observation[8], observation[9], 0.0]])


def reacher_v5(reset_seed: int = 0) -> GymnasiumEnvironment:
    """Gymnasium's ``Reacher-v5`` (two torques in [-1, 1]; the observation holds cos q, sin q,
    the target, the joints' velocities and the fingertip-to-target vector in metres) as an
    environment: its distance and tool point are that vector in mm, whose target is the origin
    (``targets=[[0, 0, 0]]`` for the task model); ``reset_seed`` picks the target.

    Raises:
        ImportError: Gymnasium's MuJoCo tasks are not installed (``pip install "gymnasium[mujoco]"``).
    """
    try:
        import gymnasium
    except ImportError as exc:
        raise ImportError('reacher_v5 needs gymnasium: pip install "gymnasium[mujoco]"') from exc
    return from_gymnasium(
        gymnasium.make("Reacher-v5"),
        distance=_fingertip_distance,
        tool_points=_fingertip_point,
        reset_seed=reset_seed,
        exact_measurements=True,
    )
