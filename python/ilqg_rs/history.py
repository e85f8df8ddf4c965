"""What a learning run did: one row per iteration, saved as JSON or CSV."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from ilqg_rs._json import json_default

__all__ = ["History", "Row"]

#: Why a run ended (``History.stop_reason``).
STOP_REASONS = ("converged", "max_iterations", "failed_steps", "epsilon_floor", "error")
#: The largest magnitude of a number in a history (larger ones are not distances or times).
_BOUND = 1e150


def _at_least(low: float) -> dict[str, float]:
    """A field's metadata: its numbers are ``>= low``."""
    return {"low": low}


# eq=False: equality is the mapping's (a row equals a dict of the same fields and values).
@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class Row(Mapping[str, Any]):
    """One iteration of a run, as ``learn`` records it (in ``History.rows``, the run log and
    the ``callback``).

    Each field is an attribute (``row.distance``); the row also reads like the dict it is
    saved as (``row["distance"]``, ``dict(row)``, ``row.as_dict()``). Distances are mm, times
    seconds. The fields from ``failure`` on have defaults: histories and run logs saved by
    earlier versions may lack them.
    """

    iteration: int = dataclasses.field(metadata=_at_least(1))
    """The iteration's number, from 1."""
    rollouts: int = dataclasses.field(metadata=_at_least(0))
    """Rollouts this iteration ran: its batch, the noise-free evaluations and confirmations."""
    total_rollouts: int = dataclasses.field(metadata=_at_least(0))
    """Rollouts of the run up to and including this iteration."""
    epsilon: float = dataclasses.field(metadata=_at_least(0.0))
    """The KL bound the iteration's step was taken with."""
    next_epsilon: float = dataclasses.field(metadata=_at_least(0.0))
    """The KL bound of the next iteration."""
    eta: float
    """The Lagrange multiplier of the step's KL bound."""
    kl: float
    """The KL divergence of the step from the controller before it."""
    accepted: bool | None
    """Whether the step's controller was kept."""
    mean_cost: float
    """The batch's mean cost: its objective, the horizon's costs weighed (``sum_t c_t`` with
    ``horizon_cost="sum"``)."""
    distance: float = dataclasses.field(metadata=_at_least(0.0))
    """The noise-free final distance of the controller kept, mm (the confirmation's mean when a
    success was confirmed)."""
    batch_size: int = dataclasses.field(metadata=_at_least(0))
    """The batch's rollouts: fewer than ``n_samples`` while reused samples weigh in."""
    batch_distance: float = dataclasses.field(metadata=_at_least(0.0))
    """The median final distance of the batch, mm."""
    spread: float = dataclasses.field(metadata=_at_least(0.0))
    """The standard deviation of the batch's final tool positions, mm (or of its final
    distances, for an environment without tool points)."""
    cost_r2: float | None
    """The mean R² of the cost fits (None where none was made)."""
    message: str
    """What the learner did, in words."""
    failure: str | None = None
    """Why the step failed on its batch's numbers (the controller was kept), or None."""
    secant_steps: int = dataclasses.field(default=0, metadata=_at_least(0))
    """The task model's secant steps after the line search (one noise-free rollout each,
    counted in ``rollouts``)."""
    secant_accepted: int = dataclasses.field(default=0, metadata=_at_least(0))
    """How many of the secant steps were kept."""
    motion_time: float | None = dataclasses.field(default=None, metadata=_at_least(0.0))
    """Seconds of robot motion in the iteration (None: the environment does not report it)."""
    confirmed: bool | None = None
    """A distance below the tolerance was confirmed (the upper bound of the confirmation is
    below the tolerance): the run ends here. None in rows saved before confirmations were
    recorded."""
    confirmed_distance: float | None = dataclasses.field(default=None, metadata=_at_least(0.0))
    """The mean of the confirmation's measurements, mm (None: nothing was confirmed)."""
    distance_bound: float | None = dataclasses.field(default=None, metadata=_at_least(0.0))
    """The confirmation's upper confidence bound on the distance, mm."""
    confirmations: int = dataclasses.field(default=0, metadata=_at_least(0))
    """The confirmation's extra noise-free rollouts (counted in ``rollouts``)."""
    confirmation: str | None = None
    """How the success was confirmed: ``"exact measurements"`` or ``"repeated rollouts"``."""
    restart: bool = False
    """The iteration began from the learner restarted after a stall (``learn``'s ``restarts``)."""
    total_motion_time: float | None = dataclasses.field(default=None, metadata=_at_least(0.0))
    """Seconds of robot motion up to and including this iteration."""

    def converged(self, tolerance: float) -> bool:
        """Whether this iteration ended its run: its success confirmed (a row saved before
        confirmations were recorded: its distance below ``tolerance``)."""
        if self.confirmed is None:
            return self.distance < tolerance
        return self.confirmed

    def as_dict(self) -> dict[str, Any]:
        """The row as a plain dict (what ``History.save`` and the run log write)."""
        return {name: getattr(self, name) for name in _FIELD_NAMES}

    @classmethod
    def from_dict(cls, values: Any) -> Row:
        """The row a saved dict holds, every field checked.

        Raises:
            ValueError: ``values`` is not a dict of the row's fields, a field is missing (one
                without a default), unknown, of the wrong type, not finite, out of range.
        """
        if not isinstance(values, Mapping):
            raise ValueError(f"expected an object of the row's fields, got {type(values).__name__}")
        unknown = sorted(set(values) - set(_FIELD_NAMES), key=str)
        if unknown:
            raise ValueError(f"unknown fields {unknown}")
        fields: dict[str, Any] = {}
        for field in dataclasses.fields(cls):
            if field.name not in values:
                if field.default is dataclasses.MISSING:
                    raise ValueError(f"'{field.name}' is missing")
                continue
            value = values[field.name]
            reason = _check_field(field, value)
            if reason is not None:
                raise ValueError(f"'{field.name}' {reason}")
            fields[field.name] = float(value) if _kind(field) == "float" and value is not None else value
        return cls(**fields)

    # The read-only mapping: row["distance"], dict(row), list(row) (the field names).
    def __getitem__(self, name: str) -> Any:
        if name not in _FIELD_SET:
            raise KeyError(name)
        return getattr(self, name)

    def __iter__(self) -> Iterator[str]:
        return iter(_FIELD_NAMES)

    def __len__(self) -> int:
        return len(_FIELD_NAMES)


_FIELD_NAMES = tuple(field.name for field in dataclasses.fields(Row))
_FIELD_SET = frozenset(_FIELD_NAMES)


def _kind(field: dataclasses.Field[Any]) -> str:
    """The field's value type: ``int``, ``float``, ``bool`` or ``str`` (its annotation without
    ``| None``)."""
    return str(field.type).removesuffix(" | None")


def _check_field(field: dataclasses.Field[Any], value: Any) -> str | None:
    """What is wrong with ``value`` as the field's value, or None."""
    annotation = str(field.type)
    if value is None:
        return None if annotation.endswith("| None") else "is None"
    kind = _kind(field)
    if kind == "bool":
        return None if isinstance(value, bool) else "is not true or false"
    if kind == "str":
        return None if isinstance(value, str) else "is not a string"
    integer = isinstance(value, int) and not isinstance(value, bool)
    if kind == "int" and not integer:
        return "is not an integer"
    if kind == "float" and not (integer or isinstance(value, float)):
        return "is not a number"
    low = field.metadata.get("low", -_BOUND)
    if not (math.isfinite(value) and low <= value <= _BOUND):
        return f"is not a finite number in [{low:g}, {_BOUND:g}]"
    return None


def check_rows(rows: list[Any]) -> list[Row]:
    """The rows of a saved run, each checked (:meth:`Row.from_dict`) and in order: iterations
    1, 2, ... and rollouts that never decrease.

    Raises:
        ValueError: naming the row (from 1) and what is wrong.
    """
    checked: list[Row] = []
    for number, values in enumerate(rows, start=1):
        try:
            row = Row.from_dict(values)
        except ValueError as exc:
            raise ValueError(f"row {number}: {exc}") from None
        if row.iteration != number:
            raise ValueError(f"row {number}: 'iteration' is not {number}")
        before = checked[-1].total_rollouts if checked else 0
        if row.total_rollouts < before:
            raise ValueError(
                f"row {number}: 'total_rollouts' {row.total_rollouts} is below the previous row's {before}"
            )
        checked.append(row)
    return checked


class _NotAHistory(ValueError):
    """Internal: what makes a document not a history."""


def _expect(condition: bool, reason: str) -> None:
    if not condition:
        raise _NotAHistory(reason)


def _no_constant(name: str) -> Any:
    """``json.loads``' hook for NaN and Infinity, which ``save`` never writes (it writes null)."""
    raise _NotAHistory(f"it holds {name}, which History.save never writes")


def _bounded_float(text: str) -> float:
    """``json.loads``' hook for numbers with a fraction or exponent: finite, within +-1e150."""
    value = float(text)
    if not (math.isfinite(value) and abs(value) <= _BOUND):
        raise _NotAHistory(f"it holds the number {text}, beyond +-{_BOUND:g}")
    return value


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _real(value: Any) -> bool:
    """A finite number within +-1e150 (not a bool)."""
    return (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and abs(value) <= _BOUND
    )


@dataclasses.dataclass
class History:
    """What a run did, one row per iteration.

    Attributes:
        rows: one :class:`Row` per iteration (what each field means is on :class:`Row`).
        converged: a distance below ``tolerance`` was confirmed.
        tolerance: mm.
        initial_distance: distance at the start state, mm.
        settings: the learner and cost settings of the run.
        stop_reason: why the run ended: ``"converged"``, ``"max_iterations"``,
            ``"failed_steps"`` (``ilqg_rs.MAX_FAILED_STEPS`` steps in a row failed on their
            batch's numbers; each row's ``failure`` says why), ``"epsilon_floor"`` (the KL bound
            at its floor), ``"error"`` (the history an escaping exception carries), or None
            (a history saved before it was recorded).
    """

    rows: list[Row]
    converged: bool
    tolerance: float
    initial_distance: float
    settings: dict[str, Any]
    stop_reason: str | None = None

    def __post_init__(self) -> None:
        # Rows given as dicts (a history put together by hand, say) are checked into rows.
        if any(not isinstance(row, Row) for row in self.rows):
            self.rows = check_rows([row.as_dict() if isinstance(row, Row) else row for row in self.rows])

    @property
    def iterations(self) -> int:
        """Iterations run (iterations to the tolerance when ``converged``)."""
        return len(self.rows)

    @property
    def rollouts(self) -> int:
        """Rollouts used in all: batches plus noise-free evaluations."""
        return self.rows[-1].total_rollouts if self.rows else 0

    @property
    def restarts(self) -> int:
        """How many times the run began anew after a stall (``ilqg_rs.learn``'s ``restarts``)."""
        return sum(1 for row in self.rows if row.restart)

    @property
    def motion_time(self) -> float | None:
        """Seconds of robot motion in all (None when the environment does not report it)."""
        return self.rows[-1].total_motion_time if self.rows else 0.0

    @property
    def final_distance(self) -> float:
        """Noise-free distance of the final controller, mm."""
        return self.rows[-1].distance if self.rows else self.initial_distance

    @property
    def best_distance(self) -> float:
        return min([self.initial_distance] + [row.distance for row in self.rows])

    @property
    def distances(self) -> np.ndarray:
        """Noise-free distance before the first and after each iteration, ``(iterations + 1,)``."""
        return np.array([self.initial_distance] + [row.distance for row in self.rows])

    def to_frame(self):
        """The rows as a pandas DataFrame indexed by iteration."""
        import pandas as pd

        return pd.DataFrame([row.as_dict() for row in self.rows], columns=list(Row.__dataclass_fields__)).set_index(
            "iteration"
        )

    def plot(self, ax=None, label: str | None = None):
        """The learning curve (noise-free distance, log scale, against iterations) like the
        paper's Figs. 3-4; returns the matplotlib Axes."""
        from ilqg_rs.plot import learning_curve

        return learning_curve(self, ax=ax, label=label)

    def summary(self) -> dict[str, Any]:
        return {
            "converged": self.converged,
            "iterations": self.iterations,
            "rollouts": self.rollouts,
            "motion_time": self.motion_time,
            "final_distance": self.final_distance,
            "best_distance": self.best_distance,
            "initial_distance": self.initial_distance,
            "tolerance": self.tolerance,
            "stop_reason": self.stop_reason,
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the history as JSON (``.json``) or the rows as CSV (``.csv``)."""
        if os.fspath(path).endswith(".csv"):
            self.to_frame().to_csv(path)
            return
        rows = [row.as_dict() for row in self.rows]
        document = {"summary": self.summary(), "settings": self.settings, "rows": rows}
        with open(path, "w", encoding="utf-8") as handle:
            json.dump(document, handle, indent=1, default=json_default)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> History:
        """Reads a history written by ``save`` as JSON.

        Raises:
            ValueError: the file is not such a history (not UTF-8 JSON, nested too deeply, a
                field missing or of the wrong type, a number that is not finite or out of
                range, rows out of order), naming the file and what is wrong.
            OSError: the file cannot be read.
        """
        name = os.fspath(path)
        with open(name, "rb") as handle:
            data = handle.read()
        try:
            document = json.loads(data.decode("utf-8"), parse_constant=_no_constant, parse_float=_bounded_float)
        except _NotAHistory as exc:
            raise ValueError(f"history: {name!r} is not a history written by History.save: {exc}") from None
        except UnicodeDecodeError as exc:
            raise ValueError(f"history: {name!r} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"history: {name!r} is not JSON (line {exc.lineno}: {exc.msg})") from None
        except RecursionError:
            raise ValueError(f"history: {name!r} is not a history (JSON nested too deeply)") from None
        try:
            return cls._from_document(document)
        except _NotAHistory as exc:
            raise ValueError(f"history: {name!r} is not a history written by History.save: {exc}") from None

    @classmethod
    def _from_document(cls, document: Any) -> History:
        _expect(isinstance(document, dict), "the document is not a JSON object")
        summary: Any = document.get("summary")
        settings: Any = document.get("settings")
        rows: Any = document.get("rows")
        _expect(isinstance(summary, dict), "'summary' is not an object")
        _expect(isinstance(settings, dict), "'settings' is not an object")
        _expect(isinstance(rows, list), "'rows' is not a list")
        converged: Any = summary.get("converged")
        _expect(isinstance(converged, bool), "'summary.converged' is not true or false")
        tolerance: Any = summary.get("tolerance")
        initial: Any = summary.get("initial_distance")
        _expect(_real(tolerance) and tolerance > 0, "'summary.tolerance' is not a positive number")
        _expect(_real(initial) and initial >= 0, "'summary.initial_distance' is not a number >= 0")
        stop_reason: Any = summary.get("stop_reason")
        _expect(
            stop_reason is None or stop_reason in STOP_REASONS,
            f"'summary.stop_reason' is not None or one of {list(STOP_REASONS)}",
        )
        try:
            checked = check_rows(rows)
        except ValueError as exc:
            raise _NotAHistory(str(exc)) from None
        return cls(
            rows=checked,
            converged=converged,
            tolerance=float(tolerance),
            initial_distance=float(initial),
            settings=settings,
            stop_reason=stop_reason,
        )

    def __repr__(self) -> str:
        state = "converged" if self.converged else "not converged"
        stopped = "" if self.stop_reason in (None, "converged") else f", stopped: {self.stop_reason}"
        return (
            f"History({state}: {self.iterations} iterations, {self.rollouts} rollouts, "
            f"final distance {self.final_distance:.4g} mm{stopped})"
        )
