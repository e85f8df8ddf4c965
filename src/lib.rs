//! ilqg_rs: learn high-precision robot behaviours without a geometric model, by exploration,
//! local regression of dynamics and cost, and KL-constrained iLQG (Guérin et al. 2016, after
//! Levine & Abbeel 2014).
//!
//! The numerical core is plain Rust and returns `Result<_, CoreError>`:
//! [`regression`] fits the local model, [`lqr`] is the backward pass, [`kl`] the trajectory KL,
//! [`eta`] the search for the KL multiplier, [`learner`] the iteration state machine and
//! [`envelope`] the safety envelope every command for an arm passes.
//! `python/` (feature `python`) is the only module that knows about Python.

pub mod batch;
pub mod controller;
mod dense;
pub mod envelope;
pub mod error;
pub mod eta;
pub mod kl;
pub mod learner;
pub mod lqr;
pub mod model;
pub mod regression;
mod serialize;
mod validate;

#[cfg(feature = "python")]
mod python;

pub use batch::Batch;
pub use controller::LinearGaussian;
pub use envelope::{EnvelopeMode, SafetyEnvelope};
pub use error::{CoreError, Result};
pub use eta::{solve_eta, solve_eta_with, Solution};
pub use kl::{expected_cost, kl_divergence, state_marginals};
pub use learner::{Config, Learner, StepRule, Update};
pub use lqr::backward;
pub use model::LocalModel;
pub use regression::{fit, CostModel, Fit};

/// The paper's choice of `v` in the distance cost (Guérin et al. 2016, its Table I). The
/// Python signatures write it out (a test checks that they agree).
pub const DEFAULT_V: f64 = 0.1;
/// The paper's choice of `alpha` in the distance cost.
pub const DEFAULT_ALPHA: f64 = 1e-7;

/// The paper's distance cost `l(d) = d^2 + v log(d^2 + alpha)`.
pub fn distance_cost(d: f64, v: f64, alpha: f64) -> f64 {
    d * d + v * (d * d + alpha).ln()
}
