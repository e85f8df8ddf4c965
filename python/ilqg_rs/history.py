"""What a learning run did: one row per iteration, saved as JSON or CSV."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import numpy as np

from ilqg_rs._json import json_default

__all__ = ["History"]

#: Why a run ended (``History.stop_reason``).
_STOP_REASONS = ("converged", "max_iterations", "failed_steps", "epsilon_floor", "error")
#: The largest magnitude of a number in a history (larger ones are not distances or times).
_BOUND = 1e150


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
        rows: per iteration: ``iteration``, ``rollouts`` (this iteration), ``total_rollouts``,
            ``epsilon``, ``next_epsilon``, ``eta``, ``kl``, ``accepted``, ``mean_cost`` (batch mean
            of ``sum_t c_t``), ``distance`` (noise-free final distance of the controller kept,
            mm), ``batch_size`` (the batch's rollouts: fewer than ``n_samples`` while reused
            samples weigh in), ``batch_distance`` (median final distance of the batch),
            ``spread`` (standard deviation of the batch's final tool positions, mm, or of its
            final distances),
            ``cost_r2`` (mean R² of the cost fits), ``message``, ``secant_steps`` and
            ``secant_accepted`` (the "task" model's secant steps after the line search, one
            noise-free rollout each, counted in ``rollouts``), and how a distance below the
            tolerance was confirmed (:mod:`ilqg_rs.confirm`): ``confirmed`` (the upper bound is
            below the tolerance: the run ends), ``confirmed_distance`` (mean of the
            measurements, mm; then also the row's ``distance``), ``distance_bound`` (the upper
            confidence bound, mm), ``confirmations`` (extra noise-free rollouts, counted in
            ``rollouts``), ``confirmation`` (``"exact measurements"`` or ``"repeated
            rollouts"``); None/0/False where nothing was confirmed; ``motion_time`` and
            ``total_motion_time``: seconds of robot motion in the iteration and up to it (None
            when the environment does not report its motion time); ``restart`` (the iteration
            began from the learner restarted after a stall, ``ilqg_rs.learn``'s ``restarts``).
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

    rows: list[dict[str, Any]]
    converged: bool
    tolerance: float
    initial_distance: float
    settings: dict[str, Any]
    stop_reason: str | None = None

    @property
    def iterations(self) -> int:
        """Iterations run (iterations to the tolerance when ``converged``)."""
        return len(self.rows)

    @property
    def rollouts(self) -> int:
        """Rollouts used in all: batches plus noise-free evaluations."""
        return self.rows[-1]["total_rollouts"] if self.rows else 0

    @property
    def restarts(self) -> int:
        """How many times the run began anew after a stall (``ilqg_rs.learn``'s ``restarts``)."""
        return sum(1 for row in self.rows if row.get("restart"))

    @property
    def motion_time(self) -> float | None:
        """Seconds of robot motion in all (None when the environment does not report it)."""
        return self.rows[-1].get("total_motion_time") if self.rows else 0.0

    @property
    def final_distance(self) -> float:
        """Noise-free distance of the final controller, mm."""
        return self.rows[-1]["distance"] if self.rows else self.initial_distance

    @property
    def best_distance(self) -> float:
        return min([self.initial_distance] + [row["distance"] for row in self.rows])

    @property
    def distances(self) -> np.ndarray:
        """Noise-free distance before the first and after each iteration, ``(iterations + 1,)``."""
        return np.array([self.initial_distance] + [row["distance"] for row in self.rows])

    def to_frame(self):
        """The rows as a pandas DataFrame indexed by iteration."""
        import pandas as pd

        return pd.DataFrame(self.rows).set_index("iteration")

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
        document = {"summary": self.summary(), "settings": self.settings, "rows": self.rows}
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
            stop_reason is None or stop_reason in _STOP_REASONS,
            f"'summary.stop_reason' is not None or one of {list(_STOP_REASONS)}",
        )
        total = 0
        for number, row in enumerate(rows, start=1):
            where = f"row {number}"
            _expect(isinstance(row, dict), f"{where} is not an object")
            _expect(
                row.get("iteration") == number and _integer(row.get("iteration")),
                f"{where}: 'iteration' is not {number}",
            )
            rollouts: Any = row.get("total_rollouts")
            _expect(_integer(rollouts) and rollouts >= total, f"{where}: 'total_rollouts' is not an integer >= {total}")
            total = rollouts
            distance: Any = row.get("distance")
            _expect(_real(distance) and distance >= 0, f"{where}: 'distance' is not a number >= 0")
            seconds: Any = row.get("total_motion_time")
            _expect(
                seconds is None or (_real(seconds) and seconds >= 0),
                f"{where}: 'total_motion_time' is not None or a number >= 0",
            )
        return cls(
            rows=rows,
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
