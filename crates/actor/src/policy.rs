//! The one interface through which anything drives the robot.

use crate::observation::GraphObservation;

/// Something that turns an observation into wheel commands `(a_left, a_right)`.
///
/// The world clips each command to `[-1, 1]`, whatever the policy returns.
pub trait Policy {
    /// A short name for reports.
    fn name(&self) -> String;

    /// The action for `obs`.
    fn act(&mut self, obs: &GraphObservation) -> [f32; 2];
}
