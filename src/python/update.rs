//! `Update`: the record of one iteration, as the learner's `tell` and `evaluate` return it.

use pyo3::prelude::*;

use super::convert::py_json;
use crate::learner::Update;

/// The record of one learning iteration.
#[pyclass(name = "Update", module = "ilqg_rs._core", frozen)]
pub struct PyUpdate {
    inner: Update,
}

impl From<Update> for PyUpdate {
    fn from(inner: Update) -> Self {
        Self { inner }
    }
}

#[pymethods]
impl PyUpdate {
    /// Iteration number (1 for the first update).
    #[getter]
    fn iteration(&self) -> usize {
        self.inner.iteration
    }
    #[getter]
    fn step_rule(&self) -> &'static str {
        self.inner.step_rule.name()
    }
    /// True/False once decided; None while line search candidates await evaluate().
    #[getter]
    fn accepted(&self) -> Option<bool> {
        self.inner.accepted
    }
    /// Epsilon of the step taken (or attempted).
    #[getter]
    fn epsilon(&self) -> f64 {
        self.inner.epsilon
    }
    /// Epsilon for the next iteration.
    #[getter]
    fn next_epsilon(&self) -> f64 {
        self.inner.next_epsilon
    }
    #[getter]
    fn eta(&self) -> f64 {
        self.inner.eta
    }
    #[getter]
    fn kl(&self) -> f64 {
        self.inner.kl
    }
    /// Mean over the batch of the summed cost sum_t c_t.
    #[getter]
    fn batch_cost(&self) -> f64 {
        self.inner.batch_cost
    }
    /// Noise-free cost of the controller kept (line search), if measured.
    #[getter]
    fn noise_free_cost(&self) -> Option<f64> {
        self.inner.noise_free_cost
    }
    /// Rollouts used by this iteration: batch plus noise-free evaluations.
    #[getter]
    fn rollouts(&self) -> usize {
        self.inner.rollouts
    }
    #[getter]
    fn candidate_epsilons(&self) -> Vec<f64> {
        self.inner.candidate_epsilons.clone()
    }
    #[getter]
    fn candidate_costs(&self) -> Vec<f64> {
        self.inner.candidate_costs.clone()
    }
    /// Row of the costs passed to evaluate() whose controller is kept; None when the kept
    /// controller was not evaluated in this iteration.
    #[getter]
    fn selected(&self) -> Option<usize> {
        self.inner.selected
    }
    #[getter]
    fn cost_r2(&self) -> Vec<f64> {
        self.inner.cost_r2.clone()
    }
    #[getter]
    fn message(&self) -> &str {
        &self.inner.message
    }
    /// Why the step failed (a fit or the eta search; the iteration was rejected), or None.
    #[getter]
    fn failure(&self) -> Option<&str> {
        self.inner.failure.as_deref()
    }

    /// The fields as a dict (for pandas).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        py_json(py, &serde_json::to_string(&self.inner).expect("an update is plain values"))
    }

    fn __repr__(&self) -> String {
        let u = &self.inner;
        let accepted = u.accepted.map_or("None", |a| if a { "True" } else { "False" });
        format!(
            "Update(iteration={}, accepted={accepted}, epsilon={:.3e}, eta={:.3e}, kl={:.3e}, batch_cost={:.6e}, rollouts={})",
            u.iteration, u.epsilon, u.eta, u.kl, u.batch_cost, u.rollouts
        )
    }
}
