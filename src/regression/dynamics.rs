//! The dynamics regression of one step: ridge least squares of the next state on the state and
//! action, in centred coordinates, with the columns that cannot be determined dropped.

use nalgebra::{DMatrix, DVector};

use super::{centre_weighted, cholesky_solve};
use crate::dense;
use crate::error::{CoreError, Result};
use crate::validate::check_result;

#[cfg(doc)]
use crate::batch::Batch;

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
