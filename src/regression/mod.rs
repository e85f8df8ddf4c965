//! Per-step regressions on a batch of sampled trajectories: the local linear dynamics and the
//! quadratic model of the measured cost.
//!
//! Notation: state `x` (n), action `u` (m), `z = [x; u]`, horizon `T`, samples `N`;
//! batch `states (N, T+1, n)`, `actions (N, T, m)`, `costs (N, T+1)` with `c_t = l(d(x_t))`.
//!
//! * Dynamics, each `t < T`: least squares of `x_{t+1}` on `[z_t; 1]` with a diagonal ridge on the
//!   centred Gram matrix, `B = (G + ridge diag(G))^-1 Zc'Yc` with `G = Zc'Zc` over the columns
//!   that vary, `F_t = B'`, `f_t = ybar - F_t zbar`; the residual covariance `R'R/N` is kept for
//!   the KL forward pass.
//! * Cost, "state" model: `c_t ≈ c0 + g'(x_t - xbar) + 1/2 (x_t - xbar)' H (x_t - xbar)` for
//!   `t = 1..T` (1 + n + n(n+1)/2 parameters). "state_action": the same quadratic in `z_t`, fitted
//!   to `c_{t+1}` for `t = 0..T-1`, its ridge chosen by generalised cross-validation.
//!   Both are fitted in centred, whitened coordinates (principal axes of the sample covariance
//!   scaled to unit variance), so zero-variance directions are dropped and the normal equations
//!   are well conditioned; the Hessian is optionally projected on the PSD cone, because far from
//!   the target the true Hessian of `d^2` in joint space is indefinite and the maximum-entropy
//!   covariance `Q_uu^-1` then explodes.
//! * Cost, "task" model (beyond the paper): the tool points `y_t` (P points, 3P numbers) are
//!   regressed linearly on `x_t`, `y ≈ y_ref + J_t (x - x_ref)`, and the known cost
//!   `l(s) = s + v log(s + alpha)` of the mean squared point distance `s = |y - y*|^2 / P` gets
//!   its Gauss-Newton model `l(s_ref) + l'(s_ref) (s(x) - s_ref)`: a quadratic in `x` with the
//!   Hessian `2 l'/P J'J`, PSD by construction. `(x_ref, y_ref)` is a noise-free rollout when
//!   one is known (the regression's intercept is biased by the exploration), else the sample
//!   mean.
//!
//! Its rooms: `dynamics` (the dynamics regression of a step), `quadratic` (the quadratic cost
//! fits of the "state" and "state_action" models, in whitened coordinates), `task` (the "task"
//! model's fit of the tool points and its Gauss-Newton cost) and this file (the cost models,
//! the scalar-cost models' fit of a batch, the model's assembly and the samples' shared
//! arithmetic).

use nalgebra::{DMatrix, DVector};

use crate::batch::Batch;
use crate::dense;
use crate::error::{invalid, CoreError, Result};
use crate::model::LocalModel;
use crate::validate::check_result;

mod dynamics;
mod quadratic;
mod task;
#[cfg(test)]
mod tests;

pub use dynamics::fit_dynamics_step;
pub use quadratic::{fit_quadratic, project_psd, QuadraticFit, Ridge};
pub use task::{fit_task, task_step_cost, TaskData};

/// Which quadratic model of the measured cost to fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CostModel {
    /// Quadratic in `x_t`, fitted to `c_t` for `t = 1..T` (the paper's model).
    State,
    /// Quadratic in `[x_t; u_t]`, fitted to `c_{t+1}`; ridge by GCV.
    StateAction,
    /// Gauss-Newton model of the known distance cost through regressed tool points.
    Task,
}

impl CostModel {
    /// # Errors
    /// `Invalid` for an unknown name.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "state" => Ok(CostModel::State),
            "state_action" => Ok(CostModel::StateAction),
            "task" => Ok(CostModel::Task),
            other => Err(invalid("cost_model", format!("expected 'state', 'state_action' or 'task', got '{other}'"))),
        }
    }
    pub const fn name(self) -> &'static str {
        match self {
            CostModel::State => "state",
            CostModel::StateAction => "state_action",
            CostModel::Task => "task",
        }
    }
}

/// The fitted local model with the quality of each cost fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    pub model: LocalModel,
    /// R² of each per-step cost fit (`T` values, in time order).
    pub cost_r2: Vec<f64>,
    /// RMS residual of each per-step cost fit.
    pub cost_rmse: Vec<f64>,
    /// The "task" model: the standard deviation of the tool points about the position
    /// regression, per coordinate, with its degrees of freedom counted (`T` values; empty for
    /// the other models). Near the target it is the measurement noise of the tool points.
    pub point_noise: Vec<f64>,
    /// The standard deviation of the next states about each step's dynamics regression, per
    /// coordinate, degrees of freedom counted (`T` values): the measurement noise of the state
    /// and the arm's repeatability, where the dynamics are linear at the scale explored.
    pub state_noise: Vec<f64>,
    /// The "task" model: the regressed Jacobian of the tool points `(3P, n)` at each step
    /// `t = 1..T` (empty for the other models).
    pub point_jacobians: Vec<DMatrix<f64>>,
}

/// Fits dynamics and cost on a batch.
///
/// # Errors
/// `Invalid` for a negative or non-finite ridge, `TooFewSamples` when a regression is not
/// determined (dynamics need N >= 2; the "state" cost needs N >= 1 + r + r(r+1)/2 for r
/// varying directions), and `NonFinite` if a fit produced NaN/Inf.
pub fn fit(batch: &Batch, cost_model: CostModel, ridge: f64, psd: bool) -> Result<Fit> {
    if cost_model == CostModel::Task {
        return Err(invalid("cost_model", "'task' needs tool points and targets: use fit_task"));
    }
    check_ridge_and_samples(batch, ridge)?;
    let (n, m, horizon) = (batch.state_dim, batch.action_dim, batch.horizon);
    let mut cost_zz = vec![DMatrix::zeros(n + m, n + m); horizon];
    let mut cost_z = vec![DVector::zeros(n + m); horizon];
    let mut final_xx = DMatrix::zeros(n, n);
    let mut final_x = DVector::zeros(n);
    let mut cost_r2 = Vec::with_capacity(horizon);
    let mut cost_rmse = Vec::with_capacity(horizon);
    for t in 0..horizon {
        let quad = match cost_model {
            CostModel::State => {
                let fitted = fit_quadratic(
                    &state_matrix(batch, t + 1),
                    &cost_column(batch, t + 1),
                    Ridge::Fixed(ridge),
                    psd,
                    batch.weights,
                )?;
                let (h, b) = fitted.absolute();
                if t + 1 == horizon {
                    final_xx = h;
                    final_x = b;
                } else {
                    cost_zz[t + 1].view_mut((0, 0), (n, n)).copy_from(&h);
                    cost_z[t + 1].rows_mut(0, n).copy_from(&b);
                }
                fitted
            }
            CostModel::StateAction => {
                let fitted =
                    fit_quadratic(&joint_matrix(batch, t), &cost_column(batch, t + 1), Ridge::Gcv, psd, batch.weights)?;
                let (h, b) = fitted.absolute();
                cost_zz[t] = h;
                cost_z[t] = b;
                fitted
            }
            CostModel::Task => unreachable!("rejected above"),
        };
        cost_r2.push(quad.r2);
        cost_rmse.push(quad.rmse);
    }
    assemble(batch, ridge, StageCosts { cost_zz, cost_z, final_xx, final_x }, cost_r2, cost_rmse)
}

/// Stage and final cost terms of a model being assembled.
pub(super) struct StageCosts {
    pub(super) cost_zz: Vec<DMatrix<f64>>,
    pub(super) cost_z: Vec<DVector<f64>>,
    pub(super) final_xx: DMatrix<f64>,
    pub(super) final_x: DVector<f64>,
}

pub(super) fn check_ridge_and_samples(batch: &Batch, ridge: f64) -> Result<()> {
    if !(ridge.is_finite() && ridge >= 0.0) {
        return Err(invalid("ridge", format!("expected a finite number >= 0, got {ridge}")));
    }
    if batch.n_samples < 2 {
        return Err(CoreError::TooFewSamples { what: "the dynamics fit".into(), needed: 2, got: batch.n_samples });
    }
    // Without exploration there is nothing to regress the dynamics on (every column would be
    // dropped as constant and the model would say that actions do nothing).
    for t in 0..batch.horizon {
        let first = batch.action(0, t);
        if (1..batch.n_samples).all(|i| batch.action(i, t) == first) {
            return Err(invalid(
                "actions",
                format!(
                    "every sample has the same action at step {t}: the batch has no exploration to fit \
                     (sampled without noise, or with a zero covariance?)"
                ),
            ));
        }
    }
    Ok(())
}

/// Adds the dynamics fit and the start distribution to fitted costs, and checks finiteness.
pub(super) fn assemble(
    batch: &Batch,
    ridge: f64,
    costs: StageCosts,
    cost_r2: Vec<f64>,
    cost_rmse: Vec<f64>,
) -> Result<Fit> {
    let horizon = batch.horizon;
    let mut dyn_matrix = Vec::with_capacity(horizon);
    let mut dyn_offset = Vec::with_capacity(horizon);
    let mut dyn_cov = Vec::with_capacity(horizon);
    let mut state_noise = Vec::with_capacity(horizon);
    for t in 0..horizon {
        let (f_mat, f_vec, cov) = fit_dynamics_step(
            &joint_matrix(batch, t),
            &state_matrix(batch, t + 1),
            ridge,
            batch.state_dim,
            batch.fresh,
            batch.weights,
        )?;
        // Dropped columns have zero coefficients; the intercept is one more parameter.
        let parameters = 1 + (0..f_mat.ncols()).filter(|&j| f_mat.column(j).iter().any(|v| *v != 0.0)).count();
        state_noise.push(noise_scale(batch, cov.trace() * batch.n_samples as f64, parameters, batch.state_dim));
        dyn_matrix.push(f_mat);
        dyn_offset.push(f_vec);
        dyn_cov.push(cov);
    }
    let (x0_mean, x0_cov) = mean_and_covariance(&state_matrix(batch, 0), batch.weights);
    let model = LocalModel {
        dyn_matrix,
        dyn_offset,
        dyn_cov,
        cost_zz: costs.cost_zz,
        cost_z: costs.cost_z,
        final_xx: costs.final_xx,
        final_x: costs.final_x,
        x0_mean,
        x0_cov,
    };
    let quality = cost_r2.iter().chain(&cost_rmse).chain(&state_noise).copied();
    check_result("fit", model.values().chain(quality))?;
    Ok(Fit { model, cost_r2, cost_rmse, point_noise: Vec::new(), state_noise, point_jacobians: Vec::new() })
}

/// `gram^-1 rhs` by a Cholesky factorisation, `None` when `gram` is not positive definite:
/// nalgebra's `gram.clone().cholesky()?.solve(rhs)`, bit for bit, with one copy of each.
pub(super) fn cholesky_solve(gram: &DMatrix<f64>, rhs: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let m = gram.nrows();
    let mut factor = gram.clone();
    if !dense::cholesky_in_place(m, factor.as_mut_slice()) {
        return None;
    }
    let mut solution = rhs.clone();
    dense::cholesky_solve8(m, factor.as_slice(), solution.as_mut_slice(), rhs.ncols());
    Some(solution)
}

pub(super) fn features_mean(features: &DMatrix<f64>) -> DVector<f64> {
    let rows = features.nrows();
    let data = features.as_slice();
    DVector::from_fn(features.ncols(), |j, _| data[j * rows..(j + 1) * rows].iter().sum::<f64>() / rows as f64)
}

/// Column means and the centred matrix.
pub(super) fn centre(x: &DMatrix<f64>) -> (DVector<f64>, DMatrix<f64>) {
    let mean = features_mean(x);
    let rows = x.nrows();
    let mut centred = x.clone();
    for (j, column) in centred.as_mut_slice().chunks_mut(rows.max(1)).enumerate() {
        let mu = mean[j];
        column.iter_mut().for_each(|v| *v -= mu);
    }
    (mean, centred)
}

/// The weights scaled to mean 1, square-rooted (the row scales of a weighted least squares).
pub(super) fn root_weights(weights: Option<&[f64]>) -> Option<Vec<f64>> {
    weights.map(|w| {
        let mean = w.iter().sum::<f64>() / w.len() as f64;
        w.iter().map(|v| (v / mean).sqrt()).collect()
    })
}

/// [`centre`] with weights: weighted column means, and the centred rows scaled by `sqrt(w)`
/// with the weights scaled to mean 1, so that `X'X / N` is the weighted covariance.
pub(super) fn centre_weighted(x: &DMatrix<f64>, weights: Option<&[f64]>) -> (DVector<f64>, DMatrix<f64>) {
    let Some(roots) = root_weights(weights) else {
        return centre(x);
    };
    let rows = x.nrows();
    let mean = DVector::from_fn(x.ncols(), |j, _| {
        (0..rows).map(|i| roots[i] * roots[i] * x[(i, j)]).sum::<f64>() / rows as f64
    });
    let centred = DMatrix::from_fn(rows, x.ncols(), |i, j| roots[i] * (x[(i, j)] - mean[j]));
    (mean, centred)
}

/// The noise standard deviation per coordinate from a residual sum of squares `ss_res` over
/// `width` coordinates, the degrees of freedom counted (`N - parameters`, with weights Kish's
/// effective `N`; at least 1).
pub(super) fn noise_scale(batch: &Batch, ss_res: f64, parameters: usize, width: usize) -> f64 {
    match batch.weights {
        None => {
            let dof = batch.n_samples.saturating_sub(parameters).max(1);
            (ss_res / (dof * width) as f64).sqrt()
        }
        Some(_) => {
            let effective = batch.effective_samples();
            let dof = (effective - parameters as f64).max(1.0);
            // ss_res sums N rows of weights scaled to mean 1: per effective sample, x N_eff / N.
            (ss_res * effective / batch.n_samples as f64 / (dof * width as f64)).sqrt()
        }
    }
}

pub(super) fn mean_and_covariance(x: &DMatrix<f64>, weights: Option<&[f64]>) -> (DVector<f64>, DMatrix<f64>) {
    let (mean, xc) = centre_weighted(x, weights);
    let cov = dense::gram(&xc) / x.nrows() as f64;
    (mean, cov)
}

/// `x_t` of every sample, `(N, n)`.
pub(super) fn state_matrix(batch: &Batch, t: usize) -> DMatrix<f64> {
    DMatrix::from_fn(batch.n_samples, batch.state_dim, |i, j| batch.state(i, t)[j])
}

/// `z_t = [x_t; u_t]` of every sample, `(N, n+m)`.
pub(super) fn joint_matrix(batch: &Batch, t: usize) -> DMatrix<f64> {
    let n = batch.state_dim;
    DMatrix::from_fn(batch.n_samples, n + batch.action_dim, |i, j| {
        if j < n {
            batch.state(i, t)[j]
        } else {
            batch.action(i, t)[j - n]
        }
    })
}

pub(super) fn cost_column(batch: &Batch, t: usize) -> DVector<f64> {
    DVector::from_fn(batch.n_samples, |i, _| batch.cost(i, t))
}
