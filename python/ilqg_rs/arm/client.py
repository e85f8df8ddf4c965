"""``KstArm``: our own client for a KUKA LBR iiwa behind the KUKA Sunrise Toolbox server.

The command words and replies are listed (with where they were checked) in
:mod:`ilqg_rs.arm.protocol`. The client is an ``ilqg_rs`` environment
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
3. only then ``jp_...`` and ``doPTPinJS`` go out; the client waits for the end of the move
   (``move_timeout``) and reads back the joints and the end-effector pose.

Before the first move the reported joints must match ``x0`` within ``start_tolerance``
degrees, else :class:`ArmStartMismatch` is raised and nothing moves. Every link failure
(refused or dropped connection, a reply that does not come, a reply that does not parse)
closes the socket and raises a typed :class:`ArmError`; no call blocks longer than its timeout.
"""

from __future__ import annotations

import collections
import contextlib
import math
import socket
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ilqg_rs.arm import protocol as kst
from ilqg_rs.arm.protocol import (
    ArmConnectionError,
    ArmError,
    ArmProtocolError,
    ArmStartMismatch,
    ArmTimeout,
    LineReader,
)
from ilqg_rs.envs.iiwa import IiwaPositioning

__all__ = ["KstArm"]

_N_JOINTS = 7
_EEF_FRAMES = ("flange", "tcp")


def _refusal(message: str) -> Exception:
    """The envelope's own refusal type when the core has it, else ``ValueError``."""
    import ilqg_rs

    kind = getattr(ilqg_rs, "EnvelopeViolation", ValueError)
    return kind(message)


class KstArm:
    """A KUKA LBR iiwa 14 over the KST TCP protocol, as an ``ilqg_rs`` environment.

    Args:
        host, port: the Sunrise cabinet's address and the KST server's port (30001).
        target: (3,) mm, the TCP's target in the base frame.
        x0: (7,) degrees, the start pose of every rollout. The arm must already be there when
            the client connects (checked within ``start_tolerance``). None: the joints measured
            at connection.
        tcp_offset: the TCP in the flange frame, mm (a float along the flange z axis, or (3,)).
        tool_points, target_points: the orientation variant, as in ``IiwaPositioning``: (P, 3)
            points in the flange frame (mm) and their (P, 3) targets in the base frame.
        relative_velocity: KST's relative joint velocity of the point-to-point moves, (0, 1].
        envelope: the safety envelope every command passes (``ilqg_rs.SafetyEnvelope`` or any
            object with ``apply(u, x)`` and ``contains(u, x)``). None: the joint limits less
            ``joint_margin`` degrees, clipping (``ilqg_rs.SafetyEnvelope(low, high)``).
        connect_timeout: seconds to keep trying to connect (the server may still be starting).
        reply_timeout: seconds to wait for each ordinary reply.
        move_timeout: seconds to wait for the end of a move.
        reconnect: how many times ``reset()`` may reconnect after a dropped link or a timeout
            (the KST application must be listening again). After reconnecting, the reported
            joints must match the last commanded (or measured) pose within
            ``start_tolerance``; then the rollout starts over from ``x0``.
        start_tolerance: degrees (per joint) for the start checks.
        return_to_start: on the first connection, accept joints away from ``x0`` if the
            envelope allows them as a pose (a run resumed after the link dropped mid-rollout:
            the arm stopped where it was); the first ``reset()`` then brings the arm back to
            ``x0`` in envelope-limited moves. False (default): such joints are refused.
        exact_start: ``reset()`` returns ``x0`` itself once the measured joints are within
            ``start_tolerance`` of it (``ilqg_rs.learn`` requires the start state to equal
            ``learner.x0``); the measured joints are in :attr:`measured_start`. False: return
            the measured joints.
        eef_frame: what ``Eef_pos`` reports: ``"flange"`` (KST up to 1.6, or no tool attached:
            the client adds the tool offsets with the reported orientation) or ``"tcp"`` (a tool
            frame translated by ``tcp_offset`` attached on the controller, KST 1.7).
        decimals: decimals of the radians of ``jp_`` commands (see :mod:`.protocol`).
        joint_margin: degrees inside the joint limits for the default envelope.
        model_path: the MJCF of the bundled forward-kinematics model (default the package's).
        connect: connect now (default); False leaves it to :meth:`connect` (e.g. a dry run).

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
        envelope: Any = None,
        connect_timeout: float = 10.0,
        reply_timeout: float = 5.0,
        move_timeout: float = 120.0,
        reconnect: int = 0,
        start_tolerance: float = 0.1,
        exact_start: bool = True,
        return_to_start: bool = False,
        eef_frame: str = "flange",
        decimals: int = kst.DEFAULT_DECIMALS,
        joint_margin: float = 2.0,
        model_path=None,
        cache_size: int = 100_000,
        connect: bool = True,
    ):
        for name, value in (
            ("connect_timeout", connect_timeout),
            ("reply_timeout", reply_timeout),
            ("move_timeout", move_timeout),
            ("start_tolerance", start_tolerance),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        if not isinstance(reconnect, int) or reconnect < 0:
            raise ValueError(f"reconnect: expected an integer >= 0, got {reconnect!r}")
        if eef_frame not in _EEF_FRAMES:
            raise ValueError(f"eef_frame: expected one of {_EEF_FRAMES}, got {eef_frame!r}")
        if not isinstance(decimals, int) or not 3 <= decimals <= 12:
            raise ValueError(f"decimals: expected an integer in [3, 12], got {decimals!r}")
        kst.encode_relative_velocity(relative_velocity)  # validates it
        self.host, self.port = host, int(port)
        self.relative_velocity = float(relative_velocity)
        self.connect_timeout = float(connect_timeout)
        self.reply_timeout = float(reply_timeout)
        self.move_timeout = float(move_timeout)
        self.reconnect = reconnect
        self.start_tolerance = float(start_tolerance)
        self.exact_start = bool(exact_start)
        self.return_to_start = bool(return_to_start)
        self.eef_frame = eef_frame
        self.decimals = decimals

        given_x0 = None if x0 is None else np.array(x0, dtype=np.float64)
        # The kinematic model: forward kinematics only (its own x0 is irrelevant here).
        self.model = IiwaPositioning(
            target,
            x0=given_x0,
            mode="kinematic",
            tcp_offset=tcp_offset,
            tool_points=tool_points,
            target_points=target_points,
            model_path=model_path,
        )
        if self.model.state_dim != _N_JOINTS:
            raise ValueError(f"model_path: the KST protocol drives 7 joints, the model has {self.model.state_dim}")
        self.state_dim = self.action_dim = _N_JOINTS
        #: (7, 2) degrees, the model's joint limits.
        self.joint_limits = self.model.joint_limits.copy()
        self.target = self.model.target.copy()
        #: (P, 3) mm, the targets of the tool points in the base frame.
        self.target_points = self.model.target_points.copy()
        #: (P, 3) mm, the tool points in the flange frame.
        self.tool_offsets = self.model.tool_offsets.copy()
        self.tcp_offset = self.model.tcp_offset.copy()
        self.x0: np.ndarray | None = None if given_x0 is None else self.model.x0.copy()

        if envelope is None:
            import ilqg_rs

            if not hasattr(ilqg_rs, "SafetyEnvelope"):
                raise RuntimeError("envelope: ilqg_rs.SafetyEnvelope is not available in this build; pass one")
            envelope = ilqg_rs.SafetyEnvelope(
                self.joint_limits[:, 0] + joint_margin, self.joint_limits[:, 1] - joint_margin
            )
        if not (callable(getattr(envelope, "apply", None)) and callable(getattr(envelope, "contains", None))):
            raise ValueError("envelope: expected an object with apply(u, x) and contains(u, x)")
        self.envelope = envelope

        self._sock: socket.socket | None = None
        self._reader: LineReader | None = None
        self._failed: BaseException | None = None  # the error that closed the link
        self._reconnects_left = reconnect
        self._x: np.ndarray | None = None  # last measured joints, degrees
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
        #: Successful reconnections.
        self.reconnections = 0
        if connect:
            self.connect()

    # ---------------------------------------------------------------- connection

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def connect(self) -> np.ndarray:
        """Opens the link, sets the relative velocity and checks the reported joints.

        On the first connection the joints must match ``x0`` (or become ``x0`` when it is
        None); on a reconnection they must match the last commanded or measured pose.
        Returns the measured joints (degrees).

        Raises:
            ArmConnectionError: no server within ``connect_timeout``.
            ArmStartMismatch: the joints differ (the socket is closed, nothing moved).
            ArmTimeout, ArmProtocolError: as for every exchange.
        """
        if self._sock is not None:
            raise ArmError("connect: already connected")
        deadline = time.monotonic() + self.connect_timeout
        last_error: OSError | None = None
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ArmConnectionError(
                    f"cannot connect to {self.host}:{self.port} within {self.connect_timeout:g} s: {last_error}"
                )
            try:
                sock = socket.create_connection((self.host, self.port), timeout=remaining)
                break
            except OSError as exc:  # refused (not listening yet), unreachable, timed out
                last_error = exc
                time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock, self._reader, self._failed = sock, LineReader(sock), None
        reconnecting = self._x is not None
        try:
            self._command_ack(kst.encode_relative_velocity(self.relative_velocity))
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
            self._close_socket(send_end=False)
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
                f"{self.start_tolerance:g}); refusing to move"
            )

    def close(self) -> None:
        """Sends ``end`` (the KST application then stops) and closes the socket. Idempotent."""
        self._close_socket(send_end=True)

    def _close_socket(self, send_end: bool) -> None:
        sock, self._sock, self._reader = self._sock, None, None
        if sock is None:
            return
        try:
            if send_end:
                sock.settimeout(min(1.0, self.reply_timeout))
                sock.sendall(b"end\n")
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()

    def __enter__(self) -> KstArm:
        if self._sock is None and self._failed is None and self._x is None:
            self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        sock = getattr(self, "_sock", None)
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()

    def __repr__(self) -> str:
        state = "connected" if self.connected else "closed"
        return (
            f"KstArm({self.host!r}, {self.port}, target={self.target.tolist()}, "
            f"x0={None if self.x0 is None else self.x0.tolist()}, {state})"
        )

    # ---------------------------------------------------------------- exchanges

    def _fail(self, error: ArmError) -> ArmError:
        """Closes the link after ``error`` (no ``end``: the link is not trusted) and returns it."""
        self._failed = error
        self._close_socket(send_end=False)
        return error

    def _require_link(self) -> tuple[socket.socket, LineReader]:
        if self._sock is None or self._reader is None:
            cause = f" (closed after: {self._failed})" if self._failed is not None else ""
            raise ArmConnectionError(f"not connected to {self.host}:{self.port}{cause}")
        return self._sock, self._reader

    def _send(self, line: str) -> None:
        sock, _ = self._require_link()
        try:
            sock.settimeout(self.reply_timeout)
            sock.sendall(line.encode("ascii") + b"\n")
        except TimeoutError:
            raise self._fail(ArmTimeout(f"sending {line!r} timed out")) from None
        except OSError as exc:
            raise self._fail(ArmConnectionError(f"connection lost sending {line!r}: {exc}")) from exc

    def _read(self, timeout: float, context: str) -> str:
        _, reader = self._require_link()
        try:
            return reader.read_line(timeout)
        except ArmError as exc:
            raise self._fail(type(exc)(f"{context}: {exc}")) from exc

    def _command_ack(self, line: str, timeout: float | None = None) -> None:
        self._send(line)
        self._expect_ack(line, self.reply_timeout if timeout is None else timeout)

    def _expect_ack(self, line: str, timeout: float) -> None:
        reply = self._read(timeout, f"waiting for the reply to {line!r}")
        if not reply.startswith(kst.ACK):
            raise self._fail(ArmProtocolError(f"{line!r}: expected {kst.ACK!r}, got {reply!r}"))

    def _query(self, line: str, count: int) -> np.ndarray:
        self._send(line)
        reply = self._read(self.reply_timeout, f"waiting for the reply to {line!r}")
        try:
            return kst.parse_fields(reply, count, line)
        except ArmProtocolError as exc:
            raise self._fail(exc) from None

    def _read_joints(self) -> np.ndarray:
        return np.degrees(self._query(kst.CMD_GET_JOINTS, _N_JOINTS))

    def _read_pose(self) -> tuple[np.ndarray, np.ndarray]:
        values = self._query(kst.CMD_GET_EEF, 6)
        return values[:3].copy(), kst.abc_to_matrix(*values[3:])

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
        radians = self._wire_radians(safe, x)
        return np.degrees(radians), [kst.encode_joint_target(radians, self.decimals), kst.CMD_PTP_JOINTS]

    def move(self, u) -> np.ndarray:
        """One move to the joints ``u`` (7,) degrees through the envelope; returns the measured
        joints (degrees). Same as :meth:`step`."""
        return self.step(u)

    # ---------------------------------------------------------------- environment protocol

    def reset(self) -> np.ndarray:
        """Moves the arm back to ``x0`` and returns the start state (degrees).

        The way back passes the envelope too: when the direct move is outside it (e.g. farther
        than ``max_step``), the arm goes back in several moves. After a dropped link (and with
        ``reconnect`` left) the client reconnects first. Returns ``x0`` (``exact_start``) or
        the measured joints.

        Raises:
            ArmStartMismatch: the arm did not arrive within ``start_tolerance`` of ``x0``.
        """
        if (
            self._sock is None
            and isinstance(self._failed, (ArmConnectionError, ArmTimeout))
            and self._reconnects_left > 0
        ):
            self._reconnects_left -= 1
            self.connect()
            self.reconnections += 1
        self._require_link()
        x0 = self.x0
        assert x0 is not None  # set on the first connection
        x = self._current()
        for _ in range(64):
            commanded = self._last_target is not None and np.array_equal(self._last_target, self._wire_degrees(x0))
            if commanded and np.max(np.abs(x - x0)) <= self.start_tolerance:
                break  # already commanded to x0 and there
            waypoint = self._toward(x, x0)
            x = self._execute(waypoint, x)
            if waypoint is x0:
                break
        else:
            raise self._fail(ArmError("reset: x0 not reached in 64 envelope-limited moves"))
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
                    f"from x0 (tolerance {self.start_tolerance:g})"
                )
            )

    def _wire_degrees(self, u: np.ndarray) -> np.ndarray:
        return np.degrees(kst.quantize(np.radians(u), self.decimals))

    def _wire_radians(self, safe: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Radians with ``decimals`` decimals for the envelope-approved ``safe`` (degrees), each
        joint rounded to the nearest wire value that keeps the command inside the envelope."""
        step = 10.0**-self.decimals
        rad = np.radians(safe)
        wire = kst.quantize(rad, self.decimals)
        if self.envelope.contains(np.degrees(wire), x):
            return wire
        for j in range(_N_JOINTS):
            trial = safe.copy()  # the other joints at their approved values, degrees
            choices = [wire[j]] + [float(f"{v:.{self.decimals}f}") for v in (wire[j] - step, wire[j] + step)]
            choices.sort(key=lambda v: abs(v - rad[j]))
            for value in choices:
                trial[j] = np.degrees(value)
                if self.envelope.contains(trial, x):
                    wire[j] = value
                    break
            else:
                raise _refusal(
                    f"joint {j + 1}: no {self.decimals}-decimal radian value near {safe[j]:.6f} "
                    "degrees lies inside the envelope"
                )
        if not self.envelope.contains(np.degrees(wire), x):
            raise _refusal(f"the rounded command {np.degrees(wire).tolist()} degrees is outside the envelope")
        return wire

    def _toward(self, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``goal`` if the envelope allows it from ``x``, else the farthest allowed point of
        ``x + f (goal - x)`` for f = 1/2, 1/4, ..."""
        if self.envelope.contains(goal, x):
            return goal
        fraction = 0.5
        while fraction > 1e-4:
            point = x + fraction * (goal - x)
            if self.envelope.contains(point, x):
                return point
            fraction /= 2
        raise _refusal(f"reset: the envelope allows no move from {x.tolist()} toward x0 {goal.tolist()} degrees")

    def _execute(self, safe: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Sends one move to the envelope-approved ``safe`` (degrees) and measures the result."""
        radians = self._wire_radians(safe, x)
        line = kst.encode_joint_target(radians, self.decimals)
        self._command_ack(line)
        self.last_command = self._last_target = np.degrees(radians)
        self._send(kst.CMD_PTP_JOINTS)
        self._expect_ack(kst.CMD_PTP_JOINTS, self.reply_timeout)  # the acknowledgement
        self._expect_ack(kst.CMD_PTP_JOINTS + " (end of the move)", self.move_timeout)
        self.moves += 1
        return self.measure()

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
