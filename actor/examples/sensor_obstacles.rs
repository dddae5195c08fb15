//! Measures the design choice of `world`: obstacles as analytic circles (what
//! the world does) against obstacles as rapier sensor colliders, with the
//! robot a ball collider and collisions read from rapier's narrow phase.
//!
//! `cargo run --release -p actor --example sensor_obstacles [OBSTACLES] [SECONDS]`

use std::time::Instant;

use actor::world::World;
use model::config::Config;
use rapier2d::prelude::*;

fn main() {
    let mut args = std::env::args().skip(1);
    let n: usize = args
        .next()
        .map_or(7, |a| a.parse().expect("OBSTACLES is a count"));
    let seconds: f64 = args
        .next()
        .map_or(2.0, |a| a.parse().expect("SECONDS is a number"));
    let config = Config::default();

    // Analytic circles: the World as it is.
    let mut cfg = config.world.clone();
    cfg.obstacles = n;
    let mut world = World::new(&cfg, &config.reward).unwrap();
    let analytic = timed(seconds, |k| {
        if world.is_done() {
            world.reset(k);
        }
        world.step([0.3, 0.5]).expect("a finite action").info.collided_now
    });

    // Sensors: the robot a ball, each obstacle a sensor ball; a collision is
    // an intersecting pair in the narrow phase.
    let mut physics = PhysicsWorld::new();
    physics.gravity = Vector::ZERO;
    physics.integration_parameters.dt = cfg.dt();
    let robot_body = physics.insert_body(RigidBodyBuilder::kinematic_velocity_based().can_sleep(false));
    let robot = physics.insert_collider(
        ColliderBuilder::ball(cfg.robot_radius)
            .active_collision_types(ActiveCollisionTypes::all())
            .build(),
        Some(robot_body),
    );
    for i in 0..n {
        let x = -1.2 + 2.4 * i as f32 / n as f32;
        physics.insert_collider(
            ColliderBuilder::ball(cfg.obstacle_radius)
                .sensor(true)
                .translation(Vector::new(x, 0.1 * i as f32))
                .active_collision_types(ActiveCollisionTypes::all())
                .build(),
            None,
        );
    }
    let sensors = timed(seconds, |k| {
        let body = &mut physics.bodies[robot_body];
        if k % 2000 == 0 {
            body.set_position(Pose::new(Vector::new(-1.7, 0.0), 0.0), true);
        }
        let heading = body.rotation();
        body.set_linvel(Vector::new(heading.re, heading.im) * 0.7, true);
        body.set_angvel(0.4, true);
        physics.step();
        physics
            .narrow_phase
            .intersection_pairs_with(robot)
            .any(|(_, _, hit)| hit)
    });
    println!("{n} obstacles, one thread:");
    println!("  analytic circles (the world):      {analytic:>10.0} steps/s");
    println!("  rapier sensors + narrow-phase test: {sensors:>10.0} steps/s");
}

/// Runs `step` for `seconds`, returns calls per second (and prints the share
/// of steps in collision, as a check that collisions are really detected).
fn timed(seconds: f64, mut step: impl FnMut(u64) -> bool) -> f64 {
    let start = Instant::now();
    let mut k = 0u64;
    let mut hits = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        for _ in 0..1024 {
            hits += step(k) as u64;
            k += 1;
        }
    }
    println!(
        "  ({:.1}% of {k} steps in collision)",
        100.0 * hits as f64 / k as f64
    );
    k as f64 / start.elapsed().as_secs_f64()
}
