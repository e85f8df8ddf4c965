"""The KUKA Sunrise Toolbox (KST) TCP protocol: framing, command encoding, reply decoding, and
the rules of the server application that the client must obey.

KST runs a server application (``MatlabToolboxServer``) on the Sunrise cabinet. It listens on
TCP port 30001, reads one command per line (``java.util.Scanner.nextLine``) and answers with
lines ending in ``"\\n"`` (character 10). Commands are ASCII words and numbers joined by ``_``;
numeric replies are ``_``-terminated fields written by Java's ``Double.toString`` (so
``1.0E-5`` and ``1.0E7`` style numbers occur: :func:`java_double`).

The words this package uses, and the replies to them:

======================================  ==========================================================
command (each ends in ``\\n``)          reply lines
======================================  ==========================================================
``jRelVel_<v>_``                        ``done``; ``v`` is the relative joint velocity of the
                                        following point-to-point moves (the server checks
                                        nothing: a bad value fails the next move with ``nak``)
``TFtrans_<x>_<y>_<z>_<a>_<b>_<c>``     ``done``: attaches a tool whose frame is the flange
                                        frame moved by ``x, y, z`` mm and turned by the KUKA
                                        angles ``a, b, c`` (radians) and makes it the frame
                                        ``Eef_pos`` reports. Not six numbers: ``nak``, and the
                                        application ends
``jp_<q1>_..._<q7>_``                   ``done`` (stores the joint target, radians)
``doPTPinJS``                           ``done`` at once (acknowledgement), then ``done`` again
                                        when the point-to-point move in joint space to the stored
                                        target has finished, or ``nak`` if the move failed
``getJointsPositions``                  ``<q1>_..._<q7>_`` measured joints, radians
``Eef_pos``                             ``<x>_<y>_<z>_<A>_<B>_<C>_``: mm and radians, the attached
                                        tool's frame (the flange until ``TFtrans``)
``blueOn`` / ``blueOff``                ``done`` (media-flange light)
``end``                                 none: the server closes the socket and the application ends
======================================  ==========================================================

``A, B, C`` are KUKA's angles: the frame's rotation is ``Rz(A) Ry(B) Rx(C)``.

The server's rules (the fake server, :class:`ilqg_rs.arm.FakeKstServer`, keeps every one):

* **One session per application start.** The application accepts one connection, within 60 s
  of its start (else it ends), and never a second. After ``end`` the port refuses connections.
  After a client that drops without ``end`` the port still accepts TCP connections (the
  listening socket stays open) but nothing ever answers them. Either way the operator has to
  restart the application on the pendant: a client cannot reconnect on its own.
* **nak.** Any exception in the application's main loop (a move to a target beyond the
  controller's own joint limits, a relative velocity outside (0, 1], a reply it cannot
  compute) is answered with ``nak``, and the application attaches its default tool (the
  flange) again, so a tool attached with ``TFtrans`` is lost.
* **The stored joint target starts at zero.** ``doPTPinJS`` without a ``jp_`` since the
  application started moves the arm to all-zero joints.
* **Moves take time**: all joints arrive together, the slowest at ``jRelVel`` times its
  data-sheet speed (:data:`IIWA14_JOINT_SPEED`, degrees per second) times the pendant's
  speed override, plus settling (:func:`move_duration`). KST has no word to stop a move.
* **Two threads share one command slot.** A reading thread stores every line in a shared
  variable and answers ``jp_``, ``getJointsPositions``, ``blueOn``/``blueOff`` and ``end``
  itself; the main thread polls the variable for :data:`MAIN_THREAD_WORDS`, answers, and only
  then clears it. A command that arrives between a main-thread reply and that clearing is
  lost (never answered); an empty line only clears the slot (it is otherwise ignored).

Where these were checked (GitHub ``Modi1987/KST-Kuka-Sunrise-Toolbox``, read for the protocol
only; no code copied):

* MATLAB client, ``Matlab_client/``: ``net_establishConnection.m`` (port 30001, plain TCP
  client), ``movePTPJointSpace.m`` (``jRelVel_<v>_`` + reply, ``sendJointsPositions``,
  ``doPTPinJS`` + reply, then reads lines until one starts with ``done``),
  ``sendJointsPositions.m`` (``jp_`` then seven ``%0.5f`` radians each followed by ``_``, one
  reply), ``getJointsPos.m`` (``getJointsPositions``; the reply's fields are split on ``_``),
  ``getEEFPos.m`` (``Eef_pos``: x, y, z mm and three angles in radians),
  ``attachToolToFlange.m`` (``TFtrans`` followed by ``_`` and each of the six numbers
  x, y, z mm and a, b, c radians, one reply), ``setBlueOn.m`` (``blueOn`` + one reply),
  ``net_turnOffServer.m`` (``end``, no reply read), ``checkAcknowledgment.m`` (the
  acknowledgement is ``done``).
* Java server, ``KUKA_Sunrise_server_source_code/KST_1.7_iiwa_universal_noFlange_LTS/``:
  ``BackgroundTask.java`` (the reading thread: ``ServerSocket`` with a 60 s accept timeout,
  one ``accept``; ``Scanner.nextLine`` into the shared ``daCommand``; ``end`` breaks the loop
  and closes both sockets; ``jp_`` parsed by ``StringTokenizer`` and answered ``done``;
  ``getJointsPositions`` and ``blueOn`` answered there; a client gone without ``end`` leaves
  the loop spinning with the listening socket open), ``MatlabToolboxServer.java`` (the main
  loop: attaches the default tool, then polls ``daCommand``; ``TFtrans`` attaches the tool
  (``XyzAbcTransformation.ofRad``) and answers ``done``, or ``nak`` and ends when it does not
  get six numbers; ``doPTPinJS`` sends ``done`` then runs the motion; ``jRelVel`` answers
  ``done``; ``Eef_pos`` matched with ``equals``; every reply is sent before ``daCommand`` is
  cleared; any exception is caught, answered ``nak``, and the loop attaches the default tool
  again; ``jpos`` starts as zeros), ``PTPmotionClass.java`` (``PTPmotionJointSpace`` moves
  the attached tool's frame with ``ptp(jpos).setJointVelocityRel(jRelVel)`` and sends ``done``
  after the move returns), ``StateVariablesOfRobot.java`` (reply formats: ``Double.toString``
  values each followed by ``_``, then ``\\n``; ``Eef_pos`` is the attached tool's default
  motion frame), ``StringManipulationFunctions.java`` (``jRelVel``: the second ``_`` token is
  parsed as a double).

Joint targets need more than 4 decimals: the public client writes ``%0.5f`` and the server
parses with ``Double.parseDouble`` (any precision), while 4 decimals in radians is up to
5e-5 rad (0.003°) per joint of rounding, about 0.05 mm per joint at 1 m reach: too coarse for
0.1 mm. :func:`encode_joint_target` therefore takes ``decimals`` (default 5, as the public
client).

Our framing differs from the public clients on purpose: a :class:`LineReader` accumulates
partial packets and splits on ``\\n`` (several replies in one packet, one reply over several
packets), every read has a deadline, and a closed or silent peer is a typed error.
"""

from __future__ import annotations

import decimal
import math
import socket
import time
from collections.abc import Iterable
from typing import Any

import mujoco
import numpy as np

__all__ = [
    "ACK",
    "DEFAULT_DECIMALS",
    "DEFAULT_PORT",
    "IIWA14_JOINT_SPEED",
    "MAIN_THREAD_WORDS",
    "NAK",
    "RESTART_ADVICE",
    "ArmConnectionError",
    "ArmError",
    "ArmNak",
    "ArmProtocolError",
    "ArmStartMismatch",
    "ArmTimeout",
    "LineReader",
    "abc_to_matrix",
    "encode_joint_target",
    "encode_relative_velocity",
    "encode_tool_frame",
    "format_fields",
    "java_double",
    "matrix_to_abc",
    "move_duration",
    "parse_fields",
    "quantize",
]

#: The KST server's TCP port.
DEFAULT_PORT = 30001
#: The acknowledgement line.
ACK = "done"
#: The server's answer when a command raised an exception on the controller.
NAK = "nak"
#: Decimals of the radians in ``jp_`` commands (the public client's ``%0.5f``).
DEFAULT_DECIMALS = 5
#: Seconds the server application waits for its one client after it starts.
ACCEPT_WINDOW = 60.0

#: The data-sheet maximum joint speeds of the LBR iiwa 14 R820, degrees per second (A1..A7).
IIWA14_JOINT_SPEED = np.array([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])
IIWA14_JOINT_SPEED.setflags(write=False)

CMD_REL_VEL = "jRelVel"
CMD_TOOL_FRAME = "TFtrans"
CMD_JOINT_TARGET = "jp"
CMD_PTP_JOINTS = "doPTPinJS"
CMD_GET_JOINTS = "getJointsPositions"
CMD_GET_EEF = "Eef_pos"
CMD_BLUE_ON = "blueOn"
CMD_BLUE_OFF = "blueOff"
CMD_END = "end"

#: The words the server's main thread answers (the others are answered by its reading thread):
#: a reply to one of them comes before the shared command slot is cleared.
MAIN_THREAD_WORDS = (CMD_REL_VEL, CMD_TOOL_FRAME, CMD_PTP_JOINTS, CMD_GET_EEF)

#: Longest reply line accepted (bytes); a longer one is a protocol error, not a memory leak.
MAX_LINE = 65536

#: What the operator does after the link failed: the server serves one connection per start.
RESTART_ADVICE = (
    "restart the server application (MatlabToolboxServer) on the pendant, since it serves one "
    "connection per start, then rerun the same command (or learn() with the same log) to resume "
    "from the run log"
)


class ArmError(RuntimeError):
    """Any failure of the arm link; the client has closed its socket when it raises one."""


class ArmConnectionError(ArmError, ConnectionError):
    """The connection could not be made, was closed by the peer, or is already closed."""


class ArmTimeout(ArmError, TimeoutError):
    """A reply (or the end of a move) did not arrive in time."""


class ArmProtocolError(ArmError):
    """A reply that does not parse or is not the one the protocol calls for."""


class ArmNak(ArmError):
    """The controller answered ``nak``: a command raised an exception there (for a move: a
    target beyond the controller's own limits, or a bad relative velocity). The server has
    attached its default tool again."""


class ArmStartMismatch(ArmError):
    """The arm's reported joints differ from the expected start state: nothing was moved."""


# ------------------------------------------------------------------ encoding


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def quantize(radians: np.ndarray, decimals: int = DEFAULT_DECIMALS) -> np.ndarray:
    """The values as the wire carries them: ``float(f"{v:.{decimals}f}")`` for each."""
    return np.array([float(f"{v:.{decimals}f}") for v in np.asarray(radians, dtype=np.float64)])


def encode_joint_target(radians: Iterable[float], decimals: int = DEFAULT_DECIMALS) -> str:
    """``jp_<q1>_..._<qn>_`` (no newline) with the radians written with ``decimals`` decimals."""
    values = np.asarray(radians, dtype=np.float64)
    if values.ndim != 1 or not np.all(np.isfinite(values)):
        raise ValueError(f"radians: expected a finite 1-d array, got {values!r}")
    return CMD_JOINT_TARGET + "_" + "".join(f"{v:.{decimals}f}_" for v in values)


def encode_relative_velocity(value: float) -> str:
    """``jRelVel_<v>_`` (no newline); ``v`` must be in (0, 1]."""
    if not (_is_number(value) and math.isfinite(value) and 0.0 < value <= 1.0):
        raise ValueError(f"relative_velocity: expected a number in (0, 1], got {value!r}")
    return f"{CMD_REL_VEL}_{float(value)!r}_"


def encode_tool_frame(offset_mm: Iterable[float], abc: Iterable[float] = (0.0, 0.0, 0.0)) -> str:
    """``TFtrans_<x>_<y>_<z>_<a>_<b>_<c>`` (no newline): the tool frame in the flange frame,
    translated by ``offset_mm`` (3,) mm and turned by KUKA's ``abc`` (3,) radians."""
    values = np.concatenate([np.asarray(offset_mm, dtype=np.float64), np.asarray(abc, dtype=np.float64)])
    if values.shape != (6,) or not np.all(np.isfinite(values)):
        raise ValueError(f"offset_mm, abc: expected 3 + 3 finite numbers, got {values!r}")
    return CMD_TOOL_FRAME + "".join(f"_{v:.6f}" for v in values)


def java_double(value: float) -> str:
    """``value`` as Java's ``Double.toString`` writes it: the shortest digits that round-trip,
    plain between 1e-3 and 1e7 (``0.001``, ``123.5``, ``1.0``), else ``d.dddE<n>`` (``1.0E-5``,
    ``-2.5E7``); ``0.0``, ``-0.0``, ``NaN``, ``Infinity``."""
    value = float(value)
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "Infinity" if value > 0 else "-Infinity"
    if value == 0.0:
        return "-0.0" if math.copysign(1.0, value) < 0 else "0.0"
    sign, digits, exponent = decimal.Decimal(repr(value)).as_tuple()
    assert isinstance(exponent, int)  # finite
    text = "".join(map(str, digits)).rstrip("0") or "0"
    power = len(digits) + exponent - 1  # value = d.ddd x 10**power
    minus = "-" if sign else ""
    if 1e-3 <= abs(value) < 1e7:
        if power >= 0:
            whole, frac = text[: power + 1].ljust(power + 1, "0"), text[power + 1 :]
        else:
            whole, frac = "0", "0" * (-power - 1) + text
        return f"{minus}{whole}.{frac or '0'}"
    return f"{minus}{text[0]}.{text[1:] or '0'}E{power}"


def format_fields(values: Iterable[float]) -> str:
    """A numeric reply as the server writes it: each value (:func:`java_double`, round-trip
    exact) followed by ``_``."""
    return "".join(java_double(v) + "_" for v in values)


def parse_fields(line: str, count: int, what: str = "reply", bound: float | None = None) -> np.ndarray:
    """The ``_``-separated numbers of a reply line; exactly ``count`` of them.

    Accepts a trailing ``_`` (KST writes one) and Java's ``1.0E-5`` exponents. With ``bound``
    every value must have ``|v| <= bound`` (a joint reading beyond a full turn is not one).

    Raises:
        ArmProtocolError: not ``count`` finite numbers (within ``bound``).
    """
    fields = line.strip().split("_")
    if fields and fields[-1] == "":
        fields.pop()
    try:
        values = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        raise ArmProtocolError(f"{what}: expected {count} numbers separated by '_', got {line!r}") from None
    if values.shape != (count,) or not np.all(np.isfinite(values)):
        raise ArmProtocolError(f"{what}: expected {count} finite numbers, got {line!r}")
    if bound is not None and np.max(np.abs(values)) > bound:
        raise ArmProtocolError(f"{what}: expected {count} numbers within +-{bound:g}, got {line!r}")
    return values


def move_duration(
    start_deg: Iterable[float],
    target_deg: Iterable[float],
    relative_velocity: float,
    override: float = 1.0,
    speeds: Iterable[float] = IIWA14_JOINT_SPEED,
) -> float:
    """Seconds of a point-to-point move in joint space at constant speed: all joints arrive
    together, the slowest at ``relative_velocity * override * speed_j`` (``speeds`` in degrees
    per second, default the iiwa 14's). Acceleration and settling are not included.

    A 75° move of A4 at ``relative_velocity`` 0.1 takes 75 / (75 x 0.1) = 10 s; at a 10 %
    override 100 s.
    """
    delta = np.abs(np.asarray(target_deg, dtype=np.float64) - np.asarray(start_deg, dtype=np.float64))
    rates = np.asarray(speeds, dtype=np.float64) * float(relative_velocity) * float(override)
    if delta.shape != rates.shape or not np.all(rates > 0):
        raise ValueError(f"speeds: expected {delta.shape} positive speeds, got {rates.shape}")
    return float(np.max(delta / rates)) if delta.size else 0.0


def abc_to_matrix(a: float, b: float, c: float) -> np.ndarray:
    """KUKA's ``A, B, C`` (radians) as a rotation matrix ``Rz(A) Ry(B) Rx(C)``: intrinsic z, y,
    x rotations, by MuJoCo's own conversions."""
    quat, mat = np.empty(4), np.empty(9)
    mujoco.mju_euler2Quat(quat, np.array([a, b, c], dtype=np.float64), "zyx")
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def matrix_to_abc(rot: np.ndarray) -> tuple[float, float, float]:
    """The inverse of :func:`abc_to_matrix` (``B`` in [-pi/2, pi/2]). Written out: MuJoCo has
    no conversion from a matrix to Euler angles, and the closed form is three arctangents."""
    rot = np.asarray(rot, dtype=np.float64)
    b = math.atan2(-rot[2, 0], math.hypot(rot[2, 1], rot[2, 2]))
    if math.hypot(rot[0, 0], rot[1, 0]) < 1e-12:  # gimbal lock: put everything in A
        return math.atan2(-rot[0, 1], rot[1, 1]), b, 0.0
    return math.atan2(rot[1, 0], rot[0, 0]), b, math.atan2(rot[2, 1], rot[2, 2])


# ------------------------------------------------------------------ framing


class LineReader:
    """Newline-framed reads from a socket, each with a deadline.

    Bytes are accumulated across ``recv`` calls; a line is returned once its ``\\n`` arrived,
    and bytes after it stay buffered for the next call (several replies in one packet).
    ``"\\r"`` before the newline is dropped.

    Raises from :meth:`read_line`: :class:`ArmTimeout` (no complete line before the deadline),
    :class:`ArmConnectionError` (the peer closed the connection, or a socket error),
    :class:`ArmProtocolError` (a line longer than ``max_line`` or not ASCII).
    """

    def __init__(self, sock: socket.socket, max_line: int = MAX_LINE, chunk: int = 4096):
        self._sock = sock
        self._buffer = bytearray()
        self.max_line = max_line
        self.chunk = chunk

    @property
    def pending(self) -> bytes:
        """Bytes received but not yet returned as a line."""
        return bytes(self._buffer)

    def unread(self) -> bytes:
        """Bytes received and not yet returned as a line, those already waiting in the socket
        included, without waiting for more (a reply nobody asked for shows here)."""
        try:
            self._sock.settimeout(0.0)
            while len(self._buffer) <= self.max_line:
                data = self._sock.recv(self.chunk)
                if not data:
                    break  # closed by the peer: the next read says so
                self._buffer += data
        except OSError:  # nothing waiting (BlockingIOError), or a socket error the next read reports
            pass
        return bytes(self._buffer)

    def read_line(self, timeout: float) -> str:
        """The next line without its newline, waiting at most ``timeout`` seconds in all."""
        deadline = time.monotonic() + timeout
        while True:
            end = self._buffer.find(b"\n")
            if end >= 0:
                raw = bytes(self._buffer[:end])
                del self._buffer[: end + 1]
                try:
                    return raw.decode("ascii").rstrip("\r")
                except UnicodeDecodeError:
                    raise ArmProtocolError(f"reply is not ASCII: {raw!r}") from None
            if len(self._buffer) > self.max_line:
                raise ArmProtocolError(f"reply line longer than {self.max_line} bytes without a newline")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ArmTimeout(f"no complete reply within {timeout:g} s (received {bytes(self._buffer)!r})")
            try:
                self._sock.settimeout(remaining)
                data = self._sock.recv(self.chunk)
            except TimeoutError:
                raise ArmTimeout(f"no complete reply within {timeout:g} s (received {bytes(self._buffer)!r})") from None
            except OSError as exc:
                raise ArmConnectionError(f"connection lost while reading: {exc}") from exc
            if not data:
                raise ArmConnectionError(f"connection closed by the controller (received {bytes(self._buffer)!r})")
            self._buffer += data
