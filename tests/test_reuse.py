"""Sample reuse: weighted regressions against independent computations, the learner's kernel
weights and batch sizes, bad settings, persistence, and runs on the iiwa."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs._json import to_json
from ilqg_rs.envs import IiwaPositioning, MeasurementNoise


def random_batch(rng, samples=14, horizon=2, n=3, m=2):
    states = rng.normal(size=(samples, horizon + 1, n))
    actions = rng.normal(size=(samples, horizon, m))
    # Nonlinear dynamics and cost: weights change the fit.
    for t in range(horizon):
        z = np.concatenate([states[:, t], actions[:, t]], axis=1)
        states[:, t + 1] = np.tanh(z @ rng.normal(size=(n + m, n))) + 0.1 * rng.normal(size=(samples, n))
    costs = (states**2).sum(-1) + 0.3 * states[..., 0] ** 3
    return states, actions, costs


def model_arrays(model):
    return [
        model.F,
        model.f,
        model.dyn_cov,
        model.cost_zz,
        model.cost_z,
        model.final_xx,
        model.final_x,
        model.x0_mean,
        model.x0_cov,
    ]


def test_weighted_dynamics_are_numpy_weighted_least_squares():
    rng = np.random.default_rng(0)
    states, actions, costs = random_batch(rng, samples=40)
    weights = rng.uniform(0.05, 3.0, size=40)
    model = ilqg_rs.fit(states, actions, costs, ridge=0.0, weights=weights)
    for t in range(2):
        z = np.concatenate([states[:, t], actions[:, t], np.ones((40, 1))], axis=1)
        root = np.sqrt(weights)[:, None]
        coef, *_ = np.linalg.lstsq(root * z, root * states[:, t + 1], rcond=None)
        np.testing.assert_allclose(model.F[t], coef[:-1].T, atol=1e-10)
        np.testing.assert_allclose(model.f[t], coef[-1], atol=1e-10)
        residual = states[:, t + 1] - z @ coef
        cov = (weights[:, None, None] * residual[:, :, None] * residual[:, None, :]).sum(0) / weights.sum()
        np.testing.assert_allclose(model.dyn_cov[t], cov, atol=1e-12)
    mean = weights @ states[:, 0] / weights.sum()
    np.testing.assert_allclose(model.x0_mean, mean, atol=1e-12)


@pytest.mark.parametrize("cost_model", ["state", "state_action", "task"])
def test_integer_weights_are_repeated_samples(cost_model):
    rng = np.random.default_rng(1)
    samples = 60 if cost_model != "task" else 14
    states, actions, costs = random_batch(rng, samples=samples, n=3, m=3)
    counts = rng.integers(1, 4, size=samples)
    options = {}
    repeated_options = {}
    if cost_model == "task":
        points = rng.normal(size=(samples, 3, 2, 3)) + states[..., None, :1]
        targets = np.zeros((2, 3))
        options = {"tool_points": points, "targets": targets}
        repeated_options = {"tool_points": np.repeat(points, counts, axis=0), "targets": targets}
    # The "state" cost's fixed ridge acts on weights scaled to mean 1: none here.
    ridge = 0.0 if cost_model == "state" else 1e-6
    weighted = ilqg_rs.fit(states, actions, costs, cost_model, ridge, weights=counts.astype(float), **options)
    repeated = ilqg_rs.fit(
        *(np.repeat(a, counts, axis=0) for a in (states, actions, costs)), cost_model, ridge, **repeated_options
    )
    compared = model_arrays(weighted), model_arrays(repeated)
    if cost_model == "state_action":
        # Its ridge is chosen by GCV, which counts rows: only the dynamics compare.
        compared = compared[0][:3] + compared[0][7:], compared[1][:3] + compared[1][7:]
    else:
        np.testing.assert_allclose(weighted.cost_r2, repeated.cost_r2, atol=1e-9)
    for a, b in zip(*compared, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9)


def test_scaling_the_weights_changes_nothing():
    rng = np.random.default_rng(2)
    states, actions, costs = random_batch(rng, samples=50)
    weights = rng.uniform(0.1, 2.0, size=50)
    a = ilqg_rs.fit(states, actions, costs, weights=weights)
    b = ilqg_rs.fit(states, actions, costs, weights=1e-3 * weights)
    for x, y in zip(model_arrays(a), model_arrays(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "weights, message",
    [
        (np.ones(13), "weights"),
        (np.full(14, np.nan), "weights"),
        (-np.ones(14), "weights"),
        (np.eye(14)[0], "at least two positive"),
        (np.ones((14, 1)), "weights"),
    ],
)
def test_bad_weights_are_value_errors(weights, message):
    states, actions, costs = random_batch(np.random.default_rng(3))
    with pytest.raises(ValueError, match=message):
        ilqg_rs.fit(states, actions, costs, "state_action", weights=weights)


@pytest.mark.parametrize(
    "options, name",
    [
        ({"reuse": -1.0}, "reuse"),
        ({"reuse_width": 0.0}, "reuse_width"),
        ({"min_samples": 1}, "min_samples"),
        ({"reuse": float("nan")}, "reuse"),
    ],
)
def test_bad_reuse_settings_are_value_errors(options, name):
    with pytest.raises(ValueError, match=name):
        ilqg_rs.Learner(np.zeros(2), seed=0, **options)


def kinematic_batch(learner, target, count):
    """Rollouts of x1 = u0 from x0 (T = 1), cost |x - target|^2."""
    noise = learner.sample_noise(count)
    x0 = np.repeat(learner.x0[None], count, axis=0)
    ctrl = learner.controller
    actions = np.stack([ctrl.act(0, x0[i], noise[i, 0]) for i in range(count)])[:, None]
    states = np.stack([x0, actions[:, 0]], axis=1)
    costs = ((states - target) ** 2).sum(-1)
    return states, actions, costs


def test_learner_weights_follow_the_kernel_and_shrink_the_batch():
    target = np.array([0.4, -0.3])
    learner = ilqg_rs.Learner(np.zeros(2), horizon=1, n_samples=20, step_rule="gps", seed=4, reuse=0.5, reuse_width=2.0)
    assert learner.batch_size == 20 and learner.reuse_weights.shape == (0,)
    states, actions, costs = kinematic_batch(learner, target, 20)
    learner.tell(states, actions, costs)
    ctrl = learner.controller  # the new controller: the weights are under it
    mean = np.stack([ctrl.act(0, states[i, 0]) for i in range(20)])
    expected = 0.5 * np.exp(-((actions[:, 0] - mean) ** 2).sum(-1) / (2 * 2.0**2))
    np.testing.assert_allclose(learner.reuse_weights, expected, rtol=1e-12)
    size = max(learner.min_samples, 20 - int(np.floor(expected.sum())))
    assert learner.batch_size == size < 20
    assert learner.sample_noise().shape == (size, 1, 2)
    small = kinematic_batch(learner, target, size - 1)
    with pytest.raises(ValueError, match="batch_size"):
        learner.tell(*small)
    learner.tell(*kinematic_batch(learner, target, size))
    assert learner.reuse_weights.shape == (20 + size,)


def test_reuse_off_keeps_no_past_and_asks_for_full_batches():
    learner = ilqg_rs.Learner(np.zeros(2), horizon=1, n_samples=20, step_rule="gps", seed=5, reuse=0.0)
    learner.tell(*kinematic_batch(learner, np.ones(2), 20))
    assert learner.batch_size == 20 and learner.reuse_weights.shape == (0,)


def test_the_past_is_saved_and_the_run_continues_identically(tmp_path):
    target = np.array([0.4, -0.3])
    learner = ilqg_rs.Learner(np.zeros(2), horizon=1, n_samples=20, step_rule="gps", seed=6, reuse=1.0)
    learner.tell(*kinematic_batch(learner, target, 20))
    copy = pickle.loads(pickle.dumps(learner))
    learner.save(tmp_path / "learner.json")
    loaded = ilqg_rs.Learner.load(tmp_path / "learner.json")
    assert copy == learner == loaded
    np.testing.assert_array_equal(copy.reuse_weights, learner.reuse_weights)
    for other in (copy, loaded):
        other.tell(*kinematic_batch(other, target, other.batch_size))
    learner.tell(*kinematic_batch(learner, target, learner.batch_size))
    assert copy == learner == loaded


def true_final_distance(situation, controller):
    exact = IiwaPositioning.situation(situation, n_threads=1)
    return float(exact.rollouts(controller, np.zeros((1, 1, 7))).true_distances[0, -1])


@pytest.mark.parametrize("situation", ["S", "R"])
def test_reuse_reaches_the_target_with_smaller_batches(situation):
    env = IiwaPositioning.situation(situation, n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    assert learner.reuse == 1.0
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged and history.final_distance < 0.1
    assert true_final_distance(situation, learner.controller) < 0.1
    sizes = [row["batch_size"] for row in history.rows]
    # the start pose's rollout, known without moving, is the first fit's eighth sample
    assert learner.n_samples == 8 and sizes[0] == 7
    assert all(learner.min_samples <= s <= 8 for s in sizes)


def kernel_weights(learner, states, actions):
    """Sample reuse's weights by hand: exp(-|u - (K x + k)|^2 / (2 width^2)) at T = 1."""
    ctrl = learner.controller
    mean = np.stack([ctrl.K[0] @ x + ctrl.k[0] for x in states[:, 0]])
    return learner.reuse * np.exp(-((actions[:, 0] - mean) ** 2).sum(-1) / (2 * learner.reuse_width**2))


def evaluate_all(env, learner):
    """One noise-free rollout of each candidate, told to the learner; the rollouts."""
    runs = env.rollouts(learner.candidates[0], np.zeros((1, 1, 7)))
    for candidate in learner.candidates[1:]:
        runs = ilqg_rs.Trajectories.concatenate([runs, env.rollouts(candidate, np.zeros((1, 1, 7)))])
    learner.evaluate(ilqg_rs.distance_cost(runs.distances), states=runs.states, tool_points=runs.tool_points)
    return runs


def test_evaluated_rollouts_join_the_reused_samples_and_spare_one_sample():
    env = IiwaPositioning.situation("R", n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0, secant=False)
    batch = env.rollouts(learner.controller, learner.sample_noise())
    costs = ilqg_rs.distance_cost(batch.distances)
    learner.tell(batch.states, batch.actions, costs, tool_points=batch.tool_points)
    candidates = learner.candidates
    runs = evaluate_all(env, learner)
    # the batch, then each evaluated rollout (its action its controller's mean command)
    assert learner.reuse_weights.shape == (8 + len(candidates),)
    commands = np.stack([c.act(0, x) for c, x in zip(candidates, runs.states[:, 0], strict=True)])[:, None]
    states = np.concatenate([batch.states, runs.states])
    expected = kernel_weights(learner, states, np.concatenate([batch.actions, commands]))
    np.testing.assert_allclose(learner.reuse_weights, expected, rtol=1e-12, atol=1e-300)
    # the kept candidate is the current controller: its rollout weighs a whole sample
    ctrl = learner.controller
    kept = [i for i, c in enumerate(candidates) if np.array_equal(c.k, ctrl.k) and np.array_equal(c.K, ctrl.K)]
    assert kept and learner.reuse_weights[8 + kept[0]] == pytest.approx(1.0, abs=1e-12)
    credit = expected[:8].sum() + min(1.0, expected[8:].sum())
    assert learner.batch_size == max(learner.min_samples, 8 - int(np.floor(credit + 1e-6))) == 7


def test_observed_rollouts_join_the_first_fit_once():
    env = IiwaPositioning.situation("S", n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    start = env.rollouts(learner.controller, np.zeros((1, 1, 7)))  # commands x0: stays there
    told = (start.states, start.actions, ilqg_rs.distance_cost(start.distances))
    learner.observe(*told, tool_points=start.tool_points)
    np.testing.assert_allclose(learner.reuse_weights, [1.0])
    assert learner.batch_size == 7 and learner.sample_noise().shape == (7, 1, 7)
    learner.observe(*told, tool_points=start.tool_points)  # the same measurement again
    assert learner.reuse_weights.shape == (1,)
    # more measured rollouts near x0 weigh in, but together they spare one sample
    for offset in (0.5, -0.5):
        near = env.rollouts(learner.controller, np.full((1, 1, 7), offset))
        costs = ilqg_rs.distance_cost(near.distances)
        learner.observe(near.states, near.actions, costs, tool_points=near.tool_points)
    assert learner.reuse_weights.shape == (3,) and learner.reuse_weights.sum() > 2.5
    assert learner.batch_size == 7
    # they are saved with the learner
    assert pickle.loads(pickle.dumps(learner)) == learner


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda a: {**a, "states": a["states"][:, :1]}, "states"),
        (lambda a: {**a, "actions": a["actions"][..., :3]}, "actions"),
        (lambda a: {**a, "costs": np.full_like(a["costs"], np.nan)}, "costs"),
        (lambda a: {**a, "tool_points": None}, "tool_points"),
        (lambda a: {**a, "tool_points": a["tool_points"][:, :, :, :2]}, "tool_points"),
        (lambda a: {**a, "tool_points": np.full_like(a["tool_points"], np.inf)}, "tool_points"),
    ],
)
def test_bad_observations_are_value_errors(change, message):
    env = IiwaPositioning.situation("S", n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    start = env.rollouts(learner.controller, np.zeros((1, 1, 7)))
    arrays = dict(
        states=start.states,
        actions=start.actions,
        costs=ilqg_rs.distance_cost(start.distances),
        tool_points=start.tool_points,
    )
    with pytest.raises(ValueError, match=message):
        learner.observe(**change(arrays))
    assert learner.reuse_weights.shape == (0,)


def test_before_first_batch_is_the_learner_learn_samples_from_and_checks_the_start():
    env = IiwaPositioning.situation("R", n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    prepared = ilqg_rs.loop.before_first_batch(env, learner, env.x0)
    assert learner.batch_size == 8 and learner.reuse_weights.shape == (0,)  # left as it was
    assert prepared.batch_size == 7
    history = ilqg_rs.learn(env, learner, progress=False, max_iterations=1)
    assert history.rows[0]["batch_size"] == prepared.batch_size
    for start in (env.x0[:3], np.full(7, np.nan)):
        with pytest.raises(ValueError, match="start"):
            ilqg_rs.loop.before_first_batch(env, learner, start)


def test_observing_without_reuse_is_a_value_error():
    env = IiwaPositioning.situation("S", n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0, reuse=0.0)
    start = env.rollouts(learner.controller, np.zeros((1, 1, 7)))
    with pytest.raises(ValueError, match="reuse"):
        learner.observe(start.states, start.actions, ilqg_rs.distance_cost(start.distances), start.tool_points)


def test_reuse_under_arm_like_noise_is_confirmed_and_true():
    env = IiwaPositioning.situation("R", noise=MeasurementNoise.arm_like(), noise_seed=3, n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=3)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged and history.rows[-1]["confirmed"]
    assert true_final_distance("R", learner.controller) < 0.1
    # the start's rollout, measured off x0 by the start's scatter, still spares a sample of 9
    assert learner.n_samples == 9 and history.rows[0]["batch_size"] == 8
    assert all(learner.min_samples <= row["batch_size"] <= 8 for row in history.rows)


def test_reused_samples_from_other_starts_lend_the_start_no_influence():
    # Staying where the last rollout ended, the starts of reused samples spread over tens of
    # degrees; the start's columns are kept only when the new batch alone determines them, so
    # the kinematic arm's controller keeps no feedback on the start and works from x0 too.
    # Without secant steps and with a wide kernel, so that the batches near the target reuse
    # their predecessors (the evaluated rollouts alone spare a batch one sample).
    env = IiwaPositioning.situation("R", n_threads=1, between_rollouts="stay")
    options = dict(secant=False, reuse_width=6.0)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0, **options)
    history = ilqg_rs.learn(env, learner, progress=False, start_tolerance=np.inf)
    assert history.converged and min(row["batch_size"] for row in history.rows) < learner.n_samples - 1
    assert np.abs(learner.controller.K).max() == 0.0
    assert true_final_distance("R", learner.controller) < 0.1


def test_a_state_written_before_sample_reuse_loads_with_reuse_off():
    env = IiwaPositioning.situation("S", n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    state = learner.__getstate__()
    for key in ("reuse", "reuse_width", "min_samples"):
        del state["config"][key]
    del state["past"]
    old = ilqg_rs.Learner.__new__(ilqg_rs.Learner, env.x0)
    old.__setstate__(state)
    assert old.reuse == 0.0 and (old.reuse_width, old.min_samples) == (3.0, 3)


def _state_json(learner):
    return json.dumps(to_json(learner.__getstate__()), sort_keys=True)


@pytest.mark.parametrize("name", ["states", "actions", "costs", "tool_points"])
@pytest.mark.parametrize("magnitude", [1e151, 1e154, 1e300])
def test_huge_observations_are_refused_and_leave_the_learner_as_it_was(name, magnitude):
    """Data whose squares overflow float64 would break every later fit: refused, naming the
    argument, and the learner's state is the same afterwards (its JSON too)."""
    env = IiwaPositioning.situation("S", n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    start = env.rollouts(learner.controller, np.zeros((1, 1, 7)))
    arrays = dict(
        states=start.states,
        actions=start.actions,
        costs=ilqg_rs.distance_cost(start.distances),
        tool_points=start.tool_points,
    )
    before = _state_json(learner)
    huge = arrays[name].copy()
    huge.flat[-1] = magnitude
    with pytest.raises(ValueError, match=rf"^{name}: a value of magnitude .* beyond 1e150"):
        learner.observe(**{**arrays, name: huge})
    assert _state_json(learner) == before
    # ... and the learner goes on: a batch is told as before
    batch = env.rollouts(learner.controller, learner.sample_noise())
    update = learner.tell(batch.states, batch.actions, ilqg_rs.distance_cost(batch.distances), batch.tool_points)
    assert np.isfinite(update.kl)


@pytest.mark.parametrize("name", ["states", "actions", "tool_points"])
def test_a_huge_batch_is_refused_by_tell_and_leaves_the_learner_as_it_was(name):
    env = IiwaPositioning.situation("S", n_threads=1)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    batch = env.rollouts(learner.controller, learner.sample_noise())
    arrays = dict(
        states=batch.states,
        actions=batch.actions,
        costs=ilqg_rs.distance_cost(batch.distances),
        tool_points=batch.tool_points,
    )
    before = _state_json(learner)
    huge = arrays[name].copy()
    huge.flat[0] = -1e154
    with pytest.raises(ValueError, match=rf"^{name}: a value of magnitude .* beyond 1e150"):
        learner.tell(**{**arrays, name: huge})
    assert _state_json(learner) == before
    assert np.isfinite(learner.tell(**arrays).kl)
