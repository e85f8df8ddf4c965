//! The fits a step is taken on: the batch's regressions (with the reused past samples), their
//! costs weighed by the objective over the horizon, and the KL-bounded step from the current
//! controller on a fitted model.

use super::bounded::{solve_within_bounds, Searches};
use super::reuse::Merged;
use super::{objective, Learner};
use crate::batch::Batch;
use crate::error::Result;
use crate::eta::{EtaSearch, Solution};
use crate::lqr::KlTerms;
use crate::model::LocalModel;
use crate::regression::{fit, fit_task, CostModel, Fit, TaskData};

impl Learner {
    /// Fits on the batch and, with sample reuse, the past samples of `past_weights`
    /// ([`Learner::reuse_weights`]).
    pub(super) fn fit(&self, batch: &Batch, tool_points: Option<&[f64]>, past_weights: &[f64]) -> Result<Fit> {
        if self.reusing() {
            // The past keeps tool points for the task model only.
            let tool_points = tool_points.filter(|_| self.config.cost_model == CostModel::Task);
            let merged = Merged::new(batch, tool_points, &self.past, past_weights, self.config.reuse);
            let points = tool_points.map(|_| merged.samples.points.as_slice());
            return self.fit_batch(&merged.batch(batch)?, points);
        }
        self.fit_batch(batch, tool_points)
    }

    /// The fits of the batch, their costs weighed by the objective over the horizon.
    fn fit_batch(&self, batch: &Batch, tool_points: Option<&[f64]>) -> Result<Fit> {
        let mut fitted = self.fit_measured(batch, tool_points)?;
        objective::weigh(&mut fitted.model, self.config.cost_model, &self.config.cost_weights());
        Ok(fitted)
    }

    fn fit_measured(&self, batch: &Batch, tool_points: Option<&[f64]>) -> Result<Fit> {
        match (&self.config.task, tool_points) {
            (Some(task), Some(points)) if self.config.cost_model == CostModel::Task => {
                let data = TaskData {
                    points,
                    targets: &task.targets,
                    v: task.v,
                    alpha: task.alpha,
                    reference: self.reference.as_ref().map(|r| (r.states.as_slice(), r.points.as_slice())),
                };
                fit_task(batch, &data, self.config.ridge)
            }
            _ => fit(batch, self.config.cost_model, self.config.ridge, self.config.psd),
        }
    }

    /// The KL-bounded step from the current controller on `model` at the current epsilon.
    pub(super) fn step_from(&self, model: &LocalModel) -> Result<Solution> {
        let kl_terms = KlTerms::of(&self.controller);
        let search = EtaSearch::new(model, &self.controller, &kl_terms)?;
        solve_within_bounds(&self.config, &mut Searches::new(search), self.epsilon)
    }
}
