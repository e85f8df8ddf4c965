"""ilqg_rs.Learner driven by hand on a toy kinematic system x_{t+1} = u_t (n = m = 3),
cost c_t = |x_t - target|^2, T = 2, N = 40. The goal is every visited state: the learners
minimise the cost summed over the horizon (``horizon_cost="sum"``).

Protocol: roll out ``learner.controller`` with ``learner.sample_noise()`` (N, T, m), call
``learner.tell(states, actions, costs)``; with the line search, run every
``learner.candidates`` noise-free and call ``learner.evaluate(costs (C, T+1))``.
"""

import copy
import json
import os
import pathlib
import pickle
import re
import tempfile

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ilqg_rs

TARGET = np.array([1.0, -2.0, 0.5])
X0 = np.zeros(3)
T, N, n, m = 2, 40, 3, 3
RULES = ["paper", "gps", "line_search"]


def rollout(ctrl, noise, count):
    """Batch rollout: noise (count, T, m) or None (mean actions)."""
    X = np.zeros((count, T + 1, n))
    U = np.zeros((count, T, m))
    X[:, 0] = X0
    for t in range(T):
        U[:, t] = ctrl.act(t, X[:, t], None if noise is None else noise[:, t])
        X[:, t + 1] = U[:, t]
    C = np.sum((X - TARGET) ** 2, axis=2)
    return X, U, C


def evaluation_costs(candidates):
    return np.stack([rollout(c, None, 1)[2][0] for c in candidates])


def distance(ctrl):
    """Largest distance to the target of the noise-free trajectory's visited states x_1..x_T."""
    X, _, _ = rollout(ctrl, None, 1)
    return np.linalg.norm(X[0, 1:] - TARGET, axis=1).max()


def make(rule="line_search", seed=3, epsilon=10.0, **kw):
    kw.setdefault("horizon_cost", "sum")
    return ilqg_rs.Learner(X0, horizon=T, n_samples=N, step_rule=rule, seed=seed, epsilon=epsilon, **kw)


def iterate(learner):
    """One full iteration; returns (tell update, evaluate update or None)."""
    noise = learner.sample_noise()
    assert noise.shape == (N, T, m)
    X, U, C = rollout(learner.controller, noise, N)
    first = learner.tell(X, U, C)
    second = None
    if learner.candidates:
        second = learner.evaluate(evaluation_costs(learner.candidates))
    return first, second


# ---------------------------------------------------------------------------------------------
# convergence
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rule", RULES)
def test_every_step_rule_converges_on_the_kinematic_toy(rule):
    learner = make(rule)
    assert distance(learner.controller) > 1.0
    iterations = 0
    while iterations < 15:
        iterate(learner)
        iterations += 1
        if distance(learner.controller) < 1e-3:
            break
    assert distance(learner.controller) < 1e-3, f"{rule}: {distance(learner.controller)} after {iterations} iterations"
    assert learner.iteration == iterations


def test_initial_controller():
    learner = make(cov_ini=2.5)
    c = learner.controller
    np.testing.assert_array_equal(c.K, np.zeros((T, m, n)))
    np.testing.assert_array_equal(c.k, np.tile(X0, (T, 1)))  # u0 defaults to x0: "no move"
    np.testing.assert_array_equal(c.cov, np.tile(2.5 * np.eye(m), (T, 1, 1)))
    u0 = np.array([0.1, 0.2, 0.3])
    np.testing.assert_array_equal(make(u0=u0).controller.k, np.tile(u0, (T, 1)))
    assert learner.iteration == 0 and learner.epsilon == 10.0 and learner.candidates == []


# ---------------------------------------------------------------------------------------------
# Update records
# ---------------------------------------------------------------------------------------------


FIELDS = [
    "iteration",
    "step_rule",
    "accepted",
    "epsilon",
    "next_epsilon",
    "eta",
    "kl",
    "batch_cost",
    "noise_free_cost",
    "rollouts",
    "candidate_epsilons",
    "candidate_costs",
    "cost_r2",
    "message",
]


def check_to_dict(update):
    d = update.to_dict()
    assert set(FIELDS) <= set(d)
    for key in FIELDS:
        assert d[key] == getattr(update, key), key


def score_of(costs, score):
    """Line search score of noise-free rollout costs (C, T+1): the final cost or the sum."""
    return costs[:, -1] if score == "final" else costs.sum(axis=1)


@pytest.mark.parametrize("score", ["final", "total"])
def test_update_fields_line_search(score):
    learner = make("line_search", score=score)
    assert learner.score == score
    noise = learner.sample_noise()
    X, U, C = rollout(learner.controller, noise, N)
    first = learner.tell(X, U, C)
    assert first.iteration == 1 and first.accepted is None and first.rollouts == N
    assert first.step_rule == "line_search"
    assert first.batch_cost == pytest.approx(C.sum(axis=1).mean(), rel=1e-12)
    assert len(first.cost_r2) == T
    check_to_dict(first)
    cands = learner.candidates
    # first iteration: the current controller (baseline) first, then the KL-bounded solutions
    assert cands[0] == learner.controller
    assert 2 <= len(cands) <= 5
    assert len(first.candidate_epsilons) == len(cands) - 1
    assert first.candidate_epsilons[0] == 10.0
    costs = evaluation_costs(cands)
    second = learner.evaluate(costs)
    assert second.iteration == 1 and learner.iteration == 1
    assert second.accepted is True
    assert second.rollouts == N + len(cands)
    totals = score_of(costs, score)
    assert second.candidate_costs == pytest.approx(list(totals[1:]), rel=1e-12)
    best = int(np.argmin(totals[1:]))
    assert second.noise_free_cost == pytest.approx(totals[1 + best], rel=1e-12)
    assert learner.controller == cands[1 + best]
    assert second.epsilon == first.candidate_epsilons[best]
    assert 0 < second.kl <= 1.1 * second.epsilon
    assert second.eta > 0 and learner.eta == second.eta
    check_to_dict(second)
    # next iteration: the baseline is known, so no baseline candidate
    f2, s2 = iterate(learner)
    assert f2.iteration == 2 and s2.iteration == 2
    assert s2.rollouts == N + len(s2.candidate_epsilons)


@pytest.mark.parametrize("rule", ["paper", "gps"])
def test_update_fields_paper_and_gps(rule):
    learner = make(rule)
    for i in range(1, 4):
        noise = learner.sample_noise()
        X, U, C = rollout(learner.controller, noise, N)
        eps_before = learner.epsilon
        up = learner.tell(X, U, C)
        assert learner.candidates == []
        assert up.iteration == i and learner.iteration == i
        assert up.step_rule == rule
        assert up.rollouts == N
        assert up.batch_cost == pytest.approx(C.sum(axis=1).mean(), rel=1e-12)
        assert up.kl <= 1.1 * up.epsilon
        assert up.eta >= ilqg_rs.ETA_MIN and learner.eta == up.eta
        assert up.next_epsilon == learner.epsilon
        if rule == "paper" and up.accepted:
            assert up.epsilon == eps_before
        check_to_dict(up)


def test_paper_rule_rejects_a_worse_batch():
    learner = make("paper")
    c0 = learner.controller
    noise = learner.sample_noise()
    X1, U1, C1 = rollout(c0, noise, N)
    up1 = learner.tell(X1, U1, C1)
    assert up1.accepted is True
    eps = learner.epsilon
    assert eps == 10.0
    # a deliberately worse batch from the new controller
    X2, U2, C2 = rollout(learner.controller, learner.sample_noise(), N)
    up2 = learner.tell(X2, U2, C2 + 1000.0)
    assert up2.accepted is False
    expected = 0.5 * min(eps, up1.kl)
    assert up2.epsilon == pytest.approx(expected, rel=1e-12)
    assert learner.epsilon == pytest.approx(expected, rel=1e-12)
    assert up2.next_epsilon == learner.epsilon
    assert up2.kl <= 1.1 * expected
    # recomputed from the last accepted batch with the controller that sampled it
    model = ilqg_rs.fit(X1, U1, C1)
    ref, _, ref_kl = ilqg_rs.solve_eta(model, c0, expected)
    np.testing.assert_allclose(learner.controller.K, ref.K, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(learner.controller.k, ref.k, rtol=1e-10, atol=1e-10)
    assert up2.kl == pytest.approx(ref_kl, rel=1e-8)
    # a second rejection halves min(epsilon, KL of the rejected step)
    X3, U3, C3 = rollout(learner.controller, learner.sample_noise(), N)
    up3 = learner.tell(X3, U3, C3 + 1000.0)
    assert up3.accepted is False
    assert up3.epsilon == pytest.approx(0.5 * min(expected, up2.kl), rel=1e-12)
    # a good batch is accepted again
    X4, U4, C4 = rollout(learner.controller, learner.sample_noise(), N)
    up4 = learner.tell(X4, U4, C4)
    assert up4.accepted is True
    assert up4.iteration == 4


# ---------------------------------------------------------------------------------------------
# line search: partial evaluation and protocol errors
# ---------------------------------------------------------------------------------------------


def pending_learner():
    learner = make("line_search")
    X, U, C = rollout(learner.controller, learner.sample_noise(), N)
    learner.tell(X, U, C)
    assert len(learner.candidates) >= 3
    return learner


def test_partial_evaluation():
    learner = pending_learner()
    cands = learner.candidates
    costs = evaluation_costs(cands[:2])  # the baseline and the first candidate only
    up = learner.evaluate(costs)
    assert up.rollouts == N + 2
    assert len(up.candidate_costs) == 1
    assert learner.candidates == []
    scores = score_of(costs, learner.score)
    if scores[1] < scores[0]:
        assert up.accepted is True and learner.controller == cands[1]
    else:
        assert up.accepted is False and learner.controller == cands[0]
    # second iteration: no baseline, a single row is enough
    X, U, C = rollout(learner.controller, learner.sample_noise(), N)
    learner.tell(X, U, C)
    up = learner.evaluate(evaluation_costs(learner.candidates[:1]))
    assert up.rollouts == N + 1


def test_evaluate_row_count_errors_leave_the_candidates_pending():
    learner = pending_learner()
    cands = learner.candidates
    full = evaluation_costs(cands)
    for bad in (np.zeros((0, T + 1)), np.vstack([full, full[:1]])):
        with pytest.raises(ValueError, match="costs"):
            learner.evaluate(bad)
        assert learner.candidates == cands
    with pytest.raises(ValueError, match="costs"):
        learner.evaluate(full[:, :T])  # wrong width
    assert learner.candidates == cands
    learner.evaluate(full)
    assert learner.candidates == []


def test_line_search_without_improvement_keeps_the_controller_and_divides_epsilon():
    learner = pending_learner()
    before = learner.controller
    costs = evaluation_costs(learner.candidates)
    costs[1:] = costs[0] + 1.0  # no candidate beats the baseline
    up = learner.evaluate(costs)
    assert up.accepted is False
    assert learner.controller == before
    assert learner.epsilon == pytest.approx(10.0 / 256, rel=1e-12)
    assert up.next_epsilon == learner.epsilon


def test_protocol_errors_are_runtime_errors():
    learner = make("line_search")
    with pytest.raises(RuntimeError):
        learner.evaluate(np.zeros((1, T + 1)))
    X, U, C = rollout(learner.controller, learner.sample_noise(), N)
    learner.tell(X, U, C)
    with pytest.raises(RuntimeError):
        learner.tell(X, U, C)
    learner.evaluate(evaluation_costs(learner.candidates))
    with pytest.raises(RuntimeError):
        learner.evaluate(np.zeros((1, T + 1)))
    paper = make("paper")
    with pytest.raises(RuntimeError):
        paper.evaluate(np.zeros((1, T + 1)))


# ---------------------------------------------------------------------------------------------
# pickling, deepcopy, save/load, determinism
# ---------------------------------------------------------------------------------------------


def phases(rule):
    """Yields (name, learner) at successive phases of its life (the same object, mutated)."""
    learner = make(rule)
    yield "fresh", learner
    learner.sample_noise()
    yield "after a draw", learner
    for it in range(2):
        X, U, C = rollout(learner.controller, learner.sample_noise(), N)
        if rule == "paper" and it == 1:
            C = C + 1000.0  # a rejection
        learner.tell(X, U, C)
        if learner.candidates:
            yield f"pending {it}", learner
            learner.evaluate(evaluation_costs(learner.candidates))
        yield f"after iteration {it}", learner


def learner_at(rule, index):
    """A fresh learner brought to phase ``index`` of ``phases(rule)``, and the phase name."""
    for i, (name, learner) in enumerate(phases(rule)):
        if i == index:
            return name, learner
    return None, None


def phase_count(rule):
    return sum(1 for _ in phases(rule))


def finish_and_continue(learner):
    """Completes a pending iteration (if any), then runs two more iterations."""
    updates = []
    if learner.candidates:
        updates.append(learner.evaluate(evaluation_costs(learner.candidates)).to_dict())
    for _ in range(2):
        a, b = iterate(learner)
        updates.append((a.to_dict(), None if b is None else b.to_dict()))
    return updates


@pytest.mark.parametrize("rule", RULES)
def test_pickle_and_deepcopy_round_trip_exactly_at_every_phase(rule):
    names = []
    for phase, learner in phases(rule):
        names.append(phase)
        for clone in (pickle.loads(pickle.dumps(learner)), copy.deepcopy(learner), copy.copy(learner)):
            assert type(clone) is ilqg_rs.Learner, phase
            assert clone == learner, phase
            assert clone.candidates == learner.candidates, phase
            assert clone.controller == learner.controller, phase
            assert clone.epsilon == learner.epsilon and clone.eta == learner.eta, phase
            assert clone.iteration == learner.iteration and clone.seed == learner.seed, phase
            assert clone.baseline_cost == learner.baseline_cost, phase
        assert learner != make(rule, seed=99)
    if rule == "line_search":
        assert "pending 0" in names and "pending 1" in names


@pytest.mark.parametrize("rule", RULES)
def test_a_pickled_learner_continues_identically(rule):
    for index in range(phase_count(rule)):
        phase, original = learner_at(rule, index)
        clone = pickle.loads(pickle.dumps(original))
        copied = copy.deepcopy(original)
        a = finish_and_continue(original)
        assert finish_and_continue(clone) == a, phase
        assert finish_and_continue(copied) == a, phase
        assert original.controller == clone.controller == copied.controller, phase
        assert original == clone == copied, phase
        assert original.iteration == clone.iteration


@pytest.mark.parametrize("rule", RULES)
def test_save_and_load(tmp_path, rule):
    for index in range(phase_count(rule)):
        phase, original = learner_at(rule, index)
        path = tmp_path / f"learner-{index}.json"
        original.save(path)
        loaded = ilqg_rs.Learner.load(str(path))  # str and PathLike both work
        assert type(loaded) is ilqg_rs.Learner
        assert loaded == original, phase
        assert loaded.candidates == original.candidates, phase
        assert finish_and_continue(original) == finish_and_continue(loaded), phase
        assert original == loaded and original.controller == loaded.controller, phase
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    with pytest.raises(ValueError):
        ilqg_rs.Learner.load(bad)


@pytest.mark.parametrize("rule", RULES)
def test_same_seed_same_run_different_seed_different_noise(rule):
    a, b, c = make(rule, seed=11), make(rule, seed=11), make(rule, seed=12)
    for _ in range(3):
        na, nb, nc = a.sample_noise(), b.sample_noise(), c.sample_noise()
        np.testing.assert_array_equal(na, nb)
        assert not np.array_equal(na, nc)
        for learner, noise in ((a, na), (b, nb)):
            X, U, C = rollout(learner.controller, noise, N)
            learner.tell(X, U, C)
            if learner.candidates:
                learner.evaluate(evaluation_costs(learner.candidates))
        assert a.controller == b.controller
        assert a == b


def test_noise_is_standard_normal_and_fresh_on_each_call():
    learner = make(seed=5)
    first = learner.sample_noise()
    second = learner.sample_noise()
    assert not np.array_equal(first, second)
    big = learner.sample_noise(20000)
    assert big.shape == (20000, T, m)
    assert abs(big.mean()) < 4 / np.sqrt(big.size)
    assert abs(big.std() - 1.0) < 4 / np.sqrt(2 * big.size)
    # independent of how many were drawn: draw i depends only on (seed, i)
    other = make(seed=5)
    other.sample_noise(7)
    np.testing.assert_array_equal(other.sample_noise(), second)


# ---------------------------------------------------------------------------------------------
# pickling with an ill-conditioned controller (a direction of u the cost ignores)
# ---------------------------------------------------------------------------------------------


def test_pickle_a_backward_controller_with_an_ill_conditioned_covariance():
    """x_1 = u, final cost 100 (x_a + x_b)^2: at eta = ETA_MIN, Q_uu = diag-ish(4e10, 1), so the
    covariance has condition number ~2e10 - the situation of joints with no first-order effect."""
    model = ilqg_rs.LocalModel(
        [[[0, 0, 1, 0], [0, 0, 0, 1]]],
        [[0, 0]],
        np.zeros((1, 2, 2)),
        np.zeros((1, 4, 4)),
        np.zeros((1, 4)),
        100.0 * np.ones((2, 2)),
        [0, 0],
        [0, 0],
        np.zeros((2, 2)),
    )
    prev = ilqg_rs.LinearGaussian(np.zeros((1, 2, 2)), np.zeros((1, 2)), [np.eye(2)])
    ctrl = ilqg_rs.backward(model, prev, ilqg_rs.ETA_MIN)
    assert np.linalg.cond(ctrl.cov[0]) > 1e9
    assert pickle.loads(pickle.dumps(ctrl)) == ctrl
    assert copy.deepcopy(ctrl) == ctrl


@pytest.mark.parametrize("rule", RULES)
def test_pickle_a_learner_whose_cost_ignores_a_direction(rule, tmp_path):
    """The cost depends on x_a + x_b only (one action direction has no effect on it)."""
    L = ilqg_rs.Learner(np.zeros(2), horizon=1, n_samples=20, step_rule=rule, seed=0, epsilon=1e4)
    noise = L.sample_noise()
    X = np.zeros((20, 2, 2))
    U = L.controller.act(0, X[:, 0], noise[:, 0])
    X[:, 1] = U
    L.tell(X, U[:, None, :], 100.0 * (X[:, :, 0] + X[:, :, 1] - 1.0) ** 2)
    if L.candidates:
        L.evaluate([[100.0, 100.0 * (c.act(0, np.zeros(2)).sum() - 1.0) ** 2] for c in L.candidates])
    assert pickle.loads(pickle.dumps(L)) == L
    assert copy.deepcopy(L) == L
    L.save(tmp_path / "l.json")
    assert ilqg_rs.Learner.load(tmp_path / "l.json") == L


def test_line_search_grows_epsilon_after_a_failed_search():
    learner = pending_learner()
    costs = evaluation_costs(learner.candidates)
    costs[1:] = costs[0] + 1.0
    learner.evaluate(costs)
    eps = learner.epsilon
    assert eps < learner.epsilon_ini
    X, U, C = rollout(learner.controller, learner.sample_noise(), N)
    up = learner.tell(X, U, C)
    assert up.candidate_epsilons[0] == pytest.approx(4 * eps, rel=1e-12)
    ratios = np.log(np.array(up.candidate_epsilons) / eps) / np.log(4.0)
    np.testing.assert_allclose(ratios, np.round(ratios), atol=1e-9)  # eps times powers of 4
    assert learner.candidates[0] != learner.controller  # baseline known: not re-evaluated


def test_gps_multiplier_is_clipped():
    learner = make("gps")
    for _ in range(4):
        before = learner.epsilon
        X, U, C = rollout(learner.controller, learner.sample_noise(), N)
        up = learner.tell(X, U, C)
        assert 0.1 * before * (1 - 1e-12) <= up.epsilon <= 10 * before * (1 + 1e-12)


def test_state_action_learner_runs_and_improves():
    learner = make("line_search", cost_model="state_action")
    start = distance(learner.controller)
    for _ in range(4):
        iterate(learner)
    assert distance(learner.controller) < 0.5 * start


def test_actions_of_another_dimension_than_the_state():
    """m = 2 actions on n = 3 states (u0 sets m); x_{t+1} = [u_t, 0]."""
    L = ilqg_rs.Learner(np.zeros(3), u0=np.zeros(2), horizon=2, n_samples=20, seed=4, epsilon=10.0)
    assert L.state_dim == 3 and L.action_dim == 2
    noise = L.sample_noise()
    assert noise.shape == (20, 2, 2)
    X = np.zeros((20, 3, 3))
    U = np.zeros((20, 2, 2))
    for t in range(2):
        U[:, t] = L.controller.act(t, X[:, t], noise[:, t])
        X[:, t + 1, :2] = U[:, t]
    C = np.sum((X[:, :, :2] - 1.0) ** 2, axis=2)
    L.tell(X, U, C)
    assert L.candidates[1].K.shape == (2, 2, 3)
    with pytest.raises(ValueError, match="actions"):
        L2 = ilqg_rs.Learner(np.zeros(3), u0=np.zeros(2), horizon=2, n_samples=20, seed=4)
        L2.tell(X, np.zeros((20, 2, 3)), C)


def test_pickle_and_save_keep_the_bounds(tmp_path):
    """The bounds set by learn() from env.joint_limits survive pickle, deepcopy and save/load."""
    limits = np.array([[-170.0, 170.0], [-120.0, 120.0], [-5.0, 5.0]])
    learner = ilqg_rs.Learner(np.zeros(3), horizon=1, n_samples=20, seed=0)
    learner.bounds = limits
    for restored in (pickle.loads(pickle.dumps(learner)), copy.deepcopy(learner)):
        assert restored == learner
        np.testing.assert_array_equal(restored.bounds, limits)
    learner.save(tmp_path / "learner.json")
    loaded = ilqg_rs.Learner.load(tmp_path / "learner.json")
    assert loaded == learner
    np.testing.assert_array_equal(loaded.bounds, limits)


# ---------------------------------------------------------------------------------------------
# loading hostile files, saving without tearing
# ---------------------------------------------------------------------------------------------


def saved_document(tmp_path) -> dict:
    learner = make("line_search")
    iterate(learner)
    X, U, C = rollout(learner.controller, learner.sample_noise(), N)
    learner.tell(X, U, C)  # candidates pending: every part of the state present
    path = tmp_path / "saved.json"
    learner.save(path)
    return json.loads(path.read_text())


def without(mapping: dict, key: str) -> dict:
    return {k: v for k, v in mapping.items() if k != key}


@pytest.mark.parametrize(
    "content, fragment",
    [
        (b"", "not JSON (Expecting value at line 1, column 1)"),
        (b"\xff\xfe{}", "not UTF-8 text (byte 0)"),
        (b"[" * 100_000, "nested too deeply"),
        (b"[1, 2]", "expected a JSON object, got list"),
        (b'"text"', "expected a JSON object, got str"),
        (b'{"format": "something else"}', "'format' is 'something else', expected 'ilqg_rs.Learner'"),
        (lambda d: without(d, "state"), "missing ['state']"),
        (lambda d: without(d, "format"), "'format' is None"),
        (lambda d: {**d, "extra": 1}, "unknown entries ['extra']"),
        (lambda d: {**d, "state": [1]}, "'state' is list, expected a JSON object"),
        (lambda d: {**d, "state": None}, "'state' is NoneType"),
        (lambda d: {**d, "state": {"__array__": [1], "shape": [2]}}, "a tagged array of shape [2] holds 1 numbers"),
        (lambda d: {**d, "state": {"__array__": ["a"], "shape": [1]}}, "a tagged array holds numbers"),
        (lambda d: {**d, "state": {"__array__": [1]}}, "a tagged array has the keys"),
        (lambda d: {**d, "state": {"__array__": [1], "shape": "1"}}, "shape is a list of sizes"),
        (
            lambda d: {**d, "state": without(d["state"], "config")},
            "holds no valid learner: state: missing field `config`",
        ),
        (lambda d: {**d, "state": {**d["state"], "epsilon": -5}}, "state: epsilon: expected a positive finite number"),
        (lambda d: {**d, "state": {**d["state"], "baseline_cost": float("nan")}}, "state: contains a non-finite"),
        (lambda d: {**d, "state": {**d["state"], "iteration": "1"}}, 'invalid type: string "1"'),
        (lambda d: {**d, "state": {**d["state"], "version": 7}}, "state: version 7 is not supported"),
        (lambda d: {**d, "state": {**d["state"], "eta": 0.0}}, "state: eta: expected a positive finite number"),
    ],
)
def test_loading_a_malformed_file_is_a_value_error_naming_it(tmp_path, content, fragment):
    path = tmp_path / "learner.json"
    if callable(content):
        path.write_text(json.dumps(content(saved_document(tmp_path))))
    else:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=f"^path: '{re.escape(str(path))}'") as info:
        ilqg_rs.Learner.load(path)
    assert fragment in str(info.value)


def test_loading_a_missing_file_is_an_os_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        ilqg_rs.Learner.load(tmp_path / "none.json")


def test_every_truncation_of_a_saved_file_is_refused(tmp_path):
    """A file cut anywhere (a copy interrupted, a full disk) is a ValueError naming it."""
    learner = make("line_search")
    iterate(learner)
    whole = tmp_path / "whole.json"
    learner.save(whole)
    data = whole.read_bytes()
    cut = tmp_path / "cut.json"
    for end in range(0, len(data) - 1, max(1, len(data) // 400)):
        cut.write_bytes(data[:end])
        with pytest.raises(ValueError, match=r"^path: .* is not a saved ilqg_rs.Learner: not JSON"):
            ilqg_rs.Learner.load(cut)
    cut.write_bytes(data[:-1])  # without the closing brace
    with pytest.raises(ValueError, match="not JSON"):
        ilqg_rs.Learner.load(cut)
    assert ilqg_rs.Learner.load(whole) == learner


@settings(max_examples=60, deadline=None, database=None)
@given(data=st.data())
def test_a_saved_file_with_bytes_changed_loads_as_a_learner_or_is_refused(data):
    """Any byte changed anywhere: a ValueError naming the file, or a learner that works."""
    with tempfile.TemporaryDirectory() as directory:
        path = pathlib.Path(directory) / "learner.json"
        make("line_search").save(path)
        raw = bytearray(path.read_bytes())
        for _ in range(data.draw(st.integers(1, 4))):
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
        path.write_bytes(raw)
        try:
            loaded = ilqg_rs.Learner.load(path)
        except ValueError as error:
            assert str(error).startswith(f"path: {str(path)!r}"), error
            return
        # Whatever it holds (a digit changed gives another learner), it is a valid one.
        assert copy.deepcopy(loaded) == loaded
        noise = loaded.sample_noise()
        assert noise.shape == (loaded.n_samples, loaded.horizon, loaded.action_dim)
        assert np.all(np.isfinite(noise)) and np.all(np.isfinite(loaded.controller.cov))


def test_an_interrupted_save_leaves_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "learner.json"
    first = make("line_search")
    first.save(path)
    second = make("line_search", seed=9)
    iterate(second)

    def fail(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(KeyboardInterrupt):
        second.save(path)
    monkeypatch.undo()
    assert ilqg_rs.Learner.load(path) == first
    assert [p.name for p in tmp_path.iterdir()] == ["learner.json"]  # no temporary left
    second.save(path)
    assert ilqg_rs.Learner.load(path) == second


@pytest.mark.parametrize(
    "name, value",
    [
        ("cov_ini", "a"),
        ("epsilon", "a"),
        ("step_rule", 1),
        ("cost_model", 2.0),
        ("ridge", [1.0]),
        ("psd", "yes"),
        ("margin", "0"),
        ("line_search_factors", "ab"),
        ("line_search_grow", "x"),
        ("score", 3),
        ("v", "a"),
        ("alpha", {}),
        ("exploration_distance", "far"),
        ("bound_margin", "a"),
        ("envelope", 3),
        ("reuse", "a"),
        ("reuse_width", "a"),
        ("noisy_measurements", 3),
        ("secant", "y"),
    ],
)
def test_a_wrong_type_in_the_constructor_names_the_argument(name, value):
    with pytest.raises(TypeError, match=rf"^{name}: "):
        ilqg_rs.Learner(np.zeros(3), **{name: value})


def test_an_empty_u0_is_blamed_on_u0_and_an_empty_x0_on_x0():
    with pytest.raises(ValueError, match=r"^u0: expected at least one action dimension"):
        ilqg_rs.Learner(np.zeros(3), u0=np.zeros(0))
    with pytest.raises(ValueError, match=r"^x0: expected at least one state dimension"):
        ilqg_rs.Learner(np.zeros(0), u0=np.zeros(2))


@pytest.mark.parametrize("name", ["states", "actions", "costs"])
def test_the_array_whose_first_axis_disagrees_with_the_others_is_named(name):
    learner = ilqg_rs.Learner(np.zeros(3), horizon=2, seed=1)
    count = learner.n_samples
    arrays = dict(states=np.zeros((count, 3, 3)), actions=np.zeros((count, 2, 3)), costs=np.zeros((count, 3)))
    arrays[name] = arrays[name][:3]
    for call in (learner.tell, learner.observe):
        with pytest.raises(ValueError, match=rf"^{name}: expected .* = \({count}, .* got \(3, "):
            call(**arrays)
