//! `LocalModel`: the fitted local dynamics and quadratic cost.

use nalgebra::{DMatrix, DVector};
use pyo3::prelude::*;
use pyo3::types::PyTuple;
use serde::Serialize;

use super::convert::{
    as_array, check_shape, format_shape, from_state, matrices, matrix_array, stack_matrices, stack_vectors,
    vector_array,
};
use super::errors::value_error;
use crate::model::LocalModel;

/// Local linear-Gaussian dynamics and quadratic cost in absolute coordinates.
#[pyclass(name = "LocalModel", module = "ilqg_rs._core", frozen)]
#[derive(Clone)]
pub struct PyLocalModel {
    pub(crate) inner: LocalModel,
    /// The fit quality, for a fitted model.
    pub(crate) cost_r2: Option<Vec<f64>>,
    pub(crate) cost_rmse: Option<Vec<f64>>,
}

#[allow(clippy::too_many_arguments)]
fn local_model_from_arrays(
    dyn_matrix: &Bound<'_, PyAny>,
    dyn_offset: &Bound<'_, PyAny>,
    dyn_cov: &Bound<'_, PyAny>,
    cost_zz: &Bound<'_, PyAny>,
    cost_z: &Bound<'_, PyAny>,
    final_xx: &Bound<'_, PyAny>,
    final_x: &Bound<'_, PyAny>,
    x0_mean: &Bound<'_, PyAny>,
    x0_cov: &Bound<'_, PyAny>,
) -> PyResult<LocalModel> {
    let f = as_array("F", dyn_matrix)?;
    let f = f.as_array();
    let shape = f.shape().to_vec();
    if shape.len() != 3 || shape[0] == 0 || shape[1] == 0 || shape[2] <= shape[1] {
        return Err(value_error(format!("F: expected (T, n, n+m) with T, n, m >= 1, got {}", format_shape(&shape))));
    }
    check_shape("F", &f, &["T", "n", "n+m"], &[None, None, None])?;
    let (horizon, n, nm) = (shape[0], shape[1], shape[2]);
    let checked = |name: &str, obj: &Bound<'_, PyAny>, labels: &[&str], exp: &[Option<usize>]| -> PyResult<Vec<f64>> {
        let a = as_array(name, obj)?;
        check_shape(name, &a.as_array(), labels, exp)?;
        Ok(a.as_array().iter().copied().collect())
    };
    let t = Some(horizon);
    let f_vec = checked("f", dyn_offset, &["T", "n"], &[t, Some(n)])?;
    let cov = checked("dyn_cov", dyn_cov, &["T", "n", "n"], &[t, Some(n), Some(n)])?;
    let czz = checked("cost_zz", cost_zz, &["T", "n+m", "n+m"], &[t, Some(nm), Some(nm)])?;
    let cz = checked("cost_z", cost_z, &["T", "n+m"], &[t, Some(nm)])?;
    let fxx = checked("final_xx", final_xx, &["n", "n"], &[Some(n), Some(n)])?;
    let fx = checked("final_x", final_x, &["n"], &[Some(n)])?;
    let mean = checked("x0_mean", x0_mean, &["n"], &[Some(n)])?;
    let x0c = checked("x0_cov", x0_cov, &["n", "n"], &[Some(n), Some(n)])?;
    let mats = |v: &[f64], r: usize, c: usize| -> Vec<DMatrix<f64>> {
        v.chunks(r * c).map(|s| DMatrix::from_row_slice(r, c, s)).collect()
    };
    let model = LocalModel {
        dyn_matrix: matrices(&f),
        dyn_offset: f_vec.chunks(n).map(DVector::from_column_slice).collect(),
        dyn_cov: mats(&cov, n, n),
        cost_zz: mats(&czz, nm, nm),
        cost_z: cz.chunks(nm).map(DVector::from_column_slice).collect(),
        final_xx: DMatrix::from_row_slice(n, n, &fxx),
        final_x: DVector::from_vec(fx),
        x0_mean: DVector::from_vec(mean),
        x0_cov: DMatrix::from_row_slice(n, n, &x0c),
    };
    model.validate()?;
    Ok(model)
}

#[pymethods]
impl PyLocalModel {
    #[new]
    #[pyo3(signature = (F, f, dyn_cov, cost_zz, cost_z, final_xx, final_x, x0_mean, x0_cov))]
    #[allow(non_snake_case, clippy::too_many_arguments)]
    fn new(
        F: &Bound<'_, PyAny>,
        f: &Bound<'_, PyAny>,
        dyn_cov: &Bound<'_, PyAny>,
        cost_zz: &Bound<'_, PyAny>,
        cost_z: &Bound<'_, PyAny>,
        final_xx: &Bound<'_, PyAny>,
        final_x: &Bound<'_, PyAny>,
        x0_mean: &Bound<'_, PyAny>,
        x0_cov: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let inner = local_model_from_arrays(F, f, dyn_cov, cost_zz, cost_z, final_xx, final_x, x0_mean, x0_cov)?;
        Ok(Self { inner, cost_r2: None, cost_rmse: None })
    }

    /// Dynamics matrices F, (T, n, n+m).
    #[getter(F)]
    fn dyn_matrix<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        stack_matrices(py, &self.inner.dyn_matrix)
    }
    /// Dynamics offsets f, (T, n).
    #[getter]
    fn f<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        stack_vectors(py, &self.inner.dyn_offset)
    }
    /// Residual covariance of the dynamics, (T, n, n).
    #[getter]
    fn dyn_cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        stack_matrices(py, &self.inner.dyn_cov)
    }
    /// Stage cost Hessians, (T, n+m, n+m).
    #[getter]
    fn cost_zz<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        stack_matrices(py, &self.inner.cost_zz)
    }
    /// Stage cost linear terms, (T, n+m).
    #[getter]
    fn cost_z<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        stack_vectors(py, &self.inner.cost_z)
    }
    #[getter]
    fn final_xx<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        matrix_array(py, &self.inner.final_xx)
    }
    #[getter]
    fn final_x<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, self.inner.final_x.as_slice())
    }
    #[getter]
    fn x0_mean<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, self.inner.x0_mean.as_slice())
    }
    #[getter]
    fn x0_cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        matrix_array(py, &self.inner.x0_cov)
    }
    /// R² of each per-step cost fit, (T,); None for a model built by hand.
    #[getter]
    fn cost_r2<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyAny>> {
        self.cost_r2.as_ref().map(|v| vector_array(py, v))
    }
    /// RMS residual of each per-step cost fit, (T,); None for a model built by hand.
    #[getter]
    fn cost_rmse<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyAny>> {
        self.cost_rmse.as_ref().map(|v| vector_array(py, v))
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

    /// Pickles as its JSON state, with the fit quality.
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let py = slf.py();
        let rebuild = py.import("ilqg_rs._core")?.getattr("_rebuild_local_model")?;
        let me = slf.get();
        let stored = StoredModel { model: &me.inner, cost_r2: &me.cost_r2, cost_rmse: &me.cost_rmse };
        let state = serde_json::to_string(&stored).expect("a model is plain numbers");
        PyTuple::new(py, [rebuild, PyTuple::new(py, [state])?.into_any()])
    }

    fn __repr__(&self) -> String {
        format!("LocalModel(T={}, n={}, m={})", self.inner.horizon(), self.inner.state_dim(), self.inner.action_dim())
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<PyLocalModel>().is_ok_and(|o| o.get().inner == self.inner)
    }
}

/// A pickled model: the model's fields and its fit quality, side by side.
#[derive(Serialize)]
struct StoredModel<'a> {
    #[serde(flatten)]
    model: &'a LocalModel,
    cost_r2: &'a Option<Vec<f64>>,
    cost_rmse: &'a Option<Vec<f64>>,
}

/// Unpickles a model from its state (JSON text, or a dict of arrays as older pickles hold);
/// the model is checked as it is read.
#[pyfunction]
pub(crate) fn _rebuild_local_model(state: &Bound<'_, PyAny>) -> PyResult<PyLocalModel> {
    let mut fields: serde_json::Map<String, serde_json::Value> = from_state(state)?;
    let mut quality = |key: &str| -> PyResult<Option<Vec<f64>>> {
        let value = fields.remove(key).unwrap_or(serde_json::Value::Null);
        serde_json::from_value(value).map_err(|e| value_error(format!("state: {key}: {e}")))
    };
    let (cost_r2, cost_rmse) = (quality("cost_r2")?, quality("cost_rmse")?);
    let inner =
        serde_json::from_value(serde_json::Value::Object(fields)).map_err(|e| value_error(format!("state: {e}")))?;
    Ok(PyLocalModel { inner, cost_r2, cost_rmse })
}
