//! The learner of FAM-HGNN: PPO with Stable-Baselines3 semantics on candle.
//!
//! A [`source::TransitionSource`] fills a [`rollout::RolloutBuffer`] with one
//! iteration of on-policy transitions; [`gae`] turns rewards into advantages;
//! [`ppo::update`] runs the epochs of minibatch steps ([`loss`], [`adam`]);
//! [`train`] drives the loop, writes `metrics.csv` and checkpoints, and
//! resumes; [`validation`] keeps the best checkpoint by validation scenes;
//! [`plot`] draws the curves.

#![deny(missing_docs)]

pub mod adam;
pub mod bench;
pub mod bench_report;
pub mod collect_bench;
pub mod gae;
pub mod gather;
pub mod loss;
pub mod metrics;
pub mod netns;
pub mod plot;
pub mod ppo;
pub mod results;
pub mod rollout;
pub mod shm_source;
pub mod source;
pub mod train;
pub mod transport_bench;
pub mod validation;
#[cfg(feature = "zenoh")]
pub mod zenoh_bench;
#[cfg(feature = "zenoh")]
pub mod zenoh_source;
