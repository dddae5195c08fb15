//! A run: the training loop ([`run`]), its checkpoints and exact resume
//! ([`checkpoint`]), `metrics.csv` ([`metrics`]), and the validation that
//! keeps the best checkpoint ([`validation`]); TensorBoard's event files
//! ([`tensorboard`]); the run directory's lock ([`lock`]) and stop signals
//! ([`stop`]).

pub mod checkpoint;
pub mod lock;
pub mod metrics;
pub mod row_log;
pub mod run;
pub mod stop;
pub mod tensorboard;
pub mod validation;

pub use checkpoint::{latest_checkpoint, numbered_checkpoint, CHECKPOINT_FORMAT};
pub use run::{train, RunOptions, EPISODE_WINDOW};
