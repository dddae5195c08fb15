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

use anyhow::Context;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use shm_types::{TrajectoryChunk, WeightsMessage, CHUNK_CAPACITY};

use crate::config::Config;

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

/// The node of one process of a run, with Ctrl-C and SIGTERM turned into
/// termination requests that every WaitSet reports.
pub fn node(run: &str, role: &str) -> anyhow::Result<Node<Ipc>> {
    let full = format!("fam-hgnn/{run}/{role}");
    let node_name =
        NodeName::new(&full).map_err(|e| anyhow::anyhow!("`{full}` is no valid node name: {e:?}"))?;
    quiet_logging();
    let node = NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("cannot create the iceoryx2 node {full}: {e:?}"))?;
    // Whatever dead processes left behind, of this run or another.
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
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
    Node::<Ipc>::list(iceoryx2::config::Config::global_config(), |node| {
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
    Node::<Ipc>::list(iceoryx2::config::Config::global_config(), |node| {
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

/// Removes the stale resources of every dead node (of any run).
pub fn cleanup_dead_nodes() -> anyhow::Result<usize> {
    let mut removed = 0;
    Node::<Ipc>::list(iceoryx2::config::Config::global_config(), |node| {
        if let NodeState::Dead(view) = node {
            if view.try_remove_stale_resources().is_ok() {
                removed += 1;
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("cannot list the iceoryx2 nodes: {e:?}"))
    .context("cleanup")?;
    Ok(removed)
}
