"""The rollouts of ``learn``, run or read back from its run log, and the log's records of them."""

from __future__ import annotations

import copy
import os
from typing import Any

import numpy as np

from ilqg_rs import _core
from ilqg_rs.environment import Environment, has_batched_rollouts, motion_time
from ilqg_rs.history import Row
from ilqg_rs.runlog import FORMAT_VERSION, RunLog, environment_identity
from ilqg_rs.trajectories import Trajectories, run_rollouts

__all__ = ["Recorder"]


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
        self.rows: list[Row] = []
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
            if not path.writable:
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
        self.rows = log.rows  # a copy: the run appends to it
        start = log.records[0]
        state, state_line = start["learner"], log.line_numbers[0]
        told_line = state_line
        for record, number in zip(log.records[1:], log.line_numbers[1:], strict=True):
            kind = record["kind"]
            if kind == "update":
                state, state_line = record["learner"], number
                self.logged.clear()
                self.told_states.clear()
            elif kind == "told":
                self.told_states[record["iteration"]] = (record["learner"], record["update"])
                told_line = number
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
        for told_state, _ in self.told_states.values():  # taken later, during the run: checked now
            try:
                copy.deepcopy(self.learner).__setstate__(told_state)
            except (ValueError, TypeError, KeyError) as exc:
                raise ValueError(f"log: {log.path!r} line {told_line}: not a learner state: {exc}") from None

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

    def record_update(self, row: Row) -> None:
        """Logs the iteration's row and the learner's state after it."""
        if self.log is not None:
            self.log.append(
                {
                    "kind": "update",
                    "iteration": row.iteration,
                    "row": row.as_dict(),
                    "learner": self.learner.__getstate__(),
                }
            )
            self.logged.clear()


class _LoggedUpdate:
    """The ``tell`` update of an iteration resumed after ``tell``, from its logged fields."""

    def __init__(self, fields: dict[str, Any]):
        self.__dict__.update(fields)
