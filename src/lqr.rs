//! The backward pass of KL-constrained iLQG: LQR on the surrogate cost `l/eta - log p_old(u|x)`.
//!
//! Notation: state `x` (n), action `u` (m), `z = [x; u]`, horizon `T`. With the old controller
//! `u ~ N(K_old x + k_old, S_old)`, `P_old = S_old^-1` and `M_t = [-K_old, I]`:
//!
//! ```text
//! Q_zz = C_t/eta + M_t' P_old M_t + F_t' V_{t+1} F_t
//! q_z  = c_t/eta - M_t' P_old k_old + F_t' (V_{t+1} f_t + v_{t+1})
//! K_t = -Q_uu^-1 Q_ux,  k_t = -Q_uu^-1 q_u,  S_t = Q_uu^-1   (maximum-entropy solution)
//! V_t = Q_xx + Q_xu K_t (symmetrised),  v_t = q_x + Q_xu k_t
//! ```
//!
//! starting from `V_T = C_T/eta`, `v_T = c_T/eta`. `Q_uu` is factored once by Cholesky; the new
//! covariance, its square root and its precision all come from that factor.

use nalgebra::{Cholesky, DMatrix, DVector, Dyn};

use crate::controller::LinearGaussian;
use crate::dense::{cholesky_solve, dot, gemm, mul_into, symmetrize, tr_mul_into, tr_mul_vec_into};
use crate::error::{CoreError, Result};
use crate::model::LocalModel;
use crate::validate::check_result;

/// One backward step's result: the new controller's step `t` and the value function at `t`.
pub struct Step {
    pub gain: DMatrix<f64>,
    pub offset: DVector<f64>,
    /// `Q_uu = S_t^-1` and its Cholesky factor.
    pub q_uu: DMatrix<f64>,
    pub q_uu_factor: Cholesky<f64, Dyn>,
    pub value_xx: DMatrix<f64>,
    pub value_x: DVector<f64>,
}

/// The eta-independent terms of `-log p_old(u|x)` at one step:
/// `M'PM = [[K'PK, -K'P], [-PK, P]]` `(n+m, n+m)` and `-M'P k_old = [K'P k_old; -P k_old]`.
#[derive(Debug, Clone)]
pub struct KlTerms {
    pub zz: DMatrix<f64>,
    pub z: DVector<f64>,
}

impl KlTerms {
    /// From the old controller's `K (m, n)`, `k (m,)` and precision `P (m, m)`.
    pub fn new(old_gain: &DMatrix<f64>, old_offset: &DVector<f64>, old_precision: &DMatrix<f64>) -> Self {
        let (m, n) = old_gain.shape();
        let p = old_precision;
        let mut pk = DMatrix::zeros(m, n);
        mul_into(p, old_gain, &mut pk);
        let mut kpk = DMatrix::zeros(n, n);
        tr_mul_into(old_gain, &pk, &mut kpk);
        let p_koff = p * old_offset;
        let mut zz = DMatrix::zeros(n + m, n + m);
        zz.view_mut((0, 0), (n, n)).copy_from(&symmetrize(kpk));
        for i in 0..m {
            for j in 0..n {
                zz[(n + i, j)] = -pk[(i, j)];
                zz[(j, n + i)] = -pk[(i, j)];
            }
        }
        zz.view_mut((n, n), (m, m)).copy_from(p);
        let mut z = DVector::zeros(n + m);
        tr_mul_vec_into(old_gain, p_koff.as_slice(), &mut z.as_mut_slice()[..n]);
        for i in 0..m {
            z[n + i] = -p_koff[i];
        }
        Self { zz, z }
    }

    /// The terms of every step of a controller.
    pub fn of(prev: &LinearGaussian) -> Vec<Self> {
        (0..prev.horizon()).map(|t| Self::new(&prev.gains[t], &prev.offsets[t], &prev.precision[t])).collect()
    }
}

/// The inputs of one backward step at time `t`.
pub struct StepInputs<'a> {
    /// `C_t (n+m, n+m)`, `c_t (n+m,)`.
    pub cost_zz: &'a DMatrix<f64>,
    pub cost_z: &'a DVector<f64>,
    /// `F_t (n, n+m)`, `f_t (n,)`.
    pub dyn_matrix: &'a DMatrix<f64>,
    pub dyn_offset: &'a DVector<f64>,
    /// The old controller's terms at `t`.
    pub kl: &'a KlTerms,
}

/// Scratch space of the backward pass, allocated once per pass.
struct Workspace {
    vf: DMatrix<f64>,
    q_zz: DMatrix<f64>,
    q_z: DVector<f64>,
    w: DVector<f64>,
}

impl Workspace {
    fn new(n: usize, m: usize) -> Self {
        Self {
            vf: DMatrix::zeros(n, n + m),
            q_zz: DMatrix::zeros(n + m, n + m),
            q_z: DVector::zeros(n + m),
            w: DVector::zeros(n),
        }
    }
}

/// One backward step given `V_{t+1} (n, n)` and `v_{t+1} (n,)`.
///
/// # Errors
/// `NotPositiveDefinite { step, eta }` when `Q_uu` has no Cholesky factor.
pub fn step(inputs: &StepInputs, value_xx: &DMatrix<f64>, value_x: &DVector<f64>, eta: f64, t: usize) -> Result<Step> {
    let n = value_xx.nrows();
    let m = inputs.dyn_matrix.ncols() - n;
    step_in(&mut Workspace::new(n, m), inputs, value_xx, value_x, eta, t)
}

fn step_in(
    ws: &mut Workspace,
    inputs: &StepInputs,
    value_xx: &DMatrix<f64>,
    value_x: &DVector<f64>,
    eta: f64,
    t: usize,
) -> Result<Step> {
    let n = value_xx.nrows();
    let nm = inputs.dyn_matrix.ncols();
    let m = nm - n;
    let f = inputs.dyn_matrix.as_slice();
    let inv_eta = 1.0 / eta;

    // Q_zz = F'(V F) + C/eta + M'PM (symmetric: the lower triangle, mirrored),
    // q_z = F'(V f + v) + c/eta - M'P k_old.
    gemm(n, n, nm, value_xx.as_slice(), f, ws.vf.as_mut_slice());
    let (vf, q, c, kl) = (ws.vf.as_slice(), ws.q_zz.as_mut_slice(), inputs.cost_zz.as_slice(), inputs.kl.zz.as_slice());
    for j in 0..nm {
        for i in j..nm {
            let value = dot(&f[i * n..(i + 1) * n], &vf[j * n..(j + 1) * n]) + c[i + j * nm] * inv_eta + kl[i + j * nm];
            q[i + j * nm] = value;
            q[j + i * nm] = value;
        }
    }
    gemm(n, n, 1, value_xx.as_slice(), inputs.dyn_offset.as_slice(), ws.w.as_mut_slice());
    ws.w += value_x;
    tr_mul_vec_into(inputs.dyn_matrix, ws.w.as_slice(), ws.q_z.as_mut_slice());
    for ((q, c), k) in ws.q_z.iter_mut().zip(inputs.cost_z.iter()).zip(inputs.kl.z.iter()) {
        *q += c * inv_eta + k;
    }

    let q = ws.q_zz.as_slice();
    let q_uu = DMatrix::from_fn(m, m, |i, j| q[(n + i) + (n + j) * nm]);
    let q_ux = DMatrix::from_fn(m, n, |i, j| q[(n + i) + j * nm]);
    let chol = Cholesky::new(q_uu.clone()).ok_or(CoreError::NotPositiveDefinite { step: t, eta })?;
    let l = chol.l_dirty().as_slice();
    let mut gain = q_ux.clone();
    cholesky_solve(m, l, gain.as_mut_slice(), n);
    gain.neg_mut();
    let mut offset = DVector::from_column_slice(&ws.q_z.as_slice()[n..]);
    cholesky_solve(m, l, offset.as_mut_slice(), 1);
    offset.neg_mut();
    if !(gain.iter().all(|v| v.is_finite()) && offset.iter().all(|v| v.is_finite())) {
        return Err(CoreError::NotPositiveDefinite { step: t, eta });
    }

    // V = Q_xx + Q_xu K (symmetric: the lower triangle, mirrored), v = q_x + Q_xu k.
    let (qux, g) = (q_ux.as_slice(), gain.as_slice());
    let mut value_xx_t = DMatrix::zeros(n, n);
    let v = value_xx_t.as_mut_slice();
    for j in 0..n {
        for i in j..n {
            let value = q[i + j * nm] + dot(&qux[i * m..(i + 1) * m], &g[j * m..(j + 1) * m]);
            v[i + j * n] = value;
            v[j + i * n] = value;
        }
    }
    let mut value_x_t = DVector::zeros(n);
    tr_mul_vec_into(&q_ux, offset.as_slice(), value_x_t.as_mut_slice());
    for (v, q) in value_x_t.iter_mut().zip(&ws.q_z.as_slice()[..n]) {
        *v += q;
    }
    Ok(Step { gain, offset, q_uu, q_uu_factor: chol, value_xx: value_xx_t, value_x: value_x_t })
}

/// The backward pass: the controller minimising `E[l]/eta - E[log p_old] - H(p)` under the model.
///
/// Shapes: the model has `T` steps of `(n, n+m)` dynamics; `prev` is `(T, m, n)`.
///
/// # Errors
/// `Invalid` for a non-positive or non-finite `eta`, `Shape` when `prev` does not match the
/// model, `NotPositiveDefinite { step, eta }` when `Q_uu` is not positive definite.
pub fn backward(model: &LocalModel, prev: &LinearGaussian, eta: f64) -> Result<LinearGaussian> {
    model.check_controller("prev", prev)?;
    backward_with(model, &KlTerms::of(prev), eta)
}

/// [`backward`] with the old controller's terms computed once (the eta search calls it often).
///
/// # Errors
/// As [`backward`].
pub fn backward_with(model: &LocalModel, kl: &[KlTerms], eta: f64) -> Result<LinearGaussian> {
    if !(eta.is_finite() && eta > 0.0) {
        return Err(crate::error::invalid("eta", format!("expected a positive finite number, got {eta}")));
    }
    let horizon = model.horizon();
    let (n, m) = (model.state_dim(), model.action_dim());
    let mut ws = Workspace::new(n, m);
    let mut value_xx = &model.final_xx / eta;
    let mut value_x = &model.final_x / eta;
    let mut gains = Vec::with_capacity(horizon);
    let mut offsets = Vec::with_capacity(horizon);
    let mut factors = Vec::with_capacity(horizon);
    for t in (0..horizon).rev() {
        let inputs = StepInputs {
            cost_zz: &model.cost_zz[t],
            cost_z: &model.cost_z[t],
            dyn_matrix: &model.dyn_matrix[t],
            dyn_offset: &model.dyn_offset[t],
            kl: &kl[t],
        };
        let out = step_in(&mut ws, &inputs, &value_xx, &value_x, eta, t)?;
        gains.push(out.gain);
        offsets.push(out.offset);
        factors.push((out.q_uu, out.q_uu_factor));
        value_xx = out.value_xx;
        value_x = out.value_x;
    }
    gains.reverse();
    offsets.reverse();
    factors.reverse();
    let controller = LinearGaussian::from_precision_factors(gains, offsets, factors);
    check_result("backward pass", controller.values())?;
    Ok(controller)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `x' = a x + b u` for one step, final cost `1/2 q x^2 + c x`, no stage cost.
    fn scalar_model(a: f64, b: f64, q: f64, c: f64) -> LocalModel {
        LocalModel {
            dyn_matrix: vec![DMatrix::from_row_slice(1, 2, &[a, b])],
            dyn_offset: vec![DVector::zeros(1)],
            dyn_cov: vec![DMatrix::zeros(1, 1)],
            cost_zz: vec![DMatrix::zeros(2, 2)],
            cost_z: vec![DVector::zeros(2)],
            final_xx: DMatrix::from_element(1, 1, q),
            final_x: DVector::from_element(1, c),
            x0_mean: DVector::zeros(1),
            x0_cov: DMatrix::zeros(1, 1),
        }
    }

    /// Scalar system x' = a x + b u, cost 1/2 q x^2 at the end only, T = 1: the optimal
    /// gain for eta -> 0 is K = -a/b (drive x_1 to 0), offset k = 0.
    #[test]
    fn scalar_one_step_lqr() {
        let (a, b, q) = (0.9, 0.5, 2.0);
        let model = scalar_model(a, b, q, 0.0);
        let prev = LinearGaussian::initial(1, 1, &DVector::zeros(1), 1.0).unwrap();
        let eta = 1e-9;
        let out = backward(&model, &prev, eta).unwrap();
        // Exact: Q_uu = b^2 q / eta + 1, Q_ux = a b q / eta.
        let q_uu = b * b * q / eta + 1.0;
        assert!((out.gains[0][(0, 0)] + a * b * q / eta / q_uu).abs() < 1e-12);
        assert!((out.gains[0][(0, 0)] + a / b).abs() < 1e-6);
        assert!((out.cov[0][(0, 0)] - 1.0 / q_uu).abs() < 1e-20);
        assert!(out.offsets[0][0].abs() < 1e-15);
    }

    #[test]
    fn large_eta_returns_the_old_controller() {
        let model = scalar_model(1.0, 1.0, 1.0, -3.0);
        let prev = LinearGaussian::initial(1, 1, &DVector::from_element(1, 0.7), 2.0).unwrap();
        let out = backward(&model, &prev, 1e14).unwrap();
        assert!((out.offsets[0][0] - 0.7).abs() < 1e-10);
        assert!((out.cov[0][(0, 0)] - 2.0).abs() < 1e-10);
    }

    #[test]
    fn indefinite_cost_is_a_typed_error() {
        let model = scalar_model(1.0, 1.0, -1.0, 0.0);
        let prev = LinearGaussian::initial(1, 1, &DVector::zeros(1), 1.0).unwrap();
        assert_eq!(backward(&model, &prev, 0.5).unwrap_err(), CoreError::NotPositiveDefinite { step: 0, eta: 0.5 });
        assert!(backward(&model, &prev, 2.0).is_ok());
    }
}
