//! Actors on other hosts, over Zenoh (feature `zenoh`).
//!
//! The learner listens on a TCP endpoint; an actor host connects to it and
//! asks for a slot (`actor connect`). The run's keys, all under
//! `fam-hgnn/<run>/`, mirror the iceoryx2 services of [`crate::transport`]:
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
use serde::{Deserialize, Serialize};
use shm_types::{TrajectoryChunk, WeightsMessage, CHUNK_CAPACITY, LAYOUT_VERSION};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use crate::actor_process::{chunk_headers, load_weights, transition_of, ActorExit};
use crate::collector::{env_share, Collector, StepRecord, TransitionSink};
use crate::config::Config;
use crate::observation::GraphObservation;
use model::ActorCritic;

/// Session lease in milliseconds: a peer silent this long is dropped, with
/// its liveliness tokens (Zenoh's default is 10 s; the issue asks for a few).
pub const LEASE_MS: u64 = 2000;

/// The key of the learner's slot queryable.
pub const JOIN_KEY: &str = "fam-hgnn/join";

/// `fam-hgnn/<run>/<what>`.
pub fn key(run: &str, what: &str) -> String {
    format!("fam-hgnn/{run}/{what}")
}

fn zerr(e: impl std::fmt::Display) -> anyhow::Error {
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
    zenoh::open(c).wait().map_err(zerr)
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
            .map_err(zerr)?;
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

/// Writes the collector's steps into heap chunks and puts each full one.
struct WireSink<'a> {
    publisher: &'a zenoh::pubsub::Publisher<'a>,
    chunks: Vec<Box<TrajectoryChunk>>,
    steps_left: usize,
}

impl WireSink<'_> {
    fn send(&mut self, env: usize, next_value: f32) -> anyhow::Result<()> {
        let chunk = &mut self.chunks[env];
        if chunk.header.len == 0 {
            return Ok(());
        }
        chunk.header.next_value = next_value;
        chunk.header.sent_at_ns = shm_types::monotonic_ns();
        // Puts are dropped while no learner is reachable: the learner drops
        // the environments it no longer hears from, so that is what it expects.
        self.publisher
            .put(chunk.as_bytes().to_vec())
            .wait()
            .map_err(zerr)?;
        chunk.header.seq += 1;
        chunk.header.len = 0;
        Ok(())
    }
}

impl TransitionSink for WireSink<'_> {
    fn record(&mut self, env: usize, obs: &GraphObservation, s: &StepRecord) -> anyhow::Result<()> {
        let chunk = &mut self.chunks[env];
        chunk.transitions[chunk.header.len as usize] = transition_of(obs, s);
        chunk.header.len += 1;
        if chunk.header.len as usize == CHUNK_CAPACITY && self.steps_left > 1 {
            self.send(env, f32::NAN)?;
        }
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
        .map_err(zerr)?;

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
        .map_err(zerr)?;
    let publisher = session
        .declare_publisher(key(run, "chunks"))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zerr)?;

    let share = env_share(config.ppo.n_envs, slot.actors, k);
    let mut collector = Collector::new(&config, share.clone(), k as u64)?;
    let model = ActorCritic::new(&config.model)?;
    let hash = model.params.layout_hash();
    crate::say!(
        "remote actor {k} of run {run} (via {}): environments {share:?}, seed {}",
        opts.connect,
        config.run.seed
    );

    // One heap chunk per environment, reused every iteration.
    let mut sink = WireSink {
        publisher: &publisher,
        chunks: (0..collector.len())
            // SAFETY: every bit pattern of a chunk is valid.
            .map(|_| unsafe { Box::<TrajectoryChunk>::new_zeroed().assume_init() })
            .collect(),
        steps_left: 0,
    };
    let mut last_version: Option<u64> = None;
    let mut learner_seen = Instant::now();
    loop {
        let waiting_since = Instant::now();
        let mut last_query: Option<Instant> = None;
        let version = loop {
            if bad_layout.load(Ordering::Relaxed) {
                bail!("the learner of run {run} sends weights of another payload layout; rebuild both");
            }
            let first = weights.recv_timeout(Duration::from_millis(100)).ok();
            let mut newest = first
                .into_iter()
                .chain(weights.try_iter())
                .max_by_key(|w| w.version);
            // A late or reconnected actor may have missed the latest put: ask for it.
            if newest.is_none() && last_query.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                last_query = Some(Instant::now());
                newest = query_weights(&session, run);
            }
            if let Some(w) = newest {
                learner_seen = Instant::now();
                if w.version == shm_types::FINISHED_VERSION {
                    crate::say!("remote actor {k}: the learner finished the run");
                    return Ok(ActorExit::Finished);
                }
                if last_version.is_none_or(|v| w.version > v) {
                    load_weights(&model, hash, &w)?;
                    break w.version;
                }
            }
            if learner_seen.elapsed() > opts.learner_timeout {
                bail!(
                    "the learner of run {run} has been silent for {:?}; this actor stops",
                    opts.learner_timeout
                );
            }
        };
        last_version = Some(version);
        let weights_wait_ns = waiting_since.elapsed().as_nanos() as u64;

        // Fresh headers; the transitions past a header's `len` are never sent.
        for (chunk, header) in
            sink.chunks
                .iter_mut()
                .zip(chunk_headers(&collector, k, version, weights_wait_ns))
        {
            chunk.header = header;
        }
        sink.steps_left = config.ppo.n_steps;
        for _ in 0..config.ppo.n_steps {
            collector.step(&model, &mut sink)?;
            sink.steps_left -= 1;
        }
        let values = collector.values(&model)?;
        for (env, value) in values.into_iter().enumerate() {
            sink.send(env, value)?;
        }
    }
}
