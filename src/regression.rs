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

use nalgebra::{DMatrix, DVector, SymmetricEigen, SVD};

use crate::batch::Batch;
use crate::dense::{self, symmetrize};
use crate::error::{invalid, CoreError, Result};
use crate::model::LocalModel;
use crate::validate::{check_finite, check_result};

/// Directions whose sample variance is below this fraction of the largest are dropped.
const RELATIVE_VARIANCE_FLOOR: f64 = 1e-10;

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
    pub fn name(self) -> &'static str {
        match self {
            CostModel::State => "state",
            CostModel::StateAction => "state_action",
            CostModel::Task => "task",
        }
    }
}

/// How the ridge of a quadratic fit is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Ridge {
    /// A fixed ridge in whitened coordinates.
    Fixed(f64),
    /// Generalised cross-validation over a log grid (relative to the largest singular value²).
    Gcv,
}

/// A fitted quadratic `c(x) ≈ c0 + g'(x - center) + 1/2 (x - center)' H (x - center)`.
#[derive(Debug, Clone, PartialEq)]
pub struct QuadraticFit {
    pub hessian: DMatrix<f64>,
    pub gradient: DVector<f64>,
    pub center: DVector<f64>,
    pub intercept: f64,
    /// Coefficient of determination on the fitted samples.
    pub r2: f64,
    /// Root mean square residual, in cost units.
    pub rmse: f64,
    /// The ridge used (in whitened feature coordinates).
    pub ridge: f64,
    /// Number of directions kept after dropping zero-variance ones.
    pub rank: usize,
}

impl QuadraticFit {
    /// Absolute-coordinate form `1/2 x' H x + b' x`: returns `(H, b)` with `b = g - H center`.
    pub fn absolute(&self) -> (DMatrix<f64>, DVector<f64>) {
        (self.hessian.clone(), &self.gradient - &self.hessian * &self.center)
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

/// Fits dynamics as [`fit`] and the "task" cost model.
///
/// # Errors
/// As [`fit`]; `Shape` for tool points or references of the wrong size; `TooFewSamples` when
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

/// Stage and final cost terms of a model being assembled.
struct StageCosts {
    cost_zz: Vec<DMatrix<f64>>,
    cost_z: Vec<DVector<f64>>,
    final_xx: DMatrix<f64>,
    final_x: DVector<f64>,
}

fn check_ridge_and_samples(batch: &Batch, ridge: f64) -> Result<()> {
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
fn assemble(batch: &Batch, ridge: f64, costs: StageCosts, cost_r2: Vec<f64>, cost_rmse: Vec<f64>) -> Result<Fit> {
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

/// One dynamics regression: `Y ≈ Z F' + 1 f'` by ridge least squares on the centred samples.
/// Returns `(F (n, n+m), f (n,), residual covariance (n, n))`.
///
/// Columns of `Z` without variance (below `1e-12` of the largest, e.g. a fixed start state) are
/// dropped: their coefficients are 0. The first `optional` columns (the state, when `Z = [x; u]`)
/// are also dropped, least varying first, while the first `determining` samples (the new ones,
/// with sample reuse) are too few to determine every kept column with one degree of freedom to
/// spare: a start state that varies only by its measurement noise would otherwise take the
/// place of the actions, which the controller chooses, and reused samples from other starts
/// (where the last rollout ended) would lend the start an influence it does not have. The ridge is diagonal and relative, `ridge diag(Zc'Zc)`
/// (a ridge on standardised columns), so it means the same at 1 degree of exploration as at
/// 1e-4 degree; an absolute ridge would shrink the model as the exploration shrinks.
///
/// `weights (N,)` make it weighted least squares (weighted means, rows scaled by `sqrt(w)`);
/// the residual covariance is then the weighted one. The caller checks them
/// ([`Batch::with_weights`]).
///
/// # Errors
/// `TooFewSamples` when the kept columns are collinear and `ridge = 0`; `Overflow` when the
/// centred samples' squares overflow float64.
pub fn fit_dynamics_step(
    z: &DMatrix<f64>,
    y: &DMatrix<f64>,
    ridge: f64,
    optional: usize,
    determining: usize,
    weights: Option<&[f64]>,
) -> Result<(DMatrix<f64>, DVector<f64>, DMatrix<f64>)> {
    let samples = z.nrows();
    let (z_mean, zc) = centre_weighted(z, weights);
    let (y_mean, yc) = centre_weighted(y, weights);
    let mut gram = dense::gram(&zc);
    // An overflowing column would be dropped as if constant: refuse it instead.
    check_result("dynamics fit", gram.iter().chain(yc.iter()).copied())?;
    let largest = gram.diagonal().max();
    let mut kept: Vec<usize> = (0..z.ncols()).filter(|&j| largest > 0.0 && gram[(j, j)] > 1e-12 * largest).collect();
    // Optional columns by increasing variance, dropped while `kept + intercept + 1 > determining`.
    let mut droppable: Vec<usize> = kept.iter().copied().filter(|&j| j < optional).collect();
    droppable.sort_by(|&a, &b| gram[(a, a)].total_cmp(&gram[(b, b)]));
    for j in droppable {
        if kept.len() + 2 <= determining {
            break;
        }
        kept.retain(|&k| k != j);
    }
    // The usual case keeps every column: no copies.
    let all_kept = kept.len() == z.ncols();
    let zk = if all_kept { zc } else { DMatrix::from_fn(samples, kept.len(), |i, j| zc[(i, kept[j])]) };
    if !all_kept {
        gram = DMatrix::from_fn(kept.len(), kept.len(), |i, j| gram[(kept[i], kept[j])]);
    }
    for i in 0..kept.len() {
        gram[(i, i)] *= 1.0 + ridge;
    }
    let rhs = dense::tr_mul(&zk, &yc);
    let coef_kept = match cholesky_solve(&gram, &rhs) {
        Some(solution) => solution,
        // Only with ridge = 0 and collinear columns: the minimum-norm solution.
        None => {
            let svd = gram.svd(true, true);
            let tolerance = 1e-12 * svd.singular_values.max();
            svd.solve(&rhs, tolerance).map_err(|_| CoreError::TooFewSamples {
                what: "the dynamics fit".into(),
                needed: z.ncols() + 1,
                got: samples,
            })?
        }
    };
    let mut coef = DMatrix::zeros(z.ncols(), y.ncols());
    for (row, &j) in kept.iter().enumerate() {
        coef.row_mut(j).copy_from(&coef_kept.row(row));
    }
    let f_mat = coef.transpose();
    let f_vec = &y_mean - &f_mat * &z_mean;
    let residual = &yc - dense::mul(&zk, &coef_kept);
    let cov = dense::gram(&residual) / samples as f64;
    Ok((f_mat, f_vec, cov))
}

/// `gram^-1 rhs` by a Cholesky factorisation, `None` when `gram` is not positive definite:
/// nalgebra's `gram.clone().cholesky()?.solve(rhs)`, bit for bit, with one copy of each.
fn cholesky_solve(gram: &DMatrix<f64>, rhs: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let m = gram.nrows();
    let mut factor = gram.clone();
    if !dense::cholesky_in_place(m, factor.as_mut_slice()) {
        return None;
    }
    let mut solution = rhs.clone();
    dense::cholesky_solve8(m, factor.as_slice(), solution.as_mut_slice(), rhs.ncols());
    Some(solution)
}

/// Fits `c ≈ c0 + g'(x - xbar) + 1/2 (x - xbar)' H (x - xbar)` to the rows of `x (N, d)`,
/// weighted by `weights (N,)` if given (weighted means and covariance, rows scaled by `sqrt(w)`
/// with the weights scaled to mean 1, so that scaling them all changes nothing; the caller
/// checks them, [`Batch::with_weights`]).
///
/// # Errors
/// `TooFewSamples` with a fixed ridge when `N < 1 + r + r(r+1)/2` (r varying directions).
pub fn fit_quadratic(
    x: &DMatrix<f64>,
    c: &DVector<f64>,
    ridge: Ridge,
    psd: bool,
    weights: Option<&[f64]>,
) -> Result<QuadraticFit> {
    let samples = x.nrows();
    let d = x.ncols();
    let (center, xc) = centre_weighted(x, weights);
    let whitening = whitening_matrix(&xc);
    let rank = whitening.nrows();
    // Whitened coordinates of the samples themselves (the centred rows without their weights).
    let xc = match weights {
        None => xc,
        Some(_) => DMatrix::from_fn(samples, d, |i, j| x[(i, j)] - center[j]),
    };
    let w = dense::mul(&xc, &whitening.transpose());
    let n_features = rank + rank * (rank + 1) / 2;
    if matches!(ridge, Ridge::Fixed(_)) && samples < n_features + 1 {
        return Err(CoreError::TooFewSamples {
            what: format!("the quadratic cost fit ({} parameters)", n_features + 1),
            needed: n_features + 1,
            got: samples,
        });
    }
    let features = quadratic_features(&w);
    let (features_mean, phi) = centre_weighted(&features, weights);
    let (c_mean, cc) = centre_weighted(&DMatrix::from_column_slice(samples, 1, c.as_slice()), weights);
    let (c_mean, cc) = (c_mean[0], DVector::from_column_slice(cc.as_slice()));

    let (beta, used_ridge) = match ridge {
        Ridge::Fixed(lambda) => (ridge_solve(&phi, &cc, lambda), lambda),
        Ridge::Gcv => gcv_solve(&phi, &cc),
    };
    let mut fitted = DVector::zeros(samples);
    dense::mul_vec_into(&phi, beta.as_slice(), fitted.as_mut_slice());
    let residual = &cc - fitted;
    // Sums of squares relative to the largest centred cost: finite for any finite costs.
    let scale = cc.amax().max(f64::MIN_POSITIVE);
    let ss_res = (&residual / scale).norm_squared();
    let ss_tot = (&cc / scale).norm_squared();
    let r2 = if ss_tot > 0.0 {
        1.0 - ss_res / ss_tot
    } else if ss_res == 0.0 {
        1.0
    } else {
        0.0
    };
    let rmse = scale * (ss_res / samples as f64).sqrt();

    let grad_w = beta.rows(0, rank).into_owned();
    let mut hess_w = DMatrix::zeros(rank, rank);
    let mut q = rank;
    for i in 0..rank {
        for j in i..rank {
            hess_w[(i, j)] = beta[q];
            hess_w[(j, i)] = beta[q];
            q += 1;
        }
    }
    let gradient = whitening.tr_mul(&grad_w);
    let mut hessian = if rank > 0 {
        symmetrize(dense::tr_mul(&whitening, &dense::mul(&hess_w, &whitening)))
    } else {
        DMatrix::zeros(d, d)
    };
    if psd {
        hessian = project_psd(hessian);
    }
    let intercept = c_mean - features_mean.dot(&beta);
    Ok(QuadraticFit { hessian, gradient, center, intercept, r2, rmse, ridge: used_ridge, rank })
}

/// Nearest PSD matrix in the Frobenius norm: negative eigenvalues set to zero.
pub fn project_psd(h: DMatrix<f64>) -> DMatrix<f64> {
    let eig = SymmetricEigen::new(h);
    let clipped = eig.eigenvalues.map(|v| v.max(0.0));
    symmetrize(&eig.eigenvectors * DMatrix::from_diagonal(&clipped) * eig.eigenvectors.transpose())
}

/// `A (r, d)` mapping centred samples to whitened coordinates with unit variance, one row per
/// principal direction whose variance is above the floor.
fn whitening_matrix(xc: &DMatrix<f64>) -> DMatrix<f64> {
    let samples = xc.nrows() as f64;
    let d = xc.ncols();
    let cov = dense::gram(xc) / samples;
    let eig = SymmetricEigen::new(cov);
    let largest = eig.eigenvalues.max();
    let kept: Vec<usize> = if largest > 0.0 {
        (0..d).filter(|&i| eig.eigenvalues[i] > RELATIVE_VARIANCE_FLOOR * largest).collect()
    } else {
        Vec::new()
    };
    let mut a = DMatrix::zeros(kept.len(), d);
    for (row, &i) in kept.iter().enumerate() {
        let scale = 1.0 / eig.eigenvalues[i].sqrt();
        for j in 0..d {
            a[(row, j)] = eig.eigenvectors[(j, i)] * scale;
        }
    }
    a
}

/// Columns `w_i`, then `w_i w_j` for `i <= j` (halved on the diagonal), row-major in `(i, j)`.
fn quadratic_features(w: &DMatrix<f64>) -> DMatrix<f64> {
    let (samples, r) = w.shape();
    let mut phi = DMatrix::zeros(samples, r + r * (r + 1) / 2);
    let (w, out) = (w.as_slice(), phi.as_mut_slice());
    // Column by column: contiguous in the column-major storage.
    out[..samples * r].copy_from_slice(&w[..samples * r]);
    let mut q = r;
    for i in 0..r {
        let wi = &w[i * samples..(i + 1) * samples];
        for j in i..r {
            let wj = &w[j * samples..(j + 1) * samples];
            let scale = if i == j { 0.5 } else { 1.0 };
            for ((o, a), b) in out[q * samples..(q + 1) * samples].iter_mut().zip(wi).zip(wj) {
                *o = scale * a * b;
            }
            q += 1;
        }
    }
    phi
}

fn ridge_solve(phi: &DMatrix<f64>, y: &DVector<f64>, lambda: f64) -> DVector<f64> {
    let mut gram = dense::gram(phi);
    for i in 0..gram.nrows() {
        gram[(i, i)] += lambda;
    }
    let (samples, p) = phi.shape();
    let mut rhs = DMatrix::zeros(p, 1);
    dense::tr_mul8_into(samples, p, 1, phi.as_slice(), y.as_slice(), rhs.as_mut_slice());
    match cholesky_solve(&gram, &rhs) {
        Some(solution) => DVector::from_column_slice(solution.as_slice()),
        None => {
            gram.svd(true, true).solve(&rhs, 1e-12).map_or_else(|_| DVector::zeros(p), |s| s.column(0).into_owned())
        }
    }
}

/// Ridge regression with the ridge minimising GCV over `s_max^2 * 10^(-12 + k/4)`, `k = 0..48`.
fn gcv_solve(phi: &DMatrix<f64>, y: &DVector<f64>) -> (DVector<f64>, f64) {
    let samples = phi.nrows() as f64;
    let p = phi.ncols();
    if p == 0 {
        return (DVector::zeros(0), 0.0);
    }
    let svd = SVD::new(phi.clone(), true, true);
    let u = svd.u.as_ref().expect("SVD computed with U");
    let v_t = svd.v_t.as_ref().expect("SVD computed with V'");
    let s = &svd.singular_values;
    let s_max = s.max();
    if s_max <= 0.0 {
        return (DVector::zeros(p), 0.0);
    }
    let uty = u.tr_mul(y);
    // The part of y outside the span of U, computed directly: |y|^2 - |U'y|^2 loses every digit
    // when p >= N and the residual tends to zero.
    let outside = (y - u * &uty).norm_squared();
    let mut best = (f64::INFINITY, s_max * s_max);
    for k in 0..=48 {
        let lambda = s_max * s_max * 10f64.powf(-12.0 + 0.25 * k as f64);
        let mut ss_res = outside;
        let mut df = 0.0;
        for i in 0..s.len() {
            let s2 = s[i] * s[i];
            let shrink = lambda / (s2 + lambda);
            ss_res += (shrink * uty[i]).powi(2);
            df += s2 / (s2 + lambda);
        }
        let dof_left = samples - 1.0 - df;
        if dof_left <= 0.0 {
            continue;
        }
        let gcv = samples * ss_res / (dof_left * dof_left);
        if gcv < best.0 {
            best = (gcv, lambda);
        }
    }
    let lambda = best.1;
    let scaled = DVector::from_fn(s.len(), |i, _| s[i] / (s[i] * s[i] + lambda) * uty[i]);
    (v_t.tr_mul(&scaled), lambda)
}

fn features_mean(features: &DMatrix<f64>) -> DVector<f64> {
    let rows = features.nrows();
    let data = features.as_slice();
    DVector::from_fn(features.ncols(), |j, _| data[j * rows..(j + 1) * rows].iter().sum::<f64>() / rows as f64)
}

/// Column means and the centred matrix.
fn centre(x: &DMatrix<f64>) -> (DVector<f64>, DMatrix<f64>) {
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
fn root_weights(weights: Option<&[f64]>) -> Option<Vec<f64>> {
    weights.map(|w| {
        let mean = w.iter().sum::<f64>() / w.len() as f64;
        w.iter().map(|v| (v / mean).sqrt()).collect()
    })
}

/// [`centre`] with weights: weighted column means, and the centred rows scaled by `sqrt(w)`
/// with the weights scaled to mean 1, so that `X'X / N` is the weighted covariance.
fn centre_weighted(x: &DMatrix<f64>, weights: Option<&[f64]>) -> (DVector<f64>, DMatrix<f64>) {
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
fn noise_scale(batch: &Batch, ss_res: f64, parameters: usize, width: usize) -> f64 {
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

fn mean_and_covariance(x: &DMatrix<f64>, weights: Option<&[f64]>) -> (DVector<f64>, DMatrix<f64>) {
    let (mean, xc) = centre_weighted(x, weights);
    let cov = dense::gram(&xc) / x.nrows() as f64;
    (mean, cov)
}

/// `x_t` of every sample, `(N, n)`.
fn state_matrix(batch: &Batch, t: usize) -> DMatrix<f64> {
    DMatrix::from_fn(batch.n_samples, batch.state_dim, |i, j| batch.state(i, t)[j])
}

/// `z_t = [x_t; u_t]` of every sample, `(N, n+m)`.
fn joint_matrix(batch: &Batch, t: usize) -> DMatrix<f64> {
    let n = batch.state_dim;
    DMatrix::from_fn(batch.n_samples, n + batch.action_dim, |i, j| {
        if j < n {
            batch.state(i, t)[j]
        } else {
            batch.action(i, t)[j - n]
        }
    })
}

fn cost_column(batch: &Batch, t: usize) -> DVector<f64> {
    DVector::from_fn(batch.n_samples, |i, _| batch.cost(i, t))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, SeedableRng};
    use rand_distr::{Distribution, StandardNormal};

    fn gaussian_matrix(rng: &mut StdRng, rows: usize, cols: usize, scale: f64) -> DMatrix<f64> {
        DMatrix::from_fn(rows, cols, |_, _| {
            let z: f64 = StandardNormal.sample(rng);
            scale * z
        })
    }

    #[test]
    fn dynamics_fit_is_exact_on_noise_free_data() {
        let mut rng = StdRng::seed_from_u64(1);
        let (samples, n, m) = (30, 3, 2);
        let z = gaussian_matrix(&mut rng, samples, n + m, 2.0);
        let f_true = gaussian_matrix(&mut rng, n, n + m, 1.0);
        let offset = DVector::from_vec(vec![1.0, -2.0, 0.5]);
        let y = DMatrix::from_fn(samples, n, |i, j| (f_true.row(j) * z.row(i).transpose())[0] + offset[j]);
        let (f_mat, f_vec, cov) = fit_dynamics_step(&z, &y, 0.0, 0, z.nrows(), None).unwrap();
        assert!((&f_mat - &f_true).amax() < 1e-10);
        assert!((&f_vec - &offset).amax() < 1e-10);
        assert!(cov.amax() < 1e-18);
    }

    #[test]
    fn dynamics_ridge_is_relative_to_the_exploration() {
        // At 1e-4 exploration an absolute ridge of 1e-6 would shrink F to a tenth; ours does not.
        let mut rng = StdRng::seed_from_u64(5);
        let z = gaussian_matrix(&mut rng, 8, 2, 1e-4);
        let y = DMatrix::from_fn(8, 1, |i, _| 2.0 * z[(i, 0)] - z[(i, 1)]);
        let (f_mat, _, _) = fit_dynamics_step(&z, &y, 1e-6, 0, z.nrows(), None).unwrap();
        assert!((f_mat[(0, 0)] - 2.0).abs() < 1e-4 && (f_mat[(0, 1)] + 1.0).abs() < 1e-4, "{f_mat}");
    }

    #[test]
    fn a_start_that_cannot_be_determined_gives_way_to_the_actions() {
        // x0 (3 columns, measurement noise only) and u (3 columns), y = 2 u. With 9 samples the
        // 7 parameters of [x0; u; 1] are determined with samples to spare: x0 stays.
        let mut rng = StdRng::seed_from_u64(9);
        let x0 = gaussian_matrix(&mut rng, 9, 3, 1e-3);
        let u = gaussian_matrix(&mut rng, 9, 3, 1.0);
        let z = DMatrix::from_fn(9, 6, |i, j| if j < 3 { x0[(i, j)] } else { u[(i, j - 3)] });
        let y = &u * 2.0;
        let (f_mat, _, _) = fit_dynamics_step(&z, &y, 1e-6, 3, z.nrows(), None).unwrap();
        assert!((f_mat.columns(3, 3) - DMatrix::identity(3, 3) * 2.0).amax() < 1e-4, "{f_mat}");
        // 5 samples: only u and the intercept (4 parameters) can be determined with one to spare.
        let (z5, y5) = (z.rows(0, 5).into_owned(), y.rows(0, 5).into_owned());
        let (f_mat, _, _) = fit_dynamics_step(&z5, &y5, 1e-6, 3, z5.nrows(), None).unwrap();
        assert_eq!(f_mat.columns(0, 3).amax(), 0.0, "{f_mat}");
        assert!((f_mat.columns(3, 3) - DMatrix::identity(3, 3) * 2.0).amax() < 1e-4, "{f_mat}");
        // Without optional columns the same 5 samples give a ridge-shrunk, wrong u part.
        let (f_all, _, _) = fit_dynamics_step(&z5, &y5, 1e-6, 0, z5.nrows(), None).unwrap();
        assert!((f_all.columns(3, 3) - DMatrix::identity(3, 3) * 2.0).amax() > 1e-3, "{f_all}");
    }

    #[test]
    fn quadratic_fit_is_exact_on_noise_free_data_and_drops_constant_columns() {
        let mut rng = StdRng::seed_from_u64(2);
        let (samples, d) = (40, 4);
        let mut x = gaussian_matrix(&mut rng, samples, d, 3.0);
        x.column_mut(3).fill(7.0); // a direction with no variance
        let root = gaussian_matrix(&mut rng, 3, 3, 1.0);
        let h3 = &root * root.transpose() - DMatrix::identity(3, 3) * 0.5; // indefinite
        let g3 = DVector::from_vec(vec![0.3, -1.0, 2.0]);
        let c = DVector::from_fn(samples, |i, _| {
            let xi = x.row(i).columns(0, 3).transpose();
            4.0 + g3.dot(&xi) + 0.5 * (xi.transpose() * &h3 * &xi)[0]
        });
        let fit = fit_quadratic(&x, &c, Ridge::Fixed(0.0), false, None).unwrap();
        assert_eq!(fit.rank, 3);
        assert!(fit.r2 > 1.0 - 1e-12);
        let (h, b) = fit.absolute();
        assert!((h.view((0, 0), (3, 3)) - &h3).amax() < 1e-7, "{h}");
        assert!((b.rows(0, 3) - &g3).amax() < 1e-7);
        assert!(h.row(3).amax() < 1e-12 && h.column(3).amax() < 1e-12);
        // The projected Hessian is PSD and closest in Frobenius norm.
        let projected = fit_quadratic(&x, &c, Ridge::Fixed(0.0), true, None).unwrap().hessian;
        assert!(SymmetricEigen::new(projected).eigenvalues.min() > -1e-10);
    }

    #[test]
    fn gcv_recovers_an_exact_quadratic() {
        let mut rng = StdRng::seed_from_u64(3);
        let (samples, d) = (60, 3);
        let x = gaussian_matrix(&mut rng, samples, d, 1.0);
        let c = DVector::from_fn(samples, |i, _| x[(i, 0)] * x[(i, 1)] + 2.0 * x[(i, 2)] - 1.0);
        let fit = fit_quadratic(&x, &c, Ridge::Gcv, false, None).unwrap();
        assert!(fit.r2 > 1.0 - 1e-6, "r2 {}", fit.r2);
        assert!((fit.hessian[(0, 1)] - 1.0).abs() < 1e-3);
    }

    #[test]
    fn too_few_samples_is_an_error() {
        let mut rng = StdRng::seed_from_u64(4);
        let x = gaussian_matrix(&mut rng, 20, 7, 1.0);
        let c = DVector::from_fn(20, |i, _| x[(i, 0)]);
        assert!(matches!(fit_quadratic(&x, &c, Ridge::Fixed(1e-6), true, None), Err(CoreError::TooFewSamples { .. })));
    }

    /// Rows of `x` repeated `counts[i]` times: an integer weight is that many copies of a sample.
    fn repeated(x: &DMatrix<f64>, counts: &[usize]) -> DMatrix<f64> {
        let rows: Vec<usize> = counts.iter().enumerate().flat_map(|(i, &c)| std::iter::repeat_n(i, c)).collect();
        DMatrix::from_fn(rows.len(), x.ncols(), |r, j| x[(rows[r], j)])
    }

    #[test]
    fn weighted_dynamics_fit_is_the_fit_on_repeated_samples() {
        let mut rng = StdRng::seed_from_u64(11);
        let (samples, n, m) = (12, 3, 2);
        let z = gaussian_matrix(&mut rng, samples, n + m, 1.0);
        // Noisy and nonlinear, so that the weights change the answer.
        let y = DMatrix::from_fn(samples, n, |i, j| z[(i, j)] * z[(i, 4)] + z[(i, 0)].powi(2) - 0.3 * j as f64);
        let counts = [1, 2, 3, 1, 1, 4, 2, 1, 1, 3, 1, 2];
        let weights: Vec<f64> = counts.iter().map(|&c| c as f64).collect();
        for (ridge, optional) in [(0.0, 0), (1e-3, 0), (1e-6, n)] {
            let (f_w, v_w, cov_w) = fit_dynamics_step(&z, &y, ridge, optional, samples, Some(&weights)).unwrap();
            let (f_r, v_r, cov_r) =
                fit_dynamics_step(&repeated(&z, &counts), &repeated(&y, &counts), ridge, optional, samples, None)
                    .unwrap();
            assert!((&f_w - &f_r).amax() < 1e-10, "ridge {ridge}");
            assert!((&v_w - &v_r).amax() < 1e-10);
            assert!((&cov_w - &cov_r).amax() < 1e-10);
            let (f_1, _, _) = fit_dynamics_step(&z, &y, ridge, optional, samples, Some(&[1.0; 12])).unwrap();
            let (f_u, _, _) = fit_dynamics_step(&z, &y, ridge, optional, samples, None).unwrap();
            assert!((&f_1 - &f_u).amax() < 1e-12);
        }
        // Scaling every weight changes nothing.
        let scaled: Vec<f64> = weights.iter().map(|w| w * 0.01).collect();
        let (f_s, _, _) = fit_dynamics_step(&z, &y, 1e-6, 0, samples, Some(&scaled)).unwrap();
        let (f_w, _, _) = fit_dynamics_step(&z, &y, 1e-6, 0, samples, Some(&weights)).unwrap();
        assert!((&f_s - &f_w).amax() < 1e-10);
    }

    #[test]
    fn weighted_quadratic_fit_is_the_fit_on_repeated_samples() {
        let mut rng = StdRng::seed_from_u64(12);
        let (samples, d) = (30, 3);
        let x = gaussian_matrix(&mut rng, samples, d, 1.0);
        let c = DVector::from_fn(samples, |i, _| (x[(i, 0)] * x[(i, 1)]).powi(2) + x[(i, 2)].powi(3));
        let counts: Vec<usize> = (0..samples).map(|i| 1 + i % 4).collect();
        let weights: Vec<f64> = counts.iter().map(|&c| c as f64).collect();
        let c_rep = DVector::from_column_slice(
            repeated(&DMatrix::from_column_slice(samples, 1, c.as_slice()), &counts).as_slice(),
        );
        // The weights are scaled to mean 1: a fixed ridge on N weighted rows is that ridge times
        // (sum of counts / N) on the repeated rows.
        let rows = counts.iter().sum::<usize>() as f64 / samples as f64;
        for (lambda, psd) in [(0.0, false), (1e-3, true)] {
            let w = fit_quadratic(&x, &c, Ridge::Fixed(lambda), psd, Some(&weights)).unwrap();
            let r = fit_quadratic(&repeated(&x, &counts), &c_rep, Ridge::Fixed(lambda * rows), psd, None).unwrap();
            assert!((&w.hessian - &r.hessian).amax() < 1e-8, "ridge {lambda}");
            assert!((&w.gradient - &r.gradient).amax() < 1e-8);
            assert!((&w.center - &r.center).amax() < 1e-10);
            assert!((w.intercept - r.intercept).abs() < 1e-8);
            assert!((w.r2 - r.r2).abs() < 1e-10 && (w.rmse - r.rmse).abs() < 1e-10);
        }
    }
}
