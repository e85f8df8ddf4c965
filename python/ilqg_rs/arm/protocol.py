"""The KUKA Sunrise Toolbox (KST) TCP protocol: framing, command encoding, reply decoding.

KST runs a server application (``MatlabToolboxServer``) on the Sunrise cabinet. It listens on
TCP port 30001 for a single client (it waits 60 s, then exits), reads one command per line
(``java.util.Scanner.nextLine``) and answers with lines ending in ``"\\n"`` (character 10).
Commands are ASCII words and numbers joined by ``_``; numeric replies are ``_``-terminated
fields (``Double.toString`` of each value, so ``1.0E-5`` style exponents occur).

The words this module implements, and the replies to them:

================================  ======================================================
command (each ends in ``\\n``)    reply lines
================================  ======================================================
``jRelVel_<v>_``                  ``done`` (``v`` in (0, 1], the relative joint velocity
                                  used by the following point-to-point moves)
``jp_<q1>_..._<q7>_``             ``done`` (stores the joint target, radians)
``doPTPinJS``                     ``done`` at once (acknowledgement), then ``done`` again
                                  when the point-to-point move in joint space to the stored
                                  target has finished (``_lbr.move(ptp(jpos)...)`` blocks)
``getJointsPositions``            ``<q1>_..._<q7>_`` measured joints, radians
``Eef_pos``                       ``<x>_<y>_<z>_<A>_<B>_<C>_``: mm and radians; KST up to
                                  1.6 reports the flange frame (``_lbr.getFlange()``), the
                                  1.7 LTS server the attached tool's default motion frame
``blueOn`` / ``blueOff``          ``done`` (media-flange light)
``end``                           none: the server closes the socket and the application ends
================================  ======================================================

``A, B, C`` are KUKA's angles: the frame's rotation is ``Rz(A) Ry(B) Rx(C)``.

Where these were checked (GitHub ``Modi1987/KST-Kuka-Sunrise-Toolbox``, read for the protocol
only; no code copied):

* MATLAB client, ``Matlab_client/``: ``net_establishConnection.m`` (port 30001, plain TCP
  client), ``movePTPJointSpace.m`` (``jRelVel_<v>_`` + reply, ``sendJointsPositions``,
  ``doPTPinJS`` + reply, then reads lines until one starts with ``done``),
  ``sendJointsPositions.m`` (``jp_`` then seven ``%0.5f`` radians each followed by ``_``, one
  reply), ``getJointsPos.m`` (``getJointsPositions``; the reply's fields are split on ``_``),
  ``getEEFPos.m`` (``Eef_pos``: x, y, z mm and three angles in radians, of the media flange),
  ``setBlueOn.m`` (``blueOn`` + one reply), ``net_turnOffServer.m`` (``end``, no reply read),
  ``checkAcknowledgment.m`` (the acknowledgement is ``done``).
* Java server, ``KUKA_Sunrise_server_source_code/``: ``BackgroundTask.java`` (the reading
  thread: ``Scanner.nextLine``; ``end`` breaks the loop and closes the socket; ``jp_`` answers
  ``done``; ``getJointsPositions`` and ``blueOn`` dispatch; ``ServerSocket.setSoTimeout(60 s)``),
  ``MatlabToolboxServer.java`` (``doPTPinJS`` sends ``done`` then runs the motion;
  ``jRelVel`` answers ``done``; ``Eef_pos`` matched with ``equals``; terminator
  ``(char) 10``), ``PTPmotionClass.java`` (``PTPmotionJointSpace`` sends ``done`` after
  ``_lbr.move`` returns), ``StateVariablesOfRobot.java`` (reply formats: ``Double.toString``
  values each followed by ``_``, then ``\\n``; the flange in 1.6, the tool's default motion frame
  in ``KST_1.7_iiwa_universal_noFlange_LTS/``), ``StringManipulationFunctions.java``
  (``jRelVel``: the second ``_`` token is parsed as a double).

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

import math
import socket
import time
from collections.abc import Iterable

import numpy as np

__all__ = [
    "ACK",
    "DEFAULT_DECIMALS",
    "DEFAULT_PORT",
    "ArmConnectionError",
    "ArmError",
    "ArmProtocolError",
    "ArmStartMismatch",
    "ArmTimeout",
    "LineReader",
    "abc_to_matrix",
    "encode_joint_target",
    "encode_relative_velocity",
    "format_fields",
    "matrix_to_abc",
    "parse_fields",
    "quantize",
]

#: The KST server's TCP port.
DEFAULT_PORT = 30001
#: The acknowledgement line.
ACK = "done"
#: Decimals of the radians in ``jp_`` commands (the public client's ``%0.5f``).
DEFAULT_DECIMALS = 5

CMD_REL_VEL = "jRelVel"
CMD_JOINT_TARGET = "jp"
CMD_PTP_JOINTS = "doPTPinJS"
CMD_GET_JOINTS = "getJointsPositions"
CMD_GET_EEF = "Eef_pos"
CMD_BLUE_ON = "blueOn"
CMD_BLUE_OFF = "blueOff"
CMD_END = "end"

#: Longest reply line accepted (bytes); a longer one is a protocol error, not a memory leak.
MAX_LINE = 65536


class ArmError(RuntimeError):
    """Any failure of the arm link; the client has closed its socket when it raises one."""


class ArmConnectionError(ArmError, ConnectionError):
    """The connection could not be made, was closed by the peer, or is already closed."""


class ArmTimeout(ArmError, TimeoutError):
    """A reply (or the end of a move) did not arrive in time."""


class ArmProtocolError(ArmError):
    """A reply that does not parse or is not the one the protocol calls for."""


class ArmStartMismatch(ArmError):
    """The arm's reported joints differ from the expected start state: nothing was moved."""


# ------------------------------------------------------------------ encoding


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
    if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 < value <= 1.0):
        raise ValueError(f"relative_velocity: expected a number in (0, 1], got {value!r}")
    return f"{CMD_REL_VEL}_{float(value)!r}_"


def format_fields(values: Iterable[float]) -> str:
    """A numeric reply: each value (``repr``, round-trip exact) followed by ``_``."""
    return "".join(f"{float(v)!r}_" for v in values)


def parse_fields(line: str, count: int, what: str = "reply") -> np.ndarray:
    """The ``_``-separated numbers of a reply line; exactly ``count`` of them.

    Accepts a trailing ``_`` (KST writes one) and Java's ``1.0E-5`` exponents.

    Raises:
        ArmProtocolError: not ``count`` finite numbers.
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
    return values


def abc_to_matrix(a: float, b: float, c: float) -> np.ndarray:
    """KUKA's ``A, B, C`` (radians) as a rotation matrix ``Rz(A) Ry(B) Rx(C)``."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return np.array(
        [
            [ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc],
            [sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc],
            [-sb, cb * sc, cb * cc],
        ]
    )


def matrix_to_abc(rot: np.ndarray) -> tuple[float, float, float]:
    """The inverse of :func:`abc_to_matrix` (``B`` in [-pi/2, pi/2])."""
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
            self._sock.settimeout(remaining)
            try:
                data = self._sock.recv(self.chunk)
            except TimeoutError:
                raise ArmTimeout(f"no complete reply within {timeout:g} s (received {bytes(self._buffer)!r})") from None
            except OSError as exc:
                raise ArmConnectionError(f"connection lost while reading: {exc}") from exc
            if not data:
                raise ArmConnectionError(f"connection closed by the controller (received {bytes(self._buffer)!r})")
            self._buffer += data
