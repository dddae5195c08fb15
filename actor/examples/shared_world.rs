//! Measures a design choice of `world`: one rapier pipeline per environment
//! (what the world does) against many robots in one rapier world, stepped
//! together, which shares the pipeline's fixed per-step cost. Only the
//! rapier part is timed (velocities set, one step, poses read), with the
//! solver settings of `world` (one solver iteration) and of rapier's default.
//!
//! `cargo run --release -p actor --example shared_world [ROBOTS] [SECONDS]`

use std::time::Instant;

use rapier2d::prelude::*;

fn main() {
    let mut args = std::env::args().skip(1);
    let robots: usize = args.next().map_or(16, |a| a.parse().expect("ROBOTS is a count"));
    let seconds: f64 = args
        .next()
        .map_or(2.0, |a| a.parse().expect("SECONDS is a number"));
    let dt = 1.0 / 240.0;
    for iterations in [1, 4] {
        let mut separate: Vec<(PhysicsWorld, Vec<RigidBodyHandle>)> =
            (0..robots).map(|_| world_of(1, dt, iterations)).collect();
        let per_world = timed(seconds, robots, |k| {
            for (w, handles) in &mut separate {
                drive(w, handles, k);
            }
        });
        let (mut shared, handles) = world_of(robots, dt, iterations);
        let one_world = timed(seconds, robots, |k| drive(&mut shared, &handles, k));
        println!(
            "{robots} robots, {iterations} solver iteration(s): one world each {:.0} robot-steps/s, \
             all in one world {:.0} robot-steps/s ({:.2}x)",
            per_world,
            one_world,
            one_world / per_world
        );
    }
}

fn world_of(robots: usize, dt: f32, iterations: usize) -> (PhysicsWorld, Vec<RigidBodyHandle>) {
    let mut w = PhysicsWorld::new();
    w.gravity = Vector::ZERO;
    w.integration_parameters.dt = dt;
    w.integration_parameters.num_solver_iterations = iterations;
    let handles = (0..robots)
        .map(|_| w.insert_body(RigidBodyBuilder::kinematic_velocity_based().can_sleep(false)))
        .collect();
    (w, handles)
}

/// Sets every robot's velocities from its heading, steps once, reads the poses.
fn drive(w: &mut PhysicsWorld, handles: &[RigidBodyHandle], k: u64) {
    let turn = if k % 480 < 240 { 1.0 } else { -1.0 };
    for &h in handles {
        let body = &mut w.bodies[h];
        let rot = body.rotation();
        body.set_linvel(Vector::new(rot.re, rot.im) * 0.5, true);
        body.set_angvel(turn, true);
    }
    w.step();
    for &h in handles {
        std::hint::black_box(w.bodies[h].translation());
    }
}

/// Robot-steps per second of `f` (which steps `robots` robots once).
fn timed(seconds: f64, robots: usize, mut f: impl FnMut(u64)) -> f64 {
    let start = Instant::now();
    let mut k = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        for _ in 0..64 {
            f(k);
            k += 1;
        }
    }
    (k as usize * robots) as f64 / start.elapsed().as_secs_f64()
}
