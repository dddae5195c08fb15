//! The one interface through which anything drives the robot, and its two
//! kinds: the [`apf`] baseline and a trained [`network`].

pub mod apf;
pub mod network;

use crate::world::observation::GraphObservation;

/// Something that turns an observation into wheel commands `(a_left, a_right)`.
///
/// The world clips each command to `[-1, 1]`, whatever the policy returns.
pub trait Policy {
    /// A short name for reports.
    fn name(&self) -> String;

    /// The action for `obs`.
    fn act(&mut self, obs: &GraphObservation) -> anyhow::Result<[f32; 2]>;

    /// A new episode, seeded `seed`, starts: a stochastic policy reseeds
    /// here, so that an episode's actions depend on its seed alone.
    fn begin_episode(&mut self, seed: u64) {
        let _ = seed;
    }

    /// A copy that acts as this one does, for another thread of an
    /// evaluation (`None`: the policy evaluates on one thread).
    fn fork(&self) -> Option<Box<dyn Policy + Send>> {
        None
    }

    /// Fails unless the policy can act in scenes of `obstacles` obstacles
    /// (the MLP baseline takes one count only).
    fn check_obstacles(&self, obstacles: usize) -> anyhow::Result<()> {
        let _ = obstacles;
        Ok(())
    }
}
