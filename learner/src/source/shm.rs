//! The learner's side of the iceoryx2 transport: publish the weights, then
//! gather an iteration's chunks from every actor process.
//!
//! PPO stays on-policy: a chunk tagged with another policy version than the
//! one just published is dropped and counted. An actor that dies is noticed
//! on the next wait slice (its node shows dead or disappears); if no
//! replacement delivers its environments within `absent_after`, the
//! iteration completes without them.

use std::time::{Duration, Instant};

use actor::collector::env_share;
use actor::process::transport::{self, ipc_error, Ipc, Liveness, Sizing, WAIT_SLICE};
use anyhow::{bail, Context};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use model::config::Config;
use model::ActorCritic;
use shm_types::{TrajectoryChunk, WeightsMessage, LAYOUT_VERSION, MAX_PARAMS};

use crate::ppo::rollout::RolloutBuffer;
use crate::source::gather::{ChunkRules, EpisodeTracker, Gather, Presence, Verdict};
use crate::source::{Collected, TransitionSource};
use crate::train::stop::{self, Interrupted};

/// The learner's ports of a run.
pub struct ShmSource {
    run: String,
    sizing: Sizing,
    n_envs: usize,
    n_steps: usize,
    rules: ChunkRules,
    absent_after: Duration,
    // Drop order matters little, but the node outlives its ports.
    weights: Publisher<Ipc, WeightsMessage, ()>,
    weights_ready: Notifier<Ipc>,
    chunks: Subscriber<Ipc, TrajectoryChunk, ()>,
    chunk_ready: Listener<Ipc>,
    layout: Publisher<Ipc, u32, ()>,
    waitset: WaitSet<Ipc>,
    episodes: EpisodeTracker,
    _node: transport::RunNode,
}

impl ShmSource {
    /// Opens the run's services as its learner. Fails if another learner of
    /// the same run is alive.
    pub fn new(config: &Config, run: &str, actors: usize, absent_after: Duration) -> anyhow::Result<Self> {
        actor::process::shm::check_run_id(run)?;
        if transport::liveness(run, "learner")? == Liveness::Alive {
            bail!("a learner of run {run} is already running");
        }
        let sizing = Sizing::new(config, actors)?;
        let node = transport::node(run, "learner")?;
        let layout = transport::layout(&node, run, sizing)?
            .publisher_builder()
            .create()
            .map_err(ipc_error)?;
        layout.send_copy(LAYOUT_VERSION).map_err(ipc_error)?;
        let weights = transport::weights(&node, run, sizing)?
            .publisher_builder()
            .create()
            .map_err(ipc_error)?;
        let weights_ready = transport::notifier(&node, run, "weights-ready", sizing)?;
        let chunks = transport::chunks(&node, run, sizing)?
            .subscriber_builder()
            .buffer_size(sizing.chunks_per_actor + 2)
            .create()
            .map_err(ipc_error)?;
        let chunk_ready = transport::listener(&node, run, "chunk-ready", sizing)?;
        let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(ipc_error)?;
        let n_envs = config.ppo.n_envs;
        Ok(Self {
            run: run.to_string(),
            sizing,
            n_envs,
            n_steps: config.ppo.n_steps,
            rules: ChunkRules::new(config, actors),
            absent_after,
            weights,
            weights_ready,
            chunks,
            chunk_ready,
            layout,
            waitset,
            episodes: EpisodeTracker::new(n_envs),
            _node: node,
        })
    }

    pub(crate) fn publish(&self, policy: &ActorCritic, version: u64) -> anyhow::Result<()> {
        let flat = policy.params.to_flat()?;
        if let Some(name) = policy.params.first_non_finite(&flat) {
            bail!("refusing to publish weights whose parameter `{name}` is not finite");
        }
        self.send_weights(version, policy.params.layout_hash(), &flat)
    }

    /// Writes a [`WeightsMessage`] in place in a loaned sample, sends it and
    /// wakes the actors.
    fn send_weights(&self, version: u64, param_layout_hash: u64, flat: &[f32]) -> anyhow::Result<()> {
        anyhow::ensure!(
            flat.len() <= MAX_PARAMS,
            "{} parameters exceed the payload's {MAX_PARAMS}",
            flat.len()
        );
        let mut sample = self.weights.loan_uninit().map_err(ipc_error)?;
        WeightsMessage::write_in_place(sample.payload_mut(), version, param_layout_hash, flat);
        // SAFETY: `write_in_place` initialised the whole message.
        unsafe { sample.assume_init() }.send().map_err(ipc_error)?;
        self.weights_ready.notify().map_err(ipc_error)?;
        Ok(())
    }
}

impl ShmSource {
    /// Moves every chunk that has arrived into `gather`.
    pub(crate) fn drain(&self, gather: &mut Gather, buffer: &mut RolloutBuffer) -> anyhow::Result<()> {
        while let Some(sample) = self.chunks.receive().map_err(ipc_error)? {
            gather.accept(sample.payload(), buffer)?;
        }
        Ok(())
    }

    /// Waits at most `timeout` for a chunk's wake-up call, then drains.
    #[cfg_attr(not(feature = "zenoh"), allow(dead_code))]
    /// Returns `false` on a termination request (SIGTERM, Ctrl-C).
    pub(crate) fn receive(
        &self,
        timeout: Duration,
        gather: &mut Gather,
        buffer: &mut RolloutBuffer,
    ) -> anyhow::Result<bool> {
        self.chunk_ready.timed_wait(|_| {}, timeout).map_err(ipc_error)?;
        self.drain(gather, buffer)?;
        Ok(self._node.wait(Duration::ZERO).is_ok())
    }

    /// Looks at the actors of `presence` (ids `0..presence.len()`, of
    /// `n_actors` in the run) whose environments are still awaited: hands the
    /// history (layout, current weights) to ports that connected since the
    /// last look, and gives up the environments of an actor absent for
    /// longer than `absent_after`.
    pub(crate) fn check_actors(
        &self,
        gather: &mut Gather,
        presence: &mut [Presence],
        n_actors: usize,
        version: u64,
    ) -> anyhow::Result<()> {
        self.weights.update_connections().map_err(ipc_error)?;
        self.layout.update_connections().map_err(ipc_error)?;
        for (k, seen) in presence.iter_mut().enumerate() {
            let share = env_share(self.n_envs, n_actors, k);
            if !gather.awaits(share.clone()) {
                continue;
            }
            let state = transport::liveness(&self.run, &format!("actor-{k}"))?;
            match seen.observe(state == Liveness::Alive, self.absent_after) {
                Verdict::Alive | Verdict::Back | Verdict::Waiting => {}
                // Gone earlier in this collection: already given up.
                Verdict::StillGone => gather.give_up(share),
                Verdict::Lost => actor::say!(
                    "learner: actor {k} of run {} is {} (last seen {} ms ago); waiting up to {:?} for it",
                    self.run,
                    if state == Liveness::Dead {
                        "dead, its resources cleaned"
                    } else {
                        "absent"
                    },
                    seen.absent_ms(),
                    self.absent_after
                ),
                Verdict::Gone => {
                    actor::say!(
                        "learner: actor {k} of run {} is gone; iteration {} goes on without environments {share:?}",
                        self.run,
                        version + 1
                    );
                    gather.give_up(share);
                }
            }
        }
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
        let mut gather = Gather::new(version, buffer, self.rules.clone());
        // Each actor counts as seen when the collection starts.
        let mut presence = vec![Presence::now(); self.sizing.actors];
        let guard = self
            .waitset
            .attach_notification(&self.chunk_ready)
            .map_err(ipc_error)?;
        let mut last_check = Instant::now();
        while !gather.complete() {
            if !transport::wait_slice(&self.waitset, &guard, &self.chunk_ready)? {
                return Err(Interrupted.into());
            }
            stop::check()?;
            self.drain(&mut gather, buffer)?;
            if last_check.elapsed() >= WAIT_SLICE {
                last_check = Instant::now();
                self.check_actors(&mut gather, &mut presence, self.sizing.actors, version)?;
            }
        }
        drop(guard);
        gather
            .finish(buffer, &mut self.episodes, publish_s)
            .with_context(|| format!("run {}", self.run))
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
            self.weights.update_connections().map_err(ipc_error)?;
            std::thread::sleep(WAIT_SLICE / 2);
        }
        Ok(())
    }

    fn save_state(&self) -> anyhow::Result<Vec<u8>> {
        self.episodes.save_state()
    }

    fn restore_state(&mut self, _state: &[u8]) -> anyhow::Result<()> {
        self.episodes.restart();
        Ok(())
    }
}
