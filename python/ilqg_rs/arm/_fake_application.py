"""One start of the fake KST server application (:class:`~ilqg_rs.arm.fake.FakeKstServer`): its
sockets, threads and state, and how the Java server reads a command's words and numbers."""

from __future__ import annotations

import contextlib
import re
import socket
import threading

import numpy as np

from ilqg_rs.arm import protocol as kst

#: A number as Java's ``Double.parseDouble`` reads it (decimal forms; surrounding blanks allowed).
_JAVA_DOUBLE = re.compile(r"\s*[+-]?(NaN|Infinity|(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?[fFdD]?)\s*")


def _java_parse_double(token: str) -> float:
    """``Double.parseDouble``: a ``ValueError`` (Java's ``NumberFormatException``) otherwise."""
    if not _JAVA_DOUBLE.fullmatch(token):
        raise ValueError(f"not a Java double: {token!r}")
    text = token.strip().rstrip("fFdD")
    return float(text.replace("Infinity", "inf"))


def _tokens(command: str) -> list[str]:
    """The fields after the word, as ``java.util.StringTokenizer(command, "_")`` gives them."""
    return [t for t in command.split("_")[1:] if t]


def _main_word(command: str) -> str | None:
    """The main thread's word ``command`` is, as the Java main loop matches it, or None."""
    for word in (kst.CMD_TOOL_FRAME, kst.CMD_PTP_JOINTS, kst.CMD_REL_VEL):
        if command.startswith(word):
            return word
    return kst.CMD_GET_EEF if command == kst.CMD_GET_EEF else None


class _Application:
    """One start of the server application: its sockets, threads and state."""

    def __init__(self, number: int, listener: socket.socket):
        self.number = number
        self.listener: socket.socket | None = listener
        self.conn: socket.socket | None = None
        self.state = "listening"  # listening | serving | dead | ended
        self.cond = threading.Condition()
        self.slot = ""  # the shared command (Java's daCommand)
        self.slot_version = 0
        self.jpos = np.zeros(7)  # the stored joint target, radians
        self.rel_vel = 0.0  # Java's static double starts at 0
        self.tool = np.zeros(6)  # the attached tool: x, y, z mm, a, b, c rad (default: the flange)
        self.draining = threading.Event()  # stop at the first quiet moment
        self.stopping = threading.Event()  # stop now
        self.write_lock = threading.Lock()
        self.threads: list[threading.Thread] = []

    def set_slot(self, value: str) -> None:
        with self.cond:
            self.slot = value
            self.slot_version += 1
            self.cond.notify_all()

    def close_conn(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()

    def close_listener(self) -> None:
        listener, self.listener = self.listener, None
        if listener is not None:
            listener.close()
