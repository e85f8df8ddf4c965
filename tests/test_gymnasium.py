"""A real ``gymnasium.Env`` (the 3-link MuJoCo reacher of ``examples/gymnasium_reacher.py``)
learned through ``ilqg_rs.envs.from_gymnasium``: units, distances, limits, refusals."""

from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import ilqg_rs  # noqa: E402
from ilqg_rs.environment import ACTION_RANGE_UNITS  # noqa: E402
from ilqg_rs.envs import GymnasiumEnvironment, from_gymnasium  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
from gymnasium_reacher import PlanarReacher  # noqa: E402

DEGREES = 180.0 / math.pi


def wrapped(**options) -> GymnasiumEnvironment:
    settings = dict(reward_scale=1000.0, action_scale=DEGREES, observation_scale=DEGREES, exact_measurements=True)
    return from_gymnasium(PlanarReacher(), **{**settings, **options})


def true_distance_mm(q_degrees) -> float:
    reacher = PlanarReacher()
    return 1000.0 * float(np.linalg.norm(reacher.fingertip(np.radians(q_degrees)) - reacher.target))


def test_the_reacher_is_a_valid_gymnasium_env():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(PlanarReacher(), skip_render_check=True)
    # Its one advice: normalised actions (this arm takes joint angles in radians, on purpose).
    advice = [str(w.message) for w in caught]
    assert all("recommend using a symmetric and normalized space" in a for a in advice), advice


def test_units_limits_and_the_start():
    env = wrapped()
    reacher = PlanarReacher()
    assert (env.state_dim, env.action_dim) == (3, 3)
    np.testing.assert_allclose(env.x0, np.degrees(reacher.start))
    np.testing.assert_allclose(env.joint_limits, [[-150.0, 150.0]] * 3)
    np.testing.assert_allclose(env.reset(), env.x0)
    # The start's distance comes from reset's info (metres) times reward_scale.
    assert env.distance(env.x0) == pytest.approx(true_distance_mm(env.x0))


def test_step_converts_degrees_to_radians_and_the_reward_to_mm():
    env = wrapped()
    env.reset()
    command = np.array([10.0, -20.0, 30.0])
    x = env.step(command)
    np.testing.assert_allclose(x, command)  # the arm goes where it is told, and reports degrees
    assert env.distance(x) == pytest.approx(true_distance_mm(command), rel=1e-12)
    np.testing.assert_allclose(env.env.data.qpos, np.radians(command))


def test_a_distance_function_of_the_observation_agrees_with_the_reward():
    reacher = PlanarReacher()
    env = from_gymnasium(
        reacher,
        distance=lambda q: 1000.0 * float(np.linalg.norm(reacher.fingertip(q) - reacher.target)),
        action_scale=DEGREES,
        observation_scale=DEGREES,
    )
    by_reward = wrapped()
    for e in (env, by_reward):
        e.reset()
    for command in ([5.0, 6.0, 7.0], [40.0, -60.0, 20.0]):
        x, y = env.step(np.array(command)), by_reward.step(np.array(command))
        assert env.distance(x) == pytest.approx(by_reward.distance(y), rel=1e-9)
    # Any state, not only the reported ones: the observation is rebuilt from it.
    assert env.distance(np.array([1.0, 2.0, 3.0])) == pytest.approx(true_distance_mm([1.0, 2.0, 3.0]))


def test_learn_reaches_0_1_mm_in_degrees_with_the_state_and_task_models():
    for seed in range(3):
        env = wrapped()
        learner = ilqg_rs.Learner(env.x0, seed=seed)
        history = ilqg_rs.learn(env, learner, progress=False)
        assert history.converged, seed
        # The arm goes where it is told: the kept controller's last mean command is its pose.
        assert true_distance_mm(learner.result.mean_actions[-1]) < 0.1
    reacher = PlanarReacher()
    env = from_gymnasium(
        reacher,
        reward_scale=1000.0,
        action_scale=DEGREES,
        observation_scale=DEGREES,
        tool_points=lambda q: 1000.0 * reacher.fingertip(q)[None],
        exact_measurements=True,
    )
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=1000.0 * reacher.target[None], seed=0)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged
    # The task model knows its distance: the learner's result agrees with the truth.
    assert learner.result.distance == pytest.approx(true_distance_mm(learner.result.mean_actions[-1]), rel=1e-9)


def test_radian_actions_work_with_the_defaults():
    """No unit conversion: the learner's exploration and margins follow the action range."""
    env = from_gymnasium(PlanarReacher(), reward_scale=1000.0, exact_measurements=True)
    learner = ilqg_rs.Learner(env.x0, seed=1)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged, history.to_frame().to_string()
    np.testing.assert_allclose(learner.action_unit, 2 * np.radians(150.0) / ACTION_RANGE_UNITS)


def test_refusals_name_the_argument():
    with pytest.raises(TypeError, match=r"env: expected a gymnasium\.Env"):
        from_gymnasium(object(), action_scale=1.0)
    discrete = gymnasium.make("CartPole-v1")
    with pytest.raises(TypeError, match=r"action space must be a gymnasium\.spaces\.Box"):
        from_gymnasium(discrete, action_scale=1.0)
    with pytest.raises(ValueError, match="action_scale: expected a finite number > 0"):
        wrapped(action_scale=-1.0)
    with pytest.raises(ValueError, match="reward_scale"):
        wrapped(reward_scale=float("nan"))

    class NoDistanceInInfo(PlanarReacher):
        def reset(self, *, seed=None, options=None):
            observation, _ = super().reset(seed=seed, options=options)
            return observation, {}

    with pytest.raises(ValueError, match="the start's distance is unknown"):
        from_gymnasium(NoDistanceInInfo(), action_scale=DEGREES)
    env = from_gymnasium(NoDistanceInInfo(), action_scale=DEGREES, observation_scale=DEGREES, start_distance=12.5)
    assert env.distance(env.reset()) == 12.5
    with pytest.raises(ValueError, match="x: not a state reached by a step"):
        env.distance(np.array([1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="u: expected 3 finite numbers"):
        env.step(np.array([1.0, np.nan, 0.0]))
    assert not hasattr(env, "tool_points")  # the task model is refused by learn, not here


def test_an_episode_shorter_than_the_horizon_is_refused():
    class Short(PlanarReacher):
        def step(self, action):
            observation, reward, _, _, info = super().step(action)
            return observation, reward, False, True, info

    env = from_gymnasium(Short(), reward_scale=1000.0, action_scale=DEGREES, observation_scale=DEGREES)
    env.reset()
    with pytest.raises(RuntimeError, match="episode ended \\(truncated\\) after 1 steps"):
        env.step(env.x0)
