//! The PPO update (SPEC section 8, Stable-Baselines3 semantics).
//!
//! Per epoch, a fresh permutation of the whole buffer is cut into
//! minibatches. Each minibatch: normalise its advantages, build the clipped
//! surrogate and the value loss, and check the approximate KL *before* the
//! gradient step: past `kl_stop_factor * target_kl` the minibatch is not
//! applied and the epochs end. Otherwise clip the global gradient norm and
//! take an Adam step.

use std::time::Instant;

use model::config::PpoConfig;
use model::ActorCritic;
use rand::seq::SliceRandom;
use rand_pcg::Pcg64Mcg;

use super::adam::{clip_global_norm, Adam};
use super::loss::{minibatch_loss, LossCoefficients, LossInputs};
use super::rollout::{Minibatch, RolloutBuffer};

/// What an update reports (means over the minibatches that were evaluated).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UpdateStats {
    /// Clipped surrogate loss.
    pub policy_loss: f32,
    /// Value loss.
    pub value_loss: f32,
    /// Approximate KL divergence.
    pub approx_kl: f32,
    /// Share of clipped ratios.
    pub clip_fraction: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Whole passes over the buffer.
    pub epochs_completed: usize,
    /// Minibatches applied.
    pub minibatches: usize,
    /// Whether the KL early stop fired.
    pub kl_stopped: bool,
    /// Where the update's time went.
    pub times: UpdateTimes,
}

/// Seconds of an update per phase, summed over its minibatches.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdateTimes {
    /// Gathering the minibatch's graphs and columns into tensors.
    pub batch_s: f64,
    /// The forward pass and the loss.
    pub forward_s: f64,
    /// The backward pass.
    pub backward_s: f64,
    /// Flattening the gradients, clipping, Adam, writing the parameters back.
    pub optimizer_s: f64,
}

/// The learning rate of the update that follows `completed` iterations:
/// `learning_rate` throughout (SB3's default, the paper's), or with
/// `anneal_lr` falling linearly from it to `learning_rate / iterations` at
/// the last update, as CleanRL anneals it.
pub fn learning_rate(cfg: &PpoConfig, completed: usize) -> f32 {
    if !cfg.anneal_lr {
        return cfg.learning_rate;
    }
    let frac = 1.0 - completed as f64 / cfg.iterations as f64;
    (frac.max(0.0) * cfg.learning_rate as f64) as f32
}

/// Runs the epochs of one PPO update on `buffer`; updates `model` in place.
pub fn update(
    model: &ActorCritic,
    adam: &mut Adam,
    buffer: &RolloutBuffer,
    advantages: &[f32],
    returns: &[f32],
    cfg: &PpoConfig,
    rng: &mut Pcg64Mcg,
) -> anyhow::Result<UpdateStats> {
    let mut params = model.params.to_flat()?;
    let mut indices = buffer.active_indices();
    let mut stats = UpdateStats::default();
    let mut evaluated = 0usize;
    'epochs: for _ in 0..cfg.epochs {
        indices.shuffle(rng);
        for mb_indices in indices.chunks(cfg.minibatch_size) {
            let mb = timed(&mut stats.times.batch_s, || {
                buffer.minibatch(mb_indices, advantages, returns)
            })?;
            let step = minibatch_step(model, adam, &mut params, &mb, cfg, &mut stats.times)?;
            evaluated += 1;
            stats.policy_loss += step.policy_loss;
            stats.value_loss += step.value_loss;
            stats.approx_kl += step.approx_kl;
            stats.clip_fraction += step.clip_fraction;
            let Some(grad_norm) = step.grad_norm else {
                stats.kl_stopped = true;
                break 'epochs;
            };
            stats.grad_norm += grad_norm;
            stats.minibatches += 1;
        }
        stats.epochs_completed += 1;
    }
    let k = evaluated.max(1) as f32;
    Ok(UpdateStats {
        policy_loss: stats.policy_loss / k,
        value_loss: stats.value_loss / k,
        approx_kl: stats.approx_kl / k,
        clip_fraction: stats.clip_fraction / k,
        grad_norm: stats.grad_norm / stats.minibatches.max(1) as f32,
        ..stats
    })
}

/// What one minibatch step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MinibatchStep {
    /// The clipped surrogate loss.
    pub policy_loss: f32,
    /// The value loss.
    pub value_loss: f32,
    /// The approximate KL divergence from the policy that sampled the minibatch.
    pub approx_kl: f32,
    /// Share of clipped ratios.
    pub clip_fraction: f32,
    /// The gradient norm before clipping; `None` where the KL stop fired and
    /// no step was taken.
    pub grad_norm: Option<f32>,
}

/// One minibatch step: the loss, and, unless the approximate KL has passed
/// `kl_stop_factor * target_kl` (SB3 checks it before the step), the
/// gradient, its global-norm clip and an Adam step on `params`, written
/// back into `model`.
pub fn minibatch_step(
    model: &ActorCritic,
    adam: &mut Adam,
    params: &mut [f32],
    mb: &Minibatch,
    cfg: &PpoConfig,
    times: &mut UpdateTimes,
) -> anyhow::Result<MinibatchStep> {
    let loss = timed(&mut times.forward_s, || -> candle_core::Result<_> {
        let out = model.forward_groups(&mb.graphs)?;
        let log_prob = model.log_prob(&out.mean, &mb.actions)?;
        let entropy = model.entropy()?;
        let inputs = LossInputs {
            log_prob: &log_prob,
            old_log_prob: &mb.old_log_prob,
            advantages: &mb.advantages,
            value: &out.value,
            returns: &mb.returns,
            entropy: Some(&entropy),
            mean: Some(&out.mean),
        };
        minibatch_loss(&inputs, &LossCoefficients::from(cfg))
    })?;
    // A NaN compares false with the KL limit: without these checks a
    // diverged update would go on stepping.
    finite("policy loss", loss.policy_loss)?;
    finite("value loss", loss.value_loss)?;
    finite("loss", loss.loss.to_scalar::<f32>()?)?;
    finite("approximate KL", loss.approx_kl)?;
    let mut step = MinibatchStep {
        policy_loss: loss.policy_loss,
        value_loss: loss.value_loss,
        approx_kl: loss.approx_kl,
        clip_fraction: loss.clip_fraction,
        grad_norm: None,
    };
    if loss.approx_kl > cfg.kl_stop_factor * cfg.target_kl {
        return Ok(step);
    }
    let grads = timed(&mut times.backward_s, || loss.loss.backward())?;
    timed(&mut times.optimizer_s, || -> anyhow::Result<()> {
        let mut flat = model.params.flat_grads(&grads)?;
        let norm = clip_global_norm(&mut flat, cfg.max_grad_norm);
        finite("gradient norm", norm)?;
        step.grad_norm = Some(norm);
        adam.step(params, &flat);
        model.params.set_flat(params)?;
        Ok(())
    })?;
    Ok(step)
}

/// A quantity of the update that came out NaN or infinite: the update
/// stops there, before any of it reaches the weights.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the {quantity} is not finite ({value}): the update diverged")]
pub struct NonFinite {
    /// What was not finite: `loss`, `approximate KL`, `gradient norm`, ...
    pub quantity: &'static str,
    /// Its value.
    pub value: f32,
}

fn finite(quantity: &'static str, value: f32) -> Result<(), NonFinite> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(NonFinite { quantity, value })
    }
}

/// Runs `f`, adding the seconds it took to `total`.
fn timed<T>(total: &mut f64, f: impl FnOnce() -> T) -> T {
    let start = Instant::now();
    let out = f();
    *total += start.elapsed().as_secs_f64();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_learning_rate_is_constant_unless_annealed_to_its_last_share() {
        let mut cfg = PpoConfig {
            iterations: 4,
            ..PpoConfig::default()
        };
        assert!((0..4).all(|k| learning_rate(&cfg, k) == 3e-4));
        cfg.anneal_lr = true;
        let lr: Vec<f32> = (0..4).map(|k| learning_rate(&cfg, k)).collect();
        let want = [3e-4, 2.25e-4, 1.5e-4, 0.75e-4];
        for (got, want) in lr.iter().zip(want) {
            assert!((got - want).abs() < 1e-10, "{lr:?}");
        }
    }
}
