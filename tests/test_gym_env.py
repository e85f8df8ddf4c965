"""The bundled iiwa task as a registered Gymnasium environment (``ilqg_rs/IiwaPositioning-v0``):
Gymnasium's checker, the registry, units, termination, seeding, refusals."""

from __future__ import annotations

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import ilqg_rs  # noqa: E402, F401  (registers the environment)
from ilqg_rs.envs import IiwaPositioning, MeasurementNoise  # noqa: E402
from ilqg_rs.envs.gym_env import ENV_ID, IiwaPositioningEnv  # noqa: E402

#: The paper's final command in situation R, 0.134 mm from the target on this model.
R_FINAL = np.array([144.266, 25.351, 2.328, -56.812, 5.385, 24.984, 4.754])


@pytest.mark.parametrize(
    "options",
    [
        dict(situation="S"),
        dict(situation="R", action_units="degrees"),
        dict(situation="R", noise=MeasurementNoise.arm_like()),
        dict(situation="S", mode="physics"),
    ],
    ids=["S", "R-degrees", "R-noise", "S-physics"],
)
def test_passes_gymnasiums_checker(options):
    env = IiwaPositioningEnv(**options)
    if env.action_units == "degrees":
        # Its one advice, for actions in degrees: normalised actions (the default).
        with pytest.warns(UserWarning, match="recommend using a symmetric and normalized space"):
            check_env(env, skip_render_check=True)
    else:
        check_env(env, skip_render_check=True)


@pytest.mark.parametrize("situation", ["S", "R"])
@pytest.mark.parametrize("mode", ["kinematic", "physics"])
def test_made_through_the_registry(situation, mode):
    env = gymnasium.make(ENV_ID, situation=situation, mode=mode)
    assert ENV_ID == "ilqg_rs/IiwaPositioning-v0"
    assert env.spec.max_episode_steps == 1
    task = IiwaPositioning.situation(situation)
    observation, info = env.reset(seed=0)
    np.testing.assert_array_equal(observation[:7], task.x0)
    np.testing.assert_allclose(observation[7:10], task.tool_points(task.x0)[0])
    np.testing.assert_array_equal(observation[10:], task.target)
    assert info["distance"] == pytest.approx(task.distance(task.x0), rel=1e-12)
    # One move; the registered episode is one step, truncated by Gymnasium's TimeLimit.
    command = task.x0 + np.array([10.0, 20.0, -5.0, -30.0, 0.0, 15.0, 0.0])
    observation, reward, terminated, truncated, info = env.step(env.unwrapped.action_for(command))
    assert (terminated, truncated) == (False, True)
    # float32 actions: the command comes back to ~1e-5 degrees
    np.testing.assert_allclose(observation[:7], command, atol=1e-3 if mode == "kinematic" else 0.1)
    assert reward == -info["distance"]
    assert info["distance"] == pytest.approx(task.distance(observation[:7]), rel=1e-12)
    env.close()


def test_max_episode_steps_through_make_and_the_class():
    env = gymnasium.make(ENV_ID, situation="S", max_episode_steps=3)
    env.reset(seed=1)
    flags = [env.step(env.action_space.sample())[3] for _ in range(3)]
    assert flags == [False, False, True]
    own = IiwaPositioningEnv("S", max_episode_steps=2)
    own.reset()
    assert [own.step(own.action_space.sample())[3] for _ in range(2)] == [False, True]
    unlimited = IiwaPositioningEnv("S")
    unlimited.reset()
    assert not any(unlimited.step(unlimited.action_space.sample())[3] for _ in range(5))


@pytest.mark.parametrize("units", ["normalized", "degrees"])
def test_reward_and_distance_agree_with_iiwa_positioning(units):
    env = IiwaPositioningEnv("R", action_units=units)
    task = IiwaPositioning.situation("R")
    env.reset(seed=0)
    rng = np.random.default_rng(3)
    for _ in range(5):
        action = env.action_space.sample()
        command = env.joint_command(action)
        observation, reward, _, _, info = env.step(action)
        assert info["distance"] == pytest.approx(task.distance(command), rel=1e-12)
        assert info["true_distance"] == info["distance"]  # no noise model
        assert reward == -info["distance"]
        np.testing.assert_allclose(observation[7:10], task.tool_points(command)[0], rtol=1e-12)
    # The normalised Box spans the joint limits linearly.
    if units == "normalized":
        np.testing.assert_allclose(env.joint_command(-np.ones(7)), task.joint_limits[:, 0])
        np.testing.assert_allclose(env.joint_command(np.ones(7)), task.joint_limits[:, 1])
        np.testing.assert_allclose(env.joint_command(np.zeros(7)), task.joint_limits.mean(axis=1))
        q = rng.uniform(-90, 90, 7)
        np.testing.assert_allclose(env.joint_command(env.action_for(q)), q, atol=1e-4)
    # Outside the Box: clipped to it.
    np.testing.assert_allclose(env.joint_command(np.full(7, 1e4, dtype=np.float32)), task.joint_limits[:, 1])


def test_terminates_within_the_tolerance():
    # The paper's final command of R misses by 0.134 mm: a success at 0.2 mm, not at 0.1.
    for tolerance, success in ((0.1, False), (0.2, True)):
        env = IiwaPositioningEnv("R", tolerance=tolerance, action_units="degrees")
        env.reset()
        _, reward, terminated, truncated, info = env.step(R_FINAL.astype(np.float32))
        assert info["distance"] == pytest.approx(0.134, abs=0.001)
        assert terminated is success and info["is_success"] is success and truncated is False
    # A target on the tool point of a pose: that move terminates at the default tolerance.
    task = IiwaPositioning.situation("S")
    pose = np.array([20.0, 30.0, 0.0, -40.0, 0.0, 30.0, 0.0])
    env = IiwaPositioningEnv("S", target=task.tool_points(pose)[0])
    _, info = env.reset()
    assert not info["is_success"]
    _, reward, terminated, _, info = env.step(env.action_for(pose))
    assert terminated and info["distance"] < 0.1 and reward == -info["distance"]


def test_seeded_noise_is_reproducible():
    noise = MeasurementNoise.arm_like()

    def episode(seed):
        env = IiwaPositioningEnv("R", noise=noise)
        observation, info = env.reset(seed=seed)
        env.action_space.seed(seed)
        step = env.step(env.action_space.sample())
        return observation, info["distance"], step[0], step[1]

    first, again, other = episode(7), episode(7), episode(8)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], other[0])
    # The measurement differs from the truth, which info reports beside it.
    env = IiwaPositioningEnv("R", noise=noise)
    _, info = env.reset(seed=0)
    assert info["distance"] != info["true_distance"]


def test_x0_and_target_override_the_situation():
    x0 = np.array([10.0, 20.0, 0.0, -30.0, 0.0, 20.0, 0.0])
    env = gymnasium.make(ENV_ID, situation="S", x0=x0, target=[400.0, 0.0, 600.0])
    observation, info = env.reset()
    np.testing.assert_array_equal(observation[:7], x0)
    np.testing.assert_array_equal(observation[10:], [400.0, 0.0, 600.0])
    task = IiwaPositioning([400.0, 0.0, 600.0], x0=x0)
    assert info["distance"] == pytest.approx(task.distance(x0))


@pytest.mark.parametrize(
    "options, argument",
    [
        (dict(situation="Q"), "situation"),
        (dict(mode="dynamic"), "mode"),
        (dict(tolerance=0.0), "tolerance"),
        (dict(tolerance=float("nan")), "tolerance"),
        (dict(max_episode_steps=0), "max_episode_steps"),
        (dict(max_episode_steps=1.5), "max_episode_steps"),
        (dict(action_units="radians"), "action_units"),
        (dict(render_mode="human"), "render_mode"),
        (dict(noise=0.1), "noise"),
        (dict(target=[1.0, 2.0]), "target"),
        (dict(x0=np.full(7, 500.0)), "x0"),
    ],
)
def test_bad_arguments_are_named(options, argument):
    with pytest.raises(ValueError, match=f"^{argument}:"):
        IiwaPositioningEnv(**options)
    if argument not in ("max_episode_steps", "render_mode"):  # gymnasium.make's own arguments
        with pytest.raises(ValueError, match=f"^{argument}:"):
            gymnasium.make(ENV_ID, **options)


def test_bad_actions_and_options_are_named():
    env = IiwaPositioningEnv("S")
    env.reset()
    with pytest.raises(ValueError, match=r"^action: expected 7 finite numbers"):
        env.step(np.array([0.0, np.nan, 0, 0, 0, 0, 0], dtype=np.float32))
    with pytest.raises(ValueError, match=r"^action: expected 7 finite numbers"):
        env.step(np.zeros(6, dtype=np.float32))
    with pytest.raises(ValueError, match=r"^options:"):
        env.reset(options={"target": [1.0, 2.0, 3.0]})


def test_import_ilqg_rs_works_without_gymnasium():
    import subprocess
    import sys

    # None in sys.modules makes `import gymnasium` raise ImportError, as without the package.
    code = (
        "import sys; sys.modules['gymnasium'] = None; import ilqg_rs; "
        "from ilqg_rs._gym_registration import register; assert register() is False; print('imported')"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "imported"


def test_seed_noise_refuses_a_bad_seed():
    task = IiwaPositioning.situation("S")
    for seed in (-1, 1.5, True, "0"):
        with pytest.raises(ValueError, match=r"^seed:"):
            task.seed_noise(seed)
