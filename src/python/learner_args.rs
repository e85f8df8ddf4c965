//! The arguments of the binding's `Learner`: the constructor's typed arguments, whose errors
//! name them, and the rollouts, objectives and action units its methods take.

use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::convert::{points_arg, vector_arg, OwnedBatch};
use super::envelope::PySafetyEnvelope;
use crate::learner::defaults::{Value, LEARNER_DEFAULTS};
use crate::learner::{HorizonCost, Learner};

/// Number of tool points of the "task" model's targets (None for the other models).
pub(super) fn task_points(learner: &Learner) -> Option<usize> {
    learner.config().task_model().map(|t| t.n_points())
}

/// A wrong type's `TypeError` for the constructor argument `name`, naming it (PyO3 adds the
/// name only as a note); other errors as they are.
pub(super) fn named_type_error(name: &str, obj: &Bound<'_, PyAny>, error: PyErr) -> PyErr {
    let py = obj.py();
    if !error.is_instance_of::<PyTypeError>(py) {
        return error;
    }
    let named = PyTypeError::new_err(format!("{name}: {}", error.value(py)));
    named.set_cause(py, Some(error));
    named
}

/// Extractors of the constructor's typed arguments whose errors name the argument.
macro_rules! named_args {
    ($($extractor:ident: $name:literal => $kind:ty),* $(,)?) => {$(
        #[allow(clippy::needless_lifetimes)] // 'a is needed for the &str ones
        pub(super) fn $extractor<'a>(obj: &'a Bound<'_, PyAny>) -> PyResult<$kind> {
            obj.extract::<$kind>().map_err(|error| named_type_error($name, obj, error.into()))
        }
    )*};
}

named_args! {
    arg_cov_ini: "cov_ini" => f64,
    arg_epsilon: "epsilon" => f64,
    arg_step_rule: "step_rule" => &'a str,
    arg_cost_model: "cost_model" => &'a str,
    arg_ridge: "ridge" => f64,
    arg_psd: "psd" => bool,
    arg_margin: "margin" => f64,
    arg_line_search_factors: "line_search_factors" => Option<Vec<f64>>,
    arg_line_search_grow: "line_search_grow" => Option<f64>,
    arg_score: "score" => Option<&'a str>,
    arg_v: "v" => f64,
    arg_alpha: "alpha" => f64,
    arg_exploration_distance: "exploration_distance" => f64,
    arg_bound_margin: "bound_margin" => f64,
    arg_reuse: "reuse" => Option<f64>,
    arg_reuse_width: "reuse_width" => Option<f64>,
    arg_noisy_measurements: "noisy_measurements" => bool,
    arg_secant: "secant" => Option<bool>,
    arg_feedback: "feedback" => Option<bool>,
}

pub(super) type PySafetyEnvelopeRef<'py> = Bound<'py, PySafetyEnvelope>;

pub(super) fn arg_envelope<'py>(obj: &Bound<'py, PyAny>) -> PyResult<Option<PySafetyEnvelopeRef<'py>>> {
    if obj.is_none() {
        return Ok(None);
    }
    match obj.cast::<PySafetyEnvelope>() {
        Ok(envelope) => Ok(Some(envelope.clone())),
        Err(error) => Err(named_type_error("envelope", obj, error.into())),
    }
}

/// Rollouts as `tell` and `observe` take them: the arrays in the learner's sizes, and the
/// task model's tool points `(N, T+1, P, 3)` (None for the other models, which ignore them).
pub(super) fn rollouts_arg(
    learner: &Learner,
    states: &Bound<'_, PyAny>,
    actions: &Bound<'_, PyAny>,
    costs: &Bound<'_, PyAny>,
    tool_points: Option<&Bound<'_, PyAny>>,
) -> PyResult<(OwnedBatch, Option<Vec<f64>>)> {
    let dims = (learner.config().horizon, learner.state_dim(), learner.action_dim());
    let batch = OwnedBatch::extract(states, actions, costs, Some(dims))?;
    let points = match (tool_points, task_points(learner)) {
        (Some(obj), Some(p)) => Some(points_arg(
            "tool_points",
            obj,
            &["N", "T+1", "P", "3"],
            &[Some(batch.sizes.0), Some(dims.0 + 1), Some(p), Some(3)],
        )?),
        _ => None,
    };
    Ok((batch, points))
}

/// ``"final"``, ``"sum"`` or a sequence of T+1 weights.
pub(super) fn horizon_cost_arg(obj: &Bound<'_, PyAny>) -> PyResult<HorizonCost> {
    if let Ok(name) = obj.extract::<String>() {
        return Ok(HorizonCost::parse(&name)?);
    }
    let weights = vector_arg("horizon_cost", obj, None)?;
    Ok(HorizonCost::Weights(weights.as_slice().to_vec()))
}

/// One unit for every action (a number) or one each (m,).
pub(super) fn action_unit_arg(obj: &Bound<'_, PyAny>, m: usize) -> PyResult<Vec<f64>> {
    if let Ok(unit) = obj.extract::<f64>() {
        return Ok(vec![unit; m]);
    }
    Ok(vector_arg("action_unit", obj, Some(m))?.as_slice().to_vec())
}

/// The learner's fixed defaults ([`LEARNER_DEFAULTS`]) as a dict, name -> value.
pub fn learner_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let table = PyDict::new(py);
    for &(name, value) in LEARNER_DEFAULTS {
        match value {
            Value::Float(x) => table.set_item(name, x)?,
            Value::Count(n) => table.set_item(name, n)?,
            Value::Flag(b) => table.set_item(name, b)?,
            Value::Name(s) => table.set_item(name, s)?,
        }
    }
    Ok(table)
}
