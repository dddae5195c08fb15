//! `[ppo]`: PPO with Stable-Baselines3 semantics (SPEC section 8).

use super::checks::{at_least_one, finite, invalid, non_negative, positive, unit_interval};
use super::ConfigError;
use serde::{Deserialize, Serialize};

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
    /// Decay of an exponential moving average of the weights, updated after
    /// every iteration's update (not the paper's: 0, none). Where it is above
    /// 0 the average is the evaluated policy (validation, `actor eval`, the
    /// checkpoint's `ema.` tensors), while the actors collect with the
    /// trained weights themselves, on-policy: late checkpoints of a run swing
    /// from one iteration to the next, and an average of the last ones
    /// swings less.
    pub ema_decay: f32,
    /// A ceiling on the policy's log std that falls late in training (not
    /// the paper's: none, `[ppo.log_std_ceiling]` absent). The deterministic
    /// policy is evaluated, but a learned std stays wide to the end, so the
    /// closed loop of the mean alone is never trained; a ceiling that
    /// narrows only late keeps the early exploration.
    pub log_std_ceiling: Option<LogStdCeiling>,
    /// Iterations of collect-then-update.
    pub iterations: usize,
    /// Threads that compute a minibatch's gradient, each on its share of
    /// the graphs (0: one per core). Not a recipe value: a run is
    /// reproducible for a given thread count, and 1 sums as one thread always has.
    pub threads: usize,
}

/// `[ppo.log_std_ceiling]`: after the first `from` share of the iterations,
/// every optimiser step ends with the log std clamped from above to a
/// ceiling that falls linearly from `start` to `end` at the last update.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogStdCeiling {
    /// Share of the iterations, in [0, 1), before the ceiling applies.
    pub from: f32,
    /// The ceiling at the first update it applies to is `start` moved one
    /// step towards `end`.
    pub start: f32,
    /// The ceiling at the last update.
    pub end: f32,
}

impl LogStdCeiling {
    /// The ceiling of the update that follows `completed` of `iterations`
    /// iterations, or `None` before it applies.
    pub fn at(&self, completed: usize, iterations: usize) -> Option<f32> {
        let first = (self.from as f64 * iterations as f64).round() as usize;
        let update = completed + 1;
        if update <= first || iterations <= first {
            return None;
        }
        let frac = ((update - first) as f64 / (iterations - first) as f64).min(1.0);
        Some((self.start as f64 + frac * (self.end as f64 - self.start as f64)) as f32)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        finite("ppo.log_std_ceiling.from", self.from)?;
        if !(0.0..1.0).contains(&self.from) {
            return invalid(
                "ppo.log_std_ceiling.from",
                format!("must be in [0, 1) (a share of ppo.iterations), got {}", self.from),
            );
        }
        finite("ppo.log_std_ceiling.start", self.start)?;
        finite("ppo.log_std_ceiling.end", self.end)?;
        if self.end > self.start {
            return invalid(
                "ppo.log_std_ceiling.end",
                format!(
                    "must not exceed ppo.log_std_ceiling.start = {} (the ceiling falls), got {}",
                    self.start, self.end
                ),
            );
        }
        Ok(())
    }
}

/// The most gradient threads `ppo.threads` takes: each is a thread spawned
/// per minibatch, and past the cores they only add overhead.
pub const MAX_GRADIENT_THREADS: usize = 256;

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
            ema_decay: 0.0,
            log_std_ceiling: None,
            iterations: 300,
            threads: 0,
        }
    }
}

impl PpoConfig {
    /// Transitions per iteration.
    pub fn batch_size(&self) -> usize {
        self.n_envs * self.n_steps
    }

    /// The gradient's threads: `threads`, or with 0 one per core.
    pub fn gradient_threads(&self) -> usize {
        match self.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
    }
}

impl PpoConfig {
    /// Checks every value of `[ppo]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        at_least_one("ppo.n_envs", self.n_envs)?;
        at_least_one("ppo.n_steps", self.n_steps)?;
        at_least_one("ppo.minibatch_size", self.minibatch_size)?;
        at_least_one("ppo.epochs", self.epochs)?;
        at_least_one("ppo.iterations", self.iterations)?;
        if self.minibatch_size > self.batch_size() {
            return invalid(
                "ppo.minibatch_size",
                format!(
                    "must not exceed ppo.n_envs * ppo.n_steps = {}, got {}",
                    self.batch_size(),
                    self.minibatch_size
                ),
            );
        }
        positive("ppo.target_kl", self.target_kl)?;
        positive("ppo.kl_stop_factor", self.kl_stop_factor)?;
        positive("ppo.learning_rate", self.learning_rate)?;
        positive("ppo.adam_eps", self.adam_eps)?;
        unit_interval("ppo.gamma", self.gamma)?;
        unit_interval("ppo.gae_lambda", self.gae_lambda)?;
        positive("ppo.clip_range", self.clip_range)?;
        non_negative("ppo.vf_coef", self.vf_coef)?;
        non_negative("ppo.ent_coef", self.ent_coef)?;
        non_negative("ppo.bound_coef", self.bound_coef)?;
        at_least_one("ppo.noise_repeat", self.noise_repeat)?;
        if !(0.0..1.0).contains(&self.ema_decay) {
            return invalid(
                "ppo.ema_decay",
                format!("must be in [0, 1) (0: no average), got {}", self.ema_decay),
            );
        }
        if let Some(ceiling) = &self.log_std_ceiling {
            ceiling.validate()?;
        }
        if self.threads > MAX_GRADIENT_THREADS {
            return invalid(
                "ppo.threads",
                format!(
                    "at most {MAX_GRADIENT_THREADS} (0 is one per core), got {}",
                    self.threads
                ),
            );
        }
        positive("ppo.max_grad_norm", self.max_grad_norm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_log_std_ceiling_falls_linearly_after_its_share_of_the_iterations() {
        let c = LogStdCeiling {
            from: 0.5,
            start: 0.0,
            end: -1.0,
        };
        // 10 iterations: updates 1-5 free, then 6..=10 at -0.2 .. -1.0.
        assert_eq!(c.at(0, 10), None);
        assert_eq!(c.at(4, 10), None);
        assert_eq!(c.at(5, 10), Some(-0.2));
        assert_eq!(c.at(7, 10), Some(-0.6));
        assert_eq!(c.at(9, 10), Some(-1.0));
        // A resumed run past its budget stays at the end value.
        assert_eq!(c.at(20, 10), Some(-1.0));
    }

    #[test]
    fn a_rising_or_misplaced_ceiling_is_refused_by_field() {
        let mut cfg = PpoConfig {
            log_std_ceiling: Some(LogStdCeiling {
                from: 0.5,
                start: -1.0,
                end: 0.0,
            }),
            ..PpoConfig::default()
        };
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("ppo.log_std_ceiling.end"), "{err}");
        cfg.log_std_ceiling = Some(LogStdCeiling {
            from: 1.0,
            start: 0.0,
            end: -1.0,
        });
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("ppo.log_std_ceiling.from"), "{err}");
    }
}
