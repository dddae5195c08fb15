//! The iceoryx2 services of a run, opened the same way by every process.
//!
//! Every name sits under `fam-hgnn/<run>/`, so that two runs (or two tests)
//! never meet:
//! - `chunks`: trajectory chunks, actors -> learner (publish-subscribe);
//! - `chunk-ready`: an actor's wake-up call after each sent chunk (event);
//! - `weights`: the policy, learner -> actors, history 1 so that a late
//!   actor gets the current version at once (publish-subscribe);
//! - `weights-ready`: the learner's wake-up call after publishing (event);
//! - `layout`: the learner's payload layout version, so that a process of
//!   another build is refused with both versions named.
//!
//! Processes are nodes named `fam-hgnn/<run>/learner` and
//! `fam-hgnn/<run>/actor-<k>`: a node's liveness is how a process learns of
//! another's death, and the stale resources of dead nodes are removed by
//! whoever finds them.
//!
//! Each run is also its own iceoryx2 domain (a file prefix of its own, see
//! [`domain`]): iceoryx2 keeps one persistent segment per domain (its node
//! counter) that no process owns, and the run's last process to leave
//! removes it with everything else ([`RunNode`]), so nothing of a run stays
//! in `/dev/shm`.

use anyhow::Context;
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use shm_types::{TrajectoryChunk, WeightsMessage, CHUNK_CAPACITY};

use model::config::Config;

/// The service type: inter-process shared memory.
pub type Ipc = ipc::Service;

/// How long a blocking wait lasts before the waiter checks on its peers.
pub const WAIT_SLICE: std::time::Duration = std::time::Duration::from_millis(100);

/// The sizes every process must agree on, derived from the config and the
/// actor count alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sizing {
    /// Actor processes of the run.
    pub actors: usize,
    /// Environments of the largest actor share.
    pub envs_per_actor: usize,
    /// Chunks one actor sends per iteration.
    pub chunks_per_actor: usize,
}

impl Sizing {
    /// The sizes for `config` split over `actors` processes.
    pub fn new(config: &Config, actors: usize) -> anyhow::Result<Self> {
        anyhow::ensure!(actors >= 1, "at least one actor is needed");
        anyhow::ensure!(
            actors <= config.ppo.n_envs,
            "{actors} actors for {} environments (ppo.n_envs): each actor needs one at least",
            config.ppo.n_envs
        );
        let envs_per_actor = config.ppo.n_envs.div_ceil(actors);
        let chunks_per_actor = envs_per_actor * config.ppo.n_steps.div_ceil(CHUNK_CAPACITY);
        Ok(Self {
            actors,
            envs_per_actor,
            chunks_per_actor,
        })
    }

    /// Room for the actors plus replacements started while a dead one's
    /// ports are not yet cleaned up.
    fn max_peers(&self) -> usize {
        2 * self.actors + 2
    }
}

/// The file prefix of a run's iceoryx2 domain: `iox2_` and a hash of the
/// run id (short, so that socket paths stay within their limit).
pub fn domain_prefix(run: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for byte in run.bytes() {
        h ^= byte as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("iox2_{:012x}_", h & 0xffff_ffff_ffff)
}

/// The iceoryx2 config of a run: the defaults in the run's own domain.
pub fn domain(run: &str) -> anyhow::Result<iceoryx2::config::Config> {
    let prefix = domain_prefix(run);
    let mut config = iceoryx2::config::Config::default();
    config.global.prefix = iceoryx2::prelude::FileName::new(prefix.as_bytes())
        .map_err(|e| anyhow::anyhow!("`{prefix}` is no valid iceoryx2 prefix: {e:?}"))?;
    Ok(config)
}

/// `fam-hgnn/<run>/<what>`.
pub fn name(run: &str, what: &str) -> anyhow::Result<ServiceName> {
    let full = format!("fam-hgnn/{run}/{what}");
    ServiceName::new(&full).map_err(|e| anyhow::anyhow!("`{full}` is no valid service name: {e:?}"))
}

/// Quiets iceoryx2's own logging to errors (it warns on every start that no
/// config file was found, and the defaults are what the run wants).
pub fn quiet_logging() {
    set_log_level(LogLevel::Error);
}

/// The node of one process of a run: its ports live as long as it does, and
/// when the run's last process drops its node, the run's domain goes too.
pub struct RunNode {
    node: Option<Node<Ipc>>,
    run: String,
}

impl std::ops::Deref for RunNode {
    type Target = Node<Ipc>;
    fn deref(&self) -> &Node<Ipc> {
        self.node.as_ref().expect("present until drop")
    }
}

impl Drop for RunNode {
    fn drop(&mut self) {
        drop(self.node.take());
        let _ = leave_domain(&self.run);
    }
}

/// Turns Ctrl-C, SIGTERM and a hang-up (SIGHUP, the terminal closed) into
/// termination requests that every WaitSet and node wait reports, from now
/// on. Idempotent.
///
/// iceoryx2 installs its handler lazily, at the first check for a request:
/// a signal between a node's creation and that check would kill the process
/// and leave the node dead in `/dev/shm`. So every process calls this before
/// its first node ([`node`] does), and the learner before its own Ctrl-C
/// handler, which chains after this one.
pub fn catch_termination_requests() -> anyhow::Result<()> {
    static INSTALLED: std::sync::OnceLock<()> = std::sync::OnceLock::new();
    if INSTALLED.get().is_some() {
        return Ok(());
    }
    // The first call installs iceoryx2's handler. It also consumes a pending
    // request, of which there is none before any handler was installed.
    let _ = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
    // SAFETY: the action only calls raise(3), which is async-signal-safe.
    unsafe {
        signal_hook::low_level::register(signal_hook::consts::SIGHUP, || {
            let _ = signal_hook::low_level::raise(signal_hook::consts::SIGTERM);
        })
    }
    .context("cannot install the SIGHUP handler")?;
    let _ = INSTALLED.set(());
    Ok(())
}

/// The node of one process of a run, with Ctrl-C, SIGTERM and SIGHUP turned
/// into termination requests that every WaitSet reports.
pub fn node(run: &str, role: &str) -> anyhow::Result<RunNode> {
    catch_termination_requests()?;
    let full = format!("fam-hgnn/{run}/{role}");
    let node_name =
        NodeName::new(&full).map_err(|e| anyhow::anyhow!("`{full}` is no valid node name: {e:?}"))?;
    quiet_logging();
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&domain(run)?)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("cannot create the iceoryx2 node {full}: {e:?}"))?;
    // Whatever dead processes of the run left behind.
    let _ = node.try_cleanup_dead_nodes();
    Ok(RunNode {
        node: Some(node),
        run: run.to_string(),
    })
}

/// Removes the stale resources of the run's dead nodes and, if no node of
/// the run is left (alive, being created or unreadable), the domain's own
/// segment: the run is over. Returns whether the domain is gone.
pub fn leave_domain(run: &str) -> anyhow::Result<bool> {
    let config = domain(run)?;
    let mut others = false;
    Node::<Ipc>::list(&config, |node| {
        match node {
            NodeState::Dead(view) => {
                let _ = view.try_remove_stale_resources();
            }
            NodeState::Alive(_) | NodeState::Inaccessible(_) | NodeState::Undefined(_) => others = true,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("cannot list the iceoryx2 nodes of run {run}: {e:?}"))?;
    if others {
        return Ok(false);
    }
    // SAFETY: no process of the run is left in its domain (checked just
    // above), and no other run shares the domain.
    unsafe { iceoryx2::testing::remove_global_mgmt_segment::<Ipc>(&config) }
        .map_err(|e| anyhow::anyhow!("cannot remove the iceoryx2 domain of run {run}: {e:?}"))?;
    Ok(true)
}

/// The trajectory-chunk service.
pub fn chunks(
    node: &Node<Ipc>,
    run: &str,
    s: Sizing,
) -> anyhow::Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, TrajectoryChunk, ()>>
{
    node.service_builder(&name(run, "chunks")?)
        .publish_subscribe::<TrajectoryChunk>()
        .max_publishers(s.max_peers())
        .max_subscribers(2)
        .max_nodes(s.max_peers() + 4)
        .history_size(0)
        // Room for a whole iteration of every actor: the learner drains as
        // they come, so the buffer never overflows and nothing is lost.
        .subscriber_max_buffer_size(s.chunks_per_actor + 2)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("cannot open the chunk service of run {run}: {e:?}"))
}

/// The weights service.
pub fn weights(
    node: &Node<Ipc>,
    run: &str,
    s: Sizing,
) -> anyhow::Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, WeightsMessage, ()>>
{
    node.service_builder(&name(run, "weights")?)
        .publish_subscribe::<WeightsMessage>()
        .max_publishers(2)
        .max_subscribers(s.max_peers())
        .max_nodes(s.max_peers() + 4)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("cannot open the weights service of run {run}: {e:?}"))
}

/// The layout-version service.
pub fn layout(
    node: &Node<Ipc>,
    run: &str,
    s: Sizing,
) -> anyhow::Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, u32, ()>> {
    node.service_builder(&name(run, "layout")?)
        .publish_subscribe::<u32>()
        .max_publishers(2)
        .max_subscribers(s.max_peers())
        .max_nodes(s.max_peers() + 4)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("cannot open the layout service of run {run}: {e:?}"))
}

/// An event service (`chunk-ready` or `weights-ready`).
pub fn event(
    node: &Node<Ipc>,
    run: &str,
    what: &str,
    s: Sizing,
) -> anyhow::Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>> {
    node.service_builder(&name(run, what)?)
        .event()
        .max_notifiers(s.max_peers())
        .max_listeners(s.max_peers())
        .max_nodes(s.max_peers() + 4)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("cannot open the {what} event of run {run}: {e:?}"))
}

/// A listener of the run's event `what`.
pub fn listener(node: &Node<Ipc>, run: &str, what: &str, s: Sizing) -> anyhow::Result<Listener<Ipc>> {
    event(node, run, what, s)?
        .listener_builder()
        .create()
        .map_err(ipc_error)
}

/// A notifier of the run's event `what`.
pub fn notifier(node: &Node<Ipc>, run: &str, what: &str, s: Sizing) -> anyhow::Result<Notifier<Ipc>> {
    event(node, run, what, s)?
        .notifier_builder()
        .create()
        .map_err(ipc_error)
}

/// An iceoryx2 error (they implement `Debug` only) as an [`anyhow::Error`].
pub fn ipc_error(e: impl std::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("iceoryx2: {e:?}")
}

/// Waits at most one [`WAIT_SLICE`] on `waitset` for events of `listener`
/// (attached as `guard`), consuming them so that the WaitSet does not spin.
/// Returns `false` on a termination request (SIGTERM, Ctrl-C).
pub fn wait_slice(
    waitset: &WaitSet<Ipc>,
    guard: &iceoryx2::waitset::WaitSetGuard<'_, '_, Ipc>,
    listener: &iceoryx2::port::listener::Listener<Ipc>,
) -> anyhow::Result<bool> {
    let result = waitset
        .wait_and_process_once_with_timeout(
            |id| {
                if id.has_event_from(guard) {
                    let _ = listener.try_wait(|_| {});
                }
                CallbackProgression::Continue
            },
            WAIT_SLICE,
        )
        .map_err(|e| anyhow::anyhow!("iceoryx2 WaitSet: {e:?}"))?;
    Ok(!matches!(
        result,
        iceoryx2::waitset::WaitSetRunResult::TerminationRequest
            | iceoryx2::waitset::WaitSetRunResult::Interrupt
    ))
}

/// Whether a node of this run is alive, dead, or absent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Liveness {
    /// Its process runs.
    Alive,
    /// Its process died without cleaning up (its resources are being removed).
    Dead,
    /// No such node.
    Absent,
}

/// The liveness of `fam-hgnn/<run>/<role>`; stale resources of dead nodes
/// are removed on the way.
pub fn liveness(run: &str, role: &str) -> anyhow::Result<Liveness> {
    let wanted = format!("fam-hgnn/{run}/{role}");
    let mut state = Liveness::Absent;
    Node::<Ipc>::list(&domain(run)?, |node| {
        match node {
            NodeState::Alive(view) => {
                if view
                    .details()
                    .as_ref()
                    .is_some_and(|d| d.name().as_str() == wanted)
                {
                    state = Liveness::Alive;
                }
            }
            NodeState::Dead(view) => {
                if view
                    .details()
                    .as_ref()
                    .is_some_and(|d| d.name().as_str() == wanted)
                    && state != Liveness::Alive
                {
                    state = Liveness::Dead;
                }
                let _ = view.try_remove_stale_resources();
            }
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("cannot list the iceoryx2 nodes: {e:?}"))?;
    Ok(state)
}

/// The nodes of a run and their liveness, touching nothing.
pub fn run_nodes(run: &str) -> anyhow::Result<Vec<(String, Liveness)>> {
    let prefix = format!("fam-hgnn/{run}/");
    let mut found = Vec::new();
    Node::<Ipc>::list(&domain(run)?, |node| {
        let (details, state) = match &node {
            NodeState::Alive(view) => (view.details().clone(), Liveness::Alive),
            NodeState::Dead(view) => (view.details().clone(), Liveness::Dead),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => (None, Liveness::Absent),
        };
        if let Some(d) = details {
            if d.name().as_str().starts_with(&prefix) {
                found.push((d.name().as_str().to_string(), state));
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("cannot list the iceoryx2 nodes: {e:?}"))?;
    Ok(found)
}

/// What a run left behind after its processes died: the stale resources of
/// its dead nodes and, once none is alive, its domain. Returns the number
/// of dead nodes cleaned.
pub fn cleanup_run(run: &str) -> anyhow::Result<usize> {
    let dead = run_nodes(run)?
        .iter()
        .filter(|(_, state)| *state == Liveness::Dead)
        .count();
    leave_domain(run).context("cleanup")?;
    Ok(dead)
}
