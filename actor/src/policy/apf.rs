//! The artificial potential field baseline (SPEC section 10, paper Appendix A):
//! a learning-free controller that tells how hard the world is.
//!
//! The target attracts, obstacles within reach repel; the robot drives at a
//! constant speed and turns in proportion to the angle between its heading
//! and the total force.

use glam::Vec2;

use crate::policy::Policy;
use crate::world::observation::GraphObservation;
use model::config::{ApfConfig, WorldConfig};

/// The APF controller, acting through the same interface as a learned policy.
#[derive(Debug, Clone)]
pub struct Apf {
    cfg: ApfConfig,
    reach_distance: f32,
    collision_distance: f32,
    wheel_radius: f32,
    wheel_speed_scale: f32,
}

impl Apf {
    /// A controller for the world of `world`.
    pub fn new(cfg: &ApfConfig, world: &WorldConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            reach_distance: world.reach_distance(),
            collision_distance: world.collision_distance(),
            wheel_radius: world.wheel_radius,
            wheel_speed_scale: world.wheel_speed_scale,
        }
    }

    /// The total potential force on a robot at `q` (Eqs. A.4-A.6).
    pub fn force(&self, q: Vec2, goal: Vec2, obstacles: &[Vec2]) -> Vec2 {
        let c = &self.cfg;
        let to_goal = goal - q;
        let d_goal = to_goal.length() - self.reach_distance;
        let pull = if d_goal <= c.rho_t {
            c.zeta1 * d_goal
        } else {
            c.zeta2
        };
        let mut force = to_goal.normalize_or_zero() * pull;
        for &o in obstacles {
            let away = q - o;
            let d = away.length() - self.collision_distance;
            if d <= c.rho_o {
                let d = d.max(c.min_clearance);
                let push = c.eta * (1.0 / d - 1.0 / c.rho_o) / (d * d);
                force += away.normalize_or_zero() * push;
            }
        }
        force
    }

    /// Wheel angular speeds `(omega_l, omega_r)` for a robot at `q` heading `h`.
    pub fn wheel_speeds(&self, q: Vec2, h: Vec2, goal: Vec2, obstacles: &[Vec2]) -> [f32; 2] {
        let c = &self.cfg;
        let force = self.force(q, goal, obstacles);
        // Signed angle from the heading to the force, in (-pi, pi].
        let theta = h.angle_to(force);
        let w = c.c_w * theta;
        let r = self.wheel_radius;
        [
            (2.0 * c.v - w * c.d) / (2.0 * r),
            (2.0 * c.v + w * c.d) / (2.0 * r),
        ]
    }
}

impl Policy for Apf {
    fn fork(&self) -> Option<Box<dyn Policy + Send>> {
        Some(Box::new(self.clone()))
    }

    fn name(&self) -> String {
        "apf".into()
    }

    fn act(&mut self, obs: &GraphObservation) -> anyhow::Result<[f32; 2]> {
        let node = |i: usize| Vec2::new(obs.nodes[i][0], obs.nodes[i][1]);
        let heading = Vec2::new(obs.nodes[0][4], obs.nodes[0][5]);
        let mut obstacles = [Vec2::ZERO; shm_types::MAX_OBSTACLES];
        for (k, o) in obstacles[..obs.n_obstacles].iter_mut().enumerate() {
            *o = node(2 + k);
        }
        let omega = self.wheel_speeds(node(0), heading, node(1), &obstacles[..obs.n_obstacles]);
        // Invert omega = (a + 1) * scale; the world clips to [-1, 1].
        Ok(omega.map(|w| w / self.wheel_speed_scale - 1.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::config::Config;

    fn apf() -> Apf {
        let c = Config::default();
        Apf::new(&c.apf, &c.world)
    }

    #[test]
    fn facing_the_goal_with_no_obstacle_drives_straight_at_v() {
        let a = apf();
        let [l, r] = a.wheel_speeds(Vec2::ZERO, Vec2::X, Vec2::new(1.0, 0.0), &[]);
        assert_eq!(l, r);
        assert!((l * 0.033 - 0.75).abs() < 1e-5);
    }

    #[test]
    fn a_goal_to_the_left_turns_left() {
        let a = apf();
        let [l, r] = a.wheel_speeds(Vec2::ZERO, Vec2::X, Vec2::new(1.0, 1.0), &[]);
        assert!(r > l);
        // theta = pi / 4, w = 2 theta, omega = (2v +- w D) / 2r.
        let w = 2.0 * std::f32::consts::FRAC_PI_4;
        assert!((r - (1.5 + w * 0.22) / 0.066).abs() < 1e-3);
        assert!((l - (1.5 - w * 0.22) / 0.066).abs() < 1e-3);
    }

    #[test]
    fn the_attraction_follows_the_clearance() {
        let a = apf();
        // Clearance 1.0 - 0.15 = 0.85 <= 1.5: zeta1 * 0.85.
        let f = a.force(Vec2::ZERO, Vec2::new(1.0, 0.0), &[]);
        assert!((f.x - 5.0 * 0.85).abs() < 1e-5 && f.y == 0.0);
        // Beyond rho_t: constant zeta2.
        let f = a.force(Vec2::ZERO, Vec2::new(0.0, 3.0), &[]);
        assert!((f.y - 7.5).abs() < 1e-5);
    }

    #[test]
    fn a_near_obstacle_repels_and_a_far_one_does_not() {
        let a = apf();
        let goal = Vec2::new(0.0, 3.0);
        let base = a.force(Vec2::ZERO, goal, &[]);
        // Clearance 0.4 - 0.27 = 0.13 <= 0.3.
        let near = a.force(Vec2::ZERO, goal, &[Vec2::new(0.4, 0.0)]);
        let d: f32 = 0.13;
        let push = 8.0 * (1.0 / d - 1.0 / 0.3) / (d * d);
        assert!((near.x - base.x + push).abs() < 1e-2, "{near:?}");
        let far = a.force(Vec2::ZERO, goal, &[Vec2::new(0.6, 0.0)]);
        assert_eq!(far, base);
        // Inside the obstacle the clearance is floored, still pushing out.
        let inside = a.force(Vec2::ZERO, goal, &[Vec2::new(0.1, 0.0)]);
        assert!(inside.x < -1e6 && inside.is_finite());
    }

    #[test]
    fn acts_through_the_wheel_interface() {
        let c = Config::default();
        let mut apf = Apf::new(&c.apf, &c.world);
        let mut obs = GraphObservation::default();
        obs.n_obstacles = 1;
        obs.nodes[0] = [0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        obs.nodes[1] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        obs.nodes[2] = [-1.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        let [l, r] = apf.act(&obs).unwrap();
        // omega = 0.75 / 0.033 = 22.73 rad/s = (a + 1) * 16.25.
        let a = 0.75 / 0.033 / 16.25 - 1.0;
        assert!((l - a).abs() < 1e-5 && (r - a).abs() < 1e-5);
    }
}
