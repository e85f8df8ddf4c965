//! Sample reuse: the samples of earlier batches join each regression, weighted by how likely
//! the current controller is to have drawn them.
//!
//! A past sample `i` with states `x_it` and actions `u_it` weighs
//! `w_i = strength exp(-rho_i / (2 width^2))` with `rho_i = sum_t |u_it - (K_t x_it + k_t)|^2 / T`:
//! the squared distance of its actions from those the current controller would take at its
//! states, in action units. The regressions are then weighted least squares on the new batch
//! (weight 1) and the past samples, which is the posterior mean under the Gaussian prior those
//! past samples would give: a conjugate prior from past data whose strength falls off with the
//! distance. The width is the scale on which the dynamics and the tool point stay linear (a
//! few degrees of joint angle on the iiwa), not the exploration's: the exploration shrinks by
//! orders of magnitude near the target while the step between iterations does not, so a kernel
//! in exploration units would never reuse anything; one much wider than the linear region
//! mixes in samples whose Jacobian differs, and the learner stalls on a stale model. With the
//! weight of the past, a batch may have fewer samples than the regression has parameters
//! ([`super::Learner::batch_size`]).
//!
//! The noise-free rollouts of the line search and the secant steps are samples too, and join
//! the memory as they are evaluated ([`super::Learner::evaluate`]), as do rollouts a driver
//! hands over itself ([`super::Learner::observe`]): the rollout of the current controller
//! weighs a whole sample in the next fit, and one more sample fixes the affine model's offset.
//!
//! The learner's memory of them is here too: what it keeps (at most [`MEMORY`] batches' worth),
//! their weights under the current controller, and the size of the next batch they leave.

use serde::{Deserialize, Serialize};

use super::Learner;
use crate::batch::Batch;
use crate::controller::LinearGaussian;
use crate::error::{invalid, Result};
use crate::validate::check_finite;

/// The memory holds the samples of this many batches (of `n_samples`): older entries are
/// forgotten first (their weight has mostly fallen off by then, as the controller has moved
/// on).
pub const MEMORY: usize = 8;

/// Past weights below this fraction of the strength are left out of the regressions.
const NEGLIGIBLE: f64 = 1e-3;

/// One past batch, C-order: `states (N, T+1, n)`, `actions (N, T, m)`, `costs (N, T+1)`, and
/// the tool points `(N, T+1, P, 3)` of the "task" model (empty otherwise).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PastBatch {
    pub n_samples: usize,
    pub states: Vec<f64>,
    pub actions: Vec<f64>,
    pub costs: Vec<f64>,
    pub points: Vec<f64>,
    /// Drawn by the learner's exploration around a controller (a batch), rather than measured
    /// along its path (evaluated or observed rollouts): see [`batch_credit`].
    #[serde(default = "explored_by_default")]
    pub explored: bool,
}

/// States written before rollouts joined the memory hold batches only.
fn explored_by_default() -> bool {
    true
}

impl PastBatch {
    /// The learner's own batch (`explored`), or measured rollouts.
    pub fn of(batch: &Batch, points: Option<&[f64]>, explored: bool) -> Self {
        Self {
            n_samples: batch.n_samples,
            states: batch.states.to_vec(),
            actions: batch.actions.to_vec(),
            costs: batch.costs.to_vec(),
            points: points.map(<[f64]>::to_vec).unwrap_or_default(),
            explored,
        }
    }

    /// Checks the sizes against `(T, n, m)` and the tool points per sample (`0` without).
    pub fn check(&self, horizon: usize, n: usize, m: usize, point_width: usize) -> Result<()> {
        let sizes = [
            (self.states.len(), self.n_samples * (horizon + 1) * n),
            (self.actions.len(), self.n_samples * horizon * m),
            (self.costs.len(), self.n_samples * (horizon + 1)),
            (self.points.len(), self.n_samples * (horizon + 1) * point_width),
        ];
        if self.n_samples == 0 || sizes.iter().any(|(got, expected)| got != expected) {
            return Err(invalid("past", "a past batch's arrays do not match its sizes and the configuration"));
        }
        for values in [&self.states, &self.actions, &self.costs, &self.points] {
            check_finite("past", values)?;
        }
        Ok(())
    }
}

/// Appends `entry` to `past` unless an equal entry is kept already (a rollout told twice, e.g.
/// observed and then evaluated as the line search's baseline, is one measurement), then
/// forgets the oldest entries while more than `capacity` samples are kept (never the newest).
pub fn remember(past: &mut Vec<PastBatch>, entry: PastBatch, capacity: usize) {
    if past.contains(&entry) {
        return;
    }
    past.push(entry);
    let mut kept: usize = past.iter().map(|p| p.n_samples).sum();
    while kept > capacity && past.len() > 1 {
        kept -= past.remove(0).n_samples;
    }
}

/// Whether `past` fits the memory: at most `capacity` samples, or a single entry.
pub fn fits(past: &[PastBatch], capacity: usize) -> bool {
    past.len() <= 1 || past.iter().map(|p| p.n_samples).sum::<usize>() <= capacity
}

/// The kernel weight of every sample of `past` (in order) under `controller`.
pub fn weights(past: &[PastBatch], controller: &LinearGaussian, strength: f64, width: f64, units: &[f64]) -> Vec<f64> {
    let (horizon, n, m) = (controller.horizon(), controller.state_dim(), controller.action_dim());
    let mut mean = vec![0.0; m];
    let mut out = Vec::with_capacity(past.iter().map(|p| p.n_samples).sum());
    for batch in past {
        for i in 0..batch.n_samples {
            let mut rho = 0.0;
            for t in 0..horizon {
                let x = &batch.states[(i * (horizon + 1) + t) * n..][..n];
                let u = &batch.actions[(i * horizon + t) * m..][..m];
                // The stored controller carries no envelope: this is `K_t x + k_t`.
                controller.act_into(t, x, None, &mut mean);
                // In action units: the kernel's width is one for every action.
                rho += u
                    .iter()
                    .zip(&mean)
                    .zip(units)
                    .map(|((a, b), unit)| ((a - b) / unit) * ((a - b) / unit))
                    .sum::<f64>();
            }
            rho /= horizon as f64;
            let w = strength * (-rho / (2.0 * width * width)).exp();
            out.push(if w.is_finite() { w } else { 0.0 });
        }
    }
    out
}

/// How many samples the past's `weights` (one per kept sample, in order) spare the next batch:
/// the explored samples' whole weight, and at most one sample for all the measured rollouts
/// together. The rollouts lie along the path of the steps, not spread around the controller:
/// however many there are, near the controller they fix the model's offset and a few
/// directions, not all of them (a run held at a joint limit piles them up at one pose).
pub fn batch_credit(past: &[PastBatch], weights: &[f64]) -> f64 {
    let (mut explored, mut measured) = (0.0, 0.0);
    let mut w = weights.iter();
    for p in past {
        let total: f64 = w.by_ref().take(p.n_samples).sum();
        if p.explored {
            explored += total;
        } else {
            measured += total;
        }
    }
    explored + measured.min(1.0)
}

/// The new batch followed by the past samples that weigh more than [`NEGLIGIBLE`], as owned
/// arrays with their weights (1 for the new samples).
pub struct Merged {
    pub samples: PastBatch,
    pub weights: Vec<f64>,
}

impl Merged {
    pub fn new(batch: &Batch, points: Option<&[f64]>, past: &[PastBatch], past_weights: &[f64], strength: f64) -> Self {
        let (horizon, n, m) = (batch.horizon, batch.state_dim, batch.action_dim);
        let point_width = points.map_or(0, |p| p.len() / (batch.n_samples * (horizon + 1)));
        let mut samples = PastBatch::of(batch, points, true);
        let mut weights = vec![1.0; batch.n_samples];
        let mut w = past_weights.iter();
        for p in past {
            for i in 0..p.n_samples {
                let weight = *w.next().expect("one weight per past sample");
                if weight <= NEGLIGIBLE * strength {
                    continue;
                }
                weights.push(weight);
                samples.n_samples += 1;
                samples.states.extend_from_slice(&p.states[i * (horizon + 1) * n..][..(horizon + 1) * n]);
                samples.actions.extend_from_slice(&p.actions[i * horizon * m..][..horizon * m]);
                samples.costs.extend_from_slice(&p.costs[i * (horizon + 1)..][..horizon + 1]);
                let row = (horizon + 1) * point_width;
                samples.points.extend_from_slice(&p.points[i * row..][..row]);
            }
        }
        Self { samples, weights }
    }

    /// The merged batch, borrowed, with its weights.
    ///
    /// # Errors
    /// As [`Batch::with_weights`] (not for a valid new batch: its weights are 1).
    pub fn batch(&self, like: &Batch) -> Result<Batch<'_>> {
        let s = &self.samples;
        Batch {
            n_samples: s.n_samples,
            states: &s.states,
            actions: &s.actions,
            costs: &s.costs,
            weights: None,
            fresh: like.n_samples,
            ..*like
        }
        .with_weights(&self.weights)
    }
}

/// Reused samples' total weight within this of a whole number counts as that number (under
/// arm-like noise, 60 seeds of S and R: 1e-2 saved the first batch its known sample, 1e-6 did
/// not, and the runs needed 38 (68) and 33 (58) rollouts against 38 (71) and 34 (68)).
const WEIGHT_SLACK: f64 = 1e-2;

/// The learner's memory of past samples: what it keeps, and what they weigh in the next fit.
impl Learner {
    /// Samples the reuse memory keeps: [`MEMORY`] batches of `n_samples`.
    pub(super) fn memory_capacity(&self) -> usize {
        MEMORY * self.config.n_samples
    }

    /// Keeps `entry`, the oldest samples forgotten past the memory's capacity.
    pub(super) fn remember(&mut self, entry: PastBatch) {
        let capacity = self.memory_capacity();
        remember(&mut self.past, entry, capacity);
    }

    /// Whether past samples join the next fit.
    pub(super) fn reusing(&self) -> bool {
        self.config.reuse > 0.0 && !self.past.is_empty()
    }

    /// The weights of the kept past samples under the current controller (empty without reuse).
    pub fn reuse_weights(&self) -> Vec<f64> {
        if !self.reusing() {
            return Vec::new();
        }
        weights(&self.past, &self.controller, self.config.reuse, self.config.reuse_width, &self.config.action_units())
    }

    /// How many new samples the next batch needs: `n_samples`, less the whole part of the
    /// reused samples' total weight, but at least `min_samples`.
    pub fn batch_size(&self) -> usize {
        self.batch_size_for(&self.reuse_weights())
    }

    /// [`Learner::batch_size`] given the past samples' weights.
    pub(super) fn batch_size_for(&self, past_weights: &[f64]) -> usize {
        let n = self.config.n_samples;
        if !self.reusing() {
            return n;
        }
        // A weight a hair below a whole number is that number: the start pose's rollout, measured
        // off the commanded pose by the start's scatter (0.005 degrees per joint under arm-like
        // noise), weighs 1 - 1e-5.
        let prior = batch_credit(&self.past, past_weights) + WEIGHT_SLACK;
        // Float-to-int casts saturate; the weight is finite and >= 0.
        n.saturating_sub(prior.floor() as usize).max(self.config.min_samples).min(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `samples` rollouts of T = 1, n = m = 1, all at `value`.
    fn entry(samples: usize, value: f64, explored: bool) -> PastBatch {
        PastBatch {
            n_samples: samples,
            states: vec![value; samples * 2],
            actions: vec![value; samples],
            costs: vec![value; samples * 2],
            points: Vec::new(),
            explored,
        }
    }

    #[test]
    fn the_memory_forgets_the_oldest_entries_past_its_capacity_and_keeps_one_copy() {
        let mut past = Vec::new();
        remember(&mut past, entry(4, 0.0, true), 6);
        remember(&mut past, entry(1, 1.0, false), 6);
        remember(&mut past, entry(1, 1.0, false), 6); // the same rollout again
        assert_eq!(past.len(), 2);
        remember(&mut past, entry(1, 2.0, false), 6);
        assert_eq!(past.iter().map(|p| p.n_samples).sum::<usize>(), 6);
        // Over the capacity: the batch, oldest, goes first.
        remember(&mut past, entry(1, 3.0, false), 6);
        assert_eq!(past, vec![entry(1, 1.0, false), entry(1, 2.0, false), entry(1, 3.0, false)]);
        assert!(fits(&past, 6) && !fits(&past, 2));
        // An entry larger than the whole memory is kept alone.
        remember(&mut past, entry(9, 4.0, true), 6);
        assert_eq!(past, vec![entry(9, 4.0, true)]);
        assert!(fits(&past, 6));
    }

    #[test]
    fn measured_rollouts_spare_the_batch_one_sample_at_most() {
        let past = vec![entry(3, 0.0, true), entry(1, 1.0, false), entry(1, 2.0, false), entry(1, 3.0, false)];
        // Explored samples count whole; the three rollouts' 2.4 counts as 1.
        let credit = batch_credit(&past, &[0.5, 1.0, 0.25, 0.9, 0.8, 0.7]);
        assert!((credit - 2.75).abs() < 1e-15, "{credit}");
        assert!((batch_credit(&past, &[0.0, 0.0, 0.0, 0.3, 0.1, 0.2]) - 0.6).abs() < 1e-15);
    }

    #[test]
    fn a_state_written_before_rollouts_joined_the_memory_holds_batches() {
        let json = r#"{"n_samples": 1, "states": [0.0, 0.0], "actions": [0.0], "costs": [0.0, 0.0], "points": []}"#;
        let read: PastBatch = serde_json::from_str(json).unwrap();
        assert!(read.explored);
    }
}
