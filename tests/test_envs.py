"""Tests of the MuJoCo iiwa environment (degrees, millimetres)."""

from pathlib import Path

import mujoco
import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.envs import R_TCP_OFFSET, IiwaPositioning, Rollouts

PAPER_R_COMMAND = np.array([144.266, 25.351, 2.328, -56.812, 5.385, 24.984, 4.754])


class Controller:
    """Test double of a time-varying linear-Gaussian controller (``ilqg_rs.LinearGaussian``)."""

    def __init__(self, K, k, cov):
        self.K, self.k, self.cov = (np.asarray(a, dtype=float) for a in (K, k, cov))

    def act(self, t, x, noise=None):
        u = x @ self.K[t].T + self.k[t]
        if noise is not None:
            u = u + noise @ np.linalg.cholesky(self.cov[t]).T
        return u


def feedback_controller(x0, horizon, seed=0, scale=2.0):
    """A controller with small random gains around ``x0`` and a 1 degree exploration."""
    rng = np.random.default_rng(seed)
    K = 0.05 * rng.standard_normal((horizon, 7, 7))
    k = x0 - K @ x0 + scale * rng.standard_normal((horizon, 7))
    cov = np.tile(np.eye(7), (horizon, 1, 1))
    return Controller(K, k, cov)


def single_rollouts(env, controller, noise):
    """The same rollouts as ``env.rollouts`` through reset/step, one at a time."""
    states, actions = [], []
    for eps in noise:
        x = env.reset()
        xs, us = [x], []
        for t in range(len(eps)):
            u = controller.act(t, x[None], eps[t][None])[0]
            x = env.step(u)
            xs.append(x)
            us.append(u)
        states.append(xs)
        actions.append(us)
    return np.array(states), np.array(actions)


@pytest.fixture(scope="module")
def kinematic():
    return IiwaPositioning(target=(500.0, 500.0, 500.0))


@pytest.fixture(scope="module")
def physics():
    with IiwaPositioning.situation("R", mode="physics") as env:
        yield env


# ------------------------------------------------------------------ kinematics


@pytest.mark.parametrize(
    "q, flange",
    [
        ((0, 0, 0, 0, 0, 0, 0), (0, 0, 1306)),
        ((0, 90, 0, 0, 0, 0, 0), (946, 0, 360)),
        ((0, 0, 0, 90, 0, 0, 0), (-526, 0, 780)),
        ((0, 0, 0, 0, 0, 90, 0), (126, 0, 1180)),
        ((90, 90, 0, 0, 0, 0, 0), (0, 946, 360)),
        ((0, 45, 0, -90, 0, 45, 0), (579.8, 0, 248.1)),
    ],
)
def test_kuka_flange_positions(kinematic, q, flange):
    np.testing.assert_allclose(kinematic.flange_position(q), flange, atol=0.1)


def test_tool_points_down(kinematic):
    _, rot = kinematic.flange_pose((0, 45, 0, -90, 0, 45, 0))
    np.testing.assert_allclose(rot[:, 2], (0, 0, -1), atol=1e-9)


def test_numpy_kinematics_match_mujoco(kinematic):
    model = kinematic.model
    data = mujoco.MjData(model)
    site = model.site("flange").id
    q = np.random.default_rng(1).uniform(-170, 170, (50, 7))
    pos, rot = kinematic.flange_pose(q)
    for i in range(len(q)):
        data.qpos[:] = np.radians(q[i])
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(pos[i], 1000 * data.site_xpos[site], atol=1e-9)
        np.testing.assert_allclose(rot[i], data.site_xmat[site].reshape(3, 3), atol=1e-12)


def test_situations():
    s = IiwaPositioning.situation("S")
    np.testing.assert_array_equal(s.x0, np.zeros(7))
    np.testing.assert_array_equal(s.target, (500, 500, 500))
    np.testing.assert_array_equal(s.tcp_offset, 0)
    r = IiwaPositioning.situation("R")
    np.testing.assert_array_equal(r.x0, (140, 0, 0, 0, 0, 0, 0))
    np.testing.assert_array_equal(r.target, (-600, 400, 750))
    assert s.state_dim == s.action_dim == 7
    assert IiwaPositioning.situation("S", x0=np.ones(7)).x0[0] == 1


def test_paper_r_command_reaches_target_with_tool():
    env = IiwaPositioning.situation("R")
    assert env.distance(PAPER_R_COMMAND) < 1.0
    bare = IiwaPositioning.situation("R", tcp_offset=0.0)
    assert 25.0 < bare.distance(PAPER_R_COMMAND) < 27.0
    _, rot = env.flange_pose(PAPER_R_COMMAND)
    np.testing.assert_allclose(
        env.forward_kinematics(PAPER_R_COMMAND), env.flange_position(PAPER_R_COMMAND) + R_TCP_OFFSET * rot[:, 2]
    )


def test_tcp_offset_scalar_is_along_flange_z():
    a = IiwaPositioning((0, 0, 0), tcp_offset=100.0)
    b = IiwaPositioning((0, 0, 0), tcp_offset=(0, 0, 100.0))
    np.testing.assert_allclose(a.forward_kinematics(np.zeros(7)), (0, 0, 1406))
    np.testing.assert_allclose(a.tool_points(PAPER_R_COMMAND), b.tool_points(PAPER_R_COMMAND))


def test_several_tool_points_mean_distance():
    offsets = np.array([[0, 0, 0], [0, 0, 100.0], [50.0, 0, 0]])
    q = np.array([10, 30, -5, -60, 20, 40, 15.0])
    probe = IiwaPositioning((0, 0, 0), tool_points=offsets, target_points=np.zeros((3, 3)))
    targets = probe.tool_points(q) + np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0]])
    env = IiwaPositioning((0, 0, 0), tool_points=offsets, target_points=targets)
    assert env.distance(q) == pytest.approx(2.0)
    assert env.tool_points_batch(np.zeros((4, 2, 7))).shape == (4, 2, 3, 3)
    np.testing.assert_allclose(env.distances(np.stack([q, q])), [2.0, 2.0])


def test_batched_kinematics_match_single(kinematic):
    q = np.random.default_rng(2).uniform(-90, 90, (3, 4, 7))
    d = kinematic.distances(q)
    assert d.shape == (3, 4)
    assert d[1, 2] == pytest.approx(kinematic.distance(q[1, 2]), abs=1e-12)
    np.testing.assert_allclose(kinematic.forward_kinematics(q)[2, 3], kinematic.forward_kinematics(q[2, 3]))


def test_kinematic_step_is_exact():
    env = IiwaPositioning.situation("R")
    x0 = env.reset()
    x0[0] = 0.0  # reset returns a copy
    np.testing.assert_array_equal(env.reset(), env.x0)
    u = PAPER_R_COMMAND + 1e-7
    np.testing.assert_array_equal(env.step(u), u)
    beyond = np.array([0, 130.0, 0, 0, 0, 0, 0])  # kinematic mode clips nothing
    np.testing.assert_array_equal(env.step(beyond), beyond)


def test_kinematic_rollouts_match_steps():
    env = IiwaPositioning.situation("R")
    controller = feedback_controller(env.x0, horizon=3)
    noise = np.random.default_rng(3).standard_normal((5, 3, 7))
    batch = env.rollouts(controller, noise)
    assert isinstance(batch, Rollouts)
    assert batch.states.shape == (5, 4, 7) and batch.actions.shape == (5, 3, 7)
    assert batch.distances.shape == (5, 4) and batch.tool_points.shape == (5, 4, 1, 3)
    states, actions = single_rollouts(env, controller, noise)
    np.testing.assert_allclose(batch.states, states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(batch.actions, actions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(batch.distances, env.distances(states), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(batch.states[:, 1:], batch.actions)
    mean = env.rollouts(controller, np.zeros((2, 3, 7)))
    np.testing.assert_array_equal(mean.states[0], mean.states[1])


# ------------------------------------------------------------------ physics


def test_physics_move_settles_on_command(physics):
    physics.reset()
    x = physics.step(PAPER_R_COMMAND)
    np.testing.assert_allclose(x, PAPER_R_COMMAND, atol=1e-3)
    gap = np.linalg.norm(physics.forward_kinematics(x) - physics.forward_kinematics(PAPER_R_COMMAND))
    assert gap < 0.5
    assert physics.distance(x) < 1.0


def test_physics_holds_a_horizontal_arm_without_sag():
    with IiwaPositioning((0, 0, 0), x0=(0, 90, 0, 0, 0, 0, 0), mode="physics") as env:
        start = env.flange_position(env.reset())
        for _ in range(2):
            x = env.step(env.x0)
        assert np.linalg.norm(env.flange_position(x) - start) < 0.01


def test_physics_respects_joint_limits(physics):
    physics.reset()
    x = physics.step((140, 130, 0, 0, 0, 0, 0))  # joint 2 commanded 10 degrees past its limit
    assert x[1] <= 120.0 + 1e-3
    assert x[1] > 119.0


def test_physics_rollouts_match_steps(physics):
    controller = feedback_controller(physics.x0, horizon=2, seed=4)
    noise = np.random.default_rng(5).standard_normal((3, 2, 7))
    batch = physics.rollouts(controller, noise)
    states, actions = single_rollouts(physics, controller, noise)
    np.testing.assert_allclose(batch.states, states, rtol=0, atol=1e-9)
    np.testing.assert_allclose(batch.actions, actions, rtol=0, atol=1e-9)
    kinematic = np.linalg.norm(physics.tool_points_batch(batch.actions) - batch.tool_points[:, 1:], axis=-1)
    assert kinematic.max() < 0.5


def test_physics_threads_do_not_change_results():
    controller = feedback_controller(np.zeros(7), horizon=1, seed=6)
    noise = np.random.default_rng(7).standard_normal((4, 1, 7))
    results = []
    for threads in (1, 2):
        with IiwaPositioning.situation("S", mode="physics", n_threads=threads) as env:
            results.append(env.rollouts(controller, noise).states)
    np.testing.assert_array_equal(results[0], results[1])


# ------------------------------------------------------------------ own models


def _renamed_model(tmp_path):
    xml = (
        Path(IiwaPositioning.situation("S").model_path)
        .read_text()
        .replace('"joint', '"arm_joint')
        .replace('site name="flange"', 'site name="tool0"')
    )
    path = tmp_path / "renamed.xml"
    path.write_text(xml)
    return path


def test_own_model(tmp_path):
    names = [f"arm_joint{i}" for i in range(1, 8)]
    path = _renamed_model(tmp_path)
    env = IiwaPositioning((0, 0, 0), model_path=path, joint_names=names, site="tool0", mode="physics")
    np.testing.assert_allclose(env.flange_position((0, 90, 0, 0, 0, 0, 0)), (946, 0, 360), atol=1e-9)
    x = env.step((5, 10, 0, -10, 0, 5, 0))
    np.testing.assert_allclose(x, (5, 10, 0, -10, 0, 5, 0), atol=1e-3)
    with pytest.raises(ValueError, match="joint_names"):
        IiwaPositioning((0, 0, 0), model_path=path, site="tool0")
    with pytest.raises(ValueError, match="site"):
        IiwaPositioning((0, 0, 0), model_path=path, joint_names=names)
    with pytest.raises(ValueError, match="joint_names"):
        IiwaPositioning((0, 0, 0), model_path=path, joint_names=names[:6], site="tool0")


def test_own_model_without_servos(tmp_path):
    xml = _renamed_model(tmp_path).read_text()
    path = tmp_path / "no_actuators.xml"
    path.write_text(xml[: xml.index("<actuator>")] + xml[xml.index("</actuator>") + 11 :])
    names = [f"arm_joint{i}" for i in range(1, 8)]
    IiwaPositioning((0, 0, 0), model_path=path, joint_names=names, site="tool0")
    with pytest.raises(ValueError, match=r"model_path.*actuator"):
        IiwaPositioning((0, 0, 0), model_path=path, joint_names=names, site="tool0", mode="physics")


# ------------------------------------------------------------------ errors


@pytest.mark.parametrize(
    "kwargs, argument",
    [
        (dict(target=(1, 2)), "target"),
        (dict(target=(1, 2, np.nan)), "target"),
        (dict(target="abc"), "target"),
        (dict(target=(0, 0, 0), x0=np.zeros(6)), "x0"),
        (dict(target=(0, 0, 0), x0=(np.inf, 0, 0, 0, 0, 0, 0)), "x0"),
        (dict(target=(0, 0, 0), x0=(0, 130, 0, 0, 0, 0, 0)), "x0"),
        (dict(target=(0, 0, 0), mode="dynamic"), "mode"),
        (dict(target=(0, 0, 0), tcp_offset=(1, 2)), "tcp_offset"),
        (dict(target=(0, 0, 0), tcp_offset=np.nan), "tcp_offset"),
        (dict(target=(0, 0, 0), tool_points=np.zeros((2, 2))), "tool_points"),
        (dict(target=(0, 0, 0), tool_points=np.zeros((2, 3))), "target_points"),
        (dict(target=(0, 0, 0), tool_points=np.zeros((2, 3)), target_points=np.zeros((3, 3))), "target_points"),
        (dict(target=(0, 0, 0), settle_time=0), "settle_time"),
        (dict(target=(0, 0, 0), max_joint_speed=np.zeros(7)), "max_joint_speed"),
        (dict(target=(0, 0, 0), n_threads=0), "n_threads"),
    ],
)
def test_constructor_errors(kwargs, argument):
    with pytest.raises(ValueError, match=argument):
        IiwaPositioning(**kwargs)


def test_unknown_situation():
    with pytest.raises(ValueError, match="name"):
        IiwaPositioning.situation("X")


def test_method_errors(kinematic):
    with pytest.raises(ValueError, match=r"u: expected shape \(7,\)"):
        kinematic.step(np.zeros(6))
    with pytest.raises(ValueError, match="u: contains NaN"):
        kinematic.step(np.full(7, np.nan))
    with pytest.raises(ValueError, match="x:"):
        kinematic.distance(np.zeros((2, 7)))
    with pytest.raises(ValueError, match="states"):
        kinematic.distances(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="states"):
        kinematic.tool_points_batch(np.full((2, 7), np.inf))
    with pytest.raises(ValueError, match="q_deg"):
        kinematic.forward_kinematics(np.zeros(8))


def test_rollout_errors(kinematic):
    controller = feedback_controller(np.zeros(7), horizon=2)
    with pytest.raises(ValueError, match="noise"):
        kinematic.rollouts(controller, np.zeros((3, 1, 7)))
    with pytest.raises(ValueError, match="noise"):
        kinematic.rollouts(controller, np.full((3, 2, 7), np.nan))
    with pytest.raises(ValueError, match=r"controller\.K"):
        kinematic.rollouts(Controller(np.zeros((2, 7, 6)), np.zeros((2, 7)), np.zeros((2, 7, 7))), np.zeros((3, 2, 7)))
    with pytest.raises(ValueError, match=r"controller\.cov"):
        kinematic.rollouts(Controller(np.zeros((2, 7, 7)), np.zeros((2, 7)), np.zeros((1, 7, 7))), np.zeros((3, 2, 7)))
    broken = feedback_controller(np.zeros(7), horizon=2)
    broken.k[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"controller.act\(t=1\)"):
        kinematic.rollouts(broken, np.zeros((3, 2, 7)))
    # The core's own controller: its sizes are checked, its actions trusted (always finite).
    six = ilqg_rs.LinearGaussian(np.zeros((2, 6, 6)), np.zeros((2, 6)), np.stack([np.eye(6)] * 2))
    with pytest.raises(ValueError, match=r"controller: expected \(T, 7, 7\)"):
        kinematic.rollouts(six, np.zeros((3, 2, 6)))
    core = ilqg_rs.LinearGaussian(np.zeros((2, 7, 7)), np.ones((2, 7)), np.stack([np.eye(7)] * 2))
    with pytest.raises(ValueError, match="noise"):
        kinematic.rollouts(core, np.zeros((3, 1, 7)))
    np.testing.assert_array_equal(kinematic.rollouts(core, np.zeros((2, 2, 7))).states[:, 1:], 1.0)
