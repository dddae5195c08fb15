//! One iteration's chunks, whichever transport they came by: which
//! environments are complete, which are given up, what was stale, and the
//! episodes they finished. Both actor transports ([`super::shm`] and,
//! with the `zenoh` feature, `zenoh_source`) feed one [`Gather`], so PPO sees
//! the same stream however the actors are spread.

use std::ops::Range;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use shm_types::{flags, TrajectoryChunk, CHUNK_CAPACITY, LAYOUT_VERSION};

use crate::ppo::rollout::RolloutBuffer;
use crate::source::{Collected, EpisodeRecord, TransportStats};

/// The bookkeeping of one collection with policy version `version`.
pub struct Gather {
    version: u64,
    n_steps: usize,
    received: Vec<Vec<bool>>,
    done: Vec<bool>,
    missing: Vec<bool>,
    stale: usize,
    latency: Histogram<u64>,
    actor_wait_ns: Vec<Option<u64>>,
    started: Instant,
}

impl Gather {
    /// An empty collection of `buffer`'s shape from `actors` actors.
    pub fn new(version: u64, buffer: &RolloutBuffer, actors: usize) -> Self {
        let chunks_per_env = buffer.n_steps.div_ceil(CHUNK_CAPACITY);
        Self {
            version,
            n_steps: buffer.n_steps,
            received: vec![vec![false; chunks_per_env]; buffer.n_envs],
            done: vec![false; buffer.n_envs],
            missing: vec![false; buffer.n_envs],
            stale: 0,
            latency: Histogram::new(3).expect("3 significant digits are valid"),
            actor_wait_ns: vec![None; actors],
            started: Instant::now(),
        }
    }

    /// Writes a chunk's transitions into `buffer`. A chunk of another policy
    /// version, or naming an environment or sequence number outside the run,
    /// is counted as stale and dropped.
    pub fn accept(&mut self, chunk: &TrajectoryChunk, buffer: &mut RolloutBuffer) -> anyhow::Result<()> {
        let h = chunk.header;
        anyhow::ensure!(
            h.layout_version == LAYOUT_VERSION,
            "a chunk of payload layout v{} reached a learner of layout v{LAYOUT_VERSION}",
            h.layout_version
        );
        let (env, seq) = (h.env_id as usize, h.seq as usize);
        if h.policy_version as u64 != self.version
            || env >= self.done.len()
            || seq >= self.received[env].len()
        {
            self.stale += 1;
            return Ok(());
        }
        let _ = self
            .latency
            .record(shm_types::monotonic_ns().saturating_sub(h.sent_at_ns) / 1000);
        if let Some(wait) = self.actor_wait_ns.get_mut(h.actor_id as usize) {
            wait.get_or_insert(h.weights_wait_ns);
        }
        for (j, t) in chunk.valid().iter().enumerate() {
            let step = seq * CHUNK_CAPACITY + j;
            if step < self.n_steps {
                buffer.record_transition(buffer.index(env, step), t)?;
            }
        }
        self.received[env][seq] = true;
        if seq + 1 == self.received[env].len() {
            buffer.next_values[env] = h.next_value;
        }
        self.done[env] = self.received[env].iter().all(|&r| r);
        Ok(())
    }

    /// Whether every environment is complete or given up.
    pub fn complete(&self) -> bool {
        self.done.iter().zip(&self.missing).all(|(&d, &m)| d || m)
    }

    /// Whether some environment of `share` is still awaited.
    pub fn awaits(&self, share: Range<usize>) -> bool {
        share.into_iter().any(|e| !self.done[e] && !self.missing[e])
    }

    /// Gives up the environments of `share` not yet complete.
    pub fn give_up(&mut self, share: Range<usize>) {
        for e in share {
            self.missing[e] |= !self.done[e];
        }
    }

    /// Ends the collection: marks the given-up environments inactive in
    /// `buffer` and reports the finished episodes.
    pub fn finish(
        self,
        buffer: &mut RolloutBuffer,
        episodes: &mut EpisodeTracker,
        publish_s: f64,
    ) -> anyhow::Result<Collected> {
        for (active, missing) in buffer.active.iter_mut().zip(&self.missing) {
            *active = !missing;
        }
        anyhow::ensure!(buffer.active.iter().any(|&a| a), "every actor is gone");
        let waits: Vec<f64> = self
            .actor_wait_ns
            .iter()
            .flatten()
            .map(|&ns| ns as f64 * 1e-9)
            .collect();
        Ok(Collected {
            episodes: episodes.track(buffer),
            seconds: self.started.elapsed().as_secs_f64(),
            stale_dropped: self.stale,
            missing_envs: (0..self.missing.len()).filter(|&e| self.missing[e]).collect(),
            transport: Some(TransportStats {
                publish_s,
                actor_wait_s: waits.iter().sum::<f64>() / waits.len().max(1) as f64,
                chunk_p50_us: self.latency.value_at_quantile(0.5) as f64,
                chunk_p99_us: self.latency.value_at_quantile(0.99) as f64,
            }),
        })
    }
}

/// Per environment, the episode in progress (its return and length so far),
/// so that episodes spanning iterations are reported whole.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EpisodeTracker {
    returns: Vec<f32>,
    lengths: Vec<u32>,
}

impl EpisodeTracker {
    /// No episode in progress in any of `n_envs` environments.
    pub fn new(n_envs: usize) -> Self {
        Self {
            returns: vec![0.0; n_envs],
            lengths: vec![0; n_envs],
        }
    }

    /// The episodes in progress, for a checkpoint.
    pub fn save_state(&self) -> anyhow::Result<Vec<u8>> {
        Ok(postcard::to_stdvec(self)?)
    }

    /// Forgets the episodes in progress: actor processes start their
    /// environments afresh on a relaunch, so a resumed run does too.
    pub fn restart(&mut self) {
        *self = Self::new(self.returns.len());
    }

    /// The episodes that ended in `buffer`, in (step, environment) order as
    /// the in-process source reports them. An inactive environment starts
    /// afresh: its actor's replacement begins new episodes.
    fn track(&mut self, buffer: &RolloutBuffer) -> Vec<EpisodeRecord> {
        let mut episodes = Vec::new();
        for t in 0..buffer.n_steps {
            for e in (0..buffer.n_envs).filter(|&e| buffer.active[e]) {
                let i = buffer.index(e, t);
                self.returns[e] += buffer.rewards[i];
                self.lengths[e] += 1;
                if buffer.dones[i] {
                    episodes.push(EpisodeRecord {
                        episode_return: self.returns[e],
                        success: buffer.flags[i] & flags::SUCCESS != 0,
                        length: self.lengths[e],
                    });
                    self.returns[e] = 0.0;
                    self.lengths[e] = 0;
                }
            }
        }
        for e in (0..buffer.n_envs).filter(|&e| !buffer.active[e]) {
            self.returns[e] = 0.0;
            self.lengths[e] = 0;
        }
        episodes
    }
}

/// When an actor was last seen alive, and whether its absence was reported.
#[derive(Debug, Clone, Copy)]
pub struct Presence {
    last_alive: Instant,
    reported: bool,
    given_up: bool,
}

/// What [`Presence::observe`] concluded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Alive now.
    Alive,
    /// Alive again after its absence was reported.
    Back,
    /// Absent for the first time since it was last alive.
    Lost,
    /// Still absent, not yet for `absent_after`.
    Waiting,
    /// Absent for longer than `absent_after`: give its environments up.
    Gone,
    /// Still absent after [`Verdict::Gone`] was reported.
    StillGone,
}

impl Presence {
    /// Seen alive now.
    pub fn now() -> Self {
        Self {
            last_alive: Instant::now(),
            reported: false,
            given_up: false,
        }
    }

    /// Records whether the actor is alive now.
    pub fn observe(&mut self, alive: bool, absent_after: Duration) -> Verdict {
        if alive {
            self.last_alive = Instant::now();
            self.given_up = false;
            return if std::mem::take(&mut self.reported) {
                Verdict::Back
            } else {
                Verdict::Alive
            };
        }
        if !self.reported {
            self.reported = true;
            return Verdict::Lost;
        }
        if self.last_alive.elapsed() > absent_after {
            if std::mem::replace(&mut self.given_up, true) {
                Verdict::StillGone
            } else {
                Verdict::Gone
            }
        } else {
            Verdict::Waiting
        }
    }

    /// Milliseconds since it was last seen alive.
    pub fn absent_ms(&self) -> u128 {
        self.last_alive.elapsed().as_millis()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presence_reports_loss_once_then_gives_up_after_the_delay() {
        let mut p = Presence::now();
        let after = Duration::from_millis(30);
        assert_eq!(p.observe(true, after), Verdict::Alive);
        assert_eq!(p.observe(false, after), Verdict::Lost);
        assert_eq!(p.observe(false, after), Verdict::Waiting);
        std::thread::sleep(Duration::from_millis(40));
        assert_eq!(p.observe(false, after), Verdict::Gone);
        assert_eq!(p.observe(false, after), Verdict::StillGone);
        assert_eq!(p.observe(true, after), Verdict::Back);
        assert_eq!(p.observe(true, after), Verdict::Alive);
    }
}
