"""Secant steps of the task model: after an accepted step, steps on the model corrected along
the move, one noise-free rollout each, before the next batch."""

from __future__ import annotations

import copy

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning, MeasurementNoise
from ilqg_rs.loop import NOISY_SECANT_END
from ilqg_rs.runlog import RunLog


def task_learner(env, seed, **options):
    return ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed, **options)


def test_secant_steps_are_on_for_the_task_model_only():
    env = IiwaPositioning.situation("R")
    assert task_learner(env, 0).secant is True
    assert task_learner(env, 0, secant=False).secant is False
    assert ilqg_rs.Learner(env.x0, seed=0).secant is False
    with pytest.raises(TypeError):
        task_learner(env, 0, secant="yes")


@pytest.mark.parametrize("situation", ["S", "R"])
def test_secant_steps_save_rollouts_and_are_counted(situation):
    env = IiwaPositioning.situation(situation, n_threads=1)
    with_secant = ilqg_rs.learn(env, task_learner(env, 2), progress=False)
    without = ilqg_rs.learn(env, task_learner(env, 2, secant=False), progress=False)
    assert with_secant.converged and without.converged
    assert with_secant.rollouts < without.rollouts and with_secant.iterations < without.iterations
    steps = [row["secant_steps"] for row in with_secant.rows]
    assert sum(steps) > 0 and all(row["secant_steps"] == 0 for row in without.rows)
    for row in with_secant.rows:
        assert 0 <= row["secant_accepted"] <= row["secant_steps"]
        # The batch, the line search's candidates and the secant steps: all counted.
        assert row["rollouts"] >= row["batch_size"] + 1 + row["secant_steps"]
    assert with_secant.rollouts == sum(row["rollouts"] for row in with_secant.rows)


def test_a_secant_step_waits_for_its_evaluation():
    env = IiwaPositioning.situation("R", n_threads=1)
    # Driven by hand, without observing the start: a batch of 9 gives the scenario below.
    learner = task_learner(env, 0, n_samples=9)
    zeros = np.zeros((1, 1, 7))
    batch = env.rollouts(learner.controller, learner.sample_noise())
    learner.tell(batch.states, batch.actions, ilqg_rs.distance_cost(batch.distances), tool_points=batch.tool_points)
    iteration = learner.iteration

    def evaluate_candidates():
        runs = [env.rollouts(c, zeros) for c in learner.candidates]
        costs = np.concatenate([ilqg_rs.distance_cost(r.distances) for r in runs])
        states = np.concatenate([r.states for r in runs])
        points = np.concatenate([r.tool_points for r in runs])
        return learner.evaluate(costs, states=states, tool_points=points)

    assert evaluate_candidates().accepted
    # The accepted step leads to a secant step: one candidate, no batch.
    assert learner.awaits_evaluation and len(learner.candidates) == 1
    assert learner.iteration == iteration + 1  # secant steps belong to the batch's iteration
    with pytest.raises(RuntimeError, match="evaluate"):
        learner.remeasure_baseline()
    with pytest.raises(RuntimeError):
        learner.tell(batch.states, batch.actions, ilqg_rs.distance_cost(batch.distances), tool_points=batch.tool_points)
    # Evaluated: here the corrected model overshoots (1059 mm against 308), so the step is
    # rejected; the epsilon stays, and one retry at a quarter of it waits, on the model
    # corrected along the rejected move.
    epsilon, before = learner.epsilon, copy.deepcopy(learner)
    controller = learner.controller
    update = evaluate_candidates()
    assert not update.accepted and "secant" in update.message
    assert learner.epsilon == epsilon and learner.awaits_evaluation
    np.testing.assert_array_equal(learner.controller.k, controller.k)
    (retry,) = learner.candidates
    assert not np.array_equal(retry.k, before.candidates[0].k)
    # The retry is taken: its epsilon becomes the learner's.
    update = evaluate_candidates()
    assert update.accepted and update.epsilon == learner.epsilon == epsilon / 4
    assert learner.iteration == iteration + 1 and learner.rollouts == before.rollouts + 2
    learner = before
    # A driver that stops drops it; the next iteration samples a batch.
    assert learner.end_secant_steps() and not learner.awaits_evaluation
    assert not learner.end_secant_steps()
    assert learner.batch_size >= 3


def test_secant_steps_lend_a_varying_start_no_influence():
    # Staying where the last rollout ended, two rollouts start apart; the secant update of the
    # dynamics keeps to the columns the batch fitted, so the controller keeps no feedback on
    # the start (updating the start's columns too, this run reported 0.52 mm as a success).
    env = IiwaPositioning.situation("R", mode="physics", between_rollouts="stay", n_threads=1)
    learner = task_learner(env, 7)
    history = ilqg_rs.learn(env, learner, progress=False, start_tolerance=np.inf, confirm=True)
    assert history.converged and sum(row["secant_accepted"] for row in history.rows) > 0
    assert np.abs(learner.controller.K).max() == 0.0
    exact = IiwaPositioning.situation("R", mode="physics", n_threads=1)
    assert float(exact.rollouts(learner.controller, np.zeros((1, 1, 7))).true_distances[0, -1]) < 0.1


def test_on_noisy_measurements_secant_steps_go_on_below_the_tolerance(tmp_path):
    # A success measured just below the tolerance seldom survives its confirmation: on noisy
    # measurements the steps go on until the kept distance is below NOISY_SECANT_END of it.
    goal = NOISY_SECANT_END * 0.1
    below_tolerance = 0
    for seed in range(8):
        env = IiwaPositioning.situation("R", noise=MeasurementNoise.arm_like(), noise_seed=seed, n_threads=1)
        log = tmp_path / f"run{seed}.jsonl"
        history = ilqg_rs.learn(env, task_learner(env, seed), progress=False, log=log)
        assert history.converged
        kept: dict[int, float] = {}  # the best measured distance of each iteration so far
        for record in RunLog(log).records:
            if record.get("phase") not in ("candidate", "secant"):
                continue
            iteration, distance = record["iteration"], float(record["distances"][-1])
            if record["phase"] == "secant":
                assert kept[iteration] >= goal
                below_tolerance += kept[iteration] < 0.1
            kept[iteration] = min(kept.get(iteration, np.inf), distance)
    assert below_tolerance > 0
