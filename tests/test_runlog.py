"""Runs that lose nothing: ``learn(..., log=path)`` writes every rollout and update, and resumes
after a crash or a dropped link without repeating completed rollouts."""

import json

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.arm import ArmConnectionError, FakeKstServer, KstArm
from ilqg_rs.envs import R_TCP_OFFSET, IiwaPositioning
from ilqg_rs.runlog import RunLog


class Crash(Exception):
    pass


class Flaky:
    """A reset/step environment (no batched path) that dies after ``budget`` moves."""

    def __init__(self, budget):
        self.env = IiwaPositioning.situation("R")
        self.budget, self.moves = budget, 0
        self.state_dim, self.action_dim = self.env.state_dim, self.env.action_dim
        self.joint_limits, self.target_points = self.env.joint_limits, self.env.target_points

    def reset(self):
        return self.env.reset()

    def step(self, u):
        if self.moves >= self.budget:
            raise Crash()
        self.moves += 1
        return self.env.step(u)

    def distance(self, x):
        return self.env.distance(x)

    def tool_points(self, x):
        return self.env.tool_points(x)


def learner(cost_model, seed=3):
    env = IiwaPositioning.situation("R")
    options = {"targets": env.target_points} if cost_model == "task" else {}
    return ilqg_rs.Learner(env.x0, cost_model=cost_model, seed=seed, **options)


def run_until_done(path, cost_model, budget):
    """Reruns learn() on a fresh crashing environment until it finishes; counts the moves."""
    moves = crashes = 0
    while True:
        env = Flaky(budget)
        try:
            history = ilqg_rs.learn(env, learner(cost_model), progress=False, log=path)
            return history, moves + env.moves, crashes
        except Crash:
            moves += env.moves
            crashes += 1


@pytest.mark.parametrize("cost_model,budget", [("task", 13), ("state", 97)])
def test_a_crashing_run_resumes_to_the_same_history(tmp_path, cost_model, budget):
    reference_env = Flaky(10**9)
    reference = ilqg_rs.learn(reference_env, learner(cost_model), progress=False)
    history, moves, crashes = run_until_done(tmp_path / "run.jsonl", cost_model, budget)
    assert crashes >= 2
    assert history.converged and reference.converged
    assert history.rows == reference.rows  # the same iterations, distances and rollout counts
    horizon = reference.settings["horizon"]
    # Completed rollouts are never repeated: only the rollout in progress at each crash is.
    assert reference_env.moves <= moves <= reference_env.moves + crashes * (horizon - 1)


def test_the_log_holds_every_rollout_and_the_learner_after_each_update(tmp_path):
    path = tmp_path / "run.jsonl"
    history = ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=path)
    records = RunLog(path).records
    assert records[0]["kind"] == "start"
    rollouts = [r for r in records if r["kind"] == "rollout"]
    assert len(rollouts) == history.rollouts
    updates = [r for r in records if r["kind"] == "update"]
    assert [u["row"] for u in updates] == history.rows
    final = ilqg_rs.Learner(np.zeros(7))
    final.__setstate__(updates[-1]["learner"])
    assert final.iteration == history.iterations


def test_resuming_a_finished_run_runs_nothing(tmp_path):
    path = tmp_path / "run.jsonl"
    first = ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=path)
    idle = Flaky(0)  # any move would raise
    again = ilqg_rs.learn(idle, learner("task"), progress=False, log=path)
    assert again.rows == first.rows and again.converged


def test_a_torn_last_line_is_ignored(tmp_path):
    path = tmp_path / "run.jsonl"
    with pytest.raises(Crash):
        ilqg_rs.learn(Flaky(20), learner("task"), progress=False, log=path)
    with open(path, "a", encoding="utf-8") as handle:
        handle.write('{"kind": "rollout", "phase": "bat')  # the process died mid-write
    history, _, _ = run_until_done(path, "task", 10**9)
    assert history.converged


def test_a_log_of_another_learner_is_refused(tmp_path):
    path = tmp_path / "run.jsonl"
    with pytest.raises(Crash):
        ilqg_rs.learn(Flaky(20), learner("task", seed=3), progress=False, log=path)
    with pytest.raises(ValueError, match="different learner"):
        ilqg_rs.learn(Flaky(20), learner("task", seed=4), progress=False, log=path)


def test_a_file_that_is_not_a_log_is_refused(tmp_path):
    path = tmp_path / "notes.jsonl"
    path.write_text(json.dumps({"hello": 1}) + "\n")
    with pytest.raises(ValueError, match="not an ilqg_rs run log"):
        ilqg_rs.learn(Flaky(20), learner("task"), progress=False, log=path)


@pytest.mark.timeout(120)
def test_a_dropped_link_ends_cleanly_and_the_run_resumes_over_a_new_connection(tmp_path):
    x0 = np.array([140.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    target = np.array([-600.0, 400.0, 750.0])
    sim = IiwaPositioning(target, x0=x0, mode="physics", tcp_offset=R_TCP_OFFSET, n_threads=1)
    limits = sim.joint_limits
    envelope = ilqg_rs.SafetyEnvelope(limits[:, 0] + 2, limits[:, 1] - 2, max_step=75.0, center=x0, max_distance=100.0)
    path = tmp_path / "arm.jsonl"
    timeouts = dict(connect_timeout=2.0, reply_timeout=1.0, move_timeout=5.0)

    def attempt(server, resume=False):
        # A resumed run finds the arm where the link dropped: return_to_start lets reset()
        # bring it back through the envelope instead of refusing to start.
        with KstArm(
            "127.0.0.1",
            server.port,
            target=target,
            x0=x0,
            tcp_offset=R_TCP_OFFSET,
            envelope=envelope,
            return_to_start=resume,
            **timeouts,
        ) as arm:
            learner_ = ilqg_rs.Learner(x0, cost_model="task", targets=arm.target_points, seed=1, envelope=envelope)
            return ilqg_rs.learn(arm, learner_, progress=False, log=path)

    with FakeKstServer(sim, drop_after=120) as server:  # the link drops in the second iteration
        with pytest.raises(ArmConnectionError):
            attempt(server)
        logged = [r for r in RunLog(path).records if r["kind"] == "rollout"]
        assert len(logged) > 0
        moves_before = len(server.moves)
        with pytest.raises(ilqg_rs.arm.ArmStartMismatch):
            attempt(server)  # without return_to_start the client refuses: the arm is not at x0
        history = attempt(server, resume=True)  # a new connection; the server accepts it
    assert history.converged, history
    # The resumed attempt ran only the rollouts the log did not have: each is a move back to x0
    # and T = 1 move out, plus the envelope-limited way back to x0 at the start.
    assert len(server.moves) - moves_before <= 2 * (history.rollouts - len(logged)) + 4
    for before, commanded in server.moves:
        assert envelope.contains(commanded, before)
