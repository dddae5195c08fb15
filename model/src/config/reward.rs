//! `[reward]`: the per-step reward (SPEC section 5).

use super::checks::{finite, non_negative};
use super::ConfigError;
use serde::{Deserialize, Serialize};

/// The per-step reward of SPEC section 5.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Target guiding coefficient `c_d`.
    pub target_coef: f32,
    /// Avoiding coefficient `kappa`: the factor on `c_d` when moving away.
    pub avoiding_coef: f32,
    /// Time penalty `p`, added every step.
    pub time_penalty: f32,
    /// Reward that replaces the step's on leaving the map.
    pub out_of_map: f32,
    /// Reward that replaces the step's on reaching the target.
    pub reached: f32,
    /// Collision penalty `p_c`, per obstacle in collision range.
    pub collision_penalty: f32,
    /// Obstacle guiding coefficient `c_do`.
    pub obstacle_coef: f32,
    /// Obstacle penalty range `rho`, metres (centre distance).
    pub obstacle_range: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            target_coef: 20.0,
            avoiding_coef: 0.0,
            time_penalty: -0.01,
            out_of_map: -10.0,
            reached: 50.0,
            collision_penalty: -0.2,
            obstacle_coef: -40.0,
            obstacle_range: 0.6,
        }
    }
}

impl RewardConfig {
    /// Checks every value of `[reward]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        finite("reward.target_coef", self.target_coef)?;
        finite("reward.avoiding_coef", self.avoiding_coef)?;
        finite("reward.time_penalty", self.time_penalty)?;
        finite("reward.out_of_map", self.out_of_map)?;
        finite("reward.reached", self.reached)?;
        finite("reward.collision_penalty", self.collision_penalty)?;
        finite("reward.obstacle_coef", self.obstacle_coef)?;
        non_negative("reward.obstacle_range", self.obstacle_range)
    }
}
