//! The step rules that take a step from every batch, and what a step leaves: the paper's rule
//! (a worse batch rejects the controller that sampled it, the step is recomputed from the last
//! accepted batch) and GPS's (epsilon scaled by the predicted over the actual improvement), the
//! record of a finished step, and the rejected iteration of a step that failed on its batch's
//! numbers.

use serde::{Deserialize, Serialize};

use super::{objective, Learner, Update};
use crate::batch::Batch;
use crate::controller::LinearGaussian;
use crate::error::{CoreError, Result};
use crate::eta::{EtaSearch, Solution};
use crate::kl::expected_cost;
use crate::lqr::KlTerms;
use crate::model::LocalModel;

use super::bounded::{solve_within_bounds, Searches};

/// The last accepted batch (paper rule), from which a rejected step is recomputed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Accepted {
    pub(super) model: LocalModel,
    /// The controller that sampled the batch (the KL reference of the step).
    pub(super) sampler: LinearGaussian,
    pub(super) batch_cost: f64,
    /// KL of the step taken from this batch.
    pub(super) step_kl: f64,
}

/// What the GPS rule remembers of the previous step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct GpsMemory {
    pub(super) model: LocalModel,
    pub(super) sampler: LinearGaussian,
    pub(super) proposed: LinearGaussian,
    pub(super) batch_cost: f64,
}

impl Learner {
    pub(super) fn tell_paper(
        &mut self,
        batch: &Batch,
        tool_points: Option<&[f64]>,
        past_weights: &[f64],
    ) -> Result<Update> {
        let batch_cost = objective::mean_cost(batch, &self.config.cost_weights())?;
        let epsilon_before = self.epsilon;
        if let Some(acc) = self.accepted.as_ref().filter(|a| batch_cost > a.batch_cost) {
            // The controller that sampled this batch is worse: recompute from the accepted batch.
            let epsilon = 0.5 * self.epsilon.min(acc.step_kl);
            let kl_terms = KlTerms::of(&acc.sampler);
            let search = EtaSearch::new(&acc.model, &acc.sampler, &kl_terms)?;
            let sol = solve_within_bounds(&self.config, &mut Searches::new(search), epsilon)?;
            let message = format!(
                "rejected: batch cost {batch_cost:.6e} > accepted {:.6e}; epsilon {epsilon_before:.3e} -> {epsilon:.3e}",
                acc.batch_cost
            );
            self.epsilon = epsilon;
            self.accepted.as_mut().expect("checked above").step_kl = sol.kl;
            return Ok(self.finish_step(sol, false, epsilon, batch_cost, batch.n_samples, Vec::new(), message));
        }
        let fitted = self.fit(batch, tool_points, past_weights)?;
        let sol = self.step_from(&fitted.model)?;
        self.accepted =
            Some(Accepted { model: fitted.model, sampler: self.controller.clone(), batch_cost, step_kl: sol.kl });
        let epsilon = self.epsilon;
        Ok(self.finish_step(sol, true, epsilon, batch_cost, batch.n_samples, fitted.cost_r2, String::new()))
    }

    pub(super) fn tell_gps(
        &mut self,
        batch: &Batch,
        tool_points: Option<&[f64]>,
        past_weights: &[f64],
    ) -> Result<Update> {
        let batch_cost = objective::mean_cost(batch, &self.config.cost_weights())?;
        let mut message = String::new();
        if let Some(mem) = &self.gps {
            let predicted = expected_cost(&mem.model, &mem.sampler)? - expected_cost(&mem.model, &mem.proposed)?;
            let actual = mem.batch_cost - batch_cost;
            let multiplier = (predicted / (2.0 * (predicted - actual).max(1e-4))).clamp(0.1, 10.0);
            let multiplier = if multiplier.is_finite() { multiplier } else { 0.1 };
            let epsilon =
                (self.epsilon * multiplier).clamp(1e-6 * self.config.epsilon_ini, 10.0 * self.config.epsilon_ini);
            message = format!("predicted {predicted:.4e}, actual {actual:.4e}: epsilon x{multiplier:.3}");
            self.epsilon = epsilon;
        }
        let fitted = self.fit(batch, tool_points, past_weights)?;
        let sol = self.step_from(&fitted.model)?;
        self.gps = Some(GpsMemory {
            model: fitted.model,
            sampler: self.controller.clone(),
            proposed: sol.controller.clone(),
            batch_cost,
        });
        let epsilon = self.epsilon;
        Ok(self.finish_step(sol, true, epsilon, batch_cost, batch.n_samples, fitted.cost_r2, message))
    }

    /// A step that failed on the batch's numbers (a fit or the eta search): the iteration ends
    /// rejected with the reason, the controller and epsilon stay, the batch counts (and joins
    /// the reuse memory); the next batch tries again.
    ///
    /// # Errors
    /// `Overflow` when the batch's mean cost overflows float64.
    pub(super) fn fail_step(&mut self, batch: &Batch, error: &CoreError) -> Result<Update> {
        let batch_cost = objective::mean_cost(batch, &self.config.cost_weights())?;
        self.iteration += 1;
        self.rollouts += batch.n_samples;
        self.failed_steps += 1;
        Ok(Update {
            iteration: self.iteration,
            step_rule: self.config.step_rule,
            accepted: Some(false),
            epsilon: self.epsilon,
            next_epsilon: self.epsilon,
            eta: self.eta.unwrap_or(0.0),
            kl: 0.0,
            batch_cost,
            noise_free_cost: self.baseline_cost,
            rollouts: batch.n_samples,
            candidate_epsilons: Vec::new(),
            candidate_costs: Vec::new(),
            selected: None,
            cost_r2: Vec::new(),
            message: format!("step failed, the controller is kept: {error}"),
            failure: Some(error.to_string()),
        })
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) fn finish_step(
        &mut self,
        sol: Solution,
        accepted: bool,
        epsilon: f64,
        batch_cost: f64,
        rollouts: usize,
        cost_r2: Vec<f64>,
        message: String,
    ) -> Update {
        self.controller = sol.controller;
        self.eta = Some(sol.eta);
        self.iteration += 1;
        self.rollouts += rollouts;
        Update {
            iteration: self.iteration,
            step_rule: self.config.step_rule,
            accepted: Some(accepted),
            epsilon,
            next_epsilon: self.epsilon,
            eta: sol.eta,
            kl: sol.kl,
            batch_cost,
            noise_free_cost: None,
            rollouts,
            candidate_epsilons: Vec::new(),
            candidate_costs: Vec::new(),
            selected: None,
            cost_r2,
            message,
            failure: None,
        }
    }
}

/// Whether an error of a step is a failure of the method on a batch it accepted (the eta search,
/// a covariance that is not positive definite, a fit short of samples), which rejects the
/// iteration, rather than a batch that cannot be one (no exploration, values that overflow)
/// or misuse, which the caller must hear of, the learner unchanged.
pub(super) fn is_step_failure(error: &CoreError) -> bool {
    matches!(
        error,
        CoreError::NotPositiveDefinite { .. }
            | CoreError::EtaSearch { .. }
            | CoreError::BadCovariance { .. }
            | CoreError::TooFewSamples { .. }
    )
}
