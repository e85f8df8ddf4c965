//! The Python binding: converts arrays, releases the GIL around numerical work and maps
//! [`CoreError`] to Python exceptions in one place. The only module that uses pyo3 and numpy.
//!
//! Arrays come in through `numpy.asarray(..., dtype=float64)` (lists and integer arrays are
//! accepted), are checked by [`check_shape`], and go out as new C-order float64 arrays.

use nalgebra::{DMatrix, DVector};
use numpy::ndarray::{Array1, Array2, Array3, ArrayViewD, Axis};
use numpy::{AllowTypeChange, IntoPyArray, PyArrayLikeDyn, PyArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyIndexError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use crate::envelope::{EnvelopeMode, SafetyEnvelope};
use crate::error::CoreError;
use crate::learner::{self, Accepted, Candidate, Config, GpsMemory, Pending, Reference, Score, StepRule, TaskConfig};
use crate::model::{Batch, LinearGaussian, LocalModel};
use crate::regression::CostModel;

create_exception!(
    ilqg_rs._core,
    NotPositiveDefinite,
    PyValueError,
    "Q_uu of the backward pass is not positive definite for this eta (attributes: step, eta)."
);
create_exception!(ilqg_rs._core, EtaSearchError, PyRuntimeError, "The eta search found no eta meeting the KL bound.");
create_exception!(
    ilqg_rs._core,
    EnvelopeViolation,
    PyValueError,
    "A command outside the safety envelope was refused, or no command is allowed (attributes: joint, value, allowed)."
);

/// The one conversion from core errors to Python exceptions.
fn to_py_err(err: CoreError) -> PyErr {
    let message = err.to_string();
    match err {
        CoreError::NotPositiveDefinite { step, eta } => Python::attach(|py| {
            let exc = NotPositiveDefinite::new_err(message);
            let value = exc.value(py);
            // Attributes for callers that want to react (e.g. raise eta); ignore failures to set.
            let _ = value.setattr("step", step);
            let _ = value.setattr("eta", eta);
            exc
        }),
        CoreError::EtaSearch { .. } => EtaSearchError::new_err(message),
        CoreError::Envelope { joint, value, allowed } => Python::attach(|py| {
            let exc = EnvelopeViolation::new_err(message);
            let instance = exc.value(py);
            let _ = instance.setattr("joint", joint);
            let _ = instance.setattr("value", value);
            let _ = instance.setattr("allowed", allowed);
            exc
        }),
        CoreError::Protocol { .. } => PyRuntimeError::new_err(message),
        CoreError::Shape { .. }
        | CoreError::NonFinite { .. }
        | CoreError::Invalid { .. }
        | CoreError::BadCovariance { .. }
        | CoreError::TooFewSamples { .. } => PyValueError::new_err(message),
    }
}

/// Runs numerical work without the GIL and converts its error.
fn without_gil<T: Send, F: Send + FnOnce() -> crate::Result<T>>(py: Python<'_>, work: F) -> PyResult<T> {
    py.detach(work).map_err(to_py_err)
}

type Array<'py> = PyArrayLikeDyn<'py, f64, AllowTypeChange>;

/// Converts an argument to a float64 array, naming it when that fails.
fn as_array<'py>(name: &str, obj: &Bound<'py, PyAny>) -> PyResult<Array<'py>> {
    obj.extract::<Array<'py>>()
        .map_err(|_| PyValueError::new_err(format!("{name}: expected an array of real numbers, got {}", type_name(obj))))
}

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "an unknown type".into())
}

/// Checks `array`'s shape against labelled dimensions (`None` = any size) and finiteness:
/// `"states: expected (N, T+1, n) = (40, 3, 7), got (40, 2, 7)"`.
fn check_shape(name: &str, array: &ArrayViewD<f64>, labels: &[&str], expected: &[Option<usize>]) -> PyResult<()> {
    let shape = array.shape();
    let matches = shape.len() == expected.len() && shape.iter().zip(expected).all(|(s, e)| e.is_none_or(|e| e == *s));
    if !matches {
        let resolved: Vec<String> = expected
            .iter()
            .enumerate()
            .map(|(i, e)| match e {
                Some(v) => v.to_string(),
                None => shape.get(i).map_or_else(|| labels[i].to_string(), |s| s.to_string()),
            })
            .collect();
        return Err(PyValueError::new_err(format!(
            "{name}: expected ({}) = ({}), got {}",
            labels.join(", "),
            resolved.join(", "),
            format_shape(shape)
        )));
    }
    if array.iter().any(|v| !v.is_finite()) {
        return Err(PyValueError::new_err(format!("{name}: contains NaN or Inf")));
    }
    Ok(())
}

fn format_shape(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => format!("({})", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

fn matrices(a: &ArrayViewD<f64>) -> Vec<DMatrix<f64>> {
    a.axis_iter(Axis(0)).map(|m| matrix(&m)).collect()
}
fn matrix(a: &ArrayViewD<f64>) -> DMatrix<f64> {
    let s = a.shape();
    DMatrix::from_fn(s[0], s[1], |i, j| a[[i, j]])
}
fn vectors(a: &ArrayViewD<f64>) -> Vec<DVector<f64>> {
    a.axis_iter(Axis(0)).map(|v| vector(&v)).collect()
}
fn vector(a: &ArrayViewD<f64>) -> DVector<f64> {
    DVector::from_iterator(a.len(), a.iter().copied())
}

fn stack_matrices<'py>(py: Python<'py>, mats: &[DMatrix<f64>]) -> Bound<'py, PyAny> {
    let (r, c) = mats.first().map_or((0, 0), |m| m.shape());
    Array3::from_shape_fn((mats.len(), r, c), |(t, i, j)| mats[t][(i, j)]).into_pyarray(py).into_any()
}
fn stack_vectors<'py>(py: Python<'py>, vecs: &[DVector<f64>]) -> Bound<'py, PyAny> {
    let len = vecs.first().map_or(0, |v| v.len());
    Array2::from_shape_fn((vecs.len(), len), |(t, i)| vecs[t][i]).into_pyarray(py).into_any()
}
fn matrix_array<'py>(py: Python<'py>, m: &DMatrix<f64>) -> Bound<'py, PyAny> {
    Array2::from_shape_fn(m.shape(), |(i, j)| m[(i, j)]).into_pyarray(py).into_any()
}
fn vector_array<'py>(py: Python<'py>, v: &[f64]) -> Bound<'py, PyAny> {
    Array1::from_vec(v.to_vec()).into_pyarray(py).into_any()
}

// ---------------------------------------------------------------------------------------------
// LinearGaussian

/// u_t ~ N(K_t x_t + k_t, cov_t): K (T, m, n), k (T, m), cov (T, m, m).
#[pyclass(name = "LinearGaussian", module = "ilqg_rs._core", frozen)]
#[derive(Clone)]
pub struct PyLinearGaussian {
    pub inner: LinearGaussian,
}

fn linear_gaussian_arrays(
    k_gain: &Bound<'_, PyAny>,
    k_offset: &Bound<'_, PyAny>,
    cov: &Bound<'_, PyAny>,
) -> PyResult<(Vec<DMatrix<f64>>, Vec<DVector<f64>>, Vec<DMatrix<f64>>)> {
    let gains = as_array("K", k_gain)?;
    let gains = gains.as_array();
    let shape = gains.shape().to_vec();
    if shape.len() != 3 || shape.contains(&0) {
        return Err(PyValueError::new_err(format!("K: expected (T, m, n) with T, m, n >= 1, got {}", format_shape(&shape))));
    }
    check_shape("K", &gains, &["T", "m", "n"], &[None, None, None])?;
    let (horizon, m) = (shape[0], shape[1]);
    let offsets = as_array("k", k_offset)?;
    check_shape("k", &offsets.as_array(), &["T", "m"], &[Some(horizon), Some(m)])?;
    let covs = as_array("cov", cov)?;
    check_shape("cov", &covs.as_array(), &["T", "m", "m"], &[Some(horizon), Some(m), Some(m)])?;
    Ok((matrices(&gains), vectors(&offsets.as_array()), matrices(&covs.as_array())))
}

#[pymethods]
impl PyLinearGaussian {
    #[new]
    #[pyo3(signature = (K, k, cov))]
    #[allow(non_snake_case)]
    fn new(K: &Bound<'_, PyAny>, k: &Bound<'_, PyAny>, cov: &Bound<'_, PyAny>) -> PyResult<Self> {
        let (gains, offsets, covs) = linear_gaussian_arrays(K, k, cov)?;
        Ok(Self { inner: LinearGaussian::new(gains, offsets, covs).map_err(to_py_err)? })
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
    fn act<'py>(&self, py: Python<'py>, t: i64, x: &Bound<'py, PyAny>, noise: Option<&Bound<'py, PyAny>>) -> PyResult<Bound<'py, PyAny>> {
        let horizon = self.inner.horizon();
        if t < 0 || t as usize >= horizon {
            return Err(PyIndexError::new_err(format!("t: expected 0 <= t < T = {horizon}, got {t}")));
        }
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
            self.inner.act(t as usize, &xs[b * n..(b + 1) * n], eps, &mut out[b * m..(b + 1) * m]).map_err(to_py_err)?;
        }
        let array = Array1::from_vec(out).into_pyarray(py);
        if single {
            Ok(array.into_any())
        } else {
            Ok(array.reshape([batch, m])?.into_any())
        }
    }

    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let py = slf.py();
        let rebuild = py.import("ilqg_rs._core")?.getattr("_rebuild_linear_gaussian")?;
        let state = controller_state(py, &slf.get().inner)?;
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
        Ok(Self { inner: self.inner.with_envelope(envelope).map_err(to_py_err)? })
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

fn controller_state<'py>(py: Python<'py>, c: &LinearGaussian) -> PyResult<Bound<'py, PyAny>> {
    let d = PyDict::new(py);
    d.set_item("K", stack_matrices(py, &c.gains))?;
    d.set_item("k", stack_vectors(py, &c.offsets))?;
    d.set_item("cov", stack_matrices(py, &c.cov))?;
    d.set_item("sqrt_cov", stack_matrices(py, &c.sqrt_cov))?;
    d.set_item("precision", stack_matrices(py, &c.precision))?;
    d.set_item("log_det_cov", vector_array(py, &c.log_det_cov))?;
    if let Some(e) = &c.envelope {
        d.set_item("envelope", envelope_state(py, e)?)?;
    }
    Ok(d.into_any())
}

fn item<'py>(d: &Bound<'py, PyAny>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    d.get_item(key).map_err(|_| PyValueError::new_err(format!("state: missing entry '{key}'")))
}

fn controller_from_state(d: &Bound<'_, PyAny>) -> PyResult<LinearGaussian> {
    let (gains, offsets, cov) = linear_gaussian_arrays(&item(d, "K")?, &item(d, "k")?, &item(d, "cov")?)?;
    let sqrt_cov = matrices(&as_array("sqrt_cov", &item(d, "sqrt_cov")?)?.as_array());
    let precision = matrices(&as_array("precision", &item(d, "precision")?)?.as_array());
    let log_det = as_array("log_det_cov", &item(d, "log_det_cov")?)?.as_array().iter().copied().collect();
    let controller = LinearGaussian::from_parts(gains, offsets, cov, sqrt_cov, precision, log_det).map_err(to_py_err)?;
    match d.get_item("envelope").ok().filter(|e| !e.is_none()) {
        None => Ok(controller),
        Some(e) => controller.with_envelope(Some(envelope_from_state(&e)?)).map_err(to_py_err),
    }
}

#[pyfunction]
fn _rebuild_linear_gaussian(state: &Bound<'_, PyAny>) -> PyResult<PyLinearGaussian> {
    Ok(PyLinearGaussian { inner: controller_from_state(state)? })
}

// ---------------------------------------------------------------------------------------------
// SafetyEnvelope

/// Joint limits, maximum step and maximum distance from a center, each (m,), applied to
/// every command for an arm: clipped into the allowed box or refused.
#[pyclass(name = "SafetyEnvelope", module = "ilqg_rs._core", frozen)]
#[derive(Clone)]
pub struct PySafetyEnvelope {
    pub inner: SafetyEnvelope,
}

/// The envelope's vectors from numbers or (m,) arrays, numbers broadcast to the m of the
/// arrays (`None` stays `None`).
fn broadcast_vectors(args: &[(&str, Option<&Bound<'_, PyAny>>)]) -> PyResult<Vec<Option<Vec<f64>>>> {
    let mut values = Vec::with_capacity(args.len());
    let mut dim: Option<(usize, &str)> = None;
    for &(name, obj) in args {
        let Some(obj) = obj else {
            values.push(None);
            continue;
        };
        let a = as_array(name, obj)?;
        let view = a.as_array();
        match view.ndim() {
            0 => {}
            1 => match dim {
                Some((m, first)) if m != view.len() => {
                    return Err(PyValueError::new_err(format!("{name}: expected a number or (m,) = ({m},) like {first}, got ({},)", view.len())));
                }
                Some(_) => {}
                None => dim = Some((view.len(), name)),
            },
            _ => return Err(PyValueError::new_err(format!("{name}: expected a number or (m,), got {}", format_shape(view.shape())))),
        }
        values.push(Some(view.iter().copied().collect::<Vec<f64>>()));
    }
    let Some((m, _)) = dim else {
        return Err(PyValueError::new_err("low/high: expected at least one of the limits as an (m,) array to give m (numbers broadcast to it)"));
    };
    Ok(values.into_iter().map(|v| v.map(|v| if v.len() == 1 && m != 1 { vec![v[0]; m] } else { v })).collect())
}

fn optional_vector<'py>(py: Python<'py>, v: Option<&[f64]>) -> Option<Bound<'py, PyAny>> {
    v.map(|v| vector_array(py, v))
}

impl PySafetyEnvelope {
    /// `u` and `x` of the same shape, (m,) or (B, m), as flat vectors with the batch size
    /// (`None` for a single command).
    fn commands(&self, u: &Bound<'_, PyAny>, x: &Bound<'_, PyAny>) -> PyResult<(Vec<f64>, Vec<f64>, Option<usize>)> {
        let m = self.inner.dim();
        let u = as_array("u", u)?;
        let u = u.as_array();
        let batch = if u.ndim() == 1 {
            check_shape("u", &u, &["m"], &[Some(m)])?;
            None
        } else {
            check_shape("u", &u, &["B", "m"], &[None, Some(m)])?;
            Some(u.shape()[0])
        };
        let x = as_array("x", x)?;
        let x = x.as_array();
        match batch {
            None => check_shape("x", &x, &["m"], &[Some(m)])?,
            Some(b) => check_shape("x", &x, &["B", "m"], &[Some(b), Some(m)])?,
        }
        Ok((u.iter().copied().collect(), x.iter().copied().collect(), batch))
    }
}

#[pymethods]
impl PySafetyEnvelope {
    #[new]
    #[pyo3(signature = (low, high, max_step = None, center = None, max_distance = None, mode = "clip"))]
    fn new(
        low: &Bound<'_, PyAny>,
        high: &Bound<'_, PyAny>,
        max_step: Option<&Bound<'_, PyAny>>,
        center: Option<&Bound<'_, PyAny>>,
        max_distance: Option<&Bound<'_, PyAny>>,
        mode: &str,
    ) -> PyResult<Self> {
        let mode = EnvelopeMode::parse(mode).map_err(to_py_err)?;
        let args = [("low", Some(low)), ("high", Some(high)), ("max_step", max_step), ("center", center), ("max_distance", max_distance)];
        let mut v = broadcast_vectors(&args)?.into_iter();
        let mut next = || v.next().expect("one value per argument");
        let (low, high) = (next().expect("given"), next().expect("given"));
        let (max_step, center, max_distance) = (next(), next(), next());
        Ok(Self { inner: SafetyEnvelope::new(low, high, max_step, center, max_distance, mode).map_err(to_py_err)? })
    }

    /// Lower joint limits (m,), margin included.
    #[getter]
    fn low<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, self.inner.low())
    }
    /// Upper joint limits (m,), margin included.
    #[getter]
    fn high<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, self.inner.high())
    }
    /// Maximum |u - x| per joint (m,), or None.
    #[getter]
    fn max_step<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyAny>> {
        optional_vector(py, self.inner.max_step())
    }
    /// The center of max_distance (m,) (the start pose), or None.
    #[getter]
    fn center<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyAny>> {
        optional_vector(py, self.inner.center())
    }
    /// Maximum |u - center| per joint (m,), or None.
    #[getter]
    fn max_distance<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyAny>> {
        optional_vector(py, self.inner.max_distance())
    }
    /// "clip" or "refuse".
    #[getter]
    fn mode(&self) -> &'static str {
        self.inner.mode().name()
    }
    /// m, the number of joints.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    /// The commands u brought into the envelope at the current joints x (same shape, (m,) or
    /// (B, m)): clipped, or refused with EnvelopeViolation; a new array.
    fn apply<'py>(&self, py: Python<'py>, u: &Bound<'py, PyAny>, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let (mut u, x, batch) = self.commands(u, x)?;
        let m = self.inner.dim();
        for (ub, xb) in u.chunks_mut(m).zip(x.chunks(m)) {
            self.inner.apply(ub, xb).map_err(to_py_err)?;
        }
        let array = Array1::from_vec(u).into_pyarray(py);
        match batch {
            None => Ok(array.into_any()),
            Some(b) => Ok(array.reshape([b, m])?.into_any()),
        }
    }

    /// Whether the commands u lie in the envelope at the current joints x (same shape, (m,)
    /// or (B, m)): a bool, or a (B,) bool array.
    fn contains<'py>(&self, py: Python<'py>, u: &Bound<'py, PyAny>, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let (u, x, batch) = self.commands(u, x)?;
        let m = self.inner.dim();
        let inside = u.chunks(m).zip(x.chunks(m)).map(|(ub, xb)| self.inner.contains(ub, xb)).collect::<crate::Result<Vec<bool>>>();
        let inside = inside.map_err(to_py_err)?;
        match batch {
            None => Ok(pyo3::types::PyBool::new(py, inside[0]).to_owned().into_any()),
            Some(_) => Ok(Array1::from_vec(inside).into_pyarray(py).into_any()),
        }
    }

    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let py = slf.py();
        let e = &slf.get().inner;
        let args = (
            vector_array(py, e.low()),
            vector_array(py, e.high()),
            optional_vector(py, e.max_step()),
            optional_vector(py, e.center()),
            optional_vector(py, e.max_distance()),
            e.mode().name(),
        );
        (slf.get_type(), args).into_pyobject(py)
    }

    fn __repr__(&self) -> String {
        let list = |v: &[f64]| format!("[{}]", v.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(", "));
        let optional = |v: Option<&[f64]>| v.map_or("None".to_string(), list);
        let e = &self.inner;
        format!(
            "SafetyEnvelope(low={}, high={}, max_step={}, center={}, max_distance={}, mode='{}')",
            list(e.low()),
            list(e.high()),
            optional(e.max_step()),
            optional(e.center()),
            optional(e.max_distance()),
            e.mode().name()
        )
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<PySafetyEnvelope>().is_ok_and(|o| o.get().inner == self.inner)
    }
}

fn envelope_state<'py>(py: Python<'py>, e: &SafetyEnvelope) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("low", vector_array(py, e.low()))?;
    d.set_item("high", vector_array(py, e.high()))?;
    d.set_item("max_step", optional_vector(py, e.max_step()))?;
    d.set_item("center", optional_vector(py, e.center()))?;
    d.set_item("max_distance", optional_vector(py, e.max_distance()))?;
    d.set_item("mode", e.mode().name())?;
    Ok(d)
}

fn envelope_from_state(d: &Bound<'_, PyAny>) -> PyResult<SafetyEnvelope> {
    let vec = |key: &str| -> PyResult<Option<Vec<f64>>> {
        Ok(match optional_item(d, key)? {
            None => None,
            Some(v) => Some(vector_arg(key, &v, None)?.as_slice().to_vec()),
        })
    };
    let (low, high) = (vec("low")?, vec("high")?);
    let (Some(low), Some(high)) = (low, high) else {
        return Err(PyValueError::new_err("state: envelope needs low and high"));
    };
    let mode = EnvelopeMode::parse(&item(d, "mode")?.extract::<String>()?).map_err(to_py_err)?;
    SafetyEnvelope::new(low, high, vec("max_step")?, vec("center")?, vec("max_distance")?, mode).map_err(to_py_err)
}

// ---------------------------------------------------------------------------------------------
// LocalModel

/// Local linear-Gaussian dynamics and quadratic cost in absolute coordinates.
#[pyclass(name = "LocalModel", module = "ilqg_rs._core", frozen)]
#[derive(Clone)]
pub struct PyLocalModel {
    pub inner: LocalModel,
    cost_r2: Option<Vec<f64>>,
    cost_rmse: Option<Vec<f64>>,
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
        return Err(PyValueError::new_err(format!(
            "F: expected (T, n, n+m) with T, n, m >= 1, got {}",
            format_shape(&shape)
        )));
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
    model.validate().map_err(to_py_err)?;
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

    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let py = slf.py();
        let rebuild = py.import("ilqg_rs._core")?.getattr("_rebuild_local_model")?;
        let state = model_state(py, &slf.get().inner)?;
        let me = slf.get();
        state.set_item("cost_r2", me.cost_r2.as_ref().map(|v| vector_array(py, v)))?;
        state.set_item("cost_rmse", me.cost_rmse.as_ref().map(|v| vector_array(py, v)))?;
        PyTuple::new(py, [rebuild, PyTuple::new(py, [state])?.into_any()])
    }

    fn __repr__(&self) -> String {
        format!(
            "LocalModel(T={}, n={}, m={})",
            self.inner.horizon(),
            self.inner.state_dim(),
            self.inner.action_dim()
        )
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<PyLocalModel>().is_ok_and(|o| o.get().inner == self.inner)
    }
}

fn model_state<'py>(py: Python<'py>, m: &LocalModel) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("F", stack_matrices(py, &m.dyn_matrix))?;
    d.set_item("f", stack_vectors(py, &m.dyn_offset))?;
    d.set_item("dyn_cov", stack_matrices(py, &m.dyn_cov))?;
    d.set_item("cost_zz", stack_matrices(py, &m.cost_zz))?;
    d.set_item("cost_z", stack_vectors(py, &m.cost_z))?;
    d.set_item("final_xx", matrix_array(py, &m.final_xx))?;
    d.set_item("final_x", vector_array(py, m.final_x.as_slice()))?;
    d.set_item("x0_mean", vector_array(py, m.x0_mean.as_slice()))?;
    d.set_item("x0_cov", matrix_array(py, &m.x0_cov))?;
    Ok(d)
}

fn model_from_state(d: &Bound<'_, PyAny>) -> PyResult<LocalModel> {
    local_model_from_arrays(
        &item(d, "F")?,
        &item(d, "f")?,
        &item(d, "dyn_cov")?,
        &item(d, "cost_zz")?,
        &item(d, "cost_z")?,
        &item(d, "final_xx")?,
        &item(d, "final_x")?,
        &item(d, "x0_mean")?,
        &item(d, "x0_cov")?,
    )
}

fn optional_vec(d: &Bound<'_, PyAny>, key: &str) -> PyResult<Option<Vec<f64>>> {
    match d.get_item(key) {
        Ok(v) if !v.is_none() => Ok(Some(as_array(key, &v)?.as_array().iter().copied().collect())),
        _ => Ok(None),
    }
}

#[pyfunction]
fn _rebuild_local_model(state: &Bound<'_, PyAny>) -> PyResult<PyLocalModel> {
    Ok(PyLocalModel {
        inner: model_from_state(state)?,
        cost_r2: optional_vec(state, "cost_r2")?,
        cost_rmse: optional_vec(state, "cost_rmse")?,
    })
}

// ---------------------------------------------------------------------------------------------
// Free functions

/// An owned copy of a batch's arrays with their sizes, to hand to the core without the GIL.
struct OwnedBatch {
    sizes: (usize, usize, usize, usize),
    states: Vec<f64>,
    actions: Vec<f64>,
    costs: Vec<f64>,
}

impl OwnedBatch {
    /// `states (N, T+1, n)`, `actions (N, T, m)`, `costs (N, T+1)`; `dims = Some((T, n, m))` to
    /// require those sizes.
    fn extract(
        states: &Bound<'_, PyAny>,
        actions: &Bound<'_, PyAny>,
        costs: &Bound<'_, PyAny>,
        dims: Option<(usize, usize, usize)>,
    ) -> PyResult<Self> {
        let s = as_array("states", states)?;
        let s = s.as_array();
        let (t1, n) = match dims {
            Some((t, n, _)) => (Some(t + 1), Some(n)),
            None => (None, None),
        };
        check_shape("states", &s, &["N", "T+1", "n"], &[None, t1, n])?;
        let shape = s.shape().to_vec();
        let (samples, horizon, n) = (shape[0], shape[1].saturating_sub(1), shape[2]);
        if horizon == 0 || n == 0 {
            return Err(PyValueError::new_err(format!("states: expected (N, T+1, n) with T, n >= 1, got {}", format_shape(&shape))));
        }
        let a = as_array("actions", actions)?;
        let a = a.as_array();
        check_shape("actions", &a, &["N", "T", "m"], &[Some(samples), Some(horizon), dims.map(|d| d.2)])?;
        let m = a.shape()[2];
        if m == 0 {
            return Err(PyValueError::new_err("actions: expected (N, T, m) with m >= 1, got m = 0"));
        }
        let c = as_array("costs", costs)?;
        let c = c.as_array();
        check_shape("costs", &c, &["N", "T+1"], &[Some(samples), Some(horizon + 1)])?;
        Ok(Self {
            sizes: (samples, horizon, n, m),
            states: s.iter().copied().collect(),
            actions: a.iter().copied().collect(),
            costs: c.iter().copied().collect(),
        })
    }

    fn view(&self) -> crate::Result<Batch<'_>> {
        let (samples, horizon, n, m) = self.sizes;
        Batch::new(samples, horizon, n, m, &self.states, &self.actions, &self.costs)
    }
}

/// Fits the local model: dynamics per step and the quadratic cost model.
#[pyfunction]
#[pyo3(signature = (
    states, actions, costs, cost_model = "state", ridge = 1e-6, psd = true, *, tool_points = None,
    targets = None, v = 0.1, alpha = 1e-7, reference_states = None, reference_points = None
))]
#[allow(clippy::too_many_arguments)]
fn fit(
    py: Python<'_>,
    states: &Bound<'_, PyAny>,
    actions: &Bound<'_, PyAny>,
    costs: &Bound<'_, PyAny>,
    cost_model: &str,
    ridge: f64,
    psd: bool,
    tool_points: Option<&Bound<'_, PyAny>>,
    targets: Option<&Bound<'_, PyAny>>,
    v: f64,
    alpha: f64,
    reference_states: Option<&Bound<'_, PyAny>>,
    reference_points: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyLocalModel> {
    let cost_model = CostModel::parse(cost_model).map_err(to_py_err)?;
    let batch = OwnedBatch::extract(states, actions, costs, None)?;
    let fitted = if cost_model == CostModel::Task {
        let (samples, horizon, n, _) = batch.sizes;
        let targets = targets.ok_or_else(|| PyValueError::new_err("targets: cost_model='task' needs the target points (P, 3)"))?;
        let targets = points_arg("targets", targets, &["P", "3"], &[None, Some(3)])?;
        let n_points = targets.len() / 3;
        let tool_points = tool_points.ok_or_else(|| PyValueError::new_err("tool_points: cost_model='task' needs (N, T+1, P, 3)"))?;
        let points = points_arg("tool_points", tool_points, &["N", "T+1", "P", "3"], &[Some(samples), Some(horizon + 1), Some(n_points), Some(3)])?;
        let reference = match (reference_states, reference_points) {
            (None, None) => None,
            (Some(rs), Some(rp)) => Some((
                points_arg("reference_states", rs, &["T+1", "n"], &[Some(horizon + 1), Some(n)])?,
                points_arg("reference_points", rp, &["T+1", "P", "3"], &[Some(horizon + 1), Some(n_points), Some(3)])?,
            )),
            _ => return Err(PyValueError::new_err("reference_states/reference_points: give both or neither")),
        };
        without_gil(py, || {
            let task = crate::regression::TaskData {
                points: &points,
                targets: &targets,
                v,
                alpha,
                reference: reference.as_ref().map(|(a, b)| (a.as_slice(), b.as_slice())),
            };
            crate::regression::fit_task(&batch.view()?, &task, ridge)
        })?
    } else {
        without_gil(py, || crate::regression::fit(&batch.view()?, cost_model, ridge, psd))?
    };
    Ok(PyLocalModel { inner: fitted.model, cost_r2: Some(fitted.cost_r2), cost_rmse: Some(fitted.cost_rmse) })
}

/// A checked array argument, flattened in C order.
fn points_arg(name: &str, obj: &Bound<'_, PyAny>, labels: &[&str], expected: &[Option<usize>]) -> PyResult<Vec<f64>> {
    let a = as_array(name, obj)?;
    check_shape(name, &a.as_array(), labels, expected)?;
    let values: Vec<f64> = a.as_array().iter().copied().collect();
    if values.is_empty() {
        return Err(PyValueError::new_err(format!("{name}: expected at least one point")));
    }
    Ok(values)
}

/// The KL-regularised backward pass at a given eta.
#[pyfunction]
fn backward(py: Python<'_>, model: &PyLocalModel, prev: &PyLinearGaussian, eta: f64) -> PyResult<PyLinearGaussian> {
    let inner = without_gil(py, || crate::lqr::backward(&model.inner, &prev.inner, eta))?;
    Ok(PyLinearGaussian { inner })
}

/// KL(p_new(tau) || p_old(tau)) under the model's dynamics.
#[pyfunction]
fn kl_divergence(py: Python<'_>, new: &PyLinearGaussian, prev: &PyLinearGaussian, model: &PyLocalModel) -> PyResult<f64> {
    without_gil(py, || crate::kl::kl_divergence(&new.inner, &prev.inner, &model.inner))
}

/// The KL-bounded update: (controller, eta, kl).
#[pyfunction]
fn solve_eta(py: Python<'_>, model: &PyLocalModel, prev: &PyLinearGaussian, epsilon: f64) -> PyResult<(PyLinearGaussian, f64, f64)> {
    let sol = without_gil(py, || crate::eta::solve_eta(&model.inner, &prev.inner, epsilon))?;
    Ok((PyLinearGaussian { inner: sol.controller }, sol.eta, sol.kl))
}

/// State marginals under the model: means (T+1, n), covariances (T+1, n, n).
#[pyfunction]
fn state_marginals<'py>(py: Python<'py>, model: &PyLocalModel, controller: &PyLinearGaussian) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let marginals = without_gil(py, || crate::kl::state_marginals(&model.inner, &controller.inner))?;
    let (means, covs): (Vec<_>, Vec<_>) = marginals.into_iter().unzip();
    Ok((stack_vectors(py, &means), stack_matrices(py, &covs)))
}

/// Expected model cost (constants dropped) of a controller.
#[pyfunction]
fn expected_cost(py: Python<'_>, model: &PyLocalModel, controller: &PyLinearGaussian) -> PyResult<f64> {
    without_gil(py, || crate::kl::expected_cost(&model.inner, &controller.inner))
}

/// l(d) = d^2 + v log(d^2 + alpha), elementwise, for d >= 0 (any shape).
#[pyfunction]
#[pyo3(signature = (d, v = 0.1, alpha = 1e-7))]
fn distance_cost<'py>(py: Python<'py>, d: &Bound<'py, PyAny>, v: f64, alpha: f64) -> PyResult<Bound<'py, PyAny>> {
    if !(v.is_finite() && v >= 0.0) {
        return Err(PyValueError::new_err(format!("v: expected a finite number >= 0, got {v}")));
    }
    if !(alpha.is_finite() && alpha > 0.0) {
        return Err(PyValueError::new_err(format!("alpha: expected a positive finite number, got {alpha}")));
    }
    let arr = as_array("d", d)?;
    let view = arr.as_array();
    if view.iter().any(|x| !x.is_finite() || *x < 0.0) {
        return Err(PyValueError::new_err("d: expected finite distances >= 0"));
    }
    Ok(view.mapv(|x| crate::distance_cost(x, v, alpha)).into_pyarray(py).into_any())
}

// ---------------------------------------------------------------------------------------------
// Update and Learner

/// The record of one learning iteration.
#[pyclass(name = "Update", module = "ilqg_rs._core", frozen, get_all)]
pub struct PyUpdate {
    /// Iteration number (1 for the first update).
    iteration: usize,
    step_rule: String,
    /// True/False once decided; None while line search candidates await evaluate().
    accepted: Option<bool>,
    /// Epsilon of the step taken (or attempted).
    epsilon: f64,
    /// Epsilon for the next iteration.
    next_epsilon: f64,
    eta: f64,
    kl: f64,
    /// Mean over the batch of the summed cost sum_t c_t.
    batch_cost: f64,
    /// Noise-free cost of the controller kept (line search), if measured.
    noise_free_cost: Option<f64>,
    /// Rollouts used by this iteration: batch plus noise-free evaluations.
    rollouts: usize,
    candidate_epsilons: Vec<f64>,
    candidate_costs: Vec<f64>,
    /// Row of the costs passed to evaluate() whose controller is kept; None when the kept
    /// controller was not evaluated in this iteration.
    selected: Option<usize>,
    cost_r2: Vec<f64>,
    message: String,
}

impl From<learner::Update> for PyUpdate {
    fn from(u: learner::Update) -> Self {
        Self {
            iteration: u.iteration,
            step_rule: u.step_rule.name().to_string(),
            accepted: u.accepted,
            epsilon: u.epsilon,
            next_epsilon: u.next_epsilon,
            eta: u.eta,
            kl: u.kl,
            batch_cost: u.batch_cost,
            noise_free_cost: u.noise_free_cost,
            rollouts: u.rollouts,
            candidate_epsilons: u.candidate_epsilons,
            candidate_costs: u.candidate_costs,
            selected: u.selected,
            cost_r2: u.cost_r2,
            message: u.message,
        }
    }
}

#[pymethods]
impl PyUpdate {
    /// The fields as a dict (for pandas).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("iteration", self.iteration)?;
        d.set_item("step_rule", &self.step_rule)?;
        d.set_item("accepted", self.accepted)?;
        d.set_item("epsilon", self.epsilon)?;
        d.set_item("next_epsilon", self.next_epsilon)?;
        d.set_item("eta", self.eta)?;
        d.set_item("kl", self.kl)?;
        d.set_item("batch_cost", self.batch_cost)?;
        d.set_item("noise_free_cost", self.noise_free_cost)?;
        d.set_item("rollouts", self.rollouts)?;
        d.set_item("candidate_epsilons", self.candidate_epsilons.clone())?;
        d.set_item("candidate_costs", self.candidate_costs.clone())?;
        d.set_item("selected", self.selected)?;
        d.set_item("cost_r2", self.cost_r2.clone())?;
        d.set_item("message", &self.message)?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        let accepted = self.accepted.map_or("None".to_string(), |a| if a { "True".into() } else { "False".into() });
        format!(
            "Update(iteration={}, accepted={accepted}, epsilon={:.3e}, eta={:.3e}, kl={:.3e}, batch_cost={:.6e}, rollouts={})",
            self.iteration, self.epsilon, self.eta, self.kl, self.batch_cost, self.rollouts
        )
    }
}

/// Iteration state of the method: controller, epsilon, eta and the step rule's memory.
#[pyclass(name = "Learner", module = "ilqg_rs._core", subclass)]
pub struct PyLearner {
    inner: learner::Learner,
}

fn draw_seed() -> u64 {
    use std::collections::hash_map::RandomState;
    use std::hash::{BuildHasher, Hasher};
    let mut h = RandomState::new().build_hasher();
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos()));
    h.finish()
}

fn vector_arg(name: &str, obj: &Bound<'_, PyAny>, len: Option<usize>) -> PyResult<DVector<f64>> {
    let a = as_array(name, obj)?;
    check_shape(name, &a.as_array(), &["n"], &[len])?;
    Ok(DVector::from_iterator(a.as_array().len(), a.as_array().iter().copied()))
}

#[pymethods]
impl PyLearner {
    #[new]
    #[pyo3(signature = (
        x0, horizon = None, n_samples = None, cov_ini = 1.0, epsilon = 1e4, step_rule = "line_search",
        cost_model = "state", seed = None, u0 = None, ridge = 1e-6, psd = true, margin = 0.0,
        line_search_factors = None, line_search_grow = None, score = "final", targets = None,
        v = 0.1, alpha = 1e-7, exploration_distance = 100.0, bounds = None, bound_margin = 1.0,
        envelope = None
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        x0: &Bound<'_, PyAny>,
        horizon: Option<i64>,
        n_samples: Option<i64>,
        cov_ini: f64,
        epsilon: f64,
        step_rule: &str,
        cost_model: &str,
        seed: Option<i64>,
        u0: Option<&Bound<'_, PyAny>>,
        ridge: f64,
        psd: bool,
        margin: f64,
        line_search_factors: Option<Vec<f64>>,
        line_search_grow: Option<f64>,
        score: &str,
        targets: Option<&Bound<'_, PyAny>>,
        v: f64,
        alpha: f64,
        exploration_distance: f64,
        bounds: Option<&Bound<'_, PyAny>>,
        bound_margin: f64,
        envelope: Option<&Bound<'_, PySafetyEnvelope>>,
    ) -> PyResult<Self> {
        let x0 = vector_arg("x0", x0, None)?;
        let cost_model = CostModel::parse(cost_model).map_err(to_py_err)?;
        let task = match targets {
            Some(t) => Some(TaskConfig {
                targets: points_arg("targets", t, &["P", "3"], &[None, Some(3)])?,
                v,
                alpha,
                exploration_distance,
            }),
            None => None,
        };
        let defaults = learner::recommended(cost_model);
        let u0 = match u0 {
            Some(u) => vector_arg("u0", u, None)?,
            None => x0.clone(),
        };
        let envelope = envelope.map(|e| e.get().inner.clone());
        let bounds = match (bounds, &envelope) {
            (Some(b), _) => Some(bounds_arg(b, u0.len())?),
            // The mean commands stay inside the envelope's limits too.
            (None, Some(e)) => Some((e.low().to_vec(), e.high().to_vec())),
            (None, None) => None,
        };
        let config = Config {
            x0,
            u0,
            horizon: match horizon {
                Some(h) => count_arg("horizon", h, 1)?,
                None => defaults.horizon,
            },
            n_samples: match n_samples {
                Some(n) => count_arg("n_samples", n, 2)?,
                None => defaults.n_samples,
            },
            cov_ini,
            epsilon_ini: epsilon,
            step_rule: StepRule::parse(step_rule).map_err(to_py_err)?,
            cost_model,
            ridge,
            psd,
            margin,
            search_factors: line_search_factors.unwrap_or(defaults.search_factors),
            search_grow: line_search_grow.unwrap_or(defaults.search_grow),
            score: Score::parse(score).map_err(to_py_err)?,
            task,
            bounds,
            bound_margin,
            envelope,
            seed: match seed {
                Some(s) => count_arg("seed", s, 0)? as u64,
                None => draw_seed(),
            },
        };
        Ok(Self { inner: learner::Learner::new(config).map_err(to_py_err)? })
    }

    /// The controller to sample the next batch from (carrying the envelope, if any).
    #[getter]
    fn controller(&self) -> PyLinearGaussian {
        PyLinearGaussian { inner: self.inner.rollout_controller() }
    }
    /// The safety envelope every controller handed out carries, or None.
    #[getter]
    fn envelope(&self) -> Option<PySafetyEnvelope> {
        self.inner.config.envelope.clone().map(|inner| PySafetyEnvelope { inner })
    }
    /// Controllers to run noise-free and pass to evaluate() (line search), in order; empty
    /// when the learner expects a batch.
    #[getter]
    fn candidates(&self) -> Vec<PyLinearGaussian> {
        self.inner.candidates().into_iter().map(|inner| PyLinearGaussian { inner }).collect()
    }
    #[getter]
    fn epsilon(&self) -> f64 {
        self.inner.epsilon
    }
    #[getter]
    fn eta(&self) -> Option<f64> {
        self.inner.eta
    }
    #[getter]
    fn iteration(&self) -> usize {
        self.inner.iteration
    }
    #[getter]
    fn seed(&self) -> u64 {
        self.inner.config.seed
    }
    #[getter]
    fn horizon(&self) -> usize {
        self.inner.config.horizon
    }
    #[getter]
    fn n_samples(&self) -> usize {
        self.inner.config.n_samples
    }
    #[getter]
    fn cov_ini(&self) -> f64 {
        self.inner.config.cov_ini
    }
    #[getter]
    fn epsilon_ini(&self) -> f64 {
        self.inner.config.epsilon_ini
    }
    #[getter]
    fn step_rule(&self) -> &'static str {
        self.inner.config.step_rule.name()
    }
    #[getter]
    fn cost_model(&self) -> &'static str {
        self.inner.config.cost_model.name()
    }
    #[getter]
    fn ridge(&self) -> f64 {
        self.inner.config.ridge
    }
    #[getter]
    fn psd(&self) -> bool {
        self.inner.config.psd
    }
    #[getter]
    fn margin(&self) -> f64 {
        self.inner.config.margin
    }
    #[getter]
    fn line_search_factors(&self) -> Vec<f64> {
        self.inner.config.search_factors.clone()
    }
    #[getter]
    fn line_search_grow(&self) -> f64 {
        self.inner.config.search_grow
    }
    #[getter]
    fn score(&self) -> &'static str {
        self.inner.config.score.name()
    }
    /// Target points (P, 3) of the "task" model, or None.
    #[getter]
    fn targets<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        match &self.inner.config.task {
            None => Ok(None),
            Some(task) => {
                let p = task.targets.len() / 3;
                Ok(Some(Array1::from_vec(task.targets.clone()).into_pyarray(py).reshape([p, 3])?.into_any()))
            }
        }
    }
    /// Action bounds as an (m, 2) array of [low, high] rows, or None; settable.
    #[getter]
    fn bounds<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        match &self.inner.config.bounds {
            None => Ok(None),
            Some((low, high)) => {
                let m = low.len();
                let rows = Array2::from_shape_fn((m, 2), |(i, j)| if j == 0 { low[i] } else { high[i] });
                Ok(Some(rows.into_pyarray(py).into_any()))
            }
        }
    }
    #[setter]
    fn set_bounds(&mut self, bounds: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let mut config = self.inner.config.clone();
        config.bounds = match bounds {
            Some(b) => Some(bounds_arg(b, self.inner.action_dim())?),
            None => None,
        };
        config.validate().map_err(to_py_err)?;
        self.inner.config = config;
        Ok(())
    }
    #[getter]
    fn bound_margin(&self) -> f64 {
        self.inner.config.bound_margin
    }

    /// v of the distance cost l(d) = d^2 + v log(d^2 + alpha) known to the "task" model.
    #[getter]
    fn v(&self) -> Option<f64> {
        self.inner.config.task.as_ref().map(|t| t.v)
    }
    #[getter]
    fn alpha(&self) -> Option<f64> {
        self.inner.config.task.as_ref().map(|t| t.alpha)
    }
    #[getter]
    fn exploration_distance(&self) -> Option<f64> {
        self.inner.config.task.as_ref().map(|t| t.exploration_distance)
    }
    #[getter]
    fn state_dim(&self) -> usize {
        self.inner.state_dim()
    }
    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }
    #[getter]
    fn x0<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, self.inner.config.x0.as_slice())
    }
    #[getter]
    fn u0<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, self.inner.config.u0.as_slice())
    }
    /// Noise-free cost of the current controller (line search), once measured.
    #[getter]
    fn baseline_cost(&self) -> Option<f64> {
        self.inner.baseline_cost
    }

    /// Standard normal noise (count, T, m) for a batch, reproducible from the seed (count
    /// defaults to n_samples); each call draws a new, independent block.
    #[pyo3(signature = (count = None))]
    fn sample_noise<'py>(&mut self, py: Python<'py>, count: Option<i64>) -> PyResult<Bound<'py, PyAny>> {
        let count = match count {
            Some(c) => count_arg("count", c, 0)?,
            None => self.inner.config.n_samples,
        };
        let (horizon, m) = (self.inner.config.horizon, self.inner.action_dim());
        let values = self.inner.sample_noise(count);
        Ok(Array1::from_vec(values).into_pyarray(py).reshape([count, horizon, m])?.into_any())
    }

    /// Takes a batch from `controller`: states (N, T+1, n), actions (N, T, m), costs (N, T+1),
    /// and for the "task" model tool_points (N, T+1, P, 3).
    #[pyo3(signature = (states, actions, costs, tool_points = None))]
    fn tell(
        &mut self,
        py: Python<'_>,
        states: &Bound<'_, PyAny>,
        actions: &Bound<'_, PyAny>,
        costs: &Bound<'_, PyAny>,
        tool_points: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyUpdate> {
        let dims = (self.inner.config.horizon, self.inner.state_dim(), self.inner.action_dim());
        let batch = OwnedBatch::extract(states, actions, costs, Some(dims))?;
        let points = match (tool_points, self.task_points()) {
            (Some(obj), Some(p)) if self.inner.config.cost_model == CostModel::Task => Some(points_arg(
                "tool_points",
                obj,
                &["N", "T+1", "P", "3"],
                &[Some(batch.sizes.0), Some(dims.0 + 1), Some(p), Some(3)],
            )?),
            _ => None,
        };
        let inner = &mut self.inner;
        Ok(without_gil(py, || inner.tell(&batch.view()?, points.as_deref()))?.into())
    }

    /// Noise-free costs (C, T+1) of the first C candidates; completes a line search iteration.
    /// The "task" model also needs their states (C, T+1, n) and tool_points (C, T+1, P, 3).
    #[pyo3(signature = (costs, states = None, tool_points = None))]
    fn evaluate(
        &mut self,
        py: Python<'_>,
        costs: &Bound<'_, PyAny>,
        states: Option<&Bound<'_, PyAny>>,
        tool_points: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyUpdate> {
        let width = self.inner.config.horizon + 1;
        let c = as_array("costs", costs)?;
        check_shape("costs", &c.as_array(), &["C", "T+1"], &[None, Some(width)])?;
        let count = c.as_array().shape()[0];
        let values: Vec<f64> = c.as_array().iter().copied().collect();
        let n = self.inner.state_dim();
        let rollouts = match (states, tool_points, self.task_points()) {
            (Some(s), Some(p), Some(n_points)) => Some((
                points_arg("states", s, &["C", "T+1", "n"], &[Some(count), Some(width), Some(n)])?,
                points_arg("tool_points", p, &["C", "T+1", "P", "3"], &[Some(count), Some(width), Some(n_points), Some(3)])?,
            )),
            _ => None,
        };
        let inner = &mut self.inner;
        Ok(without_gil(py, || inner.evaluate(&values, count, rollouts.as_ref().map(|(a, b)| (a.as_slice(), b.as_slice()))))?.into())
    }

    /// Whether the noise-free costs (C, T+1) of the first C candidates suffice: all are
    /// evaluated, or the score rose again after an improvement (smaller steps would not win).
    fn evaluation_complete(&self, costs: &Bound<'_, PyAny>) -> PyResult<bool> {
        let width = self.inner.config.horizon + 1;
        let c = as_array("costs", costs)?;
        let view = c.as_array();
        let count = if view.ndim() == 2 && view.shape()[0] == 0 { 0 } else {
            check_shape("costs", &view, &["C", "T+1"], &[None, Some(width)])?;
            view.shape()[0]
        };
        let values: Vec<f64> = view.iter().copied().collect();
        self.inner.evaluation_complete(&values, count).map_err(to_py_err)
    }

    /// Noise-free rollout of the current controller kept by the "task" model:
    /// (states (T+1, n), tool points (T+1, P, 3)), or None.
    #[getter]
    fn reference<'py>(&self, py: Python<'py>) -> PyResult<Option<(Bound<'py, PyAny>, Bound<'py, PyAny>)>> {
        let (Some(r), Some(p)) = (&self.inner.reference, self.task_points()) else { return Ok(None) };
        let width = self.inner.config.horizon + 1;
        Ok(Some((
            Array1::from_vec(r.states.clone()).into_pyarray(py).reshape([width, self.inner.state_dim()])?.into_any(),
            Array1::from_vec(r.points.clone()).into_pyarray(py).reshape([width, p, 3])?.into_any(),
        )))
    }

    fn __getnewargs__<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        PyTuple::new(py, [vector_array(py, self.inner.config.x0.as_slice())])
    }

    /// The whole state as a dict of plain values and arrays (versioned).
    fn __getstate__<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        learner_state(py, &self.inner)
    }

    fn __setstate__(&mut self, state: &Bound<'_, PyAny>) -> PyResult<()> {
        self.inner = learner_from_state(state)?;
        Ok(())
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<PyLearner>().is_ok_and(|o| o.borrow().inner == self.inner)
    }

    fn __repr__(&self) -> String {
        let c = &self.inner.config;
        format!(
            "Learner(n={}, m={}, horizon={}, n_samples={}, step_rule='{}', cost_model='{}', iteration={}, epsilon={:.3e})",
            self.inner.state_dim(),
            self.inner.action_dim(),
            c.horizon,
            c.n_samples,
            c.step_rule.name(),
            c.cost_model.name(),
            self.inner.iteration,
            self.inner.epsilon
        )
    }
}

/// An `(m, 2)` array of `[low, high]` rows (like `IiwaPositioning.joint_limits`).
fn bounds_arg(obj: &Bound<'_, PyAny>, m: usize) -> PyResult<(Vec<f64>, Vec<f64>)> {
    let a = as_array("bounds", obj)?;
    let view = a.as_array();
    check_shape("bounds", &view, &["m", "2"], &[Some(m), Some(2)])?;
    Ok((view.iter().step_by(2).copied().collect(), view.iter().skip(1).step_by(2).copied().collect()))
}

/// A count argument: a non-negative integer, named in the error.
fn count_arg(name: &str, value: i64, at_least: i64) -> PyResult<usize> {
    if value < at_least {
        return Err(PyValueError::new_err(format!("{name}: expected an integer >= {at_least}, got {value}")));
    }
    Ok(value as usize)
}

impl PyLearner {
    /// Number of tool points of the "task" model's targets.
    fn task_points(&self) -> Option<usize> {
        self.inner.config.task.as_ref().map(|t| t.targets.len() / 3)
    }
}

fn learner_state<'py>(py: Python<'py>, l: &learner::Learner) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let c = &l.config;
    d.set_item("version", learner::STATE_VERSION)?;
    let config = PyDict::new(py);
    config.set_item("x0", vector_array(py, c.x0.as_slice()))?;
    config.set_item("u0", vector_array(py, c.u0.as_slice()))?;
    config.set_item("horizon", c.horizon)?;
    config.set_item("n_samples", c.n_samples)?;
    config.set_item("cov_ini", c.cov_ini)?;
    config.set_item("epsilon_ini", c.epsilon_ini)?;
    config.set_item("step_rule", c.step_rule.name())?;
    config.set_item("cost_model", c.cost_model.name())?;
    config.set_item("ridge", c.ridge)?;
    config.set_item("psd", c.psd)?;
    config.set_item("margin", c.margin)?;
    config.set_item("line_search_factors", c.search_factors.clone())?;
    config.set_item("line_search_grow", c.search_grow)?;
    config.set_item("score", c.score.name())?;
    let task = match &c.task {
        None => None,
        Some(t) => {
            let e = PyDict::new(py);
            e.set_item("targets", vector_array(py, &t.targets))?;
            e.set_item("v", t.v)?;
            e.set_item("alpha", t.alpha)?;
            e.set_item("exploration_distance", t.exploration_distance)?;
            Some(e)
        }
    };
    config.set_item("task", task)?;
    let bounds = match &c.bounds {
        None => None,
        Some((low, high)) => {
            let rows = Array2::from_shape_fn((low.len(), 2), |(i, j)| if j == 0 { low[i] } else { high[i] });
            Some(rows.into_pyarray(py))
        }
    };
    config.set_item("bounds", bounds)?;
    config.set_item("bound_margin", c.bound_margin)?;
    config.set_item("envelope", c.envelope.as_ref().map(|e| envelope_state(py, e)).transpose()?)?;
    config.set_item("seed", c.seed)?;
    d.set_item("config", config)?;
    d.set_item("controller", controller_state(py, &l.controller)?)?;
    d.set_item("epsilon", l.epsilon)?;
    d.set_item("eta", l.eta)?;
    d.set_item("iteration", l.iteration)?;
    d.set_item("draws", l.draws)?;
    d.set_item("baseline_cost", l.baseline_cost)?;
    let reference = match &l.reference {
        None => None,
        Some(r) => {
            let e = PyDict::new(py);
            e.set_item("states", vector_array(py, &r.states))?;
            e.set_item("points", vector_array(py, &r.points))?;
            Some(e)
        }
    };
    d.set_item("reference", reference)?;
    let accepted = match &l.accepted {
        None => None,
        Some(a) => {
            let e = PyDict::new(py);
            e.set_item("model", model_state(py, &a.model)?)?;
            e.set_item("sampler", controller_state(py, &a.sampler)?)?;
            e.set_item("batch_cost", a.batch_cost)?;
            e.set_item("step_kl", a.step_kl)?;
            Some(e)
        }
    };
    d.set_item("accepted", accepted)?;
    let gps = match &l.gps {
        None => None,
        Some(g) => {
            let e = PyDict::new(py);
            e.set_item("model", model_state(py, &g.model)?)?;
            e.set_item("sampler", controller_state(py, &g.sampler)?)?;
            e.set_item("proposed", controller_state(py, &g.proposed)?)?;
            e.set_item("batch_cost", g.batch_cost)?;
            Some(e)
        }
    };
    d.set_item("gps", gps)?;
    let pending = match &l.pending {
        None => None,
        Some(p) => {
            let e = PyDict::new(py);
            e.set_item("with_baseline", p.with_baseline)?;
            let list = PyList::empty(py);
            for cand in &p.candidates {
                let cd = PyDict::new(py);
                cd.set_item("controller", controller_state(py, &cand.controller)?)?;
                cd.set_item("epsilon", cand.epsilon)?;
                cd.set_item("eta", cand.eta)?;
                cd.set_item("kl", cand.kl)?;
                list.append(cd)?;
            }
            e.set_item("candidates", list)?;
            e.set_item("batch_cost", p.batch_cost)?;
            e.set_item("batch_size", p.batch_size)?;
            e.set_item("cost_r2", p.cost_r2.clone())?;
            Some(e)
        }
    };
    d.set_item("pending", pending)?;
    Ok(d)
}

fn optional_item<'py>(d: &Bound<'py, PyAny>, key: &str) -> PyResult<Option<Bound<'py, PyAny>>> {
    let v = item(d, key)?;
    Ok(if v.is_none() { None } else { Some(v) })
}

fn learner_from_state(d: &Bound<'_, PyAny>) -> PyResult<learner::Learner> {
    let version: u32 = item(d, "version")?.extract()?;
    // Version 1 states predate the envelope (they have none).
    if version != learner::STATE_VERSION && version != 1 {
        return Err(PyValueError::new_err(format!(
            "state: version {version} is not supported (this ilqg_rs reads versions 1 to {})",
            learner::STATE_VERSION
        )));
    }
    let c = item(d, "config")?;
    let u0 = vector_arg("u0", &item(&c, "u0")?, None)?;
    let bounds = match optional_item(&c, "bounds")? {
        None => None,
        Some(b) => Some(bounds_arg(&b, u0.len())?),
    };
    let config = Config {
        x0: vector_arg("x0", &item(&c, "x0")?, None)?,
        u0,
        horizon: item(&c, "horizon")?.extract()?,
        n_samples: item(&c, "n_samples")?.extract()?,
        cov_ini: item(&c, "cov_ini")?.extract()?,
        epsilon_ini: item(&c, "epsilon_ini")?.extract()?,
        step_rule: StepRule::parse(&item(&c, "step_rule")?.extract::<String>()?).map_err(to_py_err)?,
        cost_model: CostModel::parse(&item(&c, "cost_model")?.extract::<String>()?).map_err(to_py_err)?,
        ridge: item(&c, "ridge")?.extract()?,
        psd: item(&c, "psd")?.extract()?,
        margin: item(&c, "margin")?.extract()?,
        search_factors: item(&c, "line_search_factors")?.extract()?,
        search_grow: item(&c, "line_search_grow")?.extract()?,
        score: Score::parse(&item(&c, "score")?.extract::<String>()?).map_err(to_py_err)?,
        task: match optional_item(&c, "task")? {
            None => None,
            Some(t) => Some(TaskConfig {
                targets: as_array("targets", &item(&t, "targets")?)?.as_array().iter().copied().collect(),
                v: item(&t, "v")?.extract()?,
                alpha: item(&t, "alpha")?.extract()?,
                exploration_distance: item(&t, "exploration_distance")?.extract()?,
            }),
        },
        bounds,
        bound_margin: item(&c, "bound_margin")?.extract()?,
        envelope: match version {
            1 => None,
            _ => optional_item(&c, "envelope")?.map(|e| envelope_from_state(&e)).transpose()?,
        },
        seed: item(&c, "seed")?.extract()?,
    };
    config.validate().map_err(to_py_err)?;
    let accepted = match optional_item(d, "accepted")? {
        None => None,
        Some(a) => Some(Accepted {
            model: model_from_state(&item(&a, "model")?)?,
            sampler: controller_from_state(&item(&a, "sampler")?)?,
            batch_cost: item(&a, "batch_cost")?.extract()?,
            step_kl: item(&a, "step_kl")?.extract()?,
        }),
    };
    let gps = match optional_item(d, "gps")? {
        None => None,
        Some(g) => Some(GpsMemory {
            model: model_from_state(&item(&g, "model")?)?,
            sampler: controller_from_state(&item(&g, "sampler")?)?,
            proposed: controller_from_state(&item(&g, "proposed")?)?,
            batch_cost: item(&g, "batch_cost")?.extract()?,
        }),
    };
    let pending = match optional_item(d, "pending")? {
        None => None,
        Some(p) => {
            let mut candidates = Vec::new();
            for cand in item(&p, "candidates")?.try_iter()? {
                let cand = cand?;
                candidates.push(Candidate {
                    controller: controller_from_state(&item(&cand, "controller")?)?,
                    epsilon: item(&cand, "epsilon")?.extract()?,
                    eta: item(&cand, "eta")?.extract()?,
                    kl: item(&cand, "kl")?.extract()?,
                });
            }
            Some(Pending {
                with_baseline: item(&p, "with_baseline")?.extract()?,
                candidates,
                batch_cost: item(&p, "batch_cost")?.extract()?,
                batch_size: item(&p, "batch_size")?.extract()?,
                cost_r2: item(&p, "cost_r2")?.extract()?,
            })
        }
    };
    let controller = controller_from_state(&item(d, "controller")?)?;
    let expected = (config.horizon, config.u0.len(), config.x0.len());
    if (controller.horizon(), controller.action_dim(), controller.state_dim()) != expected {
        return Err(PyValueError::new_err(format!("state: controller shape does not match (T, m, n) = {expected:?}")));
    }
    Ok(learner::Learner {
        config,
        controller,
        epsilon: item(d, "epsilon")?.extract()?,
        eta: item(d, "eta")?.extract()?,
        iteration: item(d, "iteration")?.extract()?,
        draws: item(d, "draws")?.extract()?,
        accepted,
        gps,
        pending,
        baseline_cost: item(d, "baseline_cost")?.extract()?,
        reference: match optional_item(d, "reference")? {
            None => None,
            Some(r) => Some(Reference {
                states: as_array("states", &item(&r, "states")?)?.as_array().iter().copied().collect(),
                points: as_array("points", &item(&r, "points")?)?.as_array().iter().copied().collect(),
            }),
        },
    })
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyLinearGaussian>()?;
    m.add_class::<PyLocalModel>()?;
    m.add_class::<PyUpdate>()?;
    m.add_class::<PyLearner>()?;
    m.add_class::<PySafetyEnvelope>()?;
    m.add_function(wrap_pyfunction!(fit, m)?)?;
    m.add_function(wrap_pyfunction!(backward, m)?)?;
    m.add_function(wrap_pyfunction!(kl_divergence, m)?)?;
    m.add_function(wrap_pyfunction!(solve_eta, m)?)?;
    m.add_function(wrap_pyfunction!(state_marginals, m)?)?;
    m.add_function(wrap_pyfunction!(expected_cost, m)?)?;
    m.add_function(wrap_pyfunction!(distance_cost, m)?)?;
    m.add_function(wrap_pyfunction!(_rebuild_linear_gaussian, m)?)?;
    m.add_function(wrap_pyfunction!(_rebuild_local_model, m)?)?;
    m.add("NotPositiveDefinite", m.py().get_type::<NotPositiveDefinite>())?;
    m.add("EtaSearchError", m.py().get_type::<EtaSearchError>())?;
    m.add("EnvelopeViolation", m.py().get_type::<EnvelopeViolation>())?;
    m.add("ETA_MIN", crate::eta::ETA_MIN)?;
    m.add("ETA_MAX", crate::eta::ETA_MAX)?;
    m.add("DEFAULT_V", crate::DEFAULT_V)?;
    m.add("DEFAULT_ALPHA", crate::DEFAULT_ALPHA)?;
    Ok(())
}
