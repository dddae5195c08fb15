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

    /// How many episodes an evaluation may run side by side through
    /// [`Policy::act_slots`] (1: one at a time, through [`Policy::act`]).
    fn lockstep(&self) -> usize {
        1
    }

    /// Episode `seed` starts in slot `slot` (below [`Policy::lockstep`]) of
    /// an evaluation running several side by side.
    fn begin_episode_in(&mut self, slot: usize, seed: u64) {
        debug_assert_eq!(slot, 0, "a policy of lockstep 1 has one slot");
        self.begin_episode(seed);
    }

    /// The actions of several episodes at once: `(slot, observation)` pairs,
    /// each slot's episode begun by [`Policy::begin_episode_in`]. Each action
    /// is the one [`Policy::act`] would give that episode alone.
    fn act_slots(&mut self, obs: &[(usize, &GraphObservation)]) -> anyhow::Result<Vec<[f32; 2]>> {
        obs.iter().map(|(_, o)| self.act(o)).collect()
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
