//! The "task" model's fit: the tool points regressed linearly on the state, and the known
//! distance cost's Gauss-Newton model through them (see the parent module).

use nalgebra::{DMatrix, DVector};

use super::dynamics::fit_dynamics_step;
use super::{assemble, centre_weighted, check_ridge_and_samples, noise_scale, state_matrix, Fit, StageCosts};
use crate::batch::Batch;
use crate::dense::symmetrize;
use crate::error::{invalid, CoreError, Result};
use crate::validate::{check_finite, check_result};

/// Tool points of a batch and the task they serve (the "task" cost model).
#[derive(Debug, Clone, Copy)]
pub struct TaskData<'a> {
    /// `(N, T+1, P, 3)` tool points of the batch, C-order.
    pub points: &'a [f64],
    /// `(P, 3)` target points.
    pub targets: &'a [f64],
    /// `l(s) = s + v log(s + alpha)`.
    pub v: f64,
    pub alpha: f64,
    /// A noise-free rollout of the controller that sampled the batch: states `(T+1, n)` and
    /// tool points `(T+1, P, 3)`; it anchors the linearisation.
    pub reference: Option<(&'a [f64], &'a [f64])>,
}

impl TaskData<'_> {
    pub fn n_points(&self) -> usize {
        self.targets.len() / 3
    }
}

/// Fits dynamics as [`fit`](super::fit) and the "task" cost model.
///
/// # Errors
/// As [`fit`](super::fit); `Shape` for tool points or references of the wrong size; `TooFewSamples` when
/// `N < n + 1` (the position regression is not determined); `Invalid` for bad `v`/`alpha`.
pub fn fit_task(batch: &Batch, task: &TaskData, ridge: f64) -> Result<Fit> {
    check_ridge_and_samples(batch, ridge)?;
    let (n, m, horizon, samples) = (batch.state_dim, batch.action_dim, batch.horizon, batch.n_samples);
    let width = task.targets.len();
    if width == 0 || !width.is_multiple_of(3) {
        return Err(crate::error::shape_error("targets", "(P, 3) with P >= 1".into(), format!("{width} values")));
    }
    let n_points = width / 3;
    if task.points.len() != samples * (horizon + 1) * width {
        return Err(crate::error::shape_error(
            "tool_points",
            format!("(N, T+1, P, 3) = ({samples}, {}, {n_points}, 3)", horizon + 1),
            format!("{} values", task.points.len()),
        ));
    }
    check_finite("tool_points", task.points)?;
    check_finite("targets", task.targets)?;
    if !(task.v.is_finite() && task.v >= 0.0) {
        return Err(invalid("v", format!("expected a finite number >= 0, got {}", task.v)));
    }
    if !(task.alpha.is_finite() && task.alpha > 0.0) {
        return Err(invalid("alpha", format!("expected a positive finite number, got {}", task.alpha)));
    }
    if let Some((ref_states, ref_points)) = task.reference {
        if ref_states.len() != (horizon + 1) * n || ref_points.len() != (horizon + 1) * width {
            return Err(crate::error::shape_error(
                "reference",
                format!("states ({}, {n}) and tool points ({}, {n_points}, 3)", horizon + 1, horizon + 1),
                format!("{} and {} values", ref_states.len(), ref_points.len()),
            ));
        }
        check_finite("reference", ref_states)?;
        check_finite("reference", ref_points)?;
    }
    if samples < n + 1 {
        return Err(CoreError::TooFewSamples {
            what: "the 'task' position regression".into(),
            needed: n + 1,
            got: samples,
        });
    }
    let target = DVector::from_column_slice(task.targets);
    let mut costs = StageCosts {
        cost_zz: vec![DMatrix::zeros(n + m, n + m); horizon],
        cost_z: vec![DVector::zeros(n + m); horizon],
        final_xx: DMatrix::zeros(n, n),
        final_x: DVector::zeros(n),
    };
    let mut cost_r2 = Vec::with_capacity(horizon);
    let mut cost_rmse = Vec::with_capacity(horizon);
    let mut point_noise = Vec::with_capacity(horizon);
    let mut point_jacobians = Vec::with_capacity(horizon);
    for t in 1..=horizon {
        let x = state_matrix(batch, t);
        let y = DMatrix::from_fn(samples, width, |i, j| task.points[(i * (horizon + 1) + t) * width + j]);
        let (jac, offset, residual_cov) = fit_dynamics_step(&x, &y, ridge, 0, samples, batch.weights)?;
        let (x_ref, y_ref) = match task.reference {
            Some((rs, rp)) => (
                DVector::from_column_slice(&rs[t * n..(t + 1) * n]),
                DVector::from_column_slice(&rp[t * width..(t + 1) * width]),
            ),
            None => {
                let (mean, _) = centre_weighted(&x, batch.weights);
                let y_mean = &jac * &mean + &offset;
                (mean, y_mean)
            }
        };
        let (hessian, linear) = task_step_cost(&jac, &x_ref, &y_ref, &target, task.v, task.alpha);
        if t == horizon {
            costs.final_xx = hessian;
            costs.final_x = linear;
        } else {
            costs.cost_zz[t].view_mut((0, 0), (n, n)).copy_from(&hessian);
            costs.cost_z[t].rows_mut(0, n).copy_from(&linear);
        }
        // Fit quality of the position regression: R² over all coordinates (weighted sums).
        let (_, yc) = centre_weighted(&y, batch.weights);
        let ss_tot = yc.norm_squared();
        let ss_res = residual_cov.trace() * samples as f64;
        cost_r2.push(if ss_tot > 0.0 { 1.0 - ss_res / ss_tot } else { 1.0 });
        cost_rmse.push((ss_res / (samples * n_points) as f64).sqrt());
        // Dropped columns have zero coefficients; the intercept is one more parameter.
        let parameters = 1 + (0..n).filter(|&j| jac.column(j).iter().any(|v| *v != 0.0)).count();
        point_noise.push(noise_scale(batch, ss_res, parameters, width));
        point_jacobians.push(jac);
    }
    let mut fit = assemble(batch, ridge, costs, cost_r2, cost_rmse)?;
    check_result("fit", point_noise.iter().copied())?;
    fit.point_noise = point_noise;
    fit.point_jacobians = point_jacobians;
    Ok(fit)
}

/// The "task" model's Gauss-Newton cost of one step, `1/2 x' H x + b' x`: `(H, b)` from the
/// tool points' Jacobian `jac (3P, n)` and a point of the linearisation, the state `x_ref` and
/// its tool points `y_ref (3P,)`, for `l(s) = s + v log(s + alpha)` of the mean squared
/// distance `s` to `target (3P,)` (its slope taken at the reference).
pub fn task_step_cost(
    jac: &DMatrix<f64>,
    x_ref: &DVector<f64>,
    y_ref: &DVector<f64>,
    target: &DVector<f64>,
    v: f64,
    alpha: f64,
) -> (DMatrix<f64>, DVector<f64>) {
    let n_points = (target.len() / 3).max(1) as f64;
    let residual = y_ref - target;
    let s_ref = residual.norm_squared() / n_points;
    let slope = 1.0 + v / (s_ref + alpha);
    let scale = 2.0 * slope / n_points;
    let hessian = symmetrize(jac.tr_mul(jac) * scale);
    let gradient = jac.tr_mul(&residual) * scale;
    let linear = &gradient - &hessian * x_ref;
    (hessian, linear)
}
