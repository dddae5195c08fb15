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

use actor::collector::env_share;
use shm_types::Transition;

use crate::ppo::rollout::RolloutBuffer;
use crate::source::{Collected, EpisodeRecord, TransportStats};

/// What a run allows in a chunk. Every chunk is checked against it on
/// arrival, whichever transport brought it and whoever sent it: a chunk that
/// fails is dropped and counted against its actor, and nothing in it can
/// stop the learner or reach PPO.
#[derive(Debug, Clone)]
pub struct ChunkRules {
    /// Environments of the run.
    pub n_envs: usize,
    /// Actor slots of the run (local and remote).
    pub actors: usize,
    /// The fewest obstacles a scene of the run has.
    pub min_obstacles: usize,
    /// The most obstacles a scene of the run has.
    pub max_obstacles: usize,
    /// The range FAM's attention can take ([`model::config::FamConfig::attention_bounds`]).
    pub attention: (f32, f32),
}

impl ChunkRules {
    /// The rules of `config`'s run with `actors` actor slots.
    pub fn new(config: &model::config::Config, actors: usize) -> Self {
        let w = &config.world;
        Self {
            n_envs: config.ppo.n_envs,
            actors,
            min_obstacles: w.mixed_obstacles.first().copied().unwrap_or(w.obstacles),
            max_obstacles: w.max_obstacles(),
            // Nodes lie inside the map: no two are farther apart than its diagonal.
            attention: config
                .fam
                .attention_bounds(2.0 * std::f32::consts::SQRT_2 * w.map_limit),
        }
    }

    /// Why `chunk` (of policy version `version`, `chunks_per_env` a segment)
    /// is refused, or `None`: the header's layout and slot first, then every
    /// transition's contents.
    pub fn violation(&self, chunk: &TrajectoryChunk, chunks_per_env: usize) -> Option<String> {
        let h = &chunk.header;
        if h.layout_version != LAYOUT_VERSION {
            return Some(format!(
                "payload layout v{}, not v{LAYOUT_VERSION}",
                h.layout_version
            ));
        }
        let actor = h.actor_id as usize;
        if actor >= self.actors {
            return Some(format!(
                "actor id {actor} is no slot of the run's {}",
                self.actors
            ));
        }
        let env = h.env_id as usize;
        if !env_share(self.n_envs, self.actors, actor).contains(&env) {
            return Some(format!("environment {env} belongs to another actor"));
        }
        if h.len as usize > CHUNK_CAPACITY || h.len == 0 {
            return Some(format!("{} transitions in a chunk of {CHUNK_CAPACITY}", h.len));
        }
        let last = h.seq as usize + 1 == chunks_per_env;
        if (last && !h.next_value.is_finite()) || h.next_value.is_infinite() {
            return Some(format!("bootstrap value {}", h.next_value));
        }
        for (j, t) in chunk.valid().iter().enumerate() {
            if let Some(why) = self.transition_violation(t) {
                return Some(format!("transition {j}: {why}"));
            }
        }
        None
    }

    fn transition_violation(&self, t: &Transition) -> Option<String> {
        let k = t.n_obstacles as usize;
        if !(self.min_obstacles..=self.max_obstacles).contains(&k) {
            return Some(format!(
                "{k} obstacles, outside the run's {}..={}",
                self.min_obstacles, self.max_obstacles
            ));
        }
        let n = k + 2;
        if t.nodes[..n].iter().flatten().any(|v| !v.is_finite()) {
            return Some("a non-finite node feature".into());
        }
        let (lo, hi) = self.attention;
        if t.attention[..n]
            .iter()
            .flat_map(|row| &row[..n])
            .any(|a| !(lo..=hi).contains(a))
        {
            return Some(format!("an attention outside FAM's [{lo:.3}, {hi:.3}]"));
        }
        for (name, v) in [
            ("action", t.action[0]),
            ("action", t.action[1]),
            ("log-prob", t.log_prob),
            ("value", t.value),
            ("reward", t.reward),
            ("truncation value", t.truncation_value),
        ] {
            if !v.is_finite() {
                return Some(format!("{name} {v}"));
            }
        }
        if t.flags & !flags::ALL != 0 {
            return Some(format!("flags {:#x} outside {:#x}", t.flags, flags::ALL));
        }
        None
    }
}

/// How long an actor that sent refused chunks may still complete its
/// environments once every other one is in.
const REJECTING_GRACE: Duration = Duration::from_secs(1);

/// The chunks of one actor refused in a collection.
#[derive(Debug, Clone, PartialEq)]
pub struct Rejected {
    /// The actor the chunks named (`None`: no slot of the run).
    pub actor: Option<usize>,
    /// How many.
    pub chunks: usize,
    /// Why the first was refused.
    pub reason: String,
}

/// The bookkeeping of one collection with policy version `version`.
pub struct Gather {
    version: u64,
    rules: ChunkRules,
    rejected: Vec<Rejected>,
    rest_in_since: Option<Instant>,
    n_steps: usize,
    received: Vec<Vec<bool>>,
    done: Vec<bool>,
    missing: Vec<bool>,
    stale: usize,
    latency: Histogram<u64>,
    actor_wait_ns: Vec<Option<u64>>,
    /// When each actor's last chunk of this version was accepted.
    last_accepted: Vec<Option<Instant>>,
    started: Instant,
}

impl Gather {
    /// An empty collection of `buffer`'s shape, its chunks checked by `rules`.
    pub fn new(version: u64, buffer: &RolloutBuffer, rules: ChunkRules) -> Self {
        let chunks_per_env = buffer.n_steps.div_ceil(CHUNK_CAPACITY);
        let actors = rules.actors;
        Self {
            version,
            rules,
            rejected: Vec::new(),
            rest_in_since: None,
            n_steps: buffer.n_steps,
            received: vec![vec![false; chunks_per_env]; buffer.n_envs],
            done: vec![false; buffer.n_envs],
            missing: vec![false; buffer.n_envs],
            stale: 0,
            latency: Histogram::new(3).expect("3 significant digits are valid"),
            actor_wait_ns: vec![None; actors],
            last_accepted: vec![None; actors],
            started: Instant::now(),
        }
    }

    /// Writes a chunk's transitions into `buffer`. A chunk of another policy
    /// version is counted as stale and dropped; one that breaks the run's
    /// [`ChunkRules`], or repeats a sequence number, is counted as rejected
    /// against its actor and dropped.
    pub fn accept(&mut self, chunk: &TrajectoryChunk, buffer: &mut RolloutBuffer) -> anyhow::Result<()> {
        let h = chunk.header;
        if h.policy_version as u64 != self.version && h.layout_version == LAYOUT_VERSION {
            self.stale += 1;
            return Ok(());
        }
        let (env, seq) = (h.env_id as usize, h.seq as usize);
        let chunks_per_env = self.received.first().map_or(0, Vec::len);
        let reason = if seq >= chunks_per_env {
            Some(format!(
                "sequence number {seq} past the segment's {chunks_per_env} chunks"
            ))
        } else {
            self.rules.violation(chunk, chunks_per_env)
        }
        .or_else(|| self.received[env][seq].then(|| format!("a second chunk {seq} of environment {env}")));
        if let Some(reason) = reason {
            let actor = Some(h.actor_id as usize).filter(|&a| a < self.rules.actors);
            match self.rejected.iter_mut().find(|r| r.actor == actor) {
                Some(r) => r.chunks += 1,
                None => self.rejected.push(Rejected {
                    actor,
                    chunks: 1,
                    reason,
                }),
            }
            return Ok(());
        }
        let _ = self
            .latency
            .record(shm_types::monotonic_ns().saturating_sub(h.sent_at_ns) / 1000);
        if let Some(wait) = self.actor_wait_ns.get_mut(h.actor_id as usize) {
            wait.get_or_insert(h.weights_wait_ns);
        }
        if let Some(at) = self.last_accepted.get_mut(h.actor_id as usize) {
            *at = Some(Instant::now());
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

    /// Whether every environment is complete or given up. An actor that
    /// sent refused chunks gets a second to complete its environments once
    /// every other one is in; then they are given up, so that a live actor
    /// sending only bad chunks cannot hold the iteration up.
    pub fn complete(&mut self) -> bool {
        let settled = |g: &Self, e: usize| g.done[e] || g.missing[e];
        if (0..self.done.len()).all(|e| settled(self, e)) {
            return true;
        }
        let rejecting: Vec<usize> = self.rejected.iter().filter_map(|r| r.actor).collect();
        let (n_envs, actors) = (self.rules.n_envs, self.rules.actors);
        let owner = |e: usize| (0..actors).find(|&a| env_share(n_envs, actors, a).contains(&e));
        let rest_in = (0..self.done.len())
            .all(|e| settled(self, e) || owner(e).is_some_and(|a| rejecting.contains(&a)));
        if !rest_in || rejecting.is_empty() {
            self.rest_in_since = None;
            return false;
        }
        let since = *self.rest_in_since.get_or_insert_with(Instant::now);
        if since.elapsed() < REJECTING_GRACE {
            return false;
        }
        for e in 0..self.done.len() {
            self.missing[e] |= !self.done[e];
        }
        true
    }

    /// The policy version this collection gathers.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// How long actor `actor` has sent nothing of this collection: since its
    /// last accepted chunk, or since the collection began. An actor that is
    /// connected but silent this long has lost its chunks on the way.
    pub fn silent_for(&self, actor: usize) -> Duration {
        self.last_accepted
            .get(actor)
            .copied()
            .flatten()
            .unwrap_or(self.started)
            .elapsed()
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
            rejected: self.rejected,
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

    fn rules() -> ChunkRules {
        ChunkRules {
            n_envs: 4,
            actors: 2,
            min_obstacles: 3,
            max_obstacles: 5,
            attention: (-0.1, 1.0),
        }
    }

    /// A well-formed chunk of actor 1, environment 2, with `len` transitions.
    fn chunk(len: usize) -> Box<TrajectoryChunk> {
        // SAFETY: every bit pattern of a chunk is valid.
        let mut c = unsafe { Box::<TrajectoryChunk>::new_zeroed().assume_init() };
        c.header = shm_types::ChunkHeader {
            layout_version: LAYOUT_VERSION,
            actor_id: 1,
            env_id: 2,
            len: len as u32,
            next_value: 0.5,
            ..Default::default()
        };
        for t in &mut c.transitions[..len] {
            t.n_obstacles = 4;
            t.attention[0][2] = 0.3;
            t.flags = flags::TERMINATED | flags::SUCCESS;
        }
        c
    }

    #[test]
    fn every_kind_of_malformed_chunk_is_named() {
        let r = rules();
        assert_eq!(r.violation(&chunk(3), 1), None);
        type Defect = Box<dyn Fn(&mut TrajectoryChunk)>;
        let cases: Vec<(&str, Defect)> = vec![
            ("layout", Box::new(|c| c.header.layout_version += 1)),
            ("no slot", Box::new(|c| c.header.actor_id = 2)),
            ("another actor", Box::new(|c| c.header.env_id = 0)),
            ("transitions in a chunk", Box::new(|c| c.header.len = 0)),
            ("bootstrap value", Box::new(|c| c.header.next_value = f32::NAN)),
            ("6 obstacles", Box::new(|c| c.transitions[1].n_obstacles = 6)),
            ("2 obstacles", Box::new(|c| c.transitions[1].n_obstacles = 2)),
            (
                "node feature",
                Box::new(|c| c.transitions[2].nodes[5][1] = f32::INFINITY),
            ),
            (
                "attention outside",
                Box::new(|c| c.transitions[0].attention[3][1] = -0.2),
            ),
            (
                "attention outside",
                Box::new(|c| c.transitions[0].attention[0][3] = 1.5),
            ),
            ("reward NaN", Box::new(|c| c.transitions[0].reward = f32::NAN)),
            (
                "log-prob",
                Box::new(|c| c.transitions[0].log_prob = f32::NEG_INFINITY),
            ),
            ("action", Box::new(|c| c.transitions[0].action[1] = f32::NAN)),
            ("value", Box::new(|c| c.transitions[0].value = f32::NAN)),
            ("flags", Box::new(|c| c.transitions[0].flags = 1 << 12)),
        ];
        for (want, defect) in cases {
            let mut c = chunk(3);
            defect(&mut c);
            let why = r.violation(&c, 1).unwrap_or_else(|| panic!("`{want}` passed"));
            assert!(why.contains(want), "{want}: {why}");
        }
        // NaN marks a segment that goes on: refused only on the last chunk.
        let mut c = chunk(3);
        c.header.next_value = f32::NAN;
        assert_eq!(r.violation(&c, 2), None);
        // Beyond the node count, the padding is not looked at.
        let mut c = chunk(3);
        c.transitions[0].nodes[10][0] = f32::NAN;
        assert_eq!(r.violation(&c, 1), None);
    }

    #[test]
    fn refused_chunks_are_counted_by_actor_and_never_reach_the_buffer() {
        let mut buffer = RolloutBuffer::new(4, 3, 7);
        let mut g = Gather::new(0, &buffer, rules());
        let mut bad = chunk(3);
        bad.transitions[1].reward = f32::NAN;
        g.accept(&bad, &mut buffer).unwrap();
        g.accept(&bad, &mut buffer).unwrap();
        assert!(buffer.rewards.iter().all(|r| r.is_finite()));
        g.accept(&chunk(3), &mut buffer).unwrap();
        g.accept(&chunk(3), &mut buffer).unwrap();
        assert_eq!(g.rejected.len(), 1);
        assert_eq!(g.rejected[0].actor, Some(1));
        assert_eq!(g.rejected[0].chunks, 3, "two bad ones and a repeat");
        assert!(g.done[2], "the good chunk counted");
    }

    #[test]
    fn an_actor_s_silence_counts_from_its_last_accepted_chunk() {
        let mut buffer = RolloutBuffer::new(4, 3, 7);
        let mut g = Gather::new(0, &buffer, rules());
        std::thread::sleep(Duration::from_millis(30));
        assert!(g.silent_for(1) >= Duration::from_millis(30), "since the start");
        // A refused chunk is no word of this collection.
        let mut bad = chunk(3);
        bad.transitions[1].reward = f32::NAN;
        g.accept(&bad, &mut buffer).unwrap();
        assert!(g.silent_for(1) >= Duration::from_millis(30));
        g.accept(&chunk(3), &mut buffer).unwrap();
        assert!(g.silent_for(1) < Duration::from_millis(30), "since its chunk");
        assert!(
            g.silent_for(0) >= Duration::from_millis(30),
            "the other actor said nothing"
        );
    }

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
