"""``FakeKstServer``: a local stand-in for the KST server application, backed by MuJoCo, as
strict as the real one.

It speaks the protocol of :mod:`ilqg_rs.arm.protocol` on a TCP port (127.0.0.1, a free port by
default) and keeps the server's rules listed there:

* **one session per application start**: it accepts one connection within ``accept_window``
  seconds of :meth:`~FakeKstServer.start` (60 s, as the real server; else the application
  ends and the port refuses), never a second one. After ``end`` the port refuses; after a
  client that drops without ``end`` (or a link cut with :meth:`~FakeKstServer.drop`) the port
  still accepts TCP connections but nothing answers them. :meth:`~FakeKstServer.restart` is the
  operator restarting the application on the pendant;
* **two threads and one command slot**: a reading thread stores each line in a shared slot and
  answers ``jp_``, ``getJointsPositions``, ``blueOn``/``blueOff`` and ``end``; a main thread
  answers ``jRelVel``, ``TFtrans``, ``doPTPinJS`` and ``Eef_pos`` and clears the slot after its
  reply (``Faults.race`` widens that gap: a command arriving in it is lost). An empty line only
  clears the slot. A ``jp_`` whose numbers do not parse kills the reading thread (nothing
  answers any more), as in the Java server;
* **nak**: a move to a target beyond the controller's own joint limits (``joint_limits``,
  default the model's) or with a relative velocity outside (0, 1] (none was sent, or a bad
  one) is answered ``nak`` after the acknowledgement, and the default tool is attached again;
* **the stored target starts at zero** in every application: ``doPTPinJS`` without a ``jp_``
  moves to all-zero joints;
* **moves take time**: the simulated arm moves through ``env.step`` of a physics-mode
  ``IiwaPositioning`` (degrees); the move's end is reported after
  ``time_scale * (move_duration + settle_time)`` seconds of wall-clock time, with
  :func:`ilqg_rs.arm.protocol.move_duration` at the received ``jRelVel`` and the pendant's
  ``override``. ``time_scale=1`` (the default) is real time; tests run it faster;
* **replies in Java's number format** (``1.0E-5``), the joints in radians, ``Eef_pos`` the
  attached tool's frame: the flange until ``TFtrans`` attaches one.

Fault injection (``server.faults``, changeable while it runs):

* ``split``: send every reply in pieces of this many bytes, ``split_pause`` seconds apart;
* ``coalesce``: send ``doPTPinJS``'s acknowledgement and its end-of-move ``done`` in one packet;
* ``delay``: seconds before every reply;
* ``move_time``: wall-clock seconds added to every move;
* ``drop_after``: cut the link right after handling this many commands (counted over the
  server's life, see ``server.commands``); it fires once and then clears itself; the session is
  then dead, as after a cable cut;
* ``silent_after``: handle at most this many commands; later ones are recorded but never
  answered (a controller that stops answering; the connection stays open);
* ``hang_moves``: acknowledge ``doPTPinJS`` but never report the end of the move;
* ``race``: seconds the main thread waits between a reply and clearing the command slot (a
  stall of the real server there loses the client's next main-thread command).

Records: ``server.commands`` (every non-empty line received, in order, across applications),
``server.moves`` (``(joints_before, target)`` in degrees for every move executed, so tests can
check the envelope at the server), ``server.move_durations`` (their simulated seconds),
``server.lost`` (commands the slot race lost), ``server.naks`` (why each ``nak`` was sent),
``server.errors`` (what the server could not handle: unknown words, bad numbers),
``server.events`` (the application's log: starts, connections, ends).
"""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time
from typing import Any

import numpy as np

from ilqg_rs.arm import protocol as kst
from ilqg_rs.arm._fake_application import _Application, _java_parse_double, _main_word, _tokens
from ilqg_rs.arm.protocol import ArmConnectionError, ArmError, ArmTimeout, LineReader

__all__ = ["FakeKstServer", "Faults"]

_POLL = 0.05  # seconds between the threads' checks for stopping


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
    race: float = 0.0


class _ControllerFault(Exception):
    """Internal: an exception in the application's main loop, answered with ``nak``."""


class FakeKstServer:
    """A TCP server speaking KST like the real application, backed by ``env`` (a physics-mode
    ``IiwaPositioning``).

    Args:
        env: the simulated arm; its current state is the arm's pose (``env.reset()`` is called
            once at construction, so the arm starts at ``env.x0``); it keeps its pose across
            application restarts.
        host, port: where to listen; port 0 takes a free one (see :attr:`port` after start; a
            restart keeps it).
        override: the speed override set on the simulated pendant, a fraction in (0, 1].
        time_scale: wall-clock seconds per second of the controller's motion: 1 (default) is
            real time, 0.001 a thousand times faster.
        settle_time: seconds of settling added to every move (controller time).
        accept_window: seconds the application waits for its client after each start (60).
        joint_limits: (7, 2) degrees, the controller's own limits (default the model's): a
            move beyond them is answered ``nak``.
        **faults: initial :class:`Faults` settings.

    Use as a context manager (``with FakeKstServer(env) as server: server.port``) or call
    :meth:`start` / :meth:`stop`.
    """

    def __init__(
        self,
        env: Any,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        override: float = 1.0,
        time_scale: float = 1.0,
        settle_time: float = 0.3,
        accept_window: float = kst.ACCEPT_WINDOW,
        joint_limits: Any = None,
        **faults: Any,
    ):
        if getattr(env, "state_dim", None) != 7:
            raise ValueError("env: expected a 7-joint IiwaPositioning")
        for name, value, upper in (
            ("override", override, 1.0),
            ("time_scale", time_scale, None),
            ("accept_window", accept_window, None),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
            if upper is not None and value > upper:
                raise ValueError(f"{name}: expected a number in (0, {upper:g}], got {value!r}")
        if not (isinstance(settle_time, (int, float)) and math.isfinite(settle_time) and settle_time >= 0):
            raise ValueError(f"settle_time: expected a number >= 0, got {settle_time!r}")
        limits = np.asarray(env.joint_limits if joint_limits is None else joint_limits, dtype=np.float64)
        if limits.shape != (7, 2) or not np.all(limits[:, 0] < limits[:, 1]):
            raise ValueError(f"joint_limits: expected (7, 2) rows [low, high] with low < high, got {limits!r}")
        self.env = env
        self.host = host
        self._requested_port = int(port)
        self.override = float(override)
        self.time_scale = float(time_scale)
        self.settle_time = float(settle_time)
        self.accept_window = float(accept_window)
        self.joint_limits = limits
        self.faults = Faults(**faults)
        self.commands: list[str] = []
        self.moves: list[tuple[np.ndarray, np.ndarray]] = []
        self.move_durations: list[float] = []
        self.lost: list[str] = []
        self.naks: list[str] = []
        self.errors: list[str] = []
        self.events: list[str] = []
        self.connections = 0
        self.applications = 0
        self.relative_velocity: float | None = None
        self.light = False
        self.joints = np.asarray(env.reset(), dtype=np.float64).copy()  # degrees
        # The move in progress: (joints before, after, wall-clock start, wall-clock seconds).
        self._motion: tuple[np.ndarray, np.ndarray, float, float] | None = None
        self._lock = threading.Lock()
        self._app: _Application | None = None
        self.port: int | None = None

    # ---------------------------------------------------------------- life cycle

    @property
    def state(self) -> str:
        """The application's state: ``"listening"`` (waiting for its client), ``"serving"``,
        ``"dead"`` (its client dropped: connections are accepted by the system, never
        answered), ``"ended"`` (after ``end``, a fatal ``TFtrans`` or the accept window: the
        port refuses), or ``"stopped"``."""
        return "stopped" if self._app is None else self._app.state

    def start(self) -> FakeKstServer:
        """Starts the application (binds, listens, waits for one client); returns self."""
        if self._app is not None:
            raise RuntimeError("FakeKstServer: already started (restart() starts the application again)")
        self._launch()
        return self

    def restart(self) -> FakeKstServer:
        """The operator restarts the application on the pendant: the current one ends (its
        connections are closed), a new one listens on the same port with a fresh accept window,
        a zero joint target, no relative velocity and the default tool. The arm keeps its pose."""
        self._shutdown(drain=False)
        self._launch()
        return self

    def stop(self) -> None:
        """Ends the application and closes everything. Idempotent. Lines the client already
        sent (e.g. its ``end``) are read first."""
        self._shutdown(drain=True)

    def __enter__(self) -> FakeKstServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def drop(self) -> None:
        """Cuts the current link now (a cable cut): the session is dead."""
        app = self._app
        if app is not None and app.state == "serving":
            self._go_dead(app, "link cut")

    def joint_targets(self) -> np.ndarray:
        """Every ``jp_`` target received, (K, 7) degrees."""
        with self._lock:
            lines = [c for c in self.commands if c.startswith("jp_")]
        return np.array([np.degrees(kst.parse_fields(c[3:], 7, "jp")) for c in lines]).reshape(-1, 7)

    def joints_now(self) -> np.ndarray:
        """The joints (7,) degrees the controller measures now: during a move they go from the
        start to the end of the move in its predicted time (all joints together), then stay."""
        with self._lock:
            motion, joints = self._motion, self.joints.copy()
        if motion is None:
            return joints
        before, after, started, seconds = motion
        fraction = 1.0 if seconds <= 0 else min(1.0, (time.monotonic() - started) / seconds)
        return before + fraction * (after - before)

    def _launch(self) -> None:
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self.host, self.port if self.port is not None else self._requested_port))
        listener.listen(16)  # connections beyond the first wait in the backlog, never accepted
        listener.settimeout(_POLL)
        self.port = listener.getsockname()[1]
        self.applications += 1
        app = _Application(self.applications, listener)
        self._event(app, "started")
        for target, name in ((self._reading_thread, "reader"), (self._main_thread, "main")):
            thread = threading.Thread(target=target, args=(app,), name=f"FakeKstServer:{self.port}:{name}", daemon=True)
            app.threads.append(thread)
        self._app = app
        for thread in app.threads:
            thread.start()

    def _shutdown(self, drain: bool) -> None:
        app, self._app = self._app, None
        if app is None:
            return
        app.draining.set()
        if drain:
            app.threads[0].join(timeout=2.0)  # the reader stops at the first quiet moment
        app.stopping.set()
        with app.cond:
            app.cond.notify_all()
        app.close_conn()
        app.close_listener()
        for thread in app.threads:
            thread.join(timeout=5.0)
        if app.state in ("listening", "serving", "dead"):
            app.state = "ended"

    def _event(self, app: _Application, message: str) -> None:
        with self._lock:
            self.events.append(f"application {app.number}: {message}")

    def _end(self, app: _Application, reason: str) -> None:
        """The application ends: both sockets close, the port refuses."""
        if app.state == "ended":
            return
        app.state = "ended"
        self._event(app, f"ended ({reason})")
        app.stopping.set()
        with app.cond:
            app.cond.notify_all()
        app.close_conn()
        app.close_listener()

    def _go_dead(self, app: _Application, reason: str, close: bool = True) -> None:
        """The session is used up: the listener stays open, nothing answers any more (the
        connection is closed too, unless ``close`` is False: a reading thread that died)."""
        if app.state != "serving":
            return
        app.state = "dead"
        self._event(app, f"no client any more ({reason}); the listening socket stays open, nothing answers")
        if close:
            app.close_conn()

    # ---------------------------------------------------------------- the reading thread

    def _reading_thread(self, app: _Application) -> None:
        deadline = time.monotonic() + self.accept_window
        while True:
            if app.draining.is_set() or app.stopping.is_set():
                return
            if time.monotonic() > deadline:
                self._end(app, f"no client within {self.accept_window:g} s")
                return
            listener = app.listener
            if listener is None:
                return
            try:
                conn, _ = listener.accept()
                break
            except TimeoutError:
                continue
            except OSError:
                return
        if app.draining.is_set() or app.stopping.is_set():
            conn.close()  # the application ended while the client came in
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        app.conn, app.state = conn, "serving"
        with self._lock:
            self.connections += 1
        self._event(app, "client connected")
        reader = LineReader(conn)
        while app.state == "serving":
            try:
                line = reader.read_line(_POLL)
            except ArmTimeout:
                if app.draining.is_set():
                    return
                continue
            except ArmConnectionError:
                self._go_dead(app, "the client closed the connection without 'end'")
                return
            except ArmError as exc:  # not ASCII (skipped, as nothing matches it) or overlong
                with self._lock:
                    self.errors.append(str(exc))
                if "not ASCII" in str(exc):
                    continue
                self._go_dead(app, "unreadable input")
                return
            self._on_line(app, line)

    def _on_line(self, app: _Application, line: str) -> None:
        if line == "":
            app.set_slot("")  # Scanner.nextLine gives "", which nothing matches
            return
        with self._lock:
            self.commands.append(line)
            count = len(self.commands)
        faults = self.faults
        if faults.silent_after is not None and count > faults.silent_after:
            return  # recorded, never answered
        app.set_slot(line)
        if line.startswith(kst.CMD_END):
            self._end(app, "end")
            return
        if line.startswith(kst.CMD_JOINT_TARGET):
            self._joint_target(app, line)
        elif line.startswith(kst.CMD_GET_JOINTS):
            joints = self.joints_now()
            self._reply(app, kst.format_fields(np.radians(joints)) + "\n")
            app.set_slot("")
        elif line.startswith((kst.CMD_BLUE_ON, kst.CMD_BLUE_OFF)):
            self.light = line.startswith(kst.CMD_BLUE_ON)
            self._reply(app, kst.ACK + "\n")
            app.set_slot("")
        elif _main_word(line) is None:
            with self._lock:
                self.errors.append(f"unknown command: {line!r}")  # neither thread answers it
        if app.state == "serving" and faults.drop_after is not None and count >= faults.drop_after:
            faults.drop_after = None
            self._go_dead(app, "link dropped (fault injection)")

    def _joint_target(self, app: _Application, line: str) -> None:
        if not line.startswith(kst.CMD_JOINT_TARGET + "_"):
            with self._lock:
                self.errors.append(f"unsupported command: {line!r}")
            return
        for j, token in enumerate(_tokens(line)[:7]):  # fewer than 7 numbers: the rest stay
            try:
                app.jpos[j] = _java_parse_double(token)
            except ValueError:
                with self._lock:
                    self.errors.append(f"jp_: {token!r} is not a number; the reading thread died")
                self._go_dead(app, "NumberFormatException in the reading thread", close=False)
                return
        self._reply(app, kst.ACK + "\n")
        app.set_slot("")

    # ---------------------------------------------------------------- the main thread

    def _main_thread(self, app: _Application) -> None:
        while True:
            with app.cond:
                while not app.stopping.is_set() and _main_word(app.slot) is None:
                    app.cond.wait(_POLL)
                if app.stopping.is_set():
                    return
                command, version = app.slot, app.slot_version
            try:
                final = self._run(app, command)
            except _ControllerFault as fault:
                with self._lock:
                    self.naks.append(f"{command}: {fault}")
                self._event(app, f"nak ({command}: {fault}); the default tool is attached again")
                self._stall(app)
                with app.cond:  # Java clears the command, then answers nak
                    self._clear(app, version)
                    self._reply(app, kst.NAK + "\n", stall=False)
                app.tool = np.zeros(6)
                continue
            if final is not None:
                self._finish(app, version, final)

    def _clear(self, app: _Application, version: int) -> None:
        """Clears the slot (holding ``app.cond``); a main-thread command stored since the one
        being answered was picked up is lost."""
        if app.slot_version != version and _main_word(app.slot) is not None:
            with self._lock:
                self.lost.append(app.slot)
        app.slot = ""
        app.slot_version += 1

    def _finish(self, app: _Application, version: int, text: str) -> None:
        """The final reply to a main-thread command, then the slot cleared. The Java server
        clears right after its reply; without ``Faults.race`` the two happen at once here
        (nothing the client sends can come between them), with it the main thread stalls
        ``race`` seconds in between, and a command arriving then is lost."""
        race = self.faults.race
        self._stall(app)
        with app.cond:
            self._reply(app, text, stall=False)
            if race <= 0:
                self._clear(app, version)
        if race > 0:
            app.stopping.wait(race)
            with app.cond:
                self._clear(app, version)

    def _run(self, app: _Application, command: str) -> str | None:
        """Executes a main-thread command; returns its final reply (None: no reply)."""
        word = _main_word(command)
        if word == kst.CMD_TOOL_FRAME:
            tokens = _tokens(command)
            if len(tokens) > 6:
                raise _ControllerFault("TFtrans: more than six numbers (index out of bounds)")
            try:
                values = [_java_parse_double(t) for t in tokens]
            except ValueError as exc:
                raise _ControllerFault(f"TFtrans: {exc}") from None
            if len(values) != 6:
                with app.cond:
                    app.slot = ""
                    self._reply(app, kst.NAK + "\n")
                with self._lock:
                    self.naks.append(f"{command}: not six numbers")
                self._end(app, "TFtrans without six numbers: could not attach the tool")
                return None
            app.tool = np.array(values)
            self._event(app, f"tool attached: {values}")
            return kst.ACK + "\n"
        if word == kst.CMD_PTP_JOINTS:
            if not self.faults.coalesce:
                self._reply(app, kst.ACK + "\n")
            if not self._move(app):
                return None
            return kst.ACK + "\n" + (kst.ACK + "\n" if self.faults.coalesce else "")
        if word == kst.CMD_REL_VEL:
            fields = command.split("_")
            try:
                app.rel_vel = _java_parse_double(fields[1])
            except (IndexError, ValueError):
                raise _ControllerFault(f"jRelVel: cannot read a number in {command!r}") from None
            self.relative_velocity = app.rel_vel
            return kst.ACK + "\n"
        # Eef_pos: the attached tool's frame in the base frame
        with self._lock:
            joints = self.joints.copy()
        pos, rot = self.env.flange_pose(joints)
        tool_rot = rot @ kst.abc_to_matrix(*app.tool[3:])
        return kst.format_fields([*(pos + rot @ app.tool[:3]), *kst.matrix_to_abc(tool_rot)]) + "\n"

    def _move(self, app: _Application) -> bool:
        """One point-to-point move to the stored target; False when the application stopped
        before it ended (or the move hangs by fault injection)."""
        target = np.degrees(app.jpos)
        if not 0.0 < app.rel_vel <= 1.0:
            raise _ControllerFault(f"setJointVelocityRel({app.rel_vel!r}): not in (0, 1]")
        limits = self.joint_limits
        outside = np.nonzero((target < limits[:, 0]) | (target > limits[:, 1]))[0]
        if outside.size:
            j = int(outside[0])
            raise _ControllerFault(
                f"joint {j + 1} target {target[j]:.4f} degrees beyond the limits [{limits[j, 0]:g}, {limits[j, 1]:g}]"
            )
        with self._lock:
            before = self.joints.copy()
        duration = kst.move_duration(before, target, app.rel_vel, self.override) + self.settle_time
        after = np.asarray(self.env.step(target), dtype=np.float64).copy()
        travel = self.time_scale * (duration - self.settle_time) + self.faults.move_time
        with self._lock:
            self._motion = (before, after, time.monotonic(), travel)
        # the arm finishes a move it started even when the application ends meanwhile
        stopped = app.stopping.wait(self.time_scale * duration + self.faults.move_time)
        with self._lock:
            self.joints, self._motion = after, None
            self.moves.append((before, target.copy()))
            self.move_durations.append(duration)
        if stopped:
            return False
        if self.faults.hang_moves:
            app.stopping.wait()
            return False
        return True

    # ---------------------------------------------------------------- replies

    def _stall(self, app: _Application) -> None:
        """``Faults.delay``: the server stalls before a reply."""
        if self.faults.delay > 0:
            app.stopping.wait(self.faults.delay)

    def _reply(self, app: _Application, text: str, stall: bool = True) -> None:
        """Writes ``text`` to the client (after the ``delay`` stall); nothing when it is gone
        (as the Java server's ``sendCommand``, which only prints the exception)."""
        faults = self.faults
        if stall:
            self._stall(app)
        data = text.encode("ascii")
        with app.write_lock:
            conn = app.conn
            if conn is None or app.state != "serving":
                return
            try:
                if faults.split:
                    for i in range(0, len(data), faults.split):
                        conn.sendall(data[i : i + faults.split])
                        time.sleep(faults.split_pause)
                else:
                    conn.sendall(data)
            except OSError:
                pass
