//! Arrays in and out, and the learner's JSON state in and out.
//!
//! Arrays come in through `numpy.asarray(..., dtype=float64)` (lists and integer arrays are
//! accepted), are checked by [`check_shape`] (`"states: expected (N, T+1, n) = (40, 3, 7), got
//! (40, 2, 7)"`), and go out as new C-order float64 arrays: nalgebra's own conversion would
//! give Fortran order.

use nalgebra::{DMatrix, DVector};
use numpy::ndarray::{Array1, Array2, Array3, ArrayViewD, Axis};
use numpy::{
    AllowTypeChange, IntoPyArray, PyArrayDescrMethods, PyArrayLikeDyn, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyException, PyMemoryError, PyTypeError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};

use super::errors::value_error;
use crate::batch::Batch;

pub(crate) type Array<'py> = PyArrayLikeDyn<'py, f64, AllowTypeChange>;

/// Converts an argument to a float64 array, naming it when that fails. Only real numbers pass:
/// NumPy would drop the imaginary part of a complex array with a mere warning, and object
/// arrays hold anything.
pub(crate) fn as_array<'py>(name: &str, obj: &Bound<'py, PyAny>) -> PyResult<Array<'py>> {
    let py = obj.py();
    let array = match obj.cast::<PyUntypedArray>() {
        Ok(array) => array.clone(),
        Err(_) => py
            .import("numpy")?
            .call_method1("asarray", (obj,))
            .and_then(|a| Ok(a.cast_into::<PyUntypedArray>()?))
            .map_err(|err| not_an_array(name, obj, err))?,
    };
    let dtype = array.dtype();
    if !matches!(dtype.kind(), b'f' | b'i' | b'u' | b'b') {
        return Err(value_error(format!("{name}: expected an array of real numbers, got dtype {dtype}")));
    }
    array.extract::<Array<'py>>().map_err(|err| not_an_array(name, obj, err))
}

/// The `ValueError` for an argument NumPy could not convert, with NumPy's error as its cause.
/// An interrupt (`KeyboardInterrupt`) or an exhausted memory is not a bad argument: it passes
/// unchanged.
fn not_an_array(name: &str, obj: &Bound<'_, PyAny>, err: PyErr) -> PyErr {
    let py = obj.py();
    if !err.is_instance_of::<PyException>(py) || err.is_instance_of::<PyMemoryError>(py) {
        return err;
    }
    let error = value_error(format!("{name}: expected an array of real numbers, got {}", type_name(obj)));
    error.set_cause(py, Some(err));
    error
}

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "an unknown type".into())
}

/// Checks `array`'s shape against labelled dimensions (`None` = any size) and finiteness.
pub(crate) fn check_shape(
    name: &str,
    array: &ArrayViewD<f64>,
    labels: &[&str],
    expected: &[Option<usize>],
) -> PyResult<()> {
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
        return Err(value_error(format!(
            "{name}: expected ({}) = ({}), got {}",
            labels.join(", "),
            resolved.join(", "),
            format_shape(shape)
        )));
    }
    if array.iter().any(|v| !v.is_finite()) {
        return Err(value_error(format!("{name}: contains NaN or Inf")));
    }
    Ok(())
}

pub(crate) fn format_shape(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => format!("({})", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

/// A checked array argument, flattened in C order, with at least one value.
pub(crate) fn points_arg(
    name: &str,
    obj: &Bound<'_, PyAny>,
    labels: &[&str],
    expected: &[Option<usize>],
) -> PyResult<Vec<f64>> {
    let a = as_array(name, obj)?;
    check_shape(name, &a.as_array(), labels, expected)?;
    let values: Vec<f64> = a.as_array().iter().copied().collect();
    if values.is_empty() {
        return Err(value_error(format!("{name}: expected at least one point")));
    }
    Ok(values)
}

/// A checked `(n,)` vector argument (`len = None`: any length).
pub(crate) fn vector_arg(name: &str, obj: &Bound<'_, PyAny>, len: Option<usize>) -> PyResult<DVector<f64>> {
    let a = as_array(name, obj)?;
    check_shape(name, &a.as_array(), &["n"], &[len])?;
    Ok(DVector::from_iterator(a.as_array().len(), a.as_array().iter().copied()))
}

/// An `(m, 2)` array of `[low, high]` rows (like `IiwaPositioning.joint_limits`).
pub(crate) fn bounds_arg(obj: &Bound<'_, PyAny>, m: usize) -> PyResult<(Vec<f64>, Vec<f64>)> {
    let a = as_array("bounds", obj)?;
    let view = a.as_array();
    check_shape("bounds", &view, &["m", "2"], &[Some(m), Some(2)])?;
    Ok((view.iter().step_by(2).copied().collect(), view.iter().skip(1).step_by(2).copied().collect()))
}

/// An integer argument (a Python or NumPy integer, anything with `__index__`) as a Python
/// int, or a `TypeError` naming it.
pub(crate) fn integer_arg<'py>(name: &str, obj: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyInt>> {
    let index = obj.py().import("operator")?.call_method1("index", (obj,));
    index
        .and_then(|i| Ok(i.cast_into::<PyInt>()?))
        .map_err(|_| PyTypeError::new_err(format!("{name}: expected an integer, got {}", type_name(obj))))
}

/// A count argument: an integer `>= at_least`, named in the error. A count beyond 64 bits is
/// a `MemoryError` (the core checks smaller sizes against its allocation limit).
pub(crate) fn count_arg(name: &str, obj: &Bound<'_, PyAny>, at_least: u64) -> PyResult<usize> {
    let value = integer_arg(name, obj)?;
    if value.lt(at_least)? {
        return Err(value_error(format!("{name}: expected an integer >= {at_least}, got {value}")));
    }
    value
        .extract::<usize>()
        .map_err(|_| PyMemoryError::new_err(format!("{name}: {value} is more than the core allocates")))
}

/// A seed argument: an integer `0 <= seed < 2**64`, named in the error.
pub(crate) fn seed_arg(obj: &Bound<'_, PyAny>) -> PyResult<u64> {
    let value = integer_arg("seed", obj)?;
    value.extract::<u64>().map_err(|_| value_error(format!("seed: expected an integer 0 <= seed < 2**64, got {value}")))
}

/// The `(T, rows, cols)` array as one matrix per step.
pub(crate) fn matrices(a: &ArrayViewD<f64>) -> Vec<DMatrix<f64>> {
    a.axis_iter(Axis(0)).map(|m| matrix(&m)).collect()
}
fn matrix(a: &ArrayViewD<f64>) -> DMatrix<f64> {
    let s = a.shape();
    DMatrix::from_fn(s[0], s[1], |i, j| a[[i, j]])
}
/// The `(T, len)` array as one vector per step.
pub(crate) fn vectors(a: &ArrayViewD<f64>) -> Vec<DVector<f64>> {
    a.axis_iter(Axis(0)).map(|v| DVector::from_iterator(v.len(), v.iter().copied())).collect()
}

/// One matrix per step as a `(T, rows, cols)` array.
pub(crate) fn stack_matrices<'py>(py: Python<'py>, mats: &[DMatrix<f64>]) -> Bound<'py, PyAny> {
    let (r, c) = mats.first().map_or((0, 0), |m| m.shape());
    Array3::from_shape_fn((mats.len(), r, c), |(t, i, j)| mats[t][(i, j)]).into_pyarray(py).into_any()
}
/// One vector per step as a `(T, len)` array.
pub(crate) fn stack_vectors<'py>(py: Python<'py>, vecs: &[DVector<f64>]) -> Bound<'py, PyAny> {
    let len = vecs.first().map_or(0, |v| v.len());
    Array2::from_shape_fn((vecs.len(), len), |(t, i)| vecs[t][i]).into_pyarray(py).into_any()
}
pub(crate) fn matrix_array<'py>(py: Python<'py>, m: &DMatrix<f64>) -> Bound<'py, PyAny> {
    Array2::from_shape_fn(m.shape(), |(i, j)| m[(i, j)]).into_pyarray(py).into_any()
}
pub(crate) fn vector_array<'py>(py: Python<'py>, v: &[f64]) -> Bound<'py, PyAny> {
    Array1::from_vec(v.to_vec()).into_pyarray(py).into_any()
}
/// C-order `values` as an array of `shape`.
pub(crate) fn shaped_array<'py>(py: Python<'py>, values: Vec<f64>, shape: &[usize]) -> PyResult<Bound<'py, PyAny>> {
    Ok(Array1::from_vec(values).into_pyarray(py).reshape(shape)?.into_any())
}

/// An owned copy of a batch's arrays with their sizes, to hand to the core without the GIL.
pub(crate) struct OwnedBatch {
    pub(crate) sizes: (usize, usize, usize, usize),
    states: Vec<f64>,
    actions: Vec<f64>,
    costs: Vec<f64>,
}

impl OwnedBatch {
    /// `states (N, T+1, n)`, `actions (N, T, m)`, `costs (N, T+1)`; `dims = Some((T, n, m))` to
    /// require those sizes.
    pub(crate) fn extract(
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
        let (horizon, n) = (shape[1].saturating_sub(1), shape[2]);
        if horizon == 0 || n == 0 {
            return Err(value_error(format!(
                "states: expected (N, T+1, n) with T, n >= 1, got {}",
                format_shape(&shape)
            )));
        }
        let a = as_array("actions", actions)?;
        let a = a.as_array();
        check_shape("actions", &a, &["N", "T", "m"], &[None, Some(horizon), dims.map(|d| d.2)])?;
        let m = a.shape()[2];
        if m == 0 {
            return Err(value_error("actions: expected (N, T, m) with m >= 1, got m = 0"));
        }
        let c = as_array("costs", costs)?;
        let c = c.as_array();
        check_shape("costs", &c, &["N", "T+1"], &[None, Some(horizon + 1)])?;
        // The number of rollouts N: the one that two of the three agree on (states' when all
        // differ), so that the one that disagrees is named.
        let counts = (shape[0], a.shape()[0], c.shape()[0]);
        let samples = if counts.1 == counts.2 { counts.1 } else { counts.0 };
        check_shape("states", &s, &["N", "T+1", "n"], &[Some(samples), t1, Some(n)])?;
        check_shape("actions", &a, &["N", "T", "m"], &[Some(samples), Some(horizon), dims.map(|d| d.2)])?;
        check_shape("costs", &c, &["N", "T+1"], &[Some(samples), Some(horizon + 1)])?;
        Ok(Self {
            sizes: (samples, horizon, n, m),
            states: s.iter().copied().collect(),
            actions: a.iter().copied().collect(),
            costs: c.iter().copied().collect(),
        })
    }

    pub(crate) fn view(&self) -> crate::Result<Batch<'_>> {
        let (samples, horizon, n, m) = self.sizes;
        Batch::new(samples, horizon, n, m, &self.states, &self.actions, &self.costs)
    }
}

/// How deeply a state may nest lists and dicts (a learner's state nests about 8 levels): a
/// deeper or self-containing value is refused instead of recursing until the stack overflows.
const MAX_STATE_DEPTH: usize = 64;

/// Plain Python values, lists, dicts and NumPy arrays as a JSON value, at most `depth` levels
/// deep.
fn json_value(obj: &Bound<'_, PyAny>, depth: usize) -> PyResult<serde_json::Value> {
    use serde_json::Value;
    let Some(depth) = depth.checked_sub(1) else {
        return Err(value_error(format!(
            "state: nested deeper than {MAX_STATE_DEPTH} levels (or contains itself); not a saved state"
        )));
    };
    if obj.is_none() {
        return Ok(Value::Null);
    }
    if let Ok(text) = obj.cast::<PyString>() {
        return Ok(Value::String(text.to_str()?.to_owned()));
    }
    if let Ok(flag) = obj.cast::<PyBool>() {
        return Ok(Value::Bool(flag.is_true()));
    }
    if obj.is_instance_of::<PyInt>() {
        if let Ok(v) = obj.extract::<u64>() {
            return Ok(Value::from(v));
        }
        return Ok(Value::from(obj.extract::<i64>().map_err(|_| value_error("state: an integer out of range"))?));
    }
    if obj.is_instance_of::<PyFloat>() {
        let v: f64 = obj.extract()?;
        return serde_json::Number::from_f64(v)
            .map(Value::Number)
            .ok_or_else(|| value_error(format!("state: contains a non-finite number ({v})")));
    }
    if let Ok(dict) = obj.cast::<PyDict>() {
        let mut map = serde_json::Map::with_capacity(dict.len());
        for (key, value) in dict.iter() {
            let key = key.extract::<String>().map_err(|_| value_error("state: expected string keys"))?;
            map.insert(key, json_value(&value, depth)?);
        }
        return Ok(Value::Object(map));
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        return obj.try_iter()?.map(|item| json_value(&item?, depth)).collect::<PyResult<Vec<_>>>().map(Value::Array);
    }
    if obj.hasattr("tolist")? {
        // NumPy arrays and scalars (a state read back from an older run log holds arrays).
        return json_value(&obj.call_method0("tolist")?, depth);
    }
    Err(value_error(format!("state: expected plain values, lists and dicts, got {}", type_name(obj))))
}

/// JSON text as Python values (dicts, lists, floats, ints, strings, None).
pub(crate) fn py_json<'py>(py: Python<'py>, json: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (json,))
}

/// A core value from a state argument: JSON text, or a dict of plain values, lists and arrays
/// (as `__getstate__` gives it and run logs store it). Its own checks run on the way in.
pub(crate) fn from_state<T: serde::de::DeserializeOwned>(obj: &Bound<'_, PyAny>) -> PyResult<T> {
    let parsed = match obj.cast::<PyString>() {
        Ok(text) => serde_json::from_str(text.to_str()?),
        Err(_) => serde_json::from_value(json_value(obj, MAX_STATE_DEPTH)?),
    };
    parsed.map_err(|e| value_error(format!("state: {e}")))
}
