//! The exploration after an accepted step: the maximum-entropy covariance `Q_uu^-1` of the
//! backward pass, reset or floored where it would starve the next regressions.
//!
//! * "task" model: `S = cov_ini min(1, d / d_ref)^2 U^2` (`U` the action units) with `d` the reference's final distance
//!   (the maximum-entropy covariance collapses along the three task directions and the runs
//!   stall), but `d` at least [`TOOL_NOISE_FLOOR`] times the tool points' measurement noise;
//! * the scalar-cost models: every eigenvalue of `S_t` at least `(`[`STATE_NOISE_FLOOR`]` s)^2`,
//!   `s` the states' noise about the dynamics regression. Exploration that moves the arm less
//!   than the noise of its measured joints leaves the cost regression with nothing but noise.
//!
//! Without measurement noise both floors sit far below the exploration (the residuals are the
//! linearisation's, of the order of the exploration squared) and change nothing.

use nalgebra::{DMatrix, DVector, SymmetricEigen};

use super::config::{Config, TaskConfig, MIN_COV_INI};
use super::task::Reference;
use crate::controller::LinearGaussian;
use crate::dense::symmetrize;
use crate::error::Result;
use crate::model::LocalModel;

/// How many standard deviations of the tool points' measurement noise the distance of the task
/// model's reset is kept above: its exploration then moves the tool points well beyond their
/// noise (measured on the iiwa at 0.02 mm of noise: 25 stalls some runs at 0.2 mm, 100 none).
pub const TOOL_NOISE_FLOOR: f64 = 100.0;

/// The smallest exploration variance the task model's reset sets, relative to `cov_ini` (never
/// zero: the covariance must stay positive definite).
pub(super) const RESET_FLOOR: f64 = 1e-12;

// The precision of the exploration at the smallest `cov_ini` and the reset's floor stays finite.
const _: () = assert!(1.0 / (RESET_FLOOR * MIN_COV_INI) < f64::MAX);

/// The task model's reset keeps the exploration's motion of the final tool points (rms) at
/// least this fraction of the distance left. `exploration_distance` is sized for an arm whose
/// action unit moves the tool by millimetres (the iiwa's exploration moves it by a tenth to a
/// quarter of the distance, far above this); where an action unit moves it by micrometres, the
/// reset alone would starve the next step of its KL budget.
pub const TOOL_MOTION_FLOOR: f64 = 0.02;

/// How many standard deviations of the states' noise the exploration keeps in every direction.
pub const STATE_NOISE_FLOOR: f64 = 10.0;

/// `controller` with the task model's reset `S = cov_ini min(1, d / d_ref)^2 U^2` (see the module
/// documentation; `point_noise` in mm); `None` when the reset is disabled.
///
/// # Errors
/// From building the controller (never for finite inputs).
///
/// `tool_gain` is the rms motion of the final tool points per unit variance of exploration in
/// action units ([`tool_gain`]; 0: unknown): the variance is raised, up to `cov_ini`, to move
/// them by at least [`TOOL_MOTION_FLOOR`] of the distance.
pub(super) fn reset_for_task(
    config: &Config,
    task: &TaskConfig,
    reference: &Reference,
    point_noise: f64,
    tool_gain: f64,
    controller: &LinearGaussian,
) -> Result<Option<LinearGaussian>> {
    if task.exploration_distance == 0.0 {
        return Ok(None);
    }
    let distance = reference.final_distance(task).max(TOOL_NOISE_FLOOR * point_noise);
    let ratio = (distance / task.exploration_distance).min(1.0);
    let mut variance = (config.cov_ini * ratio * ratio).max(RESET_FLOOR * config.cov_ini);
    if tool_gain.is_finite() && tool_gain > 0.0 {
        let moving = (TOOL_MOTION_FLOOR * distance / tool_gain).powi(2);
        variance = variance.max(moving.min(config.cov_ini));
    }
    let variances =
        DVector::from_iterator(controller.action_dim(), config.action_units().iter().map(|u| variance * u * u));
    LinearGaussian::new(
        controller.gains.clone(),
        controller.offsets.clone(),
        vec![DMatrix::from_diagonal(&variances); controller.horizon()],
    )
    .map(Some)
}

/// The rms motion (mm) of the final tool points per unit variance of the exploration in action
/// units: `sqrt(sum_t |G_t U|_F^2 / P)` with `G_t = J A_{T-1} ... A_{t+1} B_t` the fitted
/// sensitivity of the final tool points to the action at step `t` (`J` their Jacobian `(3P, n)`
/// in the final state, `[A_t B_t]` the fitted dynamics) and `U` the action units.
pub(super) fn tool_gain(model: &LocalModel, jacobian: &DMatrix<f64>, units: &[f64]) -> f64 {
    let n = model.state_dim();
    let n_points = (jacobian.nrows() / 3).max(1) as f64;
    let mut sensitivity = jacobian.clone();
    let mut total = 0.0;
    for f in model.dyn_matrix.iter().rev() {
        let per_action = &sensitivity * f.columns(n, f.ncols() - n);
        total += per_action.column_iter().zip(units).map(|(c, u)| c.norm_squared() * u * u).sum::<f64>();
        sensitivity = &sensitivity * f.columns(0, n);
    }
    (total / n_points).sqrt()
}

/// `controller` with every eigenvalue of its covariances raised to `(STATE_NOISE_FLOOR
/// state_noise)^2` at least; `None` when none is below.
///
/// # Errors
/// From building the controller (never for finite inputs).
pub(super) fn floor_for_noise(controller: &LinearGaussian, state_noise: f64) -> Result<Option<LinearGaussian>> {
    let floor = (STATE_NOISE_FLOOR * state_noise).powi(2);
    // (A covariance floored before passes despite the rounding of its eigenvalues.)
    let above = |s: &DMatrix<f64>| SymmetricEigen::new(s.clone()).eigenvalues.min() >= floor * (1.0 - 1e-9);
    if floor.is_nan() || floor <= 0.0 || controller.cov.iter().all(above) {
        return Ok(None);
    }
    let cov = controller
        .cov
        .iter()
        .map(|s| {
            let eig = SymmetricEigen::new(s.clone());
            let raised = eig.eigenvalues.map(|l| l.max(floor));
            symmetrize(&eig.eigenvectors * DMatrix::from_diagonal(&raised) * eig.eigenvectors.transpose())
        })
        .collect();
    LinearGaussian::new(controller.gains.clone(), controller.offsets.clone(), cov).map(Some)
}

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, DVector};

    use super::*;
    use crate::regression::CostModel;

    fn controller(cov: DMatrix<f64>) -> LinearGaussian {
        LinearGaussian::new(vec![DMatrix::zeros(2, 2)], vec![DVector::zeros(2)], vec![cov]).unwrap()
    }

    #[test]
    fn the_noise_floor_raises_only_the_small_eigenvalues() {
        // Eigenvalues 4 and 1e-6 along (1, 1) and (1, -1): the floor (10 * 0.01)^2 = 0.01
        // raises the second only, keeping the eigenvectors.
        let (a, b) = (4.0, 1e-6);
        let cov = DMatrix::from_row_slice(2, 2, &[(a + b) / 2.0, (a - b) / 2.0, (a - b) / 2.0, (a + b) / 2.0]);
        let floored = floor_for_noise(&controller(cov), 0.01).unwrap().unwrap();
        let expected = DMatrix::from_row_slice(2, 2, &[2.005, 1.995, 1.995, 2.005]);
        assert!((&floored.cov[0] - expected).amax() < 1e-12, "{}", floored.cov[0]);
        assert!(floor_for_noise(&floored, 0.01).unwrap().is_none(), "already above the floor");
        assert!(floor_for_noise(&controller(DMatrix::identity(2, 2) * 1e-9), 0.0).unwrap().is_none());
    }

    #[test]
    fn the_task_reset_keeps_its_distance_above_the_tool_noise() {
        let mut config = Config::new(DVector::zeros(2), CostModel::Task);
        config.cov_ini = 4.0;
        let task = TaskConfig::new(vec![0.0, 0.0, 0.0]);
        let reference = Reference { states: vec![0.0; 4], points: vec![0.0, 0.0, 0.0, 0.5, 0.0, 0.0] };
        let base = controller(DMatrix::identity(2, 2));
        // d = 0.5 mm, no noise: S = 4 (0.5 / 100)^2 I.
        let quiet = reset_for_task(&config, &task, &reference, 0.0, 0.0, &base).unwrap().unwrap();
        assert!((quiet.cov[0][(0, 0)] - 4.0 * 0.005f64.powi(2)).abs() < 1e-15);
        // 0.02 mm of tool noise: the distance is taken as 100 * 0.02 = 2 mm.
        let noisy = reset_for_task(&config, &task, &reference, 0.02, 0.0, &base).unwrap().unwrap();
        assert!((noisy.cov[0][(0, 0)] - 4.0 * 0.02f64.powi(2)).abs() < 1e-15);
        // Where the tool moves 10 mm per unit of exploration, the floor lies below the reset.
        let moving = reset_for_task(&config, &task, &reference, 0.0, 10.0, &base).unwrap().unwrap();
        assert_eq!(moving.cov[0], quiet.cov[0]);
        // At 0.01 mm per unit, the exploration must move it 0.02 * 0.5 mm: (0.01 / 0.01)^2 = 1.
        let slow = reset_for_task(&config, &task, &reference, 0.0, 0.01, &base).unwrap().unwrap();
        assert!((slow.cov[0][(0, 0)] - 1.0).abs() < 1e-12);
        // ... but never more than cov_ini.
        let slower = reset_for_task(&config, &task, &reference, 0.0, 1e-4, &base).unwrap().unwrap();
        assert_eq!(slower.cov[0][(0, 0)], 4.0);
    }

    #[test]
    fn the_tool_gain_is_the_sensitivity_of_the_final_points_to_each_action() {
        // x' = A x + B u over T = 2 (n = 2, m = 1), final point y = J x: G_1 = J B, G_0 = J A B.
        let a = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 0.0, 1.0]);
        let b = DMatrix::from_row_slice(2, 1, &[0.5, 1.0]);
        let f = DMatrix::from_fn(2, 3, |i, j| if j < 2 { a[(i, j)] } else { b[(i, 0)] });
        let zeros = |r, c| DMatrix::zeros(r, c);
        let model = LocalModel {
            dyn_matrix: vec![f.clone(), f],
            dyn_offset: vec![DVector::zeros(2); 2],
            dyn_cov: vec![zeros(2, 2); 2],
            cost_zz: vec![zeros(3, 3); 2],
            cost_z: vec![DVector::zeros(3); 2],
            final_xx: zeros(2, 2),
            final_x: DVector::zeros(2),
            x0_mean: DVector::zeros(2),
            x0_cov: zeros(2, 2),
        };
        let j = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]);
        let (g1, g0) = (&j * &b, &j * &a * &b);
        let expected = ((g1.norm_squared() + g0.norm_squared()) * 9.0).sqrt();
        assert!((tool_gain(&model, &j, &[3.0]) - expected).abs() < 1e-12);
    }
}
