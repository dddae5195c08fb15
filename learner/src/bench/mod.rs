//! The benchmarks behind `scripts/bench.sh`: the PPO minibatch step
//! ([`update`]), chunk and weights latency over iceoryx2 against a Unix
//! socket ([`transport`]), collection throughput of real actor processes
//! ([`collect`]), a remote actor over Zenoh ([`zenoh`]) across a veth link
//! ([`netns`]).

pub mod collect;
pub mod netns;
pub mod transport;
pub mod update;
#[cfg(feature = "zenoh")]
pub mod zenoh;
