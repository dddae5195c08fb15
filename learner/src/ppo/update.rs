//! The PPO update (SPEC section 8, Stable-Baselines3 semantics).
//!
//! Per epoch, a fresh permutation of the whole buffer is cut into
//! minibatches. Each minibatch: normalise its advantages, build the clipped
//! surrogate and the value loss, and check the approximate KL *before* the
//! gradient step: past `kl_stop_factor * target_kl` the minibatch is not
//! applied and the epochs end. Otherwise clip the global gradient norm and
//! take an Adam step.
//!
//! With `ppo.threads` above 1 the minibatch's loss and gradient are computed
//! data-parallel: each thread takes a share of the graphs, its loss weighted
//! by its share of the rows, and the shares' gradients are summed in share
//! order, so that a run repeats exactly for a given thread count.

use std::time::Instant;

use model::config::PpoConfig;
use model::ActorCritic;
use rand::seq::SliceRandom;
use rand_pcg::Pcg64Mcg;

use super::adam::{clip_global_norm, Adam};
use super::loss::{minibatch_loss, LossCoefficients, LossInputs, MinibatchLoss};
use super::rollout::{Minibatch, RolloutBuffer};
use super::threads::each_on_a_thread;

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

/// The ceiling on the log std of the update that follows `completed`
/// iterations (`ppo.log_std_ceiling`), or `None`: the paper's, no ceiling.
pub fn log_std_ceiling(cfg: &PpoConfig, completed: usize) -> Option<f32> {
    cfg.log_std_ceiling.and_then(|c| c.at(completed, cfg.iterations))
}

/// Where a step's parameters are clamped from above: the log std's slots
/// of the flat vector and their ceiling.
#[derive(Debug, Clone, PartialEq)]
pub struct LogStdClamp {
    /// The log std's slots in the flat parameters.
    pub slots: std::ops::Range<usize>,
    /// Their ceiling.
    pub ceiling: f32,
}

impl LogStdClamp {
    /// The clamp of `model`'s log std at `ceiling`, if there is one.
    pub fn new(model: &ActorCritic, ceiling: Option<f32>) -> anyhow::Result<Option<Self>> {
        let Some(ceiling) = ceiling else {
            return Ok(None);
        };
        let slots = model
            .params
            .flat_range("log_std")
            .ok_or_else(|| anyhow::anyhow!("ppo.log_std_ceiling: the model has no log_std parameter"))?;
        Ok(Some(Self { slots, ceiling }))
    }

    fn apply(&self, params: &mut [f32]) {
        for p in &mut params[self.slots.clone()] {
            *p = p.min(self.ceiling);
        }
    }
}

/// Runs the epochs of one PPO update on `buffer`; updates `model` in place.
/// With a `clamp`, every step ends with the log std at or below its ceiling.
#[allow(clippy::too_many_arguments)]
pub fn update(
    model: &ActorCritic,
    adam: &mut Adam,
    buffer: &RolloutBuffer,
    advantages: &[f32],
    returns: &[f32],
    cfg: &PpoConfig,
    clamp: Option<&LogStdClamp>,
    rng: &mut Pcg64Mcg,
) -> anyhow::Result<UpdateStats> {
    let mut params = model.params.to_flat()?;
    let threads = cfg.gradient_threads();
    let mut indices = buffer.active_indices();
    let mut stats = UpdateStats::default();
    let mut evaluated = 0usize;
    'epochs: for _ in 0..cfg.epochs {
        indices.shuffle(rng);
        for mb_indices in indices.chunks(cfg.minibatch_size) {
            let mb = timed(&mut stats.times.batch_s, || {
                buffer.minibatch_parts(mb_indices, advantages, returns, threads)
            })?;
            let step = minibatch_step(model, adam, &mut params, &mb, cfg, clamp, &mut stats.times)?;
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
/// back into `model`. The minibatch comes as `parts` (one, or a share per
/// thread, [`RolloutBuffer::minibatch_parts`]).
pub fn minibatch_step(
    model: &ActorCritic,
    adam: &mut Adam,
    params: &mut [f32],
    parts: &[Minibatch],
    cfg: &PpoConfig,
    clamp: Option<&LogStdClamp>,
    times: &mut UpdateTimes,
) -> anyhow::Result<MinibatchStep> {
    let coefficients = LossCoefficients::from(cfg);
    let (loss, flat) = match parts {
        [mb] => {
            let loss = timed(&mut times.forward_s, || part_loss(model, mb, &coefficients))?;
            check_loss(&loss)?;
            if loss.approx_kl > cfg.kl_stop_factor * cfg.target_kl {
                return Ok(MinibatchStep::stopped(ReportedLoss::from(&loss)));
            }
            let grads = timed(&mut times.backward_s, || loss.loss.backward())?;
            let flat = timed(&mut times.optimizer_s, || model.params.flat_grads(&grads))?;
            (ReportedLoss::from(&loss), flat)
        }
        _ => {
            // Every share's forward and backward at once: the first share's
            // split between the two stands for the step's.
            let start = Instant::now();
            let (loss, flat, first_forward_s) = parallel_gradient(model, parts, &coefficients)?;
            let total = start.elapsed().as_secs_f64();
            times.forward_s += first_forward_s.min(total);
            times.backward_s += (total - first_forward_s).max(0.0);
            if loss.approx_kl > cfg.kl_stop_factor * cfg.target_kl {
                return Ok(MinibatchStep::stopped(loss));
            }
            (loss, flat)
        }
    };
    let mut step = MinibatchStep::stopped(loss);
    let mut flat = flat;
    timed(&mut times.optimizer_s, || -> anyhow::Result<()> {
        let norm = clip_global_norm(&mut flat, cfg.max_grad_norm);
        finite("gradient norm", norm)?;
        step.grad_norm = Some(norm);
        adam.step(params, &flat);
        if let Some(clamp) = clamp {
            clamp.apply(params);
        }
        model.params.set_flat(params)?;
        Ok(())
    })?;
    Ok(step)
}

/// The loss of one minibatch (or share), with its gradient graph.
fn part_loss(
    model: &ActorCritic,
    mb: &Minibatch,
    coefficients: &LossCoefficients,
) -> candle_core::Result<MinibatchLoss> {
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
    minibatch_loss(&inputs, coefficients)
}

/// A NaN compares false with the KL limit: without these checks a diverged
/// update would go on stepping.
fn check_loss(loss: &MinibatchLoss) -> anyhow::Result<()> {
    finite("policy loss", loss.policy_loss)?;
    finite("value loss", loss.value_loss)?;
    finite("loss", loss.loss.to_scalar::<f32>()?)?;
    finite("approximate KL", loss.approx_kl)?;
    Ok(())
}

/// The figures of a minibatch's loss, without its graph.
#[derive(Debug, Clone, Copy, Default)]
struct ReportedLoss {
    policy_loss: f32,
    value_loss: f32,
    approx_kl: f32,
    clip_fraction: f32,
}

impl From<&MinibatchLoss> for ReportedLoss {
    fn from(l: &MinibatchLoss) -> Self {
        Self {
            policy_loss: l.policy_loss,
            value_loss: l.value_loss,
            approx_kl: l.approx_kl,
            clip_fraction: l.clip_fraction,
        }
    }
}

impl MinibatchStep {
    /// A step that reports `l` and took no gradient step (yet).
    fn stopped(l: ReportedLoss) -> Self {
        Self {
            policy_loss: l.policy_loss,
            value_loss: l.value_loss,
            approx_kl: l.approx_kl,
            clip_fraction: l.clip_fraction,
            grad_norm: None,
        }
    }
}

/// The minibatch's loss figures and flat gradient from its shares, one
/// thread each (the first on this one), and the seconds of the first
/// share's forward pass: each share's loss is weighted by its share of the
/// rows, so the weighted sums are the minibatch's means, and the gradients
/// are summed in share order.
fn parallel_gradient(
    model: &ActorCritic,
    parts: &[Minibatch],
    coefficients: &LossCoefficients,
) -> anyhow::Result<(ReportedLoss, Vec<f32>, f64)> {
    /// A share's loss figures, gradient and forward seconds.
    type Share = (ReportedLoss, Vec<f32>, f64);
    let rows: Vec<usize> = parts
        .iter()
        .map(|p| p.returns.dims1())
        .collect::<candle_core::Result<_>>()?;
    let total = rows.iter().sum::<usize>() as f64;
    let share = |mb: &Minibatch, weight: f64| -> anyhow::Result<Share> {
        let start = Instant::now();
        let loss = part_loss(model, mb, coefficients)?;
        check_loss(&loss)?;
        let forward_s = start.elapsed().as_secs_f64();
        let grads = (&loss.loss * weight)?.backward()?;
        Ok((
            ReportedLoss::from(&loss),
            model.params.flat_grads(&grads)?,
            forward_s,
        ))
    };
    let shares: Vec<(&Minibatch, usize)> = parts.iter().zip(rows.iter().copied()).collect();
    let results = each_on_a_thread(&shares, |&(mb, n)| share(mb, n as f64 / total));
    let mut reported = ReportedLoss::default();
    let mut flat: Vec<f32> = Vec::new();
    let mut first_forward_s = 0.0;
    for (k, (result, &n)) in results.into_iter().zip(&rows).enumerate() {
        let (loss, grad, forward_s) = result?;
        if k == 0 {
            first_forward_s = forward_s;
        }
        let w = (n as f64 / total) as f32;
        reported.policy_loss += w * loss.policy_loss;
        reported.value_loss += w * loss.value_loss;
        reported.approx_kl += w * loss.approx_kl;
        reported.clip_fraction += w * loss.clip_fraction;
        if flat.is_empty() {
            flat = grad;
        } else {
            for (sum, g) in flat.iter_mut().zip(&grad) {
                *sum += g;
            }
        }
    }
    Ok((reported, flat, first_forward_s))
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
    use crate::ppo::adam::Adam;

    /// The weights and the step after one minibatch step on `parts` shares
    /// of 256 graphs of the paper's world.
    fn one_step(parts: usize) -> (Vec<f32>, MinibatchStep) {
        one_clamped_step(parts, None)
    }

    fn one_clamped_step(parts: usize, ceiling: Option<f32>) -> (Vec<f32>, MinibatchStep) {
        let config = model::config::Config::default();
        let m = 256;
        let (nodes, att, n) = crate::bench::update::sample_graphs(&config, m).unwrap();
        let mut buffer = RolloutBuffer::new(1, m, n);
        buffer.nodes.copy_from_slice(&nodes);
        buffer.attention.copy_from_slice(&att);
        for (i, a) in buffer.actions.iter_mut().enumerate() {
            *a = [(i % 13) as f32 / 6.5 - 1.0, (i % 7) as f32 / 3.5 - 1.0];
        }
        buffer.log_probs.fill(-1.5);
        let advantages: Vec<f32> = (0..m).map(|i| ((i * 37) % 11) as f32 - 5.0).collect();
        let returns: Vec<f32> = (0..m).map(|i| (i % 5) as f32).collect();
        let indices: Vec<usize> = (0..m).rev().collect();
        let cfg = PpoConfig {
            kl_stop_factor: f32::INFINITY,
            ..config.ppo.clone()
        };
        let model = ActorCritic::new(&config.model).unwrap();
        let mut adam = Adam::new(model.params.len(), cfg.learning_rate, cfg.adam_eps);
        let mut params = model.params.to_flat().unwrap();
        let mb = buffer
            .minibatch_parts(&indices, &advantages, &returns, parts)
            .unwrap();
        assert_eq!(mb.len(), parts);
        let clamp = LogStdClamp::new(&model, ceiling).unwrap();
        let step = minibatch_step(
            &model,
            &mut adam,
            &mut params,
            &mb,
            &cfg,
            clamp.as_ref(),
            &mut UpdateTimes::default(),
        )
        .unwrap();
        (params, step)
    }

    #[test]
    fn a_log_std_ceiling_clamps_only_the_log_std_after_the_step() {
        let (free, _) = one_step(1);
        let model = ActorCritic::new(&model::config::Config::default().model).unwrap();
        let slots = model.params.flat_range("log_std").unwrap();
        assert_eq!(slots.len(), shm_types::ACTION_DIM);
        // The free step leaves the log std near its initial 0; a ceiling
        // below that pins it, and every other parameter is the free step's.
        assert!(
            free[slots.clone()].iter().all(|&v| v > -0.5),
            "{:?}",
            &free[slots.clone()]
        );
        let (clamped, _) = one_clamped_step(1, Some(-0.5));
        assert!(clamped[slots.clone()].iter().all(|&v| v == -0.5));
        for (i, (a, b)) in free.iter().zip(&clamped).enumerate() {
            if !slots.contains(&i) {
                assert_eq!(a.to_bits(), b.to_bits(), "parameter {i}");
            }
        }
        // A ceiling above it changes nothing.
        let (loose, _) = one_clamped_step(1, Some(5.0));
        assert_eq!(free, loose);
    }

    #[test]
    fn shares_on_threads_give_the_minibatch_s_step_and_repeat_exactly() {
        let (params, step) = one_step(1);
        for parts in [2, 3] {
            let (p, s) = one_step(parts);
            let close = |a: f32, b: f32| (a - b).abs() <= 1e-5 * (1.0 + a.abs());
            assert!(close(s.policy_loss, step.policy_loss), "{s:?} vs {step:?}");
            assert!(close(s.value_loss, step.value_loss), "{s:?} vs {step:?}");
            assert!(close(s.approx_kl, step.approx_kl), "{s:?} vs {step:?}");
            assert!(close(s.clip_fraction, step.clip_fraction), "{s:?} vs {step:?}");
            assert!(
                close(s.grad_norm.unwrap(), step.grad_norm.unwrap()),
                "{s:?} vs {step:?}"
            );
            let worst = p
                .iter()
                .zip(&params)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-6, "{parts} shares: weights differ by up to {worst}");
            // The same share count sums in the same order: bit for bit.
            let (again, _) = one_step(parts);
            assert!(again == p, "{parts} shares do not repeat exactly");
        }
    }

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
