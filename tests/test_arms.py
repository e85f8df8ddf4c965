"""The two shipped arms other than the iiwa (``ilqg_rs.envs.arm_model_path``): they load, their
forward kinematics is the geometry their files describe, ``learn`` reaches 0.1 mm on them and
their servos settle a move in physics mode."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.envs import ARM_MAX_JOINT_SPEED, ARM_MODELS_DIR, IiwaPositioning, arm_model_path

# The geometry as the files' header comments give it, written here independently of the MJCF:
# per joint, its position (m) from the previous joint (the first: from the base) and its axis,
# every frame parallel to the base frame at the zero pose; then the flange from the last
# joint and the flange's z axis at the zero pose.
GEOMETRY = {
    "arm6": dict(
        offsets=[(0, 0, 0.1625), (0, 0.138, 0), (0, -0.131, 0.425), (0, 0, 0.392), (0, 0, 0.1), (0, 0.1, 0)],
        axes=[(0, 0, 1), (0, 1, 0), (0, 1, 0), (0, 0, 1), (0, 1, 0), (0, 0, 1)],
        flange=(0, 0, 0.1),
        flange_z=(0, 0, 1),
        zero_pose_mm=(0.0, 107.0, 1179.5),
    ),
    "arm7_offset": dict(
        offsets=[
            (0, 0, 0.333),
            (0, 0, 0),
            (0, 0, 0.316),
            (0.0825, 0, 0),
            (-0.0825, 0, 0.384),
            (0, 0, 0),
            (0.088, 0, 0),
        ],
        axes=[(0, 0, 1), (0, 1, 0), (0, 0, 1), (0, -1, 0), (0, 0, 1), (0, -1, 0), (0, 0, -1)],
        flange=(0, 0, -0.107),
        flange_z=(0, 0, -1),
        zero_pose_mm=(88.0, 0.0, 926.0),
    ),
}

#: A start pose inside the joint limits, away from singularities, and a move from it.
MOVES = {
    "arm6": (np.array([0.0, 30.0, 60.0, 0.0, 60.0, 0.0]), np.array([18.0, 10.0, -14.0, 7.0, 14.0, 0.0])),
    "arm7_offset": (
        np.array([0.0, 20.0, 0.0, -90.0, 0.0, 110.0, 0.0]),
        np.array([11.0, -8.0, 5.0, 11.0, 5.0, -8.0, 0.0]),
    ),
}


def joints(name: str) -> list[str]:
    return [f"joint{i}" for i in range(1, len(GEOMETRY[name]["axes"]) + 1)]


def arm(name: str, target, x0, **options) -> IiwaPositioning:
    return IiwaPositioning(target, x0=x0, model_path=arm_model_path(name), joint_names=joints(name), **options)


def rotation(axis, angle: float) -> np.ndarray:
    """Rodrigues' rotation by ``angle`` radians about the unit ``axis``."""
    k = np.asarray(axis, dtype=float)
    w = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * w + (1 - np.cos(angle)) * w @ w


def flange_from_geometry(name: str, q_degrees) -> tuple[np.ndarray, np.ndarray]:
    """Flange position (mm) and z axis from the written geometry: translate, then turn, joint
    by joint."""
    geometry = GEOMETRY[name]
    position, frame = np.zeros(3), np.eye(3)
    for offset, axis, angle in zip(geometry["offsets"], geometry["axes"], np.radians(q_degrees), strict=True):
        position = position + frame @ np.asarray(offset, dtype=float)
        frame = frame @ rotation(axis, angle)
    position = position + frame @ np.asarray(geometry["flange"], dtype=float)
    return 1000.0 * position, frame @ np.asarray(geometry["flange_z"], dtype=float)


@pytest.mark.parametrize("name", sorted(GEOMETRY))
def test_each_model_loads_with_its_joints_site_and_servos(name):
    path = arm_model_path(name)
    assert path.parent == ARM_MODELS_DIR and path.is_file()
    model = mujoco.MjModel.from_xml_path(str(path))
    n = len(GEOMETRY[name]["axes"])
    assert (model.njnt, model.nu) == (n, n)
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "flange") >= 0
    assert np.all(model.jnt_limited) and np.all(model.actuator_forcelimited)
    assert np.all(model.body_gravcomp[2:] == 1.0)  # every moving body
    for mode in ("kinematic", "physics"):
        env = arm(name, (500.0, 0.0, 500.0), MOVES[name][0], mode=mode, max_joint_speed=ARM_MAX_JOINT_SPEED[name])
        assert (env.state_dim, env.action_dim) == (n, n)
        np.testing.assert_allclose(env.joint_limits, np.degrees(model.jnt_range))
        env.close()


@pytest.mark.parametrize("name", sorted(GEOMETRY))
def test_forward_kinematics_is_the_written_geometry(name):
    n = len(GEOMETRY[name]["axes"])
    env = arm(name, (0.0, 0.0, 0.0), MOVES[name][0])
    position, rot = env.flange_pose(np.zeros(n))
    np.testing.assert_allclose(position, GEOMETRY[name]["zero_pose_mm"], atol=1e-9)
    np.testing.assert_allclose(rot[:, 2], GEOMETRY[name]["flange_z"], atol=1e-12)
    # Anywhere: the environment, the written geometry and MuJoCo's own kinematics agree.
    model = env.model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for q in rng.uniform(env.joint_limits[:, 0], env.joint_limits[:, 1], (5, n)):
        position, rot = env.flange_pose(q)
        expected, z_axis = flange_from_geometry(name, q)
        np.testing.assert_allclose(position, expected, atol=1e-9)
        np.testing.assert_allclose(rot[:, 2], z_axis, atol=1e-12)
        data.qpos[:] = np.radians(q)
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(1000.0 * data.site("flange").xpos, expected, atol=1e-9)


@pytest.mark.parametrize("name", sorted(GEOMETRY))
def test_learn_reaches_0_1_mm_in_kinematic_mode(name):
    x0, move = MOVES[name]
    probe = arm(name, (0.0, 0.0, 0.0), x0)
    target = probe.forward_kinematics(x0 + move)
    assert 200.0 < np.linalg.norm(target - probe.forward_kinematics(x0)) < 300.0
    for seed in (0, 1):
        env = arm(name, target, x0)
        learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed)
        history = ilqg_rs.learn(env, learner, tolerance=0.1, progress=False)
        assert history.converged, (name, seed, history)
        # The arm goes where it is told: the final mean command's true distance.
        assert env.distances(learner.result.mean_actions[-1]) < 0.1


@pytest.mark.parametrize("name", sorted(GEOMETRY))
def test_physics_mode_settles_a_move(name):
    x0, move = MOVES[name]
    env = arm(name, (500.0, 0.0, 500.0), x0, mode="physics", max_joint_speed=ARM_MAX_JOINT_SPEED[name], n_threads=1)
    np.testing.assert_allclose(env.reset(), x0)
    for command in (x0 + move, x0 - 2 * move, x0):
        reached = env.step(command)
        # Gravity is compensated: the servos hold the command, no sag.
        np.testing.assert_allclose(reached, command, atol=0.1)
    env.close()


def test_arm_model_path_refuses_an_unknown_arm():
    for name in ("arm5", "iiwa14", None):
        with pytest.raises(ValueError, match=r"^name: expected one of \['arm6', 'arm7_offset'\]"):
            arm_model_path(name)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", sorted(GEOMETRY))
def test_learn_reaches_0_1_mm_in_physics_mode(name):
    x0, move = MOVES[name]
    target = arm(name, (0.0, 0.0, 0.0), x0).forward_kinematics(x0 + move)
    env = arm(name, target, x0, mode="physics", max_joint_speed=ARM_MAX_JOINT_SPEED[name], n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    history = ilqg_rs.learn(env, learner, tolerance=0.1, progress=False)
    assert history.converged, history
    # Measured in the simulation: the kept controller's noise-free rollout ends within 0.1 mm.
    assert history.final_distance < 0.1
    env.close()
