//! `actor run`: one actor process of a run over iceoryx2 shared memory. Its
//! [`ActorLink`] writes every transition straight into a loaned chunk,
//! sends and notifies when one is full, and waits for the learner's weights
//! on a WaitSet.

use std::mem::MaybeUninit;
use std::ptr::addr_of_mut;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::waitset::{WaitSet, WaitSetGuard};
use model::config::Config;
use model::ActorCritic;
use shm_types::{ChunkHeader, TrajectoryChunk, Transition, WeightsMessage, CHUNK_CAPACITY};

use super::actor_loop::{load_weights, poison, run_actor_loop, ActorExit, ActorLink, WeightsEvent};
use super::transport::{self, ipc_error, Ipc, Liveness, Sizing, WAIT_SLICE};
use crate::collector::{env_share, Collector};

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
    /// A test hook: also send one malformed chunk per iteration, before a
    /// good one (the learner must refuse it and go on unchanged).
    pub poison: bool,
}

type Chunk = SampleMutUninit<Ipc, MaybeUninit<TrajectoryChunk>, ()>;

/// An actor's ports on the run's iceoryx2 services.
struct ShmLink<'a, 'g> {
    run: &'a str,
    opts: &'a ActorOptions,
    node: &'a transport::RunNode,
    layout: Subscriber<Ipc, u32, ()>,
    weights: Subscriber<Ipc, WeightsMessage, ()>,
    publisher: Publisher<Ipc, TrajectoryChunk, ()>,
    notifier: Notifier<Ipc>,
    listener: &'a Listener<Ipc>,
    waitset: &'a WaitSet<Ipc>,
    guard: &'a WaitSetGuard<'g, 'g, Ipc>,
    layout_checked: bool,
    learner_seen: bool,
    started: Instant,
    last_check: Instant,
    /// One open chunk per environment, with its fill and header.
    open: Vec<Option<Chunk>>,
    fill: Vec<usize>,
    header: Vec<ChunkHeader>,
}

impl ShmLink<'_, '_> {
    fn check_learner(&mut self) -> anyhow::Result<()> {
        check_learner(
            self.run,
            &mut self.learner_seen,
            self.started,
            self.opts.startup_timeout,
        )
    }

    /// Refuses a learner of another payload layout, once its layout is known.
    fn check_layout(&mut self) -> anyhow::Result<()> {
        if let Some(v) = self.layout.receive().map_err(ipc_error)? {
            if *v != self.opts.layout_version {
                bail!(
                    "payload layout mismatch: this actor has layout v{}, the learner of run {} has v{}; \
                     rebuild both from the same sources",
                    self.opts.layout_version,
                    self.run,
                    *v
                );
            }
            self.layout_checked = true;
        }
        Ok(())
    }
}

impl ShmLink<'_, '_> {
    /// The `--poison` test hook: a copy of a chunk about to be sent, with
    /// one defect ([`poison`]).
    fn send_poisoned(
        &mut self,
        header: ChunkHeader,
        good: &[Transition],
        next_value: f32,
    ) -> anyhow::Result<()> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| anyhow::anyhow!("cannot loan a chunk: {e:?}"))?;
        let ptr = sample.payload_mut().as_mut_ptr();
        let mut header = header;
        header.len = good.len() as u32;
        header.next_value = next_value;
        header.sent_at_ns = shm_types::monotonic_ns();
        let mut transitions = good.to_vec();
        poison(
            &mut header,
            &mut transitions,
            self.header[0].env_id,
            self.header.len(),
        );
        // SAFETY: every field of the loaned chunk is written before assume_init.
        unsafe {
            for (i, t) in transitions.iter().enumerate() {
                addr_of_mut!((*ptr).transitions[i]).write(*t);
            }
            for i in transitions.len()..CHUNK_CAPACITY {
                addr_of_mut!((*ptr).transitions[i]).write(Transition::ZERO);
            }
            addr_of_mut!((*ptr).header).write(header);
            sample
                .assume_init()
                .send()
                .map_err(|e| anyhow::anyhow!("cannot send a chunk: {e:?}"))?;
        }
        Ok(())
    }
}

impl ActorLink for ShmLink<'_, '_> {
    fn wait_for_weights(
        &mut self,
        model: &ActorCritic,
        newer_than: Option<u64>,
    ) -> anyhow::Result<WeightsEvent> {
        loop {
            if !self.layout_checked {
                self.check_layout()?;
            }
            let mut newest = None;
            // Weights count only once the learner's layout is known to match.
            let receive = |w: &Subscriber<Ipc, WeightsMessage, ()>| w.receive().map_err(ipc_error);
            while let Some(sample) = if self.layout_checked {
                receive(&self.weights)?
            } else {
                None
            } {
                let w = sample.payload();
                if w.version == shm_types::FINISHED_VERSION {
                    crate::say!("actor {}: the learner finished the run", self.opts.actor_id);
                    return Ok(WeightsEvent::Finished);
                }
                if newer_than.is_none_or(|v| w.version > v) {
                    load_weights(model, w)?;
                    newest = Some(w.version);
                }
            }
            if let Some(v) = newest {
                return Ok(WeightsEvent::Loaded(v));
            }
            if !transport::wait_slice(self.waitset, self.guard, self.listener)? {
                return Ok(WeightsEvent::Stop);
            }
            self.check_learner()?;
        }
    }

    fn begin_segment(&mut self, headers: Vec<ChunkHeader>) -> anyhow::Result<()> {
        self.open = (0..headers.len()).map(|_| None).collect();
        self.fill = vec![0; headers.len()];
        self.header = headers;
        Ok(())
    }

    fn write(&mut self, env: usize, t: &Transition) -> anyhow::Result<usize> {
        if self.open[env].is_none() {
            let chunk = self
                .publisher
                .loan_uninit()
                .map_err(|e| anyhow::anyhow!("cannot loan a chunk: {e:?}"))?;
            self.open[env] = Some(chunk);
        }
        let chunk = self.open[env].as_mut().expect("just loaned");
        let i = self.fill[env];
        // SAFETY: `i < CHUNK_CAPACITY` (the actor loop sends a full chunk);
        // writes one whole transition into the loaned memory.
        unsafe { addr_of_mut!((*chunk.payload_mut().as_mut_ptr()).transitions[i]).write(*t) };
        self.fill[env] += 1;
        Ok(self.fill[env])
    }

    fn send(&mut self, env: usize, next_value: f32) -> anyhow::Result<()> {
        let Some(mut chunk) = self.open[env].take() else {
            return Ok(());
        };
        let len = self.fill[env];
        let ptr = chunk.payload_mut().as_mut_ptr();
        if self.opts.poison && env == 0 && self.header[env].seq == 0 {
            // SAFETY: the first `len` transitions of the loaned chunk are written.
            let good = unsafe {
                std::slice::from_raw_parts(addr_of_mut!((*ptr).transitions) as *const Transition, len)
            };
            self.send_poisoned(self.header[env], good, next_value)?;
        }
        // SAFETY: `ptr` points at the loaned, properly aligned chunk; every
        // field is written before `assume_init`: the header here, the first
        // `len` transitions in `write`, and the rest zeroed now.
        unsafe {
            for i in len..CHUNK_CAPACITY {
                addr_of_mut!((*ptr).transitions[i]).write(Transition::ZERO);
            }
            let mut header = self.header[env];
            header.len = len as u32;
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
        self.header[env].seq += 1;
        self.fill[env] = 0;
        Ok(())
    }

    fn keep_going(&mut self) -> anyhow::Result<bool> {
        if self.last_check.elapsed() >= WAIT_SLICE * 2 {
            self.last_check = Instant::now();
            self.check_learner()?;
            if self.node.wait(Duration::ZERO).is_err() {
                return Ok(false);
            }
        }
        Ok(true)
    }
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
        .map_err(ipc_error)?;
    let weights = transport::weights(&node, run, sizing)?
        .subscriber_builder()
        .create()
        .map_err(ipc_error)?;
    let publisher = transport::chunks(&node, run, sizing)?
        .publisher_builder()
        .max_loaned_samples(sizing.envs_per_actor + 1)
        .create()
        .map_err(|e| anyhow::anyhow!("cannot create the chunk publisher: {e:?}"))?;
    let notifier = transport::notifier(&node, run, "chunk-ready", sizing)?;
    let listener = transport::listener(&node, run, "weights-ready", sizing)?;
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(ipc_error)?;
    let guard = waitset.attach_notification(&listener).map_err(ipc_error)?;

    let share = env_share(config.ppo.n_envs, opts.actors, opts.actor_id);
    let mut collector = Collector::new(config, share.clone(), opts.actor_id as u64)?;
    let model = ActorCritic::new(&config.model)?;
    crate::say!(
        "actor {} of run {run}: environments {share:?}, seed {}, layout v{}",
        opts.actor_id,
        config.run.seed,
        opts.layout_version
    );
    let mut link = ShmLink {
        run,
        opts,
        node: &node,
        layout,
        weights,
        publisher,
        notifier,
        listener: &listener,
        waitset: &waitset,
        guard: &guard,
        layout_checked: false,
        learner_seen: false,
        started: Instant::now(),
        last_check: Instant::now(),
        open: Vec::new(),
        fill: Vec::new(),
        header: Vec::new(),
    };
    run_actor_loop(
        &mut link,
        &mut collector,
        &model,
        opts.actor_id,
        config.ppo.n_steps,
    )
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
