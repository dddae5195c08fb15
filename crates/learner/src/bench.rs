//! `learner bench-update`: the time of one PPO minibatch step and of an
//! actor-side forward pass, on graphs taken from real episodes.

use std::time::Instant;

use actor::config::Config;
use actor::fam::Fam;
use actor::observation::GraphObservation;
use actor::world::World;
use candle_core::{Device, Tensor};
use model::{ActorCritic, GraphBatch};
use serde::Serialize;
use shm_types::NODE_FEATURES;

use crate::adam::{clip_global_norm, Adam};
use crate::loss::minibatch_loss;

/// The measured times (medians).
#[derive(Debug, Clone, Serialize)]
pub struct UpdateBench {
    /// One minibatch step on 2048 graphs: forward, backward, clip, Adam; ms.
    pub update_ms: f64,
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
            world.step([(rng >> 40) as f32 / 8388608.0 - 1.0, 0.6]);
        }
        obs.observe(&world, &fam);
        obs.write_compact(
            &mut nodes[k * n * NODE_FEATURES..(k + 1) * n * NODE_FEATURES],
            &mut att[k * n * n..(k + 1) * n * n],
        );
    }
    Ok((nodes, att, n))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Measures `reps` minibatch steps and forward passes.
pub fn bench_update(config: &Config, minibatch: usize, reps: usize) -> anyhow::Result<UpdateBench> {
    let model = ActorCritic::new(&config.model)?;
    let (nodes, att, n) = sample_graphs(config, minibatch)?;
    let batch = GraphBatch::from_slices(&nodes, &att, n)?;
    let dev = Device::Cpu;
    let actions = Tensor::from_vec(
        (0..2 * minibatch)
            .map(|i| ((i % 13) as f32 - 6.0) / 6.0)
            .collect(),
        (minibatch, 2),
        &dev,
    )?;
    let old = Tensor::from_vec(vec![-2.0f32; minibatch], minibatch, &dev)?;
    let adv = Tensor::from_vec(
        (0..minibatch).map(|i| ((i % 7) as f32 - 3.0) / 2.0).collect(),
        minibatch,
        &dev,
    )?;
    let ret = Tensor::from_vec((0..minibatch).map(|i| (i % 11) as f32).collect(), minibatch, &dev)?;
    let mut adam = Adam::new(model.params.len(), 3e-4, 1e-5);
    let mut params = model.params.to_flat()?;
    let mut step = || -> anyhow::Result<f64> {
        let t = Instant::now();
        let out = model.forward(&batch)?;
        let log_prob = model.log_prob(&out.mean, &actions)?;
        let loss = minibatch_loss(&log_prob, &old, &adv, &out.value, &ret, 0.2, 0.5, None)?;
        let grads = loss.loss.backward()?;
        let mut flat = model.params.flat_grads(&grads)?;
        clip_global_norm(&mut flat, 0.5);
        adam.step(&mut params, &flat);
        model.params.set_flat(&params)?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    step()?;
    let update_ms = median((0..reps).map(|_| step()).collect::<anyhow::Result<_>>()?);

    let infer = |b: usize| -> anyhow::Result<f64> {
        let g = GraphBatch::from_slices(&nodes[..b * n * NODE_FEATURES], &att[..b * n * n], n)?;
        model.act(&g)?;
        let times = (0..reps.max(50) * 4)
            .map(|_| {
                let t = Instant::now();
                model.act(&g).map(|_| t.elapsed().as_secs_f64() * 1e6)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(median(times))
    };
    Ok(UpdateBench {
        update_ms,
        infer_us_b1: infer(1)?,
        infer_us_b16: infer(16)?,
        infer_us_b64: infer(64)?,
        nodes: n,
        minibatch,
    })
}
