//! The quadratic cost fits of the scalar-cost models: a quadratic in the whitened, centred
//! samples, with a fixed ridge ("state") or one chosen by generalised cross-validation
//! ("state_action"), its Hessian optionally projected on the PSD cone.

use nalgebra::{DMatrix, DVector, SymmetricEigen, SVD};

use super::{centre_weighted, cholesky_solve};
use crate::dense::{self, symmetrize};
use crate::error::{CoreError, Result};

#[cfg(doc)]
use crate::batch::Batch;

/// Directions whose sample variance is below this fraction of the largest are dropped.
const RELATIVE_VARIANCE_FLOOR: f64 = 1e-10;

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
