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
use crate::dense::{
    cholesky_in_place, cholesky_solve, cholesky_solve_rows, gemm, gemm_nt, lower_inverse_into, row_dots,
    symmetrize_in_place, transpose_into, with_dims, Dims,
};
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
        let mut terms = Self { zz: DMatrix::zeros(n + m, n + m), z: DVector::zeros(n + m) };
        let parts = (old_gain.as_slice(), old_offset.as_slice(), old_precision.as_slice());
        with_dims!(n, m, kl_terms_into(parts, terms.zz.as_mut_slice(), terms.z.as_mut_slice()));
        terms
    }

    /// The terms of every step of a controller.
    pub fn of(prev: &LinearGaussian) -> Vec<Self> {
        (0..prev.horizon()).map(|t| Self::new(&prev.gains[t], &prev.offsets[t], &prev.precision[t])).collect()
    }
}

/// [`KlTerms::new`] into `zz (n+m, n+m)` and `z (n+m,)`.
#[inline(always)]
fn kl_terms_into<D: Dims>(d: D, (gain, offset, p): (&[f64], &[f64], &[f64]), zz: &mut [f64], z: &mut [f64]) {
    const MAX: usize = 8;
    let (n, m, nm) = (d.n(), d.m(), d.nm());
    // On the stack for fixed sizes (no allocation per step), else on the heap.
    let mut on_stack = [0.0; 3 * MAX * MAX + MAX];
    let mut on_heap = Vec::new();
    let scratch = if n <= MAX && m <= MAX {
        &mut on_stack[..]
    } else {
        on_heap.resize(2 * m * n + n * n + m, 0.0);
        &mut on_heap[..]
    };
    let (pk, rest) = scratch.split_at_mut(m * n);
    let (kpk, rest) = rest.split_at_mut(n * n);
    let (gain_t, rest) = rest.split_at_mut(n * m);
    let p_koff = &mut rest[..m];
    // P K, K'(P K) (each entry a dot of columns: rows of K'), P k_old.
    gemm(m, m, n, p, gain, pk);
    transpose_into(m, n, gain, gain_t);
    for j in 0..n {
        row_dots(m, n, gain_t, n, &pk[j * m..(j + 1) * m], &mut kpk[j * n..(j + 1) * n]);
    }
    symmetrize_in_place(n, kpk);
    gemm(m, m, 1, p, offset, p_koff);
    for j in 0..n {
        zz[j * nm..j * nm + n].copy_from_slice(&kpk[j * n..(j + 1) * n]);
        for i in 0..m {
            zz[(n + i) + j * nm] = -pk[i + j * m];
            zz[j + (n + i) * nm] = -pk[i + j * m];
        }
    }
    for j in 0..m {
        zz[(n + j) * nm + n..(n + j + 1) * nm].copy_from_slice(&p[j * m..(j + 1) * m]);
    }
    row_dots(m, n, gain_t, n, p_koff, &mut z[..n]);
    for i in 0..m {
        z[n + i] = -p_koff[i];
    }
}

/// Where a backward pass finds the old controller's terms.
#[derive(Clone, Copy)]
pub(crate) enum OldTerms<'a> {
    /// Computed once for many passes ([`KlTerms::of`]).
    Terms(&'a [KlTerms]),
    /// Computed step by step from the controller (one pass: nothing to store).
    Controller(&'a LinearGaussian),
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

/// Scratch space of the backward steps, allocated once per pass.
struct Scratch {
    vf: Vec<f64>,
    ft: Vec<f64>,
    column: Vec<f64>,
    gain_t: Vec<f64>,
    q_zz: Vec<f64>,
    q_z: Vec<f64>,
    w: Vec<f64>,
}

impl Scratch {
    fn new(n: usize, m: usize) -> Self {
        let nm = n + m;
        let zeros = |len: usize| vec![0.0; len];
        Self {
            vf: zeros(n * nm),
            ft: zeros(nm * n),
            column: zeros(nm),
            gain_t: zeros(n * m),
            q_zz: zeros(nm * nm),
            q_z: zeros(nm),
            w: zeros(n),
        }
    }
}

/// Where one backward step writes: the new controller's `K_t (m, n)`, `k_t (m,)`, `Q_uu` and
/// its Cholesky factor `(m, m)`, and the value function `V_t (n, n)`, `v_t (n,)`.
struct StepOut<'a> {
    gain: &'a mut [f64],
    offset: &'a mut [f64],
    q_uu: &'a mut [f64],
    factor: &'a mut [f64],
    value_xx: &'a mut [f64],
    value_x: &'a mut [f64],
}

/// One backward step given `V_{t+1} (n, n)` and `v_{t+1} (n,)`.
///
/// # Errors
/// `NotPositiveDefinite { step, eta }` when `Q_uu` has no Cholesky factor.
pub fn step(inputs: &StepInputs, value_xx: &DMatrix<f64>, value_x: &DVector<f64>, eta: f64, t: usize) -> Result<Step> {
    let n = value_xx.nrows();
    let m = inputs.dyn_matrix.ncols() - n;
    let mut scratch = Scratch::new(n, m);
    let (mut gain, mut offset) = (DMatrix::zeros(m, n), DVector::zeros(m));
    let (mut q_uu, mut factor) = (DMatrix::zeros(m, m), DMatrix::zeros(m, m));
    let (mut next_xx, mut next_x) = (DMatrix::zeros(n, n), DVector::zeros(n));
    let out = StepOut {
        gain: gain.as_mut_slice(),
        offset: offset.as_mut_slice(),
        q_uu: q_uu.as_mut_slice(),
        factor: factor.as_mut_slice(),
        value_xx: next_xx.as_mut_slice(),
        value_x: next_x.as_mut_slice(),
    };
    let slices = StepSlices::of(inputs);
    let value = (value_xx.as_slice(), value_x.as_slice());
    with_dims!(n, m, step_into(&mut scratch, &slices, value, eta, t, out))?;
    let q_uu_factor = Cholesky::pack_dirty(factor);
    Ok(Step { gain, offset, q_uu, q_uu_factor, value_xx: next_xx, value_x: next_x })
}

/// [`StepInputs`] as slices.
struct StepSlices<'a> {
    cost_zz: &'a [f64],
    cost_z: &'a [f64],
    dyn_matrix: &'a [f64],
    dyn_offset: &'a [f64],
    kl_zz: &'a [f64],
    kl_z: &'a [f64],
}

impl<'a> StepSlices<'a> {
    fn of(inputs: &StepInputs<'a>) -> Self {
        Self {
            cost_zz: inputs.cost_zz.as_slice(),
            cost_z: inputs.cost_z.as_slice(),
            dyn_matrix: inputs.dyn_matrix.as_slice(),
            dyn_offset: inputs.dyn_offset.as_slice(),
            kl_zz: inputs.kl.zz.as_slice(),
            kl_z: inputs.kl.z.as_slice(),
        }
    }
    fn at(model: &'a LocalModel, kl: &'a KlTerms, t: usize) -> Self {
        Self { kl_zz: kl.zz.as_slice(), kl_z: kl.z.as_slice(), ..Self::at_model(model, t) }
    }
    /// The model's part at `t` (no old controller's terms yet).
    fn at_model(model: &'a LocalModel, t: usize) -> Self {
        Self {
            cost_zz: model.cost_zz[t].as_slice(),
            cost_z: model.cost_z[t].as_slice(),
            dyn_matrix: model.dyn_matrix[t].as_slice(),
            dyn_offset: model.dyn_offset[t].as_slice(),
            kl_zz: &[],
            kl_z: &[],
        }
    }
}

#[inline(always)]
fn step_into<D: Dims>(
    d: D,
    s: &mut Scratch,
    inputs: &StepSlices,
    (value_xx, value_x): (&[f64], &[f64]),
    eta: f64,
    t: usize,
    out: StepOut,
) -> Result<()> {
    let (n, m, nm) = (d.n(), d.m(), d.nm());
    let f = &inputs.dyn_matrix[..n * nm];
    let (c, kl) = (&inputs.cost_zz[..nm * nm], &inputs.kl_zz[..nm * nm]);
    let (vf, ft, column) = (&mut s.vf[..n * nm], &mut s.ft[..nm * n], &mut s.column[..nm]);
    let (q, q_z, w) = (&mut s.q_zz[..nm * nm], &mut s.q_z[..nm], &mut s.w[..n]);
    let inv_eta = 1.0 / eta;

    // Q_zz = F'(V F) + C/eta + M'PM (symmetric: the lower triangle, mirrored),
    // q_z = F'(V f + v) + c/eta - M'P k_old. Rows of F' are columns of F.
    gemm(n, n, nm, value_xx, f, vf);
    transpose_into(n, nm, f, ft);
    // Column j < n needs rows j..n+m, column j >= n rows j.. of the last m: the dots of all
    // n+m rows, resp. of the last m, so that the counts are fixed.
    for j in 0..nm {
        let first = if j < n {
            row_dots(n, nm, ft, nm, &vf[j * n..(j + 1) * n], column);
            0
        } else {
            row_dots(n, m, &ft[n..], nm, &vf[j * n..(j + 1) * n], column);
            n
        };
        let rows = j + j * nm..(j + 1) * nm;
        let terms = c[rows.clone()].iter().zip(&kl[rows.clone()]);
        for ((q, dot), (c, k)) in q[rows].iter_mut().zip(&column[j - first..]).zip(terms) {
            *q = dot + c * inv_eta + k;
        }
    }
    for j in 0..nm {
        for i in (j + 1)..nm {
            q[j + i * nm] = q[i + j * nm];
        }
    }
    gemm(n, n, 1, value_xx, inputs.dyn_offset, w);
    for (w, v) in w.iter_mut().zip(&value_x[..n]) {
        *w += v;
    }
    row_dots(n, nm, ft, nm, w, q_z);
    for ((q, c), k) in q_z.iter_mut().zip(&inputs.cost_z[..nm]).zip(&inputs.kl_z[..nm]) {
        *q += c * inv_eta + k;
    }

    // Q_uu = L L' once; K = -Q_uu^-1 Q_ux, k = -Q_uu^-1 q_u from the factor.
    let (q_uu, factor, gain, offset) =
        (&mut out.q_uu[..m * m], &mut out.factor[..m * m], &mut out.gain[..m * n], &mut out.offset[..m]);
    for j in 0..m {
        q_uu[j * m..(j + 1) * m].copy_from_slice(&q[(n + j) * nm + n..(n + j + 1) * nm]);
    }
    factor.copy_from_slice(q_uu);
    if !cholesky_in_place(m, factor) {
        return Err(CoreError::NotPositiveDefinite { step: t, eta });
    }
    // The right-hand sides Q_ux as the rows of Q_xu (rows 0..n of columns n.. of Q_zz).
    let gain_t = &mut s.gain_t[..n * m];
    for k in 0..m {
        gain_t[k * n..(k + 1) * n].copy_from_slice(&q[(n + k) * nm..(n + k) * nm + n]);
    }
    cholesky_solve_rows(m, factor, gain_t, n);
    transpose_into(n, m, gain_t, gain);
    offset.copy_from_slice(&q_z[n..nm]);
    cholesky_solve(m, factor, offset, 1);
    for v in gain.iter_mut().chain(offset.iter_mut()) {
        *v = -*v;
    }
    if !(gain.iter().all(|v| v.is_finite()) && offset.iter().all(|v| v.is_finite())) {
        return Err(CoreError::NotPositiveDefinite { step: t, eta });
    }

    // V = Q_xx + Q_xu K (symmetric: the lower triangle, mirrored), v = q_x + Q_xu k; row i of
    // Q_xu (rows 0..n of columns n.. of Q_zz) is column i of Q_ux.
    let q_xu = &q[n * nm..];
    let (next_xx, next_x) = (&mut out.value_xx[..n * n], &mut out.value_x[..n]);
    for j in 0..n {
        row_dots(m, n, q_xu, nm, &gain[j * m..(j + 1) * m], column);
        for i in j..n {
            let value = q[i + j * nm] + column[i];
            next_xx[i + j * n] = value;
            next_xx[j + i * n] = value;
        }
    }
    row_dots(m, n, q_xu, nm, offset, next_x);
    for (v, q) in next_x.iter_mut().zip(q_z.iter()) {
        *v += q;
    }
    Ok(())
}

/// The results of a backward pass in flat column-major arrays, one block per time step, and
/// the scratch space to compute them: an eta search reuses one for all its passes, so that no
/// pass allocates.
pub(crate) struct Pass {
    n: usize,
    m: usize,
    horizon: usize,
    /// `K_t (m, n)`, `k_t (m,)`.
    pub gains: Vec<f64>,
    pub offsets: Vec<f64>,
    /// `Q_uu = S_t^-1`, its Cholesky factor `L` (lower), `A = L^-T` (upper) and `S = A A'`,
    /// each `(m, m)`; `log det S_t`.
    pub precision: Vec<f64>,
    factors: Vec<f64>,
    pub sqrt_cov: Vec<f64>,
    pub cov: Vec<f64>,
    pub log_det_cov: Vec<f64>,
    scratch: Scratch,
    /// `V_{t+1}, v_{t+1}` and `V_t, v_t`, swapped after each step.
    values: [(Vec<f64>, Vec<f64>); 2],
    linv: Vec<f64>,
    /// The old controller's terms at one step, when computed step by step.
    kl_zz: Vec<f64>,
    kl_z: Vec<f64>,
}

impl Pass {
    pub(crate) fn new(n: usize, m: usize, horizon: usize) -> Self {
        let zeros = |len: usize| vec![0.0; len];
        Self {
            n,
            m,
            horizon,
            gains: zeros(horizon * m * n),
            offsets: zeros(horizon * m),
            precision: zeros(horizon * m * m),
            factors: zeros(horizon * m * m),
            sqrt_cov: zeros(horizon * m * m),
            cov: zeros(horizon * m * m),
            log_det_cov: zeros(horizon),
            scratch: Scratch::new(n, m),
            values: [(zeros(n * n), zeros(n)), (zeros(n * n), zeros(n))],
            linv: zeros(m * m),
            kl_zz: zeros((n + m) * (n + m)),
            kl_z: zeros(n + m),
        }
    }

    pub(crate) fn for_model(model: &LocalModel) -> Self {
        Self::new(model.state_dim(), model.action_dim(), model.horizon())
    }

    /// The backward pass at `eta` into this pass's arrays (see [`backward_with`]).
    ///
    /// # Errors
    /// As [`backward_with`].
    pub(crate) fn run(&mut self, model: &LocalModel, kl: OldTerms, eta: f64) -> Result<()> {
        if !(eta.is_finite() && eta > 0.0) {
            return Err(crate::error::invalid("eta", format!("expected a positive finite number, got {eta}")));
        }
        debug_assert_eq!((model.state_dim(), model.action_dim(), model.horizon()), (self.n, self.m, self.horizon));
        with_dims!(self.n, self.m, run_pass(self, model, kl, eta))?;
        let values = self.gains.iter().chain(&self.offsets).chain(&self.precision).chain(&self.sqrt_cov);
        check_result("backward pass", values.chain(&self.cov).chain(&self.log_det_cov).copied())
    }

    /// The controller of the last [`Pass::run`].
    pub(crate) fn controller(&self) -> LinearGaussian {
        let (n, m) = (self.n, self.m);
        let blocks = |data: &[f64], rows: usize, cols: usize| -> Vec<DMatrix<f64>> {
            data.chunks_exact(rows * cols).map(|b| DMatrix::from_column_slice(rows, cols, b)).collect()
        };
        LinearGaussian {
            gains: blocks(&self.gains, m, n),
            offsets: self.offsets.chunks_exact(m).map(DVector::from_column_slice).collect(),
            cov: blocks(&self.cov, m, m),
            sqrt_cov: blocks(&self.sqrt_cov, m, m),
            precision: blocks(&self.precision, m, m),
            log_det_cov: self.log_det_cov.clone(),
            envelope: None,
        }
    }

    pub(crate) fn gain(&self, t: usize) -> &[f64] {
        let len = self.m * self.n;
        &self.gains[t * len..(t + 1) * len]
    }
    pub(crate) fn offset(&self, t: usize) -> &[f64] {
        &self.offsets[t * self.m..(t + 1) * self.m]
    }
    pub(crate) fn sqrt_cov(&self, t: usize) -> &[f64] {
        let len = self.m * self.m;
        &self.sqrt_cov[t * len..(t + 1) * len]
    }
    pub(crate) fn cov(&self, t: usize) -> &[f64] {
        let len = self.m * self.m;
        &self.cov[t * len..(t + 1) * len]
    }
}

/// The steps from `V_T = C_T/eta` back to `t = 0`, and at each step the covariance from the
/// factor: `A = L^-T`, `S = A A'` (symmetrised), `log det S = -2 sum log L_ii`.
fn run_pass<D: Dims>(d: D, pass: &mut Pass, model: &LocalModel, kl: OldTerms, eta: f64) -> Result<()> {
    let (n, m) = (d.n(), d.m());
    let (mn, mm) = (m * n, m * m);
    let (kl_zz, kl_z) = (&mut pass.kl_zz, &mut pass.kl_z);
    let [(value_xx, value_x), (next_xx, next_x)] = &mut pass.values;
    for (v, c) in value_xx.iter_mut().zip(model.final_xx.as_slice()) {
        *v = c / eta;
    }
    for (v, c) in value_x.iter_mut().zip(model.final_x.as_slice()) {
        *v = c / eta;
    }
    for t in (0..pass.horizon).rev() {
        let factor = &mut pass.factors[t * mm..(t + 1) * mm];
        let out = StepOut {
            gain: &mut pass.gains[t * mn..(t + 1) * mn],
            offset: &mut pass.offsets[t * m..(t + 1) * m],
            q_uu: &mut pass.precision[t * mm..(t + 1) * mm],
            factor,
            value_xx: next_xx.as_mut_slice(),
            value_x: next_x.as_mut_slice(),
        };
        let value = (value_xx.as_slice(), value_x.as_slice());
        let inputs = match kl {
            OldTerms::Terms(terms) => StepSlices::at(model, &terms[t], t),
            OldTerms::Controller(prev) => {
                let old = (prev.gains[t].as_slice(), prev.offsets[t].as_slice(), prev.precision[t].as_slice());
                kl_terms_into(d, old, kl_zz, kl_z);
                StepSlices { kl_zz, kl_z, ..StepSlices::at_model(model, t) }
            }
        };
        step_into(d, &mut pass.scratch, &inputs, value, eta, t, out)?;
        std::mem::swap(value_xx, next_xx);
        std::mem::swap(value_x, next_x);

        let factor = &pass.factors[t * mm..(t + 1) * mm];
        let linv = &mut pass.linv[..mm];
        lower_inverse_into(m, factor, linv);
        let a = &mut pass.sqrt_cov[t * mm..(t + 1) * mm];
        transpose_into(m, m, linv, a);
        let cov = &mut pass.cov[t * mm..(t + 1) * mm];
        gemm_nt(m, m, m, a, a, cov);
        symmetrize_in_place(m, cov);
        pass.log_det_cov[t] = -2.0 * (0..m).map(|i| factor[i + i * m].ln()).sum::<f64>();
    }
    Ok(())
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
    let mut pass = Pass::for_model(model);
    pass.run(model, OldTerms::Controller(prev), eta)?;
    Ok(pass.controller())
}

/// [`backward`] with the old controller's terms computed once (the eta search calls it often).
///
/// # Errors
/// As [`backward`].
pub fn backward_with(model: &LocalModel, kl: &[KlTerms], eta: f64) -> Result<LinearGaussian> {
    let mut pass = Pass::for_model(model);
    pass.run(model, OldTerms::Terms(kl), eta)?;
    Ok(pass.controller())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dense::Sizes;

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

    /// A random model and old controller with `n = m = dim`, `T = 4`.
    fn random_problem(dim: usize, seed: u64) -> (LocalModel, LinearGaussian) {
        let mut state = seed;
        let mut next = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let (n, m, horizon) = (dim, dim, 4);
        let mut random = |rows: usize, cols: usize| DMatrix::from_fn(rows, cols, |_, _| next());
        let psd = |g: DMatrix<f64>| g.tr_mul(&g);
        let model = LocalModel {
            dyn_matrix: (0..horizon).map(|_| random(n, n + m)).collect(),
            dyn_offset: (0..horizon).map(|_| random(n, 1).column(0).into_owned()).collect(),
            dyn_cov: (0..horizon).map(|_| psd(random(n, n)) * 1e-3).collect(),
            cost_zz: (0..horizon).map(|_| psd(random(n + m, n + m))).collect(),
            cost_z: (0..horizon).map(|_| random(n + m, 1).column(0).into_owned()).collect(),
            final_xx: psd(random(n, n)),
            final_x: random(n, 1).column(0).into_owned(),
            x0_mean: random(n, 1).column(0).into_owned(),
            x0_cov: psd(random(n, n)),
        };
        let prev = LinearGaussian::new(
            (0..horizon).map(|_| random(m, n)).collect(),
            (0..horizon).map(|_| random(m, 1).column(0).into_owned()).collect(),
            (0..horizon).map(|_| psd(random(m, m)) + DMatrix::identity(m, m)).collect(),
        )
        .unwrap();
        (model, prev)
    }

    #[test]
    fn fixed_and_runtime_sizes_give_the_same_pass_bit_for_bit() {
        for dim in [1, 3, 7] {
            let (model, prev) = random_problem(dim, dim as u64);
            let kl = KlTerms::of(&prev);
            let mut fixed = Pass::for_model(&model);
            fixed.run(&model, OldTerms::Terms(&kl), 0.7).unwrap();
            let mut runtime = Pass::for_model(&model);
            run_pass(Sizes { n: dim, m: dim }, &mut runtime, &model, OldTerms::Terms(&kl), 0.7).unwrap();
            assert_eq!(fixed.controller(), runtime.controller());
            // The old controller's terms step by step or computed beforehand: the same pass.
            assert_eq!(backward(&model, &prev, 0.7).unwrap(), fixed.controller());
        }
    }

    #[test]
    fn the_controller_is_the_factored_q_uu() {
        let (model, prev) = random_problem(3, 11);
        let out = backward(&model, &prev, 0.3).unwrap();
        for t in 0..model.horizon() {
            // From the covariance by an independent factorisation.
            let direct = LinearGaussian::new(
                vec![out.gains[t].clone()],
                vec![out.offsets[t].clone()],
                vec![out.precision[t].clone().try_inverse().unwrap()],
            )
            .unwrap();
            let scale = direct.cov[0].amax();
            assert!((&out.cov[t] - &direct.cov[0]).amax() < 1e-12 * scale);
            assert!((out.log_det_cov[t] - direct.log_det_cov[0]).abs() < 1e-12);
            let a = &out.sqrt_cov[t];
            assert!((a * a.transpose() - &direct.cov[0]).amax() < 1e-12 * scale);
            assert!((a.transpose() * &out.precision[t] * a - DMatrix::identity(3, 3)).amax() < 1e-10);
        }
    }

    #[test]
    fn one_step_matches_the_pass() {
        let (model, prev) = random_problem(3, 5);
        let kl = KlTerms::of(&prev);
        let out = backward(&model, &prev, 2.0).unwrap();
        let t = model.horizon() - 1;
        let inputs = StepInputs {
            cost_zz: &model.cost_zz[t],
            cost_z: &model.cost_z[t],
            dyn_matrix: &model.dyn_matrix[t],
            dyn_offset: &model.dyn_offset[t],
            kl: &kl[t],
        };
        let one = step(&inputs, &(&model.final_xx / 2.0), &(&model.final_x / 2.0), 2.0, t).unwrap();
        assert_eq!(one.gain, out.gains[t]);
        assert_eq!(one.offset, out.offsets[t]);
        assert_eq!(one.q_uu, out.precision[t]);
        assert!((one.q_uu_factor.l() * one.q_uu_factor.l().transpose() - &one.q_uu).amax() < 1e-12 * one.q_uu.amax());
    }
}
