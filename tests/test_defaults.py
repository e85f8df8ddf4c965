"""The defaults written out in the binding's signatures are the core's constants."""

from __future__ import annotations

import inspect

import ilqg_rs


def test_signature_defaults_are_the_papers_v_and_alpha() -> None:
    assert (ilqg_rs.DEFAULT_V, ilqg_rs.DEFAULT_ALPHA) == (0.1, 1e-7)
    for function in (ilqg_rs.fit, ilqg_rs.distance_cost, ilqg_rs._core.Learner):
        parameters = inspect.signature(function).parameters
        assert parameters["v"].default == ilqg_rs.DEFAULT_V, function
        assert parameters["alpha"].default == ilqg_rs.DEFAULT_ALPHA, function


def test_the_core_decides_the_defaults_of_a_learner() -> None:
    x0 = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]  # seven joints, as the iiwa's defaults were measured on
    state = ilqg_rs.Learner(x0, seed=0)
    assert state.u0.tolist() == x0 and (state.horizon, state.n_samples) == (3, 40)
    task = ilqg_rs.Learner(x0, cost_model="task", targets=[[0.0, 0.0, 0.0]], seed=0)
    assert (task.horizon, task.n_samples, task.line_search_factors) == (1, 8, [1.0, 0.25])
    assert (task.reuse, task.reuse_width, task.min_samples) == (1.0, 3.0, 3)
    assert (state.reuse, state.reuse_width, state.min_samples) == (0.0, 3.0, 3)
    assert (state.horizon_cost, state.score, state.action_unit.tolist()) == ("final", "final", [1.0] * 7)
    envelope = ilqg_rs.SafetyEnvelope([-5.0] * 7, [5.0] * 7)
    assert ilqg_rs.Learner(x0, envelope=envelope, seed=0).bounds.tolist() == [[-5.0, 5.0]] * 7
    # The batch follows the problem: three states, the quadratic's 10 parameters and 4 more.
    assert ilqg_rs.Learner(x0[:3], seed=0).n_samples == 14
    assert ilqg_rs.Learner(x0[:3], cost_model="task", targets=[[0.0, 0.0, 0.0]], seed=0).n_samples == 4


def test_noisy_measurements_resize_a_recommended_batch_only() -> None:
    x0 = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    state = ilqg_rs.Learner(x0, seed=0)
    state.noisy_measurements = True
    assert (state.n_samples, state.batch_size) == (60, 60)
    state.noisy_measurements = False
    assert state.n_samples == 40
    assert ilqg_rs.Learner(x0, seed=0, noisy_measurements=True).n_samples == 60
    assert ilqg_rs.Learner(x0, seed=0, n_samples=40, noisy_measurements=True).n_samples == 40
    task = ilqg_rs.Learner(x0, cost_model="task", targets=[[0.0, 0.0, 0.0]], seed=0, noisy_measurements=True)
    assert task.n_samples == 9
    # The flag and the recommendation travel with the learner.
    copy = ilqg_rs.Learner.__new__(ilqg_rs.Learner, [0.0])
    copy.__setstate__(state.__getstate__())
    copy.noisy_measurements = True
    assert copy.n_samples == 60
