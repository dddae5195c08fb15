//! FAM-HGNN in candle: the network that both the actors (to act) and the
//! learner (to train) run.
//!
//! A [`batch::GraphBatch`] of same-size scene graphs, with the FAM attention
//! the actors computed, goes through an [`encoder::Encoder`] (FAM-HGNN,
//! [`fam_hgnn::FamHgnn`], or one of the baselines of SPEC section 7) and the
//! [`actor_critic::ActorCritic`] heads. Parameters live in a
//! [`params::ParamSet`] with a flat view for optimisers, checkpoints and the
//! weight broadcast. The run [`config`] lives here too, since both sides
//! read it.

#![deny(missing_docs)]

pub mod actor_critic;
pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod encoder;
pub mod fam_hgnn;
pub mod frame;
pub mod fused;
pub mod fused_gat;
pub mod fused_gcn;
pub mod fused_mlp;
pub mod gat;
pub mod gcn;
pub mod lanes;
pub mod obs_norm;
pub mod ops;
pub mod params;
pub mod seed;

#[cfg(test)]
mod tests;

pub use actor_critic::{gaussian_sample, ActorCritic, PolicyOutput, SAME_AS_ALONE};
pub use batch::GraphBatch;
pub use config::{ActionSquash, Activation, ModelConfig, ModelKind, Readout};

/// Sets the thread counts candle needs on this kind of machine, unless the
/// user set them: unset, candle re-reads `/proc/cpuinfo` on every matmul, and
/// one thread is the fastest for these small matrices. Call it first in
/// `main`, before any other thread exists.
pub fn configure_threads() {
    for var in ["RAYON_NUM_THREADS", "CANDLE_NUM_THREADS"] {
        if std::env::var_os(var).is_none() {
            std::env::set_var(var, "1");
        }
    }
}
