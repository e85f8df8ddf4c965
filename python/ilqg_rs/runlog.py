"""An append-only run log: a learning run that loses nothing when the process or the link dies.

Every completed rollout is appended as it ends, and the learner's whole state after each
update, as one JSON document per line, flushed and synced to disk. ``ilqg_rs.learn(env,
learner, log=path)`` writes it and, when ``path`` already holds a run, resumes from it: the
learner takes its last logged state, the completed iterations become the history's rows, and
the rollouts of the iteration in progress are reused, not repeated (the noise of a batch comes
from the learner's seeded stream, so the remaining rollouts get the same noise as before).

A log resumes only the run that wrote it. Its first record holds the environment's identity
(:func:`environment_identity`: target, target points, mode, model file digest, ``x0``, tool
offsets, ...), the run's settings (``v``, ``alpha``, horizon, batch size, seed, ...) and the
learner's configuration; a call whose environment, settings or learner differ in anything is
refused before any rollout or move, with a ``ValueError`` naming what differs.

Records (``kind``):

* ``start``: the format version, the environment's identity, the run's settings, the learner's
  initial state, the start distance;
* ``rollout``: ``phase`` (``"batch"``, ``"candidate"``, ``"secant"``, ``"evaluation"`` or
  ``"confirmation"``), ``iteration``, ``index``, and the rollout's ``states (T+1, n)``,
  ``actions (T, m)``, ``distances (T+1,)``, ``tool_points (T+1, P, 3)`` or null,
  ``motion_time`` (its seconds of motion, counted again when a resumed run reuses it) or null;
* ``told``: the learner's state after ``tell`` (line search candidates pending);
* ``update``: the learner's state after the iteration and the history row;
* ``arm``: a note from an arm's client (where the arm stopped when its link failed); resuming
  skips it.

Every record is checked when the log is read (its fields, their shapes, the order of the
iterations, no rollout twice): anything else is a ``ValueError`` naming the line. A torn last
line (the process died, or the disk filled, while writing it) is ignored when reading and
removed when a run opens the log to write (with a :class:`RunLogRepaired` warning). A run holds
an advisory lock on the log while it writes (``flock``, on POSIX systems): a second run on the
same log fails at once with :class:`RunLogLocked`.

:class:`Recorder` is the side of ``learn`` that writes and replays the log.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import warnings
from typing import Any, cast

import numpy as np

from ilqg_rs import _core
from ilqg_rs._json import from_json, json_default, plain, to_json
from ilqg_rs.environment import Environment, has_batched_rollouts, joint_limits, motion_time, reports_tool_points
from ilqg_rs.trajectories import Trajectories, run_rollouts

try:
    import fcntl
except ImportError:  # pragma: no cover (Windows: runs are not locked)
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "FORMAT_VERSION",
    "Recorder",
    "RunLog",
    "RunLogLocked",
    "RunLogRepaired",
    "check_log",
    "environment_identity",
]

FORMAT_VERSION = 2

_PHASES = ("batch", "candidate", "secant", "evaluation", "confirmation")
_KINDS = ("start", "rollout", "told", "update", "arm")
#: How many differences a refusal lists.
_SHOWN_DIFFERENCES = 8


class RunLogLocked(RuntimeError):
    """Another run (another process, or another ``learn`` call) is writing this log."""


class RunLogRepaired(UserWarning):
    """A torn last line was removed from a run log before the run resumed."""


def environment_identity(env: object) -> dict[str, Any]:
    """What identifies ``env`` in a run log, as plain values.

    ``env.identity()`` when the environment has it (``IiwaPositioning`` and ``KstArm`` do: a
    dict of plain values); otherwise what the environment protocol exposes: the type, the
    sizes, the joint limits and which optional parts it has.

    Raises:
        TypeError: ``identity()`` returned something other than a dict.
    """
    identity = getattr(env, "identity", None)
    if callable(identity):
        value = identity()
        if not isinstance(value, dict):
            raise TypeError(f"env.identity(): expected a dict of plain values, got {type(value).__name__}")
        return plain(value)
    limits = joint_limits(env)
    kind = type(env)
    return {
        "environment": f"{kind.__module__}.{kind.__qualname__}",
        "state_dim": int(env.state_dim),  # type: ignore[attr-defined]
        "action_dim": int(env.action_dim),  # type: ignore[attr-defined]
        "joint_limits": None if limits is None else plain(limits),
        "tool_points": reports_tool_points(env),
        "batched_rollouts": has_batched_rollouts(env),
    }


def _canonical(value: Any) -> str:
    return json.dumps(to_json(value), sort_keys=True, default=json_default)


def _differences(prefix: str, logged: Any, current: Any) -> list[str]:
    """``name: logged X, now Y`` for each leaf that differs (dicts compared key by key)."""
    if isinstance(logged, dict) and isinstance(current, dict):
        found: list[str] = []
        for key in sorted(set(logged) | set(current), key=str):
            name = f"{prefix}{key}"
            if key not in logged:
                found.append(f"{name}: not in the log, now {_short(current[key])}")
            elif key not in current:
                found.append(f"{name}: logged {_short(logged[key])}, not given now")
            else:
                found.extend(_differences(name + ".", logged[key], current[key]))
        return found
    if _canonical(logged) == _canonical(current):
        return []
    return [f"{prefix.rstrip('.')}: logged {_short(logged)}, now {_short(current)}"]


def _short(value: Any, limit: int = 80) -> str:
    text = _canonical(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _NotARecord(ValueError):
    """Internal: the reason a record is not a run-log record."""


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _require(condition: bool, reason: str) -> None:
    if not condition:
        raise _NotARecord(reason)


def _array(record: dict[str, Any], name: str, shape: tuple[int | None, ...]) -> None:
    value: Any = record.get(name)
    _require(isinstance(value, np.ndarray), f"'{name}' is not an array")
    ok = value.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, value.shape, strict=False))
    expected = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    _require(ok, f"'{name}' has shape {value.shape}, expected {expected}")


class _Checker:
    """Checks each record against the run's start record and the records before it."""

    def __init__(self) -> None:
        self.start: dict[str, Any] | None = None
        self.completed = 0  # iterations with an update record
        self.seen: set[tuple[int, str, int]] = set()
        self.told: set[int] = set()
        self.horizon = self.n = self.m = self.n_samples = 0

    def check(self, record: Any) -> None:
        _require(isinstance(record, dict), "not a JSON object")
        kind = record.get("kind")
        _require(kind in _KINDS, f"unknown kind {kind!r}")
        if self.start is None:
            _require(kind == "start", f"the first record is a {kind!r} record, not 'start'")
            self._start(record)
            return
        _require(kind != "start", "a second 'start' record")
        if kind == "arm":
            _require(isinstance(record.get("event"), str), "'event' is not a string")
            return
        iteration = record.get("iteration")
        expected = self.completed + 1
        _require(_is_int(iteration), "'iteration' is not an integer")
        _require(iteration == expected, f"iteration {iteration} where iteration {expected} is in progress")
        if kind == "rollout":
            self._rollout(record, iteration)
        elif kind == "told":
            _require(iteration not in self.told, f"a second 'told' record for iteration {iteration}")
            batch = {index for (it, phase, index) in self.seen if it == iteration and phase == "batch"}
            # A learner that reuses samples asks for batches of 2..n_samples rollouts.
            _require(
                len(batch) >= 2 and batch == set(range(len(batch))),
                f"'told' for iteration {iteration} before its batch rollouts 0, 1, ... (got {sorted(batch)})",
            )
            _require(isinstance(record.get("update"), dict), "'update' is not an object")
            _require(isinstance(record.get("learner"), dict), "'learner' is not an object")
            self.told.add(iteration)
        else:  # update
            row = record.get("row")
            _require(isinstance(row, dict), "'row' is not an object")
            _require(row.get("iteration") == iteration, "the row's iteration differs from the record's")
            _require(_is_int(row.get("total_rollouts")), "the row's 'total_rollouts' is not an integer")
            distance = row.get("distance")
            _require(isinstance(distance, numbers.Real) and not isinstance(distance, bool), "the row's 'distance'")
            _require(isinstance(record.get("learner"), dict), "'learner' is not an object")
            self.completed += 1

    def _start(self, record: dict[str, Any]) -> None:
        version = record.get("version")
        _require(
            version != 1,
            "written by an older ilqg_rs (run-log format 1), which did not record the environment, so the "
            "run cannot be checked against this one: start a new log",
        )
        _require(version == FORMAT_VERSION, f"format {version!r}, expected {FORMAT_VERSION}")
        for name in ("identity", "settings", "learner"):
            _require(isinstance(record.get(name), dict), f"'{name}' is not an object")
        distance = record.get("initial_distance")
        _require(
            isinstance(distance, numbers.Real) and not isinstance(distance, bool) and math.isfinite(distance),
            "'initial_distance' is not a finite number",
        )
        config = record["learner"].get("config")
        _require(isinstance(config, dict), "the learner state has no 'config'")
        horizon, x0, u0, n_samples = (cast(Any, config.get(k)) for k in ("horizon", "x0", "u0", "n_samples"))
        _require(_is_int(horizon) and horizon >= 1, "the learner's horizon")
        _require(_is_int(n_samples) and n_samples >= 1, "the learner's n_samples")
        _require(isinstance(x0, list) and isinstance(u0, list), "the learner's x0 and u0")
        self.start = record
        self.horizon, self.n, self.m, self.n_samples = horizon, len(x0), len(u0), n_samples

    def _rollout(self, record: dict[str, Any], iteration: int) -> None:
        phase: Any = record.get("phase")
        index: Any = record.get("index")
        _require(phase in _PHASES, f"unknown phase {phase!r}")
        _require(_is_int(index) and index >= 0, "'index' is not an integer >= 0")
        key = (iteration, phase, index)
        _require(key not in self.seen, f"the {phase} rollout {index} of iteration {iteration} a second time")
        if phase == "batch":
            _require(index < self.n_samples, f"batch rollout {index} of a batch of {self.n_samples}")
            _require(iteration not in self.told, "a batch rollout after 'told'")
        T = self.horizon
        _array(record, "states", (T + 1, self.n))
        _array(record, "actions", (T, self.m))
        _array(record, "distances", (T + 1,))
        if record.get("tool_points") is not None:
            _array(record, "tool_points", (T + 1, None, 3))
        seconds = record.get("motion_time")
        _require(
            seconds is None or (isinstance(seconds, float | int) and math.isfinite(seconds) and seconds >= 0),
            "'motion_time' is not a number of seconds >= 0",
        )
        self.seen.add(key)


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
        #: The line number (from 1) of each record.
        self.line_numbers: list[int] = []
        #: Bytes of a torn last line (ignored; removed when opened to write).
        self.torn = 0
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
        lines = data.split(b"\n")
        checker = _Checker()
        good = 0
        for number, raw in enumerate(lines, start=1):
            last = number == len(lines)  # after the final newline: empty, or a torn fragment
            if raw.strip():
                try:
                    record = from_json(json.loads(raw.decode("utf-8")))
                except (ValueError, TypeError, KeyError) as exc:
                    if last:
                        return good  # the last line was being written when the run stopped
                    if isinstance(exc, json.JSONDecodeError | UnicodeDecodeError):
                        raise ValueError(f"log: {self.path!r} line {number} is not JSON") from None
                    raise ValueError(
                        f"log: {self.path!r} line {number} is not a run log record (an array does not decode)"
                    ) from None
                try:
                    checker.check(record)
                except _NotARecord as exc:
                    if last and not isinstance(record, dict):
                        return good
                    raise ValueError(
                        f"log: {self.path!r} line {number} is not an ilqg_rs run log record "
                        f"(format {FORMAT_VERSION}): {exc}"
                    ) from None
                self.records.append(record)
                self.line_numbers.append(number)
            good += len(raw) + (0 if last else 1)
        return good

    @property
    def start(self) -> dict[str, Any] | None:
        """The ``start`` record, or None for an empty log."""
        return self.records[0] if self.records else None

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
            _differences("", start["identity"], identity)
            + _differences("settings.", start["settings"], settings)
            + _differences("learner.", start["learner"]["config"], learner_config)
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
        self._handle.write(line.encode("utf-8") + b"\n")
        self._handle.flush()
        os.fsync(self._handle.fileno())
        self.records.append(record)
        self.line_numbers.append(self.line_numbers[-1] + 1 if self.line_numbers else 1)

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


class Recorder:
    """Runs the rollouts of ``learn`` and, with a run log, writes and replays them.

    Without a log it only runs rollouts. With one, it locks the log and checks it on creation
    (before anything moves: ``learn`` makes it before the first ``reset``), restores the learner
    and the finished rows, hands back logged rollouts instead of running them again, and appends
    each new rollout as it ends (one at a time on an environment without a batched
    ``rollouts``, so a crash loses at most the rollout in progress). :meth:`begin` writes a new
    log's ``start`` record. Use it as a context manager (or call :meth:`close`): the lock is
    held until then.

    Args:
        env: the environment the rollouts run in.
        learner: the learner of the run; resuming sets its state to the last logged one.
        path: the run log, or None for no log; or a :class:`RunLog` opened to write (its lock
            held by the caller, who closes it: the command line holds it for the whole session).
        settings: written to a new log's ``start`` record, with the environment's identity;
            compared with a logged run's.

    Raises:
        ValueError: ``path`` is not a run log, or holds another run.
        RunLogLocked: another run is writing ``path``.
    """

    def __init__(
        self,
        env: Environment,
        learner: _core.Learner,
        path: str | os.PathLike[str] | RunLog | None,
        settings: dict[str, Any],
    ):
        self.env, self.learner = env, learner
        #: The rows of the iterations completed in the log (empty for a new run).
        self.rows: list[dict[str, Any]] = []
        self.log: RunLog | None = None
        self.logged: dict[tuple[int, str, int], Trajectories] = {}
        #: Seconds of motion of each logged rollout, and of those reused in this process.
        self.logged_motion: dict[tuple[int, str, int], float] = {}
        self.motion_credit = 0.0
        self.told_states: dict[int, tuple[dict[str, Any], dict[str, Any]]] = {}
        self._settings = settings
        self._owned = not isinstance(path, RunLog)
        if path is None:
            return
        if isinstance(path, RunLog):
            if path._handle is None:
                raise ValueError(f"log: {path.path!r} is open to read only; a run needs RunLog(path, write=True)")
            log = path
        else:
            log = RunLog(path, write=True)
        try:
            if log.records:
                log.check(environment_identity(env), settings, learner.__getstate__()["config"])
                self._resume(log)
        except BaseException:
            if self._owned:
                log.close()
            raise
        self.log = log

    def begin(self, initial_distance: float) -> None:
        """Writes the ``start`` record of a new log (the environment's identity, the settings,
        ``initial_distance`` and the learner's initial state); nothing for a resumed run or
        without a log."""
        if self.log is None or self.log.records:
            return
        self.log.append(
            {
                "kind": "start",
                "version": FORMAT_VERSION,
                "identity": environment_identity(self.env),
                "settings": self._settings,
                "initial_distance": initial_distance,
                "learner": self.learner.__getstate__(),
            }
        )

    def close(self) -> None:
        """Releases the run log's lock (of a log it opened). Idempotent."""
        if self.log is not None and self._owned:
            self.log.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _resume(self, log: RunLog) -> None:
        """Takes the completed rows, the rollouts of the iteration in progress and the
        learner's last state from ``log``."""
        start = log.records[0]
        state, state_line = start["learner"], log.line_numbers[0]
        for record, number in zip(log.records[1:], log.line_numbers[1:], strict=True):
            kind = record["kind"]
            if kind == "update":
                self.rows.append(record["row"])
                state, state_line = record["learner"], number
                self.logged.clear()
                self.told_states.clear()
            elif kind == "told":
                self.told_states[record["iteration"]] = (record["learner"], record["update"])
            elif kind == "rollout":
                key = (record["iteration"], record["phase"], record["index"])
                self.logged_motion[key] = record.get("motion_time") or 0.0
                self.logged[key] = Trajectories(
                    states=record["states"][None],
                    actions=record["actions"][None],
                    distances=record["distances"][None],
                    tool_points=None if record["tool_points"] is None else record["tool_points"][None],
                )
        try:
            self.learner.__setstate__(state)
        except (ValueError, TypeError, KeyError) as exc:
            raise ValueError(f"log: {log.path!r} line {state_line}: not a learner state: {exc}") from None

    def run(
        self, controller: _core.LinearGaussian, noise: np.ndarray, iteration: int, phase: str, first: int = 0
    ) -> Trajectories:
        """The rollouts of ``noise (N, T, m)`` (indices ``first, first+1, ...``), logged ones
        reused."""
        if self.log is None:
            return run_rollouts(self.env, controller, noise)
        parts: list[Trajectories | None] = [self.logged.get((iteration, phase, first + i)) for i in range(len(noise))]
        missing = [i for i, part in enumerate(parts) if part is None]
        self.motion_credit += sum(
            self.logged_motion.get((iteration, phase, first + i), 0.0)
            for i, part in enumerate(parts)
            if part is not None
        )
        # A batched environment runs what is missing at once; otherwise one rollout at a time,
        # each logged as it ends.
        chunks = [missing] if has_batched_rollouts(self.env) and missing else [[i] for i in missing]
        for chunk in chunks:
            clock = motion_time(self.env)
            fresh = run_rollouts(self.env, controller, noise[chunk])
            after = motion_time(self.env)
            # Each rollout's share of the motion, so that a resumed run counts it again.
            share = None if clock is None or after is None else (after - clock) / len(chunk)
            for j, i in enumerate(chunk):
                part = fresh.select(j)
                parts[i] = part
                self._append_rollout(iteration, phase, first + i, part, share)
        return Trajectories.concatenate([part for part in parts if part is not None])

    def _append_rollout(
        self, iteration: int, phase: str, index: int, traj: Trajectories, seconds: float | None
    ) -> None:
        assert self.log is not None
        self.log.append(
            {
                "kind": "rollout",
                "phase": phase,
                "iteration": iteration,
                "index": index,
                "states": traj.states[0],
                "actions": traj.actions[0],
                "distances": traj.distances[0],
                "tool_points": None if traj.tool_points is None else traj.tool_points[0],
                "motion_time": seconds,
            }
        )

    def told(self, iteration: int) -> tuple[Trajectories, Any] | None:
        """``(batch, update)`` when the log has this iteration past ``tell``, else None: the
        learner then takes the logged state after ``tell``."""
        told = self.told_states.get(iteration)
        if told is None or self.log is None:
            return None
        state, update = told
        n_samples = sum(1 for key in self.logged if key[:2] == (iteration, "batch"))
        self.motion_credit += sum(self.logged_motion.get((iteration, "batch", i), 0.0) for i in range(n_samples))
        batch = Trajectories.concatenate([self.logged[(iteration, "batch", i)] for i in range(n_samples)])
        try:
            self.learner.__setstate__(state)
        except (ValueError, TypeError, KeyError) as exc:
            raise ValueError(f"log: {self.log.path!r}: the 'told' state of iteration {iteration}: {exc}") from None
        return batch, _LoggedUpdate(update)

    def record_told(self, iteration: int, update: _core.Update) -> None:
        """Logs the learner's state after ``tell`` (the candidates are still to be run)."""
        if self.log is not None:
            self.log.append(
                {
                    "kind": "told",
                    "iteration": iteration,
                    "update": update.to_dict(),
                    "learner": self.learner.__getstate__(),
                }
            )

    def record_update(self, iteration: int, row: dict[str, Any]) -> None:
        """Logs the iteration's row and the learner's state after it."""
        if self.log is not None:
            self.log.append(
                {"kind": "update", "iteration": iteration, "row": row, "learner": self.learner.__getstate__()}
            )
            self.logged.clear()


class _LoggedUpdate:
    """The ``tell`` update of an iteration resumed after ``tell``, from its logged fields."""

    def __init__(self, fields: dict[str, Any]):
        self.__dict__.update(fields)
