//! What the "task" cost model keeps between iterations: the noise-free reference rollout that
//! anchors its linearisation.

use serde::{Deserialize, Serialize};

use super::config::{Config, TaskConfig};
use crate::error::{shape_error, Result};
use crate::validate::check_finite;

/// A noise-free rollout of the current controller: states `(T+1, n)`, tool points `(T+1, P, 3)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reference {
    pub states: Vec<f64>,
    pub points: Vec<f64>,
}

impl Reference {
    /// Row `row` of evaluated rollouts `states (C, T+1, n)`, `points (C, T+1, P, 3)`.
    pub(super) fn row(config: &Config, task: &TaskConfig, row: usize, states: &[f64], points: &[f64]) -> Self {
        let width = config.horizon + 1;
        let (sn, pn) = (width * config.x0.len(), width * task.targets.len());
        Self { states: states[row * sn..(row + 1) * sn].to_vec(), points: points[row * pn..(row + 1) * pn].to_vec() }
    }

    /// # Errors
    /// `Shape` unless the sizes are those of the configuration, `NonFinite`.
    pub(super) fn validate(&self, config: &Config, task: &TaskConfig) -> Result<()> {
        let width = config.horizon + 1;
        let (sn, pn) = (width * config.x0.len(), width * task.targets.len());
        if self.states.len() != sn || self.points.len() != pn {
            return Err(shape_error(
                "reference",
                format!("{sn} state values and {pn} tool point values"),
                format!("{} and {}", self.states.len(), self.points.len()),
            ));
        }
        check_finite("reference", &self.states)?;
        check_finite("reference", &self.points)
    }

    /// Mean distance of the final tool points to the targets.
    pub(super) fn final_distance(&self, task: &TaskConfig) -> f64 {
        let width = task.targets.len();
        let last = &self.points[self.points.len() - width..];
        let n_points = task.n_points();
        (0..n_points)
            .map(|p| (0..3).map(|k| (last[3 * p + k] - task.targets[3 * p + k]).powi(2)).sum::<f64>().sqrt())
            .sum::<f64>()
            / n_points as f64
    }
}
