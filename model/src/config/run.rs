//! `[run]`: what identifies and paces a run.

use super::checks::at_least_one;
use super::ConfigError;
use serde::{Deserialize, Serialize};

/// What identifies and paces a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// The run's seed: environments, sampling and minibatch order derive from it.
    pub seed: u64,
    /// Write a checkpoint every this many iterations (and after the last).
    pub checkpoint_every: usize,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            checkpoint_every: 1,
        }
    }
}

impl RunConfig {
    /// Checks every value of `[run]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        at_least_one("run.checkpoint_every", self.checkpoint_every)
    }
}
