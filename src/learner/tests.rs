//! The learner's tests: its protocol, every step rule on a small problem, the state's round
//! trip, sample reuse and the task model's secant steps on a two-link arm.

use nalgebra::DVector;

use super::*;
use crate::envelope::{EnvelopeMode, SafetyEnvelope};

/// `K x + k + A eps` for every sample of a batch starting at `x`, `(N, m)`; used by tests.
fn rollout_kinematic(
    learner: &mut Learner,
    target: &DVector<f64>,
    count: usize,
    noise: bool,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (horizon, n) = (learner.config.horizon, learner.state_dim());
    let eps = if noise { learner.sample_noise(count).unwrap() } else { vec![0.0; count * horizon * n] };
    let ctrl = &learner.controller;
    let mut states = Vec::new();
    let mut actions = Vec::new();
    let mut costs = Vec::new();
    for s in 0..count {
        let mut x = learner.config.x0.clone();
        states.extend(x.iter());
        costs.push((&x - target).norm_squared());
        for t in 0..horizon {
            let mut u = vec![0.0; n];
            ctrl.act_into(t, x.as_slice(), Some(&eps[(s * horizon + t) * n..(s * horizon + t + 1) * n]), &mut u);
            actions.extend(&u);
            x = DVector::from_vec(u); // x_{t+1} = u_t
            states.extend(x.iter());
            costs.push((&x - target).norm_squared());
        }
    }
    (states, actions, costs)
}

fn config(step_rule: StepRule) -> Config {
    Config {
        x0: DVector::zeros(2),
        u0: DVector::zeros(2),
        horizon: 1,
        n_samples: 20,
        cov_ini: 1.0,
        epsilon_ini: 10.0,
        step_rule,
        cost_model: CostModel::State,
        ridge: 1e-6,
        psd: true,
        margin: 0.0,
        search_factors: SEARCH_FACTORS.to_vec(),
        search_grow: 4.0,
        score: Score::Final,
        horizon_cost: HorizonCost::Final,
        action_unit: None,
        feedback: None,
        task: None,
        bounds: None,
        bound_margin: 1.0,
        envelope: None,
        seed: 7,
        reuse: 0.0,
        reuse_width: 3.0,
        min_samples: 3,
        noisy_measurements: false,
        n_samples_recommended: false,
        secant: false,
    }
}

/// A planar two-link arm (links of 500 mm, joints in degrees): the tool point `(3,)`.
fn two_link(u: &[f64]) -> [f64; 3] {
    let (a, b) = (u[0].to_radians(), (u[0] + u[1]).to_radians());
    [500.0 * (a.cos() + b.cos()), 500.0 * (a.sin() + b.sin()), 0.0]
}

/// Runs the task model on the two-link arm from `(10, 20)` degrees to the point of
/// `(60, 70)` until 0.1 mm: (rollouts, batches, the learner), or panics after 12 batches.
/// `pause` is called with the learner whenever a secant step awaits evaluation.
fn two_link_run(secant: bool, pause: &mut dyn FnMut(&mut Learner)) -> (usize, usize, Learner) {
    let target = two_link(&[60.0, 70.0]);
    let mut cfg = Config::new(DVector::from_vec(vec![10.0, 20.0]), CostModel::Task);
    cfg.task = Some(TaskConfig::new(target.to_vec()));
    cfg.secant = secant;
    cfg.seed = 3;
    let mut learner = Learner::new(cfg).unwrap();
    let rollout = |u: &[f64]| {
        let p = two_link(u);
        let d = ((p[0] - target[0]).powi(2) + (p[1] - target[1]).powi(2)).sqrt();
        (p, d)
    };
    let cost = |d: f64| crate::distance_cost(d, crate::DEFAULT_V, crate::DEFAULT_ALPHA);
    let x0 = [10.0, 20.0];
    let (mut rollouts, mut batches) = (0, 0);
    let mut distance = f64::INFINITY;
    while distance >= 0.1 {
        assert!(batches < 12, "no convergence in 12 batches");
        let n = learner.batch_size();
        let noise = learner.sample_noise(n).unwrap();
        let controller = learner.rollout_controller();
        let (mut states, mut actions, mut costs, mut points) = (vec![], vec![], vec![], vec![]);
        for i in 0..n {
            let mut u = vec![0.0; 2];
            controller.act_into(0, &x0, Some(&noise[2 * i..2 * i + 2]), &mut u);
            let (p, d) = rollout(&u);
            states.extend(x0.iter().chain(u.iter()));
            actions.extend(&u);
            costs.extend([cost(rollout(&x0).1), cost(d)]);
            points.extend(two_link(&x0).iter().chain(p.iter()));
        }
        let batch = Batch::new(n, 1, 2, 2, &states, &actions, &costs).unwrap();
        learner.tell(&batch, Some(&points)).unwrap();
        batches += 1;
        rollouts += n;
        // The line search, then the secant steps it leads to.
        while learner.awaits_evaluation() {
            if learner.pending.as_ref().is_some_and(Pending::is_secant_step) {
                pause(&mut learner);
                if distance < 0.1 {
                    assert!(learner.end_secant_steps());
                    break;
                }
            }
            let candidates = learner.candidates();
            let (mut c_states, mut c_costs, mut c_points) = (vec![], vec![], vec![]);
            let mut distances = vec![];
            for controller in &candidates {
                let mut u = vec![0.0; 2];
                controller.act_into(0, &x0, None, &mut u);
                let (p, d) = rollout(&u);
                c_states.extend(x0.iter().chain(u.iter()));
                c_costs.extend([cost(rollout(&x0).1), cost(d)]);
                c_points.extend(two_link(&x0).iter().chain(p.iter()));
                distances.push(d);
            }
            rollouts += candidates.len();
            let update = learner.evaluate(&c_costs, candidates.len(), Some((&c_states, &c_points))).unwrap();
            if let Some(row) = update.selected {
                distance = distances[row];
            }
        }
    }
    assert_eq!(learner.iteration(), batches, "secant steps belong to their batch's iteration");
    (rollouts, batches, learner)
}

#[test]
fn secant_steps_save_batches_and_round_trip_while_pending() {
    let (plain_rollouts, plain_batches, _) = two_link_run(false, &mut |_| {});
    let mut secant_steps = 0;
    let (rollouts, batches, learner) = two_link_run(true, &mut |_| secant_steps += 1);
    assert!(secant_steps > 0 && batches < plain_batches && rollouts < plain_rollouts);
    assert_eq!(learner.rollouts(), rollouts);
    // A learner written while a secant step awaits evaluation reads back equal.
    let mut continued = None;
    let mut first = true;
    two_link_run(true, &mut |l| {
        if first {
            first = false;
            let read = Learner::from_json(&l.to_json()).unwrap();
            assert_eq!(&read, l);
            continued = Some(read);
        }
    });
    let read = continued.expect("a secant step was pending");
    assert!(read.awaits_evaluation() && read.candidates().len() == 1);
    // Nothing else may be told meanwhile; a driver that stops drops the step.
    let mut stopped = read.clone();
    assert!(matches!(stopped.remeasure_baseline(), Err(CoreError::Protocol { .. })));
    assert!(stopped.end_secant_steps() && !stopped.awaits_evaluation() && !stopped.end_secant_steps());
}

#[test]
fn a_restarted_learner_is_a_new_one_with_its_seed_that_keeps_counting_rollouts() {
    let (rollouts, _, mut learner) = two_link_run(true, &mut |_| {});
    assert!(learner.iteration() > 0 && !learner.past.is_empty());
    learner.restart(11).unwrap();
    let mut config = learner.config().clone();
    config.seed = 11;
    let mut fresh = Learner::new(config).unwrap();
    assert_eq!(learner.rollouts(), rollouts);
    fresh.rollouts = rollouts;
    assert_eq!(learner, fresh);
}

#[test]
fn a_rejected_secant_step_is_retried_once_at_a_smaller_bound() {
    let x0 = [10.0, 20.0];
    let mut checked = false;
    two_link_run(true, &mut |l| {
        if checked {
            return;
        }
        checked = true;
        // Report every secant step no better than the current controller.
        let reject = |l: &mut Learner| {
            let (mut states, mut points) = (vec![], vec![]);
            let candidate = &l.candidates()[0];
            let mut u = vec![0.0; 2];
            candidate.act_into(0, &x0, None, &mut u);
            states.extend(x0.iter().chain(u.iter()));
            points.extend(two_link(&x0).iter().chain(two_link(&u).iter()));
            let worse = l.baseline_cost.unwrap() + 1.0;
            l.evaluate(&[0.0, worse], 1, Some((&states, &points))).unwrap()
        };
        let mut probe = l.clone();
        let (epsilon, controller, reference) = (probe.epsilon(), probe.controller.clone(), probe.reference.clone());
        let first_try = probe.pending.as_ref().unwrap().candidates[0].clone();
        let update = reject(&mut probe);
        assert_eq!(update.accepted, Some(false));
        assert_eq!((&probe.controller, &probe.reference, probe.epsilon()), (&controller, &reference, epsilon));
        // The retry: one candidate at SECANT_RETRY of the bound, on the model corrected
        // along the rejected move, from where the arm still is.
        let retry = probe.pending.as_ref().expect("a retry");
        assert!(retry.is_secant_step() && retry.secant_shortfalls == 1);
        assert_eq!(retry.candidates.len(), 1);
        assert_eq!(retry.candidates[0].epsilon, SECANT_RETRY * epsilon);
        assert_ne!(retry.candidates[0].controller, first_try.controller);
        // A second rejection in a row ends the secant steps: the next iteration samples.
        reject(&mut probe);
        assert!(!probe.awaits_evaluation());
        assert_eq!(probe.iteration(), l.iteration());
    });
    assert!(checked, "a secant step was pending");
}

#[test]
fn noisy_measurements_enlarge_a_recommended_batch_only() {
    let x0 = DVector::zeros(7);
    let mut learner = Learner::new(Config::new(x0.clone(), CostModel::State)).unwrap();
    assert_eq!((learner.config().n_samples, learner.batch_size()), (40, 40));
    learner.set_noisy_measurements(true);
    assert!(learner.config().noisy_measurements);
    assert_eq!((learner.config().n_samples, learner.batch_size()), (60, 60));
    learner.set_noisy_measurements(false);
    assert_eq!(learner.batch_size(), 40);
    // A size of the user's stays.
    let mut given = Learner::new(Config::new(x0, CostModel::State).with_n_samples(45)).unwrap();
    given.set_noisy_measurements(true);
    assert_eq!(given.batch_size(), 45);
    // States written before the flag: their size is kept, whatever they are told.
    let mut old = config(StepRule::LineSearch);
    old.set_noisy_measurements(true);
    assert_eq!(old.n_samples, 20);
    let mut text = serde_json::to_value(Config::new(DVector::zeros(2), CostModel::State)).unwrap();
    let fields = text.as_object_mut().unwrap();
    fields.remove("noisy_measurements");
    fields.remove("n_samples_recommended");
    let read: Config = serde_json::from_value(text).unwrap();
    assert!(!read.noisy_measurements && !read.n_samples_recommended);
}

#[test]
fn a_remeasured_line_search_shrinks_epsilon_by_at_most_noisy_shrink() {
    let target = DVector::from_vec(vec![3.0, -2.0]);
    let mut cfg = config(StepRule::LineSearch);
    cfg.search_factors = vec![1.0, 1.0 / 64.0];
    cfg.search_grow = 1.0;
    let mut epsilons = Vec::new();
    for remeasure in [false, true] {
        let mut learner = Learner::new(cfg.clone()).unwrap();
        let (s, a, c) = rollout_kinematic(&mut learner, &target, 20, true);
        learner.tell(&Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap(), None).unwrap();
        // Baseline, eps, eps/64: the first candidate wins.
        learner.evaluate(&[0.0, 10.0, 0.0, 5.0, 0.0, 9.0], 3, None).unwrap();
        assert_eq!(learner.epsilon(), 10.0);
        if remeasure {
            learner.remeasure_baseline().unwrap();
        }
        let (s, a, c) = rollout_kinematic(&mut learner, &target, 20, true);
        learner.tell(&Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap(), None).unwrap();
        let count = learner.candidates().len();
        assert_eq!(count, 2 + remeasure as usize, "the bound must be active for both epsilons");
        // The smallest step scores best.
        let mut costs = vec![0.0, 5.0, 0.0, 4.0, 0.0, 1.0];
        if !remeasure {
            costs.drain(..2);
        }
        learner.evaluate(&costs, count, None).unwrap();
        epsilons.push(learner.epsilon());
    }
    assert_eq!(epsilons, vec![10.0 / 64.0, 10.0 * NOISY_SHRINK]);
    // A rejection: 1/256, or NOISY_SHRINK when remeasured.
    for remeasure in [false, true] {
        let mut learner = Learner::new(cfg.clone()).unwrap();
        let (s, a, c) = rollout_kinematic(&mut learner, &target, 20, true);
        learner.tell(&Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap(), None).unwrap();
        learner.evaluate(&[0.0, 10.0, 0.0, 5.0, 0.0, 9.0], 3, None).unwrap();
        if remeasure {
            learner.remeasure_baseline().unwrap();
        }
        let (s, a, c) = rollout_kinematic(&mut learner, &target, 20, true);
        learner.tell(&Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap(), None).unwrap();
        let count = learner.candidates().len();
        let mut costs = vec![0.0, 1.0, 0.0, 6.0, 0.0, 7.0];
        if !remeasure {
            costs.drain(..2);
        }
        let update = learner.evaluate(&costs, count, None).unwrap();
        assert_eq!(update.accepted, Some(false));
        let expected = if remeasure { 10.0 * NOISY_SHRINK } else { 10.0 / 256.0 };
        assert_eq!(learner.epsilon(), expected);
    }
}

#[test]
fn reused_samples_are_weighted_by_their_distance_and_shrink_the_next_batch() {
    let mut cfg = config(StepRule::Gps);
    cfg.reuse = 1.0;
    cfg.reuse_width = 2.0;
    let mut learner = Learner::new(cfg).unwrap();
    assert_eq!(learner.batch_size(), 20);
    assert!(learner.reuse_weights().is_empty());
    let target = DVector::from_vec(vec![0.3, -0.2]);
    let (s, a, c) = rollout_kinematic(&mut learner, &target, 20, true);
    learner.tell(&Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap(), None).unwrap();
    // The weights by hand: exp(-|u - (K x + k)|^2 / (2 width^2)) under the new controller.
    let ctrl = &learner.controller;
    let expected: Vec<f64> = (0..20)
        .map(|i| {
            let x = DVector::from_column_slice(&s[i * 4..i * 4 + 2]);
            let u = DVector::from_column_slice(&a[i * 2..i * 2 + 2]);
            let mean = &ctrl.gains[0] * x + &ctrl.offsets[0];
            (-(u - mean).norm_squared() / 8.0).exp()
        })
        .collect();
    let weights = learner.reuse_weights();
    assert!(weights.iter().zip(&expected).all(|(w, e)| (w - e).abs() < 1e-12));
    let total: f64 = expected.iter().sum();
    assert_eq!(learner.batch_size(), (20 - total.floor() as usize).max(3));
    assert!(learner.batch_size() < 20, "{total}");
    // A batch smaller than that is refused; one of batch_size samples is taken.
    let (s, a, c) = rollout_kinematic(&mut learner, &target, 2, true);
    let err = learner.tell(&Batch::new(2, 1, 2, 2, &s, &a, &c).unwrap(), None).unwrap_err();
    assert!(matches!(err, CoreError::TooFewSamples { .. }), "{err}");
    let size = learner.batch_size();
    let (s, a, c) = rollout_kinematic(&mut learner, &target, size, true);
    // Tool points given to a scalar-cost model are ignored, with or without a past.
    let points = vec![0.0; size * 2 * 3];
    learner.tell(&Batch::new(size, 1, 2, 2, &s, &a, &c).unwrap(), Some(&points)).unwrap();
    assert_eq!(learner.past.len(), 2);
    assert!(learner.past.iter().all(|p| p.points.is_empty()));
    // The past survives a round trip through JSON.
    let back = Learner::from_json(&learner.to_json()).unwrap();
    assert_eq!(back, learner);
}

fn run(step_rule: StepRule, iterations: usize) -> (Learner, f64) {
    let target = DVector::from_vec(vec![3.0, -2.0]);
    let mut learner = Learner::new(config(step_rule)).unwrap();
    for _ in 0..iterations {
        let (s, a, c) = rollout_kinematic(&mut learner, &target, 20, true);
        let batch = Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap();
        learner.tell(&batch, None).unwrap();
        if learner.pending.is_some() {
            let count = learner.candidates().len();
            let mut costs = Vec::new();
            for i in 0..count {
                let ctrl = learner.candidates()[i].clone();
                assert!(ctrl.envelope.is_none());
                let mut u = vec![0.0; 2];
                ctrl.act_into(0, learner.config.x0.as_slice(), None, &mut u);
                costs.push(target.norm_squared());
                costs.push((DVector::from_vec(u) - &target).norm_squared());
            }
            learner.evaluate(&costs, count, None).unwrap();
        }
    }
    let mut u = vec![0.0; 2];
    learner.controller.act_into(0, &[0.0, 0.0], None, &mut u);
    let distance = (DVector::from_vec(u) - target).norm();
    (learner, distance)
}

#[test]
fn every_rule_converges_on_a_kinematic_quadratic() {
    for rule in [StepRule::Paper, StepRule::Gps, StepRule::LineSearch] {
        let (learner, distance) = run(rule, 8);
        assert!(distance < 1e-2, "{rule:?}: distance {distance} after {} iterations", learner.iteration);
    }
}

#[test]
fn state_round_trips_exactly_for_every_rule() {
    for rule in [StepRule::Paper, StepRule::Gps, StepRule::LineSearch] {
        let (mut learner, _) = run(rule, 3);
        let restored = Learner::from_json(&learner.to_json()).unwrap();
        assert_eq!(restored, learner, "{rule:?}");
        // Mid-iteration (candidates pending) too, and it continues identically.
        let target = DVector::from_vec(vec![3.0, -2.0]);
        let (s, a, c) = rollout_kinematic(&mut learner, &target, 20, true);
        let batch = Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap();
        learner.tell(&batch, None).unwrap();
        let mut restored = Learner::from_json(&learner.to_json()).unwrap();
        assert_eq!(restored, learner);
        assert_eq!(restored.sample_noise(3).unwrap(), learner.sample_noise(3).unwrap());
    }
}

#[test]
fn a_state_read_back_is_checked() {
    let (learner, _) = run(StepRule::LineSearch, 2);
    let json: serde_json::Value = serde_json::from_str(&learner.to_json()).unwrap();
    assert_eq!(json["version"], STATE_VERSION);
    let broken = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut doc = json.clone();
        edit(&mut doc);
        Learner::from_json(&doc.to_string()).unwrap_err().to_string()
    };
    assert!(broken(&|d| d["version"] = 9.into()).contains("version 9 is not supported"));
    assert!(broken(&|d| d["epsilon"] = (-5.0).into()).contains("epsilon"));
    assert!(broken(&|d| d["config"]["horizon"] = 2.into()).contains("controller"));
    assert!(broken(&|d| d["config"]["cov_ini"] = 0.0.into()).contains("cov_ini"));
    assert!(broken(&|d| d["controller"]["log_det_cov"][0] = 3.0.into()).contains("disagrees"));
    assert!(broken(&|d| d["surprise"] = 1.into()).contains("unknown field"));
    assert!(broken(&|d| {
        d.as_object_mut().unwrap().remove("controller");
    })
    .contains("missing field"));
    assert!(Learner::from_json("[1, 2]").unwrap_err().to_string().starts_with("state:"));
}

#[test]
fn same_seed_same_run() {
    let (a, _) = run(StepRule::LineSearch, 3);
    let (b, _) = run(StepRule::LineSearch, 3);
    assert_eq!(a, b);
}

#[test]
fn data_whose_squares_overflow_is_refused_and_changes_nothing() {
    let mut cfg = config(StepRule::LineSearch);
    cfg.reuse = 1.0;
    let mut learner = Learner::new(cfg).unwrap();
    let target = DVector::from_vec(vec![3.0, -2.0]);
    let (s, a, c) = rollout_kinematic(&mut learner, &target, 20, true);
    let before = learner.clone();
    for (which, value) in [(0, 1e154), (1, -1e151), (2, 1e300)] {
        let (mut s, mut a, mut c) = (s.clone(), a.clone(), c.clone());
        [&mut s, &mut a, &mut c][which][3] = value;
        let batch = Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap();
        let name = ["states", "actions", "costs"][which];
        assert!(matches!(learner.observe(&batch, None), Err(CoreError::Invalid { name: n, .. }) if n == name));
        if which < 2 {
            assert!(matches!(learner.tell(&batch, None), Err(CoreError::Invalid { name: n, .. }) if n == name));
        }
        assert_eq!(learner, before);
    }
    learner.tell(&Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap(), None).unwrap();
}

#[test]
fn protocol_misuse_is_an_error() {
    let mut learner = Learner::new(config(StepRule::LineSearch)).unwrap();
    assert!(matches!(learner.evaluate(&[0.0, 0.0], 1, None), Err(CoreError::Protocol { .. })));
}

#[test]
fn handed_out_controllers_carry_the_envelope() {
    let envelope =
        SafetyEnvelope::new(vec![-1.0; 2], vec![1.0; 2], Some(vec![0.5; 2]), None, None, EnvelopeMode::Clip).unwrap();
    let mut cfg = config(StepRule::LineSearch);
    cfg.envelope = Some(envelope.clone());
    let mut learner = Learner::new(cfg).unwrap();
    assert_eq!(learner.rollout_controller().envelope.as_ref(), Some(&envelope));
    assert!(learner.controller.envelope.is_none());
    let target = DVector::from_vec(vec![3.0, -2.0]);
    let (s, a, c) = rollout_kinematic(&mut learner, &target, 20, true);
    learner.tell(&Batch::new(20, 1, 2, 2, &s, &a, &c).unwrap(), None).unwrap();
    assert!(!learner.candidates().is_empty());
    assert!(learner.candidates().iter().all(|c| c.envelope.as_ref() == Some(&envelope)));
    let mut wrong = config(StepRule::LineSearch);
    wrong.envelope = Some(SafetyEnvelope::new(vec![-1.0], vec![1.0], None, None, None, EnvelopeMode::Clip).unwrap());
    assert!(matches!(Learner::new(wrong), Err(CoreError::Invalid { .. })));
}

/// Noise-free rollouts of a linear system `x' = A x + B u` (n = 2, m = 1) under `controller`
/// with standard-normal `noise`: states `(N, T+1, 2)`, actions `(N, T, 1)`, costs `(N, T+1)`.
fn rollout_linear(controller: &LinearGaussian, noise: &[f64], count: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let horizon = controller.gains.len();
    let (mut states, mut actions, mut costs) = (Vec::new(), Vec::new(), Vec::new());
    for s in 0..count {
        let mut x: [f64; 2] = [0.0, 0.0];
        states.extend(x);
        costs.push((x[0] - 1.0).powi(2) + x[1].powi(2));
        for t in 0..horizon {
            let mut u = [0.0];
            controller.act_into(t, &x, Some(&noise[s * horizon + t..s * horizon + t + 1]), &mut u);
            x = [x[0] + 0.5 * x[1] + 0.1 * u[0], 0.9 * x[1] + 0.5 * u[0]];
            actions.push(u[0]);
            states.extend(x);
            costs.push((x[0] - 1.0).powi(2) + x[1].powi(2));
        }
    }
    (states, actions, costs)
}

#[test]
fn without_feedback_the_candidates_are_open_loop_with_the_same_mean_path() {
    // A linear system and a quadratic cost: the fits are exact, so the model's mean path of a
    // candidate is its true noise-free path, and the open-loop candidate must follow it too.
    let make = |feedback| {
        let mut config = config(StepRule::LineSearch);
        config.u0 = DVector::zeros(1);
        config.horizon = 3;
        config.n_samples = 30;
        config.epsilon_ini = 1e4;
        config.ridge = 0.0; // exact fits
        config.feedback = feedback;
        Learner::new(config).unwrap()
    };
    let (mut closed, mut open) = (make(None), make(Some(false)));
    let noise = closed.sample_noise(30).unwrap();
    for learner in [&mut closed, &mut open] {
        let (s, a, c) = rollout_linear(&learner.controller.clone(), &noise, 30);
        learner.tell(&Batch::new(30, 3, 2, 1, &s, &a, &c).unwrap(), None).unwrap();
    }
    assert!(closed.config.keeps_feedback() && !open.config.keeps_feedback());
    let (closed_candidates, open_candidates) = (closed.candidates(), open.candidates());
    assert_eq!(closed_candidates.len(), open_candidates.len());
    let zero = vec![0.0; 3];
    // The first candidate is the current controller, measured afresh (no baseline yet).
    assert_eq!(closed_candidates[0].gains, open_candidates[0].gains);
    for (c, o) in closed_candidates.iter().zip(&open_candidates).skip(1) {
        let gain = c.gains.iter().map(|k| k.amax()).fold(0.0, f64::max);
        assert!(gain > 1e-2, "the closed-loop step has feedback (largest gain {gain})");
        assert!(o.gains.iter().all(|k| k.amax() == 0.0));
        let (path_closed, ..) = rollout_linear(c, &zero, 1);
        let (path_open, ..) = rollout_linear(o, &zero, 1);
        for (a, b) in path_closed.iter().zip(&path_open) {
            assert!((a - b).abs() < 1e-9 * (1.0 + a.abs()), "{path_closed:?} != {path_open:?}");
        }
    }
}
