//! What the "task" cost model keeps between iterations: the noise-free reference rollout that
//! anchors its linearisation, and the exploration reset after each accepted step.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::config::{Config, TaskConfig};
use crate::controller::LinearGaussian;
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
    fn final_distance(&self, task: &TaskConfig) -> f64 {
        let width = task.targets.len();
        let last = &self.points[self.points.len() - width..];
        let n_points = task.n_points();
        (0..n_points)
            .map(|p| (0..3).map(|k| (last[3 * p + k] - task.targets[3 * p + k]).powi(2)).sum::<f64>().sqrt())
            .sum::<f64>()
            / n_points as f64
    }
}

/// The smallest exploration variance the reset sets, relative to `cov_ini`.
pub(super) const RESET_FLOOR: f64 = 1e-12;

/// `controller` with the exploration reset to `S = cov_ini min(1, d / d_ref)^2 I`, `d` the
/// reference's final distance; `None` when the reset is disabled.
///
/// # Errors
/// From building the controller (never for finite inputs).
pub(super) fn reset_exploration(
    config: &Config,
    task: &TaskConfig,
    reference: &Reference,
    controller: &LinearGaussian,
) -> Result<Option<LinearGaussian>> {
    if task.exploration_distance == 0.0 {
        return Ok(None);
    }
    let ratio = (reference.final_distance(task) / task.exploration_distance).min(1.0);
    // Never exactly zero: the covariance must stay positive definite.
    let variance = (config.cov_ini * ratio * ratio).max(RESET_FLOOR * config.cov_ini);
    let m = controller.action_dim();
    LinearGaussian::new(
        controller.gains.clone(),
        controller.offsets.clone(),
        vec![DMatrix::identity(m, m) * variance; controller.horizon()],
    )
    .map(Some)
}
