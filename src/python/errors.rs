//! The exception classes of `ilqg_rs._core`, and the one conversion from core errors to them.

use pyo3::create_exception;
use pyo3::exceptions::{PyMemoryError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::error::CoreError;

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

/// Each core error becomes one Python exception: `ValueError` for bad input (and results that
/// overflow float64), the classes above for the method's own failures, `RuntimeError` for a
/// learner called out of order, `MemoryError` for a size beyond what the core allocates.
impl From<CoreError> for PyErr {
    fn from(err: CoreError) -> PyErr {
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
            | CoreError::TooFewSamples { .. }
            | CoreError::Overflow { .. } => PyValueError::new_err(message),
            CoreError::TooLarge { .. } => PyMemoryError::new_err(message),
        }
    }
}

/// Runs numerical work without the GIL (other Python threads go on meanwhile) and converts its
/// error: the wrapper of every entry point that computes.
pub(crate) fn detach<T: Send, F: Send + FnOnce() -> crate::Result<T>>(py: Python<'_>, work: F) -> PyResult<T> {
    Ok(py.detach(work)?)
}

/// A `ValueError` naming the argument.
pub(crate) fn value_error(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
}
