//! `LinearGaussian`: the controller `u_t ~ N(K_t x_t + k_t, cov_t)`.

use numpy::ndarray::Array1;
use numpy::{IntoPyArray, PyArrayMethods};
use pyo3::exceptions::PyIndexError;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use super::convert::{
    as_array, check_shape, format_shape, from_state, integer_arg, matrices, stack_matrices, stack_vectors, vectors,
};
use super::envelope::PySafetyEnvelope;
use super::errors::value_error;
use crate::controller::LinearGaussian;

/// u_t ~ N(K_t x_t + k_t, cov_t): K (T, m, n), k (T, m), cov (T, m, m).
#[pyclass(name = "LinearGaussian", module = "ilqg_rs._core", frozen)]
#[derive(Clone)]
pub struct PyLinearGaussian {
    pub(crate) inner: LinearGaussian,
}

/// A controller from `K (T, m, n)`, `k (T, m)` and `cov (T, m, m)`, each checked by name.
fn controller_from_arrays(
    k_gain: &Bound<'_, PyAny>,
    k_offset: &Bound<'_, PyAny>,
    cov: &Bound<'_, PyAny>,
) -> PyResult<LinearGaussian> {
    let gains = as_array("K", k_gain)?;
    let gains = gains.as_array();
    let shape = gains.shape().to_vec();
    if shape.len() != 3 || shape.contains(&0) {
        return Err(value_error(format!("K: expected (T, m, n) with T, m, n >= 1, got {}", format_shape(&shape))));
    }
    check_shape("K", &gains, &["T", "m", "n"], &[None, None, None])?;
    let (horizon, m) = (shape[0], shape[1]);
    let offsets = as_array("k", k_offset)?;
    check_shape("k", &offsets.as_array(), &["T", "m"], &[Some(horizon), Some(m)])?;
    let covs = as_array("cov", cov)?;
    check_shape("cov", &covs.as_array(), &["T", "m", "m"], &[Some(horizon), Some(m), Some(m)])?;
    Ok(LinearGaussian::new(matrices(&gains), vectors(&offsets.as_array()), matrices(&covs.as_array()))?)
}

#[pymethods]
impl PyLinearGaussian {
    #[new]
    #[pyo3(signature = (K, k, cov))]
    #[allow(non_snake_case)]
    fn new(K: &Bound<'_, PyAny>, k: &Bound<'_, PyAny>, cov: &Bound<'_, PyAny>) -> PyResult<Self> {
        Ok(Self { inner: controller_from_arrays(K, k, cov)? })
    }

    /// Gains K, (T, m, n).
    #[getter(K)]
    fn gains<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        stack_matrices(py, &self.inner.gains)
    }
    /// Offsets k, (T, m).
    #[getter]
    fn k<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        stack_vectors(py, &self.inner.offsets)
    }
    /// Covariances, (T, m, m).
    #[getter]
    fn cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        stack_matrices(py, &self.inner.cov)
    }
    /// Triangular square roots A with A A' = cov, (T, m, m): act() adds A @ noise.
    #[getter]
    fn sqrt_cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        stack_matrices(py, &self.inner.sqrt_cov)
    }
    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    #[getter]
    fn state_dim(&self) -> usize {
        self.inner.state_dim()
    }
    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    /// Action at step t for x (n,) or a batch (B, n); noise: standard normal of the same leading
    /// shape, (m,) or (B, m), or None for the mean action K_t x + k_t.
    #[pyo3(signature = (t, x, noise = None))]
    fn act<'py>(
        &self,
        py: Python<'py>,
        t: &Bound<'py, PyAny>,
        x: &Bound<'py, PyAny>,
        noise: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let horizon = self.inner.horizon();
        let index = integer_arg("t", t)?;
        let t = match index.extract::<usize>() {
            Ok(t) if t < horizon => t,
            _ => return Err(PyIndexError::new_err(format!("t: expected 0 <= t < T = {horizon}, got {index}"))),
        };
        let (n, m) = (self.inner.state_dim(), self.inner.action_dim());
        let x = as_array("x", x)?;
        let x = x.as_array();
        let single = x.ndim() == 1;
        if single {
            check_shape("x", &x, &["n"], &[Some(n)])?;
        } else {
            check_shape("x", &x, &["B", "n"], &[None, Some(n)])?;
        }
        let batch = if single { 1 } else { x.shape()[0] };
        let xs: Vec<f64> = x.iter().copied().collect();
        let noise = match noise {
            None => None,
            Some(obj) => {
                let arr = as_array("noise", obj)?;
                let view = arr.as_array();
                if single {
                    check_shape("noise", &view, &["m"], &[Some(m)])?;
                } else {
                    check_shape("noise", &view, &["B", "m"], &[Some(batch), Some(m)])?;
                }
                Some(view.iter().copied().collect::<Vec<f64>>())
            }
        };
        let mut out = vec![0.0; batch * m];
        for b in 0..batch {
            let eps = noise.as_ref().map(|v| &v[b * m..(b + 1) * m]);
            self.inner.act(t, &xs[b * n..(b + 1) * n], eps, &mut out[b * m..(b + 1) * m])?;
        }
        let array = Array1::from_vec(out).into_pyarray(py);
        if single {
            Ok(array.into_any())
        } else {
            Ok(array.reshape([batch, m])?.into_any())
        }
    }

    /// Pickles as its JSON state (every part, so the round trip is exact).
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let py = slf.py();
        let rebuild = py.import("ilqg_rs._core")?.getattr("_rebuild_linear_gaussian")?;
        let state = serde_json::to_string(&slf.get().inner).expect("a controller is plain numbers");
        PyTuple::new(py, [rebuild, PyTuple::new(py, [state])?.into_any()])
    }

    /// The safety envelope act() applies, or None.
    #[getter]
    fn envelope(&self) -> Option<PySafetyEnvelope> {
        self.inner.envelope.clone().map(|inner| PySafetyEnvelope { inner })
    }

    /// A copy carrying `envelope` (None: a copy without one).
    #[pyo3(signature = (envelope))]
    fn with_envelope(&self, envelope: Option<&Bound<'_, PySafetyEnvelope>>) -> PyResult<Self> {
        let envelope = envelope.map(|e| e.get().inner.clone());
        Ok(Self { inner: self.inner.with_envelope(envelope)? })
    }

    fn __repr__(&self) -> String {
        format!(
            "LinearGaussian(T={}, m={}, n={}{})",
            self.inner.horizon(),
            self.inner.action_dim(),
            self.inner.state_dim(),
            if self.inner.envelope.is_some() { ", with envelope" } else { "" }
        )
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<PyLinearGaussian>().is_ok_and(|o| o.get().inner == self.inner)
    }
}

/// Unpickles a controller from its state: JSON text, or (older pickles) a dict of arrays.
#[pyfunction]
pub(crate) fn _rebuild_linear_gaussian(state: &Bound<'_, PyAny>) -> PyResult<PyLinearGaussian> {
    Ok(PyLinearGaussian { inner: from_state(state)? })
}
