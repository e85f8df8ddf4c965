"""The model-free baselines (``ilqg_rs.baselines``) and the distance-against-rollouts plot."""

from __future__ import annotations

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs import baselines, plot
from ilqg_rs.envs import IiwaPositioning


class LinearArm:
    """A 'robot' whose one tool point moves linearly with its 4 joints: p = A q + b (mm); the
    arm goes where it is told. Gauss-Newton is exact on it."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.A = rng.standard_normal((3, 4)) * 10.0
        self.b = rng.standard_normal(3)
        self.target_points = np.array([[30.0, -20.0, 10.0]])
        self.x0 = np.zeros(4)
        self.joint_limits = np.tile([-1000.0, 1000.0], (4, 1))
        self.moves = 0

    def reset(self):
        self.q = self.x0.copy()
        return self.q.copy()

    def step(self, u):
        self.moves += 1
        self.q = np.asarray(u, dtype=float).copy()
        return self.q.copy()

    def tool_points(self, x):
        return (self.A @ x + self.b)[None]

    def distance(self, x):
        return float(np.linalg.norm(self.tool_points(x) - self.target_points))


def test_a_curve_is_a_step_function_of_the_rollouts():
    curve = baselines.Curve("m", np.array([0, 1, 9, 17]), np.array([100.0, 50.0, 0.5, 0.05]))
    np.testing.assert_array_equal(curve.at([0, 1, 5, 9, 16, 17, 100]), [100, 50, 50, 0.5, 0.5, 0.05, 0.05])
    assert curve.rollouts_to(1.0) == 9 and curve.rollouts_to(0.1) == 17 and curve.rollouts_to(0.01) is None


def test_gauss_newton_is_exact_on_a_linear_arm_and_counts_every_move():
    for jacobian in ("finite-difference", "broyden"):
        arm = LinearArm()
        curve = baselines.gauss_newton(arm, jacobian=jacobian, tolerance=1e-6, damping=1e-12, h=1.0, max_step=1e6)
        # One rollout at the start pose, 4 for the Jacobian, one for the step: on the target.
        assert curve.rollouts.tolist() == [0, 1, 6] and curve.rollouts[-1] == arm.moves
        assert curve.distances[0] == pytest.approx(arm.distance(arm.x0))
        assert curve.distances[-1] < 1e-6


def test_gauss_newton_on_the_iiwa_reaches_the_tolerance():
    env = IiwaPositioning.situation("R")
    fd = baselines.gauss_newton(env, tolerance=0.01)
    assert fd.distances[-1] < 0.01 and fd.rollouts_to(0.01) == fd.rollouts[-1]
    assert set(np.diff(fd.rollouts[1:])) == {8}  # 7 displaced joints and the step
    broyden = baselines.gauss_newton(env, jacobian="broyden", tolerance=0.01)
    assert broyden.distances[-1] < 0.01
    steps = np.diff(broyden.rollouts[1:])
    assert steps[0] == 8 and set(steps[1:]) <= {1, 8}  # the step alone, or a fresh Jacobian after a failed one
    # Broyden never keeps a step that does not get closer.
    assert np.all(np.diff(broyden.distances[1:]) <= 0)


def test_cma_es_is_seeded_and_never_worse_than_its_best():
    pytest.importorskip("cma")
    arm = LinearArm()
    first = baselines.cma_es(arm, seed=3, sigma0=1.0, max_rollouts=300, tolerance=1e-3)
    again = baselines.cma_es(LinearArm(), seed=3, sigma0=1.0, max_rollouts=300, tolerance=1e-3)
    np.testing.assert_array_equal(first.rollouts, again.rollouts)
    np.testing.assert_array_equal(first.distances, again.distances)
    assert np.all(np.diff(first.distances) <= 0) and np.all(np.diff(first.rollouts) >= 0)
    assert first.rollouts[-1] <= 300 and first.label.startswith("CMA-ES (population")
    assert first.distances[-1] < first.distances[0] / 10


def test_baselines_refuse_bad_settings():
    with pytest.raises(ValueError, match="max_rollouts: expected a positive integer"):
        baselines.gauss_newton(LinearArm(), max_rollouts=0)
    with pytest.raises(ValueError, match="h: expected a finite number > 0"):
        baselines.gauss_newton(LinearArm(), jacobian="broyden", h=-1.0)
    with pytest.raises(ValueError, match="jacobian: expected one of"):
        baselines.gauss_newton(LinearArm(), jacobian="secant")


def test_distance_vs_rollouts_draws_the_median_and_a_band(tmp_path):
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    histories = []
    for seed in range(3):
        env = IiwaPositioning.situation("R")
        learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed)
        histories.append(ilqg_rs.learn(env, learner, progress=False))
    curves = [baselines.curve_of_history(h, "task model") for h in histories]
    for history, curve in zip(histories, curves, strict=True):
        assert curve.rollouts[-1] == history.rollouts and curve.distances[-1] == history.final_distance
    fd = baselines.gauss_newton(IiwaPositioning.situation("R"))
    ax = plot.distance_vs_rollouts({"task model": histories, "Gauss-Newton": [fd]}, band=(0.0, 1.0))
    median_line, fd_line = ax.get_lines()[:2]
    grid = np.arange(int(max(c.rollouts[-1] for c in [*curves, fd])) + 1)
    np.testing.assert_array_equal(median_line.get_xdata(), grid)
    np.testing.assert_allclose(median_line.get_ydata(), np.median([c.at(grid) for c in curves], axis=0))
    np.testing.assert_allclose(fd_line.get_ydata(), fd.at(grid))
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["task model (3 runs)", "Gauss-Newton"]
    assert len(ax.collections) == 1  # one band: the method with several runs
    ax.figure.savefig(tmp_path / "rollouts.png")
    plt.close("all")
    with pytest.raises(ValueError, match="band: expected two quantiles"):
        plot.distance_vs_rollouts({"a": [fd]}, band=(0.9, 0.1))
    with pytest.raises(ValueError, match="runs: expected at least one run per method"):
        plot.distance_vs_rollouts({"a": []})
