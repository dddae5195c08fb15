//! `[world]`: map, robot, target, obstacles and episode limits (SPEC
//! sections 1-4).

use super::checks::{check_obstacle_count, inside_map, invalid, non_negative, positive};
use super::ConfigError;
use serde::{Deserialize, Serialize};
use shm_types::MAX_OBSTACLES;

/// The world: map, robot, target, obstacles and episode limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Physics steps per second; one step is `1 / physics_hz` seconds.
    pub physics_hz: f32,
    /// Physics steps per decision (beyond the paper, whose policy acts on
    /// every step: 1). The action holds for that many steps and their rewards
    /// sum, so that `ppo.gamma` discounts per decision and its horizon spans
    /// `action_repeat` times as much of an episode.
    pub action_repeat: u32,
    /// Physics steps after which an episode is truncated.
    pub max_steps: u32,
    /// Side of the square plane, metres (drawing only; the limit below ends episodes).
    pub map_size: f32,
    /// The robot leaves the map when `|x| >= map_limit` or `|y| >= map_limit`.
    pub map_limit: f32,
    /// Wheel radius `r`, metres.
    pub wheel_radius: f32,
    /// Wheel separation, metres.
    pub track: f32,
    /// Robot collision radius, metres.
    pub robot_radius: f32,
    /// Wheel angular speed is `(a + 1) * wheel_speed_scale` rad/s for `a` in `[-1, 1]`.
    pub wheel_speed_scale: f32,
    /// Spawn x, metres.
    pub spawn_x: f32,
    /// Spawn y is drawn from `U(-spawn_y_range, spawn_y_range)`.
    pub spawn_y_range: f32,
    /// Target centre x, metres.
    pub target_x: f32,
    /// Target y is drawn from `U(-target_y_range, target_y_range)`.
    pub target_y_range: f32,
    /// Target radius, metres; the target is reached when the robot's centre is
    /// closer than `target_radius + robot_radius`.
    pub target_radius: f32,
    /// Number of obstacles, 1 to [`MAX_OBSTACLES`].
    pub obstacles: usize,
    /// Obstacle radius, metres; a collision is the robot's centre closer than
    /// `obstacle_radius + robot_radius` to an obstacle's centre.
    pub obstacle_radius: f32,
    /// Obstacle centres are drawn from `U([-obstacle_range, obstacle_range]^2)`.
    pub obstacle_range: f32,
    /// Mixed-size training (beyond the paper): `[min, max]` draws each
    /// episode's obstacle count uniformly from `min..=max` (from the episode
    /// seed); empty, every episode has `obstacles`.
    pub mixed_obstacles: Vec<usize>,
}

impl WorldConfig {
    /// The largest obstacle count an episode can have.
    pub fn max_obstacles(&self) -> usize {
        match self.mixed_obstacles[..] {
            [_, hi] => hi,
            _ => self.obstacles,
        }
    }

    /// The obstacle count of the episode seeded `seed`.
    pub fn obstacles_of_episode(&self, seed: u64) -> usize {
        match self.mixed_obstacles[..] {
            [lo, hi] => lo + (crate::seed::derive(seed, &[0x0B5]) % (hi - lo + 1) as u64) as usize,
            _ => self.obstacles,
        }
    }
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            physics_hz: 240.0,
            action_repeat: 1,
            max_steps: 2000,
            map_size: 4.5,
            map_limit: 2.2,
            wheel_radius: 0.033,
            track: 0.16,
            robot_radius: 0.10,
            wheel_speed_scale: 16.25,
            spawn_x: -1.7,
            spawn_y_range: 1.7,
            target_x: 1.7,
            target_y_range: 1.7,
            target_radius: 0.05,
            obstacles: 7,
            obstacle_radius: 0.17,
            obstacle_range: 1.3,
            mixed_obstacles: Vec::new(),
        }
    }
}

impl WorldConfig {
    /// One physics step, seconds.
    pub fn dt(&self) -> f32 {
        1.0 / self.physics_hz
    }

    /// Centre distance below which the robot has reached the target.
    pub fn reach_distance(&self) -> f32 {
        self.target_radius + self.robot_radius
    }

    /// Centre distance below which the robot collides with an obstacle.
    pub fn collision_distance(&self) -> f32 {
        self.obstacle_radius + self.robot_radius
    }

    /// Top linear speed, m/s: both wheels at full speed.
    pub fn max_speed(&self) -> f32 {
        2.0 * self.wheel_speed_scale * self.wheel_radius
    }
}

impl WorldConfig {
    /// Checks every value of `[world]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("world.physics_hz", self.physics_hz)?;
        if self.action_repeat == 0 {
            return invalid("world.action_repeat", "must be at least 1, got 0");
        }
        if self.max_steps == 0 {
            return invalid("world.max_steps", "must be at least 1, got 0");
        }
        positive("world.map_size", self.map_size)?;
        positive("world.map_limit", self.map_limit)?;
        positive("world.wheel_radius", self.wheel_radius)?;
        positive("world.track", self.track)?;
        positive("world.robot_radius", self.robot_radius)?;
        positive("world.wheel_speed_scale", self.wheel_speed_scale)?;
        non_negative("world.spawn_y_range", self.spawn_y_range)?;
        non_negative("world.target_y_range", self.target_y_range)?;
        positive("world.target_radius", self.target_radius)?;
        positive("world.obstacle_radius", self.obstacle_radius)?;
        non_negative("world.obstacle_range", self.obstacle_range)?;
        check_obstacle_count("world.obstacles", self.obstacles)?;
        match self.mixed_obstacles[..] {
            [] => {}
            [lo, hi] if lo >= 1 && lo <= hi && hi <= MAX_OBSTACLES => {}
            _ => {
                return invalid(
                    "world.mixed_obstacles",
                    format!(
                        "must be empty or [min, max] with 1 <= min <= max <= {MAX_OBSTACLES}, got {:?}",
                        self.mixed_obstacles
                    ),
                )
            }
        }
        inside_map("world.spawn_x", self.spawn_x, self.map_limit)?;
        inside_map("world.spawn_y_range", self.spawn_y_range, self.map_limit)?;
        inside_map("world.target_x", self.target_x, self.map_limit)?;
        inside_map("world.target_y_range", self.target_y_range, self.map_limit)
    }
}
