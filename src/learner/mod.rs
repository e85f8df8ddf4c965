//! The learning iteration as a state machine that sees only arrays, never an environment.
//!
//! Its rooms, one job each: [`config`] (the fixed settings, their defaults and checks),
//! [`defaults`] (the one table of the settings' fixed defaults), `fitting` (the batch's fits,
//! with the reused samples, and the step on a fitted model), `bounded` (the KL-bounded step
//! with the mean commands kept inside their box), `objective` (the costs of the horizon's steps
//! weighed into one objective), `rules` (the step rules that step from every batch, `Paper` and
//! `Gps`, and a failed step), `line_search` (the `LineSearch` rule's candidates and their
//! evaluation), `secant` (the task model's steps between batches, and when to take them),
//! `exploration` (the exploration's reset and floor after a step), [`reuse`] (past samples in
//! the fits, and the learner's memory of them), `task` (the "task" cost model's reference
//! rollout), `state` (the saved state: JSON, versioned, checked when read back), `step_rule`
//! (the rules' names) and this file (the learner, its `tell` and `observe`, its accessors and
//! the changes a driver makes between steps).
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
use serde::{Deserialize, Serialize};

use crate::batch::Batch;
use crate::controller::LinearGaussian;
use crate::error::{invalid, shape_error, CoreError, Result};
use crate::regression::CostModel;
use crate::validate::{check_finite, check_magnitude, check_size};

mod bounded;
pub mod config;
pub mod defaults;
mod exploration;
mod fitting;
mod line_search;
mod objective;
pub mod reuse;
mod rules;
mod secant;
mod state;
mod step_rule;
mod task;
#[cfg(test)]
mod tests;

pub use config::{
    minimum_batch, random_seed, recommended, recommended_batch, Config, HorizonCost, Recommended, Score, StepRule,
    TaskConfig, SEARCH_FACTORS,
};
use line_search::Pending;
pub use line_search::NOISY_SHRINK;
use reuse::PastBatch;
use rules::{is_step_failure, Accepted, GpsMemory};
pub use secant::{SECANT_RETRY, SECANT_SHORTFALLS, SECANT_SHRINK};
pub use state::STATE_VERSION;
pub use task::Reference;

/// A driver ends a run after this many steps in a row that failed on their batch's numbers
/// ([`Learner::failed_steps`]): new batches did not mend the fits.
pub const MAX_FAILED_STEPS: usize = 3;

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
}

/// Accessors, and the changes a driver may make between steps.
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
    /// Rollouts told so far: every batch and every noise-free evaluation.
    pub fn rollouts(&self) -> usize {
        self.rollouts
    }
    /// Noise-free score of the current controller (line search), once measured.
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

    /// Sets whether the controllers of a learner that has taken no step yet keep their feedback
    /// gains (`None`: not given, they do).
    ///
    /// # Errors
    /// `Protocol` after the first `tell`.
    pub fn set_feedback(&mut self, feedback: Option<bool>) -> Result<()> {
        self.before_first_step("feedback")?;
        self.config.feedback = feedback;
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
}

/// The method's initial controller: `K = 0`, `k = u0`, `S = cov_ini U^2` (`U` the action units).
fn initial_controller(config: &Config) -> Result<LinearGaussian> {
    let variances =
        DVector::from_iterator(config.u0.len(), config.action_units().iter().map(|u| config.cov_ini * u * u));
    LinearGaussian::initial_diagonal(config.horizon, config.x0.len(), &config.u0, &variances)
}

/// SplitMix64 of `(seed, index)`: independent streams for each noise draw.
fn mix(seed: u64, index: u64) -> u64 {
    let mut z = seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
