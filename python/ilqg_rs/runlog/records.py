"""The run log's records: their format, their checksums and their checks, and the identity of
the environment a log was written for."""

from __future__ import annotations

import json
import numbers
import re
import zlib
from typing import Any, cast

import numpy as np

from ilqg_rs._json import json_default, plain, to_json
from ilqg_rs.environment import has_batched_rollouts, joint_limits, reports_tool_points
from ilqg_rs.history import Row

__all__ = ["FORMAT_VERSION", "NotARecord", "RecordChecker", "differences", "environment_identity", "seal", "unseal"]

FORMAT_VERSION = 2

_PHASES = ("batch", "candidate", "secant", "evaluation", "confirmation")
_KINDS = ("start", "rollout", "told", "update", "arm")
#: The largest magnitude a logged number may have: what the learner accepts (its fits square
#: the data, and the squares of larger numbers overflow float64).
_BOUND = 1e150
#: A record's checksum, the last member of its line: CRC-32 of the line without it.
_SEAL = re.compile(rb', "crc32": "([0-9a-f]{8})"\}$')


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


def differences(prefix: str, logged: Any, current: Any) -> list[str]:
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
                found.extend(differences(name + ".", logged[key], current[key]))
        return found
    if _canonical(logged) == _canonical(current):
        return []
    return [f"{prefix.rstrip('.')}: logged {_short(logged)}, now {_short(current)}"]


def _short(value: Any, limit: int = 80) -> str:
    text = _canonical(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class NotARecord(ValueError):
    """Internal: the reason a record is not a run-log record."""


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _require(condition: bool, reason: str) -> None:
    if not condition:
        raise NotARecord(reason)


def _number(value: Any, low: float = -_BOUND, high: float = _BOUND) -> bool:
    """A real number (not a bool) in ``[low, high]`` (so finite)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and low <= float(value) <= high


def _array(record: dict[str, Any], name: str, shape: tuple[int | None, ...], low: float = -_BOUND) -> None:
    value: Any = record.get(name)
    _require(isinstance(value, np.ndarray), f"'{name}' is not an array")
    ok = value.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, value.shape, strict=False))
    expected = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    _require(ok, f"'{name}' has shape {value.shape}, expected {expected}")
    _require(bool(np.all(np.isfinite(value))), f"'{name}' holds NaN or Inf")
    _require(
        bool(np.all((value >= low) & (value <= _BOUND))),
        f"'{name}' holds a number outside [{low:g}, {_BOUND:g}]",
    )


def seal(body: str) -> str:
    """The record's JSON text ``body`` with its checksum as its last member."""
    return f'{body[:-1]}, "crc32": "{zlib.crc32(body.encode("utf-8")):08x}"}}'


def unseal(raw: bytes) -> tuple[bytes, bool | None]:
    """A line's record text without its checksum, and whether the checksum holds (None: the
    line has none)."""
    found = _SEAL.search(raw)
    if found is None:
        return raw, None
    body = raw[: found.start()] + b"}"
    return body, zlib.crc32(body) == int(found.group(1), 16)


class RecordChecker:
    """Checks each record against the run's start record and the records before it."""

    def __init__(self) -> None:
        self.start: dict[str, Any] | None = None
        self.rows: list[Row] = []  # of the iterations with an update record, checked
        self.seen: set[tuple[int, str, int]] = set()
        self.told: set[int] = set()
        self.horizon = self.n = self.m = self.n_samples = 0
        self.total_rollouts = 0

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
        expected = len(self.rows) + 1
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
            try:
                row = Row.from_dict(record.get("row"))
            except ValueError as exc:
                raise NotARecord(f"the row: {exc}") from None
            _require(row.iteration == iteration, "the row's iteration differs from the record's")
            _require(
                row.total_rollouts >= self.total_rollouts,
                f"the row's 'total_rollouts' {row.total_rollouts} is below the previous row's {self.total_rollouts}",
            )
            _require(isinstance(record.get("learner"), dict), "'learner' is not an object")
            self.rows.append(row)
            self.total_rollouts = row.total_rollouts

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
        _require(_number(record.get("initial_distance"), 0.0), "'initial_distance' is not a number in [0, 1e+150]")
        config = record["learner"].get("config")
        _require(isinstance(config, dict), "the learner state has no 'config'")
        horizon, x0, u0, n_samples = (cast(Any, config.get(k)) for k in ("horizon", "x0", "u0", "n_samples"))
        _require(_is_int(horizon) and horizon >= 1, "the learner's horizon")
        _require(_is_int(n_samples) and n_samples >= 1, "the learner's n_samples")
        _require(
            isinstance(x0, list) and isinstance(u0, list) and all(_number(v) for v in [*x0, *u0]),
            "the learner's x0 and u0 are not lists of numbers",
        )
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
        _array(record, "distances", (T + 1,), low=0.0)
        if record.get("tool_points") is not None:
            _array(record, "tool_points", (T + 1, None, 3))
        seconds = record.get("motion_time")
        _require(seconds is None or _number(seconds, 0.0), "'motion_time' is not a number of seconds >= 0")
        self.seen.add(key)
