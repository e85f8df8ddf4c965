//! The learning iteration as a state machine that sees only arrays, never an environment.
//!
//! Its rooms: [`config`] (the fixed settings, their defaults and checks), `bounded` (the
//! KL-bounded step with the mean commands kept inside their box), `objective` (the costs of
//! the horizon's steps weighed into one objective), `task` (the "task" cost model's reference
//! rollout), `exploration` (the exploration's reset and floor after a step), [`reuse`] (past
//! samples in the fits), `secant` (the task model's steps between batches) and this file (the
//! step rules).
//!
//! A driver alternates:
//! 1. sample a batch of `N` noisy rollouts of [`Learner::controller`] (noise from
//!    [`Learner::sample_noise`] for reproducibility) and pass it to [`Learner::tell`];
//! 2. with the `LineSearch` rule, `tell` leaves candidates in [`Learner::candidates`]: run each
//!    one noise-free (its mean actions) and pass the measured costs to [`Learner::evaluate`].
//!
//! With sample reuse ([`reuse`]) the batches and the evaluated rollouts join the next fits, and
//! so do rollouts a driver measured itself ([`Learner::observe`], e.g. the start pose's before
//! the first batch).
//!
//! Step rules for epsilon (the KL bound):
//! * `Paper`: a batch whose mean cost is worse than the last accepted batch rejects the
//!   controller that produced it; epsilon becomes `1/2 min(epsilon, KL of the rejected step)`
//!   (halving only epsilon can cycle for ever when the rejected step was limited by positive
//!   definiteness, not by epsilon) and the step is recomputed from the last accepted batch.
//! * `Gps`: epsilon is multiplied by `predicted / (2 (predicted - actual))`, clipped to
//!   `[0.1, 10]`, where `predicted` is the last model's expected improvement and `actual` the
//!   measured change of the batch mean cost.
//! * `LineSearch`: solve the KL-bounded problem for `eps, eps/4, eps/16, eps/64` (and `4 eps`
//!   first when `eps < epsilon_ini`), keep the candidate with the lowest noise-free score (final
//!   cost by default, or the summed cost) if it beats the current controller's by more than
//!   `margin`; otherwise keep the controller, divide eps by 256 and sample again. No batch is
//!   thrown away. The kept candidate's epsilon is the next one. When the current controller is
//!   measured afresh each iteration (noisy measurements), epsilon shrinks by at most
//!   [`NOISY_SHRINK`] per iteration, accepted or rejected. With the "task" model an accepted
//!   step is followed by secant steps (`secant`): single candidates on the last fit's model
//!   corrected along each move, evaluated like the others, within the same iteration.

use nalgebra::DVector;
use rand::{rngs::StdRng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::batch::Batch;
use crate::controller::LinearGaussian;
use crate::error::{invalid, shape_error, CoreError, Result};
use crate::eta::{EtaSearch, Solution};
use crate::kl::expected_cost;
use crate::lqr::KlTerms;
use crate::model::LocalModel;
use crate::regression::{fit, fit_task, CostModel, Fit, TaskData};
use crate::validate::{check_finite, check_magnitude, check_positive, check_result, check_size};

mod bounded;
pub mod config;
mod exploration;
mod objective;
pub mod reuse;
mod secant;
mod task;

use bounded::{solve_within_bounds, Searches};
pub use config::{
    minimum_batch, random_seed, recommended, recommended_batch, Config, HorizonCost, Recommended, Score, StepRule,
    TaskConfig, SEARCH_FACTORS,
};
use reuse::{Merged, PastBatch};
use secant::{Anchor, SecantModel};
pub use secant::{SECANT_RETRY, SECANT_SHORTFALLS, SECANT_SHRINK};
pub use task::Reference;

/// Version of the serialised learner state ([`Learner::to_json`]); bump when its layout
/// changes. Version 2 added the safety envelope; version 1 states (no envelope) are still read.
pub const STATE_VERSION: u32 = 2;

/// Reused samples' total weight within this of a whole number counts as that number (under
/// arm-like noise, 60 seeds of S and R: 1e-2 saved the first batch its known sample, 1e-6 did
/// not, and the runs needed 38 (68) and 33 (58) rollouts against 38 (71) and 34 (68)).
const WEIGHT_SLACK: f64 = 1e-2;

/// With noisy measurements (the current controller measured afresh each iteration), the factor
/// by which an accepted step shrinks epsilon at most, and by which a rejection shrinks it
/// (instead of 1/256). Measured on the iiwa under arm-like noise: the scalar-cost model reaches
/// 0.1 mm in 79 of 80 runs instead of 75, all but that one confirmed; 1/2 is worse; the task
/// model's own candidates never shrink it more than this.
pub const NOISY_SHRINK: f64 = 0.25;

/// A driver ends a run after this many steps in a row that failed on their batch's numbers
/// ([`Learner::failed_steps`]): new batches did not mend the fits.
pub const MAX_FAILED_STEPS: usize = 3;

/// One candidate of the line search.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Candidate {
    controller: LinearGaussian,
    epsilon: f64,
    eta: f64,
    kl: f64,
}

/// The last accepted batch (paper rule), from which a rejected step is recomputed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Accepted {
    model: LocalModel,
    /// The controller that sampled the batch (the KL reference of the step).
    sampler: LinearGaussian,
    batch_cost: f64,
    /// KL of the step taken from this batch.
    step_kl: f64,
}

/// What the GPS rule remembers of the previous step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GpsMemory {
    model: LocalModel,
    sampler: LinearGaussian,
    proposed: LinearGaussian,
    batch_cost: f64,
}

/// Line search candidates awaiting their noise-free evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Pending {
    /// Whether the first controller to evaluate is the current one (its cost is not known yet).
    with_baseline: bool,
    candidates: Vec<Candidate>,
    batch_cost: f64,
    batch_size: usize,
    cost_r2: Vec<f64>,
    /// The "task" model: the tool points' noise about the batch's position regression at the
    /// final step (mm per coordinate; 0 for the other models), the floor of the exploration.
    #[serde(default)]
    point_noise: f64,
    /// The states' noise about the batch's dynamics regression at the final step (per
    /// coordinate), the floor of the scalar-cost models' exploration.
    #[serde(default)]
    state_noise: f64,
    /// The "task" model: the fitted motion of the final tool points per unit of exploration
    /// ([`exploration::tool_gain`]; 0: unknown), for the floor of its exploration reset.
    #[serde(default)]
    tool_gain: f64,
    /// The "task" model with secant steps: the model these candidates were solved on, which an
    /// accepted one corrects along its move for the next, secant, step.
    #[serde(default)]
    secant_model: Option<SecantModel>,
    /// The secant steps in a row before these candidates that fell short: rejected, or
    /// shrinking the distance by less than [`SECANT_SHRINK`].
    #[serde(default)]
    secant_shortfalls: usize,
}

impl Pending {
    /// A secant step: candidates without a batch (a batch has at least 2 samples).
    fn is_secant_step(&self) -> bool {
        self.batch_size == 0
    }
}

/// The record of one iteration (or, with the line search before `evaluate`, of its first half).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Update {
    pub iteration: usize,
    pub step_rule: StepRule,
    /// `Some(true)` accepted, `Some(false)` rejected, `None` while candidates await evaluation.
    pub accepted: Option<bool>,
    /// Epsilon of the step taken (or attempted).
    pub epsilon: f64,
    /// Epsilon for the next iteration.
    pub next_epsilon: f64,
    pub eta: f64,
    pub kl: f64,
    /// Mean over the batch of the summed cost `sum_t c_t`.
    pub batch_cost: f64,
    /// Noise-free score of the controller kept after this iteration (line search), if measured.
    pub noise_free_cost: Option<f64>,
    /// Rollouts this iteration used: the batch plus noise-free evaluations.
    pub rollouts: usize,
    pub candidate_epsilons: Vec<f64>,
    pub candidate_costs: Vec<f64>,
    /// Row of the evaluated costs whose controller is kept (line search); `None` when the kept
    /// controller was not evaluated in this iteration.
    pub selected: Option<usize>,
    /// R² of each per-step cost fit of this iteration's batch.
    pub cost_r2: Vec<f64>,
    pub message: String,
    /// Why the step failed (a fit or the eta search), when it did: the iteration was rejected.
    pub failure: Option<String>,
}

/// The iteration state: controller, epsilon, eta and what the step rule needs to remember.
///
/// Serialised whole (serde; [`Learner::to_json`]), versioned, and checked when read back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
// remote = "Self": the derives become inherent functions; the trait impls add the version and the checks.
#[serde(remote = "Self", deny_unknown_fields)]
pub struct Learner {
    config: Config,
    controller: LinearGaussian,
    epsilon: f64,
    /// Eta of the last step taken (`None` before the first).
    eta: Option<f64>,
    iteration: usize,
    /// How many noise draws were made: draw `i` uses a generator seeded from `(seed, i)`.
    draws: u64,
    accepted: Option<Accepted>,
    gps: Option<GpsMemory>,
    pending: Option<Pending>,
    /// Noise-free score of the current controller (line search), once measured.
    baseline_cost: Option<f64>,
    /// Noise-free rollout of the current controller ("task" model with the line search).
    reference: Option<Reference>,
    /// Rollouts this learner was told about: every batch and every noise-free evaluation
    /// (absent from states written before it was counted: 0).
    #[serde(default)]
    rollouts: usize,
    /// Sample reuse: the latest batches and evaluated rollouts, oldest first (at most
    /// [`reuse::MEMORY`] batches' worth of samples).
    #[serde(default)]
    past: Vec<PastBatch>,
    /// Steps in a row that failed on their batch's numbers ([`Learner::tell`]).
    #[serde(default)]
    failed_steps: usize,
}

impl Learner {
    /// A learner at iteration 0 with the initial controller `K = 0, k = u0, S = cov_ini I`.
    ///
    /// # Errors
    /// `Invalid` for out-of-range settings.
    pub fn new(mut config: Config) -> Result<Self> {
        config.resize_recommended_batch();
        config.validate()?;
        let controller = initial_controller(&config)?;
        Ok(Self {
            epsilon: config.epsilon_ini,
            config,
            controller,
            eta: None,
            iteration: 0,
            draws: 0,
            accepted: None,
            gps: None,
            pending: None,
            baseline_cost: None,
            reference: None,
            rollouts: 0,
            past: Vec::new(),
            failed_steps: 0,
        })
    }

    pub fn state_dim(&self) -> usize {
        self.config.x0.len()
    }
    pub fn action_dim(&self) -> usize {
        self.config.u0.len()
    }

    /// The controller to sample the next batch from, carrying the envelope (the stored
    /// [`Learner::controller`] has none: the envelope belongs to the configuration).
    pub fn rollout_controller(&self) -> LinearGaussian {
        self.enveloped(&self.controller)
    }

    /// Controllers to evaluate noise-free before the next batch (line search), in order,
    /// carrying the envelope.
    pub fn candidates(&self) -> Vec<LinearGaussian> {
        match &self.pending {
            None => Vec::new(),
            Some(p) => {
                let baseline = p.with_baseline.then_some(&self.controller);
                baseline
                    .into_iter()
                    .chain(p.candidates.iter().map(|c| &c.controller))
                    .map(|c| self.enveloped(c))
                    .collect()
            }
        }
    }

    fn enveloped(&self, controller: &LinearGaussian) -> LinearGaussian {
        LinearGaussian { envelope: self.config.envelope.clone(), ..controller.clone() }
    }

    /// `count x T x m` standard normal numbers, C-order, reproducible from the seed.
    ///
    /// # Errors
    /// `TooLarge` when `count x T x m` exceeds what the core allocates at once.
    pub fn sample_noise(&mut self, count: usize) -> Result<Vec<f64>> {
        let len = check_size("count", &[count, self.config.horizon, self.action_dim()])?;
        let mut rng = StdRng::seed_from_u64(mix(self.config.seed, self.draws));
        self.draws += 1;
        Ok((0..len).map(|_| StandardNormal.sample(&mut rng)).collect())
    }

    /// Takes a batch sampled from [`Learner::controller`] and updates the controller.
    ///
    /// # Errors
    /// `Protocol` when candidates await evaluation, `Shape`/`NonFinite` for a bad batch,
    /// `Invalid` for states, actions or tool points beyond 1e150 in magnitude (their squares
    /// overflow), `TooFewSamples`, `NotPositiveDefinite`, `EtaSearch` from the fit and the eta
    /// search.
    pub fn tell(&mut self, batch: &Batch, tool_points: Option<&[f64]>) -> Result<Update> {
        if self.pending.is_some() {
            return Err(CoreError::Protocol {
                message: "tell: the line search candidates await evaluate(costs) first".into(),
            });
        }
        self.check_sizes(batch)?;
        if self.config.cost_model == CostModel::Task && tool_points.is_none() {
            return Err(invalid("tool_points", "cost_model='task' needs the batch's tool points (N, T+1, P, 3)"));
        }
        // The costs have their own overflow checks (their sums); the data the fits square:
        for (name, values) in [("states", batch.states), ("actions", batch.actions)] {
            check_magnitude(name, values)?;
        }
        if let Some(points) = tool_points {
            check_magnitude("tool_points", points)?;
        }
        let past_weights = self.reuse_weights();
        let needed = self.batch_size_for(&past_weights);
        if self.reusing() && batch.n_samples < needed {
            return Err(CoreError::TooFewSamples {
                what: "the batch (batch_size counts the weight of the reused samples)".into(),
                needed,
                got: batch.n_samples,
            });
        }
        if let Some(points) = tool_points {
            check_finite("tool_points", points)?;
        }
        let update = match self.config.step_rule {
            StepRule::Paper => self.tell_paper(batch, tool_points, &past_weights),
            StepRule::Gps => self.tell_gps(batch, tool_points, &past_weights),
            StepRule::LineSearch => self.tell_line_search(batch, tool_points, &past_weights),
        };
        let update = match update {
            Ok(update) => {
                self.failed_steps = 0;
                update
            }
            Err(error) if is_step_failure(&error) => self.fail_step(batch, &error)?,
            Err(error) => return Err(error),
        };
        if self.config.reuse > 0.0 {
            let points = tool_points.filter(|_| self.config.cost_model == CostModel::Task);
            self.remember(PastBatch::of(batch, points, true));
        }
        Ok(update)
    }

    /// Rollouts measured outside the learner's batches and evaluations (`states (N, T+1, n)`,
    /// `actions (N, T, m)` as commanded, `costs (N, T+1)`, the "task" model's tool points
    /// `(N, T+1, P, 3)`) join the reused samples of the next fits, weighted like them.
    ///
    /// # Errors
    /// `Invalid` when sample reuse is off (`reuse = 0`: they would never be used) or the task
    /// model's tool points are missing, `Shape` for sizes that are not the configuration's,
    /// `Invalid` for values beyond 1e150 in magnitude (their squares in the fits overflow
    /// float64). A refused call changes nothing.
    pub fn observe(&mut self, batch: &Batch, tool_points: Option<&[f64]>) -> Result<()> {
        if self.config.reuse <= 0.0 {
            return Err(invalid(
                "reuse",
                "observe: sample reuse is off (reuse = 0), observed rollouts would not be used",
            ));
        }
        self.check_sizes(batch)?;
        for (name, values) in [("states", batch.states), ("actions", batch.actions), ("costs", batch.costs)] {
            check_magnitude(name, values)?;
        }
        let points = match (self.config.task_model(), tool_points) {
            (Some(task), Some(points)) => {
                let width = task.targets.len();
                if points.len() != batch.n_samples * (batch.horizon + 1) * width {
                    return Err(shape_error(
                        "tool_points",
                        format!("(N, T+1, P, 3) = ({}, {}, {}, 3)", batch.n_samples, batch.horizon + 1, width / 3),
                        format!("{} values", points.len()),
                    ));
                }
                check_finite("tool_points", points)?;
                check_magnitude("tool_points", points)?;
                Some(points)
            }
            (Some(_), None) => {
                return Err(invalid("tool_points", "cost_model='task' needs the rollouts' tool points (N, T+1, P, 3)"));
            }
            (None, _) => None,
        };
        if batch.n_samples > 0 {
            self.remember(PastBatch::of(batch, points, false));
        }
        Ok(())
    }

    /// `Shape` unless the rollouts have the configuration's `(T, n, m)`.
    fn check_sizes(&self, batch: &Batch) -> Result<()> {
        let expected = (self.config.horizon, self.state_dim(), self.action_dim());
        let got = (batch.horizon, batch.state_dim, batch.action_dim);
        if expected != got {
            return Err(shape_error(
                "states/actions",
                format!("(N, T, n, m) with (T, n, m) = {expected:?}"),
                format!("{got:?}"),
            ));
        }
        Ok(())
    }

    /// Samples the reuse memory keeps: [`reuse::MEMORY`] batches of `n_samples`.
    fn memory_capacity(&self) -> usize {
        reuse::MEMORY * self.config.n_samples
    }

    fn remember(&mut self, entry: PastBatch) {
        let capacity = self.memory_capacity();
        reuse::remember(&mut self.past, entry, capacity);
    }

    /// The evaluated rollouts `0..count` (of `evaluate`'s `rollouts`) as samples for the reuse
    /// memory, their actions the mean commands of the controllers that ran them; none when
    /// reuse is off or the model keeps no states (the scalar-cost models' evaluations).
    fn evaluated_samples(
        &self,
        pending: &Pending,
        costs: &[f64],
        count: usize,
        rollouts: Option<(&[f64], &[f64])>,
    ) -> Vec<PastBatch> {
        let (Some(task), Some((states, points)), true) = (self.config.task_model(), rollouts, self.config.reuse > 0.0)
        else {
            return Vec::new();
        };
        let (n, m, horizon) = (self.state_dim(), self.action_dim(), self.config.horizon);
        let (sn, pn) = ((horizon + 1) * n, (horizon + 1) * task.targets.len());
        let baseline = pending.with_baseline.then_some(&self.controller);
        let controllers = baseline.into_iter().chain(pending.candidates.iter().map(|c| &c.controller));
        let mut samples = Vec::with_capacity(count);
        for (r, controller) in controllers.take(count).enumerate() {
            let rollout_states = &states[r * sn..(r + 1) * sn];
            let commands = self.enveloped(controller);
            let mut actions = vec![0.0; horizon * m];
            let commanded = (0..horizon).try_for_each(|t| {
                commands.act(t, &rollout_states[t * n..(t + 1) * n], None, &mut actions[t * m..(t + 1) * m]).map(|_| ())
            });
            // A command the envelope refuses was never run: no sample.
            if commanded.is_ok() {
                samples.push(PastBatch {
                    n_samples: 1,
                    states: rollout_states.to_vec(),
                    actions,
                    costs: costs[r * (horizon + 1)..(r + 1) * (horizon + 1)].to_vec(),
                    points: points[r * pn..(r + 1) * pn].to_vec(),
                    explored: false,
                });
            }
        }
        samples
    }

    /// Whether past samples join the next fit.
    fn reusing(&self) -> bool {
        self.config.reuse > 0.0 && !self.past.is_empty()
    }

    /// The weights of the kept past samples under the current controller (empty without reuse).
    pub fn reuse_weights(&self) -> Vec<f64> {
        if !self.reusing() {
            return Vec::new();
        }
        reuse::weights(
            &self.past,
            &self.controller,
            self.config.reuse,
            self.config.reuse_width,
            &self.config.action_units(),
        )
    }

    /// How many new samples the next batch needs: `n_samples`, less the whole part of the
    /// reused samples' total weight, but at least `min_samples`.
    pub fn batch_size(&self) -> usize {
        self.batch_size_for(&self.reuse_weights())
    }

    /// [`Learner::batch_size`] given the past samples' weights.
    fn batch_size_for(&self, past_weights: &[f64]) -> usize {
        let n = self.config.n_samples;
        if !self.reusing() {
            return n;
        }
        // A weight a hair below a whole number is that number: the start pose's rollout, measured
        // off the commanded pose by the start's scatter (0.005 degrees per joint under arm-like
        // noise), weighs 1 - 1e-5.
        let prior = reuse::batch_credit(&self.past, past_weights) + WEIGHT_SLACK;
        // Float-to-int casts saturate; the weight is finite and >= 0.
        n.saturating_sub(prior.floor() as usize).max(self.config.min_samples).min(n)
    }

    /// Fits on the batch and, with sample reuse, the past samples of `past_weights`
    /// ([`Learner::reuse_weights`]).
    fn fit(&self, batch: &Batch, tool_points: Option<&[f64]>, past_weights: &[f64]) -> Result<Fit> {
        if self.reusing() {
            // The past keeps tool points for the task model only.
            let tool_points = tool_points.filter(|_| self.config.cost_model == CostModel::Task);
            let merged = Merged::new(batch, tool_points, &self.past, past_weights, self.config.reuse);
            let points = tool_points.map(|_| merged.samples.points.as_slice());
            return self.fit_batch(&merged.batch(batch)?, points);
        }
        self.fit_batch(batch, tool_points)
    }

    /// The fits of the batch, their costs weighed by the objective over the horizon.
    fn fit_batch(&self, batch: &Batch, tool_points: Option<&[f64]>) -> Result<Fit> {
        let mut fitted = self.fit_measured(batch, tool_points)?;
        objective::weigh(&mut fitted.model, self.config.cost_model, &self.config.cost_weights());
        Ok(fitted)
    }

    fn fit_measured(&self, batch: &Batch, tool_points: Option<&[f64]>) -> Result<Fit> {
        match (&self.config.task, tool_points) {
            (Some(task), Some(points)) if self.config.cost_model == CostModel::Task => {
                let data = TaskData {
                    points,
                    targets: &task.targets,
                    v: task.v,
                    alpha: task.alpha,
                    reference: self.reference.as_ref().map(|r| (r.states.as_slice(), r.points.as_slice())),
                };
                fit_task(batch, &data, self.config.ridge)
            }
            _ => fit(batch, self.config.cost_model, self.config.ridge, self.config.psd),
        }
    }

    /// The KL-bounded step from the current controller on `model` at the current epsilon.
    fn step_from(&self, model: &LocalModel) -> Result<Solution> {
        let kl_terms = KlTerms::of(&self.controller);
        let search = EtaSearch::new(model, &self.controller, &kl_terms)?;
        solve_within_bounds(&self.config, &mut Searches::new(search), self.epsilon)
    }

    fn tell_paper(&mut self, batch: &Batch, tool_points: Option<&[f64]>, past_weights: &[f64]) -> Result<Update> {
        let batch_cost = objective::mean_cost(batch, &self.config.cost_weights())?;
        let epsilon_before = self.epsilon;
        if let Some(acc) = self.accepted.as_ref().filter(|a| batch_cost > a.batch_cost) {
            // The controller that sampled this batch is worse: recompute from the accepted batch.
            let epsilon = 0.5 * self.epsilon.min(acc.step_kl);
            let kl_terms = KlTerms::of(&acc.sampler);
            let search = EtaSearch::new(&acc.model, &acc.sampler, &kl_terms)?;
            let sol = solve_within_bounds(&self.config, &mut Searches::new(search), epsilon)?;
            let message = format!(
                "rejected: batch cost {batch_cost:.6e} > accepted {:.6e}; epsilon {epsilon_before:.3e} -> {epsilon:.3e}",
                acc.batch_cost
            );
            self.epsilon = epsilon;
            self.accepted.as_mut().expect("checked above").step_kl = sol.kl;
            return Ok(self.finish_step(sol, false, epsilon, batch_cost, batch.n_samples, Vec::new(), message));
        }
        let fitted = self.fit(batch, tool_points, past_weights)?;
        let sol = self.step_from(&fitted.model)?;
        self.accepted =
            Some(Accepted { model: fitted.model, sampler: self.controller.clone(), batch_cost, step_kl: sol.kl });
        let epsilon = self.epsilon;
        Ok(self.finish_step(sol, true, epsilon, batch_cost, batch.n_samples, fitted.cost_r2, String::new()))
    }

    fn tell_gps(&mut self, batch: &Batch, tool_points: Option<&[f64]>, past_weights: &[f64]) -> Result<Update> {
        let batch_cost = objective::mean_cost(batch, &self.config.cost_weights())?;
        let mut message = String::new();
        if let Some(mem) = &self.gps {
            let predicted = expected_cost(&mem.model, &mem.sampler)? - expected_cost(&mem.model, &mem.proposed)?;
            let actual = mem.batch_cost - batch_cost;
            let multiplier = (predicted / (2.0 * (predicted - actual).max(1e-4))).clamp(0.1, 10.0);
            let multiplier = if multiplier.is_finite() { multiplier } else { 0.1 };
            let epsilon =
                (self.epsilon * multiplier).clamp(1e-6 * self.config.epsilon_ini, 10.0 * self.config.epsilon_ini);
            message = format!("predicted {predicted:.4e}, actual {actual:.4e}: epsilon x{multiplier:.3}");
            self.epsilon = epsilon;
        }
        let fitted = self.fit(batch, tool_points, past_weights)?;
        let sol = self.step_from(&fitted.model)?;
        self.gps = Some(GpsMemory {
            model: fitted.model,
            sampler: self.controller.clone(),
            proposed: sol.controller.clone(),
            batch_cost,
        });
        let epsilon = self.epsilon;
        Ok(self.finish_step(sol, true, epsilon, batch_cost, batch.n_samples, fitted.cost_r2, message))
    }

    fn tell_line_search(&mut self, batch: &Batch, tool_points: Option<&[f64]>, past_weights: &[f64]) -> Result<Update> {
        let batch_cost = objective::mean_cost(batch, &self.config.cost_weights())?;
        let fitted = self.fit(batch, tool_points, past_weights)?;
        let mut epsilons = Vec::with_capacity(self.config.search_factors.len() + 1);
        if self.epsilon < self.config.epsilon_ini && self.config.search_grow > 1.0 {
            epsilons.push((self.config.search_grow * self.epsilon).min(self.config.epsilon_ini));
        }
        epsilons.extend(self.config.search_factors.iter().map(|f| f * self.epsilon));
        let candidates = self.solve_candidates(&fitted.model, epsilons)?;
        let secant_model = (self.config.secant && self.config.task_model().is_some())
            .then(|| SecantModel { model: fitted.model.clone(), jacobians: fitted.point_jacobians.clone() });
        let pending = Pending {
            with_baseline: self.baseline_cost.is_none(),
            candidates,
            batch_cost,
            batch_size: batch.n_samples,
            cost_r2: fitted.cost_r2.clone(),
            point_noise: fitted.point_noise.last().copied().unwrap_or(0.0),
            state_noise: fitted.state_noise.last().copied().unwrap_or(0.0),
            tool_gain: fitted
                .point_jacobians
                .last()
                .map_or(0.0, |jacobian| exploration::tool_gain(&fitted.model, jacobian, &self.config.action_units())),
            secant_model,
            secant_shortfalls: 0,
        };
        let update = Update {
            iteration: self.iteration + 1,
            step_rule: StepRule::LineSearch,
            accepted: None,
            epsilon: self.epsilon,
            next_epsilon: self.epsilon,
            eta: self.eta.unwrap_or(0.0),
            kl: 0.0,
            batch_cost,
            noise_free_cost: None,
            rollouts: batch.n_samples,
            candidate_epsilons: pending.candidates.iter().map(|c| c.epsilon).collect(),
            candidate_costs: Vec::new(),
            selected: None,
            cost_r2: fitted.cost_r2,
            message: format!("{} candidates to evaluate", pending.candidates.len() + pending.with_baseline as usize),
            failure: None,
        };
        self.pending = Some(pending);
        Ok(update)
    }

    /// A step that failed on the batch's numbers (a fit or the eta search): the iteration ends
    /// rejected with the reason, the controller and epsilon stay, the batch counts (and joins
    /// the reuse memory); the next batch tries again.
    ///
    /// # Errors
    /// `Overflow` when the batch's mean cost overflows float64.
    fn fail_step(&mut self, batch: &Batch, error: &CoreError) -> Result<Update> {
        let batch_cost = objective::mean_cost(batch, &self.config.cost_weights())?;
        self.iteration += 1;
        self.rollouts += batch.n_samples;
        self.failed_steps += 1;
        Ok(Update {
            iteration: self.iteration,
            step_rule: self.config.step_rule,
            accepted: Some(false),
            epsilon: self.epsilon,
            next_epsilon: self.epsilon,
            eta: self.eta.unwrap_or(0.0),
            kl: 0.0,
            batch_cost,
            noise_free_cost: self.baseline_cost,
            rollouts: batch.n_samples,
            candidate_epsilons: Vec::new(),
            candidate_costs: Vec::new(),
            selected: None,
            cost_r2: Vec::new(),
            message: format!("step failed, the controller is kept: {error}"),
            failure: Some(error.to_string()),
        })
    }

    /// The line search's candidates on `model` from the current controller, one per epsilon
    /// (where the bound is inactive several epsilons give the same controller: one kept).
    ///
    /// # Errors
    /// The first epsilon's error when none gives a candidate.
    fn solve_candidates(&self, model: &LocalModel, epsilons: Vec<f64>) -> Result<Vec<Candidate>> {
        let mut candidates: Vec<Candidate> = Vec::with_capacity(epsilons.len());
        let mut first_error = None;
        // One model and one old controller for every candidate: their searches share their work.
        let kl_terms = KlTerms::of(&self.controller);
        let mut searches = Searches::new(EtaSearch::new(model, &self.controller, &kl_terms)?);
        for epsilon in epsilons {
            match solve_within_bounds(&self.config, &mut searches, epsilon) {
                Ok(sol) if candidates.iter().any(|c| c.eta == sol.eta) => {}
                Ok(sol) => candidates.push(Candidate { controller: sol.controller, epsilon, eta: sol.eta, kl: sol.kl }),
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        if candidates.is_empty() {
            return Err(first_error.expect("no candidate means an error was recorded"));
        }
        Ok(candidates)
    }

    /// Takes the noise-free costs `(C', T+1)` of the first `C'` of [`Learner::candidates`] (a
    /// driver may stop early, e.g. once one reaches the goal) and completes the iteration.
    ///
    /// # Errors
    /// `Protocol` when nothing awaits evaluation, `Shape` for a wrong number of costs,
    /// `NonFinite` for NaN/Inf.
    /// `rollouts`: the evaluated rollouts' states `(C', T+1, n)` and tool points
    /// `(C', T+1, P, 3)`, required by the "task" model (the kept one anchors the next fit).
    pub fn evaluate(&mut self, costs: &[f64], count: usize, rollouts: Option<(&[f64], &[f64])>) -> Result<Update> {
        let Some(pending) = self.pending.take() else {
            return Err(CoreError::Protocol {
                message: "evaluate: no candidates await evaluation (call tell first)".into(),
            });
        };
        if let Err(e) = self.check_evaluation(&pending, costs, count, rollouts) {
            self.pending = Some(pending);
            return Err(e);
        }
        let width = self.config.horizon + 1;
        let weights = self.config.cost_weights();
        let samples = self.evaluated_samples(&pending, costs, count, rollouts);
        let totals: Vec<f64> = costs.chunks(width).map(|row| self.config.score.of(row, &weights)).collect();
        let (baseline, evaluated) = if pending.with_baseline {
            (totals[0], &totals[1..])
        } else {
            (self.baseline_cost.expect("baseline known when not evaluated"), &totals[..])
        };
        let best = evaluated
            .iter()
            .enumerate()
            .filter(|(_, &cost)| cost < baseline - self.config.margin)
            .min_by(|a, b| a.1.total_cmp(b.1));
        let epsilon_before = self.epsilon;
        // The controller of the rollout an accepted move starts from.
        let mut controller_before = None;
        // After the first iteration the baseline is unknown only when it was measured afresh
        // because the measurements are noisy (remeasure_baseline): the candidates' ranking is
        // then partly the noise's.
        let remeasured = pending.with_baseline && self.iteration > 0;
        let (accepted, eta, kl, kept_cost, message) = match best {
            Some((i, &cost)) => {
                let chosen = pending.candidates[i].clone();
                controller_before = Some(std::mem::replace(&mut self.controller, chosen.controller));
                self.epsilon = chosen.epsilon;
                if remeasured {
                    // Noisy scores often rank a small step first by chance: the bound shrinks
                    // by at most NOISY_SHRINK per accepted step.
                    self.epsilon = self.epsilon.max(NOISY_SHRINK * epsilon_before);
                }
                let what = if pending.is_secant_step() { "secant step" } else { "accepted" };
                let message =
                    format!("{what} epsilon {:.3e}: noise-free score {baseline:.6e} -> {cost:.6e}", chosen.epsilon);
                (true, chosen.eta, chosen.kl, cost, message)
            }
            None if pending.is_secant_step() => {
                // The corrected model misled the step: it says nothing of the step size.
                let message =
                    format!("secant step rejected (noise-free score {baseline:.6e} not beaten): a batch next");
                (false, self.eta.unwrap_or(0.0), 0.0, baseline, message)
            }
            None => {
                // Below the KL's rounding noise a smaller bound changes nothing. With noisy
                // scores a rejection is weak evidence against the step size: NOISY_SHRINK.
                let shrink = if remeasured { NOISY_SHRINK } else { 1.0 / 256.0 };
                self.epsilon = (self.epsilon * shrink).max(crate::eta::KL_NOISE);
                let message = format!(
                    "no candidate beats the noise-free score {baseline:.6e}: epsilon {epsilon_before:.3e} -> {:.3e}",
                    self.epsilon
                );
                (false, self.eta.unwrap_or(0.0), 0.0, baseline, message)
            }
        };
        if accepted {
            self.eta = Some(eta);
        }
        let kept_row = match best {
            Some((i, _)) => Some(i + pending.with_baseline as usize),
            None => pending.with_baseline.then_some(0),
        };
        // The next secant step: its model, epsilon and the shortfalls before it.
        let mut next_secant: Option<(SecantModel, f64, usize)> = None;
        if let (Some(task), Some(row), Some((states, points))) = (self.config.task_model(), kept_row, rollouts) {
            let reference = Reference::row(&self.config, task, row, states, points);
            if accepted {
                let reset = exploration::reset_for_task(
                    &self.config,
                    task,
                    &reference,
                    pending.point_noise,
                    pending.tool_gain,
                    &self.controller,
                )?;
                if let Some(reset) = reset {
                    self.controller = reset;
                }
                // The move starts at the current controller's rollout: measured now, or kept.
                let measured_now;
                let previous = if pending.with_baseline {
                    measured_now = Reference::row(&self.config, task, 0, states, points);
                    Some(&measured_now)
                } else {
                    self.reference.as_ref()
                };
                if let (Some(source), Some(previous), Some(before_controller)) =
                    (&pending.secant_model, previous, &controller_before)
                {
                    let (before, after) = (previous.final_distance(task), reference.final_distance(task));
                    // A step that shrinks the distance by less than SECANT_SHRINK falls short.
                    let short = pending.is_secant_step() && after > SECANT_SHRINK * before;
                    let shortfalls = if short { pending.secant_shortfalls + 1 } else { 0 };
                    // Noisy measurements too: where the noise dominates, the steps fall short
                    // and end here (the regression's residual, mostly the arm's curvature at
                    // the batch's scale, is no floor for them).
                    if shortfalls <= SECANT_SHORTFALLS {
                        let from = (previous, before_controller);
                        next_secant = source
                            .corrected(&self.config, task, from, (&reference, &self.controller), Anchor::To)
                            .map(|model| (model, self.epsilon, shortfalls));
                    }
                }
            }
            self.reference = Some(reference);
        } else if let (Some(task), true, Some((states, points)), Some(source), Some(current)) = (
            self.config.task_model(),
            pending.is_secant_step(),
            rollouts,
            &pending.secant_model,
            self.reference.as_ref(),
        ) {
            // A rejected secant step still measured the arm along its move: the model learns
            // it, stays where the arm is, and retries once at a smaller bound; not after
            // another shortfall (the model has then misled twice in a row).
            if pending.secant_shortfalls == 0 {
                let rejected = Reference::row(&self.config, task, 0, states, points);
                let tried = (&rejected, &pending.candidates[0].controller);
                next_secant = source
                    .corrected(&self.config, task, (current, &self.controller), tried, Anchor::From)
                    .map(|model| (model, SECANT_RETRY * self.epsilon, 1));
            }
        } else if accepted && self.config.task_model().is_none() {
            if let Some(floored) = exploration::floor_for_noise(&self.controller, pending.state_noise)? {
                self.controller = floored;
            }
        }
        self.baseline_cost = Some(kept_cost);
        for sample in samples {
            self.remember(sample);
        }
        // A secant step belongs to the iteration of the batch before it.
        if !pending.is_secant_step() {
            self.iteration += 1;
        }
        self.rollouts += pending.batch_size + count;
        if let Some((secant, next_epsilon, next_shortfalls)) = next_secant {
            // The next step, on the corrected model: one candidate at the current bound, or
            // the retry's (a model that yields none leaves the next iteration to a batch).
            if let Ok(candidates) = self.solve_candidates(&secant.model, vec![next_epsilon]) {
                self.pending = Some(Pending {
                    with_baseline: false,
                    candidates,
                    batch_cost: pending.batch_cost,
                    batch_size: 0,
                    cost_r2: Vec::new(),
                    point_noise: pending.point_noise,
                    state_noise: pending.state_noise,
                    tool_gain: pending.tool_gain,
                    secant_model: Some(secant),
                    secant_shortfalls: next_shortfalls,
                });
            }
        }
        Ok(Update {
            iteration: self.iteration,
            step_rule: StepRule::LineSearch,
            accepted: Some(accepted),
            epsilon: best.map_or(epsilon_before, |(i, _)| pending.candidates[i].epsilon),
            next_epsilon: self.epsilon,
            eta,
            kl,
            batch_cost: pending.batch_cost,
            noise_free_cost: Some(kept_cost),
            rollouts: pending.batch_size + count,
            candidate_epsilons: pending.candidates.iter().map(|c| c.epsilon).collect(),
            candidate_costs: evaluated.to_vec(),
            selected: kept_row,
            cost_r2: pending.cost_r2,
            message,
            failure: None,
        })
    }

    /// Whether the first `count` noise-free costs `(count, T+1)` suffice: all candidates are
    /// evaluated, or the score rose after an improvement. Along decreasing epsilons the score
    /// is unimodal in practice, so the remaining, smaller steps would not be chosen.
    pub fn evaluation_complete(&self, costs: &[f64], count: usize) -> Result<bool> {
        let Some(pending) = &self.pending else {
            return Err(CoreError::Protocol { message: "evaluation_complete: no candidates await evaluation".into() });
        };
        let width = self.config.horizon + 1;
        let weights = self.config.cost_weights();
        let total = pending.candidates.len() + pending.with_baseline as usize;
        if costs.len() != count * width || count > total {
            return Err(shape_error(
                "costs",
                format!("(C, T+1) with C <= {total}, T+1 = {width}"),
                format!("{} values for C = {count}", costs.len()),
            ));
        }
        check_finite("costs", costs)?;
        check_result("costs", costs.chunks(width).map(|row| self.config.score.of(row, &weights)))?;
        if count == total {
            return Ok(true);
        }
        let scores: Vec<f64> = costs.chunks(width).map(|row| self.config.score.of(row, &weights)).collect();
        let (baseline, evaluated) = match (pending.with_baseline, self.baseline_cost) {
            (true, _) if scores.is_empty() => return Ok(false),
            (true, _) => (scores[0], &scores[1..]),
            (false, Some(b)) => (b, &scores[..]),
            (false, None) => return Ok(false),
        };
        Ok(match evaluated {
            [.., before, last] => *before < baseline - self.config.margin && last >= before,
            _ => false,
        })
    }

    fn check_evaluation(
        &self,
        pending: &Pending,
        costs: &[f64],
        count: usize,
        rollouts: Option<(&[f64], &[f64])>,
    ) -> Result<()> {
        let width = self.config.horizon + 1;
        let weights = self.config.cost_weights();
        let total = pending.candidates.len() + pending.with_baseline as usize;
        let needed = 1 + pending.with_baseline as usize;
        if count < needed.min(total) || count > total || costs.len() != count * width {
            let expected = format!("(C, T+1) with {needed} <= C <= {total}, T+1 = {width}");
            return Err(shape_error("costs", expected, format!("{} values for C = {count}", costs.len())));
        }
        check_finite("costs", costs)?;
        check_result("costs", costs.chunks(width).map(|row| self.config.score.of(row, &weights)))?;
        if let Some(task) = self.config.task_model() {
            let Some((states, points)) = rollouts else {
                return Err(invalid(
                    "states",
                    "cost_model='task' needs the evaluated rollouts' states and tool points",
                ));
            };
            let n = self.state_dim();
            if states.len() != count * width * n {
                return Err(shape_error(
                    "states",
                    format!("(C, T+1, n) = ({count}, {width}, {n})"),
                    format!("{} values", states.len()),
                ));
            }
            if points.len() != count * width * task.targets.len() {
                let p = task.targets.len() / 3;
                return Err(shape_error(
                    "tool_points",
                    format!("(C, T+1, P, 3) = ({count}, {width}, {p}, 3)"),
                    format!("{} values", points.len()),
                ));
            }
            check_finite("states", states)?;
            check_finite("tool_points", points)?;
        }
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn finish_step(
        &mut self,
        sol: Solution,
        accepted: bool,
        epsilon: f64,
        batch_cost: f64,
        rollouts: usize,
        cost_r2: Vec<f64>,
        message: String,
    ) -> Update {
        self.controller = sol.controller;
        self.eta = Some(sol.eta);
        self.iteration += 1;
        self.rollouts += rollouts;
        Update {
            iteration: self.iteration,
            step_rule: self.config.step_rule,
            accepted: Some(accepted),
            epsilon,
            next_epsilon: self.epsilon,
            eta: sol.eta,
            kl: sol.kl,
            batch_cost,
            noise_free_cost: None,
            rollouts,
            candidate_epsilons: Vec::new(),
            candidate_costs: Vec::new(),
            selected: None,
            cost_r2,
            message,
            failure: None,
        }
    }
}

/// Accessors, and the state as JSON.
impl Learner {
    pub fn config(&self) -> &Config {
        &self.config
    }
    /// Declares the measurements noisy (or exact): a recommended batch size follows
    /// ([`Config::set_noisy_measurements`]); the next batch has the new size.
    pub fn set_noisy_measurements(&mut self, noisy: bool) {
        self.config.set_noisy_measurements(noisy);
    }
    /// The current controller, without the envelope (see [`Learner::rollout_controller`]).
    pub fn controller(&self) -> &LinearGaussian {
        &self.controller
    }
    /// The current KL bound.
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }
    /// Eta of the last step taken (`None` before the first).
    pub fn eta(&self) -> Option<f64> {
        self.eta
    }
    pub fn iteration(&self) -> usize {
        self.iteration
    }
    /// Noise-free score of the current controller (line search), once measured.
    /// Rollouts told so far: every batch and every noise-free evaluation.
    pub fn rollouts(&self) -> usize {
        self.rollouts
    }
    pub fn baseline_cost(&self) -> Option<f64> {
        self.baseline_cost
    }
    /// Noise-free rollout of the current controller ("task" model with the line search).
    pub fn reference(&self) -> Option<&Reference> {
        self.reference.as_ref()
    }
    /// Steps in a row that failed on their batch's numbers (0 after a step that did not).
    pub fn failed_steps(&self) -> usize {
        self.failed_steps
    }
    /// Whether line search candidates await [`Learner::evaluate`].
    pub fn awaits_evaluation(&self) -> bool {
        self.pending.is_some()
    }

    /// Drops a pending secant step (for a driver that stops, e.g. at the goal); candidates of a
    /// batch stay. Whether one was dropped.
    pub fn end_secant_steps(&mut self) -> bool {
        let secant = self.pending.as_ref().is_some_and(Pending::is_secant_step);
        if secant {
            self.pending = None;
        }
        secant
    }

    /// Begins anew with `seed`: the initial controller at `u0`, epsilon at `epsilon_ini`, no
    /// step taken and no sample kept, as a new learner of the same configuration; pending
    /// candidates are dropped. The rollouts told so far still count ([`Learner::rollouts`]).
    /// For a driver that abandons a run stalled in a local minimum (a path that drove a joint
    /// to its limit): another seed explores another first batch and takes another path.
    ///
    /// # Errors
    /// None in practice (the configuration was checked when the learner was made).
    pub fn restart(&mut self, seed: u64) -> Result<()> {
        let mut config = self.config.clone();
        config.seed = seed;
        let rollouts = self.rollouts;
        *self = Self::new(config)?;
        self.rollouts = rollouts;
        Ok(())
    }

    /// Forgets the noise-free score of the current controller, so that the next line search
    /// measures it again (its first candidate is then the current controller). On noisy
    /// measurements the kept score is the one that won a comparison, so it is lucky more often
    /// than not; without a fresh one later candidates are measured against luck.
    ///
    /// # Errors
    /// `Protocol` while candidates await evaluation.
    pub fn remeasure_baseline(&mut self) -> Result<()> {
        if self.pending.is_some() {
            return Err(CoreError::Protocol {
                message: "remeasure_baseline: the line search candidates await evaluate(costs) first".into(),
            });
        }
        self.baseline_cost = None;
        Ok(())
    }

    /// Sets the action units (`None`: 1 each) of a learner that has taken no step yet: its
    /// initial controller explores with `cov_ini` times their squares.
    ///
    /// # Errors
    /// `Protocol` after the first `tell`, `Invalid` for units that are not `m` positive numbers.
    pub fn set_action_unit(&mut self, unit: Option<Vec<f64>>) -> Result<()> {
        self.before_first_step("action_unit")?;
        let mut config = self.config.clone();
        config.action_unit = unit;
        config.validate()?;
        self.controller = initial_controller(&config)?;
        self.config = config;
        Ok(())
    }

    /// Sets the objective over the horizon of a learner that has taken no step yet; the line
    /// search's score follows it (the final cost for [`HorizonCost::Final`], else the weighted
    /// total).
    ///
    /// # Errors
    /// `Protocol` after the first `tell`, `Invalid` for weights that are not `T+1` numbers
    /// `>= 0` with some positive after `t = 0`.
    pub fn set_horizon_cost(&mut self, horizon_cost: HorizonCost) -> Result<()> {
        self.before_first_step("horizon_cost")?;
        let mut config = self.config.clone();
        config.score = Score::following(&horizon_cost);
        config.horizon_cost = horizon_cost;
        config.validate()?;
        self.config = config;
        Ok(())
    }

    fn before_first_step(&self, what: &str) -> Result<()> {
        if self.iteration > 0 || self.pending.is_some() {
            return Err(CoreError::Protocol {
                message: format!("{what}: can be changed only before the first tell (the learner has taken steps)"),
            });
        }
        Ok(())
    }

    /// Replaces the action bounds (`None`: no bounds of their own).
    ///
    /// # Errors
    /// `Invalid` for bounds of the wrong size, non-finite or inverted with the margin.
    pub fn set_bounds(&mut self, bounds: Option<(Vec<f64>, Vec<f64>)>) -> Result<()> {
        let mut config = self.config.clone();
        config.bounds = bounds;
        config.validate()?;
        self.config = config;
        Ok(())
    }

    /// The whole state as a JSON document (`{"version": 2, "config": ..., ...}`), exact: read
    /// back by [`Learner::from_json`] it continues bit for bit.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a learner's state is plain numbers and strings")
    }

    /// A learner from [`Learner::to_json`]'s document.
    ///
    /// # Errors
    /// `Invalid` (argument `state`) for a document that is not a learner state of this
    /// version, or whose fields are out of range or disagree with each other.
    pub fn from_json(json: &str) -> Result<Self> {
        serde_json::from_str(json).map_err(|e| invalid("state", e.to_string()))
    }

    /// The checks of a state read back: the configuration, the controllers' sizes, and every
    /// number in its range.
    fn validate_state(&self) -> Result<()> {
        self.config.validate()?;
        let config = &self.config;
        let shape = (config.horizon, config.u0.len(), config.x0.len());
        let check_shape = |name: &str, got: (usize, usize, usize)| {
            if got != shape {
                return Err(shape_error(
                    name,
                    format!("(T, m, n) = {shape:?} like the configuration"),
                    format!("{got:?}"),
                ));
            }
            Ok(())
        };
        let check_controller =
            |name: &str, c: &LinearGaussian| check_shape(name, (c.horizon(), c.action_dim(), c.state_dim()));
        let check_model = |name: &str, m: &LocalModel| check_shape(name, (m.horizon(), m.action_dim(), m.state_dim()));
        check_controller("controller", &self.controller)?;
        if !reuse::fits(&self.past, self.memory_capacity()) {
            let capacity = self.memory_capacity();
            return Err(invalid("past", format!("expected at most {capacity} past samples (or a single batch)")));
        }
        let point_width = config.task_model().map_or(0, |t| t.targets.len());
        for batch in &self.past {
            batch.check(config.horizon, config.x0.len(), config.u0.len(), point_width)?;
        }
        if self.controller.envelope.is_some() {
            return Err(invalid("controller", "the stored controller carries no envelope (the configuration does)"));
        }
        check_positive("epsilon", self.epsilon)?;
        if let Some(eta) = self.eta {
            check_positive("eta", eta)?;
        }
        if let Some(cost) = self.baseline_cost {
            check_finite("baseline_cost", &[cost])?;
        }
        if let Some(a) = &self.accepted {
            check_model("accepted.model", &a.model)?;
            check_controller("accepted.sampler", &a.sampler)?;
            check_finite("accepted", &[a.batch_cost, a.step_kl])?;
        }
        if let Some(g) = &self.gps {
            check_model("gps.model", &g.model)?;
            check_controller("gps.sampler", &g.sampler)?;
            check_controller("gps.proposed", &g.proposed)?;
            check_finite("gps.batch_cost", &[g.batch_cost])?;
        }
        if let Some(p) = &self.pending {
            if p.candidates.is_empty() {
                return Err(invalid("pending", "expected at least one candidate"));
            }
            for c in &p.candidates {
                check_controller("pending.candidates", &c.controller)?;
                check_positive("pending.candidates.epsilon", c.epsilon)?;
                check_positive("pending.candidates.eta", c.eta)?;
                check_finite("pending.candidates.kl", &[c.kl])?;
            }
            check_finite("pending.batch_cost", &[p.batch_cost])?;
            check_finite("pending.cost_r2", &p.cost_r2)?;
            match (&p.secant_model, config.task_model()) {
                (Some(secant), Some(task)) => {
                    check_model("pending.secant_model.model", &secant.model)?;
                    let (rows, cols) = (task.targets.len(), self.state_dim());
                    if secant.jacobians.len() != config.horizon
                        || secant
                            .jacobians
                            .iter()
                            .any(|j| j.shape() != (rows, cols) || j.iter().any(|v| !v.is_finite()))
                    {
                        return Err(invalid(
                            "pending.secant_model.jacobians",
                            format!("expected {} finite ({rows}, {cols}) matrices", config.horizon),
                        ));
                    }
                }
                (Some(_), None) => {
                    return Err(invalid("pending.secant_model", "only the 'task' cost model takes secant steps"));
                }
                (None, _) if p.is_secant_step() => {
                    return Err(invalid("pending", "a secant step (batch_size 0) needs its model"));
                }
                (None, _) => {}
            }
            if !p.with_baseline && self.baseline_cost.is_none() {
                return Err(invalid("pending", "candidates without a baseline need a known baseline_cost"));
            }
        }
        match (&self.reference, config.task_model()) {
            (Some(r), Some(task)) => r.validate(config, task),
            (Some(_), None) => Err(invalid("reference", "only the 'task' cost model keeps a reference rollout")),
            (None, _) => Ok(()),
        }
    }
}

/// The serialised form: the version, then the fields.
#[derive(Serialize)]
struct Versioned<'a> {
    version: u32,
    #[serde(flatten)]
    learner: Fields<'a>,
}

/// The derived (remote) serialisation of the fields, as a `Serialize` value for `flatten`.
struct Fields<'a>(&'a Learner);

impl Serialize for Fields<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        Learner::serialize(self.0, s)
    }
}

impl Serialize for Learner {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        Versioned { version: STATE_VERSION, learner: Fields(self) }.serialize(s)
    }
}

impl<'de> Deserialize<'de> for Learner {
    /// Reads a state of version [`STATE_VERSION`] and checks it.
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let mut document = serde_json::Map::deserialize(d)?;
        let version = document.remove("version").and_then(|v| v.as_u64());
        if !version.is_some_and(|v| (1..=u64::from(STATE_VERSION)).contains(&v)) {
            let found = version.map_or("none".to_string(), |v| v.to_string());
            return Err(D::Error::custom(format!(
                "version {found} is not supported (this ilqg_rs reads versions 1 to {STATE_VERSION})"
            )));
        }
        let learner = Learner::deserialize(serde_json::Value::Object(document)).map_err(D::Error::custom)?;
        learner.validate_state().map_err(D::Error::custom)?;
        Ok(learner)
    }
}

/// SplitMix64 of `(seed, index)`: independent streams for each noise draw.
/// The method's initial controller: `K = 0`, `k = u0`, `S = cov_ini U^2` (`U` the action units).
fn initial_controller(config: &Config) -> Result<LinearGaussian> {
    let variances =
        DVector::from_iterator(config.u0.len(), config.action_units().iter().map(|u| config.cov_ini * u * u));
    LinearGaussian::initial_diagonal(config.horizon, config.x0.len(), &config.u0, &variances)
}

/// Whether an error of a step is a failure of the method on a batch it accepted (the eta search,
/// a covariance that is not positive definite, a fit short of samples), which rejects the
/// iteration, rather than a batch that cannot be one (no exploration, values that overflow)
/// or misuse, which the caller must hear of, the learner unchanged.
fn is_step_failure(error: &CoreError) -> bool {
    matches!(
        error,
        CoreError::NotPositiveDefinite { .. }
            | CoreError::EtaSearch { .. }
            | CoreError::BadCovariance { .. }
            | CoreError::TooFewSamples { .. }
    )
}

fn mix(seed: u64, index: u64) -> u64 {
    let mut z = seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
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
            SafetyEnvelope::new(vec![-1.0; 2], vec![1.0; 2], Some(vec![0.5; 2]), None, None, EnvelopeMode::Clip)
                .unwrap();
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
        wrong.envelope =
            Some(SafetyEnvelope::new(vec![-1.0], vec![1.0], None, None, None, EnvelopeMode::Clip).unwrap());
        assert!(matches!(Learner::new(wrong), Err(CoreError::Invalid { .. })));
    }
}
