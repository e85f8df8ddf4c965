"""``FakeKstServer``: a local stand-in for the KST server application, backed by MuJoCo.

It speaks the protocol of :mod:`ilqg_rs.arm.protocol` on a TCP port (127.0.0.1, a free port by
default): moves go through ``env.step`` of a physics-mode ``IiwaPositioning`` (degrees), the
joints it reports are that environment's measured state, the end-effector pose its forward
kinematics (the flange frame, as KST up to 1.6 reports it, or the TCP with
``eef_frame="tcp"``). Like KST it waits for ``doPTPinJS``'s move before the second ``done``,
answers nothing to ``end`` or to words it does not know.

Unlike KST it accepts a new connection after one ends (KST's application stops), so that
reconnecting clients can be tested; the simulated arm keeps its pose across connections.

Fault injection (``server.faults``, changeable while it runs):

* ``split``: send every reply in pieces of this many bytes, ``split_pause`` seconds apart;
* ``coalesce``: send ``doPTPinJS``'s acknowledgement and its end-of-move ``done`` in one packet;
* ``delay``: seconds before every reply;
* ``move_time``: wall-clock seconds a move takes (added to the simulation's own time);
* ``drop_after``: close the connection right after handling this many commands (counted over
  the server's life, see ``server.commands``); it fires once and then clears itself;
* ``silent_after``: handle at most this many commands; later ones are recorded but never
  answered (a controller that stops answering; the connection stays open);
* ``hang_moves``: acknowledge ``doPTPinJS`` but never report the end of the move.

Every command line received is appended to ``server.commands`` (in order, across
connections); ``server.moves`` records ``(joints_before, target)`` in degrees for every move
executed, so tests can check the envelope at the server.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import socket
import threading
import time
from typing import Any

import numpy as np

from ilqg_rs.arm import protocol as kst
from ilqg_rs.arm.protocol import ArmConnectionError, ArmError, ArmTimeout, LineReader

__all__ = ["FakeKstServer", "Faults"]


@dataclasses.dataclass
class Faults:
    """Fault injection settings of a :class:`FakeKstServer` (see the module docstring)."""

    split: int | None = None
    split_pause: float = 0.002
    coalesce: bool = False
    delay: float = 0.0
    move_time: float = 0.0
    drop_after: int | None = None
    silent_after: int | None = None
    hang_moves: bool = False


class _Dropped(Exception):
    """Internal: the fault injection closes this connection."""


class FakeKstServer:
    """A threaded TCP server speaking KST, backed by ``env`` (a physics-mode ``IiwaPositioning``).

    Args:
        env: the simulated arm; its current state is the arm's pose (``env.reset()`` is called
            once at construction, so the arm starts at ``env.x0``).
        host, port: where to listen; port 0 takes a free one (see :attr:`port` after start).
        eef_frame: ``"flange"`` (default) or ``"tcp"``: the frame ``Eef_pos`` reports.
        **faults: initial :class:`Faults` settings.

    Use as a context manager (``with FakeKstServer(env) as server: server.port``) or call
    :meth:`start` / :meth:`stop`.
    """

    def __init__(self, env: Any, host: str = "127.0.0.1", port: int = 0, *, eef_frame: str = "flange", **faults):
        if getattr(env, "state_dim", None) != 7:
            raise ValueError("env: expected a 7-joint IiwaPositioning")
        if eef_frame not in ("flange", "tcp"):
            raise ValueError(f"eef_frame: expected 'flange' or 'tcp', got {eef_frame!r}")
        self.env = env
        self.host = host
        self._requested_port = int(port)
        self.eef_frame = eef_frame
        self.faults = Faults(**faults)
        self.commands: list[str] = []
        self.moves: list[tuple[np.ndarray, np.ndarray]] = []
        self.errors: list[str] = []
        self.connections = 0
        self.relative_velocity: float | None = None
        self.light = False
        self.joints = np.asarray(env.reset(), dtype=np.float64).copy()  # degrees
        self._target: np.ndarray | None = None  # radians, as received
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None
        self._conn: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self.port: int | None = None

    # ---------------------------------------------------------------- life cycle

    def start(self) -> FakeKstServer:
        """Binds, listens and serves in a daemon thread; returns self."""
        if self._thread is not None:
            raise RuntimeError("FakeKstServer: already started")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self.host, self._requested_port))
        listener.listen(1)
        listener.settimeout(0.05)
        self._listener = listener
        self.port = listener.getsockname()[1]
        self._stopping.clear()
        self._thread = threading.Thread(target=self._serve, name=f"FakeKstServer:{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Closes the listener and any connection and joins the thread. Idempotent."""
        self._stopping.set()
        # the handler reads what the client already sent (e.g. its ``end``) and stops at the
        # first quiet 0.1 s; a connection still open after that is cut
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_conn()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def __enter__(self) -> FakeKstServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def drop(self) -> None:
        """Closes the current connection now (a cut cable)."""
        self._close_conn()

    def joint_targets(self) -> np.ndarray:
        """Every ``jp_`` target received, (K, 7) degrees."""
        with self._lock:
            lines = [c for c in self.commands if c.startswith("jp_")]
        return np.array([np.degrees(kst.parse_fields(c[3:], 7, "jp")) for c in lines]).reshape(-1, 7)

    # ---------------------------------------------------------------- serving

    def _close_conn(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()

    def _serve(self) -> None:
        listener = self._listener
        assert listener is not None  # bound in start()
        while not self._stopping.is_set():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._conn = conn
            self.connections += 1
            try:
                self._handle(conn)
            except _Dropped:
                pass
            except (ArmConnectionError, OSError):
                pass  # the client went away
            finally:
                if self._conn is conn:
                    self._close_conn()
                else:
                    conn.close()

    def _handle(self, conn: socket.socket) -> None:
        reader = LineReader(conn)
        while True:
            try:
                line = reader.read_line(0.1)
            except ArmTimeout:
                if self._stopping.is_set():
                    return
                continue
            except ArmError as exc:
                if not isinstance(exc, ArmConnectionError):
                    self.errors.append(str(exc))
                return
            with self._lock:
                self.commands.append(line)
                count = len(self.commands)
            faults = self.faults
            if faults.silent_after is not None and count > faults.silent_after:
                continue  # recorded, never answered
            if line.startswith(kst.CMD_END):
                return
            self._dispatch(conn, line)
            if faults.drop_after is not None and count >= faults.drop_after:
                faults.drop_after = None
                raise _Dropped

    def _reply(self, conn: socket.socket, text: str) -> None:
        faults = self.faults
        if faults.delay > 0:
            time.sleep(faults.delay)
        data = text.encode("ascii")
        if faults.split:
            for i in range(0, len(data), faults.split):
                conn.sendall(data[i : i + faults.split])
                time.sleep(faults.split_pause)
        else:
            conn.sendall(data)

    def _dispatch(self, conn: socket.socket, line: str) -> None:
        done = kst.ACK + "\n"
        if line.startswith(kst.CMD_REL_VEL):
            try:
                value = float(line.split("_")[1])
            except (IndexError, ValueError):
                self.errors.append(f"bad jRelVel: {line!r}")
                raise _Dropped from None
            self.relative_velocity = value
            self._reply(conn, done)
        elif line.startswith("jp_"):
            try:
                self._target = kst.parse_fields(line[3:], 7, "jp")
            except ArmError as exc:
                self.errors.append(str(exc))
                raise _Dropped from None
            self._reply(conn, done)
        elif line.startswith(kst.CMD_PTP_JOINTS):
            if not self.faults.coalesce:
                self._reply(conn, done)
            if self._target is None:
                self.errors.append("doPTPinJS without a target")
            else:
                self._move(np.degrees(self._target))
            if self.faults.hang_moves:
                return
            self._reply(conn, done + done if self.faults.coalesce else done)
        elif line.startswith(kst.CMD_GET_JOINTS):
            self._reply(conn, kst.format_fields(np.radians(self.joints)) + "\n")
        elif line == kst.CMD_GET_EEF:
            pos, rot = self.env.flange_pose(self.joints)
            if self.eef_frame == "tcp":
                pos = pos + rot @ self.env.tcp_offset
            self._reply(conn, kst.format_fields([*pos, *kst.matrix_to_abc(rot)]) + "\n")
        elif line.startswith((kst.CMD_BLUE_ON, kst.CMD_BLUE_OFF)):
            self.light = line.startswith(kst.CMD_BLUE_ON)
            self._reply(conn, done)
        else:
            self.errors.append(f"unknown command: {line!r}")  # KST ignores it: no reply

    def _move(self, target_deg: np.ndarray) -> None:
        before = self.joints.copy()
        self.joints = np.asarray(self.env.step(target_deg), dtype=np.float64).copy()
        with self._lock:
            self.moves.append((before, target_deg.copy()))
        if self.faults.move_time > 0 and math.isfinite(self.faults.move_time):
            time.sleep(self.faults.move_time)
