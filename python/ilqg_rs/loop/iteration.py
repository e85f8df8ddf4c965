"""One iteration of ``learn``: the batch, the learner's step on it, the noise-free rollouts
of its candidates and secant steps, the confirmation of a success, and the iteration's row."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from ilqg_rs import _core
from ilqg_rs.confirm import Confirmation, confirm
from ilqg_rs.environment import Environment, action_is_next_state, motion_time, reports_tool_points
from ilqg_rs.history import Row
from ilqg_rs.loop.prepare import RunSetup, cost_settings
from ilqg_rs.loop.recorder import Recorder
from ilqg_rs.trajectories import Trajectories

__all__ = ["NOISY_SECANT_END", "Run", "before_first_batch", "check_starts", "start_state", "staying_at_start"]

#: On noisy measurements secant steps go on below the tolerance until the measured distance
#: is below this fraction of it, so that the success they confirm has a margin (the choice
#: and its figures: the docs' method page).
NOISY_SECANT_END = 0.5


def staying_at_start(
    env: Environment, learner: _core.Learner, start: np.ndarray, initial_distance: float
) -> Trajectories | None:
    """The noise-free rollout of commanding the start pose at every step, known without
    moving where the action is the next state (``env.action_is_next_state``); for the task
    model with the tool points ``(1, T+1, P, 3)``, so None when the environment does not report
    them, or when the action is not the next state."""
    if not (action_is_next_state(env) and learner.action_dim == learner.state_dim):
        return None  # only a commanded start pose is known to keep the arm where it is
    horizon = learner.horizon
    tool_points = None
    if learner.cost_model == "task":
        if not reports_tool_points(env):
            return None
        points = np.asarray(env.tool_points(start), dtype=np.float64)
        tool_points = np.repeat(points[None, None], horizon + 1, axis=1)
    return Trajectories(
        states=np.repeat(start[None, None], horizon + 1, axis=1),
        actions=np.repeat(start[None, None], horizon, axis=1),
        distances=np.full((1, horizon + 1), initial_distance),
        tool_points=tool_points,
    )


def _observe_start(
    learner: _core.Learner, at_start: Trajectories | None, costs: Callable[[np.ndarray], np.ndarray]
) -> None:
    """Tells a fresh learner with sample reuse the start pose's rollout, known without moving:
    one sample of its first fit, one rollout less in its first batch."""
    if at_start is not None and learner.reuse > 0 and _is_fresh(learner):
        states, actions, points = at_start.states, at_start.actions, at_start.tool_points
        learner.observe(states, actions, costs(at_start.distances), tool_points=points)


def before_first_batch(env: Environment, learner: _core.Learner, start: np.ndarray) -> _core.Learner:
    """A copy of ``learner`` as ``learn(env, learner)`` has it when it samples its first batch
    from the measured ``start`` (with sample reuse, the start pose's rollout observed), for a
    driver that predicts that batch (``python -m ilqg_rs arm --dry-run``). Moves nothing.

    Raises:
        ValueError: ``start`` is not a finite ``(n,)`` state like ``learner.x0``."""
    start = np.asarray(start, dtype=np.float64)
    if start.shape != learner.x0.shape or not np.all(np.isfinite(start)):
        got = np.round(start, 6).tolist()
        raise ValueError(f"start: expected a finite state of shape {learner.x0.shape}, got {got}")
    prepared = copy.deepcopy(learner)
    v, alpha = cost_settings(prepared, None, None)
    at_start = staying_at_start(env, prepared, start, float(env.distance(start)))
    _observe_start(prepared, at_start, lambda d: _core.distance_cost(d, v, alpha))
    return prepared


def _is_fresh(learner: _core.Learner) -> bool:
    """Whether the learner has taken no step and keeps no samples, and its controller
    commands the start pose."""
    unused = learner.iteration == 0 and len(learner.reuse_weights) == 0
    return unused and _stays_at_start(learner.controller, learner.x0)


def _stays_at_start(controller: _core.LinearGaussian, x0: np.ndarray) -> bool:
    """Whether the controller's mean commands exactly the start pose at every step from it
    (and its envelope, if any, lets that command through unchanged)."""
    envelope = controller.envelope
    if envelope is not None and not envelope.contains(x0, x0):
        return False
    return bool(np.all(controller.K == 0.0) and np.all(controller.k == x0[None, :]))


def start_state(env: Environment, learner: _core.Learner, start_tolerance: float) -> np.ndarray:
    """``env.reset()``, which must lie within ``start_tolerance`` of the learner's ``x0``."""
    start = np.asarray(env.reset(), dtype=np.float64)
    check_starts(start[None], learner.x0, start_tolerance)
    return start


def check_starts(starts: np.ndarray, x0: np.ndarray, start_tolerance: float) -> None:
    """Every measured start ``(N, n)`` within ``start_tolerance`` of ``x0``, or a ValueError
    naming both."""
    if starts.shape[1:] != x0.shape:
        raise ValueError(f"env: measured starts of shape {starts.shape[1:]}, expected {x0.shape} like x0")
    offsets = np.abs(starts - x0)
    if not np.all(offsets <= start_tolerance):
        row, joint = np.unravel_index(int(np.argmax(np.where(np.isfinite(offsets), offsets, np.inf))), offsets.shape)
        raise ValueError(
            f"learner: x0 = {np.round(x0, 6).tolist()} differs from the environment's measured start "
            f"{np.round(starts[row], 6).tolist()} by {offsets[row, joint]:.4g} at coordinate {joint}, more than "
            f"start_tolerance = {start_tolerance:g}"
        )


@dataclasses.dataclass
class Run:
    """What every iteration of one ``learn`` call shares."""

    env: Environment
    learner: _core.Learner
    recorder: Recorder
    setup: RunSetup
    #: The noise-free rollout of a controller that keeps the start pose (None: run it).
    at_start: Trajectories | None

    @property
    def task(self) -> bool:
        return self.learner.cost_model == "task"

    def costs(self, distances: np.ndarray) -> np.ndarray:
        return self.setup.costs(distances)

    def iteration(self, iteration: int, distance: float, before: Row | None, restart: bool) -> Row:
        """Runs iteration ``iteration`` from a controller at noise-free ``distance`` (mm) after
        the row ``before`` (None for the first): the batch, then the candidates (line search)
        or one evaluation; returns its row."""
        clock, credit = motion_time(self.env), self.recorder.motion_credit
        batch, update = self.batch(iteration)
        measured = None  # a new measurement of the kept controller's distance, if any
        secant = (0, 0)
        if self.learner.step_rule == "line_search":
            if self.learner.awaits_evaluation:
                update, measured, evaluations = self.candidates(iteration)
                measured, secant = self.secant_steps(iteration, measured)
                evaluations += secant[0]
            else:  # the step failed: no candidates, the controller and its distance stay
                evaluations = 0
        elif getattr(update, "failure", None) is not None:
            evaluations = 0  # the controller stays: its distance is known
        else:
            measured, evaluations = self.evaluation(iteration), 1
        outcome = None
        if measured is not None:
            distance = measured
            if measured < self.setup.tolerance:
                outcome = self.confirm(iteration, measured)
                distance = outcome.distance
                evaluations += outcome.rollouts
        if self.learner.step_rule == "line_search" and not self.setup.confirmation.exact:
            # On noisy measurements the kept score is a lucky one: measure it afresh next time.
            self.learner.remeasure_baseline()
        used = len(batch.states) + evaluations
        # The moves made now, and those of the rollouts read back from the run log.
        moved = None if clock is None else motion_time(self.env)
        reused = self.recorder.motion_credit - credit
        seconds = None if clock is None or moved is None else moved - clock + reused
        return Row(
            iteration=iteration,
            rollouts=used,
            total_rollouts=(before.total_rollouts if before else 0) + used,
            epsilon=update.epsilon,
            next_epsilon=update.next_epsilon,
            eta=update.eta,
            kl=update.kl,
            accepted=update.accepted,
            mean_cost=update.batch_cost,
            distance=distance,
            batch_size=int(batch.states.shape[0]),
            batch_distance=float(np.median(batch.distances[:, -1])),
            spread=batch.spread(),
            cost_r2=float(np.mean(update.cost_r2)) if update.cost_r2 else None,
            message=update.message,
            failure=getattr(update, "failure", None),
            secant_steps=secant[0],
            secant_accepted=secant[1],
            motion_time=seconds,
            **(outcome.as_row() if outcome is not None else {"confirmed": False}),
            restart=restart,
            total_motion_time=_total_motion_time(before, seconds),
        )

    def confirm(self, iteration: int, first: float) -> Confirmation:
        """Confirms (or refutes) that the kept controller, measured at ``first`` mm, is within
        the tolerance: more noise-free rollouts of it as the rule asks."""
        repeats = iter(range(self.setup.confirmation.max_measurements))

        def measure() -> float:
            index = next(repeats)
            traj = self.noise_free(self.learner.controller, iteration, "confirmation", index)
            return float(traj.distances[0, -1])

        rule = self.setup.confirmation
        return confirm(
            first,
            measure,
            self.setup.tolerance,
            exact=rule.exact,
            confidence=rule.confidence,
            max_measurements=rule.max_measurements,
        )

    def batch(self, iteration: int) -> tuple[Trajectories, Any]:
        """The batch of the current controller and the learner's ``tell`` on it (or both from
        the run log, when it holds this iteration past ``tell``)."""
        told = self.recorder.told(iteration)
        if told is not None:
            return told  # resumed after tell: the learner holds its state
        learner = self.learner
        _observe_start(learner, self.at_start, self.costs)
        batch = self.rollouts(learner.controller, learner.sample_noise(), iteration, "batch")
        update = learner.tell(
            batch.states,
            batch.actions,
            self.costs(batch.distances),
            tool_points=batch.tool_points if self.task else None,
        )
        self.recorder.record_told(iteration, update)
        return batch, update

    def candidates(self, iteration: int) -> tuple[_core.Update, float | None, int]:
        """Line search: one noise-free rollout of each candidate, in order, until the learner
        has enough or one reaches the tolerance. Returns the update, the noise-free distance of
        the candidate kept (None when none is) and the rollouts run."""
        learner = self.learner
        evaluated: list[Trajectories] = []
        costs: list[np.ndarray] = []
        evaluations = 0
        for index, candidate in enumerate(learner.candidates):
            is_baseline = index == 0 and learner.baseline_cost is None
            if is_baseline and self.at_start is not None and _stays_at_start(candidate, learner.x0):
                # Commanding the start pose keeps the arm where it is: its noise-free
                # rollout is known without moving.
                traj = self.at_start
            else:
                traj = self.noise_free(candidate, iteration, "candidate", index)
                evaluations += 1
            evaluated.append(traj)
            costs.append(self.costs(traj.distances[0]))
            if not is_baseline and traj.distances[0, -1] < self.setup.tolerance:
                break  # the goal is reached: the remaining candidates need no rollout
            if learner.evaluation_complete(np.array(costs)):
                break
        kept = Trajectories.concatenate(evaluated)
        update = learner.evaluate(
            np.array(costs),
            states=kept.states if self.task else None,
            tool_points=kept.tool_points if self.task else None,
        )
        distance = None if update.selected is None else float(kept.distances[update.selected, -1])
        return update, distance, evaluations

    def secant_steps(self, iteration: int, measured: float | None) -> tuple[float | None, tuple[int, int]]:
        """The secant steps the learner proposes after its line search, one noise-free rollout
        each, until it proposes none or one reaches the tolerance (on noisy measurements
        ``NOISY_SECANT_END`` of it). Returns the noise-free distance of the controller kept
        (``measured`` if no step was accepted) and the steps run and accepted."""
        learner = self.learner
        steps = accepted = 0
        tolerance = self.setup.tolerance
        goal = tolerance if self.setup.confirmation.exact else NOISY_SECANT_END * tolerance
        while learner.awaits_evaluation:
            if measured is not None and measured < goal:
                learner.end_secant_steps()
                break
            (candidate,) = learner.candidates
            traj = self.noise_free(candidate, iteration, "secant", steps)
            steps += 1
            update = learner.evaluate(
                self.costs(traj.distances[0])[None],
                states=traj.states if self.task else None,
                tool_points=traj.tool_points if self.task else None,
            )
            if update.accepted:
                accepted += 1
                measured = float(traj.distances[0, -1])
        return measured, (steps, accepted)

    def evaluation(self, iteration: int) -> float:
        """The other step rules: the noise-free final distance of the new controller."""
        return float(self.noise_free(self.learner.controller, iteration, "evaluation", 0).distances[0, -1])

    def noise_free(self, controller: _core.LinearGaussian, iteration: int, phase: str, index: int) -> Trajectories:
        noise = np.zeros((1, self.learner.horizon, self.learner.action_dim))
        return self.rollouts(controller, noise, iteration, phase, index)

    def rollouts(
        self, controller: _core.LinearGaussian, noise: np.ndarray, iteration: int, phase: str, first: int = 0
    ) -> Trajectories:
        """The rollouts (run, or read back from the run log), their measured starts checked."""
        trajectories = self.recorder.run(controller, noise, iteration, phase, first)
        check_starts(trajectories.states[:, 0], self.learner.x0, self.setup.start_tolerance)
        return trajectories


def _total_motion_time(before: Row | None, seconds: float | None) -> float | None:
    """The seconds of motion up to and including an iteration that moved for ``seconds``
    after the row ``before`` (None when the environment does not report its motion time)."""
    if seconds is None:
        return None
    return ((before.total_motion_time if before else 0.0) or 0.0) + seconds
