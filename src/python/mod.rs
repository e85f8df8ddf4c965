//! The Python binding `ilqg_rs._core`: the only place that uses pyo3 and numpy.
//!
//! One file per topic: [`errors`] (the exception classes and the one conversion from
//! `CoreError`), [`convert`] (arrays and states in and out, with their shape checks), one file
//! per class ([`controller`], [`envelope`], [`model`], [`learner`] with its arguments'
//! conversions in [`learner_args`], [`update`]) and [`functions`]. Every entry point that
//! computes releases the GIL ([`errors::detach`]).

use pyo3::prelude::*;

mod controller;
mod convert;
mod envelope;
mod errors;
mod functions;
mod learner;
mod learner_args;
mod model;
mod update;

use errors::{EnvelopeViolation, EtaSearchError, NotPositiveDefinite};

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<controller::PyLinearGaussian>()?;
    m.add_class::<model::PyLocalModel>()?;
    m.add_class::<update::PyUpdate>()?;
    m.add_class::<learner::PyLearner>()?;
    m.add_class::<envelope::PySafetyEnvelope>()?;
    m.add_function(wrap_pyfunction!(functions::fit, m)?)?;
    m.add_function(wrap_pyfunction!(functions::backward, m)?)?;
    m.add_function(wrap_pyfunction!(functions::kl_divergence, m)?)?;
    m.add_function(wrap_pyfunction!(functions::solve_eta, m)?)?;
    m.add_function(wrap_pyfunction!(functions::state_marginals, m)?)?;
    m.add_function(wrap_pyfunction!(functions::expected_cost, m)?)?;
    m.add_function(wrap_pyfunction!(functions::distance_cost, m)?)?;
    m.add_function(wrap_pyfunction!(controller::_rebuild_linear_gaussian, m)?)?;
    m.add_function(wrap_pyfunction!(model::_rebuild_local_model, m)?)?;
    m.add("NotPositiveDefinite", m.py().get_type::<NotPositiveDefinite>())?;
    m.add("EtaSearchError", m.py().get_type::<EtaSearchError>())?;
    m.add("EnvelopeViolation", m.py().get_type::<EnvelopeViolation>())?;
    m.add("ETA_MIN", crate::eta::ETA_MIN)?;
    m.add("MAX_FAILED_STEPS", crate::learner::MAX_FAILED_STEPS)?;
    m.add("ETA_MAX", crate::eta::ETA_MAX)?;
    m.add("EPSILON_MIN", crate::eta::KL_NOISE)?;
    m.add("DEFAULT_V", crate::DEFAULT_V)?;
    m.add("DEFAULT_ALPHA", crate::DEFAULT_ALPHA)?;
    m.add("LEARNER_DEFAULTS", learner_args::learner_defaults(m.py())?)?;
    Ok(())
}
