//! The actor processes of a run: the run's iceoryx2 services
//! ([`transport`]), `actor run` over shared memory ([`shm`]) and `actor
//! connect` over Zenoh ([`zenoh`]), both driven by the one [`actor_loop`];
//! the certificates of Zenoh's TLS links ([`certs`]).

pub mod actor_loop;
#[cfg(feature = "zenoh")]
pub mod certs;
pub mod shm;
pub mod transport;
#[cfg(feature = "zenoh")]
pub mod zenoh;
