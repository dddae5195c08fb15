//! Where transitions come from. PPO asks a [`TransitionSource`] for one
//! iteration of on-policy transitions and knows nothing of how they were
//! made: stepped here ([`LocalSource`]) or gathered from actor processes
//! ([`shm::ShmSource`], and [`zenoh::ZenohSource`] for actors on other hosts).
//! [`gather`] holds the bookkeeping both transports share.

pub use actor::collector::EpisodeRecord;
use model::ActorCritic;

use crate::ppo::rollout::RolloutBuffer;

pub mod gather;
pub mod local;
pub mod shm;
#[cfg(feature = "zenoh")]
pub mod zenoh;

#[cfg(feature = "zenoh")]
pub use self::zenoh::ZenohSource;
pub use local::LocalSource;
pub use shm::ShmSource;

/// What a collection reports besides the transitions.
#[derive(Debug, Clone, Default)]
pub struct Collected {
    /// Episodes that ended during the collection, in (step, environment) order.
    pub episodes: Vec<EpisodeRecord>,
    /// Seconds it took.
    pub seconds: f64,
    /// Chunks dropped for being of an old policy version (transports only).
    pub stale_dropped: usize,
    /// Chunks refused on arrival, by actor (transports only).
    pub rejected: Vec<gather::Rejected>,
    /// Environments whose transitions are missing from this iteration (an
    /// actor died and did not come back in time); PPO skips them.
    pub missing_envs: Vec<usize>,
    /// How the transport fared (transports only).
    pub transport: Option<TransportStats>,
}

/// What a transport measured during one collection.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TransportStats {
    /// Seconds to write and send the weights.
    pub publish_s: f64,
    /// Mean over the actors of how long each waited for these weights.
    pub actor_wait_s: f64,
    /// Chunk latency (an actor's send to the learner holding the chunk),
    /// median and 99th percentile, microseconds.
    pub chunk_p50_us: f64,
    /// See `chunk_p50_us`.
    pub chunk_p99_us: f64,
}

/// A source of on-policy transitions.
pub trait TransitionSource {
    /// Fills `buffer` with one iteration of transitions collected with `policy`
    /// (whose parameters are at version `version`).
    fn collect(
        &mut self,
        policy: &ActorCritic,
        version: u64,
        buffer: &mut RolloutBuffer,
    ) -> anyhow::Result<Collected>;

    /// The source's state, for a checkpoint (empty where a source keeps none).
    fn save_state(&self) -> anyhow::Result<Vec<u8>>;

    /// Continues from a saved state.
    fn restore_state(&mut self, state: &[u8]) -> anyhow::Result<()>;

    /// The run is over: let the producers know.
    fn finish(&mut self) -> anyhow::Result<()> {
        Ok(())
    }
}
