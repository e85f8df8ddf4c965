//! The learner's defaults, in one table: [`Config::new`](super::Config::new) and
//! [`TaskConfig::new`](super::TaskConfig::new) take them, the binding's constructor signature
//! takes them, and Python reads them as `ilqg_rs._core.LEARNER_DEFAULTS` ([`LEARNER_DEFAULTS`]);
//! the stub and the README state them, and a test checks that they agree.
//!
//! The defaults that follow the cost model and the problem's sizes (the horizon, the batch
//! size, the line search's candidates, sample reuse and secant steps) are
//! [`recommended`](super::recommended)'s and [`recommended_batch`](super::recommended_batch)'s,
//! not constants. The seed is not here either: Python draws one, `Config::new` takes 0.

use super::step_rule::StepRule;
use crate::regression::CostModel;

/// The initial exploration `cov_ini` (a variance in action units).
pub const COV_INI: f64 = 1.0;
/// The initial KL bound `epsilon_ini`.
pub const EPSILON: f64 = 1e4;
/// How epsilon adapts.
pub const STEP_RULE: StepRule = StepRule::LineSearch;
/// The cost model of the binding's constructor (a Rust caller names one for `Config::new`).
pub const COST_MODEL: CostModel = CostModel::State;
/// The relative ridge of the regressions.
pub const RIDGE: f64 = 1e-6;
/// Whether the fitted cost Hessians are projected on the PSD cone.
pub const PSD: bool = true;
/// How much a line search candidate must beat the current noise-free score by.
pub const MARGIN: f64 = 0.0;
/// The distance cost's `v` known to the "task" model.
pub const V: f64 = crate::DEFAULT_V;
/// The distance cost's `alpha` known to the "task" model.
pub const ALPHA: f64 = crate::DEFAULT_ALPHA;
/// The "task" model's exploration reset: the distance (mm) below which the exploration shrinks.
pub const EXPLORATION_DISTANCE: f64 = 100.0;
/// How far (in action units) the mean commands stay inside the action bounds.
pub const BOUND_MARGIN: f64 = 1.0;
/// The kernel width of sample reuse, in action units (degrees on the iiwa).
pub const REUSE_WIDTH: f64 = 3.0;
/// The fewest new samples per batch with sample reuse.
pub const MIN_SAMPLES: usize = 3;
/// Whether the measurements are declared noisy.
pub const NOISY_MEASUREMENTS: bool = false;

/// A default's value, as Python sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Float(f64),
    Count(usize),
    Flag(bool),
    Name(&'static str),
}

/// Every default above by the name of the constructor's argument, in the signature's order.
pub const LEARNER_DEFAULTS: &[(&str, Value)] = &[
    ("cov_ini", Value::Float(COV_INI)),
    ("epsilon", Value::Float(EPSILON)),
    ("step_rule", Value::Name(STEP_RULE.name())),
    ("cost_model", Value::Name(COST_MODEL.name())),
    ("ridge", Value::Float(RIDGE)),
    ("psd", Value::Flag(PSD)),
    ("margin", Value::Float(MARGIN)),
    ("v", Value::Float(V)),
    ("alpha", Value::Float(ALPHA)),
    ("exploration_distance", Value::Float(EXPLORATION_DISTANCE)),
    ("bound_margin", Value::Float(BOUND_MARGIN)),
    ("reuse_width", Value::Float(REUSE_WIDTH)),
    ("min_samples", Value::Count(MIN_SAMPLES)),
    ("noisy_measurements", Value::Flag(NOISY_MEASUREMENTS)),
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::{Config, TaskConfig};
    use nalgebra::DVector;

    #[test]
    fn the_configuration_of_a_new_learner_has_the_tables_defaults() {
        let config = Config::new(DVector::zeros(2), COST_MODEL);
        let task = TaskConfig::new(vec![0.0; 3]);
        for &(name, value) in LEARNER_DEFAULTS {
            let got = match name {
                "cov_ini" => Value::Float(config.cov_ini),
                "epsilon" => Value::Float(config.epsilon_ini),
                "step_rule" => Value::Name(config.step_rule.name()),
                "cost_model" => Value::Name(config.cost_model.name()),
                "ridge" => Value::Float(config.ridge),
                "psd" => Value::Flag(config.psd),
                "margin" => Value::Float(config.margin),
                "v" => Value::Float(task.v),
                "alpha" => Value::Float(task.alpha),
                "exploration_distance" => Value::Float(task.exploration_distance),
                "bound_margin" => Value::Float(config.bound_margin),
                "reuse_width" => Value::Float(config.reuse_width),
                "min_samples" => Value::Count(config.min_samples),
                "noisy_measurements" => Value::Flag(config.noisy_measurements),
                other => panic!("{other}: not a setting of the configuration"),
            };
            assert_eq!(got, value, "{name}");
        }
    }
}
