//! `actor run`: one actor process of a run. It waits for the learner's
//! weights, steps its share of the environments with them (one batched
//! forward pass per step), writes every transition straight into a loaned
//! shared-memory chunk, sends and notifies when a chunk is full, and waits
//! for the next weights.

use std::mem::MaybeUninit;
use std::ptr::addr_of_mut;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use iceoryx2::prelude::*;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use model::ActorCritic;
use shm_types::{
    flags, ChunkHeader, TrajectoryChunk, Transition, WeightsMessage, CHUNK_CAPACITY, LAYOUT_VERSION,
};

use crate::collector::{env_share, Collector, StepRecord, TransitionSink};
use crate::config::Config;
use crate::observation::GraphObservation;
use crate::transport::{self, Ipc, Liveness, Sizing, WAIT_SLICE};
use crate::world::EndCause;

/// What identifies an actor within a run.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// The run id: the prefix of every service.
    pub run: String,
    /// This actor's index, `0..actors`.
    pub actor_id: usize,
    /// Actor processes in the run.
    pub actors: usize,
    /// How long to wait for a learner that has not appeared yet.
    pub startup_timeout: Duration,
    /// The payload layout version this process claims (a test hook; the
    /// build's own by default).
    pub layout_version: u32,
}

/// How an actor process ended without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorExit {
    /// Ctrl-C or SIGTERM.
    Terminated,
    /// The learner ended the run.
    Finished,
}

type Chunk = SampleMutUninit<Ipc, MaybeUninit<TrajectoryChunk>, ()>;

/// Writes the collector's steps into loaned chunks, one open chunk per environment.
struct ChunkSink<'a> {
    publisher: &'a iceoryx2::port::publisher::Publisher<Ipc, TrajectoryChunk, ()>,
    notifier: &'a iceoryx2::port::notifier::Notifier<Ipc>,
    open: Vec<Option<Chunk>>,
    fill: Vec<usize>,
    seq: Vec<u64>,
    header: Vec<ChunkHeader>,
    steps_left: usize,
}

impl ChunkSink<'_> {
    fn send(&mut self, env: usize, next_value: f32) -> anyhow::Result<()> {
        let Some(mut chunk) = self.open[env].take() else {
            return Ok(());
        };
        let len = self.fill[env];
        let ptr = chunk.payload_mut().as_mut_ptr();
        // SAFETY: `ptr` points at the loaned, properly aligned chunk; every
        // field is written before `assume_init`: the header here, the first
        // `len` transitions in `record`, and the rest zeroed now.
        unsafe {
            for i in len..CHUNK_CAPACITY {
                addr_of_mut!((*ptr).transitions[i]).write(Transition::ZERO);
            }
            let mut header = self.header[env];
            header.len = len as u32;
            header.seq = self.seq[env];
            header.next_value = next_value;
            header.sent_at_ns = shm_types::monotonic_ns();
            addr_of_mut!((*ptr).header).write(header);
            let chunk = chunk.assume_init();
            chunk
                .send()
                .map_err(|e| anyhow::anyhow!("cannot send a chunk: {e:?}"))?;
        }
        self.notifier
            .notify()
            .map_err(|e| anyhow::anyhow!("cannot notify the learner: {e:?}"))?;
        self.seq[env] += 1;
        self.fill[env] = 0;
        Ok(())
    }
}

impl TransitionSink for ChunkSink<'_> {
    fn record(&mut self, env: usize, obs: &GraphObservation, s: &StepRecord) -> anyhow::Result<()> {
        if self.open[env].is_none() {
            let chunk = self
                .publisher
                .loan_uninit()
                .map_err(|e| anyhow::anyhow!("cannot loan a chunk: {e:?}"))?;
            self.open[env] = Some(chunk);
        }
        let chunk = self.open[env].as_mut().expect("just loaned");
        let t = transition_of(obs, s);
        let i = self.fill[env];
        // SAFETY: `i < CHUNK_CAPACITY` (a full chunk is sent below); writes one
        // whole transition into the loaned memory.
        unsafe { addr_of_mut!((*chunk.payload_mut().as_mut_ptr()).transitions[i]).write(t) };
        self.fill[env] += 1;
        // A full chunk goes out at once, unless it is the segment's last: that
        // one waits for the bootstrap value of the next observation.
        if self.fill[env] == CHUNK_CAPACITY && self.steps_left > 1 {
            self.send(env, f32::NAN)?;
        }
        Ok(())
    }
}

/// The transition of one step, as it goes over any transport.
pub(crate) fn transition_of(obs: &GraphObservation, s: &StepRecord) -> Transition {
    let mut f = 0;
    if s.terminated {
        f |= flags::TERMINATED;
    }
    if s.truncated {
        f |= flags::TRUNCATED;
    }
    if s.collided_now {
        f |= flags::COLLIDED_NOW;
    }
    if let Some((record, cause)) = s.episode {
        if record.success {
            f |= flags::SUCCESS;
        }
        match cause {
            EndCause::Reached => f |= flags::REACHED,
            EndCause::OutOfMap => f |= flags::OUT_OF_MAP,
            EndCause::Timeout => {}
        }
    }
    Transition {
        nodes: obs.nodes,
        attention: obs.attention,
        action: s.action,
        log_prob: s.log_prob,
        value: s.value,
        reward: s.reward,
        truncation_value: s.truncation_value,
        n_obstacles: obs.n_obstacles as u32,
        flags: f,
    }
}

/// Loads the learner's weights into `model` (whose parameter layout hash is
/// `hash`), refusing another layout.
pub(crate) fn load_weights(model: &ActorCritic, hash: u64, w: &WeightsMessage) -> anyhow::Result<()> {
    anyhow::ensure!(
        w.param_layout_hash == hash && w.valid().len() == model.params.len(),
        "the learner's policy has another parameter layout ({:016x}, {} values) than this actor's \
         ({hash:016x}, {}): are both built from the same sources and config?",
        w.param_layout_hash,
        w.len,
        model.params.len()
    );
    model.params.set_flat(w.valid())?;
    Ok(())
}

/// The chunk header of each of `collector`'s environments for policy
/// `version` (sequence, length and values are filled at each send).
pub(crate) fn chunk_headers(
    collector: &Collector,
    actor_id: usize,
    version: u64,
    weights_wait_ns: u64,
) -> Vec<ChunkHeader> {
    (0..collector.len())
        .map(|e| ChunkHeader {
            layout_version: LAYOUT_VERSION,
            actor_id: actor_id as u32,
            env_id: collector.global_index(e) as u32,
            policy_version: version as u32,
            weights_wait_ns,
            ..ChunkHeader::default()
        })
        .collect()
}

/// Runs actor `opts.actor_id` of run `opts.run` until the learner is gone
/// (an error) or the process is asked to stop.
pub fn run_actor(config: &Config, opts: &ActorOptions) -> anyhow::Result<ActorExit> {
    let sizing = Sizing::new(config, opts.actors)?;
    anyhow::ensure!(
        opts.actor_id < opts.actors,
        "--actor-id {} is not below --actors {}",
        opts.actor_id,
        opts.actors
    );
    let run = opts.run.as_str();
    let node = transport::node(run, &format!("actor-{}", opts.actor_id))?;

    let layout = transport::layout(&node, run, sizing)?
        .subscriber_builder()
        .create()
        .map_err(debug)?;
    let weights = transport::weights(&node, run, sizing)?
        .subscriber_builder()
        .create()
        .map_err(debug)?;
    let chunk_service = transport::chunks(&node, run, sizing)?;
    let publisher = chunk_service
        .publisher_builder()
        .max_loaned_samples(sizing.envs_per_actor + 1)
        .create()
        .map_err(|e| anyhow::anyhow!("cannot create the chunk publisher: {e:?}"))?;
    let notifier = transport::event(&node, run, "chunk-ready", sizing)?
        .notifier_builder()
        .create()
        .map_err(debug)?;
    let listener = transport::event(&node, run, "weights-ready", sizing)?
        .listener_builder()
        .create()
        .map_err(debug)?;
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(debug)?;
    let guard = waitset.attach_notification(&listener).map_err(debug)?;

    let share = env_share(config.ppo.n_envs, opts.actors, opts.actor_id);
    let mut collector = Collector::new(config, share.clone(), opts.actor_id as u64)?;
    let model = ActorCritic::new(&config.model)?;
    let hash = model.params.layout_hash();
    crate::say!(
        "actor {} of run {run}: environments {share:?}, seed {}, layout v{}",
        opts.actor_id,
        config.run.seed,
        opts.layout_version
    );

    let started = Instant::now();
    let mut learner_seen = false;
    let mut layout_checked = false;
    let mut last_version: Option<u64> = None;
    let mut last_check = Instant::now();
    loop {
        // Wait for weights newer than the last ones acted with.
        let waiting_since = Instant::now();
        let mut newest: Option<u64> = None;
        loop {
            if !layout_checked {
                if let Some(v) = layout.receive().map_err(debug)? {
                    if *v != opts.layout_version {
                        bail!(
                            "payload layout mismatch: this actor has layout v{}, the learner of run {run} has v{}; \
                             rebuild both from the same sources",
                            opts.layout_version,
                            *v
                        );
                    }
                    layout_checked = true;
                }
            }
            while let Some(sample) = if layout_checked {
                weights.receive().map_err(debug)?
            } else {
                None
            } {
                let w = sample.payload();
                if w.version == shm_types::FINISHED_VERSION {
                    crate::say!("actor {}: the learner finished the run", opts.actor_id);
                    return Ok(ActorExit::Finished);
                }
                if last_version.is_none_or(|v| w.version > v) {
                    load_weights(&model, hash, w)?;
                    newest = Some(w.version);
                }
            }
            if newest.is_some() {
                break;
            }
            if !transport::wait_slice(&waitset, &guard, &listener)? {
                return Ok(ActorExit::Terminated);
            }
            check_learner(run, &mut learner_seen, started, opts.startup_timeout)?;
        }
        let version = newest.expect("set above");
        last_version = Some(version);
        let weights_wait_ns = waiting_since.elapsed().as_nanos() as u64;

        // Collect this actor's share of the iteration.
        let mut sink = ChunkSink {
            publisher: &publisher,
            notifier: &notifier,
            open: (0..collector.len()).map(|_| None).collect(),
            fill: vec![0; collector.len()],
            seq: vec![0; collector.len()],
            header: chunk_headers(&collector, opts.actor_id, version, weights_wait_ns),
            steps_left: config.ppo.n_steps,
        };
        for _ in 0..config.ppo.n_steps {
            collector.step(&model, &mut sink)?;
            sink.steps_left -= 1;
            if last_check.elapsed() >= WAIT_SLICE * 2 {
                last_check = Instant::now();
                check_learner(run, &mut learner_seen, started, opts.startup_timeout)?;
                if node.wait(Duration::ZERO).is_err() {
                    return Ok(ActorExit::Terminated);
                }
            }
        }
        let values = collector.values(&model)?;
        for (env, value) in values.into_iter().enumerate() {
            sink.send(env, value)?;
        }
    }
}

/// Fails once the learner is gone: dead, or absent after having been seen
/// (or never seen within the start-up timeout).
fn check_learner(run: &str, seen: &mut bool, started: Instant, startup: Duration) -> anyhow::Result<()> {
    match transport::liveness(run, "learner")? {
        Liveness::Alive => *seen = true,
        Liveness::Dead => bail!("the learner of run {run} died; this actor stops"),
        Liveness::Absent if *seen => bail!("the learner of run {run} is gone; this actor stops"),
        Liveness::Absent if started.elapsed() > startup => {
            bail!("no learner of run {run} appeared within {startup:?}; this actor stops")
        }
        Liveness::Absent => {}
    }
    Ok(())
}

fn debug(e: impl std::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("iceoryx2: {e:?}")
}

/// Parses the run id of the command line: a service-name-safe word.
pub fn check_run_id(run: &str) -> anyhow::Result<()> {
    let ok = !run.is_empty()
        && run.len() <= 64
        && run
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.');
    if !ok {
        bail!("--run `{run}` must be 1 to 64 letters, digits, '-', '_' or '.'");
    }
    Ok(())
}

/// Context for an actor's failure, naming the actor.
pub fn in_actor<T>(r: anyhow::Result<T>, opts: &ActorOptions) -> anyhow::Result<T> {
    r.with_context(|| format!("actor {} of run {}", opts.actor_id, opts.run))
}
