//! Where transitions come from. PPO asks a [`TransitionSource`] for one
//! iteration of on-policy transitions and knows nothing of how they were
//! made: stepped here ([`LocalSource`]) or gathered from actor processes
//! ([`crate::shm_source::ShmSource`]).

use std::time::Instant;

pub use actor::collector::EpisodeRecord;
use actor::collector::{Collector, StepRecord, TransitionSink};
use actor::config::Config;
use actor::observation::GraphObservation;
use model::ActorCritic;

use crate::rollout::RolloutBuffer;

/// What a collection reports besides the transitions.
#[derive(Debug, Clone, Default)]
pub struct Collected {
    /// Episodes that ended during the collection, in (step, environment) order.
    pub episodes: Vec<EpisodeRecord>,
    /// Seconds it took.
    pub seconds: f64,
    /// Chunks dropped for being of an old policy version (transports only).
    pub stale_dropped: usize,
    /// Environments whose transitions are missing from this iteration (an
    /// actor died and did not come back in time); PPO skips them.
    pub missing_envs: Vec<usize>,
    /// How the transport fared (transports only).
    pub transport: Option<TransportStats>,
}

/// What a transport measured during one collection.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TransportStats {
    /// Seconds to write and send the weights.
    pub publish_s: f64,
    /// Mean over the actors of how long each waited for these weights.
    pub actor_wait_s: f64,
    /// Chunk latency (an actor's send to the learner holding the chunk),
    /// median and 99th percentile, microseconds.
    pub chunk_p50_us: f64,
    /// See `chunk_p50_us`.
    pub chunk_p99_us: f64,
}

/// A source of on-policy transitions.
pub trait TransitionSource {
    /// Fills `buffer` with one iteration of transitions collected with `policy`
    /// (whose parameters are at version `version`).
    fn collect(
        &mut self,
        policy: &ActorCritic,
        version: u64,
        buffer: &mut RolloutBuffer,
    ) -> anyhow::Result<Collected>;

    /// The source's state, for a checkpoint (empty where a source keeps none).
    fn save_state(&self) -> anyhow::Result<Vec<u8>>;

    /// Continues from a saved state.
    fn restore_state(&mut self, state: &[u8]) -> anyhow::Result<()>;

    /// The run is over: let the producers know.
    fn finish(&mut self) -> anyhow::Result<()> {
        Ok(())
    }
}

/// Steps every environment of the run in this process, as actor 0 of 1.
pub struct LocalSource {
    collector: Collector,
    n_steps: usize,
}

impl LocalSource {
    /// The environments of `config`, each at the start of its first episode.
    pub fn new(config: &Config) -> anyhow::Result<Self> {
        Ok(Self {
            collector: Collector::new(config, 0..config.ppo.n_envs, 0)?,
            n_steps: config.ppo.n_steps,
        })
    }
}

/// Writes a collector's steps at time `t` into a rollout buffer.
struct BufferSink<'a> {
    buffer: &'a mut RolloutBuffer,
    t: usize,
    episodes: &'a mut Vec<EpisodeRecord>,
}

impl TransitionSink for BufferSink<'_> {
    fn record(&mut self, env: usize, obs: &GraphObservation, s: &StepRecord) -> anyhow::Result<()> {
        let i = self.buffer.index(env, self.t);
        self.buffer.record_action(i, obs, s.action, s.log_prob, s.value);
        self.buffer
            .record_outcome(i, s.reward, s.terminated || s.truncated, s.truncation_value);
        if let Some((record, _)) = s.episode {
            self.episodes.push(record);
        }
        Ok(())
    }
}

impl TransitionSource for LocalSource {
    fn collect(
        &mut self,
        policy: &ActorCritic,
        _version: u64,
        buffer: &mut RolloutBuffer,
    ) -> anyhow::Result<Collected> {
        let start = Instant::now();
        anyhow::ensure!(
            buffer.n_envs == self.collector.len() && buffer.n_steps == self.n_steps,
            "the rollout buffer is shaped for {} x {} transitions, the source makes {} x {}",
            buffer.n_envs,
            buffer.n_steps,
            self.collector.len(),
            self.n_steps
        );
        let mut episodes = Vec::new();
        for t in 0..self.n_steps {
            let mut sink = BufferSink {
                buffer,
                t,
                episodes: &mut episodes,
            };
            self.collector.step(policy, &mut sink)?;
        }
        buffer.next_values = self.collector.values(policy)?;
        Ok(Collected {
            episodes,
            seconds: start.elapsed().as_secs_f64(),
            ..Default::default()
        })
    }

    fn save_state(&self) -> anyhow::Result<Vec<u8>> {
        self.collector.save_state()
    }

    fn restore_state(&mut self, bytes: &[u8]) -> anyhow::Result<()> {
        self.collector.restore_state(bytes)
    }
}
