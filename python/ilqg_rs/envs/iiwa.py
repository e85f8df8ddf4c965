"""KUKA LBR iiwa 14 Cartesian positioning task on MuJoCo.

Units throughout: joint angles in **degrees** (states ``x`` and actions ``u``), Cartesian
positions and distances in **millimetres**, expressed in the robot's base frame (the frame of
the body that carries the first joint's body). The MJCF itself is in SI units; conversion
happens only here.

Two modes share one interface:

* ``"kinematic"``: the arm goes exactly where it is told, ``x_{t+1} = u_t``; tool positions
  come from forward kinematics in NumPy (vectorised, no simulation).
* ``"physics"``: every command is ramped at the joint speed limits into the model's
  torque-limited, gravity-compensated position servos, simulated until settled, and the
  settled joints are measured; tool positions are the forward kinematics of the measured
  joints, as the arm's controller reports them. Batches run in MuJoCo's C threads
  (``mujoco.rollout``).
"""

from __future__ import annotations

import collections
import numbers
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from ilqg_rs.envs._checks import _finite_array
from ilqg_rs.envs._kinematics import _Chain, tool_geometry
from ilqg_rs.envs._servos import ServoPhysics
from ilqg_rs.envs.noise import MeasurementNoise, NoiseSource
from ilqg_rs.envs.rollouts import Rollouts, controller_horizon

__all__ = [
    "DEFAULT_MODEL_PATH",
    "IIWA_MAX_JOINT_SPEED",
    "R_TCP_OFFSET",
    "IiwaPositioning",
    "Rollouts",
]

#: The MJCF shipped with the package (KUKA LBR iiwa 14 R820, flange site ``"flange"``).
DEFAULT_MODEL_PATH = Path(__file__).with_name("iiwa14.xml")

#: KUKA's maximum joint speeds, degrees per second.
IIWA_MAX_JOINT_SPEED = np.array([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])
IIWA_MAX_JOINT_SPEED.setflags(write=False)

#: Tool length (mm along the flange z axis) of the arm in the paper's situation R.
#: Derived from this model's forward kinematics: with the paper's final command
#: (144.266, 25.351, 2.328, -56.812, 5.385, 24.984, 4.754) deg the bare flange is at
#: p = (-578.726, 387.245, 757.431) mm, 25.893 mm from the target (-600, 400, 750) mm, with
#: tool axis z = (-0.8203, 0.4919, -0.2919). The offset s minimising |p + s z - target| is
#: s = z . (target - p) = 25.893 mm; the TCP then misses the target by 0.134 mm across the
#: tool axis (the real tool and arm differ slightly from this ideal model).
R_TCP_OFFSET = 25.893

_SITUATIONS = {
    "S": dict(x0=np.zeros(7), target=np.array([500.0, 500.0, 500.0]), tcp_offset=0.0),
    "R": dict(
        x0=np.array([140.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
        target=np.array([-600.0, 400.0, 750.0]),
        tcp_offset=R_TCP_OFFSET,
    ),
}

_MODES = ("kinematic", "physics")  # and "torque": IiwaTorque


class IiwaPositioning:
    """Put the tool point(s) of a MuJoCo KUKA LBR iiwa on a Cartesian target.

    The environment protocol of ``ilqg_rs``: ``state_dim``, ``action_dim``, ``reset()``,
    ``step(u)``, ``distance(x)``, ``tool_points(x)`` and the batched ``rollouts``.
    The state is the 7 measured joint angles and the action the 7 commanded joint angles,
    both in degrees; distances and positions are in millimetres in the base frame.

    Args:
        target: (3,) mm, the target of the TCP.
        x0: (7,) degrees, the start pose (default all zeros, the straight arm); it must lie
            inside the model's joint limits.
        mode: ``"torque"`` gives the torque-driven task instead (:class:`ilqg_rs.envs.IiwaTorque`:
            the state holds the joints' velocities, the action is the joint torques; its own
            options). ``"kinematic"`` (``x_{t+1} = u_t`` exactly, commands are not limited) or
            ``"physics"`` (simulated servos; a command beyond a joint limit ends at the limit,
            as set by the model's joint and control ranges, and the measured state shows it).
        tcp_offset: the TCP in the flange frame, mm: a float (distance along the flange z
            axis, i.e. the tool length) or a (3,) vector.
        tool_points: (P, 3) mm, points on the tool in the flange frame whose mean distance to
            ``target_points`` is the task's distance (the paper's orientation variant).
            Default: the TCP alone.
        target_points: (P, 3) mm in the base frame, one target per tool point. Default:
            ``target`` when there is one tool point; required for several.
        model_path: an MJCF of your own (e.g. a MuJoCo Menagerie iiwa); default the packaged
            ``iiwa14.xml``. Physics mode needs one position servo (ctrl = joint angle) per
            joint; gravity compensation is the model's business.
        joint_names: the 7 (or ``n``) hinge joints of the arm, base first
            (default ``joint1`` ... ``joint7``).
        site: the flange site (default ``"flange"``), z axis out of the flange.
        settle_time: seconds simulated after the end of the command ramp (physics mode), and
            counted after every move in the motion time (both modes).
        max_joint_speed: (n,) degrees per second of the command ramp (default KUKA's; required
            for an arm of other than 7 joints in physics mode only: a kinematic arm of other
            than 7 joints without it has infinite speeds, and its motion time counts only the
            settling).
        relative_velocity: the fraction of ``max_joint_speed`` a move runs at, in (0, 1] (a KUKA
            controller's ``jRelVel``; default 1): the physics ramp's speed and the motion time.
        n_threads: simulation threads for batched physics rollouts (default: all cores).
        noise: an :class:`ilqg_rs.envs.MeasurementNoise` (tool-point noise, encoder noise,
            repeatability of each move, start scatter), or None for exact measurements. The
            learner then sees noisy joints and tool points; the truth stays in the ``true_``
            fields of :meth:`rollouts` and in :attr:`true_state`.
        noise_seed: the seed of the measurement noise (None: fresh entropy).
        between_rollouts: ``"return"`` (default): ``reset()`` and every rollout go back to
            ``x0`` first; ``"stay"``: the arm stays where it is and the next rollout starts there
            (no move back: much less motion, but starts far from ``x0``: ``learn`` then needs a
            ``start_tolerance`` that admits them, e.g. ``math.inf``).
    """

    def __new__(cls, *args: Any, mode: str = "kinematic", **options: Any) -> Any:
        # The torque mode is an environment of its own (the state holds the velocities).
        if mode == "torque":
            from ilqg_rs.envs.torque import IiwaTorque

            return IiwaTorque(*args, **options)
        return super().__new__(cls)

    def __init__(
        self,
        target,
        x0=None,
        mode: str = "kinematic",
        tcp_offset: float | Sequence[float] = 0.0,
        tool_points=None,
        target_points=None,
        model_path: str | os.PathLike | None = None,
        joint_names: Sequence[str] | None = None,
        site: str | None = None,
        settle_time: float = 1.5,
        max_joint_speed=None,
        relative_velocity: float = 1.0,
        n_threads: int | None = None,
        noise: MeasurementNoise | None = None,
        noise_seed: int | None = None,
        between_rollouts: str = "return",
    ):
        if mode not in _MODES:
            raise ValueError(f"mode: expected one of {_MODES}, got {mode!r}")
        self.mode = mode
        self.model_path = Path(model_path) if model_path is not None else DEFAULT_MODEL_PATH
        try:
            self.model = mujoco.MjModel.from_xml_path(str(self.model_path))
        except ValueError as exc:
            raise ValueError(f"model_path: cannot load {self.model_path}: {exc}") from exc
        joint_names = tuple(joint_names) if joint_names is not None else tuple(f"joint{i}" for i in range(1, 8))
        if len(set(joint_names)) != len(joint_names) or not joint_names:
            raise ValueError(f"joint_names: expected distinct joint names, got {joint_names}")
        self.joint_names = joint_names
        self._joint_ids = np.array(
            [self._lookup("joint_names", mujoco.mjtObj.mjOBJ_JOINT, name) for name in joint_names]
        )
        self.site = site if site is not None else "flange"
        site_id = self._lookup("site", mujoco.mjtObj.mjOBJ_SITE, self.site)
        self._chain = _Chain(self.model, [int(j) for j in self._joint_ids], site_id)
        n = len(joint_names)
        self.state_dim = n
        self.action_dim = n
        #: The action is the joint target, the state the joints reached: commanding the start
        #: keeps the arm there.
        self.action_is_next_state = True
        #: The unit of the learner's exploration and margins: a degree per joint.
        self.action_unit = 1.0
        limited = self.model.jnt_limited[self._joint_ids].astype(bool)
        #: (n, 2) joint limits in degrees, from the model (infinite for unlimited joints).
        self.joint_limits = np.where(
            limited[:, None], np.degrees(self.model.jnt_range[self._joint_ids]), [-np.inf, np.inf]
        )

        self.target = _finite_array("target", target, (3,))
        self.x0 = _finite_array("x0", np.zeros(n) if x0 is None else x0, (n,))
        outside = (self.x0 < self.joint_limits[:, 0]) | (self.x0 > self.joint_limits[:, 1])
        if np.any(outside):
            raise ValueError(
                f"x0: joints {list(np.nonzero(outside)[0] + 1)} are outside the "
                f"joint limits {self.joint_limits.tolist()} degrees"
            )
        #: (3,) mm, the TCP in the flange frame; (P, 3) mm, the tool points in the flange frame;
        #: (P, 3) mm, their targets in the base frame.
        self.tcp_offset, self.tool_offsets, self.target_points = tool_geometry(
            self.target, tcp_offset, tool_points, target_points
        )

        if not (isinstance(settle_time, numbers.Real) and np.isfinite(settle_time) and settle_time > 0):
            raise ValueError(f"settle_time: expected a positive number of seconds, got {settle_time}")
        self.settle_time: float = float(settle_time)
        if max_joint_speed is None and n != 7 and mode == "kinematic":
            # Only the physics mode ramps commands; a kinematic move takes no time.
            self.max_joint_speed: np.ndarray = np.full(n, np.inf)
        else:
            if max_joint_speed is None:
                if n != 7:
                    raise ValueError(
                        f"max_joint_speed: physics mode needs it for an arm of {n} joints (the default is the iiwa's 7)"
                    )
                max_joint_speed = IIWA_MAX_JOINT_SPEED
            self.max_joint_speed = _finite_array("max_joint_speed", max_joint_speed, (n,))
            if np.any(self.max_joint_speed <= 0):
                raise ValueError("max_joint_speed: must be positive (degrees per second)")
        if not (isinstance(relative_velocity, numbers.Real) and 0 < relative_velocity <= 1):
            raise ValueError(f"relative_velocity: expected a number in (0, 1], got {relative_velocity!r}")
        self.relative_velocity: float = float(relative_velocity)
        #: Seconds of motion of every move so far (resets, steps and rollouts), see
        #: :meth:`move_duration`.
        self.motion_time: float = 0.0
        if n_threads is not None and (not isinstance(n_threads, numbers.Integral) or n_threads < 1):
            raise ValueError(f"n_threads: expected a positive integer, got {n_threads!r}")
        self.n_threads: int = int(n_threads) if n_threads is not None else (os.cpu_count() or 1)

        self._noise: NoiseSource = NoiseSource(noise, noise_seed)
        #: The measurement model (None: exact measurements).
        self.noise: MeasurementNoise | None = noise
        # Measured tool points of the states this environment reported, by state: what the arm
        # reported for that pose (distance() and tool_points() of a reported state return it).
        self._measured: collections.OrderedDict[bytes, np.ndarray] = collections.OrderedDict()
        # The servos' simulation (physics mode).
        self._servos: ServoPhysics | None = None
        if mode == "physics":
            self._servos = ServoPhysics(self.model, self._joint_ids, self.joint_names, self.settle_time, self.n_threads)
        if between_rollouts not in ("return", "stay"):
            raise ValueError(f"between_rollouts: expected 'return' or 'stay', got {between_rollouts!r}")
        self.between_rollouts: str = between_rollouts
        self._pose: np.ndarray = self.x0.copy()  # the true joints at the end of the last move, for the motion time
        # The arm starts at rest at x0 (with a start scatter, near it).
        self._true: np.ndarray = self._noise.start(self.x0)
        # The full physics state (physics mode; empty in kinematic mode).
        self._state: np.ndarray = self._rest_state(self._true) if mode == "physics" else np.empty(0)
        self._report(self._true)

    @classmethod
    def situation(cls, name: str, **options) -> IiwaPositioning:
        """One of the paper's situations; ``options`` go to the constructor and override.

        * ``"S"`` (simulation): ``x0 = 0``, target (500, 500, 500) mm, bare flange.
        * ``"R"`` (robot): ``x0 = (140, 0, 0, 0, 0, 0, 0)`` degrees, target
          (-600, 400, 750) mm, with the paper's tool (``tcp_offset = R_TCP_OFFSET`` mm).
        """
        if name not in _SITUATIONS:
            raise ValueError(f"name: expected one of {sorted(_SITUATIONS)}, got {name!r}")
        return cls(**{**_SITUATIONS[name], **options})

    # ---------------------------------------------------------------- protocol

    @property
    def exact_measurements(self) -> bool:
        """Whether every measurement is the truth (no noise model, or all levels zero): a
        repeated noise-free rollout then reports the same numbers."""
        return self._noise.exact

    def seed_noise(self, seed: int | None) -> None:
        """Draw the measurement noise from here on from a generator seeded with ``seed`` (None:
        fresh entropy), as a new environment with ``noise_seed=seed`` would. Nothing else
        changes (the arm stays where it is); without a noise model nothing is drawn anyway.

        Raises:
            ValueError: ``seed`` is not an integer >= 0 or None.
        """
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0):
            raise ValueError(f"seed: expected an integer >= 0 or None, got {seed!r}")
        self._noise = NoiseSource(self.noise, None if seed is None else int(seed))

    @property
    def true_state(self) -> np.ndarray:
        """The joint angles (n,) degrees the arm is at (the truth behind the last report)."""
        return self._true.copy()

    def move_duration(self, start, command) -> np.ndarray:
        """Seconds a move from the joints ``start`` to ``command`` (..., n) degrees takes: the
        slowest joint at ``relative_velocity`` of its speed limit, then ``settle_time``; no
        time for no move. Returns (...)."""
        delta = np.abs(np.asarray(command, dtype=np.float64) - np.asarray(start, dtype=np.float64))
        ramp = np.max(delta / (self.max_joint_speed * self.relative_velocity), axis=-1)
        return np.where(np.max(delta, axis=-1) > 0, ramp + self.settle_time, 0.0)

    def reset(self) -> np.ndarray:
        """Put the arm back at ``x0`` (at rest; with a start scatter, near it); returns the
        measured joints (n,) degrees (``x0`` itself without noise). With
        ``between_rollouts="stay"`` the arm stays where it is (its joints are measured again)."""
        if self.between_rollouts == "stay":
            return self._report(self._true)
        self.motion_time += float(self.move_duration(self._pose, self.x0))
        self._true = self._noise.start(self.x0)
        self._pose = self._true
        if self.mode == "physics":
            self._state = self._rest_state(self._true)
        return self._report(self._true)

    def step(self, u) -> np.ndarray:
        """Command the joint angles ``u`` (n,) degrees; returns the measured state (n,) degrees.

        Kinematic mode: the arm reaches ``u`` (up to its repeatability). Physics mode: the
        settled joint angles.
        """
        u = _finite_array("u", u, (self.action_dim,))
        self.motion_time += float(self.move_duration(self._true, u))
        command = self._noise.reached(u)
        if self.mode == "kinematic":
            self._true = command
        else:
            states, x = self._move(self._state[None], self._true[None], command[None])
            self._state, self._true = states[0], x[0]
        self._pose = self._true
        return self._report(self._true)

    def distance(self, x) -> float:
        """Mean distance (mm) of the tool points to their targets in state ``x`` (n,) degrees,
        as measured (:meth:`tool_points`)."""
        points = self.tool_points(x)
        return float(np.linalg.norm(points - self.target_points, axis=-1).mean())

    def distances(self, states) -> np.ndarray:
        """The model's distances, exact: ``states`` (..., n) degrees -> (...) mm."""
        points = self.tool_points_batch(_finite_array("states", states, (..., self.state_dim)))
        return np.linalg.norm(points - self.target_points, axis=-1).mean(axis=-1)

    def tool_points(self, x) -> np.ndarray:
        """Tool points (P, 3) mm in the base frame for the state ``x`` (n,) degrees, as measured:
        for a state this environment reported, the tool points it measured there; for any other
        state, a fresh measurement of the model's tool points at ``x``."""
        x = _finite_array("x", x, (self.state_dim,))
        measured = self._measured.get(x.tobytes())
        if measured is not None:
            return measured.copy()
        return self._noise.points(self.tool_points_batch(x))

    def tool_points_batch(self, states) -> np.ndarray:
        """Tool points (..., P, 3) mm in the base frame for ``states`` (..., n) degrees."""
        return self._points(_finite_array("states", states, (..., self.state_dim)))

    def _points(self, states: np.ndarray) -> np.ndarray:
        """:meth:`tool_points_batch` of checked ``states`` (the simulation's own)."""
        pos, rot = self._chain.pose(np.radians(states))
        return 1000.0 * pos[..., None, :] + np.einsum("...ij,pj->...pi", rot, self.tool_offsets)

    def flange_pose(self, q_deg):
        """Flange pose for joint angles ``q_deg`` (..., n) degrees.

        Returns ``(position (..., 3) mm, rotation (..., 3, 3))`` in the base frame; the
        rotation's columns are the flange axes, column 2 the tool axis.
        """
        q = _finite_array("q_deg", q_deg, (..., self.state_dim))
        pos, rot = self._chain.pose(np.radians(q))
        return 1000.0 * pos, rot

    def flange_position(self, x) -> np.ndarray:
        """Flange position (..., 3) mm for joint angles ``x`` (..., n) degrees."""
        return self.flange_pose(x)[0]

    def forward_kinematics(self, q_deg) -> np.ndarray:
        """TCP position (..., 3) mm for joint angles ``q_deg`` (..., n) degrees."""
        pos, rot = self.flange_pose(q_deg)
        return pos + rot @ self.tcp_offset

    def rollouts(self, controller, noise) -> Rollouts:
        """Roll out ``controller`` ``N`` times from ``x0``, all in one batch.

        Args:
            controller: any object with ``K`` (T, m, n), ``k`` (T, m), ``cov`` (T, m, m) and
                ``act(t, x, noise)`` mapping ``x`` (B, n) and standard-normal ``noise``
                (B, m) to actions (B, m), degrees (``ilqg_rs.LinearGaussian`` is one).
            noise: (N, T, m) standard-normal draws; zeros give noise-free rollouts.

        Returns the :class:`Rollouts`. The result equals ``N`` runs of ``reset()`` and
        ``step(controller.act(t, x[None], noise[i, t][None])[0])``; the environment's own
        current state is left untouched.
        """
        m = self.action_dim
        horizon, trusted = controller_horizon(controller, self.state_dim, m)
        noise = _finite_array("noise", noise, (None, horizon, m))
        batch = noise.shape[0]
        if batch < 1:
            raise ValueError(f"noise: expected shape (N, {horizon}, {m}) with N >= 1, got {noise.shape}")

        if self.between_rollouts == "return":
            true0 = self._noise.start(self.x0, batch)
            sim = np.array([self._rest_state(x) for x in true0]) if self.mode == "physics" else None
            parts = [self._simulate(controller, noise, true0, sim, trusted)]
            previous_end = np.concatenate([self._pose[None], parts[0][0][:-1, -1]])
            self._pose = parts[0][0][-1, -1].copy()
            back = self.move_duration(previous_end, self.x0)
        else:
            # Each rollout starts where the previous one ended: one at a time.
            parts = []
            for i in range(batch):
                sim = self._state[None] if self.mode == "physics" else None
                parts.append(self._simulate(controller, noise[i : i + 1], self._true[None], sim, trusted))
                self._true = self._pose = parts[-1][0][0, -1].copy()
                if self.mode == "physics":
                    self._state = parts[-1][3][0]
            back = np.zeros(batch)
        true, states, actions = (np.concatenate([part[k] for part in parts]) for k in range(3))
        true_points = self._points(true)
        points = self._noise.points(true_points)
        durations = back + self.move_duration(true[:, :-1], actions).sum(axis=1)
        self.motion_time += float(durations.sum())
        return Rollouts(
            states=states,
            actions=actions,
            distances=np.linalg.norm(points - self.target_points, axis=-1).mean(axis=-1),
            tool_points=points,
            true_states=true,
            true_tool_points=true_points,
            true_distances=np.linalg.norm(true_points - self.target_points, axis=-1).mean(axis=-1),
            durations=durations,
        )

    def _simulate(self, controller, noise: np.ndarray, true0: np.ndarray, sim: np.ndarray | None, trusted: bool):
        """``N`` rollouts from the true starts ``true0`` (N, n) (physics: their simulation
        states ``sim``); the controller acts on the measured joints (its actions checked unless
        ``trusted``). Returns ``(true (N, T+1, n), measured (N, T+1, n), actions (N, T, m), sim)``."""
        batch, horizon, m = noise.shape
        true = np.empty((batch, horizon + 1, self.state_dim))
        measured = np.empty_like(true)
        actions = np.empty((batch, horizon, m))
        true[:, 0] = true0
        measured[:, 0] = self._noise.joints(true0)
        for t in range(horizon):
            u = controller.act(t, np.ascontiguousarray(measured[:, t]), np.ascontiguousarray(noise[:, t]))
            actions[:, t] = u if trusted else _finite_array(f"controller.act(t={t}) output", u, (batch, m))
            command = self._noise.reached(actions[:, t])
            if self.mode == "kinematic":
                true[:, t + 1] = command
            else:
                assert sim is not None  # physics mode
                sim, true[:, t + 1] = self._move(sim, true[:, t], command)
            measured[:, t + 1] = self._noise.joints(true[:, t + 1])
        return true, measured, actions, sim

    def identity(self) -> dict[str, Any]:
        """What makes a run in this environment the same run, as plain values (run logs
        compare it before resuming): the mode, the SHA-256 of the model file, the joints and
        the site, ``x0``, the target and target points, the tool offsets and the physics
        settings (settling time, ramp speeds). The thread count is not part of it."""
        import hashlib

        return {
            "environment": "IiwaPositioning",
            "mode": self.mode,
            "model_sha256": hashlib.sha256(self.model_path.read_bytes()).hexdigest(),
            "joint_names": list(self.joint_names),
            "site": self.site,
            "x0": self.x0.tolist(),
            "target": self.target.tolist(),
            "target_points": self.target_points.tolist(),
            "tool_offsets": self.tool_offsets.tolist(),
            "tcp_offset": self.tcp_offset.tolist(),
            "settle_time": self.settle_time,
            "max_joint_speed": self.max_joint_speed.tolist(),
        }

    def close(self) -> None:
        """Stop the simulation threads (physics mode); the environment is unusable after."""
        if self._servos is not None:
            self._servos.close()

    def __enter__(self) -> IiwaPositioning:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"IiwaPositioning(target={self.target.tolist()}, x0={self.x0.tolist()}, "
            f"mode={self.mode!r}, tcp_offset={self.tcp_offset.tolist()}, "
            f"model_path={str(self.model_path)!r})"
        )

    # ---------------------------------------------------------------- internals

    def _report(self, true: np.ndarray) -> np.ndarray:
        """The measured joints for the true ones, with the tool points measured there kept
        under them (the last few thousand states)."""
        measured = self._noise.joints(true)
        self._measured[measured.tobytes()] = self._noise.points(self._points(true))
        while len(self._measured) > 4096:
            self._measured.popitem(last=False)
        return measured.copy()

    def _lookup(self, argument: str, kind, name: str) -> int:
        index = mujoco.mj_name2id(self.model, kind, name)
        if index < 0:
            raise ValueError(f"{argument}: {name!r} is not in {self.model_path}")
        return index

    def _rest_state(self, x_deg: np.ndarray) -> np.ndarray:
        """Full physics state of the arm at rest at ``x_deg`` (servos holding it)."""
        assert self._servos is not None  # physics mode
        return self._servos.rest_state(x_deg)

    def _move(self, sim: np.ndarray, start: np.ndarray, command: np.ndarray):
        """Simulate one move for a batch of arms (:meth:`ServoPhysics.move` at
        ``relative_velocity`` of the speed limits). Returns ``(sim (B, nstate), joints (B, n)
        degrees)`` after the move."""
        assert self._servos is not None  # physics mode
        return self._servos.move(sim, start, command, self.max_joint_speed * self.relative_velocity)
