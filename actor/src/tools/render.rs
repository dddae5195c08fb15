//! `actor render`: one episode drawn as an SVG: the map, the obstacles with
//! their collision range, the target, the robot's path, and at a few moments
//! the robot's edges shaded by their FAM attention.

use std::fmt::Write;

use glam::Vec2;

use crate::policy::Policy;
use crate::tools::eval::{run_episode, EpisodeOutcome};
use crate::world::fam::Fam;
use crate::world::World;
use model::config::Config;

/// How many moments of the episode show the robot's attention.
const MOMENTS: usize = 4;
/// Pixels per metre.
const SCALE: f32 = 130.0;
/// Margin around the map, pixels.
const MARGIN: f32 = 20.0;
/// Height of the caption band, pixels.
const CAPTION: f32 = 76.0;

/// The robot at one step: where it was and its edges' attention.
struct Snapshot {
    step: usize,
    position: Vec2,
    heading: Vec2,
    /// `(other node position, attention of robot -> other)`.
    edges: Vec<(Vec2, f32)>,
}

/// Runs one episode and returns the SVG document with its outcome.
pub fn render_episode(
    config: &Config,
    policy: &mut dyn Policy,
    seed: u64,
) -> anyhow::Result<(String, EpisodeOutcome)> {
    let fam = Fam::new(&config.fam);
    let mut world = World::new(&config.world, &config.reward)?;
    let mut path: Vec<(Vec2, bool)> = Vec::new();
    let mut snapshots: Vec<Snapshot> = Vec::new();
    let collision = config.world.collision_distance();
    let outcome = run_episode(&mut world, &fam, policy, seed, |w, obs| {
        let p = w.position();
        let colliding = w.obstacles().iter().any(|o| o.distance(p) < collision);
        path.push((p, colliding));
        let node = |i: usize| Vec2::new(obs.nodes[i][0], obs.nodes[i][1]);
        snapshots.push(Snapshot {
            step: path.len() - 1,
            position: p,
            heading: w.heading(),
            edges: (1..obs.n_nodes())
                .map(|k| (node(k), obs.attention[0][k]))
                .collect(),
        });
    })?;
    // Keep MOMENTS snapshots spread over the episode, the first step included.
    let last = snapshots.len().saturating_sub(1);
    let mut picks: Vec<usize> = (0..MOMENTS).map(|m| m * last / (MOMENTS - 1)).collect();
    picks.dedup();
    let moments: Vec<&Snapshot> = picks.iter().map(|&i| &snapshots[i]).collect();
    let svg = draw(config, &world, &path, &moments, policy.name(), seed, &outcome);
    Ok((svg, outcome))
}

fn draw(
    config: &Config,
    world: &World,
    path: &[(Vec2, bool)],
    moments: &[&Snapshot],
    policy: String,
    seed: u64,
    outcome: &EpisodeOutcome,
) -> String {
    let c = &config.world;
    let half = c.map_size / 2.0;
    let size = c.map_size * SCALE + 2.0 * MARGIN;
    let px = |p: Vec2| (MARGIN + (p.x + half) * SCALE, MARGIN + (half - p.y) * SCALE);
    let len = |m: f32| m * SCALE;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#,
        w = size,
        h = size + CAPTION
    );
    let _ = writeln!(s, r##"<rect width="100%" height="100%" fill="#ffffff"/>"##);
    let (x0, y0) = px(Vec2::new(-half, half));
    let _ = writeln!(
        s,
        r##"<rect x="{x0}" y="{y0}" width="{m}" height="{m}" fill="#f4f4f0" stroke="#444"/>"##,
        m = len(c.map_size)
    );
    let (lx, ly) = px(Vec2::new(-c.map_limit, c.map_limit));
    let _ = writeln!(
        s,
        r##"<rect x="{lx}" y="{ly}" width="{m}" height="{m}" fill="none" stroke="#c33" stroke-dasharray="6 4"><title>map limit |x|, |y| &lt; {limit}</title></rect>"##,
        m = len(2.0 * c.map_limit),
        limit = c.map_limit
    );
    for (i, &o) in world.obstacles().iter().enumerate() {
        let (x, y) = px(o);
        let _ = writeln!(
            s,
            r##"<circle cx="{x}" cy="{y}" r="{r}" fill="#8a8a8a"><title>obstacle {i}</title></circle><circle cx="{x}" cy="{y}" r="{rc}" fill="none" stroke="#8a8a8a" stroke-dasharray="3 3"/>"##,
            r = len(c.obstacle_radius),
            rc = len(c.collision_distance())
        );
    }
    let (tx, ty) = px(world.target());
    let _ = writeln!(
        s,
        r##"<circle cx="{tx}" cy="{ty}" r="{rr}" fill="none" stroke="#2a2" stroke-dasharray="3 3"/><circle cx="{tx}" cy="{ty}" r="{r}" fill="#2a2"><title>target</title></circle>"##,
        r = len(c.target_radius),
        rr = len(c.reach_distance())
    );

    // Attention at a few moments: robot -> node edges, darker = stronger.
    for snap in moments {
        let (rx, ry) = px(snap.position);
        for &(other, a) in &snap.edges {
            let (ox, oy) = px(other);
            let shade = a.clamp(0.0, 1.0);
            let _ = writeln!(
                s,
                r##"<line x1="{rx:.1}" y1="{ry:.1}" x2="{ox:.1}" y2="{oy:.1}" stroke="#e07000" stroke-width="{w:.2}" stroke-opacity="{o:.3}"><title>step {step}: attention {a:.4}</title></line>"##,
                w = 0.5 + 3.5 * shade,
                o = 0.08 + 0.92 * shade,
                step = snap.step
            );
        }
    }
    // The path, red where the robot is inside an obstacle's collision range.
    for pair in path.windows(2) {
        let ((a, _), (b, hit)) = (pair[0], pair[1]);
        let ((x1, y1), (x2, y2)) = (px(a), px(b));
        let colour = if hit { "#d01010" } else { "#1050c0" };
        let _ = writeln!(
            s,
            r#"<line x1="{x1:.1}" y1="{y1:.1}" x2="{x2:.1}" y2="{y2:.1}" stroke="{colour}" stroke-width="2"/>"#
        );
    }
    for snap in moments {
        let (rx, ry) = px(snap.position);
        let (hx, hy) = px(snap.position + snap.heading * c.robot_radius * 1.6);
        let _ = writeln!(
            s,
            r##"<circle cx="{rx:.1}" cy="{ry:.1}" r="{r}" fill="#1050c0" fill-opacity="0.35" stroke="#1050c0"/><line x1="{rx:.1}" y1="{ry:.1}" x2="{hx:.1}" y2="{hy:.1}" stroke="#1050c0" stroke-width="2"/><text x="{tx:.1}" y="{ty:.1}" fill="#1050c0">t={step}</text>"##,
            r = len(c.robot_radius),
            tx = rx + 8.0,
            ty = ry - 8.0,
            step = snap.step
        );
    }
    let cause = format!("{:?}", outcome.cause).to_lowercase();
    let _ = writeln!(
        s,
        r##"<text x="{MARGIN}" y="{y1}" font-size="14">policy {policy}, {n} obstacles, seed {seed}: {cause} after {steps} steps, return {ret:.2}{coll}</text>"##,
        y1 = size + 20.0,
        n = world.obstacle_count(),
        steps = outcome.steps,
        ret = outcome.episode_return,
        coll = if outcome.collided {
            ", collided"
        } else {
            ", no collision"
        }
    );
    for (k, line) in [
        "orange: the robot's edges at the marked moments, width and opacity by FAM attention",
        "dashed: collision and reach ranges, map limit; red path: inside a collision range",
    ]
    .iter()
    .enumerate()
    {
        let _ = writeln!(
            s,
            r##"<text x="{MARGIN}" y="{y:.1}" fill="#555">{line}</text>"##,
            y = size + 38.0 + 16.0 * k as f32
        );
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::apf::Apf;

    #[test]
    fn an_episode_draws_every_part() {
        let c = Config::default();
        let mut apf = Apf::new(&c.apf, &c.world);
        let (svg, outcome) = render_episode(&c, &mut apf, 4).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<title>obstacle").count(), 7);
        assert!(svg.contains("<title>target</title>"));
        assert!(svg.matches("attention").count() >= MOMENTS * 8);
        assert!(svg.matches("stroke-width=\"2\"/>").count() as u32 >= outcome.steps - 1);
    }
}
