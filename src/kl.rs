//! State marginals under the fitted linear-Gaussian dynamics and the trajectory KL divergence.
//!
//! Notation: state `x` (n), action `u` (m), horizon `T`. Both trajectory distributions share the
//! dynamics and the start distribution, so
//! `KL(p_new(tau) || p_old(tau)) = sum_t E_{x_t ~ p_new}[ KL(p_new(u|x_t) || p_old(u|x_t)) ]`,
//! and for Gaussian conditionals with means `K x + k`, with `dK = K_new - K_old`,
//! `dmu = dK mu_t + k_new - k_old`:
//!
//! ```text
//! KL_t = 1/2 [ tr(P_old S_new) - m + log det S_old - log det S_new
//!              + dmu' P_old dmu + tr(dK' P_old dK Sigma_t) ]
//! ```
//!
//! where `x_t ~ N(mu_t, Sigma_t)` is propagated through `x_{t+1} = F_t [x; u] + f_t + w_t`,
//! `w_t ~ N(0, dyn_cov_t)`, starting from `N(x0_mean, x0_cov)`.

use nalgebra::{DMatrix, DVector};

use crate::controller::LinearGaussian;
use crate::dense::{dot, frobenius_dot, gemm, mul_into, mul_tr_into, mul_vec_into, symmetrize};
use crate::error::Result;
use crate::model::LocalModel;
use crate::validate::check_result;

/// Means `(T+1, n)` and covariances `(T+1, n, n)` of the state marginals under `controller`.
///
/// # Errors
/// `Shape` when the controller does not match the model.
pub fn state_marginals(model: &LocalModel, controller: &LinearGaussian) -> Result<Vec<(DVector<f64>, DMatrix<f64>)>> {
    model.check_controller("controller", controller)?;
    let mut ws = Propagation::new(model.state_dim(), model.action_dim());
    let mut marginals = Vec::with_capacity(model.horizon() + 1);
    let mut mean = model.x0_mean.clone();
    let mut cov = model.x0_cov.clone();
    for t in 0..model.horizon() {
        marginals.push((mean.clone(), cov.clone()));
        ws.step(model, controller, t, &mut mean, &mut cov);
    }
    marginals.push((mean, cov));
    let values = marginals.iter().flat_map(|(mean, cov)| mean.iter().chain(cov.iter()).copied());
    check_result("state marginals", values)?;
    Ok(marginals)
}

/// `KL(p_new(tau) || p_old(tau))` under the model's dynamics; `>= 0`.
///
/// # Errors
/// `Shape` when either controller does not match the model.
pub fn kl_divergence(new: &LinearGaussian, prev: &LinearGaussian, model: &LocalModel) -> Result<f64> {
    model.check_controller("new", new)?;
    model.check_controller("prev", prev)?;
    let (n, m) = (model.state_dim(), model.action_dim());
    let mut ws = Propagation::new(n, m);
    let mut mean = model.x0_mean.clone();
    let mut cov = model.x0_cov.clone();
    let mut d_gain = DMatrix::zeros(m, n);
    let mut d_mean = DVector::zeros(m);
    let mut p_dgain = DMatrix::zeros(m, n);
    let mut dgain_cov = DMatrix::zeros(m, n);
    let mut p_dmean = vec![0.0; m];
    let mut total = 0.0;
    for t in 0..model.horizon() {
        let p_old = &prev.precision[t];
        d_gain.copy_from(&new.gains[t]);
        d_gain -= &prev.gains[t];
        mul_vec_into(&d_gain, mean.as_slice(), d_mean.as_mut_slice());
        d_mean += &new.offsets[t];
        d_mean -= &prev.offsets[t];
        let trace_cov = frobenius_dot(p_old, &new.cov[t]);
        // tr(dK' P dK Sigma) = sum((P dK) .* (dK Sigma)).
        mul_into(p_old, &d_gain, &mut p_dgain);
        mul_into(&d_gain, &cov, &mut dgain_cov);
        let gain_term = frobenius_dot(&p_dgain, &dgain_cov);
        mul_vec_into(p_old, d_mean.as_slice(), &mut p_dmean);
        let mean_term = dot(d_mean.as_slice(), &p_dmean);
        total += 0.5 * (trace_cov - m as f64 + prev.log_det_cov[t] - new.log_det_cov[t] + mean_term + gain_term);
        ws.step(model, new, t, &mut mean, &mut cov);
    }
    check_result("KL divergence", [total])?;
    Ok(total.max(0.0))
}

/// Scratch space of the marginal propagation, allocated once per pass.
struct Propagation {
    closed_loop: DMatrix<f64>,
    closed_cov: DMatrix<f64>,
    fu_a: DMatrix<f64>,
    next_mean: Vec<f64>,
    scratch: Vec<f64>,
}

impl Propagation {
    fn new(n: usize, m: usize) -> Self {
        Self {
            closed_loop: DMatrix::zeros(n, n),
            closed_cov: DMatrix::zeros(n, n),
            fu_a: DMatrix::zeros(n, m),
            next_mean: vec![0.0; n],
            scratch: vec![0.0; n],
        }
    }

    /// `N(mu_t, Sigma_t) -> N(mu_{t+1}, Sigma_{t+1})` in place:
    /// `x_{t+1} = (F_x + F_u K) x + F_u (k + A eps) + f + w`.
    fn step(
        &mut self,
        model: &LocalModel,
        controller: &LinearGaussian,
        t: usize,
        mean: &mut DVector<f64>,
        cov: &mut DMatrix<f64>,
    ) {
        let n = mean.len();
        let m = controller.action_dim();
        let f = model.dyn_matrix[t].as_slice();
        let (f_x, f_u) = f.split_at(n * n); // column-major: the first n columns are F_x
        gemm(n, m, n, f_u, controller.gains[t].as_slice(), self.closed_loop.as_mut_slice());
        for (c, fx) in self.closed_loop.as_mut_slice().iter_mut().zip(f_x) {
            *c += fx;
        }
        mul_vec_into(&self.closed_loop, mean.as_slice(), &mut self.next_mean);
        gemm(n, m, 1, f_u, controller.offsets[t].as_slice(), &mut self.scratch);
        for ((x, a), b) in self.next_mean.iter_mut().zip(&self.scratch).zip(model.dyn_offset[t].iter()) {
            *x += a + b;
        }
        mean.as_mut_slice().copy_from_slice(&self.next_mean);
        gemm(n, m, m, f_u, controller.sqrt_cov[t].as_slice(), self.fu_a.as_mut_slice());
        mul_into(&self.closed_loop, cov, &mut self.closed_cov);
        mul_tr_into(&self.closed_cov, &self.closed_loop, cov);
        let mut noise = DMatrix::zeros(n, n);
        mul_tr_into(&self.fu_a, &self.fu_a, &mut noise);
        *cov += &noise;
        *cov += &model.dyn_cov[t];
        let symmetric = symmetrize(std::mem::replace(cov, DMatrix::zeros(0, 0)));
        *cov = symmetric;
    }
}

/// Expected value of the model's quadratic cost (constants dropped) under `controller`:
/// `sum_t E[1/2 z'C_t z + c_t'z] + E[1/2 x_T'C_T x_T + c_T'x_T]`. Differences of it between two
/// controllers under one model are the model's predicted improvement.
///
/// # Errors
/// `Shape` when the controller does not match the model.
pub fn expected_cost(model: &LocalModel, controller: &LinearGaussian) -> Result<f64> {
    let marginals = state_marginals(model, controller)?;
    let n = model.state_dim();
    let m = model.action_dim();
    let mut total = 0.0;
    for (t, (mean, cov)) in marginals.iter().enumerate().take(model.horizon()) {
        let gain = &controller.gains[t];
        let mut z_mean = DVector::zeros(n + m);
        z_mean.rows_mut(0, n).copy_from(mean);
        z_mean.rows_mut(n, m).copy_from(&(gain * mean + &controller.offsets[t]));
        let mut z_cov = DMatrix::zeros(n + m, n + m);
        let k_sigma = gain * cov;
        z_cov.view_mut((0, 0), (n, n)).copy_from(cov);
        z_cov.view_mut((n, 0), (m, n)).copy_from(&k_sigma);
        z_cov.view_mut((0, n), (n, m)).copy_from(&k_sigma.transpose());
        z_cov.view_mut((n, n), (m, m)).copy_from(&(&k_sigma * gain.transpose() + &controller.cov[t]));
        total += quadratic_expectation(&model.cost_zz[t], &model.cost_z[t], &z_mean, &z_cov);
    }
    let (mean, cov) = &marginals[model.horizon()];
    let total = total + quadratic_expectation(&model.final_xx, &model.final_x, mean, cov);
    check_result("expected cost", [total])?;
    Ok(total)
}

/// `E[1/2 y'Hy + b'y]` for `y ~ N(mean, cov)`.
fn quadratic_expectation(h: &DMatrix<f64>, b: &DVector<f64>, mean: &DVector<f64>, cov: &DMatrix<f64>) -> f64 {
    0.5 * h.component_mul(cov).sum() + 0.5 * mean.dot(&(h * mean)) + b.dot(mean)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(horizon: usize) -> LocalModel {
        LocalModel {
            dyn_matrix: vec![DMatrix::from_row_slice(1, 2, &[0.8, 1.0]); horizon],
            dyn_offset: vec![DVector::from_element(1, 0.1); horizon],
            dyn_cov: vec![DMatrix::from_element(1, 1, 0.01); horizon],
            cost_zz: vec![DMatrix::zeros(2, 2); horizon],
            cost_z: vec![DVector::zeros(2); horizon],
            final_xx: DMatrix::zeros(1, 1),
            final_x: DVector::zeros(1),
            x0_mean: DVector::from_element(1, 1.0),
            x0_cov: DMatrix::from_element(1, 1, 0.5),
        }
    }

    #[test]
    fn kl_of_a_controller_with_itself_is_zero() {
        let ctrl = LinearGaussian::new(
            vec![DMatrix::from_element(1, 1, -0.3); 3],
            vec![DVector::from_element(1, 0.2); 3],
            vec![DMatrix::from_element(1, 1, 0.4); 3],
        )
        .unwrap();
        assert!(kl_divergence(&ctrl, &ctrl, &model(3)).unwrap().abs() < 1e-15);
    }

    #[test]
    fn one_step_kl_matches_the_gaussian_formula() {
        // T = 1, same gain: KL = KL(N(k1, s1) || N(k0, s0)) independent of the state.
        let new = LinearGaussian::new(
            vec![DMatrix::zeros(1, 1)],
            vec![DVector::from_element(1, 1.0)],
            vec![DMatrix::from_element(1, 1, 0.5)],
        )
        .unwrap();
        let old = LinearGaussian::new(
            vec![DMatrix::zeros(1, 1)],
            vec![DVector::from_element(1, 0.0)],
            vec![DMatrix::from_element(1, 1, 2.0)],
        )
        .unwrap();
        let expected = 0.5 * (0.5 / 2.0 - 1.0 + (2.0f64 / 0.5).ln() + 1.0 / 2.0);
        assert!((kl_divergence(&new, &old, &model(1)).unwrap() - expected).abs() < 1e-14);
    }

    #[test]
    fn expected_cost_of_a_deterministic_quadratic() {
        let mut m = model(1);
        m.x0_cov = DMatrix::zeros(1, 1);
        m.dyn_cov = vec![DMatrix::zeros(1, 1)];
        m.final_xx = DMatrix::from_element(1, 1, 2.0);
        let ctrl = LinearGaussian::new(
            vec![DMatrix::zeros(1, 1)],
            vec![DVector::from_element(1, 0.5)],
            vec![DMatrix::from_element(1, 1, 0.3)],
        )
        .unwrap();
        // x1 = 0.8 + 0.5 + 0.1 + u-noise (var 0.3): E[x1^2] = 1.4^2 + 0.3.
        assert!((expected_cost(&m, &ctrl).unwrap() - (1.4f64.powi(2) + 0.3)).abs() < 1e-12);
    }

    #[test]
    fn marginals_follow_the_closed_loop() {
        let ctrl = LinearGaussian::new(
            vec![DMatrix::from_element(1, 1, -0.5)],
            vec![DVector::from_element(1, 0.3)],
            vec![DMatrix::from_element(1, 1, 0.2)],
        )
        .unwrap();
        let marg = state_marginals(&model(1), &ctrl).unwrap();
        // x1 = (0.8 - 0.5) x0 + 0.3 + 0.1 + noise.
        assert!((marg[1].0[0] - (0.3 * 1.0 + 0.4)).abs() < 1e-14);
        assert!((marg[1].1[(0, 0)] - (0.09 * 0.5 + 0.2 + 0.01)).abs() < 1e-14);
    }
}
