//! The objective over the horizon, `sum_t w_t c_t` (weights from [`HorizonCost`]): the fitted
//! costs weighed step by step, and the batch's mean of it.
//!
//! Notation: horizon `T`, measured costs `c_0..c_T` per rollout (`c_0` the fixed start's).

use crate::batch::Batch;
use crate::error::Result;
use crate::model::LocalModel;
use crate::regression::CostModel;
use crate::validate::check_result;

#[cfg(doc)]
use super::config::HorizonCost;

/// Weighs the cost terms of `model` by `weights` `(T+1,)`: the fits model each measured cost
/// on its own, so the model of `sum_t w_t c_t` is the sum of theirs times `w_t`. The "state"
/// and "task" models hold `c_t` at step `t` (`c_T` in the final cost); "state_action" holds
/// `c_{t+1}` at step `t`, as a function of `[x_t; u_t]`.
pub(super) fn weigh(model: &mut LocalModel, cost_model: CostModel, weights: &[f64]) {
    let horizon = model.cost_zz.len();
    let shift = usize::from(cost_model == CostModel::StateAction);
    for t in 0..horizon {
        let w = weights[t + shift];
        if w != 1.0 {
            model.cost_zz[t] *= w;
            model.cost_z[t] *= w;
        }
    }
    let w = weights[horizon];
    if w != 1.0 {
        model.final_xx *= w;
        model.final_x *= w;
    }
}

/// The batch's mean of the objective `sum_t w_t c_t`.
///
/// # Errors
/// `Overflow` when it overflows float64 (costs near 1e308).
pub(super) fn mean_cost(batch: &Batch, weights: &[f64]) -> Result<f64> {
    let width = batch.horizon + 1;
    // In the order of the plain sum, so that unit weights give its very digits.
    let total: f64 = batch.costs.iter().enumerate().map(|(i, c)| c * weights[i % width]).sum();
    let mean = total / batch.n_samples as f64;
    check_result("costs", [mean])?;
    Ok(mean)
}

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, DVector};

    use super::*;
    use crate::batch::Batch;
    use crate::regression::fit;

    /// A kinematic 1-D system `x_{t+1} = u_t` over `T = 2` with costs `c_t = (x_t - a_t)^2`.
    fn batch_data() -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (n_samples, horizon) = (12, 2);
        let mut states = Vec::new();
        let mut actions = Vec::new();
        let mut costs = Vec::new();
        for i in 0..n_samples {
            let u = [0.3 * i as f64 - 1.0, 0.7 - 0.11 * (i * i % 7) as f64];
            let x = [0.0, u[0], u[1]];
            states.extend(x);
            actions.extend(u);
            costs.extend((0..=horizon).map(|t| (x[t] - [0.0, 2.0, -1.0][t]).powi(2)));
        }
        (states, actions, costs)
    }

    #[test]
    fn the_weighed_model_is_the_fit_of_the_weighed_costs() {
        let (states, actions, costs) = batch_data();
        let weights = [5.0, 0.25, 2.0];
        let weighed: Vec<f64> = costs.chunks(3).flat_map(|r| r.iter().zip(weights).map(|(c, w)| c * w)).collect();
        for cost_model in [CostModel::State, CostModel::StateAction] {
            let batch = Batch::new(12, 2, 1, 1, &states, &actions, &costs).unwrap();
            let mut model = fit(&batch, cost_model, 1e-9, true).unwrap().model;
            weigh(&mut model, cost_model, &weights);
            let direct = Batch::new(12, 2, 1, 1, &states, &actions, &weighed).unwrap();
            let expected = fit(&direct, cost_model, 1e-9, true).unwrap().model;
            let close = |a: &DMatrix<f64>, b: &DMatrix<f64>| (a - b).amax() <= 1e-9 * (1.0 + b.amax());
            let close_v = |a: &DVector<f64>, b: &DVector<f64>| (a - b).amax() <= 1e-9 * (1.0 + b.amax());
            for t in 0..2 {
                assert!(close(&model.cost_zz[t], &expected.cost_zz[t]), "{cost_model:?} t={t}");
                assert!(close_v(&model.cost_z[t], &expected.cost_z[t]), "{cost_model:?} t={t}");
            }
            assert!(close(&model.final_xx, &expected.final_xx) && close_v(&model.final_x, &expected.final_x));
        }
    }

    #[test]
    fn the_final_weights_leave_only_the_final_cost() {
        let (states, actions, costs) = batch_data();
        let batch = Batch::new(12, 2, 1, 1, &states, &actions, &costs).unwrap();
        let mut model = fit(&batch, CostModel::State, 1e-9, true).unwrap().model;
        let final_before = model.final_xx.clone();
        weigh(&mut model, CostModel::State, &[0.0, 0.0, 1.0]);
        assert!(model.cost_zz.iter().all(|c| c.amax() == 0.0) && model.cost_z.iter().all(|c| c.amax() == 0.0));
        assert_eq!(model.final_xx, final_before);
        // Sample 0: x = (0, -1, 0.7), costs (0, 9, 2.89).
        let mean_final = costs.chunks(3).map(|r| r[2]).sum::<f64>() / 12.0;
        assert_eq!(mean_cost(&batch, &[0.0, 0.0, 1.0]).unwrap(), mean_final);
        let mean_total = costs.iter().sum::<f64>() / 12.0;
        assert_eq!(mean_cost(&batch, &[1.0, 1.0, 1.0]).unwrap(), mean_total);
    }

    #[test]
    fn a_mean_cost_beyond_float64_is_an_overflow_error() {
        let (states, actions) = ([0.0; 4], [0.0; 2]);
        // c_0 near float64's limit in both samples, c_1 = 1: their sum overflows.
        let huge = [1.7e308, 1.0, 1.7e308, 1.0];
        let batch = Batch::new(2, 1, 1, 1, &states, &actions, &huge).unwrap();
        let err = mean_cost(&batch, &[1.0, 1.0]).unwrap_err();
        assert!(
            matches!(err, crate::error::CoreError::Overflow { .. }) && err.to_string().starts_with("costs:"),
            "{err}"
        );
        // The final cost alone does not.
        assert_eq!(mean_cost(&batch, &[0.0, 1.0]).unwrap(), 1.0);
    }
}
