"""The robot's time: every move counted at the speed limits, the relative velocity and settling."""

from __future__ import annotations

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.envs import IIWA_MAX_JOINT_SPEED, IiwaPositioning


def test_a_move_takes_its_slowest_joint_plus_settling():
    env = IiwaPositioning.situation("S", settle_time=0.3, relative_velocity=0.1)
    start = np.zeros(7)
    command = np.array([10.0, 0, 0, 75.0, 0, 0, 0])  # A4 at 75 deg/s x 0.1: 10 s, A1 takes 1.18 s
    assert env.move_duration(start, command) == pytest.approx(75.0 / (0.1 * 75.0) + 0.3)
    assert env.move_duration(start, start) == 0.0
    both = env.move_duration(np.zeros((2, 7)), np.stack([command, -2 * command]))
    np.testing.assert_allclose(both, [10.3, 20.3])


def test_steps_and_resets_add_their_moves():
    env = IiwaPositioning.situation("S", settle_time=0.5)
    assert env.motion_time == 0.0
    u = np.full(7, 8.5)  # A4's 75 deg/s is the slowest: 8.5 / 75 s
    env.step(u)
    env.reset()
    assert env.motion_time == pytest.approx(2 * (8.5 / 75.0 + 0.5))


def test_batched_rollouts_count_the_way_back_between_rollouts():
    env = IiwaPositioning.situation("R")
    learner = ilqg_rs.Learner(env.x0, horizon=2, seed=0)
    noise = learner.sample_noise(5)
    batch = env.rollouts(learner.controller, noise)
    # by hand: rollout i starts by going back from where rollout i-1 ended (the first from x0,
    # where the arm is: no move)
    ends = np.concatenate([env.x0[None], batch.true_states[:-1, -1]])
    for i in range(5):
        expected = env.move_duration(ends[i], env.x0) + sum(
            env.move_duration(batch.true_states[i, t], batch.actions[i, t]) for t in range(2)
        )
        assert batch.durations[i] == pytest.approx(expected)
    assert env.motion_time == pytest.approx(batch.durations.sum())
    assert np.all(batch.durations > 0)


def test_history_counts_the_motion_of_every_iteration():
    env = IiwaPositioning.situation("R")
    history = ilqg_rs.learn(env, ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0))
    times = [row["motion_time"] for row in history.rows]
    assert all(t > 0 for t in times)
    np.testing.assert_allclose(np.cumsum(times), [row["total_motion_time"] for row in history.rows])
    assert history.motion_time == pytest.approx(env.motion_time)
    assert history.summary()["motion_time"] == history.motion_time


def test_an_environment_without_a_clock_reports_none():
    class Plain:
        state_dim = action_dim = 1

        def reset(self):
            return np.zeros(1)

        def step(self, u):
            return np.asarray(u, dtype=float)

        def distance(self, x):
            return float(abs(x[0] - 1.0))

    history = ilqg_rs.learn(Plain(), ilqg_rs.Learner(np.zeros(1), horizon=1, n_samples=8, seed=0), max_iterations=1)
    assert history.rows[0]["motion_time"] is None and history.motion_time is None


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5, float("nan"), "fast"])
def test_a_bad_relative_velocity_is_refused(bad):
    with pytest.raises(ValueError, match="relative_velocity"):
        IiwaPositioning.situation("S", relative_velocity=bad)


def test_the_physics_ramp_runs_at_the_relative_velocity():
    fast = IiwaPositioning.situation("S", mode="physics", n_threads=1)
    slow = IiwaPositioning.situation("S", mode="physics", relative_velocity=0.5, n_threads=1)
    command = np.array([0.0, 0.0, 0.0, 7.5, 0.0, 0.0, 0.0])  # 0.1 s of ramp at full speed
    for env in (fast, slow):
        np.testing.assert_allclose(env.step(command), command, atol=1e-3)
    assert slow.motion_time == pytest.approx(7.5 / (0.5 * IIWA_MAX_JOINT_SPEED[3]) + 1.5)
    assert fast.motion_time == pytest.approx(0.1 + 1.5)


def test_a_slower_ramp_lags_less_behind_its_command():
    # With almost no settling, the servo's lag at the end of the ramp shows the ramp's speed.
    command = np.array([0.0, 0.0, 0.0, 15.0, 0.0, 0.0, 0.0])
    lags = []
    for velocity in (1.0, 0.25):
        env = IiwaPositioning.situation("S", mode="physics", settle_time=0.002, relative_velocity=velocity, n_threads=1)
        lags.append(abs(env.step(command)[3] - 15.0))
        env.close()
    assert lags[1] < 0.5 * lags[0]


def test_a_resumed_run_counts_the_motion_of_the_rollouts_it_reads_back(tmp_path):
    import json

    def run(path):
        env = IiwaPositioning.situation("R")
        learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
        return ilqg_rs.learn(env, learner, progress=False, log=path)

    reference = run(tmp_path / "whole.jsonl")
    records = [json.loads(line) for line in (tmp_path / "whole.jsonl").read_text().splitlines()]
    logged = sum(r["motion_time"] for r in records if r["kind"] == "rollout")
    assert logged == pytest.approx(reference.motion_time)
    # Cut inside the second iteration, after its batch and its first secant step: the resumed
    # run reuses those rollouts and their time.
    lines = (tmp_path / "whole.jsonl").read_text().splitlines(keepends=True)
    told = [i for i, r in enumerate(records) if r["kind"] == "told"][1]
    secant = next(i for i, r in enumerate(records) if i > told and r.get("phase") == "secant")
    (tmp_path / "cut.jsonl").write_text("".join(lines[: secant + 1]))
    resumed = run(tmp_path / "cut.jsonl")
    assert [r["distance"] for r in resumed.rows] == [r["distance"] for r in reference.rows]
    # The same moves but one: the fresh arm starts at x0, so its first move back is not made.
    back = reference.motion_time - resumed.motion_time
    assert 0 <= back < 0.05 * reference.motion_time
