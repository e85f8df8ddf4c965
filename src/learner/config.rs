//! The fixed settings of a learner, their defaults and their checks.
//!
//! The defaults are decided here, for every caller (the Python binding only passes on what a
//! user gave): `u0 = x0` ("no move"), the horizon, the batch size and the line search of each
//! cost model as measured on the iiwa, and the mean commands kept inside the envelope's limits
//! when an envelope is given and no bounds are.

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use crate::envelope::SafetyEnvelope;
use crate::error::{invalid, Result};
use crate::regression::CostModel;
use crate::serialize;
use crate::validate::{check_finite, check_non_negative, check_positive, check_size};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepRule {
    Paper,
    Gps,
    LineSearch,
}

impl StepRule {
    /// # Errors
    /// `Invalid` for an unknown name.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(StepRule::Paper),
            "gps" => Ok(StepRule::Gps),
            "line_search" => Ok(StepRule::LineSearch),
            other => Err(invalid("step_rule", format!("expected 'paper', 'gps' or 'line_search', got '{other}'"))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            StepRule::Paper => "paper",
            StepRule::Gps => "gps",
            StepRule::LineSearch => "line_search",
        }
    }
}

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
    pub(crate) fn of(self, costs: &[f64]) -> f64 {
        match self {
            Score::Final => costs[costs.len() - 1],
            Score::Total => costs.iter().sum(),
        }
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
        Self { targets, v: crate::DEFAULT_V, alpha: crate::DEFAULT_ALPHA, exploration_distance: 100.0 }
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

/// The recommended settings of a cost model (measured on the iiwa, 20 seeds, README).
#[derive(Debug, Clone, PartialEq)]
pub struct Recommended {
    pub horizon: usize,
    pub n_samples: usize,
    /// The batch size on noisy measurements.
    pub noisy_n_samples: usize,
    pub search_factors: Vec<f64>,
    pub search_grow: f64,
    /// The sample-reuse strength (0: off).
    pub reuse: f64,
    /// Secant steps between batches (the "task" model only).
    pub secant: bool,
}

/// The scalar fits need N >= 36 (their 36 parameters for n = 7) and do best at T = 3; the task
/// model needs only N >= n + 1, so N = 8 at T = 1, with two candidates and fast regrowth of
/// epsilon (each evaluation is a rollout, a quarter of its budget per iteration). Sample reuse
/// is on for the task model and off for the scalar fits (their quadratic cost fit, from samples
/// of other iterations, missed the tolerance more often). With reuse the noise-free rollout of
/// the current controller is a sample of the next fit, so a task-model batch is 7 new rollouts
/// and the fit has no spare degree of freedom: exact measurements need none (9 took 2 rollouts
/// more in the median over 200 seeds of S and R), noisy ones take N = 9 (8 and 10 had worse
/// worst cases). On noisy measurements the scalar fits take N = 60: with 40 samples their 36
/// parameters leave 4 degrees of freedom, and near the target the fit follows the noise of the
/// measured costs (the run stalls a few tenths of a millimetre away).
pub fn recommended(cost_model: CostModel) -> Recommended {
    match cost_model {
        CostModel::State | CostModel::StateAction => Recommended {
            horizon: 3,
            n_samples: 40,
            noisy_n_samples: 60,
            search_factors: SEARCH_FACTORS.to_vec(),
            search_grow: 4.0,
            reuse: 0.0,
            secant: false,
        },
        CostModel::Task => Recommended {
            horizon: 1,
            n_samples: 8,
            noisy_n_samples: 9,
            search_factors: vec![1.0, 0.25],
            search_grow: 8.0,
            reuse: 1.0,
            secant: true,
        },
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
/// `1e-12 cov_ini`, stays finite in float64.
const MIN_COV_INI: f64 = 1e-290;
const _: () = assert!(1.0 / (super::exploration::RESET_FLOOR * MIN_COV_INI) < f64::MAX);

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
    /// ([`super::Learner::rollout_controller`], [`super::Learner::candidates`]); needs `m = n`.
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

/// The default kernel width of sample reuse, in action units (degrees on the iiwa).
pub const REUSE_WIDTH: f64 = 3.0;

/// The default fewest new samples per batch with sample reuse.
pub const MIN_SAMPLES: usize = 3;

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
    /// no margin, scoring by the final cost, no task, bounds or envelope, a 1-unit bound margin
    /// and seed 0.
    pub fn new(x0: DVector<f64>, cost_model: CostModel) -> Self {
        let defaults = recommended(cost_model);
        Self {
            u0: x0.clone(),
            x0,
            horizon: defaults.horizon,
            n_samples: defaults.n_samples,
            cov_ini: 1.0,
            epsilon_ini: 1e4,
            step_rule: StepRule::LineSearch,
            cost_model,
            ridge: 1e-6,
            psd: true,
            margin: 0.0,
            search_factors: defaults.search_factors,
            search_grow: defaults.search_grow,
            score: Score::Final,
            task: None,
            bounds: None,
            bound_margin: 1.0,
            envelope: None,
            seed: 0,
            reuse: defaults.reuse,
            reuse_width: REUSE_WIDTH,
            min_samples: MIN_SAMPLES,
            noisy_measurements: false,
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
        if self.n_samples_recommended {
            let defaults = recommended(self.cost_model);
            self.n_samples = if noisy { defaults.noisy_n_samples } else { defaults.n_samples };
        }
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
            if e.dim() != m || m != n {
                return Err(invalid(
                    "envelope",
                    format!(
                        "expected {m} joints with m = n (the state is the joints), got {} joints for n = {n}, m = {m}",
                        e.dim()
                    ),
                ));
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
            if let Some(i) = (0..m).find(|&i| low[i] + self.bound_margin > high[i] - self.bound_margin) {
                return Err(invalid("bounds", format!("low[{i}] + bound_margin exceeds high[{i}] - bound_margin")));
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
