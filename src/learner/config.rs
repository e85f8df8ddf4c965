//! The fixed settings of a learner, their defaults and their checks.
//!
//! The defaults are decided here, for every caller (the Python binding only passes on what a
//! user gave): the fixed ones from the table of `defaults`, `u0 = x0` ("no move"), the horizon,
//! the batch size and the line search of each cost model as measured on the iiwa, and the mean
//! commands kept inside the envelope's limits when an envelope is given and no bounds are.

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use super::defaults;
pub use super::step_rule::StepRule;
use crate::envelope::SafetyEnvelope;
use crate::error::{invalid, Result};
use crate::regression::CostModel;
use crate::serialize;
use crate::validate::{check_finite, check_non_negative, check_positive, check_size};

/// How the line search scores a noise-free rollout's costs `(T+1,)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Score {
    /// The final cost `c_T`: the goal is the final position (measured: fewer iterations).
    Final,
    /// The trajectory cost `sum_t c_t`.
    Total,
}

impl Score {
    /// # Errors
    /// `Invalid` for an unknown name.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "final" => Ok(Score::Final),
            "total" => Ok(Score::Total),
            other => Err(invalid("score", format!("expected 'final' or 'total', got '{other}'"))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Score::Final => "final",
            Score::Total => "total",
        }
    }
    /// The score that follows an objective: the final cost for [`HorizonCost::Final`], else
    /// the weighted total.
    pub fn following(horizon_cost: &HorizonCost) -> Self {
        if *horizon_cost == HorizonCost::Final {
            Score::Final
        } else {
            Score::Total
        }
    }

    /// The score of one rollout's costs `c_0..c_T` under the objective's `weights` `(T+1,)`.
    pub(crate) fn of(self, costs: &[f64], weights: &[f64]) -> f64 {
        match self {
            Score::Final => costs[costs.len() - 1],
            Score::Total => costs.iter().zip(weights).map(|(c, w)| c * w).sum(),
        }
    }
}

/// How the measured costs `c_0..c_T` of a rollout make the objective `sum_t w_t c_t` that the
/// fits model, the LQR step minimises and the line search scores (with [`Score::Total`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HorizonCost {
    /// Only the end of the horizon counts (`w_T = 1`, the others 0): what success is judged by.
    Final,
    /// Every step counts alike (`w_t = 1`), the iLQG objective of the paper.
    Sum,
    /// Weights of the user's, `T+1` numbers `>= 0`, some positive after `t = 0` (`c_0` is the
    /// fixed start's: its weight changes nothing).
    Weights(Vec<f64>),
}

impl HorizonCost {
    /// # Errors
    /// `Invalid` for an unknown name.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "final" => Ok(HorizonCost::Final),
            "sum" => Ok(HorizonCost::Sum),
            other => Err(invalid("horizon_cost", format!("expected 'final', 'sum' or T+1 weights, got '{other}'"))),
        }
    }

    /// States written before the setting existed minimised the sum.
    fn legacy() -> Self {
        HorizonCost::Sum
    }

    /// The weights `w_0..w_T` for a horizon `T`.
    pub fn weights(&self, horizon: usize) -> Vec<f64> {
        match self {
            HorizonCost::Final => (0..=horizon).map(|t| if t == horizon { 1.0 } else { 0.0 }).collect(),
            HorizonCost::Sum => vec![1.0; horizon + 1],
            HorizonCost::Weights(w) => w.clone(),
        }
    }

    fn validate(&self, horizon: usize) -> Result<()> {
        let HorizonCost::Weights(w) = self else { return Ok(()) };
        if w.len() != horizon + 1 {
            return Err(invalid(
                "horizon_cost",
                format!("expected T+1 = {} weights (one per measured cost c_0..c_T), got {}", horizon + 1, w.len()),
            ));
        }
        if w.iter().any(|v| !(v.is_finite() && *v >= 0.0)) || !w[1..].iter().any(|v| *v > 0.0) {
            return Err(invalid(
                "horizon_cost",
                "expected finite weights >= 0, some positive after t = 0 (c_0 is the fixed start's)",
            ));
        }
        Ok(())
    }
}

/// What the "task" cost model knows of the task: targets and the distance cost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    /// `(P, 3)` target points, C-order.
    pub targets: Vec<f64>,
    /// `l(s) = s + v log(s + alpha)`.
    pub v: f64,
    pub alpha: f64,
    /// Exploration reset after each accepted line search step:
    /// `S = cov_ini min(1, d / exploration_distance)^2 I`, `d` the noise-free distance (the
    /// maximum-entropy covariance collapses along the task directions and the runs stall).
    /// Zero disables the reset.
    pub exploration_distance: f64,
}

impl TaskConfig {
    /// The task of `targets` `(P, 3)` with the paper's distance cost and a reset at 100 mm.
    pub fn new(targets: Vec<f64>) -> Self {
        Self { targets, v: defaults::V, alpha: defaults::ALPHA, exploration_distance: defaults::EXPLORATION_DISTANCE }
    }

    /// The number of target points `P`.
    pub fn n_points(&self) -> usize {
        self.targets.len() / 3
    }

    fn validate(&self) -> Result<()> {
        if self.targets.is_empty() || !self.targets.len().is_multiple_of(3) {
            return Err(invalid(
                "targets",
                format!("expected (P, 3) target points, got {} numbers", self.targets.len()),
            ));
        }
        check_finite("targets", &self.targets)?;
        check_non_negative("v", self.v)?;
        check_positive("alpha", self.alpha)?;
        check_non_negative("exploration_distance", self.exploration_distance)
    }
}

/// The default line search epsilons: `eps, eps/4, eps/16, eps/64` (measured on the iiwa: the
/// fourth candidate is rarely rolled out, the early stop sees the score rise first, and it
/// saves an iteration in the worst seeds).
pub const SEARCH_FACTORS: [f64; 4] = [1.0, 0.25, 0.0625, 0.015625];

/// The recommended settings of a cost model (measured on the iiwa, 20 seeds, README); the
/// batch sizes follow the problem's sizes ([`recommended_batch`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Recommended {
    pub horizon: usize,
    pub search_factors: Vec<f64>,
    pub search_grow: f64,
    /// The sample-reuse strength (0: off).
    pub reuse: f64,
    /// Secant steps between batches (the "task" model only).
    pub secant: bool,
}

/// The scalar fits do best at T = 3; the task model at T = 1, with two candidates and fast
/// regrowth of epsilon (each evaluation is a rollout, a quarter of its budget per iteration).
/// Sample reuse is on for the task model and off for the scalar fits (their quadratic cost fit,
/// from samples of other iterations, missed the tolerance more often).
pub fn recommended(cost_model: CostModel) -> Recommended {
    match cost_model {
        CostModel::State | CostModel::StateAction => Recommended {
            horizon: 3,
            search_factors: SEARCH_FACTORS.to_vec(),
            search_grow: 4.0,
            reuse: 0.0,
            secant: false,
        },
        CostModel::Task => {
            Recommended { horizon: 1, search_factors: vec![1.0, 0.25], search_grow: 8.0, reuse: 1.0, secant: true }
        }
    }
}

/// The fewest samples the fits of a cost model are determined by, for `n` states, `m` actions
/// and a horizon `T`: the dynamics regression of `x_{t+1}` on `[x_t; u_t; 1]` (at `t = 0` the
/// start is fixed, so only `u_0` varies) and the cost model's own regression, the quadratic
/// in `x` (1 + n + n(n+1)/2 parameters) or the tool points' linear one in `x` (n + 1).
/// "state_action" chooses the ridge of its quadratic in `[x; u]` by cross-validation, which
/// also serves a batch smaller than its parameters: only the dynamics bound it.
pub fn minimum_batch(cost_model: CostModel, n: usize, m: usize, horizon: usize) -> usize {
    let dynamics = if horizon > 1 { n + m + 1 } else { m + 1 };
    let cost = match cost_model {
        CostModel::State => quadratic_parameters(n),
        CostModel::StateAction => 0,
        CostModel::Task => n + 1,
    };
    dynamics.max(cost)
}

/// The parameters of a quadratic in `k` variables: `1 + k + k(k+1)/2`.
fn quadratic_parameters(k: usize) -> usize {
    1 + k + k * (k + 1) / 2
}

/// The recommended batch size: the fits' parameters and, for the scalar fits, a few degrees of
/// freedom more (the "state" model's 36 parameters for the iiwa's 7 joints: N = 40;
/// "state_action" counts its quadratic in `[x; u]`, 120 parameters there). Measured on the iiwa:
/// with sample reuse the task model's fit has the current controller's noise-free rollout as
/// one more sample, so its minimum of 8 leaves a batch of 7 new rollouts and needs no spare
/// degree of freedom on exact measurements (9 took 2 rollouts more in the median over 200
/// seeds of S and R); noisy measurements take one more (8 and 10 had worse worst cases). On
/// noisy measurements the scalar fits take 5/3 of their parameters (60 for 36): with 4 degrees
/// of freedom left near the target the fit follows the noise of the measured costs.
pub fn recommended_batch(cost_model: CostModel, n: usize, m: usize, horizon: usize, noisy: bool) -> usize {
    let mut minimum = minimum_batch(cost_model, n, m, horizon);
    if cost_model == CostModel::StateAction {
        minimum = minimum.max(quadratic_parameters(n + m));
    }
    match (cost_model, noisy) {
        (CostModel::Task, false) => minimum,
        (CostModel::Task, true) => minimum + 1,
        (_, false) => minimum + 4,
        (_, true) => (5 * minimum).div_ceil(3),
    }
}

/// A seed for the noise stream from the clock and the process's hash keys, for a learner
/// whose user gave none (the learner keeps it, so the run can be repeated).
pub fn random_seed() -> u64 {
    use std::collections::hash_map::RandomState;
    use std::hash::{BuildHasher, Hasher};
    let mut h = RandomState::new().build_hasher();
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos()));
    h.finish()
}

/// The smallest `cov_ini`: the precision of the exploration, down to the task model's reset to
/// `1e-12 cov_ini`, stays finite in float64 (checked where that floor is, in `exploration`).
pub(super) const MIN_COV_INI: f64 = 1e-290;

/// The fixed settings of a learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(with = "serialize::vector")]
    pub x0: DVector<f64>,
    #[serde(with = "serialize::vector")]
    pub u0: DVector<f64>,
    pub horizon: usize,
    pub n_samples: usize,
    pub cov_ini: f64,
    pub epsilon_ini: f64,
    pub step_rule: StepRule,
    pub cost_model: CostModel,
    pub ridge: f64,
    pub psd: bool,
    /// Line search: a candidate must beat the current noise-free score by more than this.
    pub margin: f64,
    /// Line search: candidate epsilons as multiples of the current epsilon.
    #[serde(rename = "line_search_factors")]
    pub search_factors: Vec<f64>,
    /// Line search: an extra candidate `min(grow eps, epsilon_ini)` first while `eps < epsilon_ini`
    /// (1 = none).
    #[serde(rename = "line_search_grow")]
    pub search_grow: f64,
    /// Line search: what a noise-free rollout is scored by.
    pub score: Score,
    /// The objective over the horizon: which measured costs count, and how much.
    #[serde(default = "HorizonCost::legacy")]
    pub horizon_cost: HorizonCost,
    /// The unit of each action `(m,)` in which `cov_ini` (a variance), `bound_margin` and
    /// `reuse_width` are given; `None`: 1 for every action (a degree for the iiwa's joints).
    #[serde(default)]
    pub action_unit: Option<Vec<f64>>,
    /// Whether the controllers keep the LQR's feedback gains (`Some(true)`, and `None`: not
    /// given) or only its commands along the model's mean trajectory, as open-loop offsets
    /// (`Some(false)`): where the action is not the next state (torques), gains fitted from
    /// noise-free exploration are unconstrained where the batch did not go, drive the actions
    /// to their limits and leave the linear model.
    #[serde(default)]
    pub feedback: Option<bool>,
    /// The task of the "task" cost model (required for it, ignored otherwise).
    pub task: Option<TaskConfig>,
    /// Action bounds `(low, high)`, each `(m,)`: every new controller's mean actions along the
    /// model's mean trajectory are kept `bound_margin` inside them (a joint driven to its limit
    /// stops answering, and the regressions then see no effect of it). Serialised as `(m, 2)`
    /// rows `[low, high]`, like the joint limits of an environment.
    #[serde(with = "serialize::bounds")]
    pub bounds: Option<(Vec<f64>, Vec<f64>)>,
    pub bound_margin: f64,
    /// The safety envelope carried by every controller handed out
    /// ([`super::Learner::rollout_controller`], [`super::Learner::candidates`]); with a
    /// `max_step`, `m = n`.
    pub envelope: Option<SafetyEnvelope>,
    pub seed: u64,
    /// Sample reuse (see `reuse`): the weight in the regressions of a past sample that the
    /// current controller could have drawn; 0 turns it off (as in states written before it).
    #[serde(default)]
    pub reuse: f64,
    /// Sample reuse: the kernel's width in action units (the distance over which the model
    /// stays linear).
    #[serde(default = "default_reuse_width")]
    pub reuse_width: f64,
    /// Sample reuse: the fewest new samples per batch, whatever the weight of the past (and
    /// at most `n_samples`).
    #[serde(default = "default_min_samples")]
    pub min_samples: usize,
    /// Whether the measurements are noisy (`ilqg_rs.learn` says so for an environment that
    /// does not declare exact ones); with `n_samples_recommended`, it picks the batch size.
    #[serde(default)]
    pub noisy_measurements: bool,
    /// Whether `n_samples` is the cost model's recommendation (for the measurements) rather
    /// than a size of the user's; states written before it keep their size.
    #[serde(default)]
    pub n_samples_recommended: bool,
    /// The "task" model with the line search: after an accepted step, steps on the model
    /// corrected along the move, one noise-free rollout each, before the next batch (off in
    /// states written before it).
    #[serde(default)]
    pub secant: bool,
}

pub use super::defaults::{MIN_SAMPLES, REUSE_WIDTH};

fn default_reuse_width() -> f64 {
    REUSE_WIDTH
}

fn default_min_samples() -> usize {
    MIN_SAMPLES
}

impl Config {
    /// The method's defaults for the start state `x0` and a cost model: `u0 = x0`, the cost
    /// model's [`recommended`] horizon, batch size and line search, `cov_ini = 1`,
    /// `epsilon = 1e4`, the line search rule, a relative ridge of `1e-6`, the PSD projection,
    /// no margin, the final cost as the objective and the score, no task, bounds or envelope,
    /// unit actions, a 1-unit bound margin and seed 0.
    pub fn new(x0: DVector<f64>, cost_model: CostModel) -> Self {
        let defaults = recommended(cost_model);
        let n = x0.len();
        Self {
            u0: x0.clone(),
            x0,
            horizon: defaults.horizon,
            n_samples: recommended_batch(cost_model, n, n, defaults.horizon, false),
            cov_ini: defaults::COV_INI,
            epsilon_ini: defaults::EPSILON,
            step_rule: defaults::STEP_RULE,
            cost_model,
            ridge: defaults::RIDGE,
            psd: defaults::PSD,
            margin: defaults::MARGIN,
            search_factors: defaults.search_factors,
            search_grow: defaults.search_grow,
            score: Score::Final,
            horizon_cost: HorizonCost::Final,
            action_unit: None,
            feedback: None,
            task: None,
            bounds: None,
            bound_margin: defaults::BOUND_MARGIN,
            envelope: None,
            seed: 0,
            reuse: defaults.reuse,
            reuse_width: defaults::REUSE_WIDTH,
            min_samples: defaults::MIN_SAMPLES,
            noisy_measurements: defaults::NOISY_MEASUREMENTS,
            n_samples_recommended: true,
            secant: defaults.secant,
        }
    }

    /// A batch size of the user's: kept whatever the measurements.
    pub fn with_n_samples(mut self, n_samples: usize) -> Self {
        self.n_samples = n_samples;
        self.n_samples_recommended = false;
        self
    }

    /// Declares the measurements noisy (or exact); a recommended batch size follows them.
    pub fn set_noisy_measurements(&mut self, noisy: bool) {
        self.noisy_measurements = noisy;
        self.resize_recommended_batch();
    }

    /// A recommended batch size follows the problem's sizes and the measurements (call after
    /// changing `x0`, `u0`, the horizon or the cost model).
    pub fn resize_recommended_batch(&mut self) {
        if self.n_samples_recommended {
            let (n, m) = (self.x0.len(), self.u0.len());
            self.n_samples = recommended_batch(self.cost_model, n, m, self.horizon, self.noisy_measurements);
        }
    }

    /// Whether the controllers keep their feedback gains (see `feedback`; true unless told not).
    pub fn keeps_feedback(&self) -> bool {
        self.feedback.unwrap_or(true)
    }

    /// The unit of each action `(m,)` (see `action_unit`).
    pub fn action_units(&self) -> Vec<f64> {
        self.action_unit.clone().unwrap_or_else(|| vec![1.0; self.u0.len()])
    }

    /// The objective's weights `w_0..w_T` of the measured costs.
    pub fn cost_weights(&self) -> Vec<f64> {
        self.horizon_cost.weights(self.horizon)
    }

    /// Carries `envelope`; without bounds of their own, the mean commands then stay inside the
    /// envelope's limits too.
    pub fn with_envelope(mut self, envelope: SafetyEnvelope) -> Self {
        if self.bounds.is_none() {
            self.bounds = Some((envelope.low().to_vec(), envelope.high().to_vec()));
        }
        self.envelope = Some(envelope);
        self
    }

    /// # Errors
    /// `Invalid` for out-of-range settings.
    pub fn validate(&self) -> Result<()> {
        check_finite("x0", self.x0.as_slice())?;
        check_finite("u0", self.u0.as_slice())?;
        if self.x0.is_empty() {
            return Err(invalid("x0", "expected at least one state dimension, got none"));
        }
        if self.u0.is_empty() {
            return Err(invalid("u0", "expected at least one action dimension, got none"));
        }
        if self.horizon == 0 {
            return Err(invalid("horizon", "expected T >= 1"));
        }
        if self.n_samples < 2 {
            return Err(invalid("n_samples", format!("expected at least 2, got {}", self.n_samples)));
        }
        // Sizes from arguments, checked before the controller and the noise are allocated.
        let (n, m) = (self.x0.len(), self.u0.len());
        check_size("horizon", &[self.horizon, m * (n + 3 * m + 1) + 1])?;
        check_size("n_samples", &[self.n_samples, self.horizon, m])?;
        let minimum = minimum_batch(self.cost_model, n, m, self.horizon);
        if self.n_samples < minimum {
            return Err(invalid(
                "n_samples",
                format!(
                    "the '{}' model's fits for n = {n} states and m = {m} actions need at least {minimum} samples \
                     per batch, got {} (leave n_samples=None for the recommended {})",
                    self.cost_model.name(),
                    self.n_samples,
                    recommended_batch(self.cost_model, n, m, self.horizon, self.noisy_measurements)
                ),
            ));
        }
        self.horizon_cost.validate(self.horizon)?;
        if let Some(unit) = &self.action_unit {
            if unit.len() != m || unit.iter().any(|u| !(u.is_finite() && *u > 0.0)) {
                return Err(invalid(
                    "action_unit",
                    format!("expected {m} finite units > 0 (one per action), got {unit:?}"),
                ));
            }
        }
        check_positive("cov_ini", self.cov_ini)?;
        if self.cov_ini < MIN_COV_INI {
            return Err(invalid(
                "cov_ini",
                format!("expected at least {MIN_COV_INI:e} (its inverse must stay finite), got {:e}", self.cov_ini),
            ));
        }
        check_positive("epsilon", self.epsilon_ini)?;
        check_non_negative("ridge", self.ridge)?;
        if self.search_factors.is_empty() || self.search_factors.iter().any(|f| !(f.is_finite() && *f > 0.0)) {
            return Err(invalid("line_search_factors", "expected one or more positive finite factors"));
        }
        if !(self.search_grow.is_finite() && self.search_grow >= 1.0) {
            return Err(invalid(
                "line_search_grow",
                format!("expected a finite factor >= 1, got {}", self.search_grow),
            ));
        }
        match &self.task {
            Some(task) => task.validate()?,
            None if self.cost_model == CostModel::Task => {
                return Err(invalid("targets", "cost_model='task' needs the target points (P, 3)"));
            }
            None => {}
        }
        if let Some(e) = &self.envelope {
            let (n, m) = (self.x0.len(), self.u0.len());
            if e.dim() != m || (e.needs_joints() && m != n) {
                let expected = if e.needs_joints() && m != n {
                    format!("an envelope without max_step where the state is not the joints (n = {n}, m = {m})")
                } else {
                    format!("{m} actions")
                };
                return Err(invalid("envelope", format!("expected {expected}, got {} joints", e.dim())));
            }
        }
        if let Some((low, high)) = &self.bounds {
            let m = self.u0.len();
            if low.len() != m || high.len() != m {
                return Err(invalid(
                    "bounds",
                    format!("expected (low, high) of {m} values each, got {} and {}", low.len(), high.len()),
                ));
            }
            check_finite("bounds", low)?;
            check_finite("bounds", high)?;
            check_non_negative("bound_margin", self.bound_margin)?;
            let units = self.action_units();
            if let Some(i) =
                (0..m).find(|&i| low[i] + self.bound_margin * units[i] > high[i] - self.bound_margin * units[i])
            {
                return Err(invalid(
                    "bounds",
                    format!(
                        "low[{i}] + bound_margin exceeds high[{i}] - bound_margin (bound_margin = {} action units of {})",
                        self.bound_margin, units[i]
                    ),
                ));
            }
        }
        check_non_negative("reuse", self.reuse)?;
        check_positive("reuse_width", self.reuse_width)?;
        if self.min_samples < 2 {
            return Err(invalid("min_samples", format!("expected at least 2, got {}", self.min_samples)));
        }
        check_non_negative("margin", self.margin)
    }

    /// The task of the "task" cost model, `None` for the other models.
    pub(crate) fn task_model(&self) -> Option<&TaskConfig> {
        self.task.as_ref().filter(|_| self.cost_model == CostModel::Task)
    }
}
