//! `Learner`, the iteration state machine, as a Python class (its arguments' conversions in
//! `learner_args`, its record of an iteration in `update`).
//!
//! The binding passes on what the user gave; the defaults are the core's (`learner::defaults`,
//! [`Config::new`]).

use std::sync::{Mutex, MutexGuard, PoisonError};

use pyo3::prelude::*;
use pyo3::sync::MutexExt;
use pyo3::types::{PyDict, PyTuple};

use super::controller::PyLinearGaussian;
use super::convert::{
    as_array, bounds_arg, check_shape, count_arg, from_state, points_arg, py_json, seed_arg, shaped_array, vector_arg,
    vector_array,
};
use super::envelope::PySafetyEnvelope;
use super::errors::detach;
use super::learner_args::{
    action_unit_arg, arg_alpha, arg_bound_margin, arg_cost_model, arg_cov_ini, arg_envelope, arg_epsilon,
    arg_exploration_distance, arg_feedback, arg_line_search_factors, arg_line_search_grow, arg_margin,
    arg_noisy_measurements, arg_psd, arg_reuse, arg_reuse_width, arg_ridge, arg_score, arg_secant, arg_step_rule,
    arg_v, horizon_cost_arg, rollouts_arg, task_points, PySafetyEnvelopeRef,
};
use super::update::PyUpdate;
use crate::learner::defaults;
use crate::learner::{random_seed, Config, HorizonCost, Learner, Score, StepRule, TaskConfig};
use crate::regression::CostModel;

/// Iteration state of the method: controller, epsilon, eta and the step rule's memory.
///
/// Behind a mutex: calls from several threads are served one at a time (a thread that waits
/// for the learner releases the GIL, so the one computing can finish).
#[pyclass(name = "Learner", module = "ilqg_rs._core", subclass, frozen)]
pub struct PyLearner {
    inner: Mutex<Learner>,
}

#[pymethods]
impl PyLearner {
    // The fixed defaults are the core's table (learner::defaults), also ilqg_rs._core.LEARNER_DEFAULTS;
    // every other default is None ("the core decides", Config::new). PyO3 shows a default that is
    // not a literal as "...": the text signature writes the table out for Python (tests check it).
    #[new]
    #[pyo3(signature = (
        x0, horizon = None, n_samples = None, cov_ini = defaults::COV_INI, epsilon = defaults::EPSILON,
        step_rule = defaults::STEP_RULE.name(), cost_model = defaults::COST_MODEL.name(), seed = None, u0 = None,
        ridge = defaults::RIDGE, psd = defaults::PSD, margin = defaults::MARGIN, line_search_factors = None,
        line_search_grow = None, score = None, targets = None, v = defaults::V, alpha = defaults::ALPHA,
        exploration_distance = defaults::EXPLORATION_DISTANCE, bounds = None, bound_margin = defaults::BOUND_MARGIN,
        envelope = None, reuse = None, reuse_width = None, min_samples = None,
        noisy_measurements = defaults::NOISY_MEASUREMENTS, secant = None, horizon_cost = None, action_unit = None,
        feedback = None
    ))]
    #[pyo3(text_signature = "(x0, horizon=None, n_samples=None, cov_ini=1.0, epsilon=10000.0, \
        step_rule='line_search', cost_model='state', seed=None, u0=None, ridge=1e-06, psd=True, margin=0.0, \
        line_search_factors=None, line_search_grow=None, score=None, targets=None, v=0.1, alpha=1e-07, \
        exploration_distance=100.0, bounds=None, bound_margin=1.0, envelope=None, reuse=None, reuse_width=None, \
        min_samples=None, noisy_measurements=False, secant=None, horizon_cost=None, action_unit=None, \
        feedback=None)")]
    #[allow(clippy::too_many_arguments)]
    fn new(
        x0: &Bound<'_, PyAny>,
        horizon: Option<&Bound<'_, PyAny>>,
        n_samples: Option<&Bound<'_, PyAny>>,
        #[pyo3(from_py_with = arg_cov_ini)] cov_ini: f64,
        #[pyo3(from_py_with = arg_epsilon)] epsilon: f64,
        #[pyo3(from_py_with = arg_step_rule)] step_rule: &str,
        #[pyo3(from_py_with = arg_cost_model)] cost_model: &str,
        seed: Option<&Bound<'_, PyAny>>,
        u0: Option<&Bound<'_, PyAny>>,
        #[pyo3(from_py_with = arg_ridge)] ridge: f64,
        #[pyo3(from_py_with = arg_psd)] psd: bool,
        #[pyo3(from_py_with = arg_margin)] margin: f64,
        #[pyo3(from_py_with = arg_line_search_factors)] line_search_factors: Option<Vec<f64>>,
        #[pyo3(from_py_with = arg_line_search_grow)] line_search_grow: Option<f64>,
        #[pyo3(from_py_with = arg_score)] score: Option<&str>,
        targets: Option<&Bound<'_, PyAny>>,
        #[pyo3(from_py_with = arg_v)] v: f64,
        #[pyo3(from_py_with = arg_alpha)] alpha: f64,
        #[pyo3(from_py_with = arg_exploration_distance)] exploration_distance: f64,
        bounds: Option<&Bound<'_, PyAny>>,
        #[pyo3(from_py_with = arg_bound_margin)] bound_margin: f64,
        #[pyo3(from_py_with = arg_envelope)] envelope: Option<PySafetyEnvelopeRef<'_>>,
        #[pyo3(from_py_with = arg_reuse)] reuse: Option<f64>,
        #[pyo3(from_py_with = arg_reuse_width)] reuse_width: Option<f64>,
        min_samples: Option<&Bound<'_, PyAny>>,
        #[pyo3(from_py_with = arg_noisy_measurements)] noisy_measurements: bool,
        #[pyo3(from_py_with = arg_secant)] secant: Option<bool>,
        horizon_cost: Option<&Bound<'_, PyAny>>,
        action_unit: Option<&Bound<'_, PyAny>>,
        #[pyo3(from_py_with = arg_feedback)] feedback: Option<bool>,
    ) -> PyResult<Self> {
        let mut config = Config::new(vector_arg("x0", x0, None)?, CostModel::parse(cost_model)?);
        if let Some(u) = u0 {
            config.u0 = vector_arg("u0", u, None)?;
        }
        if let Some(h) = horizon {
            config.horizon = count_arg("horizon", h, 1)?;
        }
        if let Some(n) = n_samples {
            config = config.with_n_samples(count_arg("n_samples", n, 2)?);
        }
        config.set_noisy_measurements(noisy_measurements);
        if let Some(on) = secant {
            config.secant = on;
        }
        config.cov_ini = cov_ini;
        config.epsilon_ini = epsilon;
        config.step_rule = StepRule::parse(step_rule)?;
        config.ridge = ridge;
        config.psd = psd;
        config.margin = margin;
        if let Some(factors) = line_search_factors {
            config.search_factors = factors;
        }
        if let Some(grow) = line_search_grow {
            config.search_grow = grow;
        }
        if let Some(h) = horizon_cost {
            config.horizon_cost = horizon_cost_arg(h)?;
        }
        // The line search scores what the objective counts, unless told otherwise.
        config.score = match score {
            Some(name) => Score::parse(name)?,
            None => Score::following(&config.horizon_cost),
        };
        if let Some(unit) = action_unit {
            config.action_unit = Some(action_unit_arg(unit, config.u0.len())?);
        }
        config.feedback = feedback;
        if let Some(t) = targets {
            let targets = points_arg("targets", t, &["P", "3"], &[None, Some(3)])?;
            config.task = Some(TaskConfig { v, alpha, exploration_distance, ..TaskConfig::new(targets) });
        }
        if let Some(b) = bounds {
            config.bounds = Some(bounds_arg(b, config.u0.len())?);
        }
        config.bound_margin = bound_margin;
        if let Some(e) = envelope {
            config = config.with_envelope(e.get().inner.clone());
        }
        if let Some(strength) = reuse {
            config.reuse = strength;
        }
        if let Some(width) = reuse_width {
            config.reuse_width = width;
        }
        if let Some(count) = min_samples {
            config.min_samples = count_arg("min_samples", count, 2)?;
        }
        config.seed = match seed {
            Some(s) => seed_arg(s)?,
            None => random_seed(),
        };
        Ok(Self { inner: Mutex::new(Learner::new(config)?) })
    }

    /// The controller to sample the next batch from (carrying the envelope, if any).
    #[getter]
    fn controller(&self, py: Python<'_>) -> PyLinearGaussian {
        PyLinearGaussian { inner: self.lock(py).rollout_controller() }
    }
    /// The safety envelope every controller handed out carries, or None.
    #[getter]
    fn envelope(&self, py: Python<'_>) -> Option<PySafetyEnvelope> {
        self.config(py, |c| c.envelope.clone()).map(|inner| PySafetyEnvelope { inner })
    }
    /// Controllers to run noise-free and pass to evaluate() (line search), in order; empty
    /// when the learner expects a batch.
    #[getter]
    fn candidates(&self, py: Python<'_>) -> Vec<PyLinearGaussian> {
        self.lock(py).candidates().into_iter().map(|inner| PyLinearGaussian { inner }).collect()
    }
    #[getter]
    fn epsilon(&self, py: Python<'_>) -> f64 {
        self.lock(py).epsilon()
    }
    #[getter]
    fn eta(&self, py: Python<'_>) -> Option<f64> {
        self.lock(py).eta()
    }
    #[getter]
    fn iteration(&self, py: Python<'_>) -> usize {
        self.lock(py).iteration()
    }
    /// Rollouts told so far: every batch and every noise-free evaluation.
    #[getter]
    fn rollouts(&self, py: Python<'_>) -> usize {
        self.lock(py).rollouts()
    }
    #[getter]
    fn seed(&self, py: Python<'_>) -> u64 {
        self.config(py, |c| c.seed)
    }
    #[getter]
    fn horizon(&self, py: Python<'_>) -> usize {
        self.config(py, |c| c.horizon)
    }
    #[getter]
    fn n_samples(&self, py: Python<'_>) -> usize {
        self.config(py, |c| c.n_samples)
    }
    /// Sample reuse: the weight of a past sample the current controller could have drawn (0: off).
    #[getter]
    fn reuse(&self, py: Python<'_>) -> f64 {
        self.config(py, |c| c.reuse)
    }
    #[getter]
    fn reuse_width(&self, py: Python<'_>) -> f64 {
        self.config(py, |c| c.reuse_width)
    }
    #[getter]
    fn min_samples(&self, py: Python<'_>) -> usize {
        self.config(py, |c| c.min_samples)
    }
    /// Whether the measurements are noisy: ``learn`` sets it for an environment that does not
    /// declare exact ones. A recommended ``n_samples`` (None given) follows it.
    #[getter]
    fn noisy_measurements(&self, py: Python<'_>) -> bool {
        self.config(py, |c| c.noisy_measurements)
    }
    #[setter]
    fn set_noisy_measurements(&self, py: Python<'_>, noisy: bool) {
        self.lock(py).set_noisy_measurements(noisy);
    }
    /// How many rollouts the next batch needs (n_samples, fewer while reused samples weigh in).
    #[getter]
    fn batch_size(&self, py: Python<'_>) -> usize {
        self.lock(py).batch_size()
    }
    /// The weights of the kept past samples in the next fit, oldest batch first (empty without
    /// reuse or before the first batch).
    #[getter]
    fn reuse_weights<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray1<f64>> {
        numpy::IntoPyArray::into_pyarray(self.lock(py).reuse_weights(), py)
    }
    #[getter]
    fn cov_ini(&self, py: Python<'_>) -> f64 {
        self.config(py, |c| c.cov_ini)
    }
    #[getter]
    fn epsilon_ini(&self, py: Python<'_>) -> f64 {
        self.config(py, |c| c.epsilon_ini)
    }
    #[getter]
    fn step_rule(&self, py: Python<'_>) -> &'static str {
        self.config(py, |c| c.step_rule.name())
    }
    #[getter]
    fn cost_model(&self, py: Python<'_>) -> &'static str {
        self.config(py, |c| c.cost_model.name())
    }
    #[getter]
    fn ridge(&self, py: Python<'_>) -> f64 {
        self.config(py, |c| c.ridge)
    }
    #[getter]
    fn psd(&self, py: Python<'_>) -> bool {
        self.config(py, |c| c.psd)
    }
    #[getter]
    fn margin(&self, py: Python<'_>) -> f64 {
        self.config(py, |c| c.margin)
    }
    #[getter]
    fn line_search_factors(&self, py: Python<'_>) -> Vec<f64> {
        self.config(py, |c| c.search_factors.clone())
    }
    #[getter]
    fn line_search_grow(&self, py: Python<'_>) -> f64 {
        self.config(py, |c| c.search_grow)
    }
    #[getter]
    fn score(&self, py: Python<'_>) -> &'static str {
        self.config(py, |c| c.score.name())
    }
    /// The objective over the horizon: ``"final"``, ``"sum"`` or the weights (T+1,); settable
    /// before the first ``tell``.
    #[getter]
    fn horizon_cost<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        match self.config(py, |c| c.horizon_cost.clone()) {
            HorizonCost::Final => Ok(pyo3::types::PyString::new(py, "final").into_any()),
            HorizonCost::Sum => Ok(pyo3::types::PyString::new(py, "sum").into_any()),
            HorizonCost::Weights(w) => Ok(vector_array(py, &w)),
        }
    }
    #[setter]
    fn set_horizon_cost(&self, py: Python<'_>, horizon_cost: &Bound<'_, PyAny>) -> PyResult<()> {
        let horizon_cost = horizon_cost_arg(horizon_cost)?;
        Ok(self.lock(py).set_horizon_cost(horizon_cost)?)
    }
    /// The weights (T+1,) of the measured costs c_0..c_T in the objective.
    #[getter]
    fn cost_weights<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, &self.config(py, Config::cost_weights))
    }
    /// The unit of each action (m,) in which cov_ini, bound_margin and reuse_width are given;
    /// settable (None: 1 each) before the first ``tell``.
    #[getter]
    fn action_unit<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, &self.config(py, Config::action_units))
    }
    #[setter]
    fn set_action_unit(&self, py: Python<'_>, unit: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let mut learner = self.lock(py);
        let unit = unit.map(|u| action_unit_arg(u, learner.action_dim())).transpose()?;
        Ok(learner.set_action_unit(unit)?)
    }
    /// Whether the action units were given (or set), rather than the default of 1 each.
    #[getter]
    fn action_unit_given(&self, py: Python<'_>) -> bool {
        self.config(py, |c| c.action_unit.is_some())
    }
    /// Whether the controllers keep the LQR's feedback gains (else their commands along the
    /// model's mean trajectory, open loop); settable (None: not given, they do) before the
    /// first ``tell``.
    #[getter]
    fn feedback(&self, py: Python<'_>) -> bool {
        self.config(py, Config::keeps_feedback)
    }
    #[setter]
    fn set_feedback(&self, py: Python<'_>, feedback: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let feedback = feedback.map(arg_feedback).transpose()?.flatten();
        Ok(self.lock(py).set_feedback(feedback)?)
    }
    /// Whether ``feedback`` was given (or set), rather than left to its default.
    #[getter]
    fn feedback_given(&self, py: Python<'_>) -> bool {
        self.config(py, |c| c.feedback.is_some())
    }
    /// Steps in a row that failed on their batch's numbers (a fit or the eta search).
    #[getter]
    fn failed_steps(&self, py: Python<'_>) -> usize {
        self.lock(py).failed_steps()
    }
    /// Target points (P, 3) of the "task" model, or None.
    #[getter]
    fn targets<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        let task = self.config(py, |c| c.task.clone());
        task.map(|t| shaped_array(py, t.targets.clone(), &[t.n_points(), 3])).transpose()
    }
    /// Action bounds as an (m, 2) array of [low, high] rows, or None; settable.
    #[getter]
    fn bounds<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        let rows = |(low, high): (Vec<f64>, Vec<f64>)| {
            let values = low.iter().zip(&high).flat_map(|(l, h)| [*l, *h]).collect();
            shaped_array(py, values, &[low.len(), 2])
        };
        self.config(py, |c| c.bounds.clone()).map(rows).transpose()
    }
    #[setter]
    fn set_bounds(&self, py: Python<'_>, bounds: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let mut learner = self.lock(py);
        let bounds = bounds.map(|b| bounds_arg(b, learner.action_dim())).transpose()?;
        Ok(learner.set_bounds(bounds)?)
    }
    #[getter]
    fn bound_margin(&self, py: Python<'_>) -> f64 {
        self.config(py, |c| c.bound_margin)
    }
    /// v of the distance cost l(d) = d^2 + v log(d^2 + alpha) known to the "task" model.
    #[getter]
    fn v(&self, py: Python<'_>) -> Option<f64> {
        self.config(py, |c| c.task.as_ref().map(|t| t.v))
    }
    #[getter]
    fn alpha(&self, py: Python<'_>) -> Option<f64> {
        self.config(py, |c| c.task.as_ref().map(|t| t.alpha))
    }
    #[getter]
    fn exploration_distance(&self, py: Python<'_>) -> Option<f64> {
        self.config(py, |c| c.task.as_ref().map(|t| t.exploration_distance))
    }
    #[getter]
    fn state_dim(&self, py: Python<'_>) -> usize {
        self.lock(py).state_dim()
    }
    #[getter]
    fn action_dim(&self, py: Python<'_>) -> usize {
        self.lock(py).action_dim()
    }
    #[getter]
    fn x0<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, self.config(py, |c| c.x0.as_slice().to_vec()).as_slice())
    }
    #[getter]
    fn u0<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        vector_array(py, self.config(py, |c| c.u0.as_slice().to_vec()).as_slice())
    }
    /// Noise-free cost of the current controller (line search), once measured.
    #[getter]
    fn baseline_cost(&self, py: Python<'_>) -> Option<f64> {
        self.lock(py).baseline_cost()
    }

    /// Standard normal noise (count, T, m) for a batch, reproducible from the seed (count
    /// defaults to n_samples); each call draws a new, independent block.
    #[pyo3(signature = (count = None))]
    fn sample_noise<'py>(&self, py: Python<'py>, count: Option<&Bound<'py, PyAny>>) -> PyResult<Bound<'py, PyAny>> {
        let mut learner = self.lock(py);
        let count = match count {
            Some(c) => count_arg("count", c, 0)?,
            None => learner.batch_size(),
        };
        let (horizon, m) = (learner.config().horizon, learner.action_dim());
        let values = learner.sample_noise(count)?;
        shaped_array(py, values, &[count, horizon, m])
    }

    /// Takes a batch from `controller`: states (N, T+1, n), actions (N, T, m), costs (N, T+1),
    /// and for the "task" model tool_points (N, T+1, P, 3).
    #[pyo3(signature = (states, actions, costs, tool_points = None))]
    fn tell(
        &self,
        py: Python<'_>,
        states: &Bound<'_, PyAny>,
        actions: &Bound<'_, PyAny>,
        costs: &Bound<'_, PyAny>,
        tool_points: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyUpdate> {
        let mut learner = self.lock(py);
        let (batch, points) = rollouts_arg(&learner, states, actions, costs, tool_points)?;
        let learner: &mut Learner = &mut learner;
        Ok(detach(py, || learner.tell(&batch.view()?, points.as_deref()))?.into())
    }

    /// Rollouts measured outside the batches and evaluations: states (N, T+1, n), actions
    /// (N, T, m) as commanded, costs (N, T+1), and for the "task" model tool_points
    /// (N, T+1, P, 3); they join the reused samples of the next fits.
    #[pyo3(signature = (states, actions, costs, tool_points = None))]
    fn observe(
        &self,
        py: Python<'_>,
        states: &Bound<'_, PyAny>,
        actions: &Bound<'_, PyAny>,
        costs: &Bound<'_, PyAny>,
        tool_points: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        let mut learner = self.lock(py);
        let (batch, points) = rollouts_arg(&learner, states, actions, costs, tool_points)?;
        Ok(learner.observe(&batch.view()?, points.as_deref())?)
    }

    /// Noise-free costs (C, T+1) of the first C candidates; completes a line search iteration.
    /// The "task" model also needs their states (C, T+1, n) and tool_points (C, T+1, P, 3).
    #[pyo3(signature = (costs, states = None, tool_points = None))]
    fn evaluate(
        &self,
        py: Python<'_>,
        costs: &Bound<'_, PyAny>,
        states: Option<&Bound<'_, PyAny>>,
        tool_points: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyUpdate> {
        let mut learner = self.lock(py);
        let width = learner.config().horizon + 1;
        let c = as_array("costs", costs)?;
        check_shape("costs", &c.as_array(), &["C", "T+1"], &[None, Some(width)])?;
        let count = c.as_array().shape()[0];
        let values: Vec<f64> = c.as_array().iter().copied().collect();
        let n = learner.state_dim();
        let rollouts = match (states, tool_points, task_points(&learner)) {
            (Some(s), Some(p), Some(n_points)) => Some((
                points_arg("states", s, &["C", "T+1", "n"], &[Some(count), Some(width), Some(n)])?,
                points_arg(
                    "tool_points",
                    p,
                    &["C", "T+1", "P", "3"],
                    &[Some(count), Some(width), Some(n_points), Some(3)],
                )?,
            )),
            _ => None,
        };
        let learner: &mut Learner = &mut learner;
        let rollouts = rollouts.as_ref().map(|(a, b)| (a.as_slice(), b.as_slice()));
        Ok(detach(py, || learner.evaluate(&values, count, rollouts))?.into())
    }

    /// Whether the noise-free costs (C, T+1) of the first C candidates suffice: all are
    /// evaluated, or the score rose again after an improvement (smaller steps would not win).
    fn evaluation_complete(&self, py: Python<'_>, costs: &Bound<'_, PyAny>) -> PyResult<bool> {
        let learner = self.lock(py);
        let width = learner.config().horizon + 1;
        let c = as_array("costs", costs)?;
        let view = c.as_array();
        let count = if view.ndim() == 2 && view.shape()[0] == 0 {
            0
        } else {
            check_shape("costs", &view, &["C", "T+1"], &[None, Some(width)])?;
            view.shape()[0]
        };
        let values: Vec<f64> = view.iter().copied().collect();
        Ok(learner.evaluation_complete(&values, count)?)
    }

    /// Whether candidates await evaluate() (after tell, or a secant step after evaluate).
    #[getter]
    fn awaits_evaluation(&self, py: Python<'_>) -> bool {
        self.lock(py).awaits_evaluation()
    }

    /// Drops a pending secant step (a driver that stops, e.g. at the goal); returns whether one
    /// was dropped. The candidates of a batch stay.
    fn end_secant_steps(&self, py: Python<'_>) -> bool {
        self.lock(py).end_secant_steps()
    }

    /// Begins anew with ``seed``: the initial controller, epsilon at ``epsilon_ini``, no step
    /// taken and no sample kept, as a new learner of the same settings (pending candidates are
    /// dropped); ``rollouts`` keeps counting. For a run stalled in a local minimum.
    fn restart(&self, py: Python<'_>, seed: &Bound<'_, PyAny>) -> PyResult<()> {
        let seed = seed_arg(seed)?;
        Ok(self.lock(py).restart(seed)?)
    }

    /// Secant steps between batches ("task" model with the line search).
    #[getter]
    fn secant(&self, py: Python<'_>) -> bool {
        self.config(py, |c| c.secant)
    }

    /// Forgets the noise-free score of the current controller: the next line search measures it
    /// again (first in ``candidates``). On noisy measurements the kept score is a lucky one.
    fn remeasure_baseline(&self, py: Python<'_>) -> PyResult<()> {
        Ok(self.lock(py).remeasure_baseline()?)
    }

    /// Noise-free rollout of the current controller kept by the "task" model:
    /// (states (T+1, n), tool points (T+1, P, 3)), or None.
    #[getter]
    fn reference<'py>(&self, py: Python<'py>) -> PyResult<Option<(Bound<'py, PyAny>, Bound<'py, PyAny>)>> {
        let learner = self.lock(py);
        let (Some(r), Some(p)) = (learner.reference(), task_points(&learner)) else { return Ok(None) };
        let width = learner.config().horizon + 1;
        Ok(Some((
            shaped_array(py, r.states.clone(), &[width, learner.state_dim()])?,
            shaped_array(py, r.points.clone(), &[width, p, 3])?,
        )))
    }

    fn __getnewargs__<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        PyTuple::new(py, [self.x0(py)])
    }

    /// The whole state as a dict of plain values (numbers, lists, strings), versioned: JSON as
    /// it is, exact when read back.
    fn __getstate__<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let json = self.lock(py).to_json();
        Ok(py_json(py, &json)?.cast_into::<PyDict>()?)
    }

    /// Takes a state of `__getstate__` (or its JSON text); every field is checked.
    fn __setstate__(&self, py: Python<'_>, state: &Bound<'_, PyAny>) -> PyResult<()> {
        let restored = from_state(state)?;
        *self.lock(py) = restored;
        Ok(())
    }

    fn __eq__(&self, py: Python<'_>, other: &Bound<'_, PyAny>) -> bool {
        let Ok(other) = other.cast::<PyLearner>() else { return false };
        if std::ptr::eq(self, other.get()) {
            return true; // one mutex: locking it twice would wait for ever
        }
        let mine = self.lock(py).clone();
        let theirs = other.get().lock(py);
        *theirs == mine
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        let learner = self.lock(py);
        let c = learner.config();
        format!(
            "Learner(n={}, m={}, horizon={}, n_samples={}, step_rule='{}', cost_model='{}', seed={}, iteration={}, rollouts={}, epsilon={:.3e})",
            learner.state_dim(),
            learner.action_dim(),
            c.horizon,
            c.n_samples,
            c.step_rule.name(),
            c.cost_model.name(),
            c.seed,
            learner.iteration(),
            learner.rollouts(),
            learner.epsilon()
        )
    }
}

impl PyLearner {
    /// The learner, once no other thread holds it (waiting without the GIL).
    fn lock(&self, py: Python<'_>) -> MutexGuard<'_, Learner> {
        // The core does not panic, so a poisoned lock still holds a consistent learner.
        self.inner.lock_py_attached(py).unwrap_or_else(PoisonError::into_inner)
    }

    /// A value read from the configuration.
    fn config<R>(&self, py: Python<'_>, read: impl FnOnce(&Config) -> R) -> R {
        read(self.lock(py).config())
    }
}
