//! One obstacle-avoidance episode (SPEC sections 1-5) on a rapier2d pipeline.
//!
//! The robot is a kinematic, velocity-driven rigid body: each step sets its
//! linear velocity `v (cos psi, sin psi)` from the current heading and its
//! angular velocity `w`, and rapier integrates the pose. The target and the
//! obstacles have no physical presence (the robot passes through them), so
//! they are analytic circles: a distance test per obstacle is all a collision
//! is, and keeping them out of rapier's broad phase keeps the step cheap.
//!
//! What the policy sees of a world: its [`graph`] of typed edges, the
//! [`fam`] attention of each edge, and the [`observation`] that packs both
//! in the layout of a shared-memory transition.

pub mod fam;
pub mod graph;
pub mod observation;

use std::sync::atomic::{AtomicU64, Ordering};

use glam::Vec2;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use rapier2d::prelude::*;
use serde::{Deserialize, Serialize};
use shm_types::{MAX_NODES, MAX_OBSTACLES, NODE_FEATURES};

use model::config::{check_obstacle_count, ConfigError, RewardConfig, WorldConfig};

/// An action with a NaN or an infinity in it, refused by [`World::step`].
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("the action {0:?} is not finite: the policy produced NaN or an infinity")]
pub struct NonFiniteAction(pub [f32; 2]);

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EndCause {
    /// The robot's centre came within reach of the target.
    Reached,
    /// The robot left the map.
    OutOfMap,
    /// The step limit was hit (a truncation, not a termination).
    Timeout,
}

/// What a step tells besides its reward.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepInfo {
    /// The robot is within collision range of some obstacle after this step.
    pub collided_now: bool,
    /// The episode has collided at least once so far.
    pub collided: bool,
    /// The episode ended here by reaching the target without ever colliding.
    pub success: bool,
    /// Why the episode ended at this step, if it did.
    pub cause: Option<EndCause>,
}

/// The outcome of one [`World::step`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// The step's reward (SPEC section 5).
    pub reward: f32,
    /// The episode ended by reaching the target or leaving the map.
    pub terminated: bool,
    /// The episode ended by the step limit.
    pub truncated: bool,
    /// Collision and termination details.
    pub info: StepInfo,
}

/// The rapier state that carries the robot.
struct Physics {
    world: PhysicsWorld,
    robot: RigidBodyHandle,
}

impl Physics {
    fn new(dt: f32) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = dt;
        // The robot is the world's only body, kinematic and without contacts:
        // the solver's substeps would only split its pose integration into
        // equal parts (the same pose up to rounding). One substep makes the
        // world step markedly cheaper (BENCHMARKS.md, the world).
        world.integration_parameters.num_solver_iterations = 1;
        let robot = world.insert_body(RigidBodyBuilder::kinematic_velocity_based().can_sleep(false));
        Self { world, robot }
    }

    fn place(&mut self, position: Vec2, heading_angle: f32) {
        let body = &mut self.world.bodies[self.robot];
        body.set_position(Pose::new(position, heading_angle), true);
        body.set_linvel(Vector::ZERO, true);
        body.set_angvel(0.0, true);
    }

    fn drive(&mut self, linvel: Vec2, angvel: f32) {
        let body = &mut self.world.bodies[self.robot];
        body.set_linvel(linvel, true);
        body.set_angvel(angvel, true);
        self.world.step();
    }

    fn position(&self) -> Vec2 {
        self.world.bodies[self.robot].translation()
    }

    /// The exact pose: translation and the rotation's `(cos, sin)`.
    fn pose(&self) -> ([f32; 2], [f32; 2]) {
        let body = &self.world.bodies[self.robot];
        let (t, r) = (body.translation(), body.rotation());
        ([t.x, t.y], [r.re, r.im])
    }

    fn set_pose(&mut self, translation: [f32; 2], rotation: [f32; 2]) {
        let mut pose = Pose::new(Vec2::from(translation), 0.0);
        pose.rotation.re = rotation[0];
        pose.rotation.im = rotation[1];
        let body = &mut self.world.bodies[self.robot];
        body.set_position(pose, true);
        body.set_linvel(Vector::ZERO, true);
        body.set_angvel(0.0, true);
    }

    fn heading(&self) -> Vec2 {
        let rot = self.world.bodies[self.robot].rotation();
        Vec2::new(rot.re, rot.im)
    }
}

/// Everything that makes a world's episode, to the bit: saved in a
/// checkpoint so that a resumed run continues each episode exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldState {
    /// Robot translation.
    pub translation: [f32; 2],
    /// Robot rotation as `(cos, sin)`.
    pub rotation: [f32; 2],
    /// Linear velocity set on the last step.
    pub velocity: [f32; 2],
    /// Target centre.
    pub target: [f32; 2],
    /// Obstacle centres.
    pub obstacles: Vec<[f32; 2]>,
    /// Centre distances to each obstacle after the last step.
    pub obstacle_dist: Vec<f32>,
    /// Centre distance to the target after the last step.
    pub target_dist: f32,
    /// Steps taken in the episode.
    pub steps: u32,
    /// Whether the episode has collided.
    pub collided: bool,
    /// Steps spent in collision.
    pub collision_steps: u32,
    /// Return so far.
    pub episode_return: f32,
    /// Whether the episode has ended.
    pub done: bool,
}

/// One episode of the obstacle-avoidance task.
pub struct World {
    cfg: WorldConfig,
    reward: RewardConfig,
    physics: Physics,
    n_obstacles: usize,
    target: Vec2,
    obstacles: [Vec2; MAX_OBSTACLES],
    obstacle_dist: [f32; MAX_OBSTACLES],
    target_dist: f32,
    velocity: Vec2,
    steps: u32,
    collided: bool,
    collision_steps: u32,
    episode_return: f32,
    done: bool,
    scene_id: u64,
}

impl World {
    /// A world with `cfg.obstacles` obstacles; call [`World::reset`] before stepping.
    pub fn new(cfg: &WorldConfig, reward: &RewardConfig) -> Result<Self, ConfigError> {
        check_obstacle_count("world.obstacles", cfg.obstacles)?;
        let mut world = Self {
            cfg: cfg.clone(),
            reward: reward.clone(),
            physics: Physics::new(cfg.dt()),
            n_obstacles: cfg.obstacles,
            target: Vec2::ZERO,
            obstacles: [Vec2::ZERO; MAX_OBSTACLES],
            obstacle_dist: [0.0; MAX_OBSTACLES],
            target_dist: 0.0,
            velocity: Vec2::ZERO,
            steps: 0,
            collided: false,
            collision_steps: 0,
            episode_return: 0.0,
            done: true,
            scene_id: 0,
        };
        world.reset(0);
        Ok(world)
    }

    /// Starts a new episode; the seed fixes it bit for bit.
    pub fn reset(&mut self, seed: u64) {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let c = &self.cfg;
        let spawn = Vec2::new(c.spawn_x, uniform(&mut rng, c.spawn_y_range));
        self.target = Vec2::new(c.target_x, uniform(&mut rng, c.target_y_range));
        for o in &mut self.obstacles[..self.n_obstacles] {
            let x = uniform(&mut rng, c.obstacle_range);
            let y = uniform(&mut rng, c.obstacle_range);
            *o = Vec2::new(x, y);
        }
        self.physics.place(spawn, 0.0);
        self.velocity = Vec2::ZERO;
        self.target_dist = spawn.distance(self.target);
        for i in 0..self.n_obstacles {
            self.obstacle_dist[i] = spawn.distance(self.obstacles[i]);
        }
        self.steps = 0;
        self.collided = false;
        self.collision_steps = 0;
        self.episode_return = 0.0;
        self.done = false;
        self.scene_id = next_scene_id();
    }

    /// Changes the obstacle count; takes effect at the next [`World::reset`].
    pub fn set_obstacle_count(&mut self, n: usize) -> Result<(), ConfigError> {
        check_obstacle_count("obstacles", n)?;
        self.n_obstacles = n;
        self.cfg.obstacles = n;
        self.done = true;
        Ok(())
    }

    /// Wheel angular speeds (rad/s) of an action, clipped to `[-1, 1]` first.
    pub fn wheel_speeds(&self, action: [f32; 2]) -> [f32; 2] {
        action.map(|a| (a.clamp(-1.0, 1.0) + 1.0) * self.cfg.wheel_speed_scale)
    }

    /// Acts once: `action = (a_left, a_right)` held for `world.action_repeat`
    /// physics steps, or until the episode ends within them. The step's
    /// reward is their sum; it has collided now if any of them collided.
    /// Refuses a NaN or infinite action (a diverged policy), which the clamp
    /// to `[-1, 1]` would otherwise turn into wheel speeds.
    ///
    /// # Panics
    /// If the episode has ended: call [`World::reset`] first.
    pub fn step(&mut self, action: [f32; 2]) -> Result<Step, NonFiniteAction> {
        assert!(
            !self.done,
            "World::step after the episode ended: call reset first"
        );
        if !action.iter().all(|a| a.is_finite()) {
            return Err(NonFiniteAction(action));
        }
        let mut step = self.physics_step(action);
        for _ in 1..self.cfg.action_repeat {
            if self.done {
                break;
            }
            let next = self.physics_step(action);
            step = Step {
                reward: step.reward + next.reward,
                info: StepInfo {
                    collided_now: step.info.collided_now || next.info.collided_now,
                    ..next.info
                },
                ..next
            };
        }
        Ok(step)
    }

    /// One physics step under a finite action.
    fn physics_step(&mut self, action: [f32; 2]) -> Step {
        let [omega_l, omega_r] = self.wheel_speeds(action);
        let r = self.cfg.wheel_radius;
        let v = r * (omega_l + omega_r) / 2.0;
        let w = r * (omega_r - omega_l) / self.cfg.track;
        self.velocity = self.physics.heading() * v;
        self.physics.drive(self.velocity, w);
        self.steps += 1;

        let p = self.physics.position();
        let rw = &self.reward;
        let d = p.distance(self.target);
        let e = self.target_dist - d;
        self.target_dist = d;
        let mut reward = if e >= 0.0 {
            rw.target_coef * e
        } else {
            rw.avoiding_coef * rw.target_coef * e
        };
        reward += rw.time_penalty;

        let limit = self.cfg.map_limit;
        let mut cause = None;
        if p.x.abs() >= limit || p.y.abs() >= limit {
            reward = rw.out_of_map;
            cause = Some(EndCause::OutOfMap);
        } else if d < self.cfg.reach_distance() {
            reward = rw.reached;
            cause = Some(EndCause::Reached);
        }

        // The obstacle terms apply on terminal steps too.
        let collision = self.cfg.collision_distance();
        let mut collided_now = false;
        for i in 0..self.n_obstacles {
            let d_i = p.distance(self.obstacles[i]);
            if d_i < collision {
                reward += rw.collision_penalty;
                collided_now = true;
            }
            if d_i < rw.obstacle_range {
                reward += rw.obstacle_coef * (self.obstacle_dist[i] - d_i);
            }
            self.obstacle_dist[i] = d_i;
        }
        if collided_now {
            self.collided = true;
            self.collision_steps += 1;
        }

        let terminated = cause.is_some();
        let truncated = !terminated && self.steps >= self.cfg.max_steps;
        if truncated {
            cause = Some(EndCause::Timeout);
        }
        self.done = terminated || truncated;
        self.episode_return += reward;
        Step {
            reward,
            terminated,
            truncated,
            info: StepInfo {
                collided_now,
                collided: self.collided,
                success: cause == Some(EndCause::Reached) && !self.collided,
                cause,
            },
        }
    }

    /// The flat observation of SPEC section 4, `8 + 2n` values.
    pub fn observation(&self) -> Vec<f32> {
        let mut obs = Vec::with_capacity(self.observation_dim());
        let (p, v, h) = (self.position(), self.velocity, self.heading());
        obs.extend_from_slice(&[p.x, p.y, v.x, v.y, h.x, h.y, self.target.x, self.target.y]);
        for o in self.obstacles() {
            obs.extend_from_slice(&[o.x, o.y]);
        }
        obs
    }

    /// Length of [`World::observation`].
    pub fn observation_dim(&self) -> usize {
        8 + 2 * self.n_obstacles
    }

    /// Writes the node features of SPEC section 6 (robot, target, obstacles;
    /// zero-padded) into the first `2 + n` rows of `nodes`, and zeroes the rest.
    pub fn write_nodes(&self, nodes: &mut [[f32; NODE_FEATURES]; MAX_NODES]) {
        let (p, v, h) = (self.position(), self.velocity, self.heading());
        nodes[0] = [p.x, p.y, v.x, v.y, h.x, h.y];
        nodes[1] = [self.target.x, self.target.y, 0.0, 0.0, 0.0, 0.0];
        for (row, o) in nodes[2..].iter_mut().zip(self.obstacles()) {
            *row = [o.x, o.y, 0.0, 0.0, 0.0, 0.0];
        }
        for row in &mut nodes[2 + self.n_obstacles..] {
            *row = [0.0; NODE_FEATURES];
        }
    }

    /// The robot's centre.
    pub fn position(&self) -> Vec2 {
        self.physics.position()
    }

    /// The robot's heading unit vector.
    pub fn heading(&self) -> Vec2 {
        self.physics.heading()
    }

    /// The world-frame linear velocity set on the last step (zero at reset).
    pub fn velocity(&self) -> Vec2 {
        self.velocity
    }

    /// The target's centre.
    pub fn target(&self) -> Vec2 {
        self.target
    }

    /// The obstacles' centres.
    pub fn obstacles(&self) -> &[Vec2] {
        &self.obstacles[..self.n_obstacles]
    }

    /// The number of obstacles.
    pub fn obstacle_count(&self) -> usize {
        self.n_obstacles
    }

    /// Physics steps taken in this episode (`action_repeat` per decision).
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Undiscounted sum of this episode's rewards so far.
    pub fn episode_return(&self) -> f32 {
        self.episode_return
    }

    /// Steps of this episode that ended inside some obstacle's collision range.
    pub fn collision_steps(&self) -> u32 {
        self.collision_steps
    }

    /// Whether the episode has ended.
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Changes whenever the target or the obstacles may have moved (a reset,
    /// a new scene): what observers key their static edges on.
    pub fn scene_id(&self) -> u64 {
        self.scene_id
    }

    /// The world's configuration.
    pub fn config(&self) -> &WorldConfig {
        &self.cfg
    }

    /// The exact state of the episode.
    pub fn state(&self) -> WorldState {
        let (translation, rotation) = self.physics.pose();
        let n = self.n_obstacles;
        WorldState {
            translation,
            rotation,
            velocity: self.velocity.into(),
            target: self.target.into(),
            obstacles: self.obstacles[..n].iter().map(|&o| o.into()).collect(),
            obstacle_dist: self.obstacle_dist[..n].to_vec(),
            target_dist: self.target_dist,
            steps: self.steps,
            collided: self.collided,
            collision_steps: self.collision_steps,
            episode_return: self.episode_return,
            done: self.done,
        }
    }

    /// Continues from a saved state; stepping on gives the same episode as
    /// the world the state was taken from.
    pub fn restore(&mut self, s: &WorldState) -> Result<(), ConfigError> {
        check_obstacle_count("world state obstacles", s.obstacles.len())?;
        if s.obstacle_dist.len() != s.obstacles.len() {
            return Err(ConfigError::Invalid {
                field: "world state obstacle_dist",
                problem: format!(
                    "{} distances for {} obstacles",
                    s.obstacle_dist.len(),
                    s.obstacles.len()
                ),
            });
        }
        let n = s.obstacles.len();
        self.n_obstacles = n;
        self.cfg.obstacles = n;
        self.physics.set_pose(s.translation, s.rotation);
        self.velocity = s.velocity.into();
        self.target = s.target.into();
        for i in 0..n {
            self.obstacles[i] = s.obstacles[i].into();
            self.obstacle_dist[i] = s.obstacle_dist[i];
        }
        self.target_dist = s.target_dist;
        self.steps = s.steps;
        self.collided = s.collided;
        self.collision_steps = s.collision_steps;
        self.episode_return = s.episode_return;
        self.done = s.done;
        self.scene_id = next_scene_id();
        Ok(())
    }

    /// Places the robot at a pose, at rest, without touching the episode's
    /// counters. For tests and scripted scenes.
    pub fn teleport(&mut self, position: Vec2, heading_angle: f32) {
        self.physics.place(position, heading_angle);
        self.velocity = Vec2::ZERO;
        self.target_dist = position.distance(self.target);
        for i in 0..self.n_obstacles {
            self.obstacle_dist[i] = position.distance(self.obstacles[i]);
        }
    }

    /// Moves the target and the obstacles. For tests and scripted scenes.
    pub fn set_scene(&mut self, target: Vec2, obstacles: &[Vec2]) -> Result<(), ConfigError> {
        check_obstacle_count("obstacles", obstacles.len())?;
        self.n_obstacles = obstacles.len();
        self.target = target;
        self.obstacles[..obstacles.len()].copy_from_slice(obstacles);
        self.scene_id = next_scene_id();
        let p = self.position();
        self.teleport(p, self.heading().to_angle());
        Ok(())
    }
}

/// Scene ids are unique across every world of the process, so that an
/// observer moved from one world to another never mistakes their scenes.
fn next_scene_id() -> u64 {
    static NEXT: AtomicU64 = AtomicU64::new(1);
    NEXT.fetch_add(1, Ordering::Relaxed)
}

fn uniform(rng: &mut Pcg64Mcg, half_width: f32) -> f32 {
    if half_width == 0.0 {
        0.0
    } else {
        rng.random_range(-half_width..half_width)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::config::Config;

    const FULL: [f32; 2] = [1.0, 1.0];

    fn world() -> World {
        let c = Config::default();
        World::new(&c.world, &c.reward).unwrap()
    }

    /// A world whose scene is placed by hand: the robot at `robot`, heading +x.
    fn scene(robot: Vec2, target: Vec2, obstacles: &[Vec2]) -> World {
        let mut w = world();
        w.reset(1);
        w.set_scene(target, obstacles).unwrap();
        w.teleport(robot, 0.0);
        w
    }

    #[test]
    fn a_non_finite_action_is_refused_and_leaves_the_world_as_it_was() {
        let mut w = World::new(&WorldConfig::default(), &RewardConfig::default()).unwrap();
        w.reset(3);
        let before = w.state();
        for bad in [
            [f32::NAN, 0.0],
            [0.0, f32::INFINITY],
            [f32::NEG_INFINITY, f32::NAN],
        ] {
            assert!(w.step(bad).is_err(), "{bad:?}");
        }
        assert_eq!(w.state(), before);
        assert!(w.step([0.5, 0.5]).is_ok());
    }

    #[test]
    fn straight_drive_at_full_speed_covers_top_speed_times_time() {
        let far = [Vec2::new(0.0, 2.0)];
        let mut w = scene(Vec2::new(-1.5, -1.0), Vec2::new(1.7, -1.0), &far);
        let dt = w.config().dt();
        let start = w.position();
        for k in 1..=200u32 {
            w.step(FULL).unwrap();
            let covered = w.position().distance(start);
            let expected = 1.0725 * k as f32 * dt;
            assert!(
                (covered - expected).abs() < 1e-4,
                "k={k}: {covered} vs {expected}"
            );
            assert!((w.position().y - start.y).abs() < 1e-6);
        }
        assert!((w.velocity().length() - 1.0725).abs() < 1e-5);
    }

    #[test]
    fn one_wheel_stopped_pivots_about_that_wheel() {
        let far = [Vec2::new(1.0, 1.5)];
        let mut w = scene(Vec2::new(0.0, -1.0), Vec2::new(1.7, -1.7), &far);
        let half_track = w.config().track / 2.0;
        // Left wheel stopped (a = -1), right at full speed: counter-clockwise
        // about the left wheel, which sits at +y of a robot heading +x.
        let pivot = w.position() + Vec2::new(0.0, half_track);
        let w_rate = w.config().wheel_radius * 32.5 / w.config().track;
        let steps_per_turn = (std::f32::consts::TAU / (w_rate * w.config().dt())).round() as u32;
        let mut max_angle = 0.0f32;
        for _ in 0..steps_per_turn {
            w.step([-1.0, 1.0]).unwrap();
            let radius = w.position().distance(pivot);
            assert!((radius - half_track).abs() < 2e-3, "radius {radius}");
            max_angle = max_angle.max(w.heading().to_angle());
        }
        // A full revolution brings it back to the start, heading +x.
        assert!(w.position().distance(Vec2::new(0.0, -1.0)) < 3e-3);
        assert!(w.heading().angle_to(Vec2::X).abs() < 0.03);
        assert!(max_angle > 3.0, "it turned counter-clockwise through pi");
    }

    #[test]
    fn leaving_the_map_gives_minus_ten_and_terminates() {
        let far = [Vec2::new(0.0, 0.0)];
        let mut w = scene(Vec2::new(2.198, 0.5), Vec2::new(1.7, -1.5), &far);
        let s = w.step(FULL).unwrap();
        assert_eq!(s.reward, -10.0);
        assert!(s.terminated && !s.truncated);
        assert_eq!(s.info.cause, Some(EndCause::OutOfMap));
        assert!(!s.info.success);
        assert!(w.is_done());
    }

    #[test]
    fn reaching_gives_fifty_and_terminates() {
        let far = [Vec2::new(-1.0, 1.0)];
        let mut w = scene(Vec2::new(1.7 - 0.151, 0.0), Vec2::new(1.7, 0.0), &far);
        let s = w.step(FULL).unwrap();
        assert_eq!(s.reward, 50.0);
        assert!(s.terminated && !s.truncated);
        assert_eq!(s.info.cause, Some(EndCause::Reached));
        assert!(s.info.success);
    }

    #[test]
    fn obstacle_terms_apply_on_a_terminal_step() {
        // An obstacle right beside the target: the reaching step also collides.
        let obstacle = [Vec2::new(1.7, 0.2)];
        let mut w = scene(Vec2::new(1.7 - 0.151, 0.0), Vec2::new(1.7, 0.0), &obstacle);
        let before = w.position().distance(obstacle[0]);
        let s = w.step(FULL).unwrap();
        let after = w.position().distance(obstacle[0]);
        let expected = 50.0 - 0.2 + -40.0 * (before - after);
        assert!((s.reward - expected).abs() < 1e-4, "{} vs {expected}", s.reward);
        assert!(s.info.collided_now && s.info.collided);
        assert!(!s.info.success, "a reach with a collision is no success");
        assert_eq!(s.info.cause, Some(EndCause::Reached));
    }

    #[test]
    fn a_collision_is_counted_and_does_not_terminate() {
        let obstacle = [Vec2::new(0.0, 0.0)];
        let mut w = scene(Vec2::new(-0.4, 0.0), Vec2::new(1.7, 0.0), &obstacle);
        let mut collisions = 0;
        for _ in 0..200 {
            let s = w.step(FULL).unwrap();
            assert!(!s.terminated && !s.truncated);
            collisions += s.info.collided_now as u32;
        }
        // It drove straight through: 0.54 m of the path lie inside 0.27 m.
        let expected = (0.54 / (1.0725 / 240.0)) as u32;
        assert!(collisions.abs_diff(expected) <= 2, "{collisions} vs {expected}");
        assert_eq!(w.collision_steps(), collisions);
        assert!(w.position().x > 0.4);
    }

    #[test]
    fn the_step_reward_follows_the_spec() {
        // Away from obstacles: 20 * progress - 0.01.
        let far = [Vec2::new(0.0, 1.9)];
        let mut w = scene(Vec2::new(-1.0, -1.0), Vec2::new(1.7, -1.0), &far);
        let s = w.step(FULL).unwrap();
        let progress = 1.0725 / 240.0;
        assert!((s.reward - (20.0 * progress - 0.01)).abs() < 1e-5);
        // Turning on the spot away from the target: kappa = 0, only the time penalty.
        let mut w = scene(Vec2::new(-1.0, -1.0), Vec2::new(-1.7, -1.0), &far);
        let s = w.step(FULL).unwrap();
        assert!((s.reward - -0.01).abs() < 1e-6, "{}", s.reward);
        // Approaching an obstacle within rho: -40 * (d_prev - d).
        let near = [Vec2::new(-0.5, -1.0)];
        let mut w = scene(Vec2::new(-1.0, -1.0), Vec2::new(1.7, -1.0), &near);
        let s = w.step(FULL).unwrap();
        let expected = 20.0 * progress - 0.01 - 40.0 * progress;
        assert!((s.reward - expected).abs() < 1e-5, "{} vs {expected}", s.reward);
    }

    #[test]
    fn truncation_after_max_steps() {
        let mut w = world();
        w.reset(3);
        let far = [Vec2::new(0.0, 1.9)];
        w.set_scene(Vec2::new(1.7, 1.7), &far).unwrap();
        w.teleport(Vec2::new(0.0, -1.0), 0.0);
        // Pivot about the left wheel: never reaches, never leaves.
        for k in 1..=2000 {
            let s = w.step([-1.0, 1.0]).unwrap();
            assert!(!s.terminated);
            assert_eq!(s.truncated, k == 2000, "step {k}");
            if s.truncated {
                assert_eq!(s.info.cause, Some(EndCause::Timeout));
            }
        }
        assert!(w.is_done());
    }

    #[test]
    fn the_same_seed_gives_identical_episodes() {
        let run = |seed: u64| {
            let mut w = world();
            w.reset(seed);
            let mut trace = vec![w.observation()];
            let mut i = 0u32;
            while !w.is_done() {
                let a = [
                    ((i * 7) % 13) as f32 / 6.0 - 1.0,
                    ((i * 5) % 11) as f32 / 5.0 - 1.0,
                ];
                let s = w.step(a).unwrap();
                trace.push(w.observation());
                trace.push(vec![s.reward]);
                i += 1;
            }
            trace.into_iter().flatten().map(f32::to_bits).collect::<Vec<_>>()
        };
        assert_eq!(run(42), run(42));
        assert_ne!(run(42), run(43));
    }

    #[test]
    fn a_repeated_action_is_that_many_physics_steps_with_their_rewards_summed() {
        let c = Config::default();
        let mut repeating = c.world.clone();
        repeating.action_repeat = 5;
        for seed in [2, 17, 40] {
            let mut once = World::new(&c.world, &c.reward).unwrap();
            let mut held = World::new(&repeating, &c.reward).unwrap();
            once.reset(seed);
            held.reset(seed);
            let mut decisions = 0;
            while !held.is_done() {
                let a = [(decisions % 7) as f32 / 3.5 - 1.0, 0.8];
                let step = held.step(a).unwrap();
                let (mut reward, mut collided_now, mut last) = (0.0f32, false, None);
                for _ in 0..5 {
                    if once.is_done() {
                        break;
                    }
                    let s = once.step(a).unwrap();
                    reward += s.reward;
                    collided_now |= s.info.collided_now;
                    last = Some(s);
                }
                let last = last.unwrap();
                assert_eq!(step.reward.to_bits(), reward.to_bits(), "seed {seed}");
                assert_eq!(step.info.collided_now, collided_now);
                assert_eq!(
                    (step.terminated, step.truncated, step.info.cause),
                    (last.terminated, last.truncated, last.info.cause)
                );
                assert_eq!(held.state(), once.state(), "seed {seed}, decision {decisions}");
                decisions += 1;
            }
            assert!(once.is_done());
            // The episode ends on the physics step that ends it, not at the
            // end of its decision's repeat.
            assert_eq!(held.steps(), once.steps());
            assert_eq!(decisions, held.steps().div_ceil(5));
        }
    }

    #[test]
    fn a_restored_state_continues_the_episode_bit_for_bit() {
        let mut a = world();
        a.reset(11);
        for i in 0..300 {
            a.step([(i % 5) as f32 / 2.5 - 1.0, 0.7]).unwrap();
        }
        let saved = a.state();
        let mut b = world();
        b.reset(99);
        b.restore(&saved).unwrap();
        assert_eq!(b.state(), saved);
        for i in 0..500 {
            if a.is_done() {
                break;
            }
            let act = [0.9, (i % 3) as f32 / 1.5 - 1.0];
            let (sa, sb) = (a.step(act).unwrap(), b.step(act).unwrap());
            assert_eq!(sa, sb);
            assert_eq!(a.observation(), b.observation());
        }
        assert_eq!(a.state(), b.state());
    }

    #[test]
    fn spawn_target_and_obstacles_are_drawn_in_their_ranges() {
        let mut w = world();
        for seed in 0..200 {
            w.reset(seed);
            let p = w.position();
            assert_eq!(p.x, -1.7);
            assert!(p.y.abs() <= 1.7);
            assert_eq!(w.heading(), Vec2::X);
            assert_eq!(w.velocity(), Vec2::ZERO);
            assert_eq!(w.target().x, 1.7);
            assert!(w.target().y.abs() <= 1.7);
            assert_eq!(w.obstacles().len(), 7);
            for o in w.obstacles() {
                assert!(o.x.abs() <= 1.3 && o.y.abs() <= 1.3);
            }
        }
    }

    #[test]
    fn any_obstacle_count_from_one_to_sixteen() {
        let mut w = world();
        for n in 1..=16 {
            w.set_obstacle_count(n).unwrap();
            w.reset(n as u64);
            assert_eq!(w.observation().len(), 8 + 2 * n);
            let mut nodes = [[9.0; NODE_FEATURES]; MAX_NODES];
            w.write_nodes(&mut nodes);
            assert!(nodes[2 + n..].iter().all(|r| *r == [0.0; NODE_FEATURES]));
            w.step([0.0, 0.0]).unwrap();
        }
        assert!(w.set_obstacle_count(0).is_err());
        assert!(w.set_obstacle_count(17).is_err());
    }

    #[test]
    fn the_observation_is_pose_velocity_heading_target_obstacles() {
        let mut w = world();
        w.reset(5);
        w.step([0.5, 0.5]).unwrap();
        let obs = w.observation();
        let (p, v, h, t) = (w.position(), w.velocity(), w.heading(), w.target());
        assert_eq!(&obs[..8], &[p.x, p.y, v.x, v.y, h.x, h.y, t.x, t.y]);
        assert_eq!(obs[8], w.obstacles()[0].x);
        assert_eq!(obs[9], w.obstacles()[0].y);
    }
}
