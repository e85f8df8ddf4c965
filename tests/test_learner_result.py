"""``Learner.result``, ``Learner.stop()`` and ``Learner.rollouts`` (pycma's conveniences), on
the toy kinematic system of ``test_learner.py`` and the bundled iiwa."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning
from test_learner import N, evaluation_costs, make, rollout


def test_rollouts_count_every_batch_and_every_evaluation():
    for rule in ("paper", "gps", "line_search"):
        learner = make(rule)
        told = 0
        for _ in range(4):
            X, U, C = rollout(learner.controller, learner.sample_noise(), N)
            learner.tell(X, U, C)
            told += N
            if learner.candidates:
                # Evaluate only the first two: the count is what was told, not what was offered.
                costs = evaluation_costs(learner.candidates)[:2]
                learner.evaluate(costs)
                told += len(costs)
            assert learner.rollouts == told, rule
            assert learner.result.rollouts == told and learner.result.iterations == learner.iteration
        assert f"rollouts={told}" in repr(learner)
        assert pickle.loads(pickle.dumps(learner)).rollouts == told


def test_a_state_written_before_rollouts_were_counted_loads_with_zero():
    learner = make()
    state = learner.__getstate__()
    assert state.pop("rollouts") == 0
    restored = ilqg_rs.Learner.__new__(ilqg_rs.Learner, state["config"]["x0"])
    restored.__setstate__(state)
    assert restored.rollouts == 0


def test_result_is_the_kept_controller_and_its_measured_score():
    learner = make(score="final")
    X, U, C = rollout(learner.controller, learner.sample_noise(), N)
    learner.tell(X, U, C)
    learner.evaluate(evaluation_costs(learner.candidates))
    result = learner.result
    assert result.controller == learner.controller
    assert result.cost == learner.baseline_cost and result.distance is None  # the state model knows no distance
    # The mean commands are those of a noise-free rollout of the kept controller.
    _, U_free, C_free = rollout(learner.controller, None, 1)
    np.testing.assert_allclose(result.mean_actions, U_free[0], rtol=0, atol=1e-12)
    assert result.cost == pytest.approx(C_free[0, -1], rel=1e-12)  # score="final": c_T
    assert "LearnerResult(distance=None" in repr(result)


def test_the_task_model_knows_its_distance():
    env = IiwaPositioning.situation("R")
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=0)
    assert learner.result.distance is None and learner.result.cost is None  # nothing measured yet
    history = ilqg_rs.learn(env, learner, tolerance=0.1, progress=False)
    assert history.converged
    result = learner.result
    # The kinematic arm ends where the last mean command puts it.
    assert result.distance == pytest.approx(env.distance(result.mean_actions[-1]), rel=1e-9)
    assert result.distance == pytest.approx(history.final_distance, rel=1e-9)
    assert learner.stop(tolerance=0.1) == {"tolerance": 0.1}
    assert learner.stop(tolerance=result.distance / 2) == {}
    # learn knew the start's score without moving; the learner was told it as a row.
    assert result.rollouts == history.rollouts + 1


def test_stop_reports_the_criteria_met():
    learner = make()
    assert learner.stop() == {} and not learner.stop(max_iterations=1, max_rollouts=1000)
    X, U, C = rollout(learner.controller, learner.sample_noise(), N)
    learner.tell(X, U, C)
    assert learner.stop(max_iterations=1, max_rollouts=1) == {}  # candidates await evaluate()
    learner.evaluate(evaluation_costs(learner.candidates))
    told = learner.rollouts
    assert learner.stop(max_iterations=1) == {"max_iterations": 1}
    assert learner.stop(max_iterations=2) == {}
    assert learner.stop(max_rollouts=told) == {"max_rollouts": told}
    assert learner.stop(max_rollouts=told + 1) == {}
    score = learner.baseline_cost
    assert learner.stop(max_cost=score * 1.001 + 1e-12) == {"max_cost": score * 1.001 + 1e-12}
    assert learner.stop(max_cost=score * 0.999 - 1e-12) == {}
    assert learner.stop(tolerance=1e6) == {}  # the state model does not know its distance


def test_stop_at_the_epsilon_floor_after_rejections():
    learner = make(epsilon=1e4)
    for _ in range(12):
        if learner.stop():
            break
        X, U, C = rollout(learner.controller, learner.sample_noise(), N)
        learner.tell(X, U, C)
        costs = evaluation_costs(learner.candidates)
        # Every candidate scores worse than the current controller: rejected. (The first
        # iteration measures the current controller itself, in the first row.)
        if learner.baseline_cost is None:
            costs[1:] = costs[0] + 1.0
        else:
            costs[:] = learner.baseline_cost + 1.0
        learner.evaluate(costs)
    assert learner.epsilon == ilqg_rs.EPSILON_MIN
    assert learner.stop() == {"epsilon_floor": ilqg_rs.EPSILON_MIN}
    # 1e4 / 256^k reaches 1e-6 at the fifth rejection.
    assert learner.iteration == 5


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"tolerance": 0.0}, "tolerance: expected a distance > 0"),
        ({"tolerance": float("nan")}, "tolerance: expected a finite number"),
        ({"max_cost": "1"}, "max_cost: expected a finite number"),
        ({"max_iterations": 0}, "max_iterations: expected a positive integer"),
        ({"max_rollouts": 2.5}, "max_rollouts: expected a positive integer"),
        ({"max_iterations": True}, "max_iterations: expected a positive integer"),
    ],
)
def test_stop_refuses_bad_criteria(options, message):
    with pytest.raises(ValueError, match=message):
        make().stop(**options)
