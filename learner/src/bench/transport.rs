//! `learner bench-transport`: one-way latency of the two messages of a run,
//! through iceoryx2 and, side by side in the same run, through a
//! Unix-domain socket, so that the gain of zero-copy is a measured ratio.
//!
//! - A trajectory chunk (a full one, 256 transitions, ~450 KB), from an
//!   actor's `send` to the learner holding it, the learner's WaitSet wake-up
//!   included.
//! - A weights broadcast, from the learner's `send` to each actor holding
//!   the policy.
//!
//! Each message is timed on its own: the receiver acknowledges it before the
//! next is sent (ping-pong), so no queue builds up. The clock is
//! [`shm_types::monotonic_ns`], stamped by the sender just before sending
//! and read by the receiver once it holds the message.
//!
//! The iceoryx2 side uses the run's own services and ports
//! ([`actor::transport`]). The socket side does what a copying transport
//! must: the sender serialises the payload into a buffer (its bytes, the
//! cheapest serialisation there is) and writes it, the receiver reads it and
//! deserialises it into the payload struct.
//!
//! Every process is a copy of this binary: the peers run the hidden
//! `bench-transport-peer` command.
//!
//! Beside the transports, the learner's check of every arriving chunk
//! ([`ChunkRules::violation`]) is timed on a full chunk of a real world's
//! transitions: the cost each chunk pays on top of its transport.

use std::io::{Read, Write};
use std::mem::{size_of, MaybeUninit};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::ptr::addr_of_mut;
use std::time::{Duration, Instant};

use crate::source::gather::ChunkRules;
use actor::process::transport::{self, ipc_error, Ipc, Sizing};
use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use model::config::Config;
use model::ActorCritic;
use serde::Serialize;
use shm_types::{monotonic_ns, ChunkHeader, TrajectoryChunk, Transition, WeightsMessage, CHUNK_CAPACITY};

/// How long any side waits for its peer before it gives up.
const PEER_TIMEOUT: Duration = Duration::from_secs(20);

/// The latency distribution of one message kind over one transport, microseconds.
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    /// Messages timed (after the warm-up).
    pub count: u64,
    /// Median.
    pub p50_us: f64,
    /// 90th percentile.
    pub p90_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// 99.9th percentile.
    pub p999_us: f64,
    /// Largest.
    pub max_us: f64,
    /// Mean.
    pub mean_us: f64,
}

impl Percentiles {
    /// The summary of a histogram of nanoseconds.
    pub fn of(h: &Histogram<u64>) -> Self {
        let us = |ns: u64| ns as f64 / 1000.0;
        Self {
            count: h.len(),
            p50_us: us(h.value_at_quantile(0.5)),
            p90_us: us(h.value_at_quantile(0.9)),
            p99_us: us(h.value_at_quantile(0.99)),
            p999_us: us(h.value_at_quantile(0.999)),
            max_us: us(h.max()),
            mean_us: h.mean() / 1000.0,
        }
    }
}

/// One message kind through both transports.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// Through iceoryx2 shared memory.
    pub iceoryx2: Percentiles,
    /// Through a Unix-domain socket, serialised.
    pub uds: Percentiles,
}

/// What `bench-transport` reports.
#[derive(Debug, Clone, Serialize)]
pub struct TransportReport {
    /// Messages of each kind sent per transport (warm-up included).
    pub messages: usize,
    /// Receivers of the weights broadcast.
    pub actors: usize,
    /// Bytes of a chunk on the wire (the socket) or in shared memory.
    pub chunk_bytes: usize,
    /// Bytes of the policy's parameters (the socket's weights message).
    pub weights_bytes: usize,
    /// Actor send -> learner holds the chunk.
    pub chunk: Comparison,
    /// Learner send -> each actor holds the weights (every actor's samples together).
    pub weights: Comparison,
    /// The learner's check of one arriving chunk (a valid one: every
    /// transition is read).
    pub chunk_check: Percentiles,
}

/// The peer roles, one per child process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PeerRole {
    /// Sends chunks over iceoryx2.
    ShmChunkSender,
    /// Receives weights over iceoryx2.
    ShmWeightsReceiver,
    /// Sends chunks over the socket.
    UdsChunkSender,
    /// Receives weights over the socket.
    UdsWeightsReceiver,
}

/// A peer's arguments (the hidden command's).
#[derive(Debug, Clone, clap::Args)]
pub struct PeerArgs {
    /// What this peer does.
    #[arg(long)]
    pub role: PeerRole,
    /// The run id of the iceoryx2 services.
    #[arg(long)]
    pub run: String,
    /// This peer's index.
    #[arg(long)]
    pub peer: usize,
    /// Peers of the same role.
    #[arg(long)]
    pub peers: usize,
    /// Messages to expect or send.
    #[arg(long)]
    pub messages: usize,
    /// The socket (socket roles only).
    #[arg(long)]
    pub socket: Option<PathBuf>,
    /// Where a receiver writes its latencies (little-endian u64 nanoseconds).
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs the whole benchmark: `messages` of each kind per transport,
/// weights to `actors` receivers; `warmup` first messages are not timed.
/// Every service lives under the run id `run`.
pub fn run(run: &str, messages: usize, actors: usize, warmup: usize) -> anyhow::Result<TransportReport> {
    anyhow::ensure!(
        messages > warmup,
        "--messages must exceed the warm-up of {warmup}"
    );
    anyhow::ensure!((1..=32).contains(&actors), "--actors must be 1 to 32");
    actor::process::shm::check_run_id(run)?;
    transport::quiet_logging();
    let run = run.to_string();
    let scratch = std::env::temp_dir().join(format!("fam-hgnn-{run}"));
    std::fs::create_dir_all(&scratch)?;
    let result = (|| {
        let model = ActorCritic::new(&Config::default().model)?;
        let flat = model.params.to_flat()?;
        let ctx = Bench {
            run: run.clone(),
            scratch: scratch.clone(),
            messages,
            warmup,
        };
        let chunk_shm = ctx.shm_chunks()?;
        let chunk_uds = ctx.uds_chunks()?;
        let weights_shm = ctx.shm_weights(actors, &flat)?;
        let weights_uds = ctx.uds_weights(actors, &flat)?;
        let chunk_check = chunk_check(messages)?;
        Ok(TransportReport {
            messages,
            actors,
            chunk_bytes: size_of::<TrajectoryChunk>(),
            weights_bytes: WEIGHTS_HEADER + 4 * flat.len(),
            chunk: Comparison {
                iceoryx2: Percentiles::of(&chunk_shm),
                uds: Percentiles::of(&chunk_uds),
            },
            weights: Comparison {
                iceoryx2: Percentiles::of(&weights_shm),
                uds: Percentiles::of(&weights_uds),
            },
            chunk_check: Percentiles::of(&chunk_check),
        })
    })();
    let _ = std::fs::remove_dir_all(&scratch);
    let _ = transport::cleanup_run(&run);
    result
}

/// [`ChunkRules::violation`] timed `reps` times on one full chunk of the
/// paper's world (one environment, the initial policy), as an actor fills it.
fn chunk_check(reps: usize) -> anyhow::Result<Histogram<u64>> {
    use actor::collector::{Collector, StepRecord, TransitionSink};
    use actor::world::observation::GraphObservation;

    struct Fill(Box<TrajectoryChunk>);
    impl TransitionSink for Fill {
        fn record(&mut self, _: usize, obs: &GraphObservation, s: &StepRecord) -> anyhow::Result<()> {
            let h = &mut self.0.header;
            self.0.transitions[h.len as usize] = actor::process::actor_loop::transition_of(obs, s);
            h.len += 1;
            Ok(())
        }
    }
    let config = Config::default();
    let model = ActorCritic::new(&config.model)?;
    let mut collector = Collector::new(&config, 0..1, 0)?;
    // SAFETY: every bit pattern of a chunk is valid.
    let mut fill = Fill(unsafe { Box::<TrajectoryChunk>::new_zeroed().assume_init() });
    fill.0.header = ChunkHeader {
        layout_version: shm_types::LAYOUT_VERSION,
        ..Default::default()
    };
    for _ in 0..CHUNK_CAPACITY {
        collector.step(&model, &mut fill)?;
    }
    let rules = ChunkRules::new(&config, 1);
    let chunks_per_env = config.ppo.n_steps / CHUNK_CAPACITY;
    if let Some(why) = rules.violation(&fill.0, chunks_per_env) {
        bail!("the benchmark's chunk is refused: {why}");
    }
    let mut hist = new_histogram();
    for _ in 0..reps {
        let start = monotonic_ns();
        let verdict = std::hint::black_box(rules.violation(std::hint::black_box(&fill.0), chunks_per_env));
        hist.record(monotonic_ns().saturating_sub(start))?;
        debug_assert!(verdict.is_none());
    }
    Ok(hist)
}

/// What every part of the benchmark shares.
struct Bench {
    run: String,
    scratch: PathBuf,
    messages: usize,
    warmup: usize,
}

fn new_histogram() -> Histogram<u64> {
    Histogram::new(3).expect("3 significant digits are valid")
}

impl Bench {
    fn spawn(
        &self,
        role: PeerRole,
        peer: usize,
        peers: usize,
        socket: Option<&Path>,
    ) -> anyhow::Result<Child> {
        let exe = std::env::current_exe()?;
        let role_name = clap::ValueEnum::to_possible_value(&role)
            .expect("no role is skipped")
            .get_name()
            .to_string();
        let mut cmd = Command::new(exe);
        cmd.arg("bench-transport-peer")
            .args(["--role", &role_name, "--run", &self.run])
            .args(["--peer", &peer.to_string(), "--peers", &peers.to_string()])
            .args(["--messages", &self.messages.to_string()])
            .arg("--out")
            .arg(self.out_file(role, peer));
        if let Some(socket) = socket {
            cmd.arg("--socket").arg(socket);
        }
        cmd.spawn().context("cannot start a benchmark peer")
    }

    fn out_file(&self, role: PeerRole, peer: usize) -> PathBuf {
        self.scratch.join(format!("{role:?}-{peer}.lat"))
    }

    /// Chunks over iceoryx2: this process is the learner.
    fn shm_chunks(&self) -> anyhow::Result<Histogram<u64>> {
        let sizing = bench_sizing(1)?;
        let run = self.run.as_str();
        let node = transport::node(run, "learner")?;
        let chunks = transport::chunks(&node, run, sizing)?
            .subscriber_builder()
            .buffer_size(sizing.chunks_per_actor + 2)
            .create()
            .map_err(ipc_error)?;
        let ready = transport::listener(&node, run, "chunk-ready", sizing)?;
        let ack = transport::notifier(&node, run, "bench-ack", sizing)?;
        let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(ipc_error)?;
        let guard = waitset.attach_notification(&ready).map_err(ipc_error)?;
        let mut child = self.spawn(PeerRole::ShmChunkSender, 0, 1, None)?;
        let mut hist = new_histogram();
        let mut received = 0usize;
        let mut last = Instant::now();
        while received < self.messages {
            if !transport::wait_slice(&waitset, &guard, &ready)? {
                bail!("interrupted");
            }
            while let Some(sample) = chunks.receive().map_err(ipc_error)? {
                let now = monotonic_ns();
                let h = sample.payload().header;
                if received >= self.warmup {
                    hist.record(now.saturating_sub(h.sent_at_ns))?;
                }
                received += 1;
                drop(sample);
                ack.notify().map_err(ipc_error)?;
                last = Instant::now();
            }
            check_peer(&mut child, last)?;
        }
        wait_child(child)?;
        Ok(hist)
    }

    /// Chunks over the socket: this process is the learner.
    fn uds_chunks(&self) -> anyhow::Result<Histogram<u64>> {
        let socket = self.scratch.join("chunks.sock");
        let listener = UnixListener::bind(&socket)?;
        let child = self.spawn(PeerRole::UdsChunkSender, 0, 1, Some(&socket))?;
        let mut stream = accept_within(&listener, PEER_TIMEOUT)?;
        stream.set_read_timeout(Some(PEER_TIMEOUT))?;
        let mut hist = new_histogram();
        let mut wire = Vec::new();
        let mut chunk = boxed_chunk();
        for i in 0..self.messages {
            read_message(&mut stream, &mut wire)?;
            // Deserialise: the bytes back into the payload struct.
            anyhow::ensure!(
                wire.len() == size_of::<TrajectoryChunk>(),
                "a chunk of {} bytes",
                wire.len()
            );
            // SAFETY: TrajectoryChunk is plain data without padding (shm-types
            // asserts its size), any bytes of that length are a valid value.
            unsafe {
                std::ptr::copy_nonoverlapping(
                    wire.as_ptr(),
                    (&mut *chunk as *mut TrajectoryChunk).cast::<u8>(),
                    wire.len(),
                )
            };
            let now = monotonic_ns();
            if i >= self.warmup {
                hist.record(now.saturating_sub(chunk.header.sent_at_ns))?;
            }
            stream.write_all(&[1])?;
        }
        wait_child(child)?;
        Ok(hist)
    }

    /// Weights over iceoryx2 to `actors` receivers: this process is the learner.
    fn shm_weights(&self, actors: usize, flat: &[f32]) -> anyhow::Result<Histogram<u64>> {
        let sizing = bench_sizing(actors)?;
        let run = self.run.as_str();
        let node = transport::node(run, "learner")?;
        let weights = transport::weights(&node, run, sizing)?
            .publisher_builder()
            .create()
            .map_err(ipc_error)?;
        let ready = transport::notifier(&node, run, "weights-ready", sizing)?;
        let acks = transport::listener(&node, run, "bench-ack", sizing)?;
        let mut children = (0..actors)
            .map(|k| self.spawn(PeerRole::ShmWeightsReceiver, k, actors, None))
            .collect::<anyhow::Result<Vec<_>>>()?;
        // Every receiver says once that its ports are up.
        wait_acks(&acks, actors, &mut children)?;
        weights.update_connections().map_err(ipc_error)?;
        let send = |version: u64| -> anyhow::Result<()> {
            let mut sample = weights.loan_uninit().map_err(ipc_error)?;
            WeightsMessage::write_in_place(sample.payload_mut(), version, 0, flat);
            // SAFETY: `write_in_place` initialised the whole message.
            unsafe { sample.assume_init() }.send().map_err(ipc_error)?;
            ready.notify().map_err(ipc_error)?;
            Ok(())
        };
        for version in 0..self.messages as u64 {
            send(version)?;
            wait_acks(&acks, actors, &mut children)?;
        }
        send(shm_types::FINISHED_VERSION)?;
        for child in children {
            wait_child(child)?;
        }
        self.merge(PeerRole::ShmWeightsReceiver, actors)
    }

    /// Weights over the socket to `actors` receivers, one write per receiver.
    fn uds_weights(&self, actors: usize, flat: &[f32]) -> anyhow::Result<Histogram<u64>> {
        let socket = self.scratch.join("weights.sock");
        let listener = UnixListener::bind(&socket)?;
        let children = (0..actors)
            .map(|k| self.spawn(PeerRole::UdsWeightsReceiver, k, actors, Some(&socket)))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let mut streams = Vec::new();
        for _ in 0..actors {
            let s = accept_within(&listener, PEER_TIMEOUT)?;
            s.set_read_timeout(Some(PEER_TIMEOUT))?;
            streams.push(s);
        }
        let mut wire = Vec::new();
        for version in 0..=self.messages as u64 {
            let version = if version == self.messages as u64 {
                shm_types::FINISHED_VERSION
            } else {
                version
            };
            serialize_weights(&mut wire, version, flat);
            for s in &mut streams {
                s.write_all(&wire)?;
            }
            if version != shm_types::FINISHED_VERSION {
                for s in &mut streams {
                    let mut byte = [0u8];
                    s.read_exact(&mut byte)
                        .context("a weights receiver stopped acknowledging")?;
                }
            }
        }
        for child in children {
            wait_child(child)?;
        }
        self.merge(PeerRole::UdsWeightsReceiver, actors)
    }

    /// The receivers' latencies (warm-up dropped) in one histogram.
    fn merge(&self, role: PeerRole, peers: usize) -> anyhow::Result<Histogram<u64>> {
        let mut hist = new_histogram();
        for k in 0..peers {
            let bytes = std::fs::read(self.out_file(role, k))?;
            for (i, ns) in bytes.chunks_exact(8).enumerate() {
                if i >= self.warmup {
                    hist.record(u64::from_le_bytes(ns.try_into().expect("8 bytes")))?;
                }
            }
        }
        Ok(hist)
    }
}

/// The services' sizes for `actors` peers (the paper's config, with one
/// environment per actor at least), the same in every process.
fn bench_sizing(actors: usize) -> anyhow::Result<Sizing> {
    let mut config = Config::default();
    config.ppo.n_envs = config.ppo.n_envs.max(actors);
    Sizing::new(&config, actors)
}

/// `layout_version, len, version, param_layout_hash, sent_at_ns` on the wire.
const WEIGHTS_HEADER: usize = 4 + 4 + 8 + 8 + 8;

/// The weights message as a socket sends it: length, header, the valid parameters.
fn serialize_weights(wire: &mut Vec<u8>, version: u64, flat: &[f32]) {
    wire.clear();
    let body = WEIGHTS_HEADER + 4 * flat.len();
    wire.extend_from_slice(&(body as u32).to_le_bytes());
    wire.extend_from_slice(&shm_types::LAYOUT_VERSION.to_le_bytes());
    wire.extend_from_slice(&(flat.len() as u32).to_le_bytes());
    wire.extend_from_slice(&version.to_le_bytes());
    wire.extend_from_slice(&0u64.to_le_bytes());
    wire.extend_from_slice(&monotonic_ns().to_le_bytes());
    for v in flat {
        wire.extend_from_slice(&v.to_le_bytes());
    }
}

/// Reads one length-prefixed message into `wire`.
fn read_message(stream: &mut UnixStream, wire: &mut Vec<u8>) -> anyhow::Result<()> {
    let mut len = [0u8; 4];
    stream
        .read_exact(&mut len)
        .context("the socket peer stopped sending")?;
    wire.resize(u32::from_le_bytes(len) as usize, 0);
    stream.read_exact(wire)?;
    Ok(())
}

fn accept_within(listener: &UnixListener, timeout: Duration) -> anyhow::Result<UnixStream> {
    listener.set_nonblocking(true)?;
    let deadline = Instant::now() + timeout;
    loop {
        match listener.accept() {
            Ok((s, _)) => {
                s.set_nonblocking(false)?;
                return Ok(s);
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock && Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(1))
            }
            Err(e) => return Err(e).context("no benchmark peer connected"),
        }
    }
}

/// Waits until each of `peers` receivers (event ids `0..peers`) has acknowledged.
fn wait_acks(
    acks: &iceoryx2::port::listener::Listener<Ipc>,
    peers: usize,
    children: &mut [Child],
) -> anyhow::Result<()> {
    let mut seen = vec![false; peers];
    let last = Instant::now();
    while seen.iter().any(|s| !s) {
        acks.timed_wait(
            |a| {
                if let Some(s) = seen.get_mut(a.id.as_value()) {
                    *s = true;
                }
            },
            Duration::from_millis(100),
        )
        .map_err(ipc_error)?;
        for c in children.iter_mut() {
            check_peer(c, last)?;
        }
    }
    Ok(())
}

/// Fails if the peer exited early or has been silent too long.
fn check_peer(child: &mut Child, last_progress: Instant) -> anyhow::Result<()> {
    if let Some(status) = child.try_wait()? {
        if !status.success() {
            bail!("a benchmark peer failed ({status})");
        }
    }
    if last_progress.elapsed() > PEER_TIMEOUT {
        let _ = child.kill();
        bail!("a benchmark peer made no progress for {PEER_TIMEOUT:?}");
    }
    Ok(())
}

fn wait_child(mut child: Child) -> anyhow::Result<()> {
    let status = child.wait()?;
    anyhow::ensure!(status.success(), "a benchmark peer failed ({status})");
    Ok(())
}

/// A full chunk on the heap (never 450 KB on the stack), with recognisable contents.
pub(crate) fn boxed_chunk() -> Box<TrajectoryChunk> {
    let mut chunk: Box<MaybeUninit<TrajectoryChunk>> = Box::new_uninit();
    let ptr = chunk.as_mut_ptr();
    // SAFETY: every field is written before assume_init.
    unsafe {
        for i in 0..CHUNK_CAPACITY {
            let mut t = Transition::ZERO;
            t.reward = i as f32;
            addr_of_mut!((*ptr).transitions[i]).write(t);
        }
        addr_of_mut!((*ptr).header).write(ChunkHeader {
            layout_version: shm_types::LAYOUT_VERSION,
            len: CHUNK_CAPACITY as u32,
            ..ChunkHeader::default()
        });
        chunk.assume_init()
    }
}

/// The hidden `bench-transport-peer` command.
pub fn peer(args: &PeerArgs) -> anyhow::Result<()> {
    transport::quiet_logging();
    match args.role {
        PeerRole::ShmChunkSender => shm_chunk_sender(args),
        PeerRole::ShmWeightsReceiver => shm_weights_receiver(args),
        PeerRole::UdsChunkSender => uds_chunk_sender(args),
        PeerRole::UdsWeightsReceiver => uds_weights_receiver(args),
    }
}

fn shm_chunk_sender(args: &PeerArgs) -> anyhow::Result<()> {
    let sizing = bench_sizing(1)?;
    let run = args.run.as_str();
    let node = transport::node(run, "actor-0")?;
    let publisher = transport::chunks(&node, run, sizing)?
        .publisher_builder()
        .max_loaned_samples(2)
        .create()
        .map_err(ipc_error)?;
    let ready = transport::notifier(&node, run, "chunk-ready", sizing)?;
    let ack = transport::listener(&node, run, "bench-ack", sizing)?;
    let template = boxed_chunk();
    for seq in 0..args.messages {
        let mut sample = publisher.loan_uninit().map_err(ipc_error)?;
        // The transitions are written in place as in a real actor (not timed:
        // an actor writes them as it steps); the clock starts at the send.
        let ptr = sample.payload_mut().as_mut_ptr();
        // SAFETY: the whole chunk is written before assume_init.
        let sample = unsafe {
            std::ptr::copy_nonoverlapping(&*template as *const TrajectoryChunk, ptr, 1);
            (*ptr).header.seq = seq as u64;
            (*ptr).header.sent_at_ns = monotonic_ns();
            sample.assume_init()
        };
        sample.send().map_err(ipc_error)?;
        ready.notify().map_err(ipc_error)?;
        let got = ack.timed_wait(|_| {}, PEER_TIMEOUT).map_err(ipc_error)?;
        anyhow::ensure!(got > 0, "the learner did not acknowledge chunk {seq}");
    }
    Ok(())
}

fn shm_weights_receiver(args: &PeerArgs) -> anyhow::Result<()> {
    let sizing = bench_sizing(args.peers)?;
    let run = args.run.as_str();
    let node = transport::node(run, &format!("actor-{}", args.peer))?;
    let weights = transport::weights(&node, run, sizing)?
        .subscriber_builder()
        .create()
        .map_err(ipc_error)?;
    let ready = transport::listener(&node, run, "weights-ready", sizing)?;
    let ack = transport::notifier(&node, run, "bench-ack", sizing)?;
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(ipc_error)?;
    let guard = waitset.attach_notification(&ready).map_err(ipc_error)?;
    let id = EventId::new(args.peer);
    ack.notify_with_custom_event_id(id).map_err(ipc_error)?;
    let mut latencies = Vec::with_capacity(args.messages);
    let mut last = Instant::now();
    loop {
        if !transport::wait_slice(&waitset, &guard, &ready)? {
            bail!("interrupted");
        }
        while let Some(sample) = weights.receive().map_err(ipc_error)? {
            let now = monotonic_ns();
            let w = sample.payload();
            if w.version == shm_types::FINISHED_VERSION {
                return write_latencies(&args.out, &latencies);
            }
            latencies.push(now.saturating_sub(w.sent_at_ns));
            drop(sample);
            ack.notify_with_custom_event_id(id).map_err(ipc_error)?;
            last = Instant::now();
        }
        anyhow::ensure!(last.elapsed() < PEER_TIMEOUT, "no weights for {PEER_TIMEOUT:?}");
    }
}

fn uds_chunk_sender(args: &PeerArgs) -> anyhow::Result<()> {
    let mut stream = UnixStream::connect(args.socket.as_ref().context("a socket peer needs --socket")?)?;
    stream.set_read_timeout(Some(PEER_TIMEOUT))?;
    let mut chunk = boxed_chunk();
    let mut wire = Vec::with_capacity(4 + size_of::<TrajectoryChunk>());
    for seq in 0..args.messages {
        chunk.header.seq = seq as u64;
        chunk.header.sent_at_ns = monotonic_ns();
        // Serialise: the payload's bytes, length-prefixed.
        // SAFETY: TrajectoryChunk is plain data without padding.
        let bytes = unsafe {
            std::slice::from_raw_parts(
                (&*chunk as *const TrajectoryChunk).cast::<u8>(),
                size_of::<TrajectoryChunk>(),
            )
        };
        wire.clear();
        wire.extend_from_slice(&(bytes.len() as u32).to_le_bytes());
        wire.extend_from_slice(bytes);
        stream.write_all(&wire)?;
        let mut byte = [0u8];
        stream
            .read_exact(&mut byte)
            .context("the learner stopped acknowledging")?;
    }
    Ok(())
}

fn uds_weights_receiver(args: &PeerArgs) -> anyhow::Result<()> {
    let mut stream = UnixStream::connect(args.socket.as_ref().context("a socket peer needs --socket")?)?;
    stream.set_read_timeout(Some(PEER_TIMEOUT))?;
    let mut wire = Vec::new();
    let mut message: Box<MaybeUninit<WeightsMessage>> = Box::new_uninit();
    let mut latencies = Vec::with_capacity(args.messages);
    loop {
        read_message(&mut stream, &mut wire)?;
        let now;
        // Deserialise into the payload struct, field by field.
        anyhow::ensure!(
            wire.len() >= WEIGHTS_HEADER,
            "a weights message of {} bytes",
            wire.len()
        );
        let u32_at = |k: usize| u32::from_le_bytes(wire[k..k + 4].try_into().expect("4 bytes"));
        let u64_at = |k: usize| u64::from_le_bytes(wire[k..k + 8].try_into().expect("8 bytes"));
        let len = u32_at(4) as usize;
        anyhow::ensure!(
            wire.len() == WEIGHTS_HEADER + 4 * len && len <= shm_types::MAX_PARAMS,
            "a weights message of {} bytes for {len} parameters",
            wire.len()
        );
        let ptr = message.as_mut_ptr();
        let (version, sent_at) = (u64_at(8), u64_at(24));
        // SAFETY: the fields written are in bounds of the boxed message; it is
        // only read through these fields.
        unsafe {
            addr_of_mut!((*ptr).layout_version).write(u32_at(0));
            addr_of_mut!((*ptr).len).write(len as u32);
            addr_of_mut!((*ptr).version).write(version);
            addr_of_mut!((*ptr).param_layout_hash).write(u64_at(16));
            addr_of_mut!((*ptr).sent_at_ns).write(sent_at);
            let params = addr_of_mut!((*ptr).params) as *mut f32;
            for (k, v) in wire[WEIGHTS_HEADER..].chunks_exact(4).enumerate() {
                params
                    .add(k)
                    .write(f32::from_le_bytes(v.try_into().expect("4 bytes")));
            }
            now = monotonic_ns();
        }
        if version == shm_types::FINISHED_VERSION {
            return write_latencies(&args.out, &latencies);
        }
        latencies.push(now.saturating_sub(sent_at));
        stream.write_all(&[1])?;
    }
}

fn write_latencies(path: &Path, latencies: &[u64]) -> anyhow::Result<()> {
    let bytes: Vec<u8> = latencies.iter().flat_map(|ns| ns.to_le_bytes()).collect();
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}
