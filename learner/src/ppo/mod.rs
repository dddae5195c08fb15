//! PPO with Stable-Baselines3 semantics (SPEC section 8): the
//! [`rollout::RolloutBuffer`] of one iteration and its minibatches, [`gae`],
//! the [`loss`], [`adam`], and the [`update`] that runs the epochs, its
//! shares on [`threads`].

pub mod adam;
pub mod gae;
pub mod loss;
pub mod rollout;
pub mod threads;
pub mod update;

pub use update::{
    learning_rate, log_std_ceiling, minibatch_step, update, LogStdClamp, MinibatchStep, NonFinite,
    UpdateStats, UpdateTimes,
};
