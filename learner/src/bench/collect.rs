//! `learner bench-collect`: collection throughput of real actor processes
//! over iceoryx2, the learner only receiving (and republishing the same
//! weights under a new version after each iteration, so that the actors'
//! wait for weights is part of the figure, as in a run).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use model::config::Config;
use model::ActorCritic;
use serde::Serialize;

use crate::ppo::rollout::RolloutBuffer;
use crate::source::shm::ShmSource;
use crate::source::TransitionSource;

/// One measured point of the scaling curve.
#[derive(Debug, Clone, Serialize)]
pub struct CollectPoint {
    /// Actor processes.
    pub actors: usize,
    /// Environments each actor steps.
    pub envs_per_actor: usize,
    /// Steps per environment and iteration.
    pub steps: usize,
    /// Iterations timed (after one warm-up iteration).
    pub iterations: usize,
    /// Transitions received in the timed iterations.
    pub transitions: usize,
    /// Seconds they took.
    pub seconds: f64,
    /// All actors together.
    pub transitions_per_s: f64,
    /// Median chunk latency over the timed iterations, microseconds.
    pub chunk_p50_us: f64,
    /// Mean over the timed iterations of the actors' wait for weights, seconds.
    pub actor_wait_s: f64,
}

/// The `actor` binary next to this one.
pub fn actor_binary() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let actor = exe.with_file_name("actor");
    anyhow::ensure!(
        actor.exists(),
        "{} is missing: build both binaries (cargo build --release -p actor -p learner)",
        actor.display()
    );
    Ok(actor)
}

/// Measures one point: `actors` processes of `envs_per_actor` environments,
/// `steps` steps each per iteration, `iterations` timed iterations; the
/// services live under the run id `<run_prefix>-<actors>x<envs_per_actor>`.
pub fn measure(
    run_prefix: &str,
    base: &Config,
    actor_exe: &Path,
    actors: usize,
    envs_per_actor: usize,
    steps: usize,
    iterations: usize,
) -> anyhow::Result<CollectPoint> {
    anyhow::ensure!(actors >= 1 && envs_per_actor >= 1 && steps >= 1 && iterations >= 1);
    let mut config = base.clone();
    config.ppo.n_envs = actors * envs_per_actor;
    config.ppo.n_steps = steps;
    // No update runs here; the minibatch only has to fit the buffer.
    config.ppo.minibatch_size = config.ppo.minibatch_size.min(config.ppo.n_envs * steps);
    config.validate()?;
    let run = format!("{run_prefix}-{actors}x{envs_per_actor}");
    let config_path = std::env::temp_dir().join(format!("fam-hgnn-{run}.toml"));
    std::fs::write(&config_path, config.to_toml())?;
    let mut source = ShmSource::new(&config, &run, actors, Duration::from_secs(5))?;
    let mut children: Vec<Child> = (0..actors)
        .map(|k| {
            Command::new(actor_exe)
                .arg("--config")
                .arg(&config_path)
                .args(["run", "--run", &run, "--actor-id", &k.to_string()])
                .args(["--actors", &actors.to_string()])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .context("cannot start an actor")
        })
        .collect::<anyhow::Result<_>>()?;
    let result = (|| {
        let model = ActorCritic::new(&config.model)?;
        let mut buffer = RolloutBuffer::new(config.ppo.n_envs, steps, config.world.max_obstacles() + 2);
        // The warm-up iteration includes the actors' start.
        source.collect(&model, 0, &mut buffer)?;
        let (mut transitions, mut p50, mut wait) = (0usize, Vec::new(), 0.0);
        let start = Instant::now();
        for version in 1..=iterations as u64 {
            let c = source.collect(&model, version, &mut buffer)?;
            anyhow::ensure!(
                c.missing_envs.is_empty(),
                "an actor dropped out: {:?}",
                c.missing_envs
            );
            transitions += buffer.active_indices().len();
            if let Some(t) = c.transport {
                p50.push(t.chunk_p50_us);
                wait += t.actor_wait_s;
            }
        }
        let seconds = start.elapsed().as_secs_f64();
        p50.sort_by(f64::total_cmp);
        Ok(CollectPoint {
            actors,
            envs_per_actor,
            steps,
            iterations,
            transitions,
            seconds,
            transitions_per_s: transitions as f64 / seconds,
            chunk_p50_us: p50.get(p50.len() / 2).copied().unwrap_or(f64::NAN),
            actor_wait_s: wait / iterations as f64,
        })
    })();
    let _ = source.finish();
    drop(source);
    for mut c in children.drain(..) {
        let deadline = Instant::now() + Duration::from_secs(5);
        while c.try_wait()?.is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        if c.try_wait()?.is_none() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
    let _ = std::fs::remove_file(&config_path);
    let _ = actor::process::transport::cleanup_run(&run);
    result
}
