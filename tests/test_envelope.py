"""ilqg_rs.SafetyEnvelope and the controllers that carry it.

Notation: command ``u`` (the next joint target, m), current joints ``x`` (m), degrees for the
iiwa. The allowed box of joint i is ``[low, high] ∩ [x - max_step, x + max_step] ∩
[center - max_distance, center + max_distance]``.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ilqg_rs
from ilqg_rs import EnvelopeViolation, LinearGaussian, SafetyEnvelope
from ilqg_rs.envs import IiwaPositioning

TOL = 1e-12


def envelope(mode="clip"):
    """Two joints; at x = (6, -9) the boxes are [4, 6] and [-10, -7]."""
    return SafetyEnvelope([-10, -10], [10, 10], max_step=2.0, center=[1, -6], max_distance=5.0, mode=mode)


def inside(env: SafetyEnvelope, u, x) -> np.ndarray:
    """Each constraint checked on its own, with TOL: a bool per command."""
    u, x = np.atleast_2d(u), np.atleast_2d(x)
    ok = (u >= env.low - TOL) & (u <= env.high + TOL)
    if env.max_step is not None:
        ok &= np.abs(u - x) <= env.max_step + TOL
    if env.max_distance is not None:
        ok &= np.abs(u - env.center) <= env.max_distance + TOL
    return ok.all(axis=1)


def box_is_empty(env: SafetyEnvelope, x) -> bool:
    lo, hi = env.low.copy(), env.high.copy()
    if env.max_step is not None:
        lo, hi = np.maximum(lo, x - env.max_step), np.minimum(hi, x + env.max_step)
    if env.max_distance is not None:
        lo, hi = np.maximum(lo, env.center - env.max_distance), np.minimum(hi, env.center + env.max_distance)
    return bool(np.any(lo > hi))


# ------------------------------------------------------------------ semantics by hand


def test_each_constraint_alone():
    limits = SafetyEnvelope([0.0, -1.0], [1.0, 1.0])
    np.testing.assert_array_equal(limits.apply([3.0, -5.0], [100.0, 100.0]), [1.0, -1.0])
    step = SafetyEnvelope([-1e3, -1e3], [1e3, 1e3], max_step=[0.5, 2.0])
    np.testing.assert_array_equal(step.apply([3.0, 3.0], [2.0, 2.0]), [2.5, 3.0])
    np.testing.assert_array_equal(step.apply([0.0, -3.0], [2.0, 2.0]), [1.5, 0.0])
    distance = SafetyEnvelope([-1e3, -1e3], [1e3, 1e3], center=[1.0, 0.0], max_distance=0.25)
    np.testing.assert_array_equal(distance.apply([0.0, 0.1], [50.0, 50.0]), [0.75, 0.1])


def test_constraints_together_clip_to_the_intersection():
    e = envelope()
    np.testing.assert_array_equal(e.apply([9.0, -20.0], [6.0, -9.0]), [6.0, -10.0])
    np.testing.assert_array_equal(e.apply([0.0, 0.0], [6.0, -9.0]), [4.0, -7.0])
    assert e.contains([5.0, -8.0], [6.0, -9.0]) is True
    assert e.contains([6.5, -8.0], [6.0, -9.0]) is False
    inside_u = np.array([5.0, -8.0])
    out = e.apply(inside_u, [6.0, -9.0])
    np.testing.assert_array_equal(out, inside_u)
    assert out is not inside_u and out.dtype == np.float64


def test_refuse_raises_and_names_the_joint():
    e = envelope("refuse")
    np.testing.assert_array_equal(e.apply([5.0, -8.0], [6.0, -9.0]), [5.0, -8.0])
    with pytest.raises(EnvelopeViolation, match="joint 1") as info:
        e.apply([5.0, -20.0], [6.0, -9.0])
    assert (info.value.joint, info.value.value, info.value.allowed) == (1, -20.0, (-10.0, -7.0))
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("mode", ["clip", "refuse"])
def test_an_empty_box_is_always_an_error(mode):
    e = envelope(mode)
    # x far above the limits: [.., 10] ∩ [48, 52] is empty for joint 0
    with pytest.raises(EnvelopeViolation, match="joint 0: no command is allowed") as info:
        e.apply([0.0, 0.0], [50.0, 0.0])
    lo, hi = info.value.allowed
    assert lo > hi
    assert e.contains([0.0, -2.0], [50.0, -2.0]) is False


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_is_an_error(bad):
    e = envelope()
    with pytest.raises(ValueError, match="u: contains NaN or Inf"):
        e.apply([bad, 0.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="x: contains NaN or Inf"):
        e.apply([0.0, 0.0], [0.0, bad])
    with pytest.raises(ValueError):
        e.contains([bad, 0.0], [0.0, 0.0])


def test_scalars_broadcast_and_attributes():
    e = SafetyEnvelope([-1.0, -2.0, -3.0], 5.0, max_step=60.0, center=0.0, max_distance=[1, 2, 3], mode="refuse")
    np.testing.assert_array_equal(e.high, [5.0] * 3)
    np.testing.assert_array_equal(e.max_step, [60.0] * 3)
    np.testing.assert_array_equal(e.center, [0.0] * 3)
    np.testing.assert_array_equal(e.max_distance, [1.0, 2.0, 3.0])
    assert (e.mode, e.dim) == ("refuse", 3)
    plain = SafetyEnvelope([0.0], [1.0])
    assert plain.max_step is None and plain.center is None and plain.max_distance is None
    assert plain.mode == "clip"
    assert (
        repr(plain)
        == "SafetyEnvelope(low=[0.0], high=[1.0], max_step=None, center=None, max_distance=None, mode='clip')"
    )
    assert "max_step=[60.0, 60.0, 60.0]" in repr(e)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"low": 0.0, "high": 1.0}, "at least one"),
        ({"low": [0.0, 0.0], "high": [1.0, 1.0, 1.0]}, "high: expected a number or \\(m,\\) = \\(2,\\)"),
        ({"low": [1.0, 0.0], "high": [1.0, 1.0]}, "low < high"),
        ({"low": [0.0], "high": [np.nan]}, "NaN"),
        ({"low": [0.0], "high": [1.0], "max_step": -1.0}, "max_step"),
        ({"low": [0.0], "high": [1.0], "max_distance": 1.0}, "center and max_distance"),
        ({"low": [0.0], "high": [1.0], "center": 0.5}, "center and max_distance"),
        ({"low": [0.0], "high": [1.0], "center": 0.5, "max_distance": -1.0}, "max_distance"),
        ({"low": [0.0], "high": [1.0], "mode": "warn"}, "mode"),
        ({"low": [[0.0]], "high": [1.0]}, "low: expected a number or \\(m,\\)"),
    ],
)
def test_bad_envelopes_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SafetyEnvelope(**kwargs)


def test_batches():
    e = envelope()
    u = np.array([[9.0, -20.0], [5.0, -8.0], [0.0, 0.0]])
    x = np.tile([6.0, -9.0], (3, 1))
    out = e.apply(u, x)
    assert out.shape == (3, 2)
    np.testing.assert_array_equal(out, [[6.0, -10.0], [5.0, -8.0], [4.0, -7.0]])
    contained = e.contains(u, x)
    assert contained.dtype == np.bool_ and contained.tolist() == [False, True, False]
    assert e.apply(np.zeros((0, 2)), np.zeros((0, 2))).shape == (0, 2)
    with pytest.raises(ValueError, match="x: expected \\(B, m\\) = \\(3, 2\\)"):
        e.apply(u, x[:2])
    with pytest.raises(ValueError, match="x: expected \\(m\\) = \\(2\\)"):
        e.apply(u[0], x)
    with pytest.raises(ValueError, match="u: expected"):
        e.apply(np.zeros(3), np.zeros(3))
    with pytest.raises(EnvelopeViolation):
        envelope("refuse").apply(u, x)


def test_pickle_copy_and_equality():
    for e in (envelope(), envelope("refuse"), SafetyEnvelope([0.0], [1.0])):
        assert pickle.loads(pickle.dumps(e)) == e
        assert copy.deepcopy(e) == e
    assert envelope() != envelope("refuse")
    assert envelope() != SafetyEnvelope([-10, -10], [10, 10], max_step=2.0)
    with pytest.raises(TypeError):
        hash(envelope())


# ------------------------------------------------------------------ controllers


def constant_controller(value, n=2, horizon=1):
    return LinearGaussian(np.zeros((horizon, n, n)), np.full((horizon, n), value), np.tile(np.eye(n), (horizon, 1, 1)))


def test_controllers_carry_an_envelope():
    plain = constant_controller(30.0)
    assert plain.envelope is None
    np.testing.assert_array_equal(plain.act(0, [6.0, -9.0]), [30.0, 30.0])
    e = envelope()
    enveloped = plain.with_envelope(e)
    assert enveloped.envelope == e and plain.envelope is None
    assert enveloped != plain and "with envelope" in repr(enveloped)
    np.testing.assert_array_equal(enveloped.act(0, [6.0, -9.0]), [6.0, -7.0])
    np.testing.assert_array_equal(enveloped.act(0, np.tile([6.0, -9.0], (2, 1)), np.ones((2, 2))), [[6.0, -7.0]] * 2)
    assert pickle.loads(pickle.dumps(enveloped)) == enveloped
    assert enveloped.with_envelope(None) == plain
    with pytest.raises(EnvelopeViolation):
        plain.with_envelope(envelope("refuse")).act(0, [6.0, -9.0])
    with pytest.raises(ValueError, match="envelope"):
        constant_controller(0.0, n=3).with_envelope(e)
    wide = LinearGaussian(np.zeros((1, 2, 3)), np.zeros((1, 2)), np.tile(np.eye(2), (1, 1, 1)))
    with pytest.raises(ValueError, match="envelope"):
        wide.with_envelope(e)


@st.composite
def enveloped_cases(draw):
    m = draw(st.integers(1, 4))
    horizon = draw(st.integers(1, 3))
    vec = st.lists(st.floats(-200, 200), min_size=m, max_size=m).map(np.array)
    positive = st.lists(st.floats(0.0, 100.0), min_size=m, max_size=m).map(np.array)
    low = draw(vec)
    high = low + draw(st.lists(st.floats(1e-3, 300.0), min_size=m, max_size=m).map(np.array))
    max_step = draw(st.none() | positive)
    max_distance = draw(st.none() | positive)
    center = None if max_distance is None else draw(vec)
    mode = draw(st.sampled_from(["clip", "refuse"]))
    env = SafetyEnvelope(low, high, max_step=max_step, center=center, max_distance=max_distance, mode=mode)
    gains = np.array(draw(st.lists(st.floats(-2, 2), min_size=horizon * m * m, max_size=horizon * m * m))).reshape(
        horizon, m, m
    )
    offsets = np.array(draw(st.lists(st.floats(-300, 300), min_size=horizon * m, max_size=horizon * m))).reshape(
        horizon, m
    )
    roots = np.array(draw(st.lists(st.floats(-10, 10), min_size=horizon * m * m, max_size=horizon * m * m))).reshape(
        horizon, m, m
    )
    cov = roots @ roots.transpose(0, 2, 1) + 1e-2 * np.eye(m)
    batch = draw(st.integers(1, 5))
    x = np.array(draw(st.lists(st.floats(-300, 300), min_size=batch * m, max_size=batch * m))).reshape(batch, m)
    noise = np.array(draw(st.lists(st.floats(-5, 5), min_size=batch * m, max_size=batch * m))).reshape(batch, m)
    t = draw(st.integers(0, horizon - 1))
    return env, LinearGaussian(gains, offsets, cov), t, x, noise


@settings(max_examples=300, deadline=None)
@given(enveloped_cases())
def test_no_action_of_an_enveloped_controller_leaves_the_envelope(case):
    env, plain, t, x, noise = case
    controller = plain.with_envelope(env)
    raw = plain.act(t, x, noise)
    for b in range(len(x)):
        for eps in (noise[b], None):
            free = plain.act(t, x[b], eps)
            try:
                u = controller.act(t, x[b], eps)
            except EnvelopeViolation:
                # only an empty box, or a refused command outside, may stop an action
                assert box_is_empty(env, x[b]) or (env.mode == "refuse" and not env.contains(free, x[b]))
                continue
            assert inside(env, u, x[b]).all(), (u, x[b], env)
            if env.mode == "refuse":
                np.testing.assert_array_equal(u, free)
            else:
                np.testing.assert_array_equal(u, env.apply(free, x[b]))
    # the batched call agrees, or stops for the same reason
    try:
        batch = controller.act(t, x, noise)
    except EnvelopeViolation:
        assert any(box_is_empty(env, xb) for xb in x) or env.mode == "refuse"
    else:
        assert inside(env, batch, x).all()
        assert np.all(env.contains(raw, x) | (env.mode == "clip"))


# ------------------------------------------------------------------ the learner


def toy_learner(**options):
    e = SafetyEnvelope([-1.0, -1.0, -1.0], [4.0, 4.0, 4.0], max_step=1.5, center=0.0, max_distance=3.0)
    return ilqg_rs.Learner(np.zeros(3), horizon=2, n_samples=40, seed=3, envelope=e, **options), e


def toy_batch(learner):
    """Kinematic x_{t+1} = u_t toward (3, -2, 0.5), with the executed actions."""
    noise = learner.sample_noise()
    states = np.zeros((len(noise), 3, 3))
    actions = np.zeros((len(noise), 2, 3))
    for t in range(2):
        actions[:, t] = learner.controller.act(t, states[:, t], noise[:, t])
        states[:, t + 1] = actions[:, t]
    costs = np.sum((states - [3.0, -2.0, 0.5]) ** 2, axis=2)
    return states, actions, costs


def test_learner_controllers_carry_the_envelope():
    learner, e = toy_learner()
    assert learner.envelope == e
    assert learner.controller.envelope == e
    # the envelope's limits are the learner's bounds when none are given
    np.testing.assert_array_equal(learner.bounds, np.column_stack([e.low, e.high]))
    states, actions, costs = toy_batch(learner)
    assert inside(e, actions.reshape(-1, 3), states[:, :-1].reshape(-1, 3)).all()
    learner.tell(states, actions, costs)
    assert learner.candidates and all(c.envelope == e for c in learner.candidates)
    explicit = ilqg_rs.Learner(np.zeros(3), envelope=e, bounds=[[-5.0, 5.0]] * 3)
    np.testing.assert_array_equal(explicit.bounds, [[-5.0, 5.0]] * 3)
    assert ilqg_rs.Learner(np.zeros(3)).envelope is None
    assert ilqg_rs.Learner(np.zeros(3)).controller.envelope is None
    with pytest.raises(ValueError, match="envelope"):
        ilqg_rs.Learner(np.zeros(2), envelope=e)
    # A box bounds actions that are not the joints too (torques); a max_step needs the joints.
    torques = SafetyEnvelope([-5.0, -5.0], [5.0, 5.0])
    boxed = ilqg_rs.Learner(np.zeros(3), u0=np.zeros(2), envelope=torques)
    np.testing.assert_array_equal(boxed.controller.act(0, np.full(3, 9.0), np.full(2, 50.0)), [5.0, 5.0])
    with pytest.raises(ValueError, match=r"envelope.*max_step"):
        ilqg_rs.Learner(np.zeros(3), u0=np.zeros(2), envelope=SafetyEnvelope([-5.0, -5.0], [5.0, 5.0], max_step=0.5))
    np.testing.assert_array_equal(torques.apply([7.0, -1.0], np.zeros(14)), [5.0, -1.0])
    assert torques.contains(np.array([[0.5, 0.5]] * 2), np.zeros((2, 5))).all()
    with pytest.raises(ValueError, match="x"):
        SafetyEnvelope([0.0, 0.0], [1.0, 1.0], max_step=0.5).apply([0.5, 0.5], np.zeros(3))


def test_learner_state_round_trips_with_the_envelope(tmp_path):
    learner, e = toy_learner()
    learner.tell(*toy_batch(learner))  # candidates pending
    state = learner.__getstate__()
    assert state["version"] == 2
    assert pickle.loads(pickle.dumps(learner)) == learner
    assert copy.deepcopy(learner) == learner
    learner.save(tmp_path / "learner.json")
    loaded = ilqg_rs.Learner.load(tmp_path / "learner.json")
    assert loaded == learner and loaded.envelope == e
    assert all(c.envelope == e for c in loaded.candidates)


def test_version_1_states_are_read_without_an_envelope():
    learner = ilqg_rs.Learner(np.zeros(3), horizon=2, n_samples=40, seed=3)
    learner.tell(*toy_batch(learner))
    state = learner.__getstate__()
    assert state["config"]["envelope"] is None
    del state["config"]["envelope"]
    state["version"] = 1
    restored = ilqg_rs.Learner.__new__(ilqg_rs.Learner, state["config"]["x0"])
    restored.__setstate__(state)
    assert restored == learner and restored.envelope is None
    state["version"] = 3
    with pytest.raises(ValueError, match="version 3"):
        restored.__setstate__(state)


# ------------------------------------------------------------------ learning on the iiwa


class RecordingEnv:
    """Forwards to an environment and records every command it receives, with the joints it
    was given at; ``batched=False`` hides ``rollouts`` (the generic reset/step path)."""

    def __init__(self, env, batched=True):
        self.env, self.batched = env, batched
        self.commands: list[tuple[np.ndarray, np.ndarray]] = []  # (u (B, m), x (B, m))
        self._x = None

    def __getattr__(self, name):
        if name == "rollouts" and not self.batched:
            raise AttributeError(name)
        return getattr(self.env, name)

    def rollouts(self, controller, noise):
        r = self.env.rollouts(controller, noise)
        for t in range(r.actions.shape[1]):
            self.commands.append((r.actions[:, t].copy(), r.states[:, t].copy()))
        return r

    def reset(self):
        self._x = np.asarray(self.env.reset(), dtype=np.float64)
        return self._x

    def step(self, u):
        self.commands.append((np.array(u, dtype=np.float64)[None], self._x[None]))
        self._x = np.asarray(self.env.step(u), dtype=np.float64)
        return self._x


class RecordingLearner(ilqg_rs.Learner):
    """Records the actions passed to tell."""

    told: list

    def tell(self, states, actions, costs, tool_points=None):
        self.told.append((np.array(states), np.array(actions)))
        return super().tell(states, actions, costs, tool_points=tool_points)


def iiwa_run(max_step, batched=True, seed=0):
    """Task-model learning from situation R with limits -1 degree, max_step and 120 degrees
    around x0; returns (history, envelope, env, learner)."""
    base = IiwaPositioning.situation("R")
    limits = base.joint_limits
    e = SafetyEnvelope(limits[:, 0] + 1.0, limits[:, 1] - 1.0, max_step=max_step, center=base.x0, max_distance=120.0)
    env = RecordingEnv(base, batched=batched)
    learner = RecordingLearner(base.x0, cost_model="task", targets=base.target_points, seed=seed, envelope=e)
    learner.told = []
    history = ilqg_rs.learn(env, learner, progress=False)
    return history, e, env, learner


def check_inside(e, env, learner):
    assert env.commands and learner.told
    for u, x in env.commands:
        assert inside(e, u, x).all()
    # the regressions saw the executed commands, each inside the envelope at its joints
    for states, actions in learner.told:
        u, x = actions.reshape(-1, 7), states[:, :-1].reshape(-1, 7)
        assert inside(e, u, x).all()
        np.testing.assert_array_equal(e.apply(u, x), u)


@pytest.mark.parametrize("batched", [True, False], ids=["rollouts", "reset-step"])
def test_learning_on_the_iiwa_stays_inside_and_reaches_a_tenth_of_a_millimetre(batched):
    # The one-step (T = 1) solution from R moves a joint by up to 93 degrees: 100 degrees
    # per step is the generous envelope here (see the 60-degree run below).
    history, e, env, learner = iiwa_run(100.0, batched)
    assert history.converged and history.final_distance < 0.1, history
    check_inside(e, env, learner)


def test_a_binding_max_step_keeps_every_command_inside_the_envelope():
    # 60 degrees per step binds for seed 0 (measured: the learner ends near 3 mm, the
    # solution it heads for needs more than 60 degrees in some joints): the learner holds its
    # mean commands bound_margin inside the step bound, the exploration around them is clipped.
    history, e, env, learner = iiwa_run(60.0)
    check_inside(e, env, learner)
    steps = np.concatenate([np.abs(u - x) for u, x in env.commands])
    assert steps.max() <= 60.0
    assert np.any(steps > 60.0 - learner.bound_margin - 0.05)  # the bound is active
    assert history.best_distance < history.initial_distance / 100
