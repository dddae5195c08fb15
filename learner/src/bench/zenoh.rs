//! `learner bench-zenoh` (feature `zenoh`): a trajectory chunk from a remote
//! actor to the learner over Zenoh, the way a run sends it (the chunk's
//! byte view, `put` with blocking congestion control, decoded on arrival),
//! across a veth link into a network namespace where one can be made
//! (loopback TCP otherwise; the report says which).
//!
//! - Latency: one chunk at a time, acknowledged before the next (as
//!   `bench-transport` times iceoryx2 and the socket), from the sender's
//!   stamp to the learner holding the decoded chunk.
//! - Throughput: chunks back to back, from the first one's stamp to the
//!   arrival of the last.
//!
//! The sender is a copy of this binary running the hidden
//! `bench-zenoh-peer` command.

use std::process::Child;
use std::time::{Duration, Instant};

use actor::process::certs;
use actor::process::zenoh::{open_session, zenoh_error, LinkSecurity, TlsFiles};
use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use serde::Serialize;
use shm_types::{monotonic_ns, TrajectoryChunk};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use crate::bench::netns::Netns;
use crate::bench::transport::{boxed_chunk, Percentiles};

/// How long a side waits for the other before it gives up.
const PEER_TIMEOUT: Duration = Duration::from_secs(20);

/// What `bench-zenoh` reports.
#[derive(Debug, Clone, Serialize)]
pub struct ZenohReport {
    /// The link between the two processes.
    pub link: String,
    /// `tls` (mutual authentication) or `tcp`.
    pub security: String,
    /// Bytes of a chunk on the wire (its byte view).
    pub chunk_bytes: usize,
    /// Chunk latency, one at a time (warm-up excluded).
    pub latency: Percentiles,
    /// Chunks sent back to back.
    pub stream_chunks: usize,
    /// Seconds from the first streamed chunk's stamp to the last one's arrival.
    pub stream_seconds: f64,
    /// Streamed chunks per second.
    pub chunks_per_s: f64,
    /// Streamed megabytes (10^6 bytes) per second.
    pub mb_per_s: f64,
}

/// Removes the benchmark's throwaway certificates.
struct RemoveOnDrop(std::path::PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn keys(run: &str) -> (String, String) {
    (
        actor::process::zenoh::key(run, "bench-chunks"),
        actor::process::zenoh::key(run, "bench-ack"),
    )
}

/// Runs the benchmark: `messages` chunks one at a time (the first `warmup`
/// untimed), then `stream` back to back; over TLS with mutual
/// authentication (throwaway certificates, made as the README's recipe
/// makes them) or plain TCP.
pub fn run(
    messages: usize,
    warmup: usize,
    stream: usize,
    use_netns: bool,
    tls: bool,
) -> anyhow::Result<ZenohReport> {
    anyhow::ensure!(
        messages > warmup,
        "--messages must exceed the warm-up of {warmup}"
    );
    anyhow::ensure!(stream >= 2, "--stream must be 2 or more");
    let run = format!("bench-zenoh-{}", std::process::id());
    let netns = if use_netns {
        match Netns::create("zb") {
            Ok(ns) => Some(ns),
            Err(e) => {
                actor::say!("bench-zenoh: no network namespace ({e}); measuring over loopback TCP");
                None
            }
        }
    } else {
        None
    };
    let (host, link) = match &netns {
        Some(ns) => (
            ns.host_ip.to_string(),
            "a veth pair into a network namespace".to_string(),
        ),
        None => ("127.0.0.1".to_string(), "loopback TCP".to_string()),
    };
    let port = std::net::TcpListener::bind((host.as_str(), 0))?
        .local_addr()?
        .port();
    let certs_dir = std::env::temp_dir().join(format!("{run}-certs"));
    let _ = std::fs::remove_dir_all(&certs_dir);
    let _remove_certs = RemoveOnDrop(certs_dir.clone());
    let (endpoint, security, peer_flags) = if tls {
        let (learner_dir, actor_dir) = (certs_dir.join("learner"), certs_dir.join("actor"));
        certs::init(&learner_dir, std::slice::from_ref(&host))?;
        let csr = certs::request(&actor_dir, "bench-zenoh-peer")?;
        certs::sign(&learner_dir, &csr, &actor_dir.join("actor.pem"))?;
        std::fs::copy(learner_dir.join("ca.pem"), actor_dir.join("ca.pem"))?;
        let flags = vec!["--tls".to_string(), actor_dir.to_string_lossy().into_owned()];
        (
            format!("tls/{host}:{port}"),
            LinkSecurity::Tls(TlsFiles::learner(&learner_dir)),
            flags,
        )
    } else {
        (
            format!("tcp/{host}:{port}"),
            LinkSecurity::Insecure,
            vec!["--insecure".to_string()],
        )
    };
    let session = open_session(Some(&endpoint), None, &security)?;
    let (chunk_key, ack_key) = keys(&run);
    let (tx, arrivals) = crossbeam_channel::unbounded::<(u64, u64, u64)>();
    let _sub = session
        .declare_subscriber(&chunk_key)
        .callback(move |sample| {
            if let Ok(chunk) = TrajectoryChunk::from_bytes(&sample.payload().to_bytes()) {
                let h = chunk.header;
                let _ = tx.send((h.seq, h.sent_at_ns, monotonic_ns()));
            }
        })
        .wait()
        .map_err(zenoh_error)?;
    let ack = session
        .declare_publisher(&ack_key)
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zenoh_error)?;

    let exe = std::env::current_exe()?;
    let mut cmd = match &netns {
        Some(ns) => ns.command(&exe),
        None => std::process::Command::new(&exe),
    };
    cmd.arg("bench-zenoh-peer")
        .args(["--connect", &endpoint, "--run", &run])
        .args(&peer_flags)
        .args([
            "--messages",
            &messages.to_string(),
            "--stream",
            &stream.to_string(),
        ]);
    let mut child = cmd.spawn().context("cannot start the benchmark's sender")?;

    let mut hist = Histogram::<u64>::new(3).expect("3 significant digits are valid");
    let mut next = 0u64;
    let result = (|| -> anyhow::Result<ZenohReport> {
        // One at a time: the sender repeats a chunk until it is acknowledged.
        while next < messages as u64 {
            let (seq, sent, arrived) = receive(&arrivals, &mut child)?;
            if seq != next {
                continue;
            }
            if seq >= warmup as u64 {
                hist.record(arrived.saturating_sub(sent))?;
            }
            ack.put(seq.to_le_bytes().to_vec()).wait().map_err(zenoh_error)?;
            next += 1;
        }
        // Back to back.
        let mut first_sent = None;
        let mut last_arrival = 0;
        let mut streamed = 0;
        while streamed < stream {
            let (seq, sent, arrived) = receive(&arrivals, &mut child)?;
            if seq < messages as u64 {
                continue; // a repeat of the last one-at-a-time chunk
            }
            streamed += 1;
            first_sent.get_or_insert(sent);
            last_arrival = arrived;
        }
        ack.put(u64::MAX.to_le_bytes().to_vec())
            .wait()
            .map_err(zenoh_error)?;
        let seconds = last_arrival.saturating_sub(first_sent.unwrap_or(last_arrival)) as f64 * 1e-9;
        // A full chunk's byte view is the whole struct.
        let bytes = std::mem::size_of::<TrajectoryChunk>();
        Ok(ZenohReport {
            link: link.clone(),
            security: if tls { "tls" } else { "tcp" }.to_string(),
            chunk_bytes: bytes,
            latency: Percentiles::of(&hist),
            stream_chunks: stream,
            stream_seconds: seconds,
            chunks_per_s: stream as f64 / seconds.max(1e-9),
            mb_per_s: (stream * bytes) as f64 / seconds.max(1e-9) / 1e6,
        })
    })();
    let status = wait_exit(&mut child);
    let report = result?;
    status?;
    drop(netns);
    Ok(report)
}

fn receive(
    arrivals: &crossbeam_channel::Receiver<(u64, u64, u64)>,
    child: &mut Child,
) -> anyhow::Result<(u64, u64, u64)> {
    let started = Instant::now();
    loop {
        if let Ok(a) = arrivals.recv_timeout(Duration::from_millis(200)) {
            return Ok(a);
        }
        if let Some(status) = child.try_wait()? {
            bail!("the benchmark's sender exited ({status}) before sending everything");
        }
        if started.elapsed() > PEER_TIMEOUT {
            bail!("no chunk from the benchmark's sender for {PEER_TIMEOUT:?}");
        }
    }
}

fn wait_exit(child: &mut Child) -> anyhow::Result<()> {
    let started = Instant::now();
    while started.elapsed() < PEER_TIMEOUT {
        if let Some(status) = child.try_wait()? {
            anyhow::ensure!(status.success(), "the benchmark's sender failed: {status}");
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    bail!("the benchmark's sender did not exit")
}

/// The sender's side (`bench-zenoh-peer`): connects to `connect`, sends
/// `messages` chunks one at a time, then `stream` back to back.
pub fn peer(
    connect: &str,
    security: &LinkSecurity,
    run: &str,
    messages: usize,
    stream: usize,
) -> anyhow::Result<()> {
    let session = open_session(None, Some(connect), security)?;
    let (chunk_key, ack_key) = keys(run);
    let (tx, acks) = crossbeam_channel::unbounded::<u64>();
    let _sub = session
        .declare_subscriber(&ack_key)
        .callback(move |sample| {
            if let Ok(b) = <[u8; 8]>::try_from(&*sample.payload().to_bytes()) {
                let _ = tx.send(u64::from_le_bytes(b));
            }
        })
        .wait()
        .map_err(zenoh_error)?;
    let publisher = session
        .declare_publisher(&chunk_key)
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zenoh_error)?;
    let mut chunk = boxed_chunk();
    let mut send = |seq: u64| -> anyhow::Result<()> {
        chunk.header.seq = seq;
        chunk.header.sent_at_ns = monotonic_ns();
        publisher
            .put(chunk.as_bytes().to_vec())
            .wait()
            .map_err(zenoh_error)
    };
    for seq in 0..messages as u64 {
        let started = Instant::now();
        // Until the routes are up a put may go nowhere: repeat it.
        loop {
            send(seq)?;
            match acks.recv_timeout(Duration::from_millis(500)) {
                Ok(a) if a == seq => break,
                Ok(_) => {}
                Err(_) if started.elapsed() < PEER_TIMEOUT => {}
                Err(_) => bail!("no acknowledgement of chunk {seq} within {PEER_TIMEOUT:?}"),
            }
        }
    }
    for seq in 0..stream as u64 {
        send(messages as u64 + seq)?;
    }
    match acks.recv_timeout(PEER_TIMEOUT) {
        Ok(u64::MAX) => Ok(()),
        other => bail!("the stream was not acknowledged: {other:?}"),
    }
}
