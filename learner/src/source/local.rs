//! [`LocalSource`]: the run's worlds stepped in the learner's own process.

use std::time::Instant;

use actor::collector::{Collector, StepRecord, TransitionSink};
use actor::world::observation::GraphObservation;
use model::config::Config;
use model::ActorCritic;

use super::{Collected, EpisodeRecord, TransitionSource};
use crate::ppo::rollout::RolloutBuffer;
use crate::train::stop;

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
            stop::check()?;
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
