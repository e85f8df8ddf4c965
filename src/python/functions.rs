//! The free functions: fit, backward pass, KL, eta search, marginals, distance cost.

use numpy::IntoPyArray;
use pyo3::prelude::*;

use super::controller::PyLinearGaussian;
use super::convert::{as_array, points_arg, stack_matrices, stack_vectors, OwnedBatch};
use super::errors::{detach, value_error};
use super::model::PyLocalModel;
use crate::regression::CostModel;

/// Fits the local model: dynamics per step and the quadratic cost model.
// Defaults of v and alpha: DEFAULT_V and DEFAULT_ALPHA, written out so that Python shows them.
#[pyfunction]
#[pyo3(signature = (
    states, actions, costs, cost_model = "state", ridge = 1e-6, psd = true, *, tool_points = None,
    targets = None, v = 0.1, alpha = 1e-7, reference_states = None, reference_points = None, weights = None
))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn fit(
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
    weights: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyLocalModel> {
    let cost_model = CostModel::parse(cost_model)?;
    let batch = OwnedBatch::extract(states, actions, costs, None)?;
    let weights = weights.map(|w| points_arg("weights", w, &["N"], &[Some(batch.sizes.0)])).transpose()?;
    let view = || -> crate::Result<crate::batch::Batch<'_>> {
        let plain = batch.view()?;
        match &weights {
            Some(w) => plain.with_weights(w),
            None => Ok(plain),
        }
    };
    let fitted = if cost_model == CostModel::Task {
        let (samples, horizon, n, _) = batch.sizes;
        let targets =
            targets.ok_or_else(|| value_error("targets: cost_model='task' needs the target points (P, 3)"))?;
        let targets = points_arg("targets", targets, &["P", "3"], &[None, Some(3)])?;
        let n_points = targets.len() / 3;
        let tool_points =
            tool_points.ok_or_else(|| value_error("tool_points: cost_model='task' needs (N, T+1, P, 3)"))?;
        let points = points_arg(
            "tool_points",
            tool_points,
            &["N", "T+1", "P", "3"],
            &[Some(samples), Some(horizon + 1), Some(n_points), Some(3)],
        )?;
        let reference = match (reference_states, reference_points) {
            (None, None) => None,
            (Some(rs), Some(rp)) => Some((
                points_arg("reference_states", rs, &["T+1", "n"], &[Some(horizon + 1), Some(n)])?,
                points_arg("reference_points", rp, &["T+1", "P", "3"], &[Some(horizon + 1), Some(n_points), Some(3)])?,
            )),
            _ => return Err(value_error("reference_states/reference_points: give both or neither")),
        };
        detach(py, || {
            let task = crate::regression::TaskData {
                points: &points,
                targets: &targets,
                v,
                alpha,
                reference: reference.as_ref().map(|(a, b)| (a.as_slice(), b.as_slice())),
            };
            crate::regression::fit_task(&view()?, &task, ridge)
        })?
    } else {
        detach(py, || crate::regression::fit(&view()?, cost_model, ridge, psd))?
    };
    Ok(PyLocalModel { inner: fitted.model, cost_r2: Some(fitted.cost_r2), cost_rmse: Some(fitted.cost_rmse) })
}

/// The KL-regularised backward pass at a given eta.
#[pyfunction]
pub(crate) fn backward(
    py: Python<'_>,
    model: &PyLocalModel,
    prev: &PyLinearGaussian,
    eta: f64,
) -> PyResult<PyLinearGaussian> {
    let inner = detach(py, || crate::lqr::backward(&model.inner, &prev.inner, eta))?;
    Ok(PyLinearGaussian { inner })
}

/// KL(p_new(tau) || p_old(tau)) under the model's dynamics.
#[pyfunction]
pub(crate) fn kl_divergence(
    py: Python<'_>,
    new: &PyLinearGaussian,
    prev: &PyLinearGaussian,
    model: &PyLocalModel,
) -> PyResult<f64> {
    detach(py, || crate::kl::kl_divergence(&new.inner, &prev.inner, &model.inner))
}

/// The KL-bounded update: (controller, eta, kl).
#[pyfunction]
pub(crate) fn solve_eta(
    py: Python<'_>,
    model: &PyLocalModel,
    prev: &PyLinearGaussian,
    epsilon: f64,
) -> PyResult<(PyLinearGaussian, f64, f64)> {
    let sol = detach(py, || crate::eta::solve_eta(&model.inner, &prev.inner, epsilon))?;
    Ok((PyLinearGaussian { inner: sol.controller }, sol.eta, sol.kl))
}

/// State marginals under the model: means (T+1, n), covariances (T+1, n, n).
#[pyfunction]
pub(crate) fn state_marginals<'py>(
    py: Python<'py>,
    model: &PyLocalModel,
    controller: &PyLinearGaussian,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let marginals = detach(py, || crate::kl::state_marginals(&model.inner, &controller.inner))?;
    let (means, covs): (Vec<_>, Vec<_>) = marginals.into_iter().unzip();
    Ok((stack_vectors(py, &means), stack_matrices(py, &covs)))
}

/// Expected model cost (constants dropped) of a controller.
#[pyfunction]
pub(crate) fn expected_cost(py: Python<'_>, model: &PyLocalModel, controller: &PyLinearGaussian) -> PyResult<f64> {
    detach(py, || crate::kl::expected_cost(&model.inner, &controller.inner))
}

/// l(d) = d^2 + v log(d^2 + alpha), elementwise, for d >= 0 (any shape).
// Defaults: DEFAULT_V and DEFAULT_ALPHA, written out so that Python shows them.
#[pyfunction]
#[pyo3(signature = (d, v = 0.1, alpha = 1e-7))]
pub(crate) fn distance_cost<'py>(
    py: Python<'py>,
    d: &Bound<'py, PyAny>,
    v: f64,
    alpha: f64,
) -> PyResult<Bound<'py, PyAny>> {
    if !(v.is_finite() && v >= 0.0) {
        return Err(value_error(format!("v: expected a finite number >= 0, got {v}")));
    }
    if !(alpha.is_finite() && alpha > 0.0) {
        return Err(value_error(format!("alpha: expected a positive finite number, got {alpha}")));
    }
    let arr = as_array("d", d)?;
    let view = arr.as_array();
    if view.iter().any(|x| !x.is_finite() || *x < 0.0) {
        return Err(value_error("d: expected finite distances >= 0"));
    }
    let costs = view.mapv(|x| crate::distance_cost(x, v, alpha));
    if costs.iter().any(|c| !c.is_finite()) {
        return Err(value_error("d: l(d) overflows float64 (d above about 1e154); rescale the distances"));
    }
    Ok(costs.into_pyarray(py).into_any())
}
