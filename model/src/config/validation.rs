//! `[validation]`: the deterministic evaluation during training that keeps
//! the best checkpoint.

use super::checks::{at_least_one, check_obstacle_count};
use super::ConfigError;
use serde::{Deserialize, Serialize};

/// Deterministic evaluation during training on scenes of their own, which
/// keeps the best checkpoint by validation (Stable-Baselines3's
/// `EvalCallback`). An observer only: the training itself is the same with
/// it on or off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValidationConfig {
    /// Validate after every this many iterations (and after the last); 0 turns it off.
    pub every: usize,
    /// Episodes per validation.
    pub episodes: usize,
    /// Obstacles in the validation scenes.
    pub obstacles: usize,
    /// Base seed of the validation scenes (as `actor eval --seed`): keep it
    /// apart from the evaluation seeds of the reported tables.
    pub scene_seed: u64,
}

impl Default for ValidationConfig {
    fn default() -> Self {
        Self {
            every: 10,
            episodes: 100,
            obstacles: 7,
            scene_seed: 1000,
        }
    }
}

impl ValidationConfig {
    /// Checks every value of `[validation]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        at_least_one("validation.episodes", self.episodes)?;
        check_obstacle_count("validation.obstacles", self.obstacles)
    }
}
