"""The learning loop: drive a ``Learner`` against an environment until the tolerance.

Notation: state ``x`` (n), action ``u`` (m), horizon ``T``, samples ``N``.

An environment is any object with ``state_dim``, ``action_dim``, ``reset() -> x0``,
``step(u) -> x`` and ``distance(x) -> float`` (mm). It may add a batched fast path
``rollouts(controller, noise) -> Rollouts`` (``noise (N, T, m)`` standard normal, zeros for a
noise-free rollout; the record has ``states (N, T+1, n)``, ``actions (N, T, m)``,
``distances (N, T+1)`` and optionally ``tool_points (N, T+1, P, 3)``), and ``tool_points(x)``
for the task-space cost model.

Every rollout counts: the batches and every noise-free evaluation of a candidate.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, Callable

import numpy as np

from ilqg_rs import _core
from ilqg_rs._json import json_default, to_json


@dataclasses.dataclass
class Trajectories:
    """Rollouts of one controller: ``states (N, T+1, n)``, ``actions (N, T, m)``,
    ``distances (N, T+1)`` mm, ``tool_points (N, T+1, P, 3)`` mm or None."""

    states: np.ndarray
    actions: np.ndarray
    distances: np.ndarray
    tool_points: np.ndarray | None = None


def run_rollouts(env: Any, controller: _core.LinearGaussian, noise: np.ndarray) -> Trajectories:
    """Rolls ``controller`` out ``N`` times from ``env.reset()`` with ``noise (N, T, m)``.

    Uses the environment's batched ``rollouts`` when it has one, else ``reset``/``step``.
    """
    noise = np.asarray(noise, dtype=np.float64)
    if hasattr(env, "rollouts"):
        r = env.rollouts(controller, noise)
        return Trajectories(
            np.asarray(r.states, dtype=np.float64),
            np.asarray(r.actions, dtype=np.float64),
            np.asarray(r.distances, dtype=np.float64),
            None if getattr(r, "tool_points", None) is None else np.asarray(r.tool_points, dtype=np.float64),
        )
    n_rollouts, horizon, _ = noise.shape
    states = np.empty((n_rollouts, horizon + 1, env.state_dim))
    actions = np.empty((n_rollouts, horizon, env.action_dim))
    for i in range(n_rollouts):
        x = np.asarray(env.reset(), dtype=np.float64)
        states[i, 0] = x
        for t in range(horizon):
            # The executed command: act() applies the controller's envelope, if any.
            actions[i, t] = controller.act(t, x, noise[i, t])
            x = np.asarray(env.step(actions[i, t]), dtype=np.float64)
            states[i, t + 1] = x
    distances = np.array([[env.distance(x) for x in traj] for traj in states])
    tool_points = None
    if hasattr(env, "tool_points"):
        tool_points = np.array([[env.tool_points(x) for x in traj] for traj in states])
    return Trajectories(states, actions, distances, tool_points)


@dataclasses.dataclass
class History:
    """What a run did, one row per iteration.

    Attributes:
        rows: per iteration: ``iteration``, ``rollouts`` (this iteration), ``total_rollouts``,
            ``epsilon``, ``next_epsilon``, ``eta``, ``kl``, ``accepted``, ``mean_cost`` (batch mean
            of ``sum_t c_t``), ``distance`` (noise-free final distance of the controller kept,
            mm), ``batch_distance`` (median final distance of the batch), ``spread`` (standard
            deviation of the batch's final tool positions, mm, or of its final distances),
            ``cost_r2`` (mean R² of the cost fits), ``message``.
        converged: the noise-free distance reached ``tolerance``.
        tolerance: mm.
        initial_distance: distance at the start state, mm.
        settings: the learner and cost settings of the run.
    """

    rows: list[dict[str, Any]]
    converged: bool
    tolerance: float
    initial_distance: float
    settings: dict[str, Any]

    @property
    def iterations(self) -> int:
        """Iterations run (iterations to the tolerance when ``converged``)."""
        return len(self.rows)

    @property
    def rollouts(self) -> int:
        """Rollouts used in all: batches plus noise-free evaluations."""
        return self.rows[-1]["total_rollouts"] if self.rows else 0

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
            "final_distance": self.final_distance,
            "best_distance": self.best_distance,
            "initial_distance": self.initial_distance,
            "tolerance": self.tolerance,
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
        """Reads a history written by ``save`` as JSON."""
        with open(path, encoding="utf-8") as handle:
            document = json.load(handle)
        summary = document["summary"]
        return cls(
            rows=document["rows"],
            converged=summary["converged"],
            tolerance=summary["tolerance"],
            initial_distance=summary["initial_distance"],
            settings=document["settings"],
        )

    def __repr__(self) -> str:
        state = "converged" if self.converged else "not converged"
        return (
            f"History({state}: {self.iterations} iterations, {self.rollouts} rollouts, "
            f"final distance {self.final_distance:.4g} mm)"
        )


def _spread(traj: Trajectories) -> float:
    """Standard deviation of the final tool positions (mm), or of the final distances."""
    if traj.tool_points is not None:
        final = traj.tool_points[:, -1].reshape(len(traj.states), -1)
        return float(np.sqrt(np.sum(np.var(final, axis=0))))
    return float(np.std(traj.distances[:, -1]))


class _Recorder:
    """Runs the rollouts of ``learn`` and, with a run log, writes and replays them.

    Without a log it only runs rollouts. With one, it restores the learner and the finished
    rows on creation, hands back logged rollouts instead of running them again, and appends
    each new rollout as it ends (one at a time on an environment without a batched
    ``rollouts``, so a crash loses at most the rollout in progress).
    """

    def __init__(self, env: Any, learner: _core.Learner, path, settings: dict[str, Any], initial_distance: float):
        self.env, self.learner = env, learner
        self.rows: list[dict[str, Any]] = []
        self.log = None
        self.logged: dict[tuple[int, str, int], Trajectories] = {}
        self.told_states: dict[int, tuple[dict[str, Any], dict[str, Any]]] = {}
        if path is None:
            return
        from ilqg_rs.runlog import FORMAT_VERSION, RunLog

        self.log = RunLog(path)
        if not self.log.records:
            self.log.append(
                {
                    "kind": "start",
                    "version": FORMAT_VERSION,
                    "settings": settings,
                    "initial_distance": initial_distance,
                    "learner": learner.__getstate__(),
                }
            )
            return
        start = self.log.records[0]
        if not _same_learner(start["learner"], learner.__getstate__()):
            raise ValueError(
                f"log: {os.fspath(path)!r} was written by a different learner (settings {start['settings']})"
            )
        state = start["learner"]
        for record in self.log.records[1:]:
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
        learner.__setstate__(state)

    def run(
        self, controller, noise: np.ndarray, iteration: int, phase: str, first: int = 0
    ) -> tuple[Trajectories, bool]:
        """The rollouts of ``noise (N, T, m)`` (indices ``first, first+1, ...``), logged ones
        reused; also whether any was run now."""
        if self.log is None:
            return run_rollouts(self.env, controller, noise), True
        parts: list[Trajectories | None] = [self.logged.get((iteration, phase, first + i)) for i in range(len(noise))]
        missing = [i for i, part in enumerate(parts) if part is None]
        # A batched environment runs what is missing at once; otherwise one rollout at a time,
        # each logged as it ends.
        chunks = [missing] if hasattr(self.env, "rollouts") and missing else [[i] for i in missing]
        for chunk in chunks:
            fresh = run_rollouts(self.env, controller, noise[chunk])
            for j, i in enumerate(chunk):
                part = _row(fresh, j)
                parts[i] = part
                self._append_rollout(iteration, phase, first + i, part)
        return _stack([part for part in parts if part is not None]), bool(missing)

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

    def told(self, iteration: int):
        """``(batch, update)`` when the log has this iteration past ``tell``, else None: the
        learner then takes the logged state after ``tell``."""
        told = self.told_states.get(iteration)
        if told is None or self.log is None:
            return None
        state, update = told
        n_samples = sum(1 for key in self.logged if key[:2] == (iteration, "batch"))
        batch = _stack([self.logged[(iteration, "batch", i)] for i in range(n_samples)])
        self.learner.__setstate__(state)
        return batch, _LoggedUpdate(update)

    def record_told(self, iteration: int, update) -> None:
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
        if self.log is not None:
            self.log.append(
                {"kind": "update", "iteration": iteration, "row": row, "learner": self.learner.__getstate__()}
            )
            self.logged.clear()


class _LoggedUpdate:
    """The ``tell`` update of an iteration resumed after ``tell``, from its logged fields."""

    def __init__(self, fields: dict[str, Any]):
        self.__dict__.update(fields)


def _row(traj: Trajectories, i: int) -> Trajectories:
    return Trajectories(
        traj.states[i : i + 1],
        traj.actions[i : i + 1],
        traj.distances[i : i + 1],
        None if traj.tool_points is None else traj.tool_points[i : i + 1],
    )


def _stack(parts: list[Trajectories]) -> Trajectories:
    return Trajectories(
        np.concatenate([p.states for p in parts]),
        np.concatenate([p.actions for p in parts]),
        np.concatenate([p.distances for p in parts]),
        None if parts[0].tool_points is None else np.concatenate([p.tool_points for p in parts]),
    )


def _same_learner(logged: dict[str, Any], current: dict[str, Any]) -> bool:
    """Whether two learner states share their configuration (compared as exact JSON)."""

    def canonical(config: dict[str, Any]) -> str:
        return json.dumps(to_json(config), sort_keys=True)

    return canonical(logged["config"]) == canonical(current["config"])


def _cost_settings(learner: _core.Learner, v: float | None, alpha: float | None) -> tuple[float, float]:
    """The distance cost's ``(v, alpha)``: the task model's own, else the paper's defaults."""
    if learner.cost_model != "task":
        return (0.1 if v is None else v, 1e-7 if alpha is None else alpha)
    for name, given, known in (("v", v, learner.v), ("alpha", alpha, learner.alpha)):
        if given is not None and given != known:
            raise ValueError(f"{name}: {given} differs from the task model's {name} = {known} (set it on the Learner)")
    assert learner.v is not None and learner.alpha is not None  # a task learner has both
    return learner.v, learner.alpha


def _start_points(env: Any, start: np.ndarray, horizon: int) -> np.ndarray:
    """Tool points ``(1, T+1, P, 3)`` of staying at the start pose."""
    points = np.asarray(env.tool_points(start), dtype=np.float64)
    return np.repeat(points[None, None], horizon + 1, axis=1)


def _stays_at_start(controller: _core.LinearGaussian, x0: np.ndarray) -> bool:
    """Whether the controller's mean commands exactly the start pose at every step from it
    (and its envelope, if any, lets that command through unchanged)."""
    envelope = controller.envelope
    if envelope is not None and not envelope.contains(x0, x0):
        return False
    return bool(np.all(controller.K == 0.0) and np.all(controller.k == x0[None, :]))


def learn(
    env: Any,
    learner: _core.Learner,
    *,
    v: float | None = None,
    alpha: float | None = None,
    tolerance: float = 0.1,
    max_iterations: int = 16,
    progress: bool = True,
    callback: Callable[[dict[str, Any]], None] | None = None,
    bounds_from_env: bool = True,
    log: str | os.PathLike[str] | None = None,
) -> History:
    """Runs ``learner`` on ``env`` until the noise-free distance is below ``tolerance`` (mm)
    or ``max_iterations`` iterations.

    The measured cost is ``l(d) = d^2 + v log(d^2 + alpha)`` of each visited state's distance
    (``ilqg_rs.distance_cost``); ``v`` and ``alpha`` default to the paper's 0.1 and 1e-7, or to
    the task model's own (``Learner(..., cost_model="task", v=..., alpha=...)``). With ``step_rule="line_search"`` every candidate is evaluated by
    one noise-free rollout (stopping early once one reaches the tolerance); with the other
    rules the new controller gets one noise-free rollout per iteration to measure its distance.
    All of them count in ``History.rollouts``.

    When the learner has no ``bounds`` and the environment has ``joint_limits`` (an ``(m, 2)``
    array of ``[low, high]``), the learner gets them (unless ``bounds_from_env=False``): its
    mean commands then stay ``learner.bound_margin`` inside the joints' range.

    With ``log=path``, every completed rollout is appended to the run log at ``path`` as it
    ends, and the learner's state after each update (``ilqg_rs.runlog``). If ``path`` already
    holds a run of the same learner (after a crash or a dropped link), the run resumes: the
    learner takes the logged state, the completed iterations become the first rows, and the
    rollouts already done are not repeated.

    Args:
        env: the environment (see the module docstring).
        learner: an ``ilqg_rs.Learner`` whose ``x0`` is the environment's start state.
        callback: called with each iteration's row.
        log: a run log to write, or to resume from.

    Raises:
        ValueError: bad arguments, the environment's sizes disagree with the learner's, or the
            log was written by a different learner.
    """
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance: expected a positive number of mm, got {tolerance}")
    if max_iterations < 0:
        raise ValueError(f"max_iterations: expected >= 0, got {max_iterations}")
    if (env.state_dim, env.action_dim) != (learner.state_dim, learner.action_dim):
        raise ValueError(
            f"env: state_dim/action_dim = ({env.state_dim}, {env.action_dim}) differ from the "
            f"learner's ({learner.state_dim}, {learner.action_dim})"
        )
    if bounds_from_env and learner.bounds is None and getattr(env, "joint_limits", None) is not None:
        # Keep the learner's mean commands inside the joints' range (Learner(bounds=...)).
        learner.bounds = np.asarray(env.joint_limits, dtype=np.float64)
    task = learner.cost_model == "task"
    v, alpha = _cost_settings(learner, v, alpha)
    _core.distance_cost(np.zeros(1), v, alpha)  # validates v and alpha before any rollout
    if task and not (hasattr(env, "rollouts") or hasattr(env, "tool_points")):
        raise ValueError("env: cost_model='task' needs an environment that reports tool_points")

    horizon, m = learner.horizon, learner.action_dim
    line_search = learner.step_rule == "line_search"
    start = np.asarray(env.reset(), dtype=np.float64)
    if not np.allclose(start, learner.x0, rtol=0.0, atol=1e-9):
        raise ValueError(f"learner: x0 = {learner.x0} differs from the environment's start state {start}")
    initial_distance = float(env.distance(start))
    settings = {
        "horizon": horizon,
        "n_samples": learner.n_samples,
        "cov_ini": learner.cov_ini,
        "epsilon": learner.epsilon_ini,
        "step_rule": learner.step_rule,
        "cost_model": learner.cost_model,
        "seed": learner.seed,
        "v": v,
        "alpha": alpha,
    }
    recorder = _Recorder(env, learner, log, settings, initial_distance)
    rows = recorder.rows
    total = rows[-1]["total_rollouts"] if rows else 0
    distance = rows[-1]["distance"] if rows else initial_distance
    converged = distance < tolerance

    def noise_free(controller, phase: str, index: int) -> tuple[Trajectories, bool]:
        return recorder.run(controller, np.zeros((1, horizon, m)), len(rows) + 1, phase, index)

    start_trajectory = Trajectories(
        states=np.repeat(start[None, None], horizon + 1, axis=1),
        actions=np.repeat(start[None, None], horizon, axis=1),
        distances=np.full((1, horizon + 1), initial_distance),
        tool_points=_start_points(env, start, horizon) if task else None,
    )

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_iterations, desc="learning", unit="it", leave=False)
    try:
        while not converged and len(rows) < max_iterations:
            iteration = len(rows) + 1
            told = recorder.told(iteration)
            if told is None:
                batch, _ = recorder.run(learner.controller, learner.sample_noise(), iteration, "batch")
                costs = _core.distance_cost(batch.distances, v, alpha)
                update = learner.tell(
                    batch.states, batch.actions, costs, tool_points=batch.tool_points if task else None
                )
                recorder.record_told(iteration, update)
            else:
                batch, update = told  # resumed after tell: the learner holds its state
            if line_search:
                evaluated: list[Trajectories] = []
                evaluated_costs: list[np.ndarray] = []
                evaluations = 0
                for index, candidate in enumerate(learner.candidates):
                    is_baseline = index == 0 and learner.baseline_cost is None
                    if is_baseline and _stays_at_start(candidate, learner.x0):
                        # Commanding the start pose keeps the arm where it is: its noise-free
                        # rollout is known without moving.
                        traj = start_trajectory
                    else:
                        traj, _ = noise_free(candidate, "candidate", index)
                        evaluations += 1
                    evaluated.append(traj)
                    evaluated_costs.append(_core.distance_cost(traj.distances[0], v, alpha))
                    if not is_baseline and traj.distances[0, -1] < tolerance:
                        break  # the goal is reached: the remaining candidates need no rollout
                    if learner.evaluation_complete(np.array(evaluated_costs)):
                        break
                update = learner.evaluate(
                    np.array(evaluated_costs),
                    states=np.concatenate([traj.states for traj in evaluated]) if task else None,
                    tool_points=np.concatenate([traj.tool_points for traj in evaluated]) if task else None,
                )
                evaluated_distances = [float(traj.distances[0, -1]) for traj in evaluated]
                if update.selected is not None:
                    distance = evaluated_distances[update.selected]
                used = len(batch.states) + evaluations
            else:
                distance = float(noise_free(learner.controller, "evaluation", 0)[0].distances[0, -1])
                used = len(batch.states) + 1
            total += used
            converged = distance < tolerance
            row = {
                "iteration": len(rows) + 1,
                "rollouts": used,
                "total_rollouts": total,
                "epsilon": update.epsilon,
                "next_epsilon": update.next_epsilon,
                "eta": update.eta,
                "kl": update.kl,
                "accepted": update.accepted,
                "mean_cost": update.batch_cost,
                "distance": distance,
                "batch_distance": float(np.median(batch.distances[:, -1])),
                "spread": _spread(batch),
                "cost_r2": float(np.mean(update.cost_r2)) if update.cost_r2 else None,
                "message": update.message,
            }
            rows.append(row)
            recorder.record_update(iteration, row)
            if callback is not None:
                callback(row)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(distance=f"{distance:.3g} mm", rollouts=total)
    finally:
        if bar is not None:
            bar.close()
    return History(
        rows=rows, converged=converged, tolerance=tolerance, initial_distance=initial_distance, settings=settings
    )
