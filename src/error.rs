//! The one error type of the numerical core.
//!
//! Every fallible function of the core returns `Result<_, CoreError>`; the binding layer maps
//! each variant to one Python exception class in a single place (`python/errors.rs`).

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum CoreError {
    /// An array has the wrong shape: `"states: expected (N, T+1, n) = (40, 3, 7), got (40, 2, 7)"`.
    Shape { name: String, expected: String, got: String },
    /// An input contains NaN or Inf.
    NonFinite { name: String },
    /// An argument is out of its domain (negative ridge, unknown cost model, ...).
    Invalid { name: String, message: String },
    /// A covariance given as input is not symmetric or not positive (semi-)definite.
    BadCovariance { name: String, step: Option<usize>, message: String },
    /// Fewer samples than the regression needs to be determined.
    TooFewSamples { what: String, needed: usize, got: usize },
    /// `Q_uu` of the backward pass is not positive definite at time step `step` for this `eta`.
    NotPositiveDefinite { step: usize, eta: f64 },
    /// The eta search could not meet the KL bound (no admissible eta in the search range).
    EtaSearch { message: String },
    /// A command outside the safety envelope (refused), or joint `joint`'s allowed box
    /// `allowed = (lo, hi)` is empty (`lo > hi`: the arm is farther than `max_step` from the
    /// allowed range). `value` is the command for that joint, in the task's units.
    Envelope { joint: usize, value: f64, allowed: (f64, f64) },
    /// The learner was called out of order (e.g. `tell` while candidates await evaluation).
    Protocol { message: String },
    /// A result is not finite in float64 (inputs so large that their squares overflow).
    Overflow { what: String },
    /// An allocation of `values` numbers for `name`, beyond the `limit` the core allocates at
    /// once (checked before allocating: a process that asked for it would abort).
    TooLarge { name: String, values: u128, limit: usize },
}

impl fmt::Display for CoreError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CoreError::Shape { name, expected, got } => {
                write!(f, "{name}: expected {expected}, got {got}")
            }
            CoreError::NonFinite { name } => write!(f, "{name}: contains NaN or Inf"),
            CoreError::Invalid { name, message } => write!(f, "{name}: {message}"),
            CoreError::BadCovariance { name, step, message } => match step {
                Some(t) => write!(f, "{name}[{t}]: {message}"),
                None => write!(f, "{name}: {message}"),
            },
            CoreError::TooFewSamples { what, needed, got } => {
                write!(f, "too few samples: {what} needs at least {needed} samples, got {got}")
            }
            CoreError::NotPositiveDefinite { step, eta } => write!(
                f,
                "Q_uu is not positive definite at time step {step} (eta = {eta:.3e}); \
                 increase eta or regularise the cost"
            ),
            CoreError::EtaSearch { message } => write!(f, "eta search failed: {message}"),
            CoreError::Envelope { joint, value, allowed: (lo, hi) } if lo > hi => write!(
                f,
                "safety envelope: joint {joint}: no command is allowed (limits, max_step from the \
                 current joints and max_distance from the center leave [{lo}, {hi}], empty); got {value}"
            ),
            CoreError::Envelope { joint, value, allowed: (lo, hi) } => {
                write!(f, "safety envelope: joint {joint}: command {value} outside the allowed [{lo}, {hi}]")
            }
            CoreError::Protocol { message } => write!(f, "{message}"),
            CoreError::Overflow { what } => {
                write!(f, "{what}: the result overflows float64 (NaN or Inf); the inputs are too large, rescale them")
            }
            CoreError::TooLarge { name, values, limit } => {
                write!(f, "{name}: needs {values} numbers, more than the {limit} the core allocates at once")
            }
        }
    }
}

impl std::error::Error for CoreError {}

pub type Result<T> = std::result::Result<T, CoreError>;

/// Shorthand for a shape error.
pub(crate) fn shape_error(name: &str, expected: String, got: String) -> CoreError {
    CoreError::Shape { name: name.to_string(), expected, got }
}

pub(crate) fn overflow(what: impl Into<String>) -> CoreError {
    CoreError::Overflow { what: what.into() }
}

pub(crate) fn invalid(name: &str, message: impl Into<String>) -> CoreError {
    CoreError::Invalid { name: name.to_string(), message: message.into() }
}
