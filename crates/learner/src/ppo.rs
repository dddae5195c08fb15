//! The PPO update (SPEC section 8, Stable-Baselines3 semantics).
//!
//! Per epoch, a fresh permutation of the whole buffer is cut into
//! minibatches. Each minibatch: normalise its advantages, build the clipped
//! surrogate and the value loss, and check the approximate KL *before* the
//! gradient step: past `kl_stop_factor * target_kl` the minibatch is not
//! applied and the epochs end. Otherwise clip the global gradient norm and
//! take an Adam step.

use actor::config::PpoConfig;
use candle_core::{Device, Tensor};
use model::{ActorCritic, GraphBatch};
use rand::seq::SliceRandom;
use rand_pcg::Pcg64Mcg;
use std::time::Instant;

use crate::adam::{clip_global_norm, Adam};
use crate::loss::{bound_loss, minibatch_loss, normalize_advantages};
use crate::rollout::RolloutBuffer;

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
    let mut indices = buffer.active_indices();
    let mut params = model.params.to_flat()?;
    let (mut nodes, mut attention) = (Vec::new(), Vec::new());
    let mut sums = UpdateStats::default();
    let mut evaluated = 0usize;
    'epochs: for _ in 0..cfg.epochs {
        indices.shuffle(rng);
        for mb in indices.chunks(cfg.minibatch_size) {
            let phase = Instant::now();
            // One batch per graph size (a single one unless the obstacle
            // count is mixed); the minibatch's columns follow the same order.
            let groups = buffer.size_groups(mb);
            let order: Vec<usize> = groups.iter().flat_map(|(_, g)| g.iter().copied()).collect();
            let mut batches = Vec::with_capacity(groups.len());
            for (n, group) in &groups {
                buffer.gather_graphs(group, *n, &mut nodes, &mut attention);
                batches.push(GraphBatch::from_slices(&nodes, &attention, *n)?);
            }
            let column = |v: Vec<f32>| Tensor::from_vec(v, order.len(), &Device::Cpu);
            let actions: Vec<f32> = order.iter().flat_map(|&i| buffer.actions[i]).collect();
            let actions = Tensor::from_vec(actions, (order.len(), 2), &Device::Cpu)?;
            let old_log_prob = column(order.iter().map(|&i| buffer.log_probs[i]).collect())?;
            let adv = column(normalize_advantages(
                &order.iter().map(|&i| advantages[i]).collect::<Vec<_>>(),
            ))?;
            let ret = column(order.iter().map(|&i| returns[i]).collect())?;
            let phase = lap(phase, &mut sums.times.batch_s);

            let out = model.forward_groups(&batches)?;
            let log_prob = model.log_prob(&out.mean, &actions)?;
            let entropy = model.entropy()?;
            let loss = minibatch_loss(
                &log_prob,
                &old_log_prob,
                &adv,
                &out.value,
                &ret,
                cfg.clip_range,
                cfg.vf_coef,
                Some((&entropy, cfg.ent_coef)),
            )?;
            let total = if cfg.bound_coef > 0.0 {
                (&loss.loss + (bound_loss(&out.mean)? * cfg.bound_coef as f64)?)?
            } else {
                loss.loss.clone()
            };
            let phase = lap(phase, &mut sums.times.forward_s);
            evaluated += 1;
            sums.policy_loss += loss.policy_loss;
            sums.value_loss += loss.value_loss;
            sums.approx_kl += loss.approx_kl;
            sums.clip_fraction += loss.clip_fraction;
            if loss.approx_kl > cfg.kl_stop_factor * cfg.target_kl {
                sums.kl_stopped = true;
                break 'epochs;
            }

            let grads = total.backward()?;
            let phase = lap(phase, &mut sums.times.backward_s);
            let mut flat = model.params.flat_grads(&grads)?;
            sums.grad_norm += clip_global_norm(&mut flat, cfg.max_grad_norm);
            adam.step(&mut params, &flat);
            model.params.set_flat(&params)?;
            lap(phase, &mut sums.times.optimizer_s);
            sums.minibatches += 1;
        }
        sums.epochs_completed += 1;
    }
    let k = evaluated.max(1) as f32;
    Ok(UpdateStats {
        policy_loss: sums.policy_loss / k,
        value_loss: sums.value_loss / k,
        approx_kl: sums.approx_kl / k,
        clip_fraction: sums.clip_fraction / k,
        grad_norm: sums.grad_norm / sums.minibatches.max(1) as f32,
        ..sums
    })
}

/// Adds the time since `since` to `total`; returns now, the next phase's start.
fn lap(since: Instant, total: &mut f64) -> Instant {
    let now = Instant::now();
    *total += (now - since).as_secs_f64();
    now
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
