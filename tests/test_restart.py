"""A run that stalls far from the target begins anew: ``Learner.restart`` and the rule in
``learn`` that calls it (``ilqg_rs.loop.stalled``)."""

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning
from ilqg_rs.loop import STALL_FLOOR, STALL_ITERATIONS, STALL_SHRINK, stalled
from ilqg_rs.loop.prepare import _check_restarts
from test_runlog import Crash, Flaky

#: A seed of S whose path drives joint 1 to its limit and holds the run 60 mm from the target.
TRAPPED_SEED = 31


def task_learner(env, seed):
    return ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed)


# ------------------------------------------------------------------ the rule


def test_two_iterations_that_take_off_less_than_a_tenth_far_from_the_target_are_a_stall():
    assert (STALL_ITERATIONS, STALL_SHRINK, STALL_FLOOR) == (2, 0.9, 10.0)
    assert stalled([1072.2, 93.5, 61.2, 60.9, 60.8], tolerance=0.1)
    # One slow iteration is not a stall, nor two with good progress between them.
    assert not stalled([1072.2, 93.5, 61.2, 60.9], tolerance=0.1)
    assert not stalled([100.0, 95.0, 50.0, 49.0], tolerance=0.1)
    # Just past the shrink factor in either iteration: progress.
    assert not stalled([100.0, 89.9, 85.0], tolerance=0.1)
    assert not stalled([100.0, 95.0, 85.4], tolerance=0.1)
    assert stalled([100.0, 95.0, 85.6], tolerance=0.1)
    # Near the target slow iterations are the noise's, not a trap: not below 10 tolerances.
    assert not stalled([5.0, 0.99, 0.98, 0.97], tolerance=0.1)
    assert stalled([50.0, 9.9, 9.8, 9.7], tolerance=0.5)
    assert not stalled([50.0, 9.9, 9.8, 9.7], tolerance=1.0)
    # Too short to tell.
    assert not stalled([60.0, 60.0], tolerance=0.1) and not stalled([], tolerance=0.1)


@pytest.mark.parametrize(
    "distances,tolerance,name",
    [
        ([100.0, float("nan"), 95.0], 0.1, "distances"),
        ([100.0, float("inf"), 95.0], 0.1, "distances"),
        ([100.0, -1.0, 95.0], 0.1, "distances"),
        ([[100.0, 95.0, 94.0]], 0.1, "distances"),
        (["far", "near"], 0.1, "distances"),
        ([100.0, 95.0, 94.0], 0.0, "tolerance"),
        ([100.0, 95.0, 94.0], float("nan"), "tolerance"),
    ],
)
def test_bad_input_to_the_stall_rule_names_the_argument(distances, tolerance, name):
    with pytest.raises(ValueError, match=f"^{name}: expected"):
        stalled(distances, tolerance)


# ------------------------------------------------------------------ Learner.restart


def test_a_restarted_learner_is_a_new_learner_with_the_new_seed_that_keeps_counting_rollouts():
    env = IiwaPositioning.situation("R")
    learner = task_learner(env, seed=5)
    ilqg_rs.learn(env, learner, progress=False, max_iterations=1)
    assert learner.iteration == 1 and len(learner.reuse_weights) > 0
    rollouts = learner.rollouts
    learner.restart(77)
    fresh = task_learner(env, seed=77)
    assert learner.seed == 77 and learner.iteration == 0 and learner.rollouts == rollouts
    assert learner.epsilon == fresh.epsilon and learner.eta is None and not learner.awaits_evaluation
    np.testing.assert_array_equal(learner.controller.k, fresh.controller.k)
    np.testing.assert_array_equal(learner.controller.cov, fresh.controller.cov)
    assert len(learner.reuse_weights) == 0 and learner.batch_size == fresh.batch_size
    # The same noise as the new learner's: it explores the same first batch.
    np.testing.assert_array_equal(learner.sample_noise(), fresh.sample_noise())
    # Its settings stay, the bounds learn gave it among them.
    assert learner.bounds is not None and np.array_equal(learner.bounds, env.joint_limits)


def test_a_restart_drops_pending_candidates():
    env = IiwaPositioning.situation("R")
    learner = task_learner(env, seed=5)
    batch = env.rollouts(learner.controller, learner.sample_noise())
    learner.tell(batch.states, batch.actions, ilqg_rs.distance_cost(batch.distances), tool_points=batch.tool_points)
    assert learner.awaits_evaluation
    learner.restart(6)
    assert not learner.awaits_evaluation and learner.candidates == []


@pytest.mark.parametrize("seed", [-1, 2**64, 1.5, "7", None])
def test_a_bad_restart_seed_names_the_argument(seed):
    learner = task_learner(IiwaPositioning.situation("R"), seed=5)
    with pytest.raises((ValueError, TypeError), match="seed"):
        learner.restart(seed)
    assert learner.seed == 5


# ------------------------------------------------------------------ learn


def test_a_trapped_run_restarts_once_and_reaches_the_target():
    env = IiwaPositioning.situation("S")
    held = ilqg_rs.learn(env, task_learner(env, TRAPPED_SEED), progress=False, restarts=0)
    assert not held.converged and held.final_distance > 50
    assert not any(row["restart"] for row in held.rows)

    env = IiwaPositioning.situation("S")  # its clock from the start pose, as the held run's
    learner = task_learner(env, TRAPPED_SEED)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged and history.final_distance < 0.1
    restarted = [row["iteration"] for row in history.rows if row["restart"]]
    assert len(restarted) == 1 and history.restarts == 1 and held.restarts == 0
    first = restarted[0]
    # The rows before it are the held run's, and they had stalled.
    assert history.rows[: first - 1] == held.rows[: first - 1]
    assert stalled(list(history.distances[:first]), 0.1)
    assert not stalled(list(history.distances[: first - 1]), 0.1)
    # The restarted learner starts from the start pose: its first step is measured from there.
    assert history.rows[first - 1]["distance"] > 5 * history.rows[first - 2]["distance"]
    # Every rollout counts, those of the abandoned path too.
    totals = [row["total_rollouts"] for row in history.rows]
    assert totals == list(np.cumsum([row["rollouts"] for row in history.rows]))
    assert learner.seed not in (TRAPPED_SEED, TRAPPED_SEED + 1)
    # Reproducible: the seed of the restart is derived from the run's.
    env = IiwaPositioning.situation("S")
    again = ilqg_rs.learn(env, task_learner(env, TRAPPED_SEED), progress=False)
    assert again.rows == history.rows


def test_runs_that_progress_never_restart():
    env = IiwaPositioning.situation("R")
    history = ilqg_rs.learn(env, task_learner(env, 0), progress=False)
    assert history.converged and not any(row["restart"] for row in history.rows)


def test_restarts_default_to_one_for_the_task_model_with_the_line_search_only():
    env = IiwaPositioning.situation("R")
    assert _check_restarts(task_learner(env, 0), None) == 1
    assert _check_restarts(task_learner(env, 0), 3) == 3
    assert _check_restarts(ilqg_rs.Learner(env.x0, seed=0), None) == 0
    paper = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, step_rule="paper")
    assert _check_restarts(paper, None) == 0


@pytest.mark.parametrize("restarts", [-1, 1.0, True, "1"])
def test_bad_restarts_are_refused_before_any_rollout(restarts):
    env = Flaky(0)  # any move would raise
    with pytest.raises(ValueError, match="restarts"):
        ilqg_rs.learn(env, task_learner(env.env, 3), progress=False, restarts=restarts)


def test_a_run_that_crashes_around_its_restart_resumes_to_the_same_history(tmp_path):
    # Rolled out move by move (no batched path) the floats differ: seed 89 is trapped there.
    env, seed = IiwaPositioning.situation("S"), 89
    reference = ilqg_rs.learn(Flaky(10**9, env), task_learner(env, seed), progress=False)
    assert any(row["restart"] for row in reference.rows)
    path = tmp_path / "run.jsonl"
    crashes = 0
    while True:
        try:
            history = ilqg_rs.learn(Flaky(11, env), task_learner(env, seed), progress=False, log=path)
            break
        except Crash:
            crashes += 1
    assert crashes > 5
    assert history.rows == reference.rows
    # A crash right after the restarted learner's first batch was told: the log holds the
    # restarted learner after tell, which the resumed run takes.
    first = next(row["iteration"] for row in reference.rows if row["restart"])
    told = reference.rows[first - 2]["total_rollouts"] + reference.rows[first - 1]["batch_size"]
    path = tmp_path / "after_tell.jsonl"
    with pytest.raises(Crash):
        ilqg_rs.learn(Flaky(told, env), task_learner(env, seed), progress=False, log=path)
    resumed = ilqg_rs.learn(Flaky(10**9, env), task_learner(env, seed), progress=False, log=path)
    assert resumed.rows == reference.rows
