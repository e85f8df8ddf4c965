"""Real-world conditions: measurement models, varying starts, and successes that are true.

The noise models are checked by their statistics; the stop rule by its false-report rate on a
fixture whose truth is known; learning under arm-like noise by the true distance it reaches.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.confirm import confirm, student_t_quantile
from ilqg_rs.envs import IiwaPositioning, MeasurementNoise
from ilqg_rs.envs.noise import NoiseSource

ARM_LIKE = MeasurementNoise.arm_like()


# ------------------------------------------------------------------ the measurement model


@pytest.mark.parametrize("field", ["tool", "encoder", "repeatability", "start"])
@pytest.mark.parametrize("bad", [-1e-3, math.nan, math.inf, "0.1", True])
def test_bad_noise_levels_are_refused_by_name(field, bad):
    with pytest.raises(ValueError, match=field):
        MeasurementNoise(**{field: bad})


def test_arm_like_levels_and_exactness():
    assert (ARM_LIKE.tool, ARM_LIKE.encoder, ARM_LIKE.repeatability, ARM_LIKE.start) == (0.02, 0.001, 0.001, 0.005)
    assert not ARM_LIKE.exact and MeasurementNoise().exact
    with pytest.raises(TypeError, match="noise"):
        NoiseSource({"tool": 0.1})  # type: ignore[arg-type]


def test_noise_source_statistics_and_seed():
    noise = MeasurementNoise(tool=0.3, encoder=0.2, repeatability=0.1, start=0.05)
    source = NoiseSource(noise, seed=1)
    zeros = np.zeros((20000, 3))
    for draw, level in (
        (source.points, 0.3),
        (source.joints, 0.2),
        (source.reached, 0.1),
        (lambda z: source.start(np.zeros(3), len(z)), 0.05),
    ):
        samples = draw(zeros)
        assert abs(samples.mean()) < 5 * level / math.sqrt(samples.size)
        assert samples.std() == pytest.approx(level, rel=0.02)
    again = NoiseSource(noise, seed=1)
    np.testing.assert_array_equal(again.points(zeros[:5]), NoiseSource(noise, seed=1).points(zeros[:5]))
    exact = NoiseSource(None, seed=1)
    values = np.arange(6.0).reshape(2, 3)
    np.testing.assert_array_equal(exact.points(values), values)
    assert exact.exact


@pytest.fixture(scope="module")
def noisy_r():
    env = IiwaPositioning.situation("R", noise=ARM_LIKE, noise_seed=5)
    yield env
    env.close()


def test_rollouts_report_measurements_and_keep_the_truth(noisy_r):
    env = noisy_r
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    noise = learner.sample_noise(4000)
    batch = env.rollouts(learner.controller, noise)
    # measured joints = true joints + encoder noise; true start = x0 + start scatter
    np.testing.assert_allclose(np.std(batch.states - batch.true_states), ARM_LIKE.encoder, rtol=0.03)
    np.testing.assert_allclose(np.std(batch.true_states[:, 0] - env.x0), ARM_LIKE.start, rtol=0.03)
    # the pose reached differs from the command by the repeatability (kinematic mode)
    np.testing.assert_allclose(np.std(batch.true_states[:, 1:] - batch.actions), ARM_LIKE.repeatability, rtol=0.03)
    # measured tool points = the true ones + tool noise; truth from the model's kinematics
    np.testing.assert_allclose(np.std(batch.tool_points - batch.true_tool_points), ARM_LIKE.tool, rtol=0.03)
    np.testing.assert_allclose(batch.true_tool_points, env.tool_points_batch(batch.true_states), atol=1e-9)
    np.testing.assert_allclose(batch.true_distances, env.distances(batch.true_states), atol=1e-9)
    # the controller acted on the measured states (T = 1: the measured start)
    np.testing.assert_array_equal(batch.actions[:, 0], learner.controller.act(0, batch.states[:, 0], noise[:, 0]))


def test_reset_and_step_report_measurements(noisy_r):
    env = noisy_r
    starts = np.array([env.reset() for _ in range(2000)])
    assert np.std(starts - env.x0) == pytest.approx(math.hypot(ARM_LIKE.start, ARM_LIKE.encoder), rel=0.05)
    assert not env.exact_measurements
    env.reset()
    command = env.x0 + 1.0
    x = env.step(command)
    truth = env.true_state
    assert 0 < np.max(np.abs(truth - command)) < 6 * ARM_LIKE.repeatability
    assert 0 < np.max(np.abs(x - truth)) < 6 * ARM_LIKE.encoder
    # the tool points of a reported state are what was measured there: the same on every call
    np.testing.assert_array_equal(env.tool_points(x), env.tool_points(x))
    measured = env.tool_points(x)
    assert 0 < np.max(np.abs(measured - env.tool_points_batch(truth))) < 6 * ARM_LIKE.tool
    assert env.distance(x) == pytest.approx(float(np.linalg.norm(measured - env.target_points, axis=-1).mean()))


def test_an_environment_without_noise_is_exact_and_unchanged():
    env = IiwaPositioning.situation("S")
    assert env.exact_measurements and env.noise is None
    np.testing.assert_array_equal(env.reset(), env.x0)
    u = env.x0 + 2.0
    np.testing.assert_array_equal(env.step(u), u)
    np.testing.assert_array_equal(env.tool_points(u), env.tool_points_batch(u))


def test_the_same_noise_seed_gives_the_same_measurements():
    def run():
        env = IiwaPositioning.situation("S", noise=ARM_LIKE, noise_seed=3)
        learner = ilqg_rs.Learner(env.x0, horizon=1, seed=0)
        return env.rollouts(learner.controller, learner.sample_noise(5)).tool_points

    np.testing.assert_array_equal(run(), run())


# ------------------------------------------------------------------ the confirmation rule


@pytest.mark.parametrize(
    ("p", "dof", "table"),
    [
        (0.95, 1, 6.3138),
        (0.95, 2, 2.9200),
        (0.95, 10, 1.8125),
        (0.99, 4, 3.7469),
        (0.975, 30, 2.0423),
        (0.9, 7, 1.4149),
    ],
)
def test_student_t_quantiles_match_the_tables(p, dof, table):
    assert student_t_quantile(p, dof) == pytest.approx(table, abs=1e-4)
    assert student_t_quantile(1 - p, dof) == pytest.approx(-table, abs=1e-4)


def measurements(true: float, sigma: float, rng: np.random.Generator):
    """Distances measured at a pose ``true`` mm from the target, with ``sigma`` per coordinate."""
    return lambda: float(np.linalg.norm(np.array([true, 0.0, 0.0]) + sigma * rng.standard_normal(3)))


def test_confirmation_false_report_rate_is_bounded():
    # A pose truly 0.11 mm away, measured with arm-like noise, after a lucky trigger: reported
    # within 0.1 mm in under 1 % of 2000 attempts (0.35 % measured); one truly at 0.03 mm
    # almost always. (Counting the trigger, or a 95 % bound, gives 2-5 %.)
    rng = np.random.default_rng(0)
    near_miss = [confirm(0.09, measurements(0.11, 0.022, rng), 0.1, exact=False) for _ in range(2000)]
    assert sum(c.confirmed for c in near_miss) < 20
    assert all(c.bound >= 0.1 for c in near_miss if not c.confirmed)
    good = [confirm(0.05, measurements(0.03, 0.022, rng), 0.1, exact=False) for _ in range(500)]
    assert sum(c.confirmed for c in good) >= 495
    assert all(3 <= c.rollouts <= 8 for c in near_miss + good)


def test_confirmation_without_noise_and_its_arguments():
    exact = confirm(0.05, lambda: pytest.fail("an exact environment needs no repeat"), 0.1, exact=True)
    assert exact.confirmed and exact.rollouts == 0 and exact.bound == 0.05
    far = confirm(0.099, lambda: 0.3, 0.1, exact=False)
    assert not far.confirmed and far.rollouts == 3  # the lower bound is above at once
    with pytest.raises(ValueError, match="confidence"):
        confirm(0.05, lambda: 0.05, 0.1, exact=False, confidence=1.0)
    with pytest.raises(ValueError, match="min_measurements"):
        confirm(0.05, lambda: 0.05, 0.1, exact=False, min_measurements=1)


# ------------------------------------------------------------------ learning on noisy measurements


def task_learner(env, seed):
    return ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed)


def true_final_distance(situation, learner):
    exact = IiwaPositioning.situation(situation)
    zeros = np.zeros((1, learner.horizon, learner.action_dim))
    return float(exact.rollouts(learner.controller, zeros).true_distances[0, -1])


@pytest.mark.parametrize("situation", ["S", "R"])
def test_learning_on_arm_like_noise_is_truly_within_the_tolerance(situation):
    env = IiwaPositioning.situation(situation, noise=ARM_LIKE, noise_seed=11)
    learner = task_learner(env, 0)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged
    last = history.rows[-1]
    assert last["confirmed"] and last["confirmation"] == "repeated rollouts" and last["confirmations"] >= 3
    assert last["distance_bound"] < 0.1 and last["distance"] == last["confirmed_distance"]
    assert true_final_distance(situation, learner) < 0.1
    assert history.rollouts == sum(row["rollouts"] for row in history.rows)


def test_a_noisy_environment_gets_the_noisy_batch_of_the_scalar_models():
    # learn tells the learner its measurements are noisy; a batch size left to the
    # recommendation follows (60 for the scalar cost fit's 36 parameters), a given one stays.
    noisy = IiwaPositioning.situation("R", noise=ARM_LIKE, noise_seed=3)
    exact = IiwaPositioning.situation("R")
    for env, given, expected in ((noisy, None, 60), (exact, None, 40), (noisy, 40, 40)):
        learner = ilqg_rs.Learner(env.x0, seed=0, n_samples=given)
        assert (learner.noisy_measurements, learner.n_samples) == (False, given or 40)
        history = ilqg_rs.learn(env, learner, progress=False, max_iterations=1)
        assert learner.noisy_measurements is (env is noisy)
        assert history.settings["n_samples"] == expected == history.rows[0]["batch_size"]
    # confirm=True treats an exact environment's measurements as noisy too.
    learner = ilqg_rs.Learner(exact.x0, seed=0)
    ilqg_rs.learn(exact, learner, progress=False, max_iterations=1, confirm=True)
    assert (learner.noisy_measurements, learner.n_samples) == (True, 60)


@pytest.mark.slow
def test_the_scalar_model_on_arm_like_noise_reaches_the_tolerance_truly():
    # With 40 samples (4 degrees of freedom left to the 36-parameter cost fit) this seed stalled
    # at 0.22 mm for its last 8 iterations; the noisy batch of 60 reaches 0.1 mm in 6.
    env = IiwaPositioning.situation("R", mode="physics", noise=ARM_LIKE, noise_seed=1005, n_threads=1)
    learner = ilqg_rs.Learner(env.x0, seed=5)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged and history.rows[-1]["confirmations"] >= 3
    exact = IiwaPositioning.situation("R", mode="physics", n_threads=1)
    zeros = np.zeros((1, learner.horizon, learner.action_dim))
    assert float(exact.rollouts(learner.controller, zeros).true_distances[0, -1]) < 0.1


def test_learning_on_noise_is_deterministic_under_its_seeds():
    def run():
        env = IiwaPositioning.situation("S", noise=ARM_LIKE, noise_seed=2)
        history = ilqg_rs.learn(env, task_learner(env, 1), progress=False)
        return [(row["distance"], row["rollouts"]) for row in history.rows]

    assert run() == run()


def test_a_varying_start_is_accepted_and_a_far_one_refused():
    env = IiwaPositioning.situation("S", noise=MeasurementNoise(start=0.005), noise_seed=4)
    history = ilqg_rs.learn(env, task_learner(env, 0), progress=False, max_iterations=2)
    assert history.iterations == 2
    with pytest.raises(ValueError, match=r"x0 = .* measured start .* start_tolerance = 0\.0001"):
        ilqg_rs.learn(env, task_learner(env, 0), progress=False, start_tolerance=1e-4)
    shifted = ilqg_rs.Learner(env.x0 + 0.5, cost_model="task", targets=env.target_points, seed=0)
    with pytest.raises(ValueError, match=r"start_tolerance = 0\.1"):
        ilqg_rs.learn(env, shifted, progress=False)


def test_one_lucky_measurement_is_not_a_success():
    # With confirm=False one measurement decides, as before; the default confirms. On the same
    # noisy runs the unconfirmed rule reports successes the truth does not support.
    # (Secant steps off: without confirmation, measurements count as exact and secant steps
    # run on into the noise, which changes the runs this fixture was chosen on.)
    false_unconfirmed = false_confirmed = 0
    for seed in range(6):
        for confirm_rule in (False, None):
            env = IiwaPositioning.situation("S", noise=MeasurementNoise(tool=0.06), noise_seed=seed)
            learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed, secant=False)
            history = ilqg_rs.learn(env, learner, progress=False, confirm=confirm_rule)
            false = history.converged and true_final_distance("S", learner) >= 0.1
            if confirm_rule is False:
                false_unconfirmed += false
            else:
                false_confirmed += false
    assert false_confirmed == 0
    assert false_unconfirmed >= 1


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("start_tolerance", -1.0),
        ("start_tolerance", math.nan),
        ("confidence", 1.5),
        ("confidence", math.nan),
        ("max_confirmations", 2),
        ("confirm", "yes"),
        ("tolerance", -0.1),
        ("tolerance", math.nan),
    ],
)
def test_bad_options_of_learn_are_refused_by_name(option, value):
    env = IiwaPositioning.situation("S")
    with pytest.raises(ValueError, match=option):
        ilqg_rs.learn(env, task_learner(env, 0), progress=False, **{option: value})
