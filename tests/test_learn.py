"""Tests of the learning loop ``ilqg_rs.learn`` and its ``History`` on the bundled iiwa.

Units: joint angles in degrees, distances in mm. Every run uses a fixed seed; the default
``"state"`` learner (T = 3, N = 40) and the ``"task"`` learner (T = 1, N = 9) take well under a
second each in kinematic mode.
"""

import json
import math

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

import ilqg_rs
from ilqg_rs.envs import R_TCP_OFFSET, IiwaPositioning

PAPER_R_COMMAND = np.array([144.266, 25.351, 2.328, -56.812, 5.385, 24.984, 4.754])

ROW_KEYS = {
    "iteration",
    "secant_steps",
    "secant_accepted",
    "rollouts",
    "total_rollouts",
    "epsilon",
    "next_epsilon",
    "eta",
    "kl",
    "accepted",
    "mean_cost",
    "distance",
    "batch_size",
    "batch_distance",
    "spread",
    "cost_r2",
    "message",
    "failure",
    "confirmed",
    "confirmed_distance",
    "distance_bound",
    "confirmations",
    "confirmation",
    "motion_time",
    "total_motion_time",
    "restart",
}


# ------------------------------------------------------------------ helpers


def task_learner(env, seed, **options):
    return ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed, **options)


def noise_free_final_state(env, controller):
    """Independent check: the controller's mean rolled out with reset/step, the final state."""
    x = np.asarray(env.reset(), dtype=np.float64)
    horizon = np.shape(controller.K)[0]
    for t in range(horizon):
        u = np.asarray(controller.act(t, x), dtype=np.float64).reshape(-1)
        x = np.asarray(env.step(u), dtype=np.float64)
    return x


def noise_free_distance(env, controller):
    """The final distance (mm) of :func:`noise_free_final_state`."""
    return env.distance(noise_free_final_state(env, controller))


def stays_at_start(controller, x0):
    return bool(np.all(np.asarray(controller.K) == 0.0) and np.all(np.asarray(controller.k) == x0[None]))


class CountingEnv:
    """Delegates everything to ``env`` and records every batched rollout call."""

    def __init__(self, env):
        self._env = env
        self.calls = []  # (number of rollouts, noise-free?, controller stays at the start pose?)
        self.final_distances = []  # per call: (N,) final distances, mm

    def __getattr__(self, name):
        return getattr(self._env, name)

    def rollouts(self, controller, noise):
        noise = np.asarray(noise)
        self.calls.append((len(noise), bool(np.all(noise == 0.0)), stays_at_start(controller, self._env.x0)))
        result = self._env.rollouts(controller, noise)
        self.final_distances.append(np.asarray(result.distances)[:, -1].copy())
        return result

    @property
    def count(self):
        return sum(n for n, _, _ in self.calls)


class ThinEnv:
    """The generic protocol only: no batched ``rollouts``."""

    def __init__(self, env):
        self._env = env
        self.state_dim = env.state_dim
        self.action_dim = env.action_dim
        self.exact_measurements = env.exact_measurements
        self.action_is_next_state = env.action_is_next_state
        self.steps = 0

    @property
    def motion_time(self):
        return self._env.motion_time

    def reset(self):
        return self._env.reset()

    def step(self, u):
        self.steps += 1
        return self._env.step(u)

    def distance(self, x):
        return self._env.distance(x)

    def tool_points(self, x):
        return self._env.tool_points(x)


class Exposing:
    """Only the members ``names`` of ``env``: an environment with parts of the protocol left out."""

    def __init__(self, env, *names):
        self._env, self._names = env, names

    def __getattr__(self, name):
        if name in self._names:
            return getattr(self._env, name)
        raise AttributeError(name)


REQUIRED = ("state_dim", "action_dim", "reset", "step", "distance")


class RecordingLearner(ilqg_rs.Learner):
    """Records, per iteration, how many noise-free costs learn() passes to evaluate() and
    whether the baseline was still unknown then."""

    def __new__(cls, *args, **kwargs):
        self = super().__new__(cls, *args, **kwargs)
        self.evaluated = []
        return self

    def evaluate(self, costs, *args, **kwargs):
        self.evaluated.append((len(costs), self.baseline_cost is None))
        return super().evaluate(costs, *args, **kwargs)


def two_point_env(x0):
    """The paper's orientation variant: two points on the tool axis (the R tool's TCP and a
    point 100 mm further out) on the targets they have at the paper's final R command."""
    offsets = np.array([[0.0, 0.0, R_TCP_OFFSET], [0.0, 0.0, R_TCP_OFFSET + 100.0]])
    probe = IiwaPositioning((0, 0, 0), tool_points=offsets, target_points=np.zeros((2, 3)))
    targets = probe.tool_points(PAPER_R_COMMAND)
    return IiwaPositioning(target=targets[0], x0=x0, tool_points=offsets, target_points=targets)


def rows_equal(a, b):
    if len(a) != len(b):
        return False
    for ra, rb in zip(a, b, strict=True):
        if ra.keys() != rb.keys():
            return False
        for key in ra:
            x, y = ra[key], rb[key]
            if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
                continue
            if key.endswith("motion_time") and x is not None and y is not None:
                if not math.isclose(x, y, rel_tol=1e-12):  # summed in another order
                    return False
                continue
            if x != y:
                return False
    return True


@pytest.fixture(scope="module")
def env_s():
    return IiwaPositioning.situation("S")


@pytest.fixture(scope="module")
def env_r():
    return IiwaPositioning.situation("R")


@pytest.fixture(scope="module")
def envs(env_s, env_r):
    return {"S": env_s, "R": env_r}


# ------------------------------------------------------------------ convergence


@pytest.mark.parametrize("situation", ["S", "R"])
@pytest.mark.parametrize("seed", [0, 1])
def test_state_model_reaches_a_tenth_of_a_millimetre(envs, situation, seed):
    env = envs[situation]
    learner = ilqg_rs.Learner(env.x0, seed=seed)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged, history
    assert history.iterations <= 16
    assert history.final_distance < 0.1
    # the reported distance is the final controller's, measured independently
    check = noise_free_distance(env, learner.controller)
    assert check < 0.1
    assert history.final_distance == pytest.approx(check, abs=1e-9)
    assert history.initial_distance == pytest.approx(env.distance(env.x0), abs=1e-12)
    assert history.initial_distance > 900.0


@pytest.mark.parametrize("situation", ["S", "R"])
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("tolerance", [0.1, 0.01])
def test_task_model_reaches_the_tolerance(envs, situation, seed, tolerance):
    env = envs[situation]
    learner = task_learner(env, seed)
    history = ilqg_rs.learn(env, learner, tolerance=tolerance, progress=False)
    assert history.converged, history
    assert history.iterations <= 16
    check = noise_free_distance(env, learner.controller)
    assert check < tolerance
    assert history.final_distance == pytest.approx(check, abs=1e-9)
    # the task model is far cheaper than the scalar-cost fit (measured: 41-74 rollouts)
    assert history.rollouts < 150


@pytest.mark.parametrize("x0", [np.array([140.0, 0, 0, 0, 0, 0, 0]), np.zeros(7)], ids=["R-start", "S-start"])
@pytest.mark.parametrize("seed", [0, 1])
def test_task_model_with_two_tool_points(x0, seed):
    env = two_point_env(x0)
    assert env.target_points.shape == (2, 3)
    assert env.distance(PAPER_R_COMMAND) == pytest.approx(0.0, abs=1e-9)
    learner = task_learner(env, seed)
    assert learner.targets.shape == (2, 3)
    history = ilqg_rs.learn(env, learner, progress=False)
    assert history.converged, history
    check = noise_free_distance(env, learner.controller)
    assert check < 0.1
    assert history.final_distance == pytest.approx(check, abs=1e-9)
    # both points are on their targets, so the orientation of the tool axis is matched too
    points = env.tool_points(noise_free_final_state(env, learner.controller))
    assert np.all(np.linalg.norm(points - env.target_points, axis=1) < 0.2)


def test_physics_mode_task_model_situation_r():
    with IiwaPositioning.situation("R", mode="physics") as env:
        learner = task_learner(env, 0)
        history = ilqg_rs.learn(env, learner, progress=False)
        assert history.converged, history
        assert history.final_distance < 0.1
        check = noise_free_distance(env, learner.controller)  # physics-mode reset/step
        assert check < 0.1
        # the servos settle to ~1e-9 degrees: batched and single moves agree closely
        assert history.final_distance == pytest.approx(check, abs=1e-6)


# ------------------------------------------------------------------ History contents


@pytest.fixture(scope="module")
def counted_run(env_r):
    env = CountingEnv(env_r)
    learner = RecordingLearner(env_r.x0, seed=0)
    marks = []
    checks = []

    def callback(row):
        marks.append(len(env.calls))
        # independent noise-free rollout of the controller the learner kept this iteration
        checks.append(noise_free_distance(env_r, learner.controller))

    history = ilqg_rs.learn(env, learner, progress=False, callback=callback)
    history.checks = checks
    return env, learner, history, marks


def test_every_row_reports_the_distance_of_the_controller_kept(counted_run):
    _, _, history, _ = counted_run
    np.testing.assert_allclose([row["distance"] for row in history.rows], history.checks, rtol=0, atol=1e-9)


def test_the_line_search_stops_at_the_first_candidate_within_tolerance(counted_run):
    env, _, history, marks = counted_run
    assert history.converged
    begin = marks[-2] if len(marks) > 1 else 0
    last = [d[0] for (n, free, _), d in zip(env.calls[begin:], env.final_distances[begin:], strict=True) if free]
    assert last, "the last iteration evaluated no candidate"
    assert last[-1] < history.tolerance
    assert all(d >= history.tolerance for d in last[:-1])
    assert history.final_distance == last[-1]


def test_rows_have_the_documented_keys(counted_run):
    _, _, history, _ = counted_run
    assert history.iterations == len(history.rows) >= 1
    for i, row in enumerate(history.rows, start=1):
        assert set(row) == ROW_KEYS
        assert row["iteration"] == i
        assert isinstance(row["message"], str)
        assert isinstance(row["accepted"], bool)
        assert row["distance"] >= 0 and row["batch_distance"] >= 0 and row["spread"] >= 0
    assert history.rows[-1]["distance"] == history.final_distance


def test_rollouts_are_counted(counted_run):
    env, learner, history, marks = counted_run
    n = learner.n_samples
    assert n == 40 and learner.horizon == 3  # the "state" model's recommended defaults
    # total = sum of the per-iteration rollouts = what the environment actually ran
    assert history.rollouts == sum(row["rollouts"] for row in history.rows) == env.count
    assert [row["total_rollouts"] for row in history.rows] == list(np.cumsum([row["rollouts"] for row in history.rows]))
    batches = [c for c in env.calls if not c[1]]
    noise_free = [c for c in env.calls if c[1]]
    assert all(c[0] == n for c in batches)
    assert all(c[0] == 1 for c in noise_free)
    assert len(batches) == history.iterations
    assert history.rollouts == n * history.iterations + len(noise_free)
    # per iteration: one batch of N plus that iteration's noise-free evaluations
    begin = 0
    for row, end in zip(history.rows, marks, strict=True):
        calls = env.calls[begin:end]
        assert calls[0][:2] == (n, False)  # the batch comes first
        assert row["rollouts"] == sum(c[0] for c in calls) == n + len(calls) - 1
        begin = end
    # every line search iteration evaluates at least one candidate and at most the search's
    assert len(learner.evaluated) == history.iterations
    for count, _ in learner.evaluated:
        assert 1 <= count <= len(learner.line_search_factors) + 2


def test_iteration_one_does_not_pay_for_the_start_baseline(counted_run):
    env, learner, history, marks = counted_run
    first = env.calls[: marks[0]]
    # the stay-at-start controller was never rolled out noise-free ...
    assert not any(free and still for _, free, still in env.calls)
    # ... though its cost was handed to evaluate() as the first row of iteration 1
    count, baseline_unknown = learner.evaluated[0]
    assert baseline_unknown
    assert history.rows[0]["rollouts"] == learner.n_samples + count - 1
    assert len(first) - 1 == count - 1
    # later iterations pay for every evaluated candidate
    for (count, baseline_unknown), row in zip(learner.evaluated[1:], history.rows[1:], strict=True):
        assert not baseline_unknown
        assert row["rollouts"] == learner.n_samples + count


def test_to_frame_distances_and_plot(counted_run):
    env, _, history, _ = counted_run
    frame = history.to_frame()
    assert isinstance(frame, pd.DataFrame)
    assert frame.index.name == "iteration"
    assert list(frame.index) == list(range(1, history.iterations + 1))
    assert set(frame.columns) == ROW_KEYS - {"iteration"}
    np.testing.assert_array_equal(frame["distance"].to_numpy(), [r["distance"] for r in history.rows])

    distances = history.distances
    assert distances.shape == (history.iterations + 1,)
    assert distances[0] == history.initial_distance == pytest.approx(env.distance(env.x0), abs=1e-12)
    np.testing.assert_array_equal(distances[1:], [r["distance"] for r in history.rows])
    assert history.best_distance == distances.min()

    ax = history.plot(label="R")
    try:
        assert isinstance(ax, matplotlib.axes.Axes)
        assert ax.get_yscale() == "log"
        line = ax.get_lines()[0]
        np.testing.assert_array_equal(line.get_ydata(), distances)
        np.testing.assert_array_equal(line.get_xdata(), np.arange(len(distances)))
    finally:
        plt.close(ax.figure)

    fig, given = plt.subplots()
    try:
        assert history.plot(ax=given) is given
        assert given.get_yscale() == "log"
    finally:
        plt.close(fig)


def test_save_and_load_json(counted_run, tmp_path):
    _, _, history, _ = counted_run
    path = tmp_path / "history.json"
    history.save(path)
    json.loads(path.read_text())  # a valid JSON document
    loaded = ilqg_rs.History.load(path)
    assert rows_equal(loaded.rows, history.rows)
    assert loaded.converged == history.converged
    assert loaded.tolerance == history.tolerance
    assert loaded.initial_distance == history.initial_distance
    assert loaded.settings == history.settings
    assert loaded.rollouts == history.rollouts
    assert loaded.iterations == history.iterations
    np.testing.assert_array_equal(loaded.distances, history.distances)
    assert loaded.summary() == history.summary()


def test_save_csv(counted_run, tmp_path):
    _, _, history, _ = counted_run
    path = tmp_path / "history.csv"
    history.save(path)
    assert path.read_text().splitlines()[0].startswith("iteration,")
    frame = pd.read_csv(path, index_col="iteration")
    assert list(frame.index) == list(range(1, history.iterations + 1))
    np.testing.assert_allclose(frame["distance"].to_numpy(), history.to_frame()["distance"].to_numpy(), rtol=1e-12)
    np.testing.assert_array_equal(frame["total_rollouts"].to_numpy(), [r["total_rollouts"] for r in history.rows])


def test_settings_record_the_run(counted_run):
    _, learner, history, _ = counted_run
    s = history.settings
    assert s["horizon"] == learner.horizon and s["n_samples"] == learner.n_samples
    assert s["seed"] == 0 and s["cost_model"] == "state" and s["step_rule"] == "line_search"
    assert (s["v"], s["alpha"]) == (0.1, 1e-7)


def test_callback_gets_every_row(env_s):
    seen = []
    history = ilqg_rs.learn(env_s, ilqg_rs.Learner(env_s.x0, seed=0), progress=False, callback=seen.append)
    assert seen == history.rows


def test_max_iterations_stops_the_run(env_s):
    history = ilqg_rs.learn(env_s, ilqg_rs.Learner(env_s.x0, seed=0), max_iterations=1, progress=False)
    assert history.iterations == 1 and not history.converged
    history = ilqg_rs.learn(env_s, ilqg_rs.Learner(env_s.x0, seed=0), max_iterations=0, progress=False)
    assert history.iterations == 0 and history.rollouts == 0
    assert history.final_distance == history.initial_distance


# ------------------------------------------------------------------ generic path, determinism


@pytest.mark.parametrize("situation", ["S", "R"])
@pytest.mark.parametrize("cost_model", ["state", "task"])
def test_generic_path_matches_the_batched_path(envs, situation, cost_model):
    env = envs[situation]

    def make():
        learner = task_learner(env, 3) if cost_model == "task" else ilqg_rs.Learner(env.x0, seed=3)
        if hasattr(learner, "bounds"):
            # learn() hands env.joint_limits to a learner without bounds; ThinEnv hides them,
            # so give both runs the same bounds explicitly
            learner.bounds = env.joint_limits
        return learner

    batched = ilqg_rs.learn(env, make(), progress=False)
    thin = ThinEnv(env)
    assert not hasattr(thin, "rollouts")
    generic = ilqg_rs.learn(thin, make(), progress=False)
    assert generic.iterations == batched.iterations
    np.testing.assert_array_equal(generic.distances, batched.distances)
    assert [r["rollouts"] for r in generic.rows] == [r["rollouts"] for r in batched.rows]
    assert rows_equal(generic.rows, batched.rows)
    # every counted rollout is T steps of the thin environment
    horizon = batched.settings["horizon"]
    assert thin.steps == generic.rollouts * horizon


@pytest.mark.parametrize("cost_model", ["state", "task"])
def test_same_seed_same_history_different_seed_different_history(env_r, cost_model):
    def run(seed):
        learner = task_learner(env_r, seed) if cost_model == "task" else ilqg_rs.Learner(env_r.x0, seed=seed)
        return ilqg_rs.learn(env_r, learner, progress=False)

    a, b, c = run(5), run(5), run(6)
    assert rows_equal(a.rows, b.rows)
    np.testing.assert_array_equal(a.distances, b.distances)
    assert not rows_equal(a.rows, c.rows)
    assert a.rows[0]["mean_cost"] != c.rows[0]["mean_cost"]


# ------------------------------------------------------------------ bad input


def test_learner_start_differs_from_the_environment(env_r):
    env = CountingEnv(env_r)
    with pytest.raises(ValueError, match="x0"):
        ilqg_rs.learn(env, ilqg_rs.Learner(np.zeros(7), seed=0), progress=False)
    with pytest.raises(ValueError, match=r"start_tolerance = 0\.0001"):
        ilqg_rs.learn(env, ilqg_rs.Learner(env_r.x0 + 1e-3, seed=0), progress=False, start_tolerance=1e-4)
    assert env.count == 0


@pytest.mark.parametrize("tolerance", [0.0, -0.1, float("nan"), float("inf")])
def test_tolerance_must_be_positive(env_s, tolerance):
    env = CountingEnv(env_s)
    with pytest.raises(ValueError, match="tolerance"):
        ilqg_rs.learn(env, ilqg_rs.Learner(env_s.x0, seed=0), tolerance=tolerance, progress=False)
    assert env.count == 0


def test_negative_max_iterations(env_s):
    with pytest.raises(ValueError, match="max_iterations"):
        ilqg_rs.learn(env_s, ilqg_rs.Learner(env_s.x0, seed=0), max_iterations=-1, progress=False)


@pytest.mark.parametrize(
    "make",
    [
        lambda env: ilqg_rs.Learner(np.zeros(6), seed=0),  # state dimension 6
        lambda env: ilqg_rs.Learner(env.x0, u0=np.zeros(3), seed=0),  # action dimension 3
    ],
    ids=["state_dim", "action_dim"],
)
def test_mismatched_dimensions(env_s, make):
    env = CountingEnv(env_s)
    with pytest.raises(ValueError, match="dim"):
        ilqg_rs.learn(env, make(env_s), progress=False)
    assert env.count == 0


def test_v_or_alpha_disagreeing_with_the_task_model(env_r):
    env = CountingEnv(env_r)
    learner = task_learner(env_r, 0)
    assert learner.v == 0.1 and learner.alpha == 1e-7
    with pytest.raises(ValueError, match="v"):
        ilqg_rs.learn(env, learner, v=1.0, progress=False)
    with pytest.raises(ValueError, match="alpha"):
        ilqg_rs.learn(env, learner, alpha=1e-3, progress=False)
    assert env.count == 0
    # agreeing values are fine, and the task model's own v is what the run uses
    learner = task_learner(env_r, 0, v=1.0)
    history = ilqg_rs.learn(env_r, learner, v=1.0, max_iterations=1, progress=False)
    assert history.settings["v"] == 1.0
    history = ilqg_rs.learn(env_r, task_learner(env_r, 0, v=1.0), max_iterations=1, progress=False)
    assert history.settings["v"] == 1.0


def test_the_environments_satisfy_the_protocols(env_s):
    assert isinstance(env_s, ilqg_rs.Environment)
    for optional in (ilqg_rs.ReportsToolPoints, ilqg_rs.HasJointLimits, ilqg_rs.BatchedRollouts):
        assert isinstance(env_s, optional)
    thin = ThinEnv(env_s)
    assert isinstance(thin, ilqg_rs.Environment) and isinstance(thin, ilqg_rs.ReportsToolPoints)
    assert not isinstance(thin, ilqg_rs.BatchedRollouts) and not isinstance(thin, ilqg_rs.HasJointLimits)


def test_an_object_that_is_not_an_environment_is_a_type_error(env_s):
    no_distance = Exposing(env_s, *REQUIRED[:-1])
    with pytest.raises(TypeError, match="has no distance"):
        ilqg_rs.learn(no_distance, ilqg_rs.Learner(env_s.x0, seed=0), progress=False)


def test_task_model_on_an_environment_with_batched_rollouts_only(env_r):
    # the tool points come with the batched rollouts only: the start pose's noise-free rollout
    # is then run as the first line search's baseline, not known without moving
    env = Exposing(env_r, *REQUIRED, "joint_limits", "rollouts", "exact_measurements")
    full = ilqg_rs.learn(env_r, task_learner(env_r, 0), progress=False)
    batched_only = ilqg_rs.learn(env, task_learner(env_r, 0), progress=False)
    assert batched_only.converged and batched_only.final_distance < 0.1
    # unknown before the first batch, it spares that batch no sample (the next ones, one)
    assert full.rows[0]["batch_size"] == 7 and batched_only.rows[0]["batch_size"] == 8
    assert all(r["batch_size"] == 7 for r in batched_only.rows[1:])


def test_task_model_needs_tool_points(env_r):
    with pytest.raises(ValueError, match="tool_points"):
        ilqg_rs.learn(Exposing(env_r, *REQUIRED), task_learner(env_r, 0), progress=False)


# ------------------------------------------------------------------ other step rules


@pytest.mark.parametrize("rule", ["paper", "gps"])
@pytest.mark.parametrize("seed", [0, 1])
def test_paper_and_gps_step_rules_through_learn(env_r, rule, seed):
    """Measured on situation R from 927 mm, at most 16 iterations (N = 40, T = 3, the learner
    bounded by the env's joint limits): paper 0.074 mm (seed 0, converged in 10) and 0.069 mm
    (seed 1, 9); gps 0.27 mm (seed 0, not converged in 16) and 0.049 mm (seed 1, 9).
    Before the joint-limit bounds: paper 0.047 (7) / 0.084 (11), gps 0.42 (-) / 0.013 (15)."""
    env = CountingEnv(env_r)
    learner = ilqg_rs.Learner(env_r.x0, step_rule=rule, seed=seed)
    history = ilqg_rs.learn(env, learner, progress=False)
    n = learner.n_samples
    # one batch and one noise-free evaluation of the new controller per iteration
    assert all(row["rollouts"] == n + 1 for row in history.rows)
    assert history.rollouts == (n + 1) * history.iterations == env.count
    assert sorted({c[:2] for c in env.calls}) == [(1, True), (n, False)]
    assert history.iterations <= 16
    # more than 900x closer (927 mm -> < 1 mm), and the reported distance is the final controller's
    assert history.initial_distance / history.final_distance > 900
    assert history.final_distance < 1.0
    check = noise_free_distance(env_r, learner.controller)
    assert history.final_distance == pytest.approx(check, abs=1e-9)
    assert history.converged == (history.final_distance < 0.1)


@pytest.mark.parametrize("rule", ["paper", "gps"])
def test_paper_and_gps_reach_the_tolerance_on_some_seed(env_r, rule):
    reached = [
        ilqg_rs.learn(env_r, ilqg_rs.Learner(env_r.x0, step_rule=rule, seed=s), progress=False).converged
        for s in (0, 1)
    ]
    assert any(reached)
