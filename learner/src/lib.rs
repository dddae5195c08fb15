//! The learner of FAM-HGNN: PPO with Stable-Baselines3 semantics on candle.
//!
//! A [`source::TransitionSource`] fills a [`ppo::rollout::RolloutBuffer`]
//! with one iteration of on-policy transitions; [`ppo`] turns them into a
//! policy update; [`train`] drives the loop, writes `metrics.csv` and
//! checkpoints, resumes, and validates; [`bench`] measures every stage and
//! [`report`] writes what a person reads.

#![deny(missing_docs)]

pub mod bench;
pub mod ppo;
pub mod report;
pub mod source;
pub mod stats;
pub mod train;
