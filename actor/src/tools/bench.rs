//! `actor bench-env`: single-thread throughput of the world, alone and with
//! the graph observation and FAM a policy needs.

use std::time::{Duration, Instant};

use serde::Serialize;

use crate::world::fam::Fam;
use crate::world::observation::GraphObservation;
use crate::world::World;
use model::config::Config;

/// Steps per second of one world on one thread.
#[derive(Debug, Clone, Serialize)]
pub struct EnvBench {
    /// Obstacle count.
    pub obstacles: usize,
    /// The world alone: step, rewards, resets.
    pub env_steps_per_s: f64,
    /// The world plus the node features and the FAM attention of every edge.
    pub env_fam_steps_per_s: f64,
}

/// Runs each variant for `seconds` (after a short warm-up) and reports its rate.
pub fn bench_env(config: &Config, obstacles: usize, seconds: Duration) -> anyhow::Result<EnvBench> {
    let mut cfg = config.world.clone();
    cfg.obstacles = obstacles;
    let fam = Fam::new(&config.fam);
    let mut world = World::new(&cfg, &config.reward)?;
    let mut obs = GraphObservation::default();
    let budget = seconds;
    let warmup = (seconds / 10).min(Duration::from_millis(500));

    let mut world_only = |w: &mut World, _: &mut GraphObservation| {
        std::hint::black_box(w.position());
    };
    rate(&mut world, &mut obs, warmup, &mut world_only);
    let env_steps_per_s = rate(&mut world, &mut obs, budget, &mut world_only);

    let mut with_fam = |w: &mut World, o: &mut GraphObservation| {
        o.observe(w, &fam);
        std::hint::black_box(&o.attention);
    };
    rate(&mut world, &mut obs, warmup, &mut with_fam);
    let env_fam_steps_per_s = rate(&mut world, &mut obs, budget, &mut with_fam);
    Ok(EnvBench {
        obstacles,
        env_steps_per_s,
        env_fam_steps_per_s,
    })
}

/// Steps `world` under pseudo-random actions for `budget`, observing with
/// `observe` before each step; returns steps per second.
fn rate(
    world: &mut World,
    obs: &mut GraphObservation,
    budget: Duration,
    observe: &mut dyn FnMut(&mut World, &mut GraphObservation),
) -> f64 {
    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    let mut episode = 0u64;
    let mut steps = 0u64;
    let start = Instant::now();
    loop {
        // Check the clock every 1024 steps only: it costs more than a step.
        for _ in 0..1024 {
            if world.is_done() {
                episode += 1;
                world.reset(episode);
            }
            observe(world, obs);
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let a = [
                (rng & 0xFFFF) as f32 / 32768.0 - 1.0,
                ((rng >> 16) & 0xFFFF) as f32 / 32768.0 - 1.0,
            ];
            std::hint::black_box(world.step(a).expect("a finite action"));
        }
        steps += 1024;
        let elapsed = start.elapsed();
        if elapsed >= budget {
            return steps as f64 / elapsed.as_secs_f64();
        }
    }
}
