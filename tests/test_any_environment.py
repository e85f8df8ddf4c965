"""Environments whose action is not the next state, other sizes and units: ``learn`` and the
Learner's defaults follow the problem, and a failed step does not lose the run.

Notation: state ``x`` (n), action ``u`` (m), horizon ``T``, samples ``N``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.environment import ACTION_RANGE_UNITS, action_units
from problems import PointMass


class Redundant:
    """Three actions drive two coordinates (m = 3 > n = 2): ``x' = x + B u``."""

    state_dim, action_dim = 2, 3
    exact_measurements = True
    B = np.array([[1.0, 0.5, 0.0], [0.0, 0.5, 1.0]])

    def reset(self):
        self.x = np.zeros(2)
        return self.x.copy()

    def step(self, u):
        self.x = self.x + self.B @ np.asarray(u, dtype=float)
        return self.x.copy()

    def distance(self, x):
        return float(np.linalg.norm(x - np.array([40.0, 25.0])))

    def tool_points(self, x):
        return np.array([[x[0], x[1], 0.0]])


def _learner(env, cost_model, **options):
    task = {"targets": [[*env.goal, 0.0]] if hasattr(env, "goal") else [[40.0, 25.0, 0.0]]}
    extra = task if cost_model == "task" else {}
    return ilqg_rs.Learner(env.reset(), u0=np.zeros(env.action_dim), cost_model=cost_model, **extra, **options)


@pytest.mark.parametrize("step_rule", ["line_search", "paper", "gps"])
@pytest.mark.parametrize("cost_model", ["task", "state", "state_action"])
def test_learn_reaches_the_goal_when_the_action_is_not_the_next_state(cost_model, step_rule):
    env = PointMass()
    learner = _learner(env, cost_model, horizon=3, step_rule=step_rule, seed=1)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged and history.stop_reason == "converged", history.to_frame().to_string()
    # Judged by the truth: the learner's commands, rolled out afresh.
    assert env.final_distance(learner) < 0.1
    # Exact measurements: no confirmation rollouts; the rules without a line search measure
    # each new controller once more.
    evaluations = 0 if step_rule == "line_search" else history.iterations
    assert history.rollouts == learner.rollouts + evaluations


@pytest.mark.parametrize("cost_model", ["task", "state"])
def test_more_actions_than_states(cost_model):
    env = Redundant()
    learner = ilqg_rs.Learner(
        env.reset(),
        u0=np.zeros(3),
        horizon=1,
        cost_model=cost_model,
        seed=0,
        **({"targets": [[40.0, 25.0, 0.0]]} if cost_model == "task" else {}),
    )
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged, history.to_frame().to_string()


class Kinematic:
    """Seven joint targets that the joints reach exactly; the tool point is the first three."""

    state_dim = action_dim = 7
    exact_measurements = True

    def reset(self):
        self.x = np.zeros(7)
        return self.x.copy()

    def step(self, u):
        self.x = np.asarray(u, dtype=float).copy()
        return self.x.copy()

    def distance(self, x):
        return float(np.linalg.norm(x[:3] - np.array([4.0, 2.5, 1.0])))

    def tool_points(self, x):
        return x[None, :3].copy()


def test_a_position_commanded_environment_says_so_and_spares_the_start_pose_rollout():
    plain, declared = Kinematic(), Kinematic()
    declared.action_is_next_state = True
    first = []
    for env in (plain, declared):
        learner = ilqg_rs.Learner(env.reset(), cost_model="task", targets=[[4.0, 2.5, 1.0]], seed=3)
        history = ilqg_rs.learn(env, learner, progress=False)
        assert history.converged
        first.append(history.rows[0])
    # Known without moving, the start pose's rollout is one sample of the first fit and the
    # line search's first baseline.
    assert first[1]["batch_size"] == first[0]["batch_size"] - 1
    assert first[1]["rollouts"] == first[0]["rollouts"] - 2


def test_the_objective_is_the_end_of_the_horizon_by_default():
    env = PointMass()
    learner = _learner(env, "task", horizon=3, seed=0)
    assert learner.horizon_cost == "final" and learner.score == "final"
    np.testing.assert_array_equal(learner.cost_weights, [0.0, 0.0, 0.0, 1.0])
    # Summed over the horizon the optimum passes by the goal: every step's distance counts.
    summed = _learner(env, "task", horizon=3, seed=0)
    history = ilqg_rs.learn(env, summed, progress=False, horizon_cost="sum", max_iterations=6)
    assert summed.horizon_cost == "sum" and summed.score == "total"
    assert history.settings["horizon_cost"] == "sum"
    assert not history.converged and history.final_distance > 10 * history.tolerance


def test_weights_per_step_are_checked_and_recorded():
    env = PointMass()
    weights = [0.0, 0.0, 0.1, 1.0]
    learner = _learner(env, "state", horizon=3, seed=0, horizon_cost=weights)
    np.testing.assert_array_equal(learner.horizon_cost, weights)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged and history.settings["horizon_cost"] == weights
    for bad in ([1.0, 0.0, 0.0, 0.0], [0.0, 1.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, math.nan, 1.0], "last"):
        with pytest.raises(ValueError, match="horizon_cost"):
            _learner(env, "state", horizon=3, horizon_cost=bad)
    # After its first step a learner keeps its objective.
    with pytest.raises(RuntimeError, match="horizon_cost"):
        learner.horizon_cost = "sum"


@pytest.mark.parametrize(
    ("cost_model", "n", "m", "horizon", "expected", "noisy"),
    [
        ("state", 7, 7, 3, 40, 60),  # the iiwa's measured defaults
        ("task", 7, 7, 1, 8, 9),
        ("state", 8, 2, 3, 49, 75),  # 45 parameters for n = 8
        ("task", 10, 2, 1, 11, 12),  # the tool points' regression on 10 states
        ("task", 4, 2, 3, 7, 8),  # the dynamics on [x; u] beyond the first step
        ("state_action", 4, 2, 3, 32, 47),  # its quadratic in [x; u]: 28 parameters
    ],
)
def test_the_recommended_batch_follows_the_problem(cost_model, n, m, horizon, expected, noisy):
    task = {"targets": [[0.0, 0.0, 0.0]]} if cost_model == "task" else {}
    learner = ilqg_rs.Learner(np.zeros(n), u0=np.zeros(m), horizon=horizon, cost_model=cost_model, **task)
    assert learner.n_samples == expected
    learner.noisy_measurements = True
    assert learner.n_samples == noisy


def test_a_batch_too_small_for_the_fits_is_refused_at_construction():
    with pytest.raises(ValueError, match=r"n_samples: .*'state' model's fits .* at least 45 samples"):
        ilqg_rs.Learner(np.zeros(8), u0=np.zeros(2), n_samples=40)
    with pytest.raises(ValueError, match=r"n_samples: .*at least 11 samples"):
        ilqg_rs.Learner(np.zeros(10), u0=np.zeros(2), cost_model="task", targets=[[0, 0, 0]], n_samples=8)


def test_action_units_come_from_the_environment():
    torques = PointMass(limits=[[-1.0, 1.0], [-4.0, 4.0]])
    np.testing.assert_allclose(action_units(torques, 2), [2.0 / ACTION_RANGE_UNITS, 8.0 / ACTION_RANGE_UNITS])
    torques.action_unit = 0.5
    np.testing.assert_array_equal(action_units(torques, 2), [0.5, 0.5])
    torques.action_unit = [0.5, -1.0]
    with pytest.raises(ValueError, match="action_unit"):
        action_units(torques, 2)
    assert action_units(PointMass(), 2) is None  # no range, nothing declared
    half_open = PointMass(limits=[[-1.0, 1.0], [-math.inf, math.inf]])
    np.testing.assert_allclose(action_units(half_open, 2), [2.0 / ACTION_RANGE_UNITS, 1.0])


def test_learn_scales_exploration_and_margins_to_the_action_range():
    # Accelerations limited to ±1 mm per step²: a margin of one raw unit would leave no room.
    env = PointMass(goal=(2.0, -1.0), limits=[[-1.0, 1.0], [-1.0, 1.0]])
    learner = _learner(env, "task", horizon=3, seed=2)
    np.testing.assert_array_equal(learner.action_unit, [1.0, 1.0])
    assert not learner.action_unit_given
    history = ilqg_rs.learn(env, learner, progress=False)
    unit = 2.0 / ACTION_RANGE_UNITS
    np.testing.assert_allclose(learner.action_unit, [unit, unit])
    assert history.settings["action_unit"] == pytest.approx([unit, unit])
    assert history.converged and env.final_distance(learner) < 0.1
    commands = learner.result.mean_actions  # along the noise-free rollout the task model keeps
    assert commands.shape == (3, 2)
    assert np.all(np.abs(commands) <= learner.bounds[:, 1] - learner.bound_margin * unit + 1e-9)


def test_given_action_units_shape_the_initial_exploration_and_are_kept():
    learner = ilqg_rs.Learner(np.zeros(2), cov_ini=4.0, action_unit=[0.5, 3.0])
    np.testing.assert_allclose(learner.controller.cov[0], np.diag([4.0 * 0.25, 4.0 * 9.0]))
    assert learner.action_unit_given
    env = Redundant()
    ilqg_rs.loop.defaults_from_environment(learner, type("Limited", (), {"joint_limits": [[-9, 9]] * 2})())
    np.testing.assert_array_equal(learner.action_unit, [0.5, 3.0])
    with pytest.raises(ValueError, match="action_unit"):
        ilqg_rs.Learner(np.zeros(2), action_unit=[1.0, 0.0])
    with pytest.raises(ValueError, match="action_unit"):
        ilqg_rs.Learner(np.zeros(2), action_unit=[1.0, 2.0, 3.0])
    assert env is not None


class Ridge:
    """One joint commanded by its target (degrees) whose distance is huge and concave near the
    start while ``hostile``: without the PSD projection its fitted cost has a curvature that
    no eta makes positive definite, so the step fails. Otherwise the distance to 30°."""

    state_dim = action_dim = 1
    exact_measurements = True
    action_is_next_state = True

    def __init__(self):
        self.hostile = True

    def reset(self):
        self.x = np.zeros(1)
        return self.x.copy()

    def step(self, u):
        self.x = np.asarray(u, dtype=float).copy()
        return self.x.copy()

    def distance(self, x):
        if self.hostile:
            return float(1e15 * abs(np.cos(x[0] / 10.0)))
        return float(abs(x[0] - 30.0))


def _ridge_learner(**options):
    return ilqg_rs.Learner(np.zeros(1), horizon=1, cost_model="state_action", psd=False, seed=0, **options)


def test_a_failed_step_is_a_rejected_iteration_with_its_reason():
    env = Ridge()

    def calm_down(row):
        env.hostile = False

    learner = _ridge_learner()
    history = ilqg_rs.learn(env, learner, progress=False, callback=calm_down)
    first = history.rows[0]
    assert first["accepted"] is False and "not positive definite" in first["failure"]
    assert first["distance"] == history.initial_distance and first["rollouts"] == first["batch_size"]
    assert all(row["failure"] is None for row in history.rows[1:])
    assert history.converged and history.rollouts == sum(row["rollouts"] for row in history.rows)
    assert learner.failed_steps == 0  # a step that did not fail resets the count


def test_failed_steps_in_a_row_end_the_run_with_its_reason():
    learner = _ridge_learner()
    before = learner.controller
    history = ilqg_rs.learn(Ridge(), learner, progress=False)
    assert history.stop_reason == "failed_steps" and history.iterations == ilqg_rs.MAX_FAILED_STEPS
    assert "failed_steps" in repr(history)
    assert learner.stop() == {"failed_steps": ilqg_rs.MAX_FAILED_STEPS}
    assert history.rollouts == learner.rollouts == sum(row["batch_size"] for row in history.rows)
    assert learner.controller == before


def test_a_failed_tell_keeps_the_controller_and_counts_the_batch():
    env = Ridge()
    learner = _ridge_learner(n_samples=10)
    noise = learner.sample_noise()
    actions = noise[:, :, :1] * 1.0
    states = np.concatenate([np.zeros((10, 1, 1)), actions], axis=1)
    costs = ilqg_rs.distance_cost(np.array([[env.distance(x) for x in row] for row in states]), 0.1, 1e-7)
    before = learner.controller
    update = learner.tell(states, actions, costs)
    assert update.accepted is False and update.failure is not None and "step failed" in update.message
    assert learner.failed_steps == 1 and learner.rollouts == 10 and learner.iteration == 1
    assert not learner.awaits_evaluation and learner.controller == before
    # Bad input is no failed step: it is refused, and nothing changes.
    with pytest.raises(ValueError, match="states"):
        learner.tell(np.zeros((10, 3, 1)), actions, costs)
    assert learner.failed_steps == 1 and learner.rollouts == 10


class Breaks(PointMass):
    """The link drops after ``steps`` steps."""

    def __init__(self, steps, limits=None):
        super().__init__(limits=limits)
        self.left = steps

    def step(self, u):
        self.left -= 1
        if self.left < 0:
            raise ConnectionError("the link dropped")
        return super().step(u)


def test_an_exception_from_the_environment_carries_the_history_so_far():
    # A goal out of reach of the bounded accelerations: the run goes on; the link drops in its
    # second iteration.
    limits = [[-1.0, 1.0], [-1.0, 1.0]]
    run = {"tolerance": 0.1, "progress": False}
    reference = PointMass(limits=limits)
    first = ilqg_rs.learn(reference, _learner(reference, "task", horizon=3, seed=0), max_iterations=1, **run)
    steps = first.rows[0]["rollouts"] * 3
    env = Breaks(steps + 4, limits)
    learner = _learner(env, "task", horizon=3, seed=0)
    with pytest.raises(ConnectionError) as caught:
        ilqg_rs.learn(env, learner, **run)
    history = caught.value.history
    assert history.stop_reason == "error" and history.rows == first.rows
    assert "history" in " ".join(getattr(caught.value, "__notes__", ["history (Python 3.10)"]))


def test_an_exception_from_a_callback_carries_the_history_too():
    def interrupt(row):
        if row["iteration"] == 2:
            raise KeyboardInterrupt

    env = PointMass()
    with pytest.raises(KeyboardInterrupt) as caught:
        ilqg_rs.learn(
            env, _learner(env, "state", horizon=3, seed=0), tolerance=1e-12, progress=False, callback=interrupt
        )
    assert caught.value.history.iterations == 2


# ---------------------------------------------------------------------------------------------
# The rest of the machinery where the action is not the next state
# ---------------------------------------------------------------------------------------------


class Crash(Exception):
    pass


class FlakyPointMass(PointMass):
    """A point mass whose link dies after ``budget`` moves."""

    def __init__(self, budget):
        super().__init__()
        self.budget, self.moves = budget, 0

    def step(self, u):
        if self.moves >= self.budget:
            raise Crash()
        self.moves += 1
        return super().step(u)


@pytest.mark.parametrize("cost_model", ["task", "state"])
def test_a_crashing_run_with_other_actions_resumes_to_the_same_history(tmp_path, cost_model):
    run = {"tolerance": 0.01, "progress": False}
    reference = ilqg_rs.learn(FlakyPointMass(10**9), _learner(PointMass(), cost_model, horizon=3, seed=5), **run)
    path, crashes = tmp_path / "run.jsonl", 0
    while True:
        env = FlakyPointMass(17)
        try:
            history = ilqg_rs.learn(env, _learner(env, cost_model, horizon=3, seed=5), log=path, **run)
            break
        except Crash:
            crashes += 1
    assert crashes >= 2 and history.converged
    assert history.rows == reference.rows
    assert history.settings["horizon_cost"] == "final" and history.settings["action_unit"] == [1.0, 1.0]


def test_a_study_over_an_environment_with_other_actions():
    from concurrent.futures import ThreadPoolExecutor

    from ilqg_rs import study

    with ThreadPoolExecutor(2) as pool:
        frame = study.run(
            {"cost_model": ["task", "state"]},
            seeds=2,
            env={"point mass": PointMass},
            fixed={"u0": [0.0, 0.0], "horizon": 3},
            executor=pool,
            progress=False,
        )
    assert frame["error"].isna().all(), frame["error"].tolist()
    assert frame["converged"].all() and len(frame) == 4


class NoisyPointMass(PointMass):
    """The point mass measured by a tracker with 0.01 mm of noise per coordinate."""

    exact_measurements = False

    def __init__(self):
        super().__init__()
        self.rng = np.random.default_rng(0)
        self.true = []

    def step(self, u):
        x = super().step(u)
        self.true.append(x.copy())
        return x + np.concatenate([0.01 * self.rng.standard_normal(2), np.zeros(2)])


def test_a_success_with_other_actions_is_confirmed_by_repeated_rollouts():
    env = NoisyPointMass()
    learner = _learner(env, "task", horizon=3, seed=2)
    history = ilqg_rs.learn(env, learner, progress=False)
    last = history.rows[-1]
    assert history.converged and last["confirmation"] == "repeated rollouts" and last["confirmations"] >= 3
    assert learner.noisy_measurements and learner.n_samples == 8  # one more than exact: 7
    # The truth: the controller kept, rolled out without measurement noise.
    assert PointMass.final_distance(PointMass(), learner) < 0.1


def test_a_learner_with_other_actions_restarts_as_a_new_one():
    learner = _learner(PointMass(), "task", horizon=3, seed=1)
    env = PointMass()
    ilqg_rs.learn(env, learner, progress=False, max_iterations=1, tolerance=1e-9)
    learner.restart(11)
    fresh = _learner(PointMass(), "task", horizon=3, seed=11)
    assert learner.controller == fresh.controller and learner.iteration == 0
    np.testing.assert_array_equal(learner.sample_noise(), fresh.sample_noise())
