//! Actors on other hosts, over Zenoh (feature `zenoh`).
//!
//! The learner listens on an endpoint; an actor host connects to it and
//! asks for a slot (`actor connect`). The link is TLS with mutual
//! authentication (`tls/ADDRESS:PORT`): the learner accepts only hosts with a
//! certificate of the run's CA ([`crate::process::certs`]), so a host without
//! one gets no session, no config and no weights. Plain `tcp/` needs an
//! explicit [`LinkSecurity::Insecure`]. The run's keys, all under
//! `fam-hgnn/<run>/`, mirror the iceoryx2 services of [`crate::process::transport`]:
//! - `chunks`: trajectory chunks, actors -> learner, each the bytes of a
//!   [`TrajectoryChunk`] (its byte view, layout version checked on arrival);
//! - `weights`: the bytes of a [`WeightsMessage`], learner -> actors, with a
//!   queryable on the same key for the latest version, so that an actor that
//!   joins late or reconnects gets the current policy at once;
//! - `actors/<k>`: the liveliness token of remote actor `k`, `learner` the
//!   learner's: a killed process or a cut link drops the token within the
//!   session lease ([`LEASE_MS`]).
//! - `unheard`: an [`Unheard`], learner -> actors: the learner went on
//!   without a connected actor's chunks of an iteration.
//!
//! `fam-hgnn/join` (outside any run) is the learner's queryable that hands a
//! connecting actor its slot, the run id and the run's resolved config, so
//! that an actor host needs the same build, not the same files.
//!
//! A remote actor that hears nothing from the learner for
//! [`SESSION_RENEWAL`], or hears that the learner did not get the chunks it
//! sent, opens a new session and declares its slot's token again, its
//! environments going on where they are; it gives up only after the learner
//! timeout without a word.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use model::config::Config;
use model::ActorCritic;
use serde::{Deserialize, Serialize};
use shm_types::{ChunkHeader, TrajectoryChunk, Transition, WeightsMessage, LAYOUT_VERSION};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use super::actor_loop::{load_weights, poison, run_actor_loop, ActorExit, ActorLink, WeightsEvent};
pub use super::certs::TlsFiles;
use crate::collector::{env_share, Collector};

/// Session lease in milliseconds: a peer silent this long is dropped, with
/// its liveliness tokens (Zenoh's default is 10 s; the issue asks for a few).
pub const LEASE_MS: u64 = 2000;

/// How long a remote actor's session may go without any word from the
/// learner (weights, or an answer to the query for them, which it asks every
/// second while it waits) before the actor takes it for broken and opens a
/// new one. Zenoh reconnects a lost link by itself, but a session can come
/// back deaf: after a cut link under load, the learner's clean-up of the old
/// link was seen to undo the new link's declarations, so that neither the
/// weights nor the queries reached this side again. A new session is a
/// new Zenoh id, with nothing of the old one's state.
pub const SESSION_RENEWAL: Duration = Duration::from_secs(5);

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

/// How a remote link is secured.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkSecurity {
    /// TLS with mutual authentication: `tls/` endpoints, this side's
    /// certificate and the run's CA.
    Tls(TlsFiles),
    /// Plain TCP (`tcp/` endpoints): anyone who reaches the port can join,
    /// receive the weights and send chunks.
    Insecure,
    /// A TLS client that trusts `ca` but presents no certificate, as a
    /// stranger's client would: the learner refuses it. Only `actor probe`
    /// makes one, to test that refusal.
    TlsWithoutCertificate {
        /// The CA the client trusts the learner's certificate by.
        ca: std::path::PathBuf,
    },
}

impl LinkSecurity {
    /// `--tls DIR` or `--insecure` (exactly one), checked against `endpoint`;
    /// `files` picks the role's files in DIR.
    pub fn from_flags(
        endpoint: &str,
        tls_dir: Option<&std::path::Path>,
        insecure: bool,
        files: fn(&std::path::Path) -> TlsFiles,
        how: &str,
    ) -> anyhow::Result<Self> {
        let security = match (tls_dir, insecure) {
            (Some(_), true) => bail!("--tls and --insecure exclude each other"),
            (Some(dir), false) => {
                let files = files(dir);
                files.check(how)?;
                LinkSecurity::Tls(files)
            }
            (None, true) => LinkSecurity::Insecure,
            (None, false) if endpoint.starts_with("tcp/") => bail!(
                "`{endpoint}` is plain TCP: anyone who reaches the port could join the run, receive its weights \
                 and send it chunks. Use tls/ADDRESS:PORT with --tls DIR (see `learner certs --help`), or pass \
                 --insecure to accept that"
            ),
            (None, false) => bail!("`{endpoint}` needs --tls DIR, the folder of this host's certificates ({how})"),
        };
        security.check_endpoint(endpoint)?;
        Ok(security)
    }

    /// The endpoint's scheme is this security's: `tls/` or `tcp/`, then
    /// `ADDRESS:PORT`.
    pub fn check_endpoint(&self, endpoint: &str) -> anyhow::Result<()> {
        let (scheme, what) = match self {
            LinkSecurity::Tls(_) | LinkSecurity::TlsWithoutCertificate { .. } => {
                ("tls/", "a TLS endpoint: write tls/ADDRESS:PORT")
            }
            LinkSecurity::Insecure => ("tcp/", "a TCP endpoint (--insecure): write tcp/ADDRESS:PORT"),
        };
        anyhow::ensure!(
            endpoint
                .strip_prefix(scheme)
                .is_some_and(|rest| rest.contains(':')),
            "`{endpoint}` is not {what}"
        );
        Ok(())
    }
}

/// A Zenoh session that listens on `listen` (the learner) or connects to
/// `connect` (an actor host), without multicast scouting (so that two runs
/// on one network never find each other) and with [`LEASE_MS`]. Over TLS
/// both sides present a certificate and accept only the run CA's.
pub fn open_session(
    listen: Option<&str>,
    connect: Option<&str>,
    security: &LinkSecurity,
) -> anyhow::Result<zenoh::Session> {
    refusals::install();
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    let path = |p: &std::path::Path| serde_json::to_string(&p.to_string_lossy()).expect("a string");
    for endpoint in listen.iter().chain(connect.iter()) {
        security.check_endpoint(endpoint)?;
    }
    match security {
        LinkSecurity::Tls(files) => {
            set(&mut c, "transport/link/tls/root_ca_certificate", path(&files.ca))?;
            set(&mut c, "transport/link/tls/enable_mtls", "true".into())?;
            let side = if listen.is_some() { "listen" } else { "connect" };
            set(
                &mut c,
                &format!("transport/link/tls/{side}_certificate"),
                path(&files.cert),
            )?;
            set(
                &mut c,
                &format!("transport/link/tls/{side}_private_key"),
                path(&files.key),
            )?;
            set(&mut c, "transport/link/tls/verify_name_on_connect", "true".into())?;
        }
        LinkSecurity::TlsWithoutCertificate { ca } => {
            anyhow::ensure!(listen.is_none(), "a listener always presents its certificate");
            set(&mut c, "transport/link/tls/root_ca_certificate", path(ca))?;
        }
        LinkSecurity::Insecure => {}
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

/// [`open_session`] connecting to `connect`, given up after `within`: a
/// host the learner refuses (or a learner not up) would otherwise wait
/// forever, since the session keeps trying. A refusal is said as it happens.
pub fn connect_session(
    connect: &str,
    security: &LinkSecurity,
    within: Duration,
) -> anyhow::Result<zenoh::Session> {
    security.check_endpoint(connect)?;
    let (tx, opened) = crossbeam_channel::bounded(1);
    let (to, security) = (connect.to_string(), security.clone());
    std::thread::spawn(move || {
        let _ = tx.send(open_session(None, Some(&to), &security));
    });
    match opened.recv_timeout(within) {
        Ok(session) => session,
        Err(_) => bail!(
            "no session with the learner at {connect} within {:.0} s: is it up, and does it accept this host's \
             certificate?",
            within.as_secs_f64()
        ),
    }
}

/// What a host that reaches the learner's endpoint received in a while,
/// without taking a slot (`actor probe`, a test hook: what a refused host
/// gets).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ProbeReport {
    /// Whether a session with the learner opened at all.
    pub session: bool,
    /// Replies to a join query (each would carry the run's config).
    pub join_replies: usize,
    /// Samples of any key of any run (weights among them).
    pub samples: usize,
}

/// Listens for `listen_for` to whatever a session to `connect` receives:
/// every key under `fam-hgnn/`, and the replies to one join query.
pub fn probe(connect: &str, security: &LinkSecurity, listen_for: Duration) -> anyhow::Result<ProbeReport> {
    let started = Instant::now();
    let session = match connect_session(connect, security, listen_for) {
        Ok(s) => s,
        Err(_) => return Ok(ProbeReport::default()),
    };
    let samples = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let count = samples.clone();
    let _sub = session
        .declare_subscriber("fam-hgnn/**")
        .callback(move |_| {
            count.fetch_add(1, Ordering::Relaxed);
        })
        .wait()
        .map_err(zenoh_error)?;
    let mut join_replies = 0;
    let replies = session
        .get(format!("{JOIN_KEY}?probe"))
        .timeout(Duration::from_secs(1))
        .wait()
        .map_err(zenoh_error)?;
    while let Ok(reply) = replies.recv() {
        join_replies += usize::from(reply.result().is_ok());
    }
    std::thread::sleep(listen_for.saturating_sub(started.elapsed()));
    Ok(ProbeReport {
        session: true,
        join_replies,
        samples: samples.load(Ordering::Relaxed),
    })
}

/// Zenoh's log, with the TLS link's refusals of a peer said as diagnostic
/// lines: a host refused for its certificate is named, however quiet the
/// rest of Zenoh's log is.
mod refusals {
    use std::collections::HashMap;
    use std::sync::Mutex;

    use tracing::field::{Field, Visit};
    use tracing::{Event, Level, Subscriber};
    use tracing_subscriber::layer::{Context, Layer, SubscriberExt};
    use tracing_subscriber::util::SubscriberInitExt;

    /// The diagnostic-line layer, and Zenoh's own log with `RUST_LOG` (for
    /// example `RUST_LOG=zenoh=info`). Idempotent.
    pub fn install() {
        static INSTALLED: std::sync::Once = std::sync::Once::new();
        INSTALLED.call_once(|| {
            let env = std::env::var("RUST_LOG").ok().map(|_| {
                tracing_subscriber::fmt::layer()
                    .with_writer(std::io::stderr)
                    .with_filter(tracing_subscriber::EnvFilter::from_default_env())
            });
            let _ = tracing_subscriber::registry()
                .with(TlsRefusals::default())
                .with(env)
                .try_init();
        });
    }

    /// Says a refused handshake of each address the first time, then at
    /// powers of ten: a client that keeps retrying does not flood the log.
    #[derive(Default)]
    struct TlsRefusals {
        seen: Mutex<HashMap<String, u64>>,
    }

    #[derive(Default)]
    struct Message(String);

    impl Visit for Message {
        fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
            if field.name() == "message" {
                self.0 = format!("{value:?}");
            }
        }
    }

    impl<S: Subscriber> Layer<S> for TlsRefusals {
        fn on_event(&self, event: &Event<'_>, _: Context<'_, S>) {
            let meta = event.metadata();
            if *meta.level() > Level::WARN || !meta.target().starts_with("zenoh_link_tls") {
                return;
            }
            let mut message = Message::default();
            event.record(&mut message);
            // The listener's message (vendor/tls-listener): "TLS handshake with ADDR failed: WHY".
            let Some(rest) = message.0.strip_prefix("TLS handshake with ") else {
                return;
            };
            let rest = rest.split(". Hint:").next().unwrap_or(rest);
            let peer = rest.split(' ').next().unwrap_or("").to_string();
            let why = match rest.split_once(": ") {
                Some((_, why)) => why,
                None if rest.ends_with("timed out") => "the handshake timed out",
                None => rest,
            };
            // Counted by address: a retrying client comes from a new port each time.
            let host = peer
                .rsplit_once(':')
                .map_or(peer.as_str(), |(host, _)| host)
                .to_string();
            let count = {
                let mut seen = self.seen.lock().unwrap_or_else(|e| e.into_inner());
                let n = seen.entry(host).or_insert(0);
                *n += 1;
                *n
            };
            let digits = count.to_string();
            if digits.starts_with('1') && digits[1..].chars().all(|c| c == '0') {
                let times = if count == 1 {
                    String::new()
                } else {
                    format!(" ({count} times so far)")
                };
                crate::say!("learner: refused a remote host at {peer}: {why}{times}");
            }
        }
    }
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
    /// The learner's `--listen` endpoint.
    pub connect: String,
    /// How the link is secured.
    pub security: LinkSecurity,
    /// How long to keep trying to join, and to wait for a learner that went
    /// silent (its link may come back), before giving up.
    pub learner_timeout: Duration,
    /// A test hook: also put one malformed chunk per iteration.
    pub poison: bool,
    /// A test hook: the first session puts no chunk of this policy version
    /// or a later one, as a data path that broke while the weights still
    /// arrive.
    pub withhold_from: Option<u64>,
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

/// What the learner's weights queryable said.
enum WeightsAnswer {
    /// The latest weights.
    Weights(Box<WeightsMessage>),
    /// The learner answered, with no weights yet.
    NoneYet,
    /// No answer.
    Silent,
}

/// Asks the learner's queryable for the latest weights.
fn query_weights(session: &zenoh::Session, run: &str) -> WeightsAnswer {
    let Ok(replies) = session
        .get(key(run, "weights"))
        .timeout(Duration::from_millis(500))
        .wait()
    else {
        return WeightsAnswer::Silent;
    };
    match replies.recv().map(|reply| reply.into_result()) {
        Ok(Ok(sample)) => match WeightsMessage::from_bytes(&sample.payload().to_bytes()) {
            Ok(w) => WeightsAnswer::Weights(w),
            Err(_) => WeightsAnswer::NoneYet,
        },
        Ok(Err(_)) => WeightsAnswer::NoneYet,
        Err(_) => WeightsAnswer::Silent,
    }
}

/// The learner's word that it went on without the chunks a connected
/// remote actor collected with weights `version`. Seen once after a cut link
/// came back: the actor's puts went out, its session matched the learner's
/// subscriber, and nothing arrived, iteration after iteration, while the
/// weights still reached the actor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Unheard {
    /// The actor whose chunks did not arrive.
    pub actor_id: usize,
    /// The policy version of the iteration that went on without them.
    pub version: u64,
}

impl Unheard {
    /// The key under the run's prefix.
    pub const KEY: &'static str = "unheard";

    /// The message's payload.
    pub fn to_bytes(self) -> Vec<u8> {
        serde_json::to_vec(&self).expect("two numbers serialise")
    }

    /// A payload's message; `None` for anything else.
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        serde_json::from_slice(bytes).ok()
    }
}

/// Why this session is taken for broken: the actor opens a new one.
#[derive(Debug)]
enum BrokenSession {
    /// No word from the learner for [`SESSION_RENEWAL`].
    Deaf,
    /// The learner went on without the chunks this session had put.
    Unheard {
        /// Their policy version.
        version: u64,
    },
}

impl std::fmt::Display for BrokenSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BrokenSession::Deaf => write!(f, "no word from the learner for {SESSION_RENEWAL:?}"),
            BrokenSession::Unheard { version } => write!(
                f,
                "the learner did not receive the chunks it sent with weights version {version}"
            ),
        }
    }
}

impl std::error::Error for BrokenSession {}

/// When this session first put a chunk of each policy version, and when the
/// learner said it went without this actor's chunks of one: a word that
/// came after the puts means they were lost on the way (one that came before
/// them is an actor slower than the learner's patience, which a new session
/// would not help).
#[derive(Debug, Default)]
struct Delivery {
    first_put: Option<(u64, Instant)>,
    unheard: Option<(u64, Instant)>,
}

impl Delivery {
    /// A chunk of `version` goes out now.
    fn put(&mut self, version: u64) {
        if self.first_put.is_none_or(|(v, _)| v != version) {
            self.first_put = Some((version, Instant::now()));
        }
    }

    /// The learner says it went on without this actor's chunks of `version`.
    fn unheard(&mut self, version: u64) {
        self.unheard = Some((version, Instant::now()));
    }

    /// The version whose chunks this session put and the learner never got.
    fn lost(&self) -> Option<u64> {
        match (self.first_put, self.unheard) {
            (Some((put, sent)), Some((unheard, said))) if put == unheard && said > sent => Some(put),
            _ => None,
        }
    }
}

/// The newest weights the subscriber has heard of and this actor has not
/// taken yet. A newer message replaces an older one, so the run's end (the
/// highest version) is never lost to a full queue, however many versions
/// arrive while the actor collects.
#[derive(Default)]
struct NewestWeights {
    slot: Mutex<Option<Box<WeightsMessage>>>,
    arrived: Condvar,
}

impl NewestWeights {
    /// Keeps `w` unless a newer version waits already.
    fn offer(&self, w: Box<WeightsMessage>) {
        let mut slot = self.slot.lock().expect("newest weights");
        if slot.as_ref().is_none_or(|held| w.version >= held.version) {
            *slot = Some(w);
            self.arrived.notify_all();
        }
    }

    /// Whether the learner has said that the run is finished.
    fn finished(&self) -> bool {
        let slot = self.slot.lock().expect("newest weights");
        slot.as_ref()
            .is_some_and(|w| w.version == shm_types::FINISHED_VERSION)
    }

    /// Takes the newest weights, waiting at most `timeout` for some.
    fn take(&self, timeout: Duration) -> Option<Box<WeightsMessage>> {
        let slot = self.slot.lock().expect("newest weights");
        let (mut slot, _) = self
            .arrived
            .wait_timeout_while(slot, timeout, |w| w.is_none())
            .expect("newest weights");
        slot.take()
    }
}

/// A remote actor's side of the Zenoh session: the weights it hears of, and
/// one heap chunk per environment, reused every segment.
struct ZenohLink<'a> {
    session: &'a zenoh::Session,
    run: &'a str,
    actor_id: usize,
    learner_timeout: Duration,
    weights: Arc<NewestWeights>,
    bad_layout: Arc<AtomicBool>,
    publisher: zenoh::pubsub::Publisher<'a>,
    delivery: Arc<Mutex<Delivery>>,
    /// A test hook: no chunk of this policy version or a later one is put,
    /// as a broken data path loses them.
    withhold_from: Option<u64>,
    chunks: Vec<Box<TrajectoryChunk>>,
    /// When the learner was last heard on any session: past the learner
    /// timeout the actor gives up.
    learner_seen: Instant,
    /// When it was last heard on this session: past [`SESSION_RENEWAL`] the
    /// actor opens a new one.
    heard_here: Instant,
    poison: bool,
}

impl ZenohLink<'_> {
    /// The learner answered on this session.
    fn heard_from_learner(&mut self) {
        self.learner_seen = Instant::now();
        self.heard_here = self.learner_seen;
    }

    /// [`BrokenSession::Unheard`] where the learner did not get the chunks
    /// this session put.
    fn check_delivery(&self) -> anyhow::Result<()> {
        match self.delivery.lock().expect("delivery").lost() {
            Some(version) => Err(BrokenSession::Unheard { version }.into()),
            None => Ok(()),
        }
    }

    /// Waits until this session knows the learner's chunk subscriber: at most
    /// [`SESSION_RENEWAL`] on this session ([`BrokenSession::Deaf`] then), and not past
    /// the learner timeout since the learner was last heard. After a lost link the learner can see this
    /// actor's token again before this side has the subscriber back, and a
    /// put without a matching subscriber is dropped: the learner would then
    /// wait for chunks that never come while this actor waits for weights.
    /// False when the learner finished the run meanwhile: nothing is sent
    /// then, and the next wait for weights reads the end.
    fn wait_for_learner_subscriber(&self) -> anyhow::Result<bool> {
        let started = Instant::now();
        while !self
            .publisher
            .matching_status()
            .wait()
            .map_err(zenoh_error)?
            .matching()
        {
            if self.weights.finished() {
                return Ok(false);
            }
            if self.learner_seen.elapsed() > self.learner_timeout {
                bail!(
                    "the learner of run {} has not been reachable for {:?}; this actor stops",
                    self.run,
                    self.learner_timeout
                );
            }
            if started.elapsed() > SESSION_RENEWAL {
                return Err(BrokenSession::Deaf.into());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(true)
    }
}

impl ActorLink for ZenohLink<'_> {
    fn wait_for_weights(
        &mut self,
        model: &ActorCritic,
        newer_than: Option<u64>,
    ) -> anyhow::Result<WeightsEvent> {
        let mut last_query: Option<Instant> = None;
        loop {
            // Before new weights are taken: the learner says it went without
            // the last segment before it publishes the next weights.
            self.check_delivery()?;
            if self.bad_layout.load(Ordering::Relaxed) {
                bail!(
                    "the learner of run {} sends weights of another payload layout; rebuild both",
                    self.run
                );
            }
            let mut newest = self.weights.take(Duration::from_millis(100));
            // A late or reconnected actor may have missed the latest put: ask for it.
            if newest.is_none() && last_query.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                last_query = Some(Instant::now());
                match query_weights(self.session, self.run) {
                    WeightsAnswer::Weights(w) => newest = Some(w),
                    WeightsAnswer::NoneYet => self.heard_from_learner(),
                    WeightsAnswer::Silent => {}
                }
            }
            if let Some(w) = newest {
                self.heard_from_learner();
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
            if self.heard_here.elapsed() > SESSION_RENEWAL {
                return Err(BrokenSession::Deaf.into());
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
        if self.chunks[env].header.len == 0 {
            return Ok(());
        }
        self.check_delivery()?;
        let learner_there = self.wait_for_learner_subscriber()?;
        let (first_env, share) = (self.chunks[0].header.env_id, self.chunks.len());
        let chunk = &mut self.chunks[env];
        if !learner_there {
            chunk.header.seq += 1;
            chunk.header.len = 0;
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
        let version = u64::from(chunk.header.policy_version);
        self.delivery.lock().expect("delivery").put(version);
        // Puts are dropped while no learner is reachable: the learner drops
        // the environments it no longer hears from, so that is what it expects.
        if self.withhold_from.is_none_or(|from| version < from) {
            self.publisher
                .put(chunk.as_bytes().to_vec())
                .wait()
                .map_err(zenoh_error)?;
        }
        chunk.header.seq += 1;
        chunk.header.len = 0;
        Ok(())
    }
}

/// Runs one remote actor: joins the learner at `opts.connect`, then acts as
/// `actor run` does, over Zenoh, until the learner finishes the run (or stays
/// silent past `opts.learner_timeout`).
pub fn run_remote_actor(opts: &RemoteOptions) -> anyhow::Result<ActorExit> {
    let started = Instant::now();
    let session = connect_session(&opts.connect, &opts.security, opts.learner_timeout)?;
    let slot = join(&session, opts.learner_timeout.saturating_sub(started.elapsed()))?;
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
    let share = env_share(config.ppo.n_envs, slot.actors, k);
    let mut collector = Collector::new(&config, share.clone(), k as u64)?;
    let model = ActorCritic::new(&config.model)?;
    crate::say!(
        "remote actor {k} of run {run} (via {}): environments {share:?}, seed {}",
        opts.connect,
        config.run.seed
    );
    let mut session = session;
    let mut learner_seen = Instant::now();
    let mut withhold_from = opts.withhold_from;
    loop {
        let acting = Acting {
            session: &session,
            run,
            actor_id: k,
            n_steps: config.ppo.n_steps,
            opts,
            withhold_from: withhold_from.take(),
        };
        match acting.act(&mut collector, &model, &mut learner_seen) {
            Err(e) if e.is::<BrokenSession>() => {
                crate::say!(
                    "remote actor {k}: {e}; it opens a new session to {} (its environments go on where they are)",
                    opts.connect
                );
                drop(session);
                let left = opts.learner_timeout.saturating_sub(learner_seen.elapsed());
                session = connect_session(&opts.connect, &opts.security, left).with_context(|| {
                    format!(
                        "the learner of run {run} has been unreachable for {:?}",
                        opts.learner_timeout
                    )
                })?;
            }
            exit => return exit,
        }
    }
}

/// One session's part of a remote actor's work: its declarations (the
/// liveliness token of its slot, the weights subscriber, the chunk
/// publisher) and the actor loop over them.
struct Acting<'a> {
    session: &'a zenoh::Session,
    run: &'a str,
    actor_id: usize,
    n_steps: usize,
    opts: &'a RemoteOptions,
    withhold_from: Option<u64>,
}

impl Acting<'_> {
    /// Acts until the run ends, the process is asked to stop, or an error
    /// ([`BrokenSession`] among them). `learner_seen` carries over sessions.
    fn act(
        &self,
        collector: &mut Collector,
        model: &ActorCritic,
        learner_seen: &mut Instant,
    ) -> anyhow::Result<ActorExit> {
        let (session, run, k) = (self.session, self.run, self.actor_id);
        let _token = session
            .liveliness()
            .declare_token(key(run, &format!("actors/{k}")))
            .wait()
            .map_err(zenoh_error)?;

        // The newest weights, from the subscriber or from a query.
        let weights = Arc::new(NewestWeights::default());
        let heard = weights.clone();
        let bad_layout = Arc::new(AtomicBool::new(false));
        let flag = bad_layout.clone();
        let _weights_sub = session
            .declare_subscriber(key(run, "weights"))
            .callback(
                move |sample| match WeightsMessage::from_bytes(&sample.payload().to_bytes()) {
                    Ok(w) => heard.offer(w),
                    Err(_) => flag.store(true, Ordering::Relaxed),
                },
            )
            .wait()
            .map_err(zenoh_error)?;
        // The learner's word that it did not get this actor's chunks.
        let delivery = Arc::new(Mutex::new(Delivery::default()));
        let told = delivery.clone();
        let _unheard_sub = session
            .declare_subscriber(key(run, Unheard::KEY))
            .callback(move |sample| {
                if let Some(u) = Unheard::from_bytes(&sample.payload().to_bytes()) {
                    if u.actor_id == k {
                        told.lock().expect("delivery").unheard(u.version);
                    }
                }
            })
            .wait()
            .map_err(zenoh_error)?;
        let publisher = session
            .declare_publisher(key(run, "chunks"))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zenoh_error)?;

        let mut link = ZenohLink {
            session,
            run,
            actor_id: k,
            learner_timeout: self.opts.learner_timeout,
            weights,
            bad_layout,
            publisher,
            delivery,
            withhold_from: self.withhold_from,
            chunks: (0..collector.len())
                // SAFETY: every bit pattern of a chunk is valid.
                .map(|_| unsafe { Box::<TrajectoryChunk>::new_zeroed().assume_init() })
                .collect(),
            learner_seen: *learner_seen,
            heard_here: Instant::now(),
            poison: self.opts.poison,
        };
        let exit = run_actor_loop(&mut link, collector, model, k, self.n_steps);
        *learner_seen = link.learner_seen;
        exit
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_run_s_end_is_kept_however_many_versions_arrive_before_it_is_taken() {
        let newest = NewestWeights::default();
        for version in 1..=20 {
            newest.offer(WeightsMessage::boxed(version, 0, &[]));
        }
        newest.offer(WeightsMessage::boxed(shm_types::FINISHED_VERSION, 0, &[]));
        // A late copy of an older version does not replace it.
        newest.offer(WeightsMessage::boxed(7, 0, &[]));
        let taken = newest.take(Duration::ZERO).map(|w| w.version);
        assert_eq!(taken, Some(shm_types::FINISHED_VERSION));
        assert!(newest.take(Duration::from_millis(1)).is_none(), "taken once");
    }

    #[test]
    fn chunks_are_lost_only_where_the_learner_s_word_comes_after_their_puts() {
        let mut d = Delivery::default();
        d.unheard(3);
        d.put(3);
        assert_eq!(
            d.lost(),
            None,
            "said before the puts: a slow actor, not a lost chunk"
        );
        std::thread::sleep(Duration::from_millis(2));
        d.put(3);
        assert_eq!(
            d.lost(),
            None,
            "a later put of the same version keeps the first put's time"
        );
        d.unheard(3);
        assert_eq!(d.lost(), Some(3));
        d.put(4);
        assert_eq!(d.lost(), None, "the word was about an older version");
        let word = Unheard {
            actor_id: 2,
            version: 9,
        };
        assert_eq!(Unheard::from_bytes(&word.to_bytes()), Some(word));
        assert_eq!(Unheard::from_bytes(b"\x01\x02"), None);
    }

    #[test]
    fn a_waiting_actor_wakes_when_weights_arrive() {
        let newest = Arc::new(NewestWeights::default());
        let sender = newest.clone();
        let put = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            sender.offer(WeightsMessage::boxed(3, 0, &[]));
        });
        let taken = newest.take(Duration::from_secs(10)).map(|w| w.version);
        put.join().unwrap();
        assert_eq!(taken, Some(3));
    }
}
