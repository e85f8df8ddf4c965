"""A study's results file: JSON lines, one finished run's row each, read back with every line
checked, and the rows as a DataFrame."""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

from ilqg_rs._jsonl import lines
from ilqg_rs.study.grid import RESERVED, run_key
from ilqg_rs.tables import RESULT_COLUMNS

__all__ = ["ResultsFileWarning", "check_row", "load", "read", "to_frame"]


class ResultsFileWarning(UserWarning):
    """A line of a study's results file that is not a finished run's row: it is skipped, and
    its run counts as not done (``run`` runs it again)."""


def load(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The rows of a study file (JSON lines), in file order; a missing file has none.

    Every line is checked (:func:`check_row`); a line that is not a finished run's row (a
    torn last line of a study killed while writing, bytes that are not UTF-8, not JSON, a
    JSON list, missing or mistyped columns, parameters that disagree with the key) is
    reported with a :class:`ResultsFileWarning` naming the file and the line, and skipped.
    """
    return read(Path(path))[0]


def read(path: Path) -> tuple[list[dict[str, Any]], int | None, bool]:
    """The valid rows; where the last line starts when it lacks its newline (None when the
    file ends with one); whether that line is a valid row. Warns for each bad line."""
    if not path.exists():
        return [], None, False
    rows: list[dict[str, Any]] = []
    unterminated, valid = None, False
    for line in lines(path.read_bytes()):
        row, reason = _parse_line(line.text, line.last)
        if row is not None:
            rows.append(row)
        elif reason is not None:
            warnings.warn(
                f"study file {str(path)!r} line {line.number}: {reason}; skipped, its run counts as not done",
                ResultsFileWarning,
                stacklevel=3,
            )
        if line.last and line.text:
            unterminated, valid = line.offset, row is not None
    return rows, unterminated, valid


class _NonFinite(ValueError):
    pass


def _refuse_constant(name: str) -> Any:
    raise _NonFinite(f"holds {name} (rows hold finite numbers)")


def _parse_line(raw: bytes, last: bool) -> tuple[dict[str, Any] | None, str | None]:
    """One line of a results file: ``(row, None)`` for a valid row, ``(None, reason)`` for a
    bad line, ``(None, None)`` for a blank one."""
    try:
        line = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        return None, f"not UTF-8 text (byte {error.start})"
    if not line.strip():
        return None, None
    try:
        row = json.loads(line, parse_constant=_refuse_constant)
    except _NonFinite as error:
        return None, str(error)
    except json.JSONDecodeError:
        return None, "an incomplete last line (the study stopped while writing it)" if last else "not JSON"
    except RecursionError:
        return None, "nested too deeply"
    reason = check_row(row)
    return (None, reason) if reason else (row, None)


def _is_count(value: Any) -> bool:
    return type(value) is int and value >= 0


def _is_distance(value: Any) -> bool:
    return type(value) in (int, float) and math.isfinite(value) and value >= 0


def check_row(row: Any) -> str | None:
    """What is wrong with ``row`` as a line of a results file, or None for a finished run's
    row: a JSON object with the run's ``key`` (which its parameters must give again) and
    every column of :data:`RESULT_COLUMNS` of the right type, consistent with each other."""
    if not isinstance(row, dict):
        return f"expected a JSON object, got {'a list' if isinstance(row, list) else type(row).__name__}"
    missing = [name for name in ("key", *RESERVED, *RESULT_COLUMNS) if name not in row]
    if missing:
        return f"missing {missing}"
    if not isinstance(row["key"], str):
        return "'key' is not a string"
    parameters = {name: value for name, value in row.items() if name != "key" and name not in RESULT_COLUMNS}
    if run_key(parameters) != row["key"]:
        return "its parameters do not give its key"
    checks = {
        "converged": lambda v: isinstance(v, bool),
        "iterations": lambda v: v is None or _is_count(v),
        "iterations_run": lambda v: v is None or _is_count(v),
        "initial_distance": lambda v: v is None or _is_distance(v),
        "final_distance": lambda v: v is None or _is_distance(v),
        "best_distance": lambda v: v is None or _is_distance(v),
        "rollouts": lambda v: v is None or _is_count(v),
        "wall_time": _is_distance,
        "curve": lambda v: v is None or (isinstance(v, list) and all(_is_distance(d) for d in v)),
        "error": lambda v: v is None or isinstance(v, str),
    }
    for name, valid in checks.items():
        if not valid(row[name]):
            return f"{name!r} is {row[name]!r}"
    if row["error"] is not None:
        return "an error row that says converged" if row["converged"] else None
    outcome = ("iterations_run", "initial_distance", "final_distance", "best_distance", "rollouts", "curve")
    empty = [name for name in outcome if row[name] is None]
    if empty:
        return f"a finished run without {empty}"
    if len(row["curve"]) != row["iterations_run"] + 1:
        return f"'curve' has {len(row['curve'])} distances for {row['iterations_run']} iterations"
    if (row["iterations"] is None) == row["converged"]:
        return "'iterations' disagrees with 'converged'"
    return None


def to_frame(rows: list[dict[str, Any]], columns: list[str]):
    """The rows as a DataFrame with these columns, each outcome column of its type."""
    import pandas as pd

    frame = pd.DataFrame(rows, columns=columns)
    frame["converged"] = frame["converged"].astype(bool)
    for column in ("iterations", "iterations_run", "rollouts"):
        frame[column] = pd.array(
            [None if v is None or (isinstance(v, float) and math.isnan(v)) else int(v) for v in frame[column]],
            dtype="Int64",
        )
    for column in ("initial_distance", "final_distance", "best_distance", "wall_time"):
        frame[column] = frame[column].astype(float)
    frame["error"] = frame["error"].astype(object).where(frame["error"].notna(), None)
    return frame
