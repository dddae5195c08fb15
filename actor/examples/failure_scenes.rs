//! Where a checkpoint's deterministic failures come from: each evaluation
//! episode's end, beside how close the scene puts an obstacle to the target.
//!
//! Two suspects, measured: an obstacle within `reward.obstacle_range`
//! (0.6 m) of the target, where approaching the target can cost more than
//! it earns (`|c_do| = 40` against `c_d = 20` a metre); and, for the
//! timeouts, loops: approach undone by moving away again, which the paper's
//! `kappa = 0` pays `c_d` a metre for. For the episodes that leave the map:
//! how close they came to the target first, and whether they left by the
//! edge behind it (overshooting it).
//!
//! `cargo run --release -p actor --example failure_scenes -- CHECKPOINT [OBSTACLES] [EPISODES] [SEED]`

mod common;

use actor::tools::eval::{episode_seed, run_episode};
use actor::world::fam::Fam;
use actor::world::{EndCause, World};
use common::Diagnosis;

fn main() -> anyhow::Result<()> {
    let Diagnosis {
        path,
        mut policy,
        config,
        obstacles,
        episodes,
        seed,
    } = Diagnosis::from_args()?;
    let range = config.reward.obstacle_range;
    let fam = Fam::new(&config.fam);
    let mut world = World::new(&config.world, &config.reward)?;
    // Per end: (episodes, of which with an obstacle within `range` of the target).
    let ends = ["success", "reached after a collision", "timeout", "left the map"];
    let mut counts = [(0usize, 0usize); 4];
    // Timeouts: (return, distance to the target at the end, net progress
    // towards it, approach undone: the approaching steps' sum minus the net).
    let mut timeouts: Vec<(f32, f32, f32, f32)> = Vec::new();
    // Left the map: (closest approach to the target, left by the edge behind it);
    // the approach is measured where the policy decides, every
    // `action_repeat` physics steps.
    let mut exits: Vec<(f32, bool)> = Vec::new();
    for e in 0..episodes {
        let mut near = None;
        let mut start_distance = None;
        let (mut last_distance, mut approached, mut closest) = (None::<f32>, 0.0f32, f32::INFINITY);
        let o = run_episode(
            &mut world,
            &fam,
            &mut policy,
            episode_seed(seed, obstacles, e),
            |w, _| {
                let d = w.position().distance(w.target());
                start_distance.get_or_insert(d);
                if let Some(prev) = last_distance {
                    approached += (prev - d).max(0.0);
                }
                last_distance = Some(d);
                closest = closest.min(d);
                near.get_or_insert_with(|| {
                    w.obstacles()
                        .iter()
                        .map(|p| p.distance(w.target()))
                        .fold(f32::INFINITY, f32::min)
                        < range
                });
            },
        )?;
        let end = match (o.cause, o.collided) {
            (EndCause::Reached, false) => 0,
            (EndCause::Reached, true) => 1,
            (EndCause::Timeout, _) => 2,
            (EndCause::OutOfMap, _) => 3,
        };
        if std::env::var_os("FAILURES").is_some() && end >= 2 {
            let (p, t) = (world.position(), world.target());
            let nearest = world
                .obstacles()
                .iter()
                .map(|o| o.distance(p))
                .fold(f32::INFINITY, f32::min);
            println!(
                "  episode {e}: {} after {} steps at ({:.2}, {:.2}), return {:.1}, target ({:.2}, {:.2}) {:.2} m away, nearest obstacle {:.2} m",
                ends[end], o.steps, p.x, p.y, o.episode_return, t.x, t.y, p.distance(t), nearest
            );
        }
        if end == 2 {
            let d = world.position().distance(world.target());
            let net = start_distance.unwrap_or(d) - d;
            timeouts.push((o.episode_return, d, net, approached - net));
        }
        if end == 3 {
            // The target stands at `target_x`, the map's edge behind it at `map_limit`.
            let behind = world.position().x * config.world.target_x.signum() >= config.world.map_limit;
            exits.push((closest, behind));
        }
        counts[end].0 += 1;
        counts[end].1 += near.unwrap_or(false) as usize;
    }
    let near_total: usize = counts.iter().map(|c| c.1).sum();
    println!(
        "{}: {obstacles} obstacles, {episodes} episodes, seed {seed}; {near_total} scenes ({:.0}%) with an obstacle within {range} m of the target",
        path.display(),
        100.0 * near_total as f64 / episodes as f64
    );
    for (name, (n, near)) in ends.iter().zip(counts) {
        println!(
            "{name:26} {:5.1}% of episodes; of them {near:3} with an obstacle that near the target ({:.0}%)",
            100.0 * n as f64 / episodes as f64,
            100.0 * near as f64 / n.max(1) as f64
        );
    }
    let median = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    if !exits.is_empty() {
        println!(
            "left the map: {} of {} by the edge behind the target; median closest approach to the target first {:.2} m (reached below {:.2} m)",
            exits.iter().filter(|e| e.1).count(),
            exits.len(),
            median(exits.iter().map(|e| e.0).collect()),
            config.world.target_radius + config.world.robot_radius
        );
    }
    if !timeouts.is_empty() {
        let standing = config.reward.time_penalty * config.world.max_steps as f32;
        println!(
            "timeouts: median return {:.1} (standing still the whole episode: {standing:.1}), median distance to the target at the end {:.2} m, median net progress towards it {:.2} m, median approach undone by moving away {:.2} m (paid c_d (1 - kappa) = {:.0} a metre); {} of {} with a return above standing still",
            median(timeouts.iter().map(|t| t.0).collect()),
            median(timeouts.iter().map(|t| t.1).collect()),
            median(timeouts.iter().map(|t| t.2).collect()),
            median(timeouts.iter().map(|t| t.3).collect()),
            config.reward.target_coef * (1.0 - config.reward.avoiding_coef),
            timeouts.iter().filter(|t| t.0 > standing).count(),
            timeouts.len()
        );
    }
    Ok(())
}
