//! `learner bench-update`: the time of one PPO minibatch step (the very
//! function training runs) with its split into phases, and of an actor-side
//! forward pass, on graphs taken from real episodes.

use std::time::Instant;

use actor::world::fam::Fam;
use actor::world::observation::GraphObservation;
use actor::world::World;
use model::config::Config;
use model::config::PpoConfig;
use model::{ActorCritic, GraphBatch};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use shm_types::NODE_FEATURES;

use crate::ppo::adam::Adam;
use crate::ppo::rollout::RolloutBuffer;
use crate::ppo::{minibatch_step, UpdateTimes};
use crate::stats::median;

/// Untimed steps before the timed ones.
const WARM_UP_STEPS: usize = 3;

/// The measured times (medians).
#[derive(Debug, Clone, Serialize)]
pub struct UpdateBench {
    /// One PPO minibatch step (`ppo::minibatch_step` and the minibatch's
    /// assembly): forward, loss, backward, clip, Adam; ms, the median.
    pub update_ms: f64,
    /// Of a step, on average: assembling the minibatch from random rows of
    /// an iteration's rollout buffer, ms.
    pub batch_ms: f64,
    /// The forward pass and the loss, ms.
    pub forward_ms: f64,
    /// The backward pass, ms.
    pub backward_ms: f64,
    /// Flattening the gradients, clipping, Adam, writing the parameters back, ms.
    pub optimizer_ms: f64,
    /// Forward pass of 1 graph, microseconds.
    pub infer_us_b1: f64,
    /// Forward pass of 16 graphs, microseconds.
    pub infer_us_b16: f64,
    /// Forward pass of 64 graphs, microseconds.
    pub infer_us_b64: f64,
    /// Graph nodes (robot, target, obstacles).
    pub nodes: usize,
    /// Graphs in the minibatch.
    pub minibatch: usize,
    /// Threads that computed the gradient (`ppo.threads`).
    pub threads: usize,
    /// The network, by its config name (`model.kind`).
    pub model: String,
}

/// `count` graphs of `config.world.obstacles` obstacles, from episodes under
/// pseudo-random actions: node features, attention, and the node count.
pub fn sample_graphs(config: &Config, count: usize) -> anyhow::Result<(Vec<f32>, Vec<f32>, usize)> {
    let fam = Fam::new(&config.fam);
    let mut world = World::new(&config.world, &config.reward)?;
    let mut obs = GraphObservation::default();
    let n = config.world.obstacles + 2;
    let (mut nodes, mut att) = (vec![0.0; count * n * NODE_FEATURES], vec![0.0; count * n * n]);
    let mut rng = 0x9E37_79B9u64;
    world.reset(1);
    for k in 0..count {
        for _ in 0..7 {
            if world.is_done() {
                world.reset(k as u64 + 2);
            }
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            world.step([(rng >> 40) as f32 / 8388608.0 - 1.0, 0.6])?;
        }
        obs.observe(&world, &fam);
        obs.write_compact(
            &mut nodes[k * n * NODE_FEATURES..(k + 1) * n * NODE_FEATURES],
            &mut att[k * n * n..(k + 1) * n * n],
        );
    }
    Ok((nodes, att, n))
}

/// The largest batch whose `act` is timed.
const LARGEST_ACT_BATCH: usize = 64;

/// Measures `reps` minibatch steps and forward passes. The rollout buffer
/// has an iteration's transitions (`ppo.n_envs * ppo.n_steps`, the sampled
/// graphs repeated) and each minibatch is the next slice of a shuffled
/// order, as in training: gathering random rows from tens of megabytes
/// misses the caches, where a minibatch's own rows in order would not.
pub fn bench_update(config: &Config, minibatch: usize, reps: usize) -> anyhow::Result<UpdateBench> {
    anyhow::ensure!(minibatch > 0, "--minibatch: at least one graph, got 0");
    let model = ActorCritic::new(&config.model)?;
    // Enough graphs for the minibatch and for the largest `act` batch below.
    let (nodes, att, n) = sample_graphs(config, minibatch.max(LARGEST_ACT_BATCH))?;
    let transitions = (config.ppo.n_envs * config.ppo.n_steps).max(minibatch);
    let mut buffer = RolloutBuffer::new(1, transitions, n);
    // Every slot filled, the sampled graphs over and over.
    let tile = |dst: &mut [f32], src: &[f32]| {
        for chunk in dst.chunks_mut(src.len()) {
            chunk.copy_from_slice(&src[..chunk.len()]);
        }
    };
    tile(&mut buffer.nodes, &nodes);
    tile(&mut buffer.attention, &att);
    for (i, action) in buffer.actions.iter_mut().enumerate() {
        *action = [
            ((2 * i) % 13) as f32 / 6.0 - 1.0,
            ((2 * i + 1) % 13) as f32 / 6.0 - 1.0,
        ];
    }
    buffer.log_probs.fill(-2.0);
    let advantages: Vec<f32> = (0..transitions).map(|i| ((i % 7) as f32 - 3.0) / 2.0).collect();
    let returns: Vec<f32> = (0..transitions).map(|i| (i % 11) as f32).collect();
    let mut order: Vec<usize> = (0..transitions).collect();
    let mut rng = Pcg64Mcg::seed_from_u64(0);
    order.shuffle(&mut rng);
    let mut minibatches = order.chunks_exact(minibatch).cycle();
    // The training's own step; the KL stop is off so that every repetition
    // takes the whole step (gradient and Adam included).
    let cfg = PpoConfig {
        kl_stop_factor: f32::INFINITY,
        ..config.ppo.clone()
    };
    let mut adam = Adam::new(model.params.len(), cfg.learning_rate, cfg.adam_eps);
    let mut params = model.params.to_flat()?;
    let mut phases = UpdateTimes::default();
    let threads = cfg.gradient_threads();
    let mut step = |phases: &mut UpdateTimes| -> anyhow::Result<f64> {
        let t = Instant::now();
        let indices = minibatches.next().expect("an endless cycle");
        let mb = buffer.minibatch_parts(indices, &advantages, &returns, threads)?;
        phases.batch_s += t.elapsed().as_secs_f64();
        minibatch_step(&model, &mut adam, &mut params, &mb, &cfg, None, phases)?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    // A fresh process's first steps run slower than the rest: untimed, as
    // many as `bench/torch_step.py` takes.
    for _ in 0..WARM_UP_STEPS {
        step(&mut UpdateTimes::default())?;
    }
    let update_ms = median(
        &(0..reps)
            .map(|_| step(&mut phases))
            .collect::<anyhow::Result<Vec<_>>>()?,
    );
    let per_rep_ms = |s: f64| 1e3 * s / reps as f64;

    let infer = |b: usize| -> anyhow::Result<f64> {
        let g = GraphBatch::from_slices(&nodes[..b * n * NODE_FEATURES], &att[..b * n * n], n)?;
        model.act(&g)?;
        let times = (0..reps.max(50) * 4)
            .map(|_| {
                let t = Instant::now();
                model.act(&g).map(|_| t.elapsed().as_secs_f64() * 1e6)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(median(&times))
    };
    Ok(UpdateBench {
        update_ms,
        batch_ms: per_rep_ms(phases.batch_s),
        forward_ms: per_rep_ms(phases.forward_s),
        backward_ms: per_rep_ms(phases.backward_s),
        optimizer_ms: per_rep_ms(phases.optimizer_s),
        infer_us_b1: infer(1)?,
        infer_us_b16: infer(16)?,
        infer_us_b64: infer(LARGEST_ACT_BATCH)?,
        nodes: n,
        minibatch,
        threads,
        model: config.model.kind.name().to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_minibatch_smaller_than_the_timed_act_batches_is_measured() {
        let config = Config::default();
        let r = bench_update(&config, 8, 1).expect("eight graphs a minibatch");
        assert_eq!(r.minibatch, 8);
        assert!(r.update_ms > 0.0 && r.infer_us_b64 > 0.0, "{r:?}");
    }

    #[test]
    fn an_empty_minibatch_is_refused_by_name() {
        let err = bench_update(&Config::default(), 0, 1).unwrap_err().to_string();
        assert!(err.contains("--minibatch"), "{err}");
    }
}
