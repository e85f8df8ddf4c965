//! The checks every input of the core passes: sizes, finiteness, symmetry, definiteness.
//!
//! A module of its own, imported by the types it guards, so that no two of them import each
//! other. Each check names the argument (and the time step, `name[t]`) in its error.

use nalgebra::{DMatrix, DVector, SymmetricEigen};

use crate::dense::symmetrize;
use crate::error::{shape_error, CoreError, Result};

/// Relative tolerance for the symmetry check of covariances given as input.
const SYMMETRY_TOLERANCE: f64 = 1e-8;

/// The most numbers one allocation of the core may hold (2 GiB of float64): sizes that come
/// from arguments rather than from arrays (a horizon, a sample count) are checked against it
/// before anything is allocated.
pub const MAX_VALUES: usize = 1 << 28;

/// The product of `dims`, or `TooLarge` when it exceeds [`MAX_VALUES`].
pub(crate) fn check_size(name: &str, dims: &[usize]) -> Result<usize> {
    let values = dims.iter().fold(1u128, |acc, &d| acc.saturating_mul(d as u128));
    if values > MAX_VALUES as u128 {
        return Err(CoreError::TooLarge { name: name.to_string(), values, limit: MAX_VALUES });
    }
    Ok(values as usize)
}

/// `Overflow` unless every value is finite (for results: inputs were finite).
pub(crate) fn check_result(what: &str, values: impl IntoIterator<Item = f64>) -> Result<()> {
    if values.into_iter().all(f64::is_finite) {
        Ok(())
    } else {
        Err(crate::error::overflow(what))
    }
}

/// `NonFinite` unless every value is finite.
pub(crate) fn check_finite(name: &str, values: &[f64]) -> Result<()> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(CoreError::NonFinite { name: name.to_string() })
    }
}

/// The largest magnitude a learner accepts in measured data: the fits sum squares and
/// products of the data, and the square of a larger number (above about 1.3e154) overflows
/// float64; 1e150 leaves room for sums over 10^8 terms.
pub(crate) const MAX_DATA_MAGNITUDE: f64 = 1e150;

/// `Invalid` naming `name` when a value's magnitude exceeds [`MAX_DATA_MAGNITUDE`].
pub(crate) fn check_magnitude(name: &str, values: &[f64]) -> Result<()> {
    match values.iter().find(|v| v.abs() > MAX_DATA_MAGNITUDE) {
        None => Ok(()),
        Some(v) => Err(crate::error::invalid(
            name,
            format!(
                "a value of magnitude {:.3e}, beyond {MAX_DATA_MAGNITUDE:e}: the fits square the data, and its \
                 square overflows float64 (refused; nothing was changed)",
                v.abs()
            ),
        )),
    }
}

fn label(name: &str, step: Option<usize>) -> String {
    match step {
        Some(t) => format!("{name}[{t}]"),
        None => name.to_string(),
    }
}

/// A `(rows, cols)` matrix of finite numbers (`step`: the time step it belongs to, if any).
pub(crate) fn check_matrix(
    name: &str,
    step: Option<usize>,
    mat: &DMatrix<f64>,
    rows: usize,
    cols: usize,
) -> Result<()> {
    if mat.shape() != (rows, cols) {
        return Err(shape_error(&label(name, step), format!("({rows}, {cols})"), format!("{:?}", mat.shape())));
    }
    check_finite(name, mat.as_slice())
}

/// A `(len,)` vector of finite numbers.
pub(crate) fn check_vector(name: &str, step: Option<usize>, v: &DVector<f64>, len: usize) -> Result<()> {
    if v.len() != len {
        return Err(shape_error(&label(name, step), format!("({len},)"), format!("({},)", v.len())));
    }
    check_finite(name, v.as_slice())
}

/// `BadCovariance` when `max |A - A'|` exceeds a relative tolerance.
pub(crate) fn check_symmetric(name: &str, step: Option<usize>, mat: &DMatrix<f64>) -> Result<()> {
    let scale = mat.amax().max(1e-300);
    let asym = (mat - mat.transpose()).amax();
    if asym > SYMMETRY_TOLERANCE * scale {
        return Err(CoreError::BadCovariance {
            name: name.into(),
            step,
            message: format!("not symmetric (max |A - A'| = {asym:.3e})"),
        });
    }
    Ok(())
}

/// `BadCovariance` when the smallest eigenvalue is below `-1e-9` of the largest entry.
pub(crate) fn check_psd(name: &str, step: Option<usize>, mat: &DMatrix<f64>) -> Result<()> {
    let scale = mat.amax();
    if scale == 0.0 {
        return Ok(());
    }
    let min_eig = SymmetricEigen::new(symmetrize(mat.clone())).eigenvalues.min();
    if min_eig < -1e-9 * scale {
        return Err(CoreError::BadCovariance {
            name: name.into(),
            step,
            message: format!("not positive semi-definite (smallest eigenvalue {min_eig:.3e})"),
        });
    }
    Ok(())
}

/// `Invalid` unless `value` is positive and finite.
pub(crate) fn check_positive(name: &str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(crate::error::invalid(name, format!("expected a positive finite number, got {value}")))
    }
}

/// `Invalid` unless `value` is finite and `>= 0`.
pub(crate) fn check_non_negative(name: &str, value: f64) -> Result<()> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(crate::error::invalid(name, format!("expected a finite number >= 0, got {value}")))
    }
}
