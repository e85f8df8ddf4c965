"""An append-only run log: a learning run that loses nothing when the process or the link dies.

Every completed rollout is appended as it ends, and the learner's whole state after each
update, as one JSON document per line, flushed and synced to disk. ``ilqg_rs.learn(env,
learner, log=path)`` writes it and, when ``path`` already holds a run, resumes from it: the
learner takes its last logged state, the completed iterations become the history's rows, and
the rollouts of the iteration in progress are reused, not repeated (the noise of a batch comes
from the learner's seeded stream, so the remaining rollouts get the same noise as before).

Records (``kind``):

* ``start``: the format version, the run's settings, the learner's initial state, the start
  distance;
* ``rollout``: ``phase`` (``"batch"`` or ``"candidate"``), ``iteration``, ``index``, and the
  rollout's ``states (T+1, n)``, ``actions (T, m)``, ``distances (T+1,)``, ``tool_points``
  ``(T+1, P, 3)`` or null;
* ``told``: the learner's state after ``tell`` (line search candidates pending);
* ``update``: the learner's state after the iteration and the history row.

A torn last line (the process died while writing it) is ignored.

:class:`Recorder` is the side of ``learn`` that writes and replays the log.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from typing import Any

import numpy as np

from ilqg_rs import _core
from ilqg_rs._json import from_json, json_default, to_json
from ilqg_rs.environment import Environment, has_batched_rollouts
from ilqg_rs.trajectories import Trajectories, run_rollouts

__all__ = ["FORMAT_VERSION", "Recorder", "RunLog"]

FORMAT_VERSION = 1


class RunLog:
    """The records of ``path`` (read on opening) and an appender for new ones.

    Raises:
        ValueError: ``path`` holds something that is not a run log.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = os.fspath(path)
        self.records: list[dict[str, Any]] = list(self._read())
        if self.records and (
            self.records[0].get("kind") != "start" or self.records[0].get("version") != FORMAT_VERSION
        ):
            raise ValueError(f"log: {self.path!r} is not an ilqg_rs run log (format {FORMAT_VERSION})")

    def _read(self) -> Iterator[dict[str, Any]]:
        if not os.path.exists(self.path):
            return
        with open(self.path, encoding="utf-8") as handle:
            lines = handle.read().split("\n")
        for number, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                if number >= len(lines) - 2:
                    return  # the last line was being written when the run stopped
                raise ValueError(f"log: {self.path!r} line {number + 1} is not JSON") from None
            yield from_json(record)

    def append(self, record: dict[str, Any]) -> None:
        """Writes one record and makes it durable before returning."""
        line = json.dumps(to_json(record), default=json_default)
        with open(self.path, "a", encoding="utf-8") as handle:
            handle.write(line + "\n")
            handle.flush()
            os.fsync(handle.fileno())
        self.records.append(record)

    def last(self, kind: str) -> tuple[int, dict[str, Any]] | None:
        """The position and record of the last record of ``kind``, or None."""
        for position in range(len(self.records) - 1, -1, -1):
            if self.records[position]["kind"] == kind:
                return position, self.records[position]
        return None


class Recorder:
    """Runs the rollouts of ``learn`` and, with a run log, writes and replays them.

    Without a log it only runs rollouts. With one, it restores the learner and the finished
    rows on creation, hands back logged rollouts instead of running them again, and appends
    each new rollout as it ends (one at a time on an environment without a batched
    ``rollouts``, so a crash loses at most the rollout in progress).

    Args:
        env: the environment the rollouts run in.
        learner: the learner of the run; resuming sets its state to the last logged one.
        path: the run log, or None for no log.
        settings, initial_distance: written to a new log's ``start`` record.

    Raises:
        ValueError: ``path`` is not a run log, or was written by a different learner.
    """

    def __init__(
        self,
        env: Environment,
        learner: _core.Learner,
        path: str | os.PathLike[str] | None,
        settings: dict[str, Any],
        initial_distance: float,
    ):
        self.env, self.learner = env, learner
        #: The rows of the iterations completed in the log (empty for a new run).
        self.rows: list[dict[str, Any]] = []
        self.log: RunLog | None = None
        self.logged: dict[tuple[int, str, int], Trajectories] = {}
        self.told_states: dict[int, tuple[dict[str, Any], dict[str, Any]]] = {}
        if path is None:
            return
        self.log = RunLog(path)
        if self.log.records:
            self._resume(self.log)
        else:
            self.log.append(
                {
                    "kind": "start",
                    "version": FORMAT_VERSION,
                    "settings": settings,
                    "initial_distance": initial_distance,
                    "learner": learner.__getstate__(),
                }
            )

    def _resume(self, log: RunLog) -> None:
        """Takes the completed rows, the rollouts of the iteration in progress and the
        learner's last state from ``log``."""
        start = log.records[0]
        if not _same_learner(start["learner"], self.learner.__getstate__()):
            raise ValueError(f"log: {log.path!r} was written by a different learner (settings {start['settings']})")
        state = start["learner"]
        for record in log.records[1:]:
            kind = record["kind"]
            if kind == "update":
                self.rows.append(record["row"])
                state = record["learner"]
                self.logged.clear()
                self.told_states.clear()
            elif kind == "told":
                self.told_states[record["iteration"]] = (record["learner"], record["update"])
            elif kind == "rollout":
                self.logged[(record["iteration"], record["phase"], record["index"])] = Trajectories(
                    states=record["states"][None],
                    actions=record["actions"][None],
                    distances=record["distances"][None],
                    tool_points=None if record["tool_points"] is None else record["tool_points"][None],
                )
        self.learner.__setstate__(state)

    def run(
        self, controller: _core.LinearGaussian, noise: np.ndarray, iteration: int, phase: str, first: int = 0
    ) -> Trajectories:
        """The rollouts of ``noise (N, T, m)`` (indices ``first, first+1, ...``), logged ones
        reused."""
        if self.log is None:
            return run_rollouts(self.env, controller, noise)
        parts: list[Trajectories | None] = [self.logged.get((iteration, phase, first + i)) for i in range(len(noise))]
        missing = [i for i, part in enumerate(parts) if part is None]
        # A batched environment runs what is missing at once; otherwise one rollout at a time,
        # each logged as it ends.
        chunks = [missing] if has_batched_rollouts(self.env) and missing else [[i] for i in missing]
        for chunk in chunks:
            fresh = run_rollouts(self.env, controller, noise[chunk])
            for j, i in enumerate(chunk):
                part = fresh.select(j)
                parts[i] = part
                self._append_rollout(iteration, phase, first + i, part)
        return Trajectories.concatenate([part for part in parts if part is not None])

    def _append_rollout(self, iteration: int, phase: str, index: int, traj: Trajectories) -> None:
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
        batch = Trajectories.concatenate([self.logged[(iteration, "batch", i)] for i in range(n_samples)])
        self.learner.__setstate__(state)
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


def _same_learner(logged: dict[str, Any], current: dict[str, Any]) -> bool:
    """Whether two learner states share their configuration (compared as exact JSON)."""

    def canonical(config: dict[str, Any]) -> str:
        return json.dumps(to_json(config), sort_keys=True)

    return canonical(logged["config"]) == canonical(current["config"])
