//! `SafetyEnvelope`: the commands an arm may receive.

use numpy::ndarray::Array1;
use numpy::{IntoPyArray, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyTuple};

use super::convert::{as_array, check_shape, format_shape, vector_array};
use super::errors::value_error;
use crate::envelope::{EnvelopeMode, SafetyEnvelope};

/// Joint limits, maximum step and maximum distance from a center, each (m,), applied to
/// every command for an arm: clipped into the allowed box or refused.
#[pyclass(name = "SafetyEnvelope", module = "ilqg_rs._core", frozen)]
#[derive(Clone)]
pub struct PySafetyEnvelope {
    pub(crate) inner: SafetyEnvelope,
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
                    return Err(value_error(format!(
                        "{name}: expected a number or (m,) = ({m},) like {first}, got ({},)",
                        view.len()
                    )));
                }
                Some(_) => {}
                None => dim = Some((view.len(), name)),
            },
            _ => {
                return Err(value_error(format!(
                    "{name}: expected a number or (m,), got {}",
                    format_shape(view.shape())
                )))
            }
        }
        values.push(Some(view.iter().copied().collect::<Vec<f64>>()));
    }
    let Some((m, _)) = dim else {
        return Err(value_error(
            "low/high: expected at least one of the limits as an (m,) array to give m (numbers broadcast to it)",
        ));
    };
    Ok(values.into_iter().map(|v| v.map(|v| if v.len() == 1 && m != 1 { vec![v[0]; m] } else { v })).collect())
}

fn optional_vector<'py>(py: Python<'py>, v: Option<&[f64]>) -> Option<Bound<'py, PyAny>> {
    v.map(|v| vector_array(py, v))
}

/// Commands and states as flat vectors, the length of a state, and the batch size (`None`
/// for a single command).
type Commands = (Vec<f64>, Vec<f64>, usize, Option<usize>);

impl PySafetyEnvelope {
    /// `u` (m,) or (B, m) and `x` (n,) or (B, n) (`n = m`, the joints, for a max_step) as flat
    /// vectors, with the length of a state and the batch size (`None` for a single command).
    fn commands(&self, u: &Bound<'_, PyAny>, x: &Bound<'_, PyAny>) -> PyResult<Commands> {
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
        // The joints (m,) for a max_step; any state otherwise (the torque bounds of an arm).
        let width = self.inner.needs_joints().then_some(m);
        let name = if width.is_some() { "m" } else { "n" };
        match batch {
            None => check_shape("x", &x, &[name], &[width])?,
            Some(b) => check_shape("x", &x, &["B", name], &[Some(b), width])?,
        }
        let row = if batch.is_none() { x.len() } else { x.shape()[1] };
        Ok((u.iter().copied().collect(), x.iter().copied().collect(), row, batch))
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
        let mode = EnvelopeMode::parse(mode)?;
        let args = [
            ("low", Some(low)),
            ("high", Some(high)),
            ("max_step", max_step),
            ("center", center),
            ("max_distance", max_distance),
        ];
        let mut v = broadcast_vectors(&args)?.into_iter();
        let mut next = || v.next().expect("one value per argument");
        let (low, high) = (next().expect("given"), next().expect("given"));
        let (max_step, center, max_distance) = (next(), next(), next());
        Ok(Self { inner: SafetyEnvelope::new(low, high, max_step, center, max_distance, mode)? })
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
        let (mut u, x, row, batch) = self.commands(u, x)?;
        let m = self.inner.dim();
        for (ub, xb) in u.chunks_mut(m).zip(x.chunks(row.max(1))) {
            self.inner.apply(ub, xb)?;
        }
        let array = Array1::from_vec(u).into_pyarray(py);
        match batch {
            None => Ok(array.into_any()),
            Some(b) => Ok(array.reshape([b, m])?.into_any()),
        }
    }

    /// Whether the commands u lie in the envelope at the current joints x (same shape, (m,)
    /// or (B, m)): a bool, or a (B,) bool array.
    fn contains<'py>(
        &self,
        py: Python<'py>,
        u: &Bound<'py, PyAny>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (u, x, row, batch) = self.commands(u, x)?;
        let m = self.inner.dim();
        let inside = u
            .chunks(m)
            .zip(x.chunks(row.max(1)))
            .map(|(ub, xb)| self.inner.contains(ub, xb))
            .collect::<crate::Result<Vec<bool>>>();
        let inside = inside?;
        match batch {
            None => Ok(PyBool::new(py, inside[0]).to_owned().into_any()),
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
