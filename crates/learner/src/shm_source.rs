//! The learner's side of the iceoryx2 transport: publish the weights, then
//! gather an iteration's chunks from every actor process.
//!
//! PPO stays on-policy: a chunk tagged with another policy version than the
//! one just published is dropped and counted. An actor that dies is noticed
//! on the next wait slice (its node shows dead or disappears); if no
//! replacement delivers its environments within `absent_after`, the
//! iteration completes without them.

use std::time::{Duration, Instant};

use actor::collector::{env_share, EpisodeRecord};
use actor::config::Config;
use actor::transport::{self, Ipc, Liveness, Sizing, WAIT_SLICE};
use anyhow::bail;
use hdrhistogram::Histogram;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use model::ActorCritic;
use serde::{Deserialize, Serialize};
use shm_types::{flags, TrajectoryChunk, WeightsMessage, CHUNK_CAPACITY, LAYOUT_VERSION, MAX_PARAMS};

use crate::rollout::RolloutBuffer;
use crate::source::{Collected, TransitionSource, TransportStats};

/// The learner's ports of a run.
pub struct ShmSource {
    run: String,
    sizing: Sizing,
    n_envs: usize,
    n_steps: usize,
    absent_after: Duration,
    // Drop order matters little, but the node outlives its ports.
    weights: Publisher<Ipc, WeightsMessage, ()>,
    weights_ready: Notifier<Ipc>,
    chunks: Subscriber<Ipc, TrajectoryChunk, ()>,
    chunk_ready: Listener<Ipc>,
    layout: Publisher<Ipc, u32, ()>,
    waitset: WaitSet<Ipc>,
    running: Running,
    _node: transport::RunNode,
}

/// Per environment, the episode in progress (its return and length so far).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Running {
    returns: Vec<f32>,
    lengths: Vec<u32>,
}

fn debug(e: impl std::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("iceoryx2: {e:?}")
}

impl ShmSource {
    /// Opens the run's services as its learner. Fails if another learner of
    /// the same run is alive.
    pub fn new(config: &Config, run: &str, actors: usize, absent_after: Duration) -> anyhow::Result<Self> {
        actor::actor_process::check_run_id(run)?;
        if transport::liveness(run, "learner")? == Liveness::Alive {
            bail!("a learner of run {run} is already running");
        }
        let sizing = Sizing::new(config, actors)?;
        let node = transport::node(run, "learner")?;
        let layout = transport::layout(&node, run, sizing)?
            .publisher_builder()
            .create()
            .map_err(debug)?;
        layout.send_copy(LAYOUT_VERSION).map_err(debug)?;
        let weights = transport::weights(&node, run, sizing)?
            .publisher_builder()
            .create()
            .map_err(debug)?;
        let weights_ready = transport::event(&node, run, "weights-ready", sizing)?
            .notifier_builder()
            .create()
            .map_err(debug)?;
        let chunks = transport::chunks(&node, run, sizing)?
            .subscriber_builder()
            .buffer_size(sizing.chunks_per_actor + 2)
            .create()
            .map_err(debug)?;
        let chunk_ready = transport::event(&node, run, "chunk-ready", sizing)?
            .listener_builder()
            .create()
            .map_err(debug)?;
        let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(debug)?;
        let n_envs = config.ppo.n_envs;
        Ok(Self {
            run: run.to_string(),
            sizing,
            n_envs,
            n_steps: config.ppo.n_steps,
            absent_after,
            weights,
            weights_ready,
            chunks,
            chunk_ready,
            layout,
            waitset,
            running: Running {
                returns: vec![0.0; n_envs],
                lengths: vec![0; n_envs],
            },
            _node: node,
        })
    }

    fn publish(&self, policy: &ActorCritic, version: u64) -> anyhow::Result<()> {
        self.send_weights(version, policy.params.layout_hash(), &policy.params.to_flat()?)
    }

    /// Writes a [`WeightsMessage`] in place in a loaned sample, sends it and
    /// wakes the actors.
    fn send_weights(&self, version: u64, param_layout_hash: u64, flat: &[f32]) -> anyhow::Result<()> {
        anyhow::ensure!(
            flat.len() <= MAX_PARAMS,
            "{} parameters exceed the payload's {MAX_PARAMS}",
            flat.len()
        );
        let mut sample = self.weights.loan_uninit().map_err(debug)?;
        let ptr = sample.payload_mut().as_mut_ptr();
        // SAFETY: every field of the loaned message is written before assume_init.
        unsafe {
            std::ptr::addr_of_mut!((*ptr).layout_version).write(LAYOUT_VERSION);
            std::ptr::addr_of_mut!((*ptr).len).write(flat.len() as u32);
            std::ptr::addr_of_mut!((*ptr).version).write(version);
            std::ptr::addr_of_mut!((*ptr).param_layout_hash).write(param_layout_hash);
            let params = std::ptr::addr_of_mut!((*ptr).params) as *mut f32;
            std::ptr::copy_nonoverlapping(flat.as_ptr(), params, flat.len());
            std::ptr::write_bytes(params.add(flat.len()), 0, MAX_PARAMS - flat.len());
            std::ptr::addr_of_mut!((*ptr).sent_at_ns).write(shm_types::monotonic_ns());
            sample.assume_init().send().map_err(debug)?;
        }
        self.weights_ready.notify().map_err(debug)?;
        Ok(())
    }
}

impl TransitionSource for ShmSource {
    fn collect(
        &mut self,
        policy: &ActorCritic,
        version: u64,
        buffer: &mut RolloutBuffer,
    ) -> anyhow::Result<Collected> {
        let start = Instant::now();
        anyhow::ensure!(
            buffer.n_envs == self.n_envs && buffer.n_steps == self.n_steps,
            "rollout buffer shape"
        );
        self.publish(policy, version)?;
        let publish_s = start.elapsed().as_secs_f64();
        let mut latency = Histogram::<u64>::new(3).expect("3 significant digits are valid");
        let mut actor_wait_ns: Vec<Option<u64>> = vec![None; self.sizing.actors];
        let chunks_per_env = self.n_steps.div_ceil(CHUNK_CAPACITY);
        let mut received = vec![vec![false; chunks_per_env]; self.n_envs];
        let mut done_envs = vec![false; self.n_envs];
        let mut missing = vec![false; self.n_envs];
        let mut stale = 0usize;
        // When each actor was last seen alive (or the collection started),
        // and whether its absence has been reported.
        let mut last_alive = vec![Instant::now(); self.sizing.actors];
        let mut reported = vec![false; self.sizing.actors];
        let guard = self
            .waitset
            .attach_notification(&self.chunk_ready)
            .map_err(debug)?;
        let mut last_check = Instant::now();
        while (0..self.n_envs).any(|e| !done_envs[e] && !missing[e]) {
            if !transport::wait_slice(&self.waitset, &guard, &self.chunk_ready)? {
                bail!("interrupted while waiting for the actors");
            }
            while let Some(sample) = self.chunks.receive().map_err(debug)? {
                let chunk = sample.payload();
                let h = chunk.header;
                if h.layout_version != LAYOUT_VERSION {
                    bail!(
                        "a chunk of payload layout v{} reached a learner of layout v{LAYOUT_VERSION}",
                        h.layout_version
                    );
                }
                let (env, seq) = (h.env_id as usize, h.seq as usize);
                if h.policy_version as u64 != version || env >= self.n_envs || seq >= chunks_per_env {
                    stale += 1;
                    continue;
                }
                let _ = latency.record(shm_types::monotonic_ns().saturating_sub(h.sent_at_ns) / 1000);
                if let Some(wait) = actor_wait_ns.get_mut(h.actor_id as usize) {
                    wait.get_or_insert(h.weights_wait_ns);
                }
                for (j, t) in chunk.valid().iter().enumerate() {
                    let step = seq * CHUNK_CAPACITY + j;
                    if step < self.n_steps {
                        buffer.record_transition(buffer.index(env, step), t)?;
                    }
                }
                received[env][seq] = true;
                if seq + 1 == chunks_per_env {
                    buffer.next_values[env] = h.next_value;
                }
                done_envs[env] = received[env].iter().all(|&r| r);
            }
            if last_check.elapsed() >= WAIT_SLICE {
                last_check = Instant::now();
                // Hands the history (layout, current weights) to actors that
                // connected since the last look.
                self.weights.update_connections().map_err(debug)?;
                self.layout.update_connections().map_err(debug)?;
                for (k, seen) in last_alive.iter_mut().enumerate() {
                    let share = env_share(self.n_envs, self.sizing.actors, k);
                    if share.clone().all(|e| done_envs[e] || missing[e]) {
                        continue;
                    }
                    let state = transport::liveness(&self.run, &format!("actor-{k}"))?;
                    if state == Liveness::Alive {
                        *seen = Instant::now();
                        reported[k] = false;
                        continue;
                    }
                    if !reported[k] {
                        reported[k] = true;
                        actor::say!(
                            "learner: actor {k} of run {} is {} (last seen {} ms ago); waiting up to {:?} for it",
                            self.run,
                            if state == Liveness::Dead { "dead, its resources cleaned" } else { "absent" },
                            seen.elapsed().as_millis(),
                            self.absent_after
                        );
                    }
                    if seen.elapsed() > self.absent_after {
                        actor::say!(
                            "learner: actor {k} of run {} is gone; iteration {} goes on without environments {share:?}",
                            self.run,
                            version + 1
                        );
                        for e in share {
                            missing[e] |= !done_envs[e];
                        }
                    }
                }
            }
        }
        drop(guard);
        for (active, missing) in buffer.active.iter_mut().zip(&missing) {
            *active = !missing;
        }
        anyhow::ensure!(
            buffer.active.iter().any(|&a| a),
            "every actor of run {} is gone",
            self.run
        );

        // Episodes, in (step, environment) order as the in-process source reports them.
        let mut episodes = Vec::new();
        for t in 0..self.n_steps {
            for e in (0..self.n_envs).filter(|&e| buffer.active[e]) {
                let i = buffer.index(e, t);
                self.running.returns[e] += buffer.rewards[i];
                self.running.lengths[e] += 1;
                if buffer.dones[i] {
                    episodes.push(EpisodeRecord {
                        episode_return: self.running.returns[e],
                        success: buffer.flags[i] & flags::SUCCESS != 0,
                        length: self.running.lengths[e],
                    });
                    self.running.returns[e] = 0.0;
                    self.running.lengths[e] = 0;
                }
            }
        }
        for e in (0..self.n_envs).filter(|&e| !buffer.active[e]) {
            // The replacement actor starts its environments afresh.
            self.running.returns[e] = 0.0;
            self.running.lengths[e] = 0;
        }
        let waits: Vec<f64> = actor_wait_ns
            .iter()
            .flatten()
            .map(|&ns| ns as f64 * 1e-9)
            .collect();
        Ok(Collected {
            episodes,
            seconds: start.elapsed().as_secs_f64(),
            stale_dropped: stale,
            missing_envs: (0..self.n_envs).filter(|&e| missing[e]).collect(),
            transport: Some(TransportStats {
                publish_s,
                actor_wait_s: waits.iter().sum::<f64>() / waits.len().max(1) as f64,
                chunk_p50_us: latency.value_at_quantile(0.5) as f64,
                chunk_p99_us: latency.value_at_quantile(0.99) as f64,
            }),
        })
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        // The reserved version tells every actor that the run is over.
        self.send_weights(shm_types::FINISHED_VERSION, 0, &[])?;
        // Stay until the actors have read it and left (at most a few seconds):
        // a sample dies with its publisher.
        let deadline = Instant::now() + Duration::from_secs(3);
        while Instant::now() < deadline {
            let mut any_alive = false;
            for k in 0..self.sizing.actors {
                any_alive |= transport::liveness(&self.run, &format!("actor-{k}"))? == Liveness::Alive;
            }
            if !any_alive {
                break;
            }
            self.weights.update_connections().map_err(debug)?;
            std::thread::sleep(WAIT_SLICE / 2);
        }
        Ok(())
    }

    fn save_state(&self) -> anyhow::Result<Vec<u8>> {
        Ok(postcard::to_stdvec(&self.running)?)
    }

    fn restore_state(&mut self, _state: &[u8]) -> anyhow::Result<()> {
        // Actor processes start their environments afresh on a relaunch, so
        // the episodes in progress start afresh too.
        self.running = Running {
            returns: vec![0.0; self.n_envs],
            lengths: vec![0; self.n_envs],
        };
        Ok(())
    }
}
