//! Actors on other hosts, over Zenoh (feature `zenoh`).
//!
//! The learner listens on a TCP endpoint; an actor host connects to it and
//! asks for a slot (`actor connect`). The run's keys, all under
//! `fam-hgnn/<run>/`, mirror the iceoryx2 services of [`crate::process::transport`]:
//! - `chunks`: trajectory chunks, actors -> learner, each the bytes of a
//!   [`TrajectoryChunk`] (its byte view, layout version checked on arrival);
//! - `weights`: the bytes of a [`WeightsMessage`], learner -> actors, with a
//!   queryable on the same key for the latest version, so that an actor that
//!   joins late or reconnects gets the current policy at once;
//! - `actors/<k>`: the liveliness token of remote actor `k`, `learner` the
//!   learner's: a killed process or a cut link drops the token within the
//!   session lease ([`LEASE_MS`]).
//!
//! `fam-hgnn/join` (outside any run) is the learner's queryable that hands a
//! connecting actor its slot, the run id and the run's resolved config, so
//! that an actor host needs the same build, not the same files.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use model::config::Config;
use model::ActorCritic;
use serde::{Deserialize, Serialize};
use shm_types::{ChunkHeader, TrajectoryChunk, Transition, WeightsMessage, LAYOUT_VERSION};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use super::actor_loop::{load_weights, poison, run_actor_loop, ActorExit, ActorLink, WeightsEvent};
use crate::collector::{env_share, Collector};

/// Session lease in milliseconds: a peer silent this long is dropped, with
/// its liveliness tokens (Zenoh's default is 10 s; the issue asks for a few).
pub const LEASE_MS: u64 = 2000;

/// The key of the learner's slot queryable.
pub const JOIN_KEY: &str = "fam-hgnn/join";

/// `fam-hgnn/<run>/<what>`.
pub fn key(run: &str, what: &str) -> String {
    format!("fam-hgnn/{run}/{what}")
}

/// A Zenoh error as an [`anyhow::Error`] that says where it came from.
pub fn zenoh_error(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

/// A Zenoh session that listens on `listen` (the learner) or connects to
/// `connect` (an actor host), TCP only, without multicast scouting (so that
/// two runs on one network never find each other) and with [`LEASE_MS`].
pub fn open_session(listen: Option<&str>, connect: Option<&str>) -> anyhow::Result<zenoh::Session> {
    // Zenoh's own diagnostics, with RUST_LOG (for example RUST_LOG=zenoh=info).
    zenoh::try_init_log_from_env();
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    for endpoint in listen.iter().chain(connect.iter()) {
        anyhow::ensure!(
            endpoint.starts_with("tcp/") && endpoint[4..].contains(':'),
            "`{endpoint}` is not a TCP endpoint: write tcp/ADDRESS:PORT"
        );
    }
    match (listen, connect) {
        (Some(l), None) => {
            set(&mut c, "mode", "\"peer\"".into())?;
            set(&mut c, "listen/endpoints", format!("[\"{l}\"]"))?;
        }
        (None, Some(to)) => {
            set(&mut c, "mode", "\"client\"".into())?;
            set(&mut c, "connect/endpoints", format!("[\"{to}\"]"))?;
            // Keep trying while the learner is not up yet, and after a lost link.
            set(&mut c, "connect/timeout_ms", "-1".into())?;
            set(&mut c, "connect/exit_on_failure", "false".into())?;
        }
        _ => bail!("a session either listens or connects"),
    }
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "transport/link/tx/lease", LEASE_MS.to_string())?;
    set(&mut c, "transport/link/tx/keep_alive", "4".into())?;
    zenoh::open(c).wait().map_err(zenoh_error)
}

/// What the learner tells a joining actor.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JoinReply {
    /// The run id (the key prefix).
    pub run: String,
    /// The actor id this host's process takes.
    pub actor_id: usize,
    /// Actor processes of the run, local and remote together.
    pub actors: usize,
    /// The learner's payload layout version.
    pub layout_version: u32,
    /// The run's resolved config, TOML.
    pub config: String,
}

/// How a remote actor reaches its learner.
#[derive(Debug, Clone)]
pub struct RemoteOptions {
    /// `tcp/ADDRESS:PORT` of the learner's `--listen`.
    pub connect: String,
    /// How long to keep trying to join, and to wait for a learner that went
    /// silent (its link may come back), before giving up.
    pub learner_timeout: Duration,
    /// A test hook: also put one malformed chunk per iteration.
    pub poison: bool,
}

/// Asks the learner for a slot until one is given or `timeout` passes.
fn join(session: &zenoh::Session, timeout: Duration) -> anyhow::Result<JoinReply> {
    let started = Instant::now();
    let mut last_refusal = String::new();
    while started.elapsed() < timeout {
        let replies = session
            .get(JOIN_KEY)
            .timeout(Duration::from_secs(1))
            .wait()
            .map_err(zenoh_error)?;
        while let Ok(reply) = replies.recv() {
            match reply.result() {
                Ok(sample) => {
                    let bytes = sample.payload().to_bytes();
                    return serde_json::from_slice(&bytes).context("the learner's join reply");
                }
                Err(e) => last_refusal = String::from_utf8_lossy(&e.payload().to_bytes()).into_owned(),
            }
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    if last_refusal.is_empty() {
        bail!("no learner answered within {timeout:?}")
    }
    bail!("the learner refused: {last_refusal}")
}

/// The latest weights from the learner's queryable, if it answers.
fn query_weights(session: &zenoh::Session, run: &str) -> Option<Box<WeightsMessage>> {
    let replies = session
        .get(key(run, "weights"))
        .timeout(Duration::from_millis(500))
        .wait()
        .ok()?;
    let reply = replies.recv().ok()?;
    let sample = reply.result().ok()?;
    WeightsMessage::from_bytes(&sample.payload().to_bytes()).ok()
}

/// A remote actor's side of the Zenoh session: the weights it hears of, and
/// one heap chunk per environment, reused every segment.
struct ZenohLink<'a> {
    session: &'a zenoh::Session,
    run: &'a str,
    actor_id: usize,
    learner_timeout: Duration,
    weights: crossbeam_channel::Receiver<Box<WeightsMessage>>,
    bad_layout: Arc<AtomicBool>,
    publisher: zenoh::pubsub::Publisher<'a>,
    chunks: Vec<Box<TrajectoryChunk>>,
    learner_seen: Instant,
    poison: bool,
}

impl ActorLink for ZenohLink<'_> {
    fn wait_for_weights(
        &mut self,
        model: &ActorCritic,
        newer_than: Option<u64>,
    ) -> anyhow::Result<WeightsEvent> {
        let mut last_query: Option<Instant> = None;
        loop {
            if self.bad_layout.load(Ordering::Relaxed) {
                bail!(
                    "the learner of run {} sends weights of another payload layout; rebuild both",
                    self.run
                );
            }
            let first = self.weights.recv_timeout(Duration::from_millis(100)).ok();
            let mut newest = first
                .into_iter()
                .chain(self.weights.try_iter())
                .max_by_key(|w| w.version);
            // A late or reconnected actor may have missed the latest put: ask for it.
            if newest.is_none() && last_query.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                last_query = Some(Instant::now());
                newest = query_weights(self.session, self.run);
            }
            if let Some(w) = newest {
                self.learner_seen = Instant::now();
                if w.version == shm_types::FINISHED_VERSION {
                    crate::say!("remote actor {}: the learner finished the run", self.actor_id);
                    return Ok(WeightsEvent::Finished);
                }
                if newer_than.is_none_or(|v| w.version > v) {
                    load_weights(model, &w)?;
                    return Ok(WeightsEvent::Loaded(w.version));
                }
            }
            if self.learner_seen.elapsed() > self.learner_timeout {
                bail!(
                    "the learner of run {} has been silent for {:?}; this actor stops",
                    self.run,
                    self.learner_timeout
                );
            }
        }
    }

    fn begin_segment(&mut self, headers: Vec<ChunkHeader>) -> anyhow::Result<()> {
        // Fresh headers; the transitions past a header's `len` are never sent.
        for (chunk, header) in self.chunks.iter_mut().zip(headers) {
            chunk.header = header;
        }
        Ok(())
    }

    fn write(&mut self, env: usize, t: &Transition) -> anyhow::Result<usize> {
        let chunk = &mut self.chunks[env];
        chunk.transitions[chunk.header.len as usize] = *t;
        chunk.header.len += 1;
        Ok(chunk.header.len as usize)
    }

    fn send(&mut self, env: usize, next_value: f32) -> anyhow::Result<()> {
        let (first_env, share) = (self.chunks[0].header.env_id, self.chunks.len());
        let chunk = &mut self.chunks[env];
        if chunk.header.len == 0 {
            return Ok(());
        }
        chunk.header.next_value = next_value;
        chunk.header.sent_at_ns = shm_types::monotonic_ns();
        if self.poison && env == 0 && chunk.header.seq == 0 {
            let mut bad = TrajectoryChunk::from_bytes(chunk.as_bytes()).expect("a chunk's own bytes");
            let len = bad.header.len as usize;
            poison(&mut bad.header, &mut bad.transitions[..len], first_env, share);
            self.publisher
                .put(bad.as_bytes().to_vec())
                .wait()
                .map_err(zenoh_error)?;
        }
        // Puts are dropped while no learner is reachable: the learner drops
        // the environments it no longer hears from, so that is what it expects.
        self.publisher
            .put(chunk.as_bytes().to_vec())
            .wait()
            .map_err(zenoh_error)?;
        chunk.header.seq += 1;
        chunk.header.len = 0;
        Ok(())
    }
}

/// Runs one remote actor: joins the learner at `opts.connect`, then acts as
/// `actor run` does, over Zenoh, until the learner finishes the run (or stays
/// silent past `opts.learner_timeout`).
pub fn run_remote_actor(opts: &RemoteOptions) -> anyhow::Result<ActorExit> {
    let session = open_session(None, Some(&opts.connect))?;
    let slot = join(&session, opts.learner_timeout)?;
    if slot.layout_version != LAYOUT_VERSION {
        bail!(
            "payload layout mismatch: this actor has layout v{LAYOUT_VERSION}, the learner of run {} has v{}; \
             rebuild both from the same sources",
            slot.run,
            slot.layout_version
        );
    }
    let config = Config::from_toml(&slot.config).context("the learner's config")?;
    let (run, k) = (slot.run.as_str(), slot.actor_id);
    let _token = session
        .liveliness()
        .declare_token(key(run, &format!("actors/{k}")))
        .wait()
        .map_err(zenoh_error)?;

    // The newest weights, from the subscriber or from a query.
    let (tx, weights) = crossbeam_channel::bounded::<Box<WeightsMessage>>(8);
    let bad_layout = Arc::new(AtomicBool::new(false));
    let flag = bad_layout.clone();
    let _weights_sub = session
        .declare_subscriber(key(run, "weights"))
        .callback(
            move |sample| match WeightsMessage::from_bytes(&sample.payload().to_bytes()) {
                Ok(w) => {
                    let _ = tx.try_send(w);
                }
                Err(_) => flag.store(true, Ordering::Relaxed),
            },
        )
        .wait()
        .map_err(zenoh_error)?;
    let publisher = session
        .declare_publisher(key(run, "chunks"))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zenoh_error)?;

    let share = env_share(config.ppo.n_envs, slot.actors, k);
    let mut collector = Collector::new(&config, share.clone(), k as u64)?;
    let model = ActorCritic::new(&config.model)?;
    crate::say!(
        "remote actor {k} of run {run} (via {}): environments {share:?}, seed {}",
        opts.connect,
        config.run.seed
    );
    let mut link = ZenohLink {
        session: &session,
        run,
        actor_id: k,
        learner_timeout: opts.learner_timeout,
        weights,
        bad_layout,
        publisher,
        chunks: (0..collector.len())
            // SAFETY: every bit pattern of a chunk is valid.
            .map(|_| unsafe { Box::<TrajectoryChunk>::new_zeroed().assume_init() })
            .collect(),
        learner_seen: Instant::now(),
        poison: opts.poison,
    };
    run_actor_loop(&mut link, &mut collector, &model, k, config.ppo.n_steps)
}
