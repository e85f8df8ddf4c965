"""``KstArm``: our own client for a KUKA LBR iiwa behind the KUKA Sunrise Toolbox server.

The command words and replies, and the server's rules this client obeys, are listed (with where
they were checked) in :mod:`ilqg_rs.arm.protocol`. The client is an ``ilqg_rs`` environment
(:class:`ilqg_rs.Environment`, with ``tool_points`` and ``joint_limits``):
``ilqg_rs.learn(arm, learner)`` drives it like the simulated ``IiwaPositioning``.

Units: joint angles in degrees in this API (radians on the wire), positions in mm in the robot's
base frame.

Safety, in the order a move goes through it:

1. the commanded joints pass the safety envelope (``envelope.apply(u, x)`` with ``x`` the last
   measured joints: clipped, or ``ilqg_rs.EnvelopeViolation`` raised before anything is sent);
2. the radians are rounded for the wire; a joint whose rounding would leave the envelope is
   rounded the other way, and the wire value itself is checked with ``envelope.contains``
   (nothing is sent if it fails);
3. only then ``jp_...`` and ``doPTPinJS`` go out; the client waits for the end of the move (the
   move's predicted duration at the pendant's override, with a margin) and reads back the
   joints and the end-effector pose.

Before the first move the reported joints must match ``x0`` within ``start_tolerance``
degrees, else :class:`ArmStartMismatch` is raised and nothing moves. Every link failure
(refused or dropped connection, a reply that does not come, a reply that does not parse, a
``nak``) closes the socket and raises a typed :class:`ArmError` whose message says what to do;
no call blocks longer than its timeout. Every command is sent once: a lost or late reply is
never answered by sending the command again; during a move the client then asks where the arm
is (``getJointsPositions``, until it stands still) and says so in the error. The server serves
one connection per application start, so the client never reconnects on its own: after a
failure the operator restarts the application on the pendant, and a run with a log resumes
from it.
"""

from __future__ import annotations

import collections
import math
import numbers
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ilqg_rs.arm import protocol as kst
from ilqg_rs.arm._envelope import checked_envelope, describe_envelope, toward, wire_radians
from ilqg_rs.arm._link import _N_JOINTS, KstLink
from ilqg_rs.arm.protocol import ArmError, ArmProtocolError, ArmStartMismatch, ArmTimeout
from ilqg_rs.envs.iiwa import IiwaPositioning

__all__ = ["KstArm"]

_EEF_FRAMES = ("flange", "tcp")


def _positive(name: str, value: Any, *, allow_zero: bool = False, at_most: float | None = None) -> float:
    """``value`` as a float, or a ``ValueError`` naming ``name``."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0) and (at_most is None or value <= at_most)
    if not ok:
        if at_most is not None:
            expected = f"a number in {'[0' if allow_zero else '(0'}, {at_most:g}]"
        else:
            expected = "a number >= 0" if allow_zero else "a positive number"
        raise ValueError(f"{name}: expected {expected}, got {value!r}")
    return float(value)


class KstArm(KstLink):
    """A KUKA LBR iiwa 14 over the KST TCP protocol, as an ``ilqg_rs`` environment.

    Args:
        host, port: the Sunrise cabinet's address (a non-empty string) and the KST server's
            port (an integer in [1, 65535], default 30001).
        target: (3,) mm, the TCP's target in the base frame.
        x0: (7,) degrees, the start pose of every rollout. The arm must already be there when
            the client connects (checked within ``start_tolerance``). None: the joints measured
            at connection.
        tcp_offset: the TCP in the flange frame, mm (a float along the flange z axis, or (3,)).
        tool_points, target_points: the orientation variant, as in ``IiwaPositioning``: (P, 3)
            points in the flange frame (mm) and their (P, 3) targets in the base frame.
        relative_velocity: KST's relative joint velocity of the point-to-point moves, (0, 1].
        override: the speed override set on the pendant, as a fraction in (0, 1] (0.1 for
            10 %). The move timeouts are computed for it: a lower override on the pendant makes
            the moves slower than predicted, and the client stops with :class:`ArmTimeout`
            while the arm is still moving.
        envelope: the safety envelope every command passes (``ilqg_rs.SafetyEnvelope`` or any
            object with ``apply(u, x)`` and ``contains(u, x)``; 7 joints). None: the joint limits
            less ``joint_margin`` degrees, clipping (``ilqg_rs.SafetyEnvelope(low, high)``).
        connect_timeout: seconds to keep trying to connect (the server may still be starting).
        reply_timeout: seconds to wait for each ordinary reply.
        move_margin, move_slack: the wait for the end of a move is ``time_scale`` times
            ``move_margin`` times its predicted duration (:meth:`predicted_move_time`), plus
            ``move_slack`` seconds (for acceleration, settling and the link).
        arrival_tolerance: degrees (per joint): the joints read after a completed move must lie
            this close to its target, else the run stops (:class:`ArmProtocolError`: a reading
            or a joint that disagrees with the move it just completed). The controller's
            point-to-point moves end within hundredths of a degree of their targets.
        time_scale: the controller's time relative to real time, for the move timeouts: 1 for a
            real arm; a simulated one that runs faster (``FakeKstServer(time_scale=...)``) needs
            its own value.
        start_tolerance: degrees (per joint) for the start checks.
        return_to_start: on the first connection, accept joints away from ``x0`` if the
            envelope allows them as a pose (a run resumed after the link dropped mid-rollout:
            the arm stopped where it was); the first ``reset()`` then brings the arm back to
            ``x0`` in envelope-limited moves. False (default): such joints are refused.
        exact_start: ``reset()`` returns ``x0`` itself once the measured joints are within
            ``start_tolerance`` of it (the measured joints are in :attr:`measured_start`).
            False (default): return the measured joints, as they are (``ilqg_rs.learn``
            accepts measured starts within its own ``start_tolerance`` of ``learner.x0``).
        between_rollouts: ``"stay"`` (default): after the first move ``reset()`` leaves the
            arm where the last rollout ended and the next rollout starts there (no move back:
            6-7 times less motion at the same rollouts; ``learn`` then admits any start);
            ``"return"``: ``reset()`` moves the arm back to ``x0`` before every rollout.
        eef_frame: the frame ``Eef_pos`` reports: ``"flange"`` (default; the client adds the
            tool offsets with the reported orientation) or ``"tcp"``: the client attaches a tool
            frame translated by ``tcp_offset`` on the controller (``TFtrans``, KST 1.7) when it
            connects, and the controller reports the TCP itself.
        decimals: decimals of the radians of ``jp_`` commands (see :mod:`.protocol`).
        joint_margin: degrees inside the joint limits for the default envelope.
        model_path: the MJCF of the bundled forward-kinematics model (default the package's).
        cache_size: how many measured states keep their reported tool points.
        connect: connect now (default); False leaves it to :meth:`connect` (e.g. a dry run).

    Every argument is checked here: a bad one is a ``ValueError`` naming it.

    Distances and tool points: for a state this client measured (``reset``/``step`` results,
    matched exactly against the last ``cache_size`` measurements) they come from the
    end-effector pose the controller reported with those joints; for any other ``x`` from the
    forward kinematics of the bundled model (``IiwaPositioning.tool_points`` with the same
    tool offsets). :meth:`model_tool_points` always uses the model.
    """

    def __init__(
        self,
        host: str,
        port: int = kst.DEFAULT_PORT,
        *,
        target,
        x0=None,
        tcp_offset: float | Sequence[float] = 0.0,
        tool_points=None,
        target_points=None,
        relative_velocity: float = 0.1,
        override: float = 1.0,
        envelope: Any = None,
        connect_timeout: float = 10.0,
        reply_timeout: float = 5.0,
        move_margin: float = 1.5,
        move_slack: float = 5.0,
        arrival_tolerance: float = 0.5,
        time_scale: float = 1.0,
        start_tolerance: float = 0.1,
        exact_start: bool = False,
        between_rollouts: str = "stay",
        return_to_start: bool = False,
        eef_frame: str = "flange",
        decimals: int = kst.DEFAULT_DECIMALS,
        joint_margin: float = 2.0,
        model_path=None,
        cache_size: int = 100_000,
        connect: bool = True,
    ):
        if not (isinstance(host, str) and host.strip()):
            raise ValueError(f"host: expected a host name or IP address (a non-empty string), got {host!r}")
        if not (isinstance(port, (int, np.integer)) and not isinstance(port, bool) and 1 <= port <= 65535):
            raise ValueError(f"port: expected an integer in [1, 65535], got {port!r}")
        kst.encode_relative_velocity(relative_velocity)  # validates it
        self.override = _positive("override", override, at_most=1.0)
        self.connect_timeout = _positive("connect_timeout", connect_timeout)
        self.reply_timeout = _positive("reply_timeout", reply_timeout)
        self.move_margin = _positive("move_margin", move_margin)
        if self.move_margin < 1.0:
            raise ValueError(f"move_margin: expected a number >= 1, got {move_margin!r}")
        self.move_slack = _positive("move_slack", move_slack, allow_zero=True)
        self.arrival_tolerance = _positive("arrival_tolerance", arrival_tolerance)
        self.time_scale = _positive("time_scale", time_scale)
        self.start_tolerance = _positive("start_tolerance", start_tolerance)
        joint_margin = _positive("joint_margin", joint_margin, allow_zero=True)
        if eef_frame not in _EEF_FRAMES:
            raise ValueError(f"eef_frame: expected one of {_EEF_FRAMES}, got {eef_frame!r}")
        if not (isinstance(decimals, (int, np.integer)) and not isinstance(decimals, bool) and 3 <= decimals <= 12):
            raise ValueError(f"decimals: expected an integer in [3, 12], got {decimals!r}")
        if not (isinstance(cache_size, (int, np.integer)) and not isinstance(cache_size, bool) and cache_size >= 1):
            raise ValueError(f"cache_size: expected an integer >= 1, got {cache_size!r}")
        self.host, self.port = host, int(port)
        self.relative_velocity = float(relative_velocity)
        self.exact_start = bool(exact_start)
        if between_rollouts not in ("return", "stay"):
            raise ValueError(f"between_rollouts: expected 'return' or 'stay', got {between_rollouts!r}")
        self.between_rollouts = between_rollouts
        self.return_to_start = bool(return_to_start)
        self.eef_frame = eef_frame
        self.decimals = int(decimals)

        # The kinematic model: forward kinematics only; it checks target, x0 and the tool.
        self.model = IiwaPositioning(
            target,
            x0=x0,
            mode="kinematic",
            tcp_offset=tcp_offset,
            tool_points=tool_points,
            target_points=target_points,
            model_path=model_path,
        )
        if self.model.state_dim != _N_JOINTS:
            raise ValueError(f"model_path: the KST protocol drives 7 joints, the model has {self.model.state_dim}")
        self.state_dim = self.action_dim = _N_JOINTS
        #: Joint targets in, joints out (a commanded start keeps the arm there); a degree is the
        #: unit of the learner's exploration and margins.
        self.action_is_next_state = True
        self.action_unit = 1.0
        #: (7, 2) degrees, the model's joint limits.
        self.joint_limits = self.model.joint_limits.copy()
        self.target = self.model.target.copy()
        #: (P, 3) mm, the targets of the tool points in the base frame.
        self.target_points = self.model.target_points.copy()
        #: (P, 3) mm, the tool points in the flange frame.
        self.tool_offsets = self.model.tool_offsets.copy()
        self.tcp_offset = self.model.tcp_offset.copy()
        self.x0: np.ndarray | None = None if x0 is None else self.model.x0.copy()

        if envelope is None:
            from ilqg_rs._core import SafetyEnvelope

            envelope = SafetyEnvelope(self.joint_limits[:, 0] + joint_margin, self.joint_limits[:, 1] - joint_margin)
        self.envelope = envelope

        self._init_link()
        self._x = None  # last measured joints, degrees
        self._pose: tuple[np.ndarray, np.ndarray] | None = None  # last reported (pos mm, rot)
        self._last_target: np.ndarray | None = None  # last joint target sent, degrees (wire value)
        self._cache: collections.OrderedDict[bytes, np.ndarray] = collections.OrderedDict()
        self._cache_size = int(cache_size)
        #: Measured joints of the last ``reset()`` (degrees).
        self.measured_start: np.ndarray | None = None
        #: The last joint command sent, degrees (after the envelope and wire rounding).
        self.last_command: np.ndarray | None = None
        #: Moves commanded so far (``reset`` moves included).
        self.moves = 0
        #: Seconds of motion measured so far: from each ``doPTPinJS``'s acknowledgement to the
        #: end of its move, in the controller's time (divided by ``time_scale``).
        self.motion_time = 0.0
        if connect:
            self.connect()

    @property
    def envelope(self) -> Any:
        """The safety envelope every command passes (7 joints); it may be replaced."""
        return self._envelope

    @envelope.setter
    def envelope(self, envelope: Any) -> None:
        self._envelope = checked_envelope(envelope)

    # ---------------------------------------------------------------- connection

    @property
    def connected(self) -> bool:
        return self._sock is not None

    @property
    def last_measured(self) -> np.ndarray | None:
        """The joints (7,) degrees the arm reported last, or None before the first reading."""
        return None if self._x is None else self._x.copy()

    def connect(self) -> np.ndarray:
        """Opens the link, sets the relative velocity (and attaches the tool frame with
        ``eef_frame="tcp"``) and checks the reported joints. Nothing moves.

        On the first connection the joints must match ``x0`` (or become ``x0`` when it is
        None); on a later one (the operator restarted the server application after a failure)
        they must match the last commanded or measured pose. Returns the measured joints
        (degrees).

        Raises:
            ArmConnectionError: no server within ``connect_timeout``.
            ArmTimeout: connected, but the server does not answer (its one session is used up).
            ArmStartMismatch: the joints differ (the application is ended, nothing moved).
            ArmProtocolError, ArmNak: as for every exchange.
        """
        if self._sock is not None:
            raise ArmError("connect: already connected")
        self._open()
        reconnecting = self._x is not None
        try:
            self._first_exchange(kst.encode_relative_velocity(self.relative_velocity))
            if self.eef_frame == "tcp":
                self._command_ack(kst.encode_tool_frame(self.tcp_offset))
            joints = self._read_joints()
            if not reconnecting:
                if self.x0 is None:
                    self.x0 = joints.copy()
                if not (self.return_to_start and self.envelope.contains(joints, joints)):
                    self._check_near(joints, self.x0, "the start state x0")
            else:
                expected = [p for p in (self._last_target, self._x) if p is not None]
                if not any(np.max(np.abs(joints - p)) <= self.start_tolerance for p in expected):
                    self._check_near(joints, expected[0], "the last commanded pose")
            self._x = joints
        except BaseException:
            self._close_socket(send_end=self._sock is not None)
            raise
        return joints.copy()

    def _check_near(self, joints: np.ndarray, expected: np.ndarray, what: str) -> None:
        error = np.abs(joints - expected)
        if not np.max(error) <= self.start_tolerance:
            worst = int(np.argmax(error))
            self._close_socket(send_end=True)
            raise ArmStartMismatch(
                f"the arm reports joints {np.round(joints, 4).tolist()} degrees, {error[worst]:.4g} degrees from "
                f"{what} {np.round(expected, 4).tolist()} at joint {worst + 1} (tolerance "
                f"{self.start_tolerance:g}); refusing to move. The server application was ended: bring the arm "
                "there with the pendant (or start from where it is), restart the application and connect again"
            )

    def close(self) -> None:
        """Sends ``end`` (the KST application then stops) and closes the socket. Idempotent."""
        self._close_socket(send_end=True)

    def __enter__(self) -> KstArm:
        if self._sock is None and self._failed is None and self._x is None:
            self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "connected" if self.connected else "closed"
        return (
            f"KstArm({self.host!r}, {self.port}, target={self.target.tolist()}, "
            f"x0={None if self.x0 is None else self.x0.tolist()}, {state})"
        )

    def identity(self) -> dict[str, Any]:
        """What makes a run on this arm the same run, as plain values (for run logs): the
        target and target points, the tool offsets, ``x0``, the frame ``Eef_pos`` reports, the
        wire decimals, the forward-kinematics model's digest and the envelope's parameters.
        The host, the speeds and the timeouts are not part of it."""
        model = self.model.identity()
        return {
            "environment": "KstArm",
            "target": self.target.tolist(),
            "target_points": self.target_points.tolist(),
            "tool_offsets": self.tool_offsets.tolist(),
            "tcp_offset": self.tcp_offset.tolist(),
            "x0": None if self.x0 is None else self.x0.tolist(),
            "eef_frame": self.eef_frame,
            "decimals": self.decimals,
            "model_sha256": model["model_sha256"],
            "joint_names": model["joint_names"],
            "site": model["site"],
            "envelope": describe_envelope(self.envelope),
        }

    # ---------------------------------------------------------------- public commands

    def read_joints(self) -> np.ndarray:
        """The measured joints (7,), degrees (``getJointsPositions``)."""
        return self._read_joints()

    def read_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The reported end-effector frame (``Eef_pos``): position (3,) mm, rotation (3, 3)."""
        return self._read_pose()

    def read_position(self) -> np.ndarray:
        """The reported end-effector position (3,) mm in the base frame."""
        return self._read_pose()[0]

    def set_light(self, on: bool) -> None:
        """The media flange's blue light (``blueOn``/``blueOff``)."""
        self._command_ack(kst.CMD_BLUE_ON if on else kst.CMD_BLUE_OFF)

    def measure(self) -> np.ndarray:
        """Reads the joints and the end-effector pose; returns the joints (7,) degrees and
        remembers the pose for :meth:`distance`/:meth:`tool_points` of exactly these joints."""
        joints = self._read_joints()
        pose = self._read_pose()
        self._x, self._pose = joints, pose
        self._remember(joints, pose)
        return joints.copy()

    def wire_command(self, u, x=None) -> tuple[np.ndarray, list[str]]:
        """What :meth:`step` would send for ``u`` from the joints ``x`` (default: the last
        measured ones): ``(command degrees (7,), [lines])``, after the envelope and wire rounding.
        Sends nothing (for dry runs and checks).

        Raises:
            ilqg_rs.EnvelopeViolation: a refusing envelope refuses ``u``.
        """
        u = self._finite(u, "u")
        x = self._current() if x is None else self._finite(x, "x")
        safe = np.asarray(self.envelope.apply(u, x), dtype=np.float64).reshape(_N_JOINTS)
        radians = wire_radians(self.envelope, safe, x, self.decimals)
        return np.degrees(radians), [kst.encode_joint_target(radians, self.decimals), kst.CMD_PTP_JOINTS]

    def predicted_move_time(self, u, x=None) -> float:
        """Seconds the move from the joints ``x`` (default: the last measured ones) to ``u``
        (degrees, as sent) takes on the arm at ``relative_velocity`` and ``override``, without
        acceleration and settling (:func:`ilqg_rs.arm.protocol.move_duration`)."""
        u = self._finite(u, "u")
        x = self._current() if x is None else self._finite(x, "x")
        return kst.move_duration(x, u, self.relative_velocity, self.override)

    def move_timeout(self, u, x=None) -> float:
        """Seconds the client waits for the end of the move from ``x`` to ``u``:
        ``time_scale * move_margin * predicted_move_time(u, x) + move_slack``."""
        return self.time_scale * self.move_margin * self.predicted_move_time(u, x) + self.move_slack

    def move(self, u) -> np.ndarray:
        """One move to the joints ``u`` (7,) degrees through the envelope; returns the measured
        joints (degrees). Same as :meth:`step`."""
        return self.step(u)

    # ---------------------------------------------------------------- environment protocol

    def reset(self) -> np.ndarray:
        """Moves the arm back to ``x0`` and returns the start state (degrees); with
        ``between_rollouts="stay"``, after the first move, measures the joints where the arm is.

        The way back passes the envelope too: when the direct move is outside it (e.g. farther
        than ``max_step``), the arm goes back in several moves. Returns ``x0``
        (``exact_start``) or the measured joints.

        Raises:
            ArmStartMismatch: the arm did not arrive within ``start_tolerance`` of ``x0``.
            ArmConnectionError: the link is closed (after a failure: restart the server
                application on the pendant, then :meth:`connect`).
        """
        self._require_link()
        x0 = self.x0
        assert x0 is not None  # set on the first connection
        if self.between_rollouts == "stay" and self.moves > 0:
            return self.measure()
        x = self._current()
        for _ in range(64):
            commanded = self._last_target is not None and np.array_equal(self._last_target, self._wire_degrees(x0))
            if commanded and np.max(np.abs(x - x0)) <= self.start_tolerance:
                break  # already commanded to x0 and there
            waypoint = toward(self.envelope, x, x0)
            x = self._execute(waypoint, x)
            if waypoint is x0:
                break
        else:
            raise self._fail(ArmError(f"reset: x0 not reached in 64 envelope-limited moves; {kst.RESTART_ADVICE}"))
        self.measured_start = x.copy()
        self._check_near_start(x)
        if self.exact_start:
            self._remember(x0, self._pose)
            return x0.copy()
        return x.copy()

    def step(self, u) -> np.ndarray:
        """Commands the joints ``u`` (7,) degrees: the envelope first (clip, or refuse before
        sending), then ``jp_``/``doPTPinJS``, waits for the end of the move and returns the
        measured joints (degrees)."""
        u = self._finite(u, "u")
        self._require_link()
        x = self._current()
        safe = np.asarray(self.envelope.apply(u, x), dtype=np.float64).reshape(_N_JOINTS)
        return self._execute(safe, x)

    def distance(self, x) -> float:
        """Mean distance (mm) of the tool points to their targets in the state ``x`` (degrees)."""
        return float(np.linalg.norm(self.tool_points(x) - self.target_points, axis=-1).mean())

    def tool_points(self, x) -> np.ndarray:
        """Tool points (P, 3) mm in the base frame for ``x`` (degrees): from the reported pose
        when ``x`` is a state this client measured, else from the bundled model."""
        x = self._finite(x, "x")
        points = self._cache.get(x.tobytes())
        return points.copy() if points is not None else self.model.tool_points(x)

    def model_tool_points(self, x) -> np.ndarray:
        """Tool points (P, 3) mm of ``x`` (degrees) from the bundled model's forward kinematics."""
        return self.model.tool_points(self._finite(x, "x"))

    def forward_kinematics(self, x) -> np.ndarray:
        """TCP position (3,) mm of ``x`` (degrees), bundled model."""
        return self.model.forward_kinematics(self._finite(x, "x"))

    # ---------------------------------------------------------------- internals

    @staticmethod
    def _finite(value, name: str) -> np.ndarray:
        arr = np.array(value, dtype=np.float64).reshape(-1) if np.ndim(value) <= 1 else None
        if arr is None or arr.shape != (_N_JOINTS,):
            raise ValueError(f"{name}: expected shape ({_N_JOINTS},), got {np.shape(value)}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: contains NaN or Inf")
        return arr

    def _current(self) -> np.ndarray:
        if self._x is None:
            self._require_link()
            self.measure()
        assert self._x is not None  # measure() records the joints
        return self._x

    def _check_near_start(self, x: np.ndarray) -> None:
        error = np.abs(x - self.x0)
        if not np.max(error) <= self.start_tolerance:
            raise self._fail(
                ArmStartMismatch(
                    f"reset: the arm stopped at {np.round(x, 4).tolist()} degrees, {np.max(error):.4g} degrees "
                    f"from x0 (tolerance {self.start_tolerance:g}); {kst.RESTART_ADVICE}"
                )
            )

    def _wire_degrees(self, u: np.ndarray) -> np.ndarray:
        return np.degrees(kst.quantize(np.radians(u), self.decimals))

    def _execute(self, safe: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Sends one move to the envelope-approved ``safe`` (degrees), each of its commands
        once, and measures the result. A fault from the target's ``jp_`` to the readings after
        the move is reported with where the arm is then (:meth:`_locate`)."""
        radians = wire_radians(self.envelope, safe, x, self.decimals)
        target = np.degrees(radians)
        predicted = kst.move_duration(x, target, self.relative_velocity, self.override)
        timeout = self.time_scale * self.move_margin * predicted + self.move_slack
        self._in_motion, self._moving_from, self._moving_to = True, x.copy(), target
        self._motion_budget = timeout
        try:
            self._command_ack(kst.encode_joint_target(radians, self.decimals))
            self.last_command = self._last_target = target
            self._check_ack(kst.CMD_PTP_JOINTS, self._exchange(kst.CMD_PTP_JOINTS, self.reply_timeout))
            started = time.monotonic()
            context = "waiting for the end of the move (doPTPinJS)"
            try:
                end = self._read(timeout, context, keep_on_timeout=True)
            except ArmTimeout:
                raise self._fail(
                    ArmTimeout(
                        f"{context}: not within {timeout:.3g} s (the move was predicted to take {predicted:.3g} s at "
                        f"relative velocity {self.relative_velocity:g} and override {100 * self.override:g} %). The "
                        "arm may still be moving: KST has no word to stop it, so watch it and stop it on the pendant "
                        f"if needed. If the pendant's override is lower than {100 * self.override:g} %, give the "
                        f"lower one (override=...); {kst.RESTART_ADVICE}"
                    )
                ) from None
            self._check_ack(kst.CMD_PTP_JOINTS + " (end of the move)", end)
            self.motion_time += (time.monotonic() - started) / self.time_scale
            self.moves += 1
            joints = self.measure()
            self._check_arrival(joints, target)
            return joints
        finally:
            self._in_motion = False

    def _check_arrival(self, joints: np.ndarray, target: np.ndarray) -> None:
        """The joints read after a completed move lie within ``arrival_tolerance`` of its target."""
        error = np.abs(joints - target)
        if np.max(error) <= self.arrival_tolerance:
            return
        j = int(np.argmax(error))
        raise self._fail(
            ArmProtocolError(
                f"after the move to {np.round(target, 3).tolist()} degrees, which the controller reported "
                f"complete, it reports joint A{j + 1} at {joints[j]:.4g} degrees, {error[j]:.3g} degrees from the "
                f"target {target[j]:.4g} (arrival_tolerance {self.arrival_tolerance:g}): the reading, or the arm, "
                "is not what the move says. The run stopped and nothing more is sent. Check on the pendant where "
                "the arm is and why (a wrong joint reading, a collision, a joint pushed by hand, another "
                "application moving the arm), and that the server application is the one this client expects, "
                f"before running again; {kst.RESTART_ADVICE}"
            )
        )

    def _remember(self, joints: np.ndarray, pose: tuple[np.ndarray, np.ndarray] | None) -> None:
        if pose is None:
            return
        pos, rot = pose
        offsets = self.tool_offsets if self.eef_frame == "flange" else self.tool_offsets - self.tcp_offset
        points = pos[None, :] + offsets @ rot.T
        key = np.asarray(joints, dtype=np.float64).tobytes()
        self._cache[key] = points
        self._cache.move_to_end(key)
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
