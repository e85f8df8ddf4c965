"""The arm's real-world conditions over the KST link: noisy measurements through the fake server,
measured starts, the robot's time as the client measures it, and rollouts that stay put.

The fake server runs the physics iiwa 500 times faster than real time; the client scales its
measured motion back by the same ``time_scale``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.arm import FakeKstServer, KstArm
from ilqg_rs.arm import protocol as kst
from ilqg_rs.envs import R_TCP_OFFSET, IiwaPositioning, MeasurementNoise

X0 = np.array([140.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
TARGET = np.array([-600.0, 400.0, 750.0])
SCALE = 0.002
FAST = dict(connect_timeout=2.0, reply_timeout=1.0, time_scale=SCALE)


def physics(noise=None):
    return IiwaPositioning(
        TARGET, x0=X0, tcp_offset=R_TCP_OFFSET, mode="physics", n_threads=1, noise=noise, noise_seed=7
    )


def arm_for(server, **options):
    limits = IiwaPositioning(TARGET, x0=X0).joint_limits
    envelope = ilqg_rs.SafetyEnvelope(limits[:, 0] + 2, limits[:, 1] - 2, max_step=75.0, center=X0, max_distance=100.0)
    return KstArm(
        "127.0.0.1",
        server.port,
        target=TARGET,
        x0=X0,
        tcp_offset=R_TCP_OFFSET,
        envelope=envelope,
        **{**FAST, **options},
    )


def test_the_client_measures_the_motion_time_of_each_move():
    env = physics()
    with FakeKstServer(env, time_scale=SCALE) as server, arm_for(server, relative_velocity=0.1) as arm:
        start = arm.reset()  # the first reset commands x0 (a move of almost nothing)
        before, moves = arm.motion_time, arm.moves
        command = start + np.array([0.0, 0.0, 0.0, 7.5, 0.0, 0.0, 0.0])
        arm.step(command)
        predicted = kst.move_duration(start, command, 0.1, 1.0)  # 7.5 deg of A4 at 7.5 deg/s: 1 s
        assert predicted == pytest.approx(1.0)
        # The fake takes at least the move's time (plus its settling): never less.
        assert arm.motion_time - before >= 0.95 * predicted
        assert arm.moves == moves + 1
    env.close()


def test_learning_over_the_link_on_a_noisy_arm_is_truly_within_the_tolerance():
    noisy = physics(MeasurementNoise(encoder=0.001, repeatability=0.001, start=0.005))
    exact = IiwaPositioning(TARGET, x0=X0, tcp_offset=R_TCP_OFFSET, mode="physics", n_threads=1)
    with FakeKstServer(noisy, time_scale=SCALE) as server, arm_for(server) as arm:
        learner = ilqg_rs.Learner(X0, cost_model="task", targets=arm.target_points, seed=3, envelope=arm.envelope)
        history = ilqg_rs.learn(arm, learner, progress=False)
        # the measured starts differ from x0 (start scatter and encoder noise): accepted
        assert 0 < np.max(np.abs(arm.measured_start - X0)) < 0.1
        assert history.converged and history.rows[-1]["confirmation"] == "repeated rollouts"
        # every move of the run, but the first reset's (before the first iteration)
        assert 0.9 * arm.motion_time < history.motion_time <= arm.motion_time
    zeros = np.zeros((1, learner.horizon, 7))
    assert exact.rollouts(learner.controller.with_envelope(None), zeros).true_distances[0, -1] < 0.1
    noisy.close()
    exact.close()


def test_staying_between_rollouts_moves_much_less():
    times = {}
    for way in ("return", "stay"):
        env = physics()
        with FakeKstServer(env, time_scale=SCALE) as server, arm_for(server, between_rollouts=way) as arm:
            learner = ilqg_rs.Learner(X0, cost_model="task", targets=arm.target_points, seed=0, envelope=arm.envelope)
            history = ilqg_rs.learn(arm, learner, progress=False, max_iterations=3, start_tolerance=math.inf)
            times[way] = history.motion_time
        env.close()
    assert times["stay"] < 0.5 * times["return"]


def test_a_bad_way_between_rollouts_is_refused():
    with pytest.raises(ValueError, match="between_rollouts"):
        KstArm("127.0.0.1", 30001, target=TARGET, x0=X0, between_rollouts="wander", connect=False)
