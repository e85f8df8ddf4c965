//! The time-varying linear-Gaussian controller `u_t ~ N(K_t x_t + k_t, S_t)`, `t = 0..T-1`.
//!
//! Notation: state `x` (n), action `u` (m), horizon `T`.

use nalgebra::{Cholesky, DMatrix, DVector};

use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::dense::symmetrize;
use crate::envelope::SafetyEnvelope;
use crate::error::{shape_error, CoreError, Result};
use crate::serialize;
use crate::validate::{check_finite, check_matrix, check_result, check_size, check_symmetric, check_vector};

/// `u_t ~ N(K_t x_t + k_t, S_t)` for `t = 0..T-1`.
///
/// Besides `S_t` it keeps a square root `A_t` (`A_t A_t' = S_t`, triangular), the precision
/// `S_t^-1` and `log det S_t`, all derived from one factorisation: of `S_t` when built from a
/// covariance, of `Q_uu = S_t^-1` when built by the backward pass.
///
/// Serialised with all its parts (`K`, `k`, `cov`, `sqrt_cov`, `precision`, `log_det_cov`,
/// `envelope`), so that a round trip is exact; reading one checks that the parts agree
/// ([`LinearGaussian::from_parts`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
// remote = "Self": the derives become inherent functions; the trait impls below add the checks.
#[serde(remote = "Self", deny_unknown_fields)]
pub struct LinearGaussian {
    /// `K_t`, each `(m, n)`.
    #[serde(rename = "K", with = "serialize::matrices")]
    pub gains: Vec<DMatrix<f64>>,
    /// `k_t`, each `(m,)`.
    #[serde(rename = "k", with = "serialize::vectors")]
    pub offsets: Vec<DVector<f64>>,
    /// `S_t`, each `(m, m)`, symmetric positive definite.
    #[serde(with = "serialize::matrices")]
    pub cov: Vec<DMatrix<f64>>,
    /// Triangular `A_t` with `A_t A_t' = S_t`; actions are `K x + k + A ε`, `ε ~ N(0, I)`.
    #[serde(with = "serialize::matrices")]
    pub sqrt_cov: Vec<DMatrix<f64>>,
    /// `S_t^-1`.
    #[serde(with = "serialize::matrices")]
    pub precision: Vec<DMatrix<f64>>,
    /// `log det S_t`.
    pub log_det_cov: Vec<f64>,
    /// The safety envelope [`LinearGaussian::act`] applies (with a `max_step`, `m = n`: the action is the
    /// joint target, the state the current joints); `None` for a plain controller.
    pub envelope: Option<SafetyEnvelope>,
}

impl Serialize for LinearGaussian {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        LinearGaussian::serialize(self, s)
    }
}

impl<'de> Deserialize<'de> for LinearGaussian {
    /// Reads a controller and checks that its parts agree ([`LinearGaussian::from_parts`]).
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let c = LinearGaussian::deserialize(d)?;
        let envelope = c.envelope.clone();
        let checked = Self::from_parts(c.gains, c.offsets, c.cov, c.sqrt_cov, c.precision, c.log_det_cov)
            .and_then(|checked| checked.with_envelope(envelope));
        checked.map_err(D::Error::custom)
    }
}

impl LinearGaussian {
    /// Builds a controller from gains `(T, m, n)`, offsets `(T, m)` and covariances `(T, m, m)`.
    ///
    /// # Errors
    /// `Shape` for inconsistent sizes, `NonFinite`, `BadCovariance` when a `S_t` is not
    /// symmetric or not positive definite.
    pub fn new(gains: Vec<DMatrix<f64>>, offsets: Vec<DVector<f64>>, cov: Vec<DMatrix<f64>>) -> Result<Self> {
        let horizon = gains.len();
        if horizon == 0 {
            return Err(shape_error("K", "(T, m, n) with T >= 1".into(), "T = 0".into()));
        }
        let (m, n) = gains[0].shape();
        if m == 0 || n == 0 {
            return Err(shape_error("K", "(T, m, n) with m, n >= 1".into(), format!("(T, {m}, {n})")));
        }
        if offsets.len() != horizon || cov.len() != horizon {
            return Err(shape_error(
                "k/cov",
                format!("T = {horizon} steps like K"),
                format!("{} and {}", offsets.len(), cov.len()),
            ));
        }
        for t in 0..horizon {
            check_matrix("K", Some(t), &gains[t], m, n)?;
            check_vector("k", Some(t), &offsets[t], m)?;
            check_matrix("cov", Some(t), &cov[t], m, m)?;
        }
        let mut sqrt_cov = Vec::with_capacity(horizon);
        let mut precision = Vec::with_capacity(horizon);
        let mut log_det_cov = Vec::with_capacity(horizon);
        for (t, s) in cov.iter().enumerate() {
            check_symmetric("cov", Some(t), s)?;
            let chol = Cholesky::new(s.clone()).ok_or_else(|| CoreError::BadCovariance {
                name: "cov".into(),
                step: Some(t),
                message: "not positive definite".into(),
            })?;
            let l = chol.l();
            let log_det = 2.0 * l.diagonal().iter().map(|d| d.ln()).sum::<f64>();
            let inverse = symmetrize(chol.inverse());
            if !(log_det.is_finite() && inverse.iter().all(|v| v.is_finite())) {
                return Err(CoreError::BadCovariance {
                    name: "cov".into(),
                    step: Some(t),
                    message: "too close to singular: its inverse overflows float64".into(),
                });
            }
            log_det_cov.push(log_det);
            precision.push(inverse);
            sqrt_cov.push(l);
        }
        Ok(Self { gains, offsets, cov, sqrt_cov, precision, log_det_cov, envelope: None })
    }

    /// Reassembles a controller from all its stored parts (used to unpickle exactly).
    ///
    /// Checks shapes, finiteness and symmetry, and that the parts agree ([`parts_agree`]).
    /// No refactorisation: an ill-conditioned covariance from the backward pass round-trips
    /// as is.
    ///
    /// # Errors
    /// `Shape`, `NonFinite`, `BadCovariance` when the parts disagree.
    pub fn from_parts(
        gains: Vec<DMatrix<f64>>,
        offsets: Vec<DVector<f64>>,
        cov: Vec<DMatrix<f64>>,
        sqrt_cov: Vec<DMatrix<f64>>,
        precision: Vec<DMatrix<f64>>,
        log_det_cov: Vec<f64>,
    ) -> Result<Self> {
        let horizon = gains.len();
        if horizon == 0 {
            return Err(shape_error("K", "(T, m, n) with T >= 1".into(), "T = 0".into()));
        }
        let (m, n) = gains[0].shape();
        for (name, len) in [
            ("k", offsets.len()),
            ("cov", cov.len()),
            ("sqrt_cov", sqrt_cov.len()),
            ("precision", precision.len()),
            ("log_det_cov", log_det_cov.len()),
        ] {
            if len != horizon {
                return Err(shape_error(name, format!("T = {horizon} steps like K"), format!("{len} steps")));
            }
        }
        check_finite("log_det_cov", &log_det_cov)?;
        for t in 0..horizon {
            check_matrix("K", Some(t), &gains[t], m, n)?;
            check_vector("k", Some(t), &offsets[t], m)?;
            check_matrix("cov", Some(t), &cov[t], m, m)?;
            check_matrix("sqrt_cov", Some(t), &sqrt_cov[t], m, m)?;
            check_matrix("precision", Some(t), &precision[t], m, m)?;
            check_symmetric("cov", Some(t), &cov[t])?;
            check_symmetric("precision", Some(t), &precision[t])?;
            if !parts_agree(&cov[t], &sqrt_cov[t], &precision[t], log_det_cov[t]) {
                return Err(invalid_factor(t));
            }
        }
        Ok(Self { gains, offsets, cov, sqrt_cov, precision, log_det_cov, envelope: None })
    }

    /// The initial controller of the method: `K_t = 0`, `k_t = u0`, `S_t = cov_ini * I`.
    ///
    /// # Errors
    /// `Invalid` when `cov_ini` is not positive and finite, `NonFinite` for `u0`.
    pub fn initial(horizon: usize, state_dim: usize, u0: &DVector<f64>, cov_ini: f64) -> Result<Self> {
        Self::initial_diagonal(horizon, state_dim, u0, &DVector::from_element(u0.len(), cov_ini))
    }

    /// The initial controller with a variance of its own for each action, `S_t = diag(variances)`
    /// (`cov_ini` times the squared action units).
    ///
    /// # Errors
    /// `Invalid` when a variance is not positive and finite, `NonFinite` for `u0`.
    pub fn initial_diagonal(
        horizon: usize,
        state_dim: usize,
        u0: &DVector<f64>,
        variances: &DVector<f64>,
    ) -> Result<Self> {
        if let Some(v) = variances.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
            return Err(crate::error::invalid(
                "cov_ini",
                format!("expected a positive finite exploration variance, got {v}"),
            ));
        }
        let m = u0.len();
        if variances.len() != m {
            return Err(crate::error::shape_error("cov_ini", format!("{m} variances"), format!("{}", variances.len())));
        }
        check_size("horizon", &[horizon, m * (state_dim + 3 * m + 1) + 1])?;
        Self::new(
            vec![DMatrix::zeros(m, state_dim); horizon],
            vec![u0.clone(); horizon],
            vec![DMatrix::from_diagonal(variances); horizon],
        )
    }

    pub fn horizon(&self) -> usize {
        self.gains.len()
    }
    pub fn state_dim(&self) -> usize {
        self.gains[0].ncols()
    }
    pub fn action_dim(&self) -> usize {
        self.gains[0].nrows()
    }

    /// A copy carrying `envelope` (or none).
    ///
    /// # Errors
    /// `Shape` unless the envelope has `m` actions (and the controller `m = n` for an envelope
    /// with a `max_step`).
    pub fn with_envelope(&self, envelope: Option<SafetyEnvelope>) -> Result<Self> {
        if let Some(e) = &envelope {
            let (m, n) = (self.action_dim(), self.state_dim());
            if e.dim() != m || (e.needs_joints() && m != n) {
                let needed =
                    if e.needs_joints() { " and m = n (its max_step needs the state to be the joints)" } else { "" };
                return Err(shape_error(
                    "envelope",
                    format!("{m} actions{needed}, (T, m, n) = (T, {m}, {n})"),
                    format!("{} joints", e.dim()),
                ));
            }
        }
        Ok(Self { envelope, ..self.clone() })
    }

    /// The action at step `t` for the state `x` `(n,)` into `out` `(m,)`: `K_t x + k_t + A_t ε`
    /// (`noise = Some(ε)`, `(m,)`) or the mean (`None`), then passed through the envelope with
    /// `x` as the current joints; whether the envelope changed it.
    ///
    /// # Errors
    /// `Envelope` (refused or empty box), `NonFinite` for NaN/Inf in `x` or `noise`,
    /// `Overflow` for an action beyond float64 (inputs near 1e308).
    pub fn act(&self, t: usize, x: &[f64], noise: Option<&[f64]>, out: &mut [f64]) -> Result<bool> {
        check_finite("x", x)?;
        if let Some(noise) = noise {
            check_finite("noise", noise)?;
        }
        self.act_into(t, x, noise, out);
        check_result("action", out.iter().copied())?;
        match &self.envelope {
            Some(e) => e.apply(out, x),
            None => Ok(false),
        }
    }

    /// `u = K_t x + k_t + A_t ε` for one state; `noise = None` gives the mean action. Ignores
    /// the envelope (the learner's own use); commands for an arm go through [`Self::act`].
    pub fn act_into(&self, t: usize, x: &[f64], noise: Option<&[f64]>, out: &mut [f64]) {
        let (m, n) = (self.action_dim(), self.state_dim());
        let gain = &self.gains[t];
        let a = &self.sqrt_cov[t];
        for i in 0..m {
            let mut value = self.offsets[t][i];
            for j in 0..n {
                value += gain[(i, j)] * x[j];
            }
            if let Some(eps) = noise {
                for j in 0..m {
                    value += a[(i, j)] * eps[j];
                }
            }
            out[i] = value;
        }
    }
}

/// Whether one step's stored parts agree: `A A' = S` (relative to `|S|`) and `log det S = 2
/// sum log |A_ii|` to 1e-6, `A` triangular, and `A' P A = I` to `1e-4 + 2 m eps kappa`.
/// The rounding of `A' P A` grows with the condition number `kappa` (here `|P|_F |S|_F`, at
/// least the 2-norm one): the backward pass at a small eta builds covariances with kappa of
/// 1e13 and more, whose `A' P A` is off by 1e-3 (at most 0.12 m eps kappa where measured),
/// and they must read back; a precision off by a factor of 2 still fails below kappa 1e14.
fn parts_agree(cov: &DMatrix<f64>, a: &DMatrix<f64>, precision: &DMatrix<f64>, log_det_cov: f64) -> bool {
    let m = a.nrows();
    let factor_error = (a * a.transpose() - cov).amax() / cov.amax().max(1e-300);
    let inverse_error = (a.transpose() * precision * a - DMatrix::identity(m, m)).amax();
    let kappa = scaled_norm(precision) * scaled_norm(cov);
    let log_det: f64 = 2.0 * a.diagonal().iter().map(|d| d.abs().ln()).sum::<f64>();
    let triangular =
        (0..m).all(|i| (0..i).all(|j| a[(i, j)] == 0.0)) || (0..m).all(|i| (0..i).all(|j| a[(j, i)] == 0.0));
    factor_error <= 1e-6
        && inverse_error <= 1e-4 + 2.0 * m as f64 * f64::EPSILON * kappa
        && triangular
        && (log_det - log_det_cov).abs() <= 1e-6 * (1.0 + log_det.abs())
}

/// The Frobenius norm, computed on the matrix scaled to a largest entry of 1 (the squares of
/// 1e-300 would underflow, those of 1e300 overflow).
fn scaled_norm(x: &DMatrix<f64>) -> f64 {
    let largest = x.amax();
    if largest > 0.0 {
        largest * (x / largest).norm()
    } else {
        0.0
    }
}

fn invalid_factor(t: usize) -> CoreError {
    CoreError::BadCovariance {
        name: "sqrt_cov".into(),
        step: Some(t),
        message: "stored factor, precision or log-determinant disagrees with cov".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn covariance_checks_reject_bad_input() {
        let gains = vec![DMatrix::zeros(2, 2)];
        let offsets = vec![DVector::zeros(2)];
        let nonsym = DMatrix::from_row_slice(2, 2, &[1.0, 0.5, 0.0, 1.0]);
        assert!(matches!(
            LinearGaussian::new(gains.clone(), offsets.clone(), vec![nonsym]),
            Err(CoreError::BadCovariance { .. })
        ));
        let indefinite = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert!(matches!(
            LinearGaussian::new(gains.clone(), offsets.clone(), vec![indefinite]),
            Err(CoreError::BadCovariance { .. })
        ));
        let nan = DMatrix::from_row_slice(2, 2, &[f64::NAN, 0.0, 0.0, 1.0]);
        assert!(matches!(
            LinearGaussian::new(gains.clone(), offsets.clone(), vec![nan]),
            Err(CoreError::NonFinite { .. })
        ));
        // Positive definite, but its inverse and log-determinant overflow float64.
        let subnormal = DMatrix::identity(2, 2) * 1e-320;
        let err = LinearGaussian::new(gains, offsets, vec![subnormal]).unwrap_err();
        assert!(err.to_string().contains("cov[0]: too close to singular"), "{err}");
    }

    #[test]
    fn an_ill_conditioned_controller_reads_back_and_a_wrong_precision_does_not() {
        // Condition number 1e14: A' P A is off by about 1e-3, as float64 allows.
        let rotation = DMatrix::from_row_slice(2, 2, &[0.6, -0.8, 0.8, 0.6]);
        let s = &rotation * DMatrix::from_diagonal(&DVector::from_vec(vec![1.0, 1e-14])) * rotation.transpose();
        let s = (&s + s.transpose()) * 0.5;
        let c = LinearGaussian::new(vec![DMatrix::zeros(2, 2)], vec![DVector::zeros(2)], vec![s]).unwrap();
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<LinearGaussian>(&json).unwrap(), c);
        // Covariances near the ends of float64 (their squares under- or overflow) read back.
        for scale in [1e-300, 1e300] {
            let s = DMatrix::from_row_slice(2, 2, &[2.0, 0.5, 0.5, 1.0]) * scale;
            let c = LinearGaussian::new(vec![DMatrix::zeros(2, 2)], vec![DVector::zeros(2)], vec![s]).unwrap();
            let json = serde_json::to_string(&c).unwrap();
            assert_eq!(serde_json::from_str::<LinearGaussian>(&json).unwrap(), c);
        }
        for (scale, kappa) in [(2.0, 1.0), (2.0, 1e-14), (1.0 + 1e-3, 1.0)] {
            let s = &rotation * DMatrix::from_diagonal(&DVector::from_vec(vec![1.0, kappa])) * rotation.transpose();
            let mut c = LinearGaussian::new(vec![DMatrix::zeros(2, 2)], vec![DVector::zeros(2)], vec![s]).unwrap();
            c.precision[0] *= scale;
            let json = serde_json::to_string(&c).unwrap();
            let err = serde_json::from_str::<LinearGaussian>(&json).unwrap_err().to_string();
            assert!(err.contains("sqrt_cov[0]: stored factor, precision or log-determinant disagrees"), "{err}");
        }
    }

    #[test]
    fn an_action_beyond_float64_is_an_overflow_error() {
        let c = LinearGaussian::new(
            vec![DMatrix::identity(2, 2) * 10.0],
            vec![DVector::zeros(2)],
            vec![DMatrix::identity(2, 2)],
        )
        .unwrap();
        let mut u = [0.0; 2];
        assert!(c.act(0, &[1.0, 2.0], None, &mut u).is_ok());
        assert_eq!(u, [10.0, 20.0]);
        assert!(matches!(c.act(0, &[1e308, 0.0], None, &mut u), Err(CoreError::Overflow { .. })));
        assert!(matches!(c.act(0, &[f64::NAN, 0.0], None, &mut u), Err(CoreError::NonFinite { .. })));
    }
}
