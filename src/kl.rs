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
use crate::dense::{dot, gemm, gemm_nt, symmetrize_in_place, with_dims, Dims};
use crate::error::Result;
use crate::lqr::Pass;
use crate::model::LocalModel;
use crate::validate::check_result;

/// What the propagation and the KL read of a controller at step `t`, column-major: `K_t (m, n)`,
/// `k_t (m,)`, `A_t (m, m)` with `A_t A_t' = S_t`, `S_t (m, m)`, `log det S_t`.
pub(crate) trait Steps {
    fn gain(&self, t: usize) -> &[f64];
    fn offset(&self, t: usize) -> &[f64];
    fn sqrt_cov(&self, t: usize) -> &[f64];
    fn cov(&self, t: usize) -> &[f64];
    fn log_det_cov(&self, t: usize) -> f64;
}

impl Steps for LinearGaussian {
    fn gain(&self, t: usize) -> &[f64] {
        self.gains[t].as_slice()
    }
    fn offset(&self, t: usize) -> &[f64] {
        self.offsets[t].as_slice()
    }
    fn sqrt_cov(&self, t: usize) -> &[f64] {
        self.sqrt_cov[t].as_slice()
    }
    fn cov(&self, t: usize) -> &[f64] {
        self.cov[t].as_slice()
    }
    fn log_det_cov(&self, t: usize) -> f64 {
        self.log_det_cov[t]
    }
}

impl Steps for Pass {
    fn gain(&self, t: usize) -> &[f64] {
        Pass::gain(self, t)
    }
    fn offset(&self, t: usize) -> &[f64] {
        Pass::offset(self, t)
    }
    fn sqrt_cov(&self, t: usize) -> &[f64] {
        Pass::sqrt_cov(self, t)
    }
    fn cov(&self, t: usize) -> &[f64] {
        Pass::cov(self, t)
    }
    fn log_det_cov(&self, t: usize) -> f64 {
        self.log_det_cov[t]
    }
}

/// Means `(T+1, n)` and covariances `(T+1, n, n)` of the state marginals under `controller`.
///
/// # Errors
/// `Shape` when the controller does not match the model.
pub fn state_marginals(model: &LocalModel, controller: &LinearGaussian) -> Result<Vec<(DVector<f64>, DMatrix<f64>)>> {
    model.check_controller("controller", controller)?;
    let (n, m) = (model.state_dim(), model.action_dim());
    let mut ws = Propagation::new(model);
    let mut marginals = Vec::with_capacity(model.horizon() + 1);
    for t in 0..model.horizon() {
        marginals.push((DVector::from_column_slice(&ws.mean), DMatrix::from_column_slice(n, n, &ws.cov)));
        with_dims!(n, m, propagate(&mut ws, model, controller, t));
    }
    marginals.push((DVector::from_column_slice(&ws.mean), DMatrix::from_column_slice(n, n, &ws.cov)));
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
    kl_of(new, prev, model)
}

/// [`kl_divergence`] of any controller's steps (a backward pass's arrays, during the eta
/// search); the sizes are the caller's to check.
pub(crate) fn kl_of(new: &impl Steps, prev: &LinearGaussian, model: &LocalModel) -> Result<f64> {
    kl_in(&mut KlWorkspace::new(model), new, prev, model)
}

/// [`kl_of`] in scratch space kept by the caller (the eta search computes many KLs).
pub(crate) fn kl_in(ws: &mut KlWorkspace, new: &impl Steps, prev: &LinearGaussian, model: &LocalModel) -> Result<f64> {
    ws.propagation.restart(model);
    let total = with_dims!(model.state_dim(), model.action_dim(), kl_pass(ws, new, prev, model));
    check_result("KL divergence", [total])?;
    Ok(total.max(0.0))
}

/// The scratch space of [`kl_in`], for one model's sizes.
pub(crate) struct KlWorkspace {
    propagation: Propagation,
    terms: KlScratch,
}

impl KlWorkspace {
    pub(crate) fn new(model: &LocalModel) -> Self {
        Self { propagation: Propagation::new(model), terms: KlScratch::new(model.state_dim(), model.action_dim()) }
    }
}

fn kl_pass<D: Dims>(d: D, ws: &mut KlWorkspace, new: &impl Steps, prev: &LinearGaussian, model: &LocalModel) -> f64 {
    let (n, m) = (d.n(), d.m());
    let KlWorkspace { propagation: ws, terms } = ws;
    let KlScratch { d_gain, d_mean, p_dgain, dgain_cov, p_dmean } = terms;
    let (d_gain, d_mean, p_dgain, dgain_cov, p_dmean) =
        (&mut d_gain[..m * n], &mut d_mean[..m], &mut p_dgain[..m * n], &mut dgain_cov[..m * n], &mut p_dmean[..m]);
    let mut total = 0.0;
    for t in 0..model.horizon() {
        let p_old = &prev.precision[t].as_slice()[..m * m];
        for ((d, a), b) in d_gain.iter_mut().zip(new.gain(t)).zip(prev.gains[t].as_slice()) {
            *d = a - b;
        }
        gemm(m, n, 1, d_gain, &ws.mean, d_mean);
        for ((d, a), b) in d_mean.iter_mut().zip(new.offset(t)).zip(prev.offsets[t].as_slice()) {
            *d = *d + a - b;
        }
        let trace_cov = dot(p_old, &new.cov(t)[..m * m]);
        // tr(dK' P dK Sigma) = sum((P dK) .* (dK Sigma)).
        gemm(m, m, n, p_old, d_gain, p_dgain);
        gemm(m, n, n, d_gain, &ws.cov, dgain_cov);
        let gain_term = dot(p_dgain, dgain_cov);
        gemm(m, m, 1, p_old, d_mean, p_dmean);
        let mean_term = dot(d_mean, p_dmean);
        total += 0.5 * (trace_cov - m as f64 + prev.log_det_cov[t] - new.log_det_cov(t) + mean_term + gain_term);
        propagate(d, ws, model, new, t);
    }
    total
}

/// The marginal `N(mu_t, Sigma_t)` being propagated, and scratch space, allocated once per pass.
struct Propagation {
    mean: Vec<f64>,
    cov: Vec<f64>,
    closed_loop: Vec<f64>,
    closed_cov: Vec<f64>,
    fu_a: Vec<f64>,
    noise: Vec<f64>,
    next_mean: Vec<f64>,
    scratch: Vec<f64>,
}

/// Scratch space of the KL terms.
struct KlScratch {
    d_gain: Vec<f64>,
    d_mean: Vec<f64>,
    p_dgain: Vec<f64>,
    dgain_cov: Vec<f64>,
    p_dmean: Vec<f64>,
}

impl Propagation {
    /// At `N(x0_mean, x0_cov)`.
    fn new(model: &LocalModel) -> Self {
        let (n, m) = (model.state_dim(), model.action_dim());
        let zeros = |len: usize| vec![0.0; len];
        Self {
            mean: model.x0_mean.as_slice().to_vec(),
            cov: model.x0_cov.as_slice().to_vec(),
            closed_loop: zeros(n * n),
            closed_cov: zeros(n * n),
            fu_a: zeros(n * m),
            noise: zeros(n * n),
            next_mean: zeros(n),
            scratch: zeros(n),
        }
    }
}

impl Propagation {
    /// Back at `N(x0_mean, x0_cov)`.
    fn restart(&mut self, model: &LocalModel) {
        self.mean.copy_from_slice(model.x0_mean.as_slice());
        self.cov.copy_from_slice(model.x0_cov.as_slice());
    }
}

impl KlScratch {
    fn new(n: usize, m: usize) -> Self {
        let zeros = |len: usize| vec![0.0; len];
        Self {
            d_gain: zeros(m * n),
            d_mean: zeros(m),
            p_dgain: zeros(m * n),
            dgain_cov: zeros(m * n),
            p_dmean: zeros(m),
        }
    }
}

/// `N(mu_t, Sigma_t) -> N(mu_{t+1}, Sigma_{t+1})` in place:
/// `x_{t+1} = (F_x + F_u K) x + F_u (k + A eps) + f + w`.
#[inline(always)]
fn propagate<D: Dims>(d: D, ws: &mut Propagation, model: &LocalModel, controller: &impl Steps, t: usize) {
    let (n, m) = (d.n(), d.m());
    let f = &model.dyn_matrix[t].as_slice()[..n * (n + m)];
    let (f_x, f_u) = f.split_at(n * n); // column-major: the first n columns are F_x
    let closed_loop = &mut ws.closed_loop[..n * n];
    gemm(n, m, n, f_u, controller.gain(t), closed_loop);
    for (c, fx) in closed_loop.iter_mut().zip(f_x) {
        *c += fx;
    }
    let next_mean = &mut ws.next_mean[..n];
    gemm(n, n, 1, closed_loop, &ws.mean, next_mean);
    gemm(n, m, 1, f_u, controller.offset(t), &mut ws.scratch);
    for ((x, a), b) in next_mean.iter_mut().zip(&ws.scratch).zip(model.dyn_offset[t].as_slice()) {
        *x += a + b;
    }
    ws.mean.copy_from_slice(next_mean);
    gemm(n, m, m, f_u, controller.sqrt_cov(t), &mut ws.fu_a);
    gemm(n, n, n, closed_loop, &ws.cov, &mut ws.closed_cov);
    let cov = &mut ws.cov[..n * n];
    gemm_nt(n, n, n, &ws.closed_cov, closed_loop, cov);
    let noise = &mut ws.noise[..n * n];
    gemm_nt(n, m, n, &ws.fu_a, &ws.fu_a, noise);
    for ((c, e), w) in cov.iter_mut().zip(noise.iter()).zip(model.dyn_cov[t].as_slice()) {
        *c += e;
        *c += w;
    }
    symmetrize_in_place(n, cov);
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
    use crate::dense::{Fixed, Sizes};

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

    #[test]
    fn fixed_and_runtime_sizes_give_the_same_kl_bit_for_bit() {
        let f = DMatrix::from_row_slice(2, 4, &[0.9, 0.1, 0.5, -0.2, -0.3, 1.1, 0.0, 0.7]);
        let mut m = model(3);
        m.dyn_matrix = vec![f; 3];
        m.dyn_offset = vec![DVector::from_vec(vec![0.1, -0.2]); 3];
        m.dyn_cov = vec![DMatrix::identity(2, 2) * 0.01; 3];
        m.cost_zz = vec![DMatrix::zeros(4, 4); 3];
        m.cost_z = vec![DVector::zeros(4); 3];
        m.final_xx = DMatrix::zeros(2, 2);
        m.final_x = DVector::zeros(2);
        m.x0_mean = DVector::from_vec(vec![1.0, -1.0]);
        m.x0_cov = DMatrix::identity(2, 2) * 0.5;
        let controller = |g: f64, s: f64| {
            LinearGaussian::new(
                vec![DMatrix::from_row_slice(2, 2, &[g, 0.1, -0.2, g]); 3],
                vec![DVector::from_vec(vec![0.3, g]); 3],
                vec![DMatrix::from_row_slice(2, 2, &[s, 0.1, 0.1, s]); 3],
            )
            .unwrap()
        };
        let (new, prev) = (controller(-0.4, 0.5), controller(0.2, 1.3));
        let fixed = kl_pass(Fixed::<2, 2>, &mut KlWorkspace::new(&m), &new, &prev, &m);
        assert_eq!(fixed, kl_pass(Sizes { n: 2, m: 2 }, &mut KlWorkspace::new(&m), &new, &prev, &m));
        assert_eq!(fixed.max(0.0), kl_divergence(&new, &prev, &m).unwrap());
        assert!(fixed > 0.0);
    }
}
