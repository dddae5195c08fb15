//! The run configuration: every number of SPEC.md in one place, with the
//! SPEC's value as its default.
//!
//! A config file is TOML. Loading rejects unknown keys (a typo must not
//! silently fall back to a default) and validates every value, naming the
//! offending field in the error.

use std::path::Path;

pub use model::{Activation, ModelConfig, ModelKind};
use serde::{Deserialize, Serialize};
use shm_types::MAX_OBSTACLES;

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The TOML is malformed, has an unknown key or a value of the wrong type.
    #[error("invalid config {path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// toml's message, which names the key and the line.
        message: String,
    },
    /// A value is outside its allowed range.
    #[error("invalid config: `{field}` {problem}")]
    Invalid {
        /// The dotted path of the field, e.g. `world.obstacle_radius`.
        field: &'static str,
        /// What is wrong with it.
        problem: String,
    },
}

/// The whole configuration of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The world and its episodes (SPEC sections 1-4).
    pub world: WorldConfig,
    /// The reward (SPEC section 5).
    pub reward: RewardConfig,
    /// The fuzzy attention (SPEC section 6).
    pub fam: FamConfig,
    /// The artificial potential field baseline (SPEC section 10).
    pub apf: ApfConfig,
    /// The policy network (SPEC section 7).
    pub model: ModelConfig,
    /// PPO (SPEC section 8).
    pub ppo: PpoConfig,
    /// The run: seed and bookkeeping.
    pub run: RunConfig,
    /// Validation during training (not the paper's: off by default).
    pub validation: ValidationConfig,
}

/// PPO with Stable-Baselines3 semantics (SPEC section 8, paper Table 4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Environments collected in parallel.
    pub n_envs: usize,
    /// Steps per environment per iteration.
    pub n_steps: usize,
    /// Transitions per minibatch.
    pub minibatch_size: usize,
    /// Passes over the iteration's transitions, at most.
    pub epochs: usize,
    /// Target KL; the epochs stop once approx KL exceeds `kl_stop_factor * target_kl`.
    pub target_kl: f32,
    /// Factor on `target_kl` for the early stop (SB3: 1.5).
    pub kl_stop_factor: f32,
    /// Adam learning rate.
    pub learning_rate: f32,
    /// Anneal the learning rate linearly to 0 over the iterations (CleanRL's
    /// `anneal_lr`; not the paper's: SB3's default, a constant rate).
    pub anneal_lr: bool,
    /// Adam epsilon.
    pub adam_eps: f32,
    /// Discount.
    pub gamma: f32,
    /// GAE lambda.
    pub gae_lambda: f32,
    /// Clip range of the probability ratio.
    pub clip_range: f32,
    /// Value-loss coefficient.
    pub vf_coef: f32,
    /// Entropy coefficient.
    pub ent_coef: f32,
    /// Action-bound loss coefficient (not the paper's: 0). Adds
    /// `bound_coef * mean(sum_k relu(|mean_k| - 1)^2)`, rl_games' bounds
    /// loss, which keeps the Gaussian's mean inside the action bounds where
    /// the deterministic policy (the mean, clipped) acts like the trained one.
    pub bound_coef: f32,
    /// Steps one Gaussian noise draw is held for in the rollout (not the
    /// paper's: 1, a fresh draw every step). At 240 Hz independent noise
    /// averages out within a few steps; held noise moves the trajectory, as
    /// SB3's gSDE with `sde_sample_freq` does. Each step's log-prob is still
    /// that of its own Gaussian, and a new episode draws afresh.
    pub noise_repeat: usize,
    /// Global gradient-norm clip.
    pub max_grad_norm: f32,
    /// Iterations of collect-then-update.
    pub iterations: usize,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            n_envs: 4,
            n_steps: 20480,
            minibatch_size: 2048,
            epochs: 40,
            target_kl: 0.005,
            kl_stop_factor: 1.5,
            learning_rate: 3e-4,
            anneal_lr: false,
            adam_eps: 1e-5,
            gamma: 0.99,
            gae_lambda: 0.97,
            clip_range: 0.2,
            vf_coef: 0.5,
            ent_coef: 0.0,
            bound_coef: 0.0,
            noise_repeat: 1,
            max_grad_norm: 0.5,
            iterations: 300,
        }
    }
}

impl PpoConfig {
    /// Transitions per iteration.
    pub fn batch_size(&self) -> usize {
        self.n_envs * self.n_steps
    }
}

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

/// The world: map, robot, target, obstacles and episode limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Physics steps per second; one step is `1 / physics_hz` seconds and the
    /// policy acts on every step.
    pub physics_hz: f32,
    /// Steps after which an episode is truncated.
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

/// The Takagi-Sugeno system of the paper's Eqs. (12)-(15).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FamConfig {
    /// Width of the x1 (distance) memberships.
    pub x1_sigma: f32,
    /// Centres of x1 Small / Medium / Large, metres.
    pub x1_mu: [f32; 3],
    /// Width of the x2 (angle) memberships, degrees.
    pub x2_sigma: f32,
    /// Centres of x2 Small / Medium / Large, degrees.
    pub x2_mu: [f32; 3],
    /// Consequent `[A1, A2, b]` of each of the nine rules, x1-major
    /// (x1 Small with x2 Small, Medium, Large; then x1 Medium; then Large).
    pub rules: [[f32; 3]; 9],
    /// The `epsilon` floor of `|alpha| |beta|` in Eq. (10).
    pub eps: f32,
}

/// The APF controller of the paper's Appendix A.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApfConfig {
    /// Attractive gain within `rho_t`.
    pub zeta1: f32,
    /// Attractive force magnitude beyond `rho_t`.
    pub zeta2: f32,
    /// Attractive switch distance, metres (clearance).
    pub rho_t: f32,
    /// Repulsive gain.
    pub eta: f32,
    /// Repulsive influence distance, metres (clearance).
    pub rho_o: f32,
    /// Heading gain: `w = c_w * theta`.
    pub c_w: f32,
    /// Constant linear velocity, m/s.
    pub v: f32,
    /// Wheel conversion constant `D`, metres (the paper's controller value).
    pub d: f32,
    /// Floor of an obstacle clearance in the repulsive force.
    pub min_clearance: f32,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            physics_hz: 240.0,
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

impl Default for FamConfig {
    fn default() -> Self {
        Self {
            x1_sigma: 0.75,
            x1_mu: [0.0, 2.0, 4.0],
            x2_sigma: 30.0,
            x2_mu: [0.0, 90.0, 180.0],
            rules: [
                [-0.2, 0.0, 1.0],
                [-0.1, -0.002, 0.7],
                [-0.05, -0.001, 0.275],
                [-0.05, -0.001, 0.4],
                [-0.05, -0.001, 0.25],
                [-0.01, -0.0002, 0.07],
                [-0.055, 0.0008, 0.2225],
                [-0.01, -0.0002, 0.07],
                [0.0, 0.0, 0.0],
            ],
            eps: 1e-8,
        }
    }
}

impl Default for ApfConfig {
    fn default() -> Self {
        Self {
            zeta1: 5.0,
            zeta2: 7.5,
            rho_t: 1.5,
            eta: 8.0,
            rho_o: 0.3,
            c_w: 2.0,
            v: 0.75,
            d: 0.22,
            min_clearance: 1e-3,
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

impl Config {
    /// Reads, parses and validates a TOML config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text).map_err(|e| match e {
            ConfigError::Parse { message, .. } => ConfigError::Parse {
                path: path.display().to_string(),
                message,
            },
            other => other,
        })
    }

    /// Parses and validates TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: "<text>".into(),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// The resolved config as TOML, as written at the start of every run.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a Config always serialises")
    }

    /// Checks every value's range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let w = &self.world;
        positive("world.physics_hz", w.physics_hz)?;
        if w.max_steps == 0 {
            return invalid("world.max_steps", "must be at least 1, got 0");
        }
        positive("world.map_size", w.map_size)?;
        positive("world.map_limit", w.map_limit)?;
        positive("world.wheel_radius", w.wheel_radius)?;
        positive("world.track", w.track)?;
        positive("world.robot_radius", w.robot_radius)?;
        positive("world.wheel_speed_scale", w.wheel_speed_scale)?;
        non_negative("world.spawn_y_range", w.spawn_y_range)?;
        non_negative("world.target_y_range", w.target_y_range)?;
        positive("world.target_radius", w.target_radius)?;
        positive("world.obstacle_radius", w.obstacle_radius)?;
        non_negative("world.obstacle_range", w.obstacle_range)?;
        check_obstacle_count("world.obstacles", w.obstacles)?;
        match w.mixed_obstacles[..] {
            [] => {}
            [lo, hi] if lo >= 1 && lo <= hi && hi <= MAX_OBSTACLES => {}
            _ => {
                return invalid(
                    "world.mixed_obstacles",
                    format!(
                        "must be empty or [min, max] with 1 <= min <= max <= {MAX_OBSTACLES}, got {:?}",
                        w.mixed_obstacles
                    ),
                )
            }
        }
        inside_map("world.spawn_x", w.spawn_x, w.map_limit)?;
        inside_map("world.spawn_y_range", w.spawn_y_range, w.map_limit)?;
        inside_map("world.target_x", w.target_x, w.map_limit)?;
        inside_map("world.target_y_range", w.target_y_range, w.map_limit)?;

        let r = &self.reward;
        finite("reward.target_coef", r.target_coef)?;
        finite("reward.avoiding_coef", r.avoiding_coef)?;
        finite("reward.time_penalty", r.time_penalty)?;
        finite("reward.out_of_map", r.out_of_map)?;
        finite("reward.reached", r.reached)?;
        finite("reward.collision_penalty", r.collision_penalty)?;
        finite("reward.obstacle_coef", r.obstacle_coef)?;
        non_negative("reward.obstacle_range", r.obstacle_range)?;

        let f = &self.fam;
        positive("fam.x1_sigma", f.x1_sigma)?;
        positive("fam.x2_sigma", f.x2_sigma)?;
        positive("fam.eps", f.eps)?;
        for v in f.x1_mu {
            finite("fam.x1_mu", v)?;
        }
        for v in f.x2_mu {
            finite("fam.x2_mu", v)?;
        }
        for v in f.rules.iter().flatten() {
            finite("fam.rules", *v)?;
        }

        let a = &self.apf;
        non_negative("apf.zeta1", a.zeta1)?;
        non_negative("apf.zeta2", a.zeta2)?;
        non_negative("apf.rho_t", a.rho_t)?;
        non_negative("apf.eta", a.eta)?;
        positive("apf.rho_o", a.rho_o)?;
        finite("apf.c_w", a.c_w)?;
        non_negative("apf.v", a.v)?;
        positive("apf.d", a.d)?;
        positive("apf.min_clearance", a.min_clearance)?;

        if let Err((field, problem)) = self.model.validate() {
            return Err(ConfigError::Invalid { field, problem });
        }
        if self.model.kind == ModelKind::Mlp && !w.mixed_obstacles.is_empty() {
            return invalid(
                "world.mixed_obstacles",
                "must be empty for the MLP baseline (it takes one obstacle count only)",
            );
        }
        if self.model.kind == ModelKind::Mlp && self.model.mlp_obstacles != w.obstacles {
            return invalid(
                "model.mlp_obstacles",
                format!(
                    "must equal world.obstacles ({}) for the MLP baseline, got {}",
                    w.obstacles, self.model.mlp_obstacles
                ),
            );
        }

        let p = &self.ppo;
        at_least_one("ppo.n_envs", p.n_envs)?;
        at_least_one("ppo.n_steps", p.n_steps)?;
        at_least_one("ppo.minibatch_size", p.minibatch_size)?;
        at_least_one("ppo.epochs", p.epochs)?;
        at_least_one("ppo.iterations", p.iterations)?;
        if p.minibatch_size > p.batch_size() {
            return invalid(
                "ppo.minibatch_size",
                format!(
                    "must not exceed ppo.n_envs * ppo.n_steps = {}, got {}",
                    p.batch_size(),
                    p.minibatch_size
                ),
            );
        }
        positive("ppo.target_kl", p.target_kl)?;
        positive("ppo.kl_stop_factor", p.kl_stop_factor)?;
        positive("ppo.learning_rate", p.learning_rate)?;
        positive("ppo.adam_eps", p.adam_eps)?;
        unit_interval("ppo.gamma", p.gamma)?;
        unit_interval("ppo.gae_lambda", p.gae_lambda)?;
        positive("ppo.clip_range", p.clip_range)?;
        non_negative("ppo.vf_coef", p.vf_coef)?;
        non_negative("ppo.ent_coef", p.ent_coef)?;
        non_negative("ppo.bound_coef", p.bound_coef)?;
        at_least_one("ppo.noise_repeat", p.noise_repeat)?;
        positive("ppo.max_grad_norm", p.max_grad_norm)?;
        at_least_one("run.checkpoint_every", self.run.checkpoint_every)?;

        let v = &self.validation;
        at_least_one("validation.episodes", v.episodes)?;
        check_obstacle_count("validation.obstacles", v.obstacles)?;
        if v.every > 0 && self.model.kind == ModelKind::Mlp && v.obstacles != w.obstacles {
            return invalid(
                "validation.obstacles",
                format!(
                    "must equal world.obstacles ({}) for the MLP baseline, got {}",
                    w.obstacles, v.obstacles
                ),
            );
        }
        Ok(())
    }
}

/// Checks an obstacle count against the payload's capacity.
pub fn check_obstacle_count(field: &'static str, n: usize) -> Result<(), ConfigError> {
    if n == 0 || n > MAX_OBSTACLES {
        return invalid(
            field,
            format!("must be between 1 and {MAX_OBSTACLES} (the trajectory payload's capacity), got {n}"),
        );
    }
    Ok(())
}

fn invalid(field: &'static str, problem: impl Into<String>) -> Result<(), ConfigError> {
    Err(ConfigError::Invalid {
        field,
        problem: problem.into(),
    })
}

fn finite(field: &'static str, v: f32) -> Result<(), ConfigError> {
    if !v.is_finite() {
        return invalid(field, format!("must be a finite number, got {v}"));
    }
    Ok(())
}

fn positive(field: &'static str, v: f32) -> Result<(), ConfigError> {
    finite(field, v)?;
    if v <= 0.0 {
        return invalid(field, format!("must be positive, got {v}"));
    }
    Ok(())
}

fn non_negative(field: &'static str, v: f32) -> Result<(), ConfigError> {
    finite(field, v)?;
    if v < 0.0 {
        return invalid(field, format!("must not be negative, got {v}"));
    }
    Ok(())
}

fn at_least_one(field: &'static str, v: usize) -> Result<(), ConfigError> {
    if v == 0 {
        return invalid(field, "must be at least 1, got 0");
    }
    Ok(())
}

fn unit_interval(field: &'static str, v: f32) -> Result<(), ConfigError> {
    finite(field, v)?;
    if !(0.0..=1.0).contains(&v) {
        return invalid(field, format!("must lie in [0, 1], got {v}"));
    }
    Ok(())
}

fn inside_map(field: &'static str, v: f32, limit: f32) -> Result<(), ConfigError> {
    finite(field, v)?;
    if v.abs() >= limit {
        return invalid(
            field,
            format!("must lie inside the map (|value| < world.map_limit = {limit}), got {v}"),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_committed_paper_config_is_the_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/paper.toml");
        let loaded = Config::load(&path).expect("configs/paper.toml loads");
        assert_eq!(loaded, Config::default());
    }

    #[test]
    fn every_committed_config_loads_and_only_paper_toml_is_the_default() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut names = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let loaded = Config::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                let name = path.file_name().unwrap().to_string_lossy().into_owned();
                // A recipe of its own is not the paper's config by accident.
                assert_eq!(loaded == Config::default(), name == "paper.toml", "{name}");
                names.push(name);
            }
        }
        assert!(names.len() >= 3, "configs/ holds {names:?}");
    }

    #[test]
    fn defaults_are_the_spec() {
        let c = Config::default();
        assert!((c.world.dt() - 1.0 / 240.0).abs() < 1e-9);
        assert!((c.world.max_speed() - 1.0725).abs() < 1e-6);
        assert!((c.world.collision_distance() - 0.27).abs() < 1e-6);
        assert!((c.world.reach_distance() - 0.15).abs() < 1e-6);
        c.validate().unwrap();
    }

    #[test]
    fn an_unknown_key_is_refused_by_name() {
        let err = Config::from_toml("[world]\nobstacle_radiuss = 0.2\n").unwrap_err();
        assert!(err.to_string().contains("obstacle_radiuss"), "{err}");
        let err = Config::from_toml("[wrold]\n").unwrap_err();
        assert!(err.to_string().contains("wrold"), "{err}");
    }

    #[test]
    fn a_negative_radius_is_refused_by_name() {
        let err = Config::from_toml("[world]\nobstacle_radius = -0.17\n").unwrap_err();
        assert!(err.to_string().contains("world.obstacle_radius"), "{err}");
        assert!(err.to_string().contains("positive"), "{err}");
    }

    #[test]
    fn too_many_obstacles_are_refused_by_name() {
        let err = Config::from_toml("[world]\nobstacles = 17\n").unwrap_err();
        assert!(err.to_string().contains("world.obstacles"), "{err}");
        assert!(err.to_string().contains("16"), "{err}");
        assert!(Config::from_toml("[world]\nobstacles = 0\n").is_err());
        assert!(Config::from_toml("[world]\nobstacles = 16\n").is_ok());
    }

    #[test]
    fn mixed_obstacle_counts_are_checked_by_name_and_drawn_within_the_range() {
        for bad in ["[0, 5]", "[5, 3]", "[3, 17]", "[4]", "[1, 2, 3]"] {
            let err = Config::from_toml(&format!("[world]\nmixed_obstacles = {bad}\n")).unwrap_err();
            assert!(err.to_string().contains("world.mixed_obstacles"), "{bad}: {err}");
        }
        let c = Config::from_toml("[world]\nmixed_obstacles = [3, 13]\n").unwrap();
        assert_eq!(c.world.max_obstacles(), 13);
        let drawn: std::collections::BTreeSet<usize> =
            (0..2000).map(|s| c.world.obstacles_of_episode(s)).collect();
        assert_eq!(
            drawn,
            (3..=13).collect(),
            "every count of the range, none outside"
        );
        assert_eq!(Config::default().world.obstacles_of_episode(9), 7);
        let err =
            Config::from_toml("[world]\nmixed_obstacles = [3, 13]\n[model]\nkind = \"mlp\"\n").unwrap_err();
        assert!(err.to_string().contains("world.mixed_obstacles"), "{err}");
        let err = Config::from_toml("[world]\nobstacles = 5\n[model]\nkind = \"mlp\"\n").unwrap_err();
        assert!(err.to_string().contains("model.mlp_obstacles"), "{err}");
        let err = Config::from_toml("[model]\nkind = \"mlp\"\nreadout = \"mean\"\n").unwrap_err();
        assert!(err.to_string().contains("model.readout"), "{err}");
        let c = Config::from_toml("[model]\nmodel = \"gat\"\nreadout = \"robot-target\"\n").unwrap();
        assert_eq!(c.model.kind, ModelKind::Gat);
    }

    #[test]
    fn ppo_and_model_values_are_checked() {
        let err = Config::from_toml("[ppo]\nminibatch_size = 100000\n").unwrap_err();
        assert!(err.to_string().contains("ppo.minibatch_size"), "{err}");
        let err = Config::from_toml("[ppo]\ngamma = 1.5\n").unwrap_err();
        assert!(err.to_string().contains("ppo.gamma"), "{err}");
        let err = Config::from_toml("[model]\ngnn_sizes = []\n").unwrap_err();
        assert!(err.to_string().contains("model.gnn_sizes"), "{err}");
        let err = Config::from_toml("[model]\nkind = \"transformer\"\n").unwrap_err();
        assert!(err.to_string().contains("transformer"), "{err}");
        assert_eq!(Config::default().ppo.batch_size(), 81_920);
        let err = Config::from_toml("[validation]\nobstacles = 40\n").unwrap_err();
        assert!(err.to_string().contains("validation.obstacles"), "{err}");
        let err = Config::from_toml("[validation]\nepisodes = 0\n").unwrap_err();
        assert!(err.to_string().contains("validation.episodes"), "{err}");
        let mlp_at_5 = "[world]\nobstacles = 5\n[model]\nkind = \"mlp\"\nmlp_obstacles = 5\n";
        let err = Config::from_toml(mlp_at_5).unwrap_err();
        assert!(err.to_string().contains("validation.obstacles"), "{err}");
        assert!(Config::from_toml(&format!("{mlp_at_5}[validation]\nevery = 0\n")).is_ok());
    }

    #[test]
    fn a_wrong_type_is_refused_by_name() {
        let err = Config::from_toml("[world]\nmax_steps = \"long\"\n").unwrap_err();
        assert!(err.to_string().contains("max_steps"), "{err}");
    }

    #[test]
    fn the_resolved_config_round_trips() {
        let mut c = Config::default();
        c.world.obstacles = 11;
        c.reward.avoiding_coef = 0.5;
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
    }
}
