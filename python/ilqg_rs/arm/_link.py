"""The link of :class:`~ilqg_rs.arm.client.KstArm` to the KST server: one TCP connection, every
command sent once, every reply read within its timeout, every failure closing the link.

A command is never sent twice: a lost or late reply is a fault; during a move the link then asks
where the arm is (``getJointsPositions``, until it stands still) and says so in the error
(:meth:`KstLink._locate`). The command words, the replies and the server's rules are in
:mod:`ilqg_rs.arm.protocol`.
"""

from __future__ import annotations

import contextlib
import math
import socket
import time

import numpy as np

from ilqg_rs.arm import protocol as kst
from ilqg_rs.arm.protocol import (
    ArmConnectionError,
    ArmError,
    ArmNak,
    ArmProtocolError,
    ArmTimeout,
    LineReader,
)

_N_JOINTS = 7
#: A joint reading beyond a full turn (radians) is not a reading.
_JOINT_BOUND = 2 * math.pi
#: A position beyond 100 m (mm) is not a reading of this arm.
_POSITION_BOUND = 1e5
#: Degrees: two joint readings this close are an arm standing still.
_SETTLED = 0.005


class KstLink:
    """The exchanges with the KST server, for the arm that drives it (:class:`KstArm` sets the
    address, the timeouts and the tolerances, and calls :meth:`_init_link` before any exchange)."""

    host: str
    port: int
    connect_timeout: float
    reply_timeout: float
    time_scale: float
    arrival_tolerance: float
    #: What the client learned about the arm after its last failure (see :meth:`_locate`).
    located: str | None
    _x: np.ndarray | None  # last measured joints, degrees

    def _init_link(self) -> None:
        """No connection yet, no failure, no move in progress."""
        self._sock: socket.socket | None = None
        self._reader: LineReader | None = None
        self._failed: BaseException | None = None  # the error that closed the link
        #: Whether the last exchange was with the server's main thread (see :meth:`_exchange`).
        self._after_main = False
        # The move in progress (from, to degrees, and the seconds allowed for it), for _locate.
        self._in_motion = False
        self._moving_from: np.ndarray | None = None
        self._moving_to: np.ndarray | None = None
        self._motion_budget = 0.0
        self.located = None

    def _open(self) -> None:
        """Opens the socket, trying until ``connect_timeout`` (the server may still be starting);
        the link starts afresh: no failure, no exchange yet, nothing located."""
        deadline = time.monotonic() + self.connect_timeout
        last_error: OSError | None = None
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ArmConnectionError(
                    f"cannot connect to {self.host}:{self.port} within {self.connect_timeout:g} s ({last_error}). "
                    "Is the server application running on the pendant? It ends after a client's 'end' or "
                    f"fault, and when no client connects within {kst.ACCEPT_WINDOW:g} s of its start: start it, "
                    f"then connect within {kst.ACCEPT_WINDOW:g} s"
                )
            try:
                sock = socket.create_connection((self.host, self.port), timeout=remaining)
                break
            except OSError as exc:  # refused (not listening yet), unreachable, timed out
                last_error = exc
                time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock, self._reader, self._failed = sock, LineReader(sock), None
        self._after_main, self.located = False, None

    def _first_exchange(self, line: str) -> None:
        """The session's first command: a server that does not answer it in time is told apart
        from one that answers late (the client waits as long again for a late reply)."""
        self._send(line)
        context = f"connected to {self.host}:{self.port}, but {line!r} got no reply within {self.reply_timeout:g} s"
        try:
            reply = self._read(self.reply_timeout, context, keep_on_timeout=True)
        except ArmTimeout:
            started = time.monotonic()
            late = self._late_reply(self.reply_timeout)
            if late is not None:
                raise self._fail(
                    ArmTimeout(
                        f"{context}: its reply {late!r} came {self.reply_timeout + time.monotonic() - started:.3g} s "
                        "after it was sent. The server answers, later than the client waits: give a longer reply "
                        f"timeout (reply_timeout, --reply-timeout); {kst.RESTART_ADVICE}"
                    )
                ) from None
            raise self._fail(
                ArmTimeout(
                    f"{context}, nor within {self.reply_timeout:g} s more: the server does not answer. It serves one "
                    "connection per start and never answers another, so an earlier client (or a dropped link) may "
                    "have used it up, or the application is stuck. Restart the server application on the pendant "
                    f"and connect within {kst.ACCEPT_WINDOW:g} s"
                )
            ) from None
        self._after_main = line.startswith(kst.MAIN_THREAD_WORDS)
        self._check_ack(line, reply)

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

    def __del__(self):
        sock = getattr(self, "_sock", None)
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()

    def _fail(self, error: ArmError) -> ArmError:
        """Closes the link after ``error`` and returns it. While the link is up the client
        sends ``end`` first, so that the server application ends instead of waiting for a
        client that is gone (a move in progress still finishes). During a move (its target
        sent, its end or its readings not yet received) the client first asks where the arm is
        (:meth:`_locate`) and adds the answer to the message; it sends nothing else."""
        if self._in_motion and self._sock is not None and not isinstance(error, ArmConnectionError):
            self._in_motion = False
            self.located = self._locate()
            error.args = (f"{error}. {self.located}",)
        self._failed = error
        self._close_socket(send_end=not isinstance(error, ArmConnectionError))
        return error

    def _locate(self) -> str:
        """Where the arm is after a lost, late or unexpected reply during a move, for the
        operator: the joints read with ``getJointsPositions`` (answered by the server's reading
        thread, whatever its main thread does) until two readings agree, for at most the
        move's timeout. No move and no other command is sent again: a second copy of a command
        the server did receive could move the arm twice. Lines that are not a joint reading
        (late or duplicate replies) are counted, never taken as data. The last reading becomes
        :attr:`last_measured`."""
        sock, reader = self._sock, self._reader
        assert sock is not None and reader is not None  # the caller checked the link
        start, goal = self._moving_from, self._moving_to
        deadline = time.monotonic() + self._motion_budget
        poll = min(0.5, max(0.05, 0.5 * self.time_scale))  # seconds between readings
        strays: list[str] = []
        previous: np.ndarray | None = None
        asked = f"Nothing was sent again; asked where the arm is ({kst.CMD_GET_JOINTS})"
        while True:
            try:
                sock.settimeout(self.reply_timeout)
                sock.sendall(kst.CMD_GET_JOINTS.encode("ascii") + b"\n")
                reply_deadline = time.monotonic() + self.reply_timeout
                reading = None
                while reading is None:
                    line = reader.read_line(max(0.0, reply_deadline - time.monotonic()))
                    try:
                        reading = np.degrees(kst.parse_fields(line, _N_JOINTS, bound=_JOINT_BOUND))
                    except ArmProtocolError:
                        strays.append(line)
            except (OSError, ArmError) as exc:
                where = "" if previous is None else f" (it last read {np.round(previous, 3).tolist()} degrees)"
                return (
                    f"{asked}: no answer ({exc}){where}{self._strays(strays)}. The arm may still be moving, or "
                    "make the move it was sent: watch it and stop it on the pendant if needed (KST has no word "
                    "to stop a move)"
                )
            self._x = reading
            if previous is not None and np.max(np.abs(reading - previous)) <= _SETTLED:
                break
            if time.monotonic() >= deadline:
                return (
                    f"{asked}: it was still moving at {np.round(reading, 3).tolist()} degrees{self._strays(strays)}: "
                    "watch it and stop it on the pendant if needed (KST has no word to stop a move)"
                )
            previous = reading
            time.sleep(poll)
        if goal is not None and np.max(np.abs(reading - goal)) <= self.arrival_tolerance:
            verdict = "at the target of the move in progress (the move ran)"
        elif start is not None and np.max(np.abs(reading - start)) <= self.arrival_tolerance:
            verdict = "where the move in progress started (that move did not run)"
        elif goal is not None:
            verdict = f"{np.max(np.abs(reading - goal)):.3g} degrees from the target of the move in progress"
        else:
            verdict = "where it stopped"
        return f"{asked}: it stands still at {np.round(reading, 3).tolist()} degrees, {verdict}{self._strays(strays)}"

    @staticmethod
    def _strays(strays: list[str]) -> str:
        if not strays:
            return ""
        shown = ", ".join(repr(line) for line in strays[:3]) + (", ..." if len(strays) > 3 else "")
        return (
            f"; {len(strays)} late or unexpected replies arrived meanwhile ({shown}): the controller answers, "
            "later than the client waited"
        )

    def _require_link(self) -> tuple[socket.socket, LineReader]:
        if self._sock is None or self._reader is None:
            cause = f" (closed after: {self._failed})" if self._failed is not None else ""
            raise ArmConnectionError(f"not connected to {self.host}:{self.port}{cause}")
        return self._sock, self._reader

    def _send(self, line: str) -> None:
        sock, reader = self._require_link()
        stray = reader.unread()
        if stray:
            raise self._fail(
                ArmProtocolError(
                    f"before sending {line!r}: the controller sent {stray!r}, which answers nothing the client "
                    "asked (a duplicate or late reply: the replies are out of step with the commands, so none "
                    f"of them is taken as data); {kst.RESTART_ADVICE}"
                )
            )
        try:
            sock.settimeout(self.reply_timeout)
            sock.sendall(line.encode("ascii") + b"\n")
        except TimeoutError:
            raise self._fail(ArmTimeout(f"sending {line!r} timed out; {kst.RESTART_ADVICE}")) from None
        except OSError as exc:
            raise self._fail(
                ArmConnectionError(f"connection lost sending {line!r}: {exc}; {kst.RESTART_ADVICE}")
            ) from exc

    def _read(self, timeout: float, context: str, *, keep_on_timeout: bool = False) -> str:
        """The next reply line within ``timeout``; ``nak`` is an :class:`ArmNak`. Every fault
        closes the link, except a timeout with ``keep_on_timeout`` (the caller reports it)."""
        _, reader = self._require_link()
        try:
            reply = reader.read_line(timeout)
        except ArmTimeout:
            if keep_on_timeout:
                raise
            raise self._fail(ArmTimeout(f"{context}: no reply within {timeout:g} s; {kst.RESTART_ADVICE}")) from None
        except ArmError as exc:
            raise self._fail(type(exc)(f"{context}: {exc}; {kst.RESTART_ADVICE}")) from exc
        if reply.strip() == kst.NAK:
            raise self._fail(
                ArmNak(
                    f"{context}: the controller answered 'nak' (the command raised an exception there: for a "
                    "move, a target beyond the controller's own joint limits or a bad relative velocity; the "
                    "application's log on the pendant says which) and attached its default tool again; "
                    f"{kst.RESTART_ADVICE}"
                )
            )
        return reply

    def _late_reply(self, wait: float) -> str | None:
        """The line that arrives within ``wait`` seconds after a reply did not come in time,
        or None (read only to tell a slow server from a silent one)."""
        _, reader = self._require_link()
        try:
            return reader.read_line(wait)
        except ArmError:
            return None

    def _exchange(self, line: str, timeout: float) -> str:
        """Sends ``line`` once and returns its reply within ``timeout`` seconds.

        A command is never sent twice: a reply that does not come is a fault (:meth:`_fail`).
        The server loses a command of its main thread (:data:`~ilqg_rs.arm.protocol.MAIN_THREAD_WORDS`)
        that arrives between that thread's previous reply and its clearing of the command slot,
        so two such commands never follow each other: a joint reading (answered by the reading
        thread) goes between them."""
        main = line.startswith(kst.MAIN_THREAD_WORDS)
        if main and self._after_main:
            self._query(kst.CMD_GET_JOINTS, _N_JOINTS, bound=_JOINT_BOUND)
        self._send(line)
        context = f"waiting for the reply to {line!r}"
        try:
            reply = self._read(timeout, context, keep_on_timeout=True)
        except ArmTimeout:
            why = (
                " (the server loses a command of its main thread that arrives while it clears the previous one, "
                "or it answers later than the client waits)"
                if main
                else ""
            )
            raise self._fail(
                ArmTimeout(f"{context}: no reply within {timeout:g} s{why}; {kst.RESTART_ADVICE}")
            ) from None
        self._after_main = main
        return reply

    def _command_ack(self, line: str, timeout: float | None = None) -> None:
        reply = self._exchange(line, self.reply_timeout if timeout is None else timeout)
        self._check_ack(line, reply)

    def _check_ack(self, line: str, reply: str) -> None:
        if not reply.startswith(kst.ACK):
            raise self._fail(ArmProtocolError(f"{line!r}: expected {kst.ACK!r}, got {reply!r}; {kst.RESTART_ADVICE}"))

    def _query(self, line: str, count: int, bound: float | None = None) -> np.ndarray:
        reply = self._exchange(line, self.reply_timeout)
        try:
            return kst.parse_fields(reply, count, line, bound=bound)
        except ArmProtocolError as exc:
            raise self._fail(ArmProtocolError(f"{exc}; {kst.RESTART_ADVICE}")) from None

    def _read_joints(self) -> np.ndarray:
        return np.degrees(self._query(kst.CMD_GET_JOINTS, _N_JOINTS, bound=_JOINT_BOUND))

    def _read_pose(self) -> tuple[np.ndarray, np.ndarray]:
        values = self._query(kst.CMD_GET_EEF, 6)
        if np.max(np.abs(values[:3])) > _POSITION_BOUND or np.max(np.abs(values[3:])) > _JOINT_BOUND:
            raise self._fail(
                ArmProtocolError(
                    f"{kst.CMD_GET_EEF}: a position beyond {_POSITION_BOUND:g} mm or an angle beyond "
                    f"{_JOINT_BOUND:.4g} rad: {values.tolist()}; {kst.RESTART_ADVICE}"
                )
            )
        return values[:3].copy(), kst.abc_to_matrix(*values[3:])
