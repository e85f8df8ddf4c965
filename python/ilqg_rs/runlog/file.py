"""The run log's file: its records read and checked on opening, appended durably, and the
advisory lock of the run that writes it."""

from __future__ import annotations

import json
import os
import warnings
from typing import Any

import numpy as np

from ilqg_rs import _core
from ilqg_rs._json import from_json, json_default, to_json
from ilqg_rs._jsonl import lines
from ilqg_rs.history import Row
from ilqg_rs.runlog.records import (
    FORMAT_VERSION,
    NotARecord,
    RecordChecker,
    differences,
    environment_identity,
    seal,
    unseal,
)

try:
    import fcntl
except ImportError:  # pragma: no cover (Windows: runs are not locked)
    fcntl = None  # type: ignore[assignment]

__all__ = ["RunLog", "RunLogLocked", "RunLogRepaired", "check_log"]

#: How many differences a refusal lists.
_SHOWN_DIFFERENCES = 8


class RunLogLocked(RuntimeError):
    """Another run (another process, or another ``learn`` call) is writing this log."""


class RunLogRepaired(UserWarning):
    """A torn last line was removed from a run log before the run resumed."""


class RunLog:
    """The records of ``path`` (read and checked on opening) and an appender for new ones.

    Args:
        path: the log file (it need not exist).
        write: open it to write: the file is created if needed, locked against other writers
            (until :meth:`close`), and a torn last line is removed (:class:`RunLogRepaired`
            warning). False: read only; a torn last line is ignored (:attr:`torn` bytes).

    Raises:
        ValueError: ``path`` holds something that is not a run log (naming the line).
        RunLogLocked: ``write=True`` and another run holds the lock.
    """

    def __init__(self, path: str | os.PathLike[str], *, write: bool = False):
        self.path = os.fspath(path)
        #: The records, in order.
        self.records: list[dict[str, Any]] = []
        # The rows of the update records, as their check read them.
        self._rows: list[Row] = []
        #: The line number (from 1) of each record.
        self.line_numbers: list[int] = []
        #: Bytes of a torn last line (ignored; removed when opened to write).
        self.torn = 0
        #: Whether the records carry checksums (all of a log's records do, or none).
        self.sealed = True
        self._handle: Any = None
        if write:
            handle = open(self.path, "a+b")  # noqa: SIM115 (held open, with the lock, until close())
            try:
                _lock(handle, self.path)
                handle.seek(0)
                data = handle.read()
                good = self._parse(data)
                if good < len(data):
                    handle.truncate(good)
                    handle.flush()
                    os.fsync(handle.fileno())
                    warnings.warn(
                        f"log: {self.path!r}: removed a torn last line ({len(data) - good} bytes; the run stopped "
                        "while writing it)",
                        RunLogRepaired,
                        stacklevel=3,
                    )
                elif data and not data.endswith(b"\n"):
                    handle.write(b"\n")  # a complete last record without its newline
                    handle.flush()
                    os.fsync(handle.fileno())
            except BaseException:
                handle.close()
                raise
            self._handle = handle
        elif os.path.exists(self.path):
            with open(self.path, "rb") as reader:
                data = reader.read()
            self.torn = len(data) - self._parse(data)

    def _parse(self, data: bytes) -> int:
        """Reads and checks the records of ``data``; returns the length of its good part (all
        of it, or up to the torn last line)."""
        checker = RecordChecker()
        self._rows = checker.rows
        good = 0
        self.sealed = True  # a new log's records carry checksums
        for line in lines(data):
            if not line.blank and not self._read_record(line, checker):
                return good  # the last line was being written when the run stopped
            good = line.end
        return good

    def _read_record(self, line: Any, checker: RecordChecker) -> bool:
        """Checks and keeps the record on ``line``; False for a torn last line, a ValueError
        for anything else that is not a record of this log."""
        where = f"log: {self.path!r} line {line.number}"
        body, intact = unseal(line.text.rstrip(b"\r"))
        if intact is False:
            if line.last:
                return False
            raise ValueError(
                f"{where} does not match its checksum: the file was changed or damaged after it was "
                "written, and cannot be resumed (restore it, or use another log)"
            )
        try:
            record = from_json(json.loads(body.decode("utf-8")))
        except RecursionError:
            raise ValueError(f"{where} is not a run log record (JSON nested too deeply)") from None
        except (ValueError, TypeError, KeyError) as exc:
            if line.last:
                return False
            if isinstance(exc, json.JSONDecodeError | UnicodeDecodeError):
                raise ValueError(f"{where} is not JSON") from None
            raise ValueError(f"{where} is not a run log record (an array does not decode: {exc})") from None
        try:
            checker.check(record)
        except NotARecord as exc:
            if line.last and not isinstance(record, dict):
                return False
            raise ValueError(f"{where} is not an ilqg_rs run log record (format {FORMAT_VERSION}): {exc}") from None
        if not self.records:
            self.sealed = intact is True  # logs written before checksums have none
        elif self.sealed != (intact is True):
            if line.last:
                return False
            raise ValueError(
                f"{where} {'has no' if self.sealed else 'has a'} checksum, unlike the log's first record: "
                "the file was changed after it was written"
            )
        self.records.append(record)
        self.line_numbers.append(line.number)
        return True

    @property
    def start(self) -> dict[str, Any] | None:
        """The ``start`` record, or None for an empty log."""
        return self.records[0] if self.records else None

    @property
    def writable(self) -> bool:
        """Whether the log is open to write (and this process holds its lock)."""
        return self._handle is not None

    @property
    def x0(self) -> np.ndarray | None:
        """The logged run's start state (the learner's ``x0``), or None for an empty log."""
        start = self.start
        return None if start is None else np.asarray(start["learner"]["config"]["x0"], dtype=np.float64)

    @property
    def rows(self) -> list[Row]:
        """The rows of the iterations the log completed, in order."""
        return list(self._rows)

    @property
    def completed_iterations(self) -> int:
        """How many iterations the log completed."""
        return len(self._rows)

    @property
    def last_state(self) -> dict[str, Any] | None:
        """The learner's state after the last completed iteration (its initial state when none
        is), or None for an empty log: what a resumed run starts from."""
        found = self.last("update")
        if found is not None:
            return found[1]["learner"]
        return None if self.start is None else self.start["learner"]

    def check(self, identity: dict[str, Any], settings: dict[str, Any], learner_config: dict[str, Any]) -> None:
        """Refuses a run whose environment identity, settings or learner configuration differ
        from the logged run's.

        Raises:
            ValueError: naming each difference (``target: logged [...], now [...]``).
        """
        start = self.start
        if start is None:
            return
        found = (
            differences("", start["identity"], identity)
            + differences("settings.", start["settings"], settings)
            + differences("learner.", start["learner"]["config"], learner_config)
        )
        if found:
            more = len(found) - _SHOWN_DIFFERENCES
            listed = "; ".join(found[:_SHOWN_DIFFERENCES]) + (f"; and {more} more" if more > 0 else "")
            raise ValueError(
                f"log: {self.path!r} holds another run, so it was not resumed and nothing ran: {listed}. Use "
                "another log file, or the environment and settings it was written with"
            )

    def is_locked(self) -> bool:
        """Whether another run is writing this log now (it holds the lock)."""
        return self._handle is None and _is_locked(self.path)

    def append(self, record: dict[str, Any]) -> None:
        """Writes one record and makes it durable before returning (the log must be open to
        write)."""
        if self._handle is None:
            raise RuntimeError(f"log: {self.path!r} is open to read only (RunLog(path, write=True) writes)")
        line = json.dumps(to_json(record), default=json_default)
        if self.sealed or not self.records:
            line = seal(line)
        self._handle.write(line.encode("utf-8") + b"\n")
        self._handle.flush()
        os.fsync(self._handle.fileno())
        self.records.append(record)
        self.line_numbers.append(self.line_numbers[-1] + 1 if self.line_numbers else 1)
        if record["kind"] == "update":
            self._rows.append(Row.from_dict(record["row"]))

    def close(self) -> None:
        """Releases the lock and closes the file (a log opened to write). Idempotent."""
        handle, self._handle = self._handle, None
        if handle is not None:
            handle.close()  # closing the file releases its flock

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def last(self, kind: str) -> tuple[int, dict[str, Any]] | None:
        """The position and record of the last record of ``kind``, or None."""
        for position in range(len(self.records) - 1, -1, -1):
            if self.records[position]["kind"] == kind:
                return position, self.records[position]
        return None


def _lock(handle: Any, path: str) -> None:
    """An exclusive advisory lock on the open file ``handle``, or :class:`RunLogLocked`."""
    if fcntl is None:  # pragma: no cover
        return
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise RunLogLocked(
            f"log: {path!r} is being written by another run (it holds the file's lock); wait for it to finish, "
            "or use another log file"
        ) from None


def _is_locked(path: str) -> bool:
    """Whether another run holds the lock of ``path`` (the lock is taken and released)."""
    if fcntl is None or not os.path.exists(path):  # pragma: no cover (no fcntl)
        return False
    with open(path, "rb") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(handle.fileno(), fcntl.LOCK_UN)
    return False


def check_log(
    path: str | os.PathLike[str] | None, env: object, learner: _core.Learner, settings: dict[str, Any]
) -> RunLog | None:
    """Checks, without writing, that ``path`` can take this run: not written by another run
    at the moment, and empty or holding a run of the same environment, settings and learner.
    Nothing moves: ``learn`` calls it before the first ``reset``, the command line before the
    first move. Returns the log read (None without a path).

    Raises:
        ValueError: ``path`` is not a run log, or holds another run (naming what differs).
        RunLogLocked: another run is writing ``path``.
    """
    if path is None:
        return None
    log = RunLog(path)
    if log.is_locked():
        raise RunLogLocked(
            f"log: {log.path!r} is being written by another run (it holds the file's lock); wait for it to "
            "finish, or use another log file"
        )
    log.check(environment_identity(env), settings, learner.__getstate__()["config"])
    return log
