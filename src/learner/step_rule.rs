//! The step rules' names: how epsilon, the KL bound, adapts from one iteration to the next (the
//! rules themselves are in `rules` and `line_search`).

use serde::{Deserialize, Serialize};

use crate::error::{invalid, Result};

/// How epsilon adapts (see the parent module).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepRule {
    Paper,
    Gps,
    LineSearch,
}

impl StepRule {
    /// # Errors
    /// `Invalid` for an unknown name.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(StepRule::Paper),
            "gps" => Ok(StepRule::Gps),
            "line_search" => Ok(StepRule::LineSearch),
            other => Err(invalid("step_rule", format!("expected 'paper', 'gps' or 'line_search', got '{other}'"))),
        }
    }
    pub const fn name(self) -> &'static str {
        match self {
            StepRule::Paper => "paper",
            StepRule::Gps => "gps",
            StepRule::LineSearch => "line_search",
        }
    }
}
