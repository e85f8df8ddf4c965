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
import dataclasses
import numbers
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from ilqg_rs._core import LinearGaussian
from ilqg_rs.envs.noise import MeasurementNoise, NoiseSource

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

_MODES = ("kinematic", "physics")

# Simulated values (steps x state size) stored per call of mujoco.rollout: 8 bytes each.
_VALUES_PER_CALL = 2**21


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


def _finite_array(name: str, value, shape: tuple) -> np.ndarray:
    """A float64 C-order copy of ``value`` of the given shape, or a ``ValueError`` naming ``name``.

    ``shape`` holds sizes, ``None`` for any size, and may start with ``...`` for any number
    of leading dimensions.
    """
    leading = shape[:1] == (Ellipsis,)
    fixed = shape[1:] if leading else shape
    expected = "(" + ", ".join(["..."] * leading + ["any" if s is None else str(s) for s in fixed])
    expected += ",)" if len(shape) == 1 else ")"
    try:
        arr = np.array(value, dtype=np.float64, order="C")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a float array of shape {expected}") from exc
    ndim_ok = arr.ndim >= len(fixed) if leading else arr.ndim == len(fixed)
    tail = arr.shape[arr.ndim - len(fixed) :] if ndim_ok else ()
    if not ndim_ok or any(s is not None and s != d for s, d in zip(fixed, tail, strict=True)):
        raise ValueError(f"{name}: expected shape {expected}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return arr


def _cross_matrices(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cross-product matrix ``W`` of the unit ``axis`` (3,) and ``W @ W``: a turn by
    ``angle`` about the axis is Rodrigues' ``I + sin W + (1 - cos) W^2`` (computed once per
    joint)."""
    wx = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return wx, wx @ wx


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


class _Chain:
    """Serial hinge chain from the base frame to a site, evaluated in NumPy (SI units).

    Reproduces MuJoCo's ``mj_kinematics`` for the chain: each body is placed by its fixed
    offset from its parent, then turned about its hinge's anchor by ``q - qpos0``.
    """

    def __init__(self, model: mujoco.MjModel, joint_ids: Sequence[int], site_id: int):
        index_of = {int(j): i for i, j in enumerate(joint_ids)}
        path = []
        body = int(model.site_bodyid[site_id])
        while body != 0:
            path.append(body)
            body = int(model.body_parentid[body])
        path.reverse()
        first = next((i for i, b in enumerate(path) if any(int(model.jnt_bodyid[j]) == b for j in joint_ids)), None)
        if first is None:
            raise ValueError("joint_names: none of the joints is on the path to the site")
        # One step per hinge: move by ``rot @ offset``, then turn by ``A + sin B + (1 - cos) C``
        # (Rodrigues' formula with the fixed rotation before the hinge multiplied in); each
        # body's fixed offset and the hinges' anchors are folded into the offsets, so a pose
        # costs a third of the NumPy calls of walking the bodies one by one.
        t, r = np.zeros(3), np.eye(3)  # the fixed transform pending since the last hinge
        offsets, turn_parts, joint_index, joint_zero = [], [], [], []
        found = set()
        for b in path[first:]:
            t, r = t + r @ model.body_pos[b], r @ _quat_to_mat(model.body_quat[b])
            for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                if j not in index_of:
                    raise ValueError(f"joint_names: joint {name!r} moves the site but is not listed")
                if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                    raise ValueError(f"joint_names: joint {name!r} is not a hinge")
                anchor = model.jnt_pos[j].copy()
                wx, wx2 = _cross_matrices(model.jnt_axis[j].copy())
                offsets.append(t + r @ anchor)
                turn_parts.append((r, r @ wx, r @ wx2))
                joint_index.append(index_of[j])
                joint_zero.append(float(model.qpos0[model.jnt_qposadr[j]]))
                t, r = -anchor, np.eye(3)
                found.add(j)
        missing = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joint_ids if j not in found]
        if missing:
            raise ValueError(f"joint_names: {missing} do not move the site")
        # The body at `first` has a listed hinge, so there is at least one step.
        self._offsets = offsets
        self._turn_parts = tuple(np.array([parts[k] for parts in turn_parts]) for k in range(3))
        self._joint_index = np.array(joint_index, dtype=np.intp)
        self._joint_zero = np.array(joint_zero)
        self._last = (t + r @ model.site_pos[site_id], r @ _quat_to_mat(model.site_quat[site_id]))

    def pose(self, q: np.ndarray):
        """Site pose in the base frame for joint angles ``q`` (..., n) radians.

        Returns ``(position (..., 3) metres, rotation (..., 3, 3))``.
        """
        angles = q[..., self._joint_index] - self._joint_zero
        a, b, c = self._turn_parts
        # Every hinge's turn at once, (..., hinges, 3, 3).
        turns = a + np.sin(angles)[..., None, None] * b + (1.0 - np.cos(angles))[..., None, None] * c
        pos, rot = self._offsets[0] + np.zeros((*q.shape[:-1], 3)), turns[..., 0, :, :]
        for k in range(1, len(self._offsets)):
            pos = pos + rot @ self._offsets[k]
            rot = rot @ turns[..., k, :, :]
        offset, last = self._last
        return pos + rot @ offset, rot @ last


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
        mode: ``"kinematic"`` (``x_{t+1} = u_t`` exactly, commands are not limited) or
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
        if np.ndim(tcp_offset) == 0:
            tcp = np.array([0.0, 0.0, 1.0]) * _finite_array("tcp_offset", tcp_offset, ())
        else:
            tcp = _finite_array("tcp_offset", tcp_offset, (3,))
        #: (3,) mm, the TCP in the flange frame.
        self.tcp_offset = tcp
        #: (P, 3) mm, the tool points in the flange frame.
        self.tool_offsets = (
            tcp[None].copy() if tool_points is None else _finite_array("tool_points", tool_points, (None, 3))
        )
        n_points = self.tool_offsets.shape[0]
        if n_points == 0:
            raise ValueError("tool_points: expected shape (P, 3) with P >= 1, got (0, 3)")
        if target_points is None:
            if n_points > 1:
                raise ValueError(
                    f"target_points: required with {n_points} tool_points (expected shape ({n_points}, 3))"
                )
            self.target_points = self.target[None].copy()
        else:
            self.target_points = _finite_array("target_points", target_points, (n_points, 3))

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
        self._pool: Any = None  # mujoco.rollout.Rollout, made on the first batched physics call
        if mode == "physics":
            self._setup_physics()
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
        n, m = self.state_dim, self.action_dim
        trusted = isinstance(controller, LinearGaussian)
        if trusted:
            # The core's controller knows its sizes and never acts with NaN/Inf.
            horizon = controller.horizon
            if (controller.action_dim, controller.state_dim) != (m, n):
                raise ValueError(
                    f"controller: expected (T, {m}, {n}), got (T, {controller.action_dim}, {controller.state_dim})"
                )
        else:
            gains = np.asarray(controller.K)
            if gains.ndim != 3 or gains.shape[1:] != (m, n) or gains.shape[0] < 1:
                raise ValueError(f"controller.K: expected shape (T, {m}, {n}), got {gains.shape}")
            horizon = gains.shape[0]
            for attr, shape in (("k", (horizon, m)), ("cov", (horizon, m, m))):
                if np.shape(getattr(controller, attr)) != shape:
                    raise ValueError(
                        f"controller.{attr}: expected shape {shape}, got {np.shape(getattr(controller, attr))}"
                    )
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
        if self._pool is not None:
            self._pool.close()
            self._pool = None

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

    def _setup_physics(self) -> None:
        """Map joints to their position servos and start the rollout thread pool."""
        model = self.model
        actuators = []
        for j, name in zip(self._joint_ids, self.joint_names, strict=True):
            found = [
                a
                for a in range(model.nu)
                if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[a, 0] == j
            ]
            if len(found) != 1:
                raise ValueError(
                    f"model_path: joint {name!r} needs exactly one actuator for physics mode, found {len(found)}"
                )
            a = found[0]
            kp = model.actuator_gainprm[a, 0]
            servo = (
                model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_AFFINE
                and kp > 0
                and np.isclose(model.actuator_biasprm[a, 1], -kp)
                and model.actuator_gear[a, 0] == 1.0
            )
            if not servo:
                raise ValueError(
                    f"model_path: the actuator of joint {name!r} is not a position servo (ctrl = joint angle)"
                )
            actuators.append(a)
        self._actuator_ids = np.array(actuators)
        self._qpos_adr = model.jnt_qposadr[self._joint_ids]
        self._state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        # mj_getState lays the state out in the order of the mjtState bits: time, qpos, ...
        self._qpos_offset = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
        self._settle_steps = max(1, round(self.settle_time / model.opt.timestep))
        threads = self.n_threads if self.n_threads > 1 else 0  # 0: run on the calling thread
        self._pool = mj_rollout.Rollout(nthread=threads)
        self._datas = [mujoco.MjData(model) for _ in range(max(1, threads))]
        self._ctrl0 = mujoco.MjData(model).ctrl.copy()

    def _rest_state(self, x_deg: np.ndarray) -> np.ndarray:
        """Full physics state of the arm at rest at ``x_deg`` (servos holding it)."""
        data = mujoco.MjData(self.model)
        data.qpos[self._qpos_adr] = np.radians(x_deg)
        state = np.empty(mujoco.mj_stateSize(self.model, self._state_spec))
        mujoco.mj_getState(self.model, data, state, self._state_spec)
        return state

    def _move(self, sim: np.ndarray, start: np.ndarray, command: np.ndarray):
        """Simulate one move for a batch of arms.

        Args:
            sim: (B, nstate) full physics states.
            start: (B, n) current joint angles, degrees (the ramp's start).
            command: (B, n) commanded joint angles, degrees.

        The servo targets go from ``start`` to ``command`` in a straight line in joint space,
        all joints arriving together at ``relative_velocity`` of the speed limit of the
        slowest, then stay at
        ``command`` for ``settle_time``. Each arm is read after its own ramp plus settle time,
        so an arm's result does not depend on the rest of the batch.

        Returns ``(sim (B, nstate), joints (B, n) degrees)`` after the move.
        """
        dt = self.model.opt.timestep
        delta = command - start
        duration = np.max(np.abs(delta) / (self.max_joint_speed * self.relative_velocity), axis=1)
        # rounded first so that a ramp of exactly k steps is not made k + 1 by float error
        ramp_steps = np.ceil(np.round(duration / dt, 9)).astype(int)
        total_steps = ramp_steps + self._settle_steps
        # the rollout stores every step of every arm: bound that memory by batching the arms
        per_call = max(8 * len(self._datas), _VALUES_PER_CALL // (total_steps.max() * sim.shape[1]))
        final = np.empty_like(sim)
        for lo in range(0, len(sim), per_call):
            rows = slice(lo, lo + per_call)
            steps = np.arange(1, total_steps[rows].max() + 1)
            fraction = np.minimum(1.0, steps / np.maximum(ramp_steps[rows], 1)[:, None])
            targets = start[rows, None, :] + fraction[..., None] * delta[rows, None, :]
            ctrl = np.tile(self._ctrl0, (*targets.shape[:2], 1))
            ctrl[..., self._actuator_ids] = np.radians(targets)
            out, _ = self._pool.rollout(
                self.model, self._datas, sim[rows], ctrl, initial_warmstart=np.zeros((len(ctrl), self.model.nv))
            )
            final[rows] = out[np.arange(len(ctrl)), total_steps[rows] - 1]
        joints = np.degrees(final[:, self._qpos_offset + self._qpos_adr])
        return final, joints
