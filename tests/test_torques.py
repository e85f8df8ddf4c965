"""Learning through torques: open-loop steps where the action is not the next state, the
bundled iiwa driven by joint torques, and Gymnasium's Reacher-v5."""

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning, IiwaTorque
from problems import PointMass


def _point_mass_learner(**options):
    env = PointMass()
    learner = ilqg_rs.Learner(
        env.reset(), u0=np.zeros(2), horizon=3, cost_model="task", targets=env.target_points, seed=1, **options
    )
    return env, learner


# ---------------------------------------------------------------------------------------------
# Open-loop steps
# ---------------------------------------------------------------------------------------------


def test_learn_drops_the_feedback_of_the_line_search_where_the_action_is_not_the_next_state():
    env, learner = _point_mass_learner()
    assert learner.feedback and not learner.feedback_given  # by hand: the LQR's controllers
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged and env.final_distance(learner) < 0.1
    assert learner.feedback is False and learner.feedback_given
    assert np.all(learner.controller.K == 0.0)
    assert history.settings["cost_model"] == "task"


@pytest.mark.parametrize("step_rule", ["paper", "gps"])
def test_the_rules_judged_by_the_batch_keep_their_feedback(step_rule):
    env, learner = _point_mass_learner(step_rule=step_rule)
    ilqg_rs.learn(env, learner, progress=False, max_iterations=2)
    assert learner.feedback and not learner.feedback_given


def test_a_position_commanded_arm_keeps_its_feedback():
    env = IiwaPositioning.situation("S")
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    ilqg_rs.learn(env, learner, progress=False, max_iterations=1)
    assert learner.feedback and not learner.feedback_given


def test_a_given_feedback_is_kept_and_checked():
    env, learner = _point_mass_learner(feedback=True)
    ilqg_rs.learn(env, learner, progress=False, max_iterations=1)
    assert learner.feedback and learner.feedback_given
    with pytest.raises(RuntimeError, match="feedback"):
        learner.feedback = False  # after the first step
    with pytest.raises(TypeError, match="feedback"):
        ilqg_rs.Learner(np.zeros(2), feedback="no")
    fresh = ilqg_rs.Learner(np.zeros(2))
    fresh.feedback = False
    assert not fresh.feedback and fresh.feedback_given
    fresh.feedback = None
    assert fresh.feedback and not fresh.feedback_given


def test_open_loop_candidates_follow_the_closed_loop_path_on_a_linear_system():
    # Exact fits (a linear system, no ridge): the open-loop candidate's true path is the
    # closed-loop one's, rolled out independently of the model.
    env = PointMass()
    closed, opened = (
        ilqg_rs.Learner(
            env.reset(),
            u0=np.zeros(2),
            horizon=3,
            cost_model="task",
            targets=env.target_points,
            seed=4,
            ridge=0.0,
            feedback=feedback,
        )
        for feedback in (True, False)
    )
    noise = closed.sample_noise()
    for learner in (closed, opened):
        batch = ilqg_rs.run_rollouts(env, learner.controller, noise)
        costs = ilqg_rs.distance_cost(batch.distances, learner.v, learner.alpha)
        learner.tell(batch.states, batch.actions, costs, tool_points=batch.tool_points)
    for c, o in list(zip(closed.candidates, opened.candidates, strict=True))[1:]:
        assert np.any(np.abs(c.K) > 1e-3) and np.all(o.K == 0.0)
        free = np.zeros((1, 3, 2))
        path_c = ilqg_rs.run_rollouts(env, c, free).states
        path_o = ilqg_rs.run_rollouts(env, o, free).states
        np.testing.assert_allclose(path_o, path_c, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# The iiwa through its torques
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def torque_env():
    with IiwaPositioning.situation("R", mode="torque", n_threads=1) as env:
        yield env


def test_the_torque_mode_is_its_own_environment(torque_env):
    assert isinstance(torque_env, IiwaTorque)
    assert (torque_env.state_dim, torque_env.action_dim) == (14, 7)
    assert not torque_env.action_is_next_state
    np.testing.assert_array_equal(torque_env.joint_limits[:, 1], [320, 320, 176, 176, 110, 40, 40])
    np.testing.assert_array_equal(torque_env.x0, [140, 0, 0, 0, 0, 0, 0] + [0] * 7)
    kinematic = IiwaPositioning.situation("R")
    assert torque_env.distance(torque_env.x0) == pytest.approx(kinematic.distance(kinematic.x0), rel=1e-12)
    identity = torque_env.identity()
    assert identity["mode"] == "torque" and identity["step_time"] == 0.05


def test_gravity_is_compensated_so_zero_torque_holds_the_arm(torque_env):
    x = torque_env.reset()
    for _ in range(20):  # a second
        x = torque_env.step(np.zeros(7))
    np.testing.assert_allclose(x, torque_env.x0, atol=1e-6)


def test_a_torque_turns_the_joint_the_way_newton_says(torque_env):
    # Joint 7 alone from rest: the first step's velocity is about torque * time / inertia;
    # the direction and the order of magnitude are the physics', not a fit.
    torque_env.reset()
    x = torque_env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    assert x[13] > 0 and x[6] > 0 and np.all(np.abs(x[7:13]) < 0.1 * x[13])


def test_batched_rollouts_equal_steps_and_report_the_clipped_torques(torque_env):
    controller = ilqg_rs.LinearGaussian(
        np.zeros((4, 7, 14)), np.full((4, 7), 30.0), np.tile(np.eye(7) * 400.0, (4, 1, 1))
    )
    noise = np.random.default_rng(0).standard_normal((3, 4, 7))
    batch = torque_env.rollouts(controller, noise)
    limits = torque_env.joint_limits
    assert np.all(batch.actions >= limits[:, 0]) and np.all(batch.actions <= limits[:, 1])
    assert np.any(batch.actions == limits[:, 1])  # 30 + 20 sigma beyond joints 6 and 7's 40 N·m
    for i in range(3):
        x = torque_env.reset()
        for t in range(4):
            x = torque_env.step(controller.act(t, x, noise[i, t]))
            np.testing.assert_array_equal(x, batch.states[i, t + 1])
    np.testing.assert_allclose(batch.distances, torque_env.distances(batch.states))


def test_the_arrival_point_leads_the_tool_point_by_its_velocity():
    with IiwaTorque(target=[500.0, 500.0, 500.0], arrival_weight=0.2, n_threads=1) as env:
        assert env.target_points.shape == (2, 3)
        x = np.concatenate([np.full(7, 10.0), np.full(7, 30.0)])
        points = env.tool_points(x)
        h = 1e-3  # an independent estimate: the tool point a millisecond later and earlier
        ahead = env.kinematics.tool_points_batch(x[:7] + h * x[7:])[0]
        behind = env.kinematics.tool_points_batch(x[:7] - h * x[7:])[0]
        np.testing.assert_allclose(points[1], points[0] + 0.2 * (ahead - behind) / (2 * h), rtol=1e-6)
        assert env.distance(x) == pytest.approx(float(np.linalg.norm(points[0] - env.target)))


def test_another_arm_in_torques_has_its_own_joints_and_limits():
    from ilqg_rs.envs import arm_model_path

    joints = [f"joint{i}" for i in range(1, 7)]
    options = {"model_path": arm_model_path("arm6"), "joint_names": joints, "n_threads": 1}
    with IiwaTorque(target=(700.0, 350.0, 400.0), x0=[0.0, 30.0, 60.0, 0.0, 60.0, 0.0], **options) as env:
        assert (env.state_dim, env.action_dim) == (12, 6)
        np.testing.assert_array_equal(env.joint_limits[:, 1], [150, 150, 150, 28, 28, 28])  # its forcerange
        x = env.reset()
        for _ in range(10):
            x = env.step(np.zeros(6))
        np.testing.assert_allclose(x, env.x0, atol=1e-6)  # its gravity compensated too
        learner = ilqg_rs.Learner(
            env.x0, u0=np.zeros(6), horizon=5, cost_model="task", targets=env.target_points, seed=0
        )
        history = ilqg_rs.learn(env, learner, progress=False, max_iterations=2)
        assert history.best_distance < history.initial_distance and not learner.feedback


def test_bad_states_and_torques_are_refused_naming_them(torque_env):
    with pytest.raises(ValueError, match="u"):
        torque_env.step(np.full(7, np.nan))
    with pytest.raises(ValueError, match="u"):
        torque_env.step(np.zeros(6))
    with pytest.raises(ValueError, match="x"):
        torque_env.distance(np.zeros(7))
    with pytest.raises(ValueError, match="x"):
        torque_env.tool_points(np.full(14, np.inf))
    with pytest.raises(ValueError, match="noise"):
        torque_env.rollouts(
            ilqg_rs.LinearGaussian(np.zeros((2, 7, 14)), np.zeros((2, 7)), np.tile(np.eye(7), (2, 1, 1))),
            np.zeros((1, 3, 7)),
        )


def test_torque_options_are_checked():
    with pytest.raises(ValueError, match="step_time"):
        IiwaTorque(target=[500.0, 500.0, 500.0], step_time=0.003)
    with pytest.raises(ValueError, match="arrival_weight"):
        IiwaTorque(target=[500.0, 500.0, 500.0], arrival_weight=-1.0)
    with pytest.raises(TypeError, match="settle_time"):
        IiwaPositioning.situation("S", mode="torque", settle_time=1.0)
    with pytest.raises(ValueError, match="n_threads"):
        IiwaTorque(target=[500.0, 500.0, 500.0], n_threads=0)
    with pytest.raises(ValueError, match="target"):
        IiwaTorque(target=[500.0, np.nan, 500.0])


def test_an_envelope_of_torques_bounds_every_torque_the_learner_commands(torque_env):
    limits = torque_env.joint_limits
    envelope = ilqg_rs.SafetyEnvelope(0.5 * limits[:, 0], 0.5 * limits[:, 1])  # half KUKA's torques
    learner = ilqg_rs.Learner(
        torque_env.x0,
        u0=np.zeros(7),
        horizon=5,
        cost_model="task",
        targets=torque_env.target_points,
        seed=0,
        envelope=envelope,
        cov_ini=400.0,  # exploration that would pass the envelope's bounds
    )
    batch = ilqg_rs.run_rollouts(torque_env, learner.controller, learner.sample_noise())
    assert np.all(np.abs(batch.actions) <= 0.5 * limits[:, 1])
    assert np.any(np.abs(batch.actions) == 0.5 * limits[:, 1])  # clipped there, not by the arm
    ilqg_rs.learn(torque_env, learner, progress=False, max_iterations=1)
    assert all(c.envelope == envelope for c in [learner.controller, *learner.candidates])


def test_learn_runs_through_the_torques_and_comes_closer(torque_env):
    learner = ilqg_rs.Learner(
        torque_env.x0, u0=np.zeros(7), horizon=10, cost_model="task", targets=torque_env.target_points, seed=0
    )
    history = ilqg_rs.learn(torque_env, learner, progress=False, max_iterations=3)
    assert history.iterations == 3 and history.best_distance < 0.5 * history.initial_distance
    assert learner.feedback is False and history.rollouts > 0


# ---------------------------------------------------------------------------------------------
# Gymnasium's Reacher-v5
# ---------------------------------------------------------------------------------------------


def test_reacher_v5_reaches_its_target_through_torques():
    pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    from ilqg_rs.envs import reacher_v5

    reached = []
    for seed in (0, 2):  # two of the 20 targets that benchmarks/torques.py measures
        env = reacher_v5(seed)
        learner = ilqg_rs.Learner(
            env.x0, u0=np.zeros(2), horizon=20, cost_model="task", targets=[[0.0, 0.0, 0.0]], seed=seed
        )
        history = ilqg_rs.learn(env, learner, progress=False)
        # The truth: the learner's torques rolled out afresh.
        final = ilqg_rs.run_rollouts(env, learner.controller, np.zeros((1, 20, 2))).distances[0, -1]
        reached.append(history.converged and final < 0.1)
    assert all(reached)
    with pytest.raises(ValueError, match="reset_seed"):
        reacher_v5(-1)
