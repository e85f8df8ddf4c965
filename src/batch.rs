//! A borrowed batch of sampled trajectories, as the regressions and the learner read it.
//!
//! Notation: state `x` (n), action `u` (m), horizon `T`, samples `N`.

use crate::error::{invalid, shape_error, Result};
use crate::validate::check_finite;

/// A borrowed batch of sampled trajectories, C-order flat slices:
/// `states (N, T+1, n)`, `actions (N, T, m)`, `costs (N, T+1)`, and optional weights `(N,)` of
/// the samples in the regressions (`None`: every sample weighs 1). The first `fresh` samples
/// are new, the rest reused from earlier batches (sample reuse; `fresh = N` otherwise).
#[derive(Debug, Clone, Copy)]
pub struct Batch<'a> {
    pub n_samples: usize,
    pub horizon: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    pub states: &'a [f64],
    pub actions: &'a [f64],
    pub costs: &'a [f64],
    pub weights: Option<&'a [f64]>,
    pub fresh: usize,
}

impl<'a> Batch<'a> {
    /// # Errors
    /// `Shape` when a slice length disagrees with the sizes, `NonFinite` for NaN/Inf.
    pub fn new(
        n_samples: usize,
        horizon: usize,
        state_dim: usize,
        action_dim: usize,
        states: &'a [f64],
        actions: &'a [f64],
        costs: &'a [f64],
    ) -> Result<Self> {
        let sizes = [
            ("states", states.len(), n_samples * (horizon + 1) * state_dim),
            ("actions", actions.len(), n_samples * horizon * action_dim),
            ("costs", costs.len(), n_samples * (horizon + 1)),
        ];
        for (name, got, expected) in sizes {
            if got != expected {
                return Err(shape_error(name, format!("{expected} values"), format!("{got}")));
            }
        }
        for (name, values) in [("states", states), ("actions", actions), ("costs", costs)] {
            check_finite(name, values)?;
        }
        Ok(Self { n_samples, horizon, state_dim, action_dim, states, actions, costs, weights: None, fresh: n_samples })
    }

    /// The same batch with regression weights `(N,)`: finite, `>= 0`, and positive on at least
    /// two samples (a weighted regression needs two points).
    ///
    /// # Errors
    /// `Shape` for a wrong length, `NonFinite` for NaN/Inf, `Invalid` for negative weights or
    /// fewer than two positive ones.
    pub fn with_weights(self, weights: &'a [f64]) -> Result<Self> {
        if weights.len() != self.n_samples {
            return Err(shape_error("weights", format!("(N,) = ({},)", self.n_samples), format!("{}", weights.len())));
        }
        check_finite("weights", weights)?;
        if weights.iter().any(|w| *w < 0.0) {
            return Err(invalid("weights", "expected weights >= 0"));
        }
        if weights.iter().filter(|w| **w > 0.0).count() < 2 {
            return Err(invalid("weights", "expected at least two positive weights"));
        }
        Ok(Self { weights: Some(weights), ..self })
    }

    /// Kish's effective number of samples `(sum w)^2 / sum w^2`: `N` without weights.
    pub fn effective_samples(&self) -> f64 {
        match self.weights {
            None => self.n_samples as f64,
            Some(w) => {
                let (sum, squares) = w.iter().fold((0.0, 0.0), |(s, q), v| (s + v, q + v * v));
                sum * sum / squares
            }
        }
    }

    pub fn state(&self, sample: usize, t: usize) -> &'a [f64] {
        let start = (sample * (self.horizon + 1) + t) * self.state_dim;
        &self.states[start..start + self.state_dim]
    }
    pub fn action(&self, sample: usize, t: usize) -> &'a [f64] {
        let start = (sample * self.horizon + t) * self.action_dim;
        &self.actions[start..start + self.action_dim]
    }
    pub fn cost(&self, sample: usize, t: usize) -> f64 {
        self.costs[sample * (self.horizon + 1) + t]
    }
}
