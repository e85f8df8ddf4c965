//! The line search: from each batch, candidates for several epsilons on the batch's model,
//! each run once noise-free by the driver; the best one that beats the current controller's
//! noise-free score by more than `margin` is kept (see the `LineSearch` rule in the parent
//! module). An evaluation is decided in steps of one job each: the acceptance and the next
//! epsilon ([`Learner::accept`]), the reference rollout the "task" model keeps
//! ([`Learner::kept_reference`]), the exploration's reset after an accepted step
//! ([`Learner::reset_exploration`]), the evaluated rollouts kept for reuse
//! ([`Learner::evaluated_samples`]) and the secant steps that may follow
//! ([`Learner::secant_continuation`]; their rules in `secant`).

use serde::{Deserialize, Serialize};

use super::bounded::{solve_within_bounds, Searches};
use super::config::StepRule;
use super::reuse::PastBatch;
use super::secant::{self, NextSecant, SecantModel};
use super::task::Reference;
use super::{exploration, objective, Learner, Update};
use crate::batch::Batch;
use crate::controller::LinearGaussian;
use crate::error::{invalid, shape_error, CoreError, Result};
use crate::eta::EtaSearch;
use crate::lqr::KlTerms;
use crate::model::LocalModel;
use crate::validate::{check_finite, check_result};

#[cfg(doc)]
use super::secant::SECANT_SHRINK;

/// With noisy measurements (the current controller measured afresh each iteration), the factor
/// by which an accepted step shrinks epsilon at most, and by which a rejection shrinks it
/// (instead of 1/256). Measured on the iiwa under arm-like noise: the scalar-cost model reaches
/// 0.1 mm in 79 of 80 runs instead of 75, all but that one confirmed; 1/2 is worse; the task
/// model's own candidates never shrink it more than this.
pub const NOISY_SHRINK: f64 = 0.25;

/// One candidate of the line search.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Candidate {
    pub(super) controller: LinearGaussian,
    pub(super) epsilon: f64,
    pub(super) eta: f64,
    pub(super) kl: f64,
}

/// Line search candidates awaiting their noise-free evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Pending {
    /// Whether the first controller to evaluate is the current one (its cost is not known yet).
    pub(super) with_baseline: bool,
    pub(super) candidates: Vec<Candidate>,
    pub(super) batch_cost: f64,
    pub(super) batch_size: usize,
    pub(super) cost_r2: Vec<f64>,
    /// The "task" model: the tool points' noise about the batch's position regression at the
    /// final step (mm per coordinate; 0 for the other models), the floor of the exploration.
    #[serde(default)]
    pub(super) point_noise: f64,
    /// The states' noise about the batch's dynamics regression at the final step (per
    /// coordinate), the floor of the scalar-cost models' exploration.
    #[serde(default)]
    pub(super) state_noise: f64,
    /// The "task" model: the fitted motion of the final tool points per unit of exploration
    /// ([`exploration::tool_gain`]; 0: unknown), for the floor of its exploration reset.
    #[serde(default)]
    pub(super) tool_gain: f64,
    /// The "task" model with secant steps: the model these candidates were solved on, which an
    /// accepted one corrects along its move for the next, secant, step.
    #[serde(default)]
    pub(super) secant_model: Option<SecantModel>,
    /// The secant steps in a row before these candidates that fell short: rejected, or
    /// shrinking the distance by less than [`SECANT_SHRINK`].
    #[serde(default)]
    pub(super) secant_shortfalls: usize,
}

impl Pending {
    /// A secant step: candidates without a batch (a batch has at least 2 samples).
    pub(super) fn is_secant_step(&self) -> bool {
        self.batch_size == 0
    }
}

/// The noise-free scores of an evaluation: the current controller's and the candidates' that
/// were evaluated, in order.
struct Scores {
    baseline: f64,
    evaluated: Vec<f64>,
}

/// What the acceptance decided.
struct Verdict {
    /// The kept candidate's row among the evaluated candidates, if one is kept.
    best: Option<usize>,
    accepted: bool,
    eta: f64,
    kl: f64,
    /// The noise-free score of the controller kept.
    kept_cost: f64,
    message: String,
    /// An accepted move: the controller of the rollout it starts from.
    moved_from: Option<LinearGaussian>,
}

impl Verdict {
    /// The row of the evaluated costs whose controller is kept, if it was evaluated now.
    fn kept_row(&self, pending: &Pending) -> Option<usize> {
        match self.best {
            Some(i) => Some(i + pending.with_baseline as usize),
            None => pending.with_baseline.then_some(0),
        }
    }
}

impl Learner {
    pub(super) fn tell_line_search(
        &mut self,
        batch: &Batch,
        tool_points: Option<&[f64]>,
        past_weights: &[f64],
    ) -> Result<Update> {
        let batch_cost = objective::mean_cost(batch, &self.config.cost_weights())?;
        let fitted = self.fit(batch, tool_points, past_weights)?;
        let mut epsilons = Vec::with_capacity(self.config.search_factors.len() + 1);
        if self.epsilon < self.config.epsilon_ini && self.config.search_grow > 1.0 {
            epsilons.push((self.config.search_grow * self.epsilon).min(self.config.epsilon_ini));
        }
        epsilons.extend(self.config.search_factors.iter().map(|f| f * self.epsilon));
        let candidates = self.solve_candidates(&fitted.model, epsilons)?;
        let secant_model = (self.config.secant && self.config.task_model().is_some())
            .then(|| SecantModel { model: fitted.model.clone(), jacobians: fitted.point_jacobians.clone() });
        let pending = Pending {
            with_baseline: self.baseline_cost.is_none(),
            candidates,
            batch_cost,
            batch_size: batch.n_samples,
            cost_r2: fitted.cost_r2.clone(),
            point_noise: fitted.point_noise.last().copied().unwrap_or(0.0),
            state_noise: fitted.state_noise.last().copied().unwrap_or(0.0),
            tool_gain: fitted
                .point_jacobians
                .last()
                .map_or(0.0, |jacobian| exploration::tool_gain(&fitted.model, jacobian, &self.config.action_units())),
            secant_model,
            secant_shortfalls: 0,
        };
        let update = Update {
            iteration: self.iteration + 1,
            step_rule: StepRule::LineSearch,
            accepted: None,
            epsilon: self.epsilon,
            next_epsilon: self.epsilon,
            eta: self.eta.unwrap_or(0.0),
            kl: 0.0,
            batch_cost,
            noise_free_cost: None,
            rollouts: batch.n_samples,
            candidate_epsilons: pending.candidates.iter().map(|c| c.epsilon).collect(),
            candidate_costs: Vec::new(),
            selected: None,
            cost_r2: fitted.cost_r2,
            message: format!("{} candidates to evaluate", pending.candidates.len() + pending.with_baseline as usize),
            failure: None,
        };
        self.pending = Some(pending);
        Ok(update)
    }

    /// The line search's candidates on `model` from the current controller, one per epsilon
    /// (where the bound is inactive several epsilons give the same controller: one kept).
    ///
    /// # Errors
    /// The first epsilon's error when none gives a candidate.
    pub(super) fn solve_candidates(&self, model: &LocalModel, epsilons: Vec<f64>) -> Result<Vec<Candidate>> {
        let mut candidates: Vec<Candidate> = Vec::with_capacity(epsilons.len());
        let mut first_error = None;
        // One model and one old controller for every candidate: their searches share their work.
        let kl_terms = KlTerms::of(&self.controller);
        let mut searches = Searches::new(EtaSearch::new(model, &self.controller, &kl_terms)?);
        for epsilon in epsilons {
            match solve_within_bounds(&self.config, &mut searches, epsilon) {
                Ok(sol) if candidates.iter().any(|c| c.eta == sol.eta) => {}
                Ok(sol) => candidates.push(Candidate { controller: sol.controller, epsilon, eta: sol.eta, kl: sol.kl }),
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        if candidates.is_empty() {
            return Err(first_error.expect("no candidate means an error was recorded"));
        }
        Ok(candidates)
    }

    /// Takes the noise-free costs `(C', T+1)` of the first `C'` of [`Learner::candidates`] (a
    /// driver may stop early, e.g. once one reaches the goal) and completes the iteration.
    ///
    /// `rollouts`: the evaluated rollouts' states `(C', T+1, n)` and tool points
    /// `(C', T+1, P, 3)`, required by the "task" model (the kept one anchors the next fit).
    ///
    /// # Errors
    /// `Protocol` when nothing awaits evaluation, `Shape` for a wrong number of costs,
    /// `NonFinite` for NaN/Inf.
    pub fn evaluate(&mut self, costs: &[f64], count: usize, rollouts: Option<(&[f64], &[f64])>) -> Result<Update> {
        let Some(pending) = self.pending.take() else {
            return Err(CoreError::Protocol {
                message: "evaluate: no candidates await evaluation (call tell first)".into(),
            });
        };
        if let Err(e) = self.check_evaluation(&pending, costs, count, rollouts) {
            self.pending = Some(pending);
            return Err(e);
        }
        // Before the step: their commands are those of the controllers evaluated.
        let samples = self.evaluated_samples(&pending, costs, count, rollouts);
        let scores = self.scores(&pending, costs);
        let epsilon_before = self.epsilon;
        let verdict = self.accept(&pending, &scores);
        let kept_row = verdict.kept_row(&pending);
        let kept = self.kept_reference(kept_row, rollouts);
        if verdict.accepted {
            self.reset_exploration(&pending, kept.as_ref())?;
        }
        let next_secant = self.secant_continuation(&pending, kept.as_ref(), verdict.moved_from.as_ref(), rollouts);
        if let Some(reference) = kept {
            self.reference = Some(reference);
        }
        self.baseline_cost = Some(verdict.kept_cost);
        for sample in samples {
            self.remember(sample);
        }
        // A secant step belongs to the iteration of the batch before it.
        if !pending.is_secant_step() {
            self.iteration += 1;
        }
        self.rollouts += pending.batch_size + count;
        if let Some(next) = next_secant {
            self.queue_secant_step(&pending, next);
        }
        Ok(Update {
            iteration: self.iteration,
            step_rule: StepRule::LineSearch,
            accepted: Some(verdict.accepted),
            epsilon: verdict.best.map_or(epsilon_before, |i| pending.candidates[i].epsilon),
            next_epsilon: self.epsilon,
            eta: verdict.eta,
            kl: verdict.kl,
            batch_cost: pending.batch_cost,
            noise_free_cost: Some(verdict.kept_cost),
            rollouts: pending.batch_size + count,
            candidate_epsilons: pending.candidates.iter().map(|c| c.epsilon).collect(),
            candidate_costs: scores.evaluated,
            selected: kept_row,
            cost_r2: pending.cost_r2,
            message: verdict.message,
            failure: None,
        })
    }

    /// The scores of the evaluated rollouts `(count, T+1)`: the current controller's (measured
    /// now, or kept) and the candidates'.
    fn scores(&self, pending: &Pending, costs: &[f64]) -> Scores {
        let width = self.config.horizon + 1;
        let weights = self.config.cost_weights();
        let totals: Vec<f64> = costs.chunks(width).map(|row| self.config.score.of(row, &weights)).collect();
        if pending.with_baseline {
            Scores { baseline: totals[0], evaluated: totals[1..].to_vec() }
        } else {
            Scores { baseline: self.baseline_cost.expect("baseline known when not evaluated"), evaluated: totals }
        }
    }

    /// The line search's acceptance: keeps the best candidate that beats the current
    /// controller's score by more than `margin` (its controller, epsilon and eta), or keeps the
    /// controller and shrinks epsilon (not after a secant step, which says nothing of the step
    /// size).
    fn accept(&mut self, pending: &Pending, scores: &Scores) -> Verdict {
        let baseline = scores.baseline;
        let best = scores
            .evaluated
            .iter()
            .enumerate()
            .filter(|(_, &cost)| cost < baseline - self.config.margin)
            .min_by(|a, b| a.1.total_cmp(b.1));
        let epsilon_before = self.epsilon;
        // The controller of the rollout an accepted move starts from.
        let mut moved_from = None;
        // After the first iteration the baseline is unknown only when it was measured afresh
        // because the measurements are noisy (remeasure_baseline): the candidates' ranking is
        // then partly the noise's.
        let remeasured = pending.with_baseline && self.iteration > 0;
        let (accepted, eta, kl, kept_cost, message) = match best {
            Some((i, &cost)) => {
                let chosen = pending.candidates[i].clone();
                moved_from = Some(std::mem::replace(&mut self.controller, chosen.controller));
                self.epsilon = chosen.epsilon;
                if remeasured {
                    // Noisy scores often rank a small step first by chance: the bound shrinks
                    // by at most NOISY_SHRINK per accepted step.
                    self.epsilon = self.epsilon.max(NOISY_SHRINK * epsilon_before);
                }
                let what = if pending.is_secant_step() { "secant step" } else { "accepted" };
                let message =
                    format!("{what} epsilon {:.3e}: noise-free score {baseline:.6e} -> {cost:.6e}", chosen.epsilon);
                (true, chosen.eta, chosen.kl, cost, message)
            }
            None if pending.is_secant_step() => {
                // The corrected model misled the step: it says nothing of the step size.
                let message =
                    format!("secant step rejected (noise-free score {baseline:.6e} not beaten): a batch next");
                (false, self.eta.unwrap_or(0.0), 0.0, baseline, message)
            }
            None => {
                // Below the KL's rounding noise a smaller bound changes nothing. With noisy
                // scores a rejection is weak evidence against the step size: NOISY_SHRINK.
                let shrink = if remeasured { NOISY_SHRINK } else { 1.0 / 256.0 };
                self.epsilon = (self.epsilon * shrink).max(crate::eta::KL_NOISE);
                let message = format!(
                    "no candidate beats the noise-free score {baseline:.6e}: epsilon {epsilon_before:.3e} -> {:.3e}",
                    self.epsilon
                );
                (false, self.eta.unwrap_or(0.0), 0.0, baseline, message)
            }
        };
        if accepted {
            self.eta = Some(eta);
        }
        Verdict { best: best.map(|(i, _)| i), accepted, eta, kl, kept_cost, message, moved_from }
    }

    /// The "task" model's new reference: the noise-free rollout of the kept controller, when it
    /// was evaluated now (row `kept_row` of `rollouts`).
    fn kept_reference(&self, kept_row: Option<usize>, rollouts: Option<(&[f64], &[f64])>) -> Option<Reference> {
        match (self.config.task_model(), kept_row, rollouts) {
            (Some(task), Some(row), Some((states, points))) => {
                Some(Reference::row(&self.config, task, row, states, points))
            }
            _ => None,
        }
    }

    /// The exploration after an accepted step: the "task" model's reset (from the kept
    /// reference), the scalar-cost models' floor above the states' noise.
    ///
    /// # Errors
    /// From building the controller (never for finite inputs).
    fn reset_exploration(&mut self, pending: &Pending, kept: Option<&Reference>) -> Result<()> {
        match (self.config.task_model(), kept) {
            (Some(task), Some(reference)) => {
                let reset = exploration::reset_for_task(
                    &self.config,
                    task,
                    reference,
                    pending.point_noise,
                    pending.tool_gain,
                    &self.controller,
                )?;
                if let Some(reset) = reset {
                    self.controller = reset;
                }
            }
            (Some(_), None) => {}
            (None, _) => {
                if let Some(floored) = exploration::floor_for_noise(&self.controller, pending.state_noise)? {
                    self.controller = floored;
                }
            }
        }
        Ok(())
    }

    /// The next secant step after this evaluation ("task" model with secant steps), if any: on
    /// the model of `pending` corrected along the accepted move (from the rollout of
    /// `moved_from` to the `kept` reference), or along a rejected secant step's. Call it after
    /// the exploration's reset and before the kept reference replaces the current one.
    fn secant_continuation(
        &self,
        pending: &Pending,
        kept: Option<&Reference>,
        moved_from: Option<&LinearGaussian>,
        rollouts: Option<(&[f64], &[f64])>,
    ) -> Option<NextSecant> {
        let (task, source, (states, points)) = (self.config.task_model()?, pending.secant_model.as_ref()?, rollouts?);
        // The shortfalls in a row before a secant step; none for a batch's candidates.
        let prior = pending.is_secant_step().then_some(pending.secant_shortfalls);
        match kept {
            Some(reference) => {
                let before_controller = moved_from?;
                // The move starts at the current controller's rollout: measured now, or kept.
                let measured_now;
                let previous = if pending.with_baseline {
                    measured_now = Reference::row(&self.config, task, 0, states, points);
                    &measured_now
                } else {
                    self.reference.as_ref()?
                };
                let (from, to) = ((previous, before_controller), (reference, &self.controller));
                secant::after_move(&self.config, task, source, prior, from, to, self.epsilon)
            }
            None => {
                let (shortfalls, current) = (prior?, self.reference.as_ref()?);
                let rejected = Reference::row(&self.config, task, 0, states, points);
                let tried = (&rejected, &pending.candidates[0].controller);
                let from = (current, &self.controller);
                secant::after_rejection(&self.config, task, source, shortfalls, from, tried, self.epsilon)
            }
        }
    }

    /// Leaves the next secant step's single candidate pending (a model that yields none leaves
    /// the next iteration to a batch).
    fn queue_secant_step(&mut self, pending: &Pending, next: NextSecant) {
        if let Ok(candidates) = self.solve_candidates(&next.model.model, vec![next.epsilon]) {
            self.pending = Some(Pending {
                with_baseline: false,
                candidates,
                batch_cost: pending.batch_cost,
                batch_size: 0,
                cost_r2: Vec::new(),
                point_noise: pending.point_noise,
                state_noise: pending.state_noise,
                tool_gain: pending.tool_gain,
                secant_model: Some(next.model),
                secant_shortfalls: next.shortfalls,
            });
        }
    }

    /// Whether the first `count` noise-free costs `(count, T+1)` suffice: all candidates are
    /// evaluated, or the score rose after an improvement. Along decreasing epsilons the score
    /// is unimodal in practice, so the remaining, smaller steps would not be chosen.
    pub fn evaluation_complete(&self, costs: &[f64], count: usize) -> Result<bool> {
        let Some(pending) = &self.pending else {
            return Err(CoreError::Protocol { message: "evaluation_complete: no candidates await evaluation".into() });
        };
        let width = self.config.horizon + 1;
        let weights = self.config.cost_weights();
        let total = pending.candidates.len() + pending.with_baseline as usize;
        if costs.len() != count * width || count > total {
            return Err(shape_error(
                "costs",
                format!("(C, T+1) with C <= {total}, T+1 = {width}"),
                format!("{} values for C = {count}", costs.len()),
            ));
        }
        check_finite("costs", costs)?;
        check_result("costs", costs.chunks(width).map(|row| self.config.score.of(row, &weights)))?;
        if count == total {
            return Ok(true);
        }
        let scores: Vec<f64> = costs.chunks(width).map(|row| self.config.score.of(row, &weights)).collect();
        let (baseline, evaluated) = match (pending.with_baseline, self.baseline_cost) {
            (true, _) if scores.is_empty() => return Ok(false),
            (true, _) => (scores[0], &scores[1..]),
            (false, Some(b)) => (b, &scores[..]),
            (false, None) => return Ok(false),
        };
        Ok(match evaluated {
            [.., before, last] => *before < baseline - self.config.margin && last >= before,
            _ => false,
        })
    }

    fn check_evaluation(
        &self,
        pending: &Pending,
        costs: &[f64],
        count: usize,
        rollouts: Option<(&[f64], &[f64])>,
    ) -> Result<()> {
        let width = self.config.horizon + 1;
        let weights = self.config.cost_weights();
        let total = pending.candidates.len() + pending.with_baseline as usize;
        let needed = 1 + pending.with_baseline as usize;
        if count < needed.min(total) || count > total || costs.len() != count * width {
            let expected = format!("(C, T+1) with {needed} <= C <= {total}, T+1 = {width}");
            return Err(shape_error("costs", expected, format!("{} values for C = {count}", costs.len())));
        }
        check_finite("costs", costs)?;
        check_result("costs", costs.chunks(width).map(|row| self.config.score.of(row, &weights)))?;
        if let Some(task) = self.config.task_model() {
            let Some((states, points)) = rollouts else {
                return Err(invalid(
                    "states",
                    "cost_model='task' needs the evaluated rollouts' states and tool points",
                ));
            };
            let n = self.state_dim();
            if states.len() != count * width * n {
                return Err(shape_error(
                    "states",
                    format!("(C, T+1, n) = ({count}, {width}, {n})"),
                    format!("{} values", states.len()),
                ));
            }
            if points.len() != count * width * task.targets.len() {
                let p = task.targets.len() / 3;
                return Err(shape_error(
                    "tool_points",
                    format!("(C, T+1, P, 3) = ({count}, {width}, {p}, 3)"),
                    format!("{} values", points.len()),
                ));
            }
            check_finite("states", states)?;
            check_finite("tool_points", points)?;
        }
        Ok(())
    }

    /// The evaluated rollouts `0..count` (of `evaluate`'s `rollouts`) as samples for the reuse
    /// memory, their actions the mean commands of the controllers that ran them; none when
    /// reuse is off or the model keeps no states (the scalar-cost models' evaluations).
    pub(super) fn evaluated_samples(
        &self,
        pending: &Pending,
        costs: &[f64],
        count: usize,
        rollouts: Option<(&[f64], &[f64])>,
    ) -> Vec<PastBatch> {
        let (Some(task), Some((states, points)), true) = (self.config.task_model(), rollouts, self.config.reuse > 0.0)
        else {
            return Vec::new();
        };
        let (n, m, horizon) = (self.state_dim(), self.action_dim(), self.config.horizon);
        let (sn, pn) = ((horizon + 1) * n, (horizon + 1) * task.targets.len());
        let baseline = pending.with_baseline.then_some(&self.controller);
        let controllers = baseline.into_iter().chain(pending.candidates.iter().map(|c| &c.controller));
        let mut samples = Vec::with_capacity(count);
        for (r, controller) in controllers.take(count).enumerate() {
            let rollout_states = &states[r * sn..(r + 1) * sn];
            let commands = self.enveloped(controller);
            let mut actions = vec![0.0; horizon * m];
            let commanded = (0..horizon).try_for_each(|t| {
                commands.act(t, &rollout_states[t * n..(t + 1) * n], None, &mut actions[t * m..(t + 1) * m]).map(|_| ())
            });
            // A command the envelope refuses was never run: no sample.
            if commanded.is_ok() {
                samples.push(PastBatch {
                    n_samples: 1,
                    states: rollout_states.to_vec(),
                    actions,
                    costs: costs[r * (horizon + 1)..(r + 1) * (horizon + 1)].to_vec(),
                    points: points[r * pn..(r + 1) * pn].to_vec(),
                    explored: false,
                });
            }
        }
        samples
    }
}
