//! The local linear-Gaussian dynamics and quadratic cost that the regressions fit and the
//! backward pass and the KL read.
//!
//! Notation: state `x` (n), action `u` (m), `z = [x; u]` (n+m), horizon `T`.

use nalgebra::{DMatrix, DVector};
use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::controller::LinearGaussian;
use crate::error::{shape_error, Result};
use crate::serialize;
use crate::validate::{check_matrix, check_psd, check_symmetric, check_vector};

/// The local linear-Gaussian dynamics and quadratic cost, in absolute coordinates:
///
/// * dynamics `x_{t+1} = F_t z_t + f_t + w_t`, `w_t ~ N(0, dyn_cov_t)`, `t = 0..T-1`;
/// * stage cost `1/2 z' C_t z + c_t' z` for `t = 0..T-1`, final cost `1/2 x' C_T x + c_T' x`;
/// * start distribution `x_0 ~ N(x0_mean, x0_cov)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
// remote = "Self": the derives become inherent functions; the trait impls below add the checks.
#[serde(remote = "Self", deny_unknown_fields)]
pub struct LocalModel {
    /// `F_t`, each `(n, n+m)`.
    #[serde(rename = "F", with = "serialize::matrices")]
    pub dyn_matrix: Vec<DMatrix<f64>>,
    /// `f_t`, each `(n,)`.
    #[serde(rename = "f", with = "serialize::vectors")]
    pub dyn_offset: Vec<DVector<f64>>,
    /// Residual covariance of the dynamics, each `(n, n)`, symmetric PSD.
    #[serde(with = "serialize::matrices")]
    pub dyn_cov: Vec<DMatrix<f64>>,
    /// `C_t`, each `(n+m, n+m)`, symmetric.
    #[serde(with = "serialize::matrices")]
    pub cost_zz: Vec<DMatrix<f64>>,
    /// `c_t`, each `(n+m,)`.
    #[serde(with = "serialize::vectors")]
    pub cost_z: Vec<DVector<f64>>,
    /// `(n, n)`, symmetric.
    #[serde(with = "serialize::matrix")]
    pub final_xx: DMatrix<f64>,
    /// `(n,)`.
    #[serde(with = "serialize::vector")]
    pub final_x: DVector<f64>,
    /// `(n,)`.
    #[serde(with = "serialize::vector")]
    pub x0_mean: DVector<f64>,
    /// `(n, n)`, symmetric PSD.
    #[serde(with = "serialize::matrix")]
    pub x0_cov: DMatrix<f64>,
}

impl Serialize for LocalModel {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        LocalModel::serialize(self, s)
    }
}

impl<'de> Deserialize<'de> for LocalModel {
    /// Reads a model and checks it ([`LocalModel::validate`]).
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let model = LocalModel::deserialize(d)?;
        model.validate().map_err(D::Error::custom)?;
        Ok(model)
    }
}

impl LocalModel {
    /// Checks sizes, finiteness, symmetry and (for covariances) positive semi-definiteness.
    ///
    /// # Errors
    /// `Shape`, `NonFinite`, `BadCovariance`.
    pub fn validate(&self) -> Result<()> {
        let horizon = self.dyn_matrix.len();
        if horizon == 0 {
            return Err(shape_error("F", "(T, n, n+m) with T >= 1".into(), "T = 0".into()));
        }
        let (n, nm) = self.dyn_matrix[0].shape();
        if nm <= n {
            return Err(shape_error("F", "(T, n, n+m) with m >= 1".into(), format!("(T, {n}, {nm})")));
        }
        for (name, len) in [
            ("f", self.dyn_offset.len()),
            ("dyn_cov", self.dyn_cov.len()),
            ("cost_zz", self.cost_zz.len()),
            ("cost_z", self.cost_z.len()),
        ] {
            if len != horizon {
                return Err(shape_error(name, format!("T = {horizon} steps like F"), format!("{len} steps")));
            }
        }
        for t in 0..horizon {
            check_matrix("F", Some(t), &self.dyn_matrix[t], n, nm)?;
            check_vector("f", Some(t), &self.dyn_offset[t], n)?;
            check_matrix("dyn_cov", Some(t), &self.dyn_cov[t], n, n)?;
            check_matrix("cost_zz", Some(t), &self.cost_zz[t], nm, nm)?;
            check_vector("cost_z", Some(t), &self.cost_z[t], nm)?;
            check_symmetric("dyn_cov", Some(t), &self.dyn_cov[t])?;
            check_psd("dyn_cov", Some(t), &self.dyn_cov[t])?;
            check_symmetric("cost_zz", Some(t), &self.cost_zz[t])?;
        }
        check_matrix("final_xx", None, &self.final_xx, n, n)?;
        check_vector("final_x", None, &self.final_x, n)?;
        check_vector("x0_mean", None, &self.x0_mean, n)?;
        check_matrix("x0_cov", None, &self.x0_cov, n, n)?;
        check_symmetric("final_xx", None, &self.final_xx)?;
        check_symmetric("x0_cov", None, &self.x0_cov)?;
        check_psd("x0_cov", None, &self.x0_cov)
    }

    pub fn horizon(&self) -> usize {
        self.dyn_matrix.len()
    }
    /// Every number the model stores (for finiteness checks).
    pub(crate) fn values(&self) -> impl Iterator<Item = f64> + '_ {
        let mats = self.dyn_matrix.iter().chain(&self.dyn_cov).chain(&self.cost_zz);
        let vecs = self.dyn_offset.iter().chain(&self.cost_z);
        mats.flat_map(|m| m.iter().copied())
            .chain(vecs.flat_map(|v| v.iter().copied()))
            .chain(self.final_xx.iter().copied())
            .chain(self.final_x.iter().copied())
            .chain(self.x0_mean.iter().copied())
            .chain(self.x0_cov.iter().copied())
    }
    pub fn state_dim(&self) -> usize {
        self.dyn_matrix[0].nrows()
    }
    pub fn action_dim(&self) -> usize {
        self.dyn_matrix[0].ncols() - self.state_dim()
    }

    /// Checks that a controller has this model's horizon and dimensions.
    pub(crate) fn check_controller(&self, name: &str, controller: &LinearGaussian) -> Result<()> {
        let expected = (self.horizon(), self.action_dim(), self.state_dim());
        let got = (controller.horizon(), controller.action_dim(), controller.state_dim());
        if expected != got {
            return Err(shape_error(
                &format!("{name}.K"),
                format!("(T, m, n) = {expected:?} like the model"),
                format!("{got:?}"),
            ));
        }
        Ok(())
    }
}
