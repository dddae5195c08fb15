//! `actor explain`: the fuzzy attention of the robot's edges at one step of
//! an episode, rule by rule. For each edge: the premises (distance `x1` and
//! angle `x2`), the nine rules' firing strengths, their normalised weights
//! and consequents, and the attention they give; then the policy's action.

use std::fmt::Write;

use serde::Serialize;

use crate::policy::Policy;
use crate::world::fam::Fam;
use crate::world::graph::{node_type, NodeType};
use crate::world::observation::GraphObservation;
use crate::world::World;
use model::config::Config;

/// The memberships' names, in the rules' order.
const LEVELS: [&str; 3] = ["small", "medium", "large"];

/// One rule of one edge.
#[derive(Debug, Clone, Serialize)]
pub struct RuleFiring {
    /// `x1 is <level> and x2 is <level>`.
    pub rule: String,
    /// Its firing strength, the min of its two memberships.
    pub strength: f32,
    /// The strength normalised over the nine rules (they sum to 1).
    pub weight: f32,
    /// Its consequent `A1 x1 + A2 x2 + b`.
    pub consequent: f32,
}

/// One directed edge that touches the robot.
#[derive(Debug, Clone, Serialize)]
pub struct EdgeExplanation {
    /// Source node index (0 robot, 1 target, 2.. obstacles).
    pub src: usize,
    /// Destination node index.
    pub dst: usize,
    /// `robot -> obstacle 3`, say.
    pub edge: String,
    /// Distance between the nodes, metres (Eq. 10's `|alpha|`).
    pub x1: f32,
    /// Angle between `alpha` and `beta`, degrees (Eq. 11).
    pub x2: f32,
    /// The nine rules (empty where the attention is fixed).
    pub rules: Vec<RuleFiring>,
    /// The attention: the weighted mean of the consequents, or 1 for the
    /// robot-target pair, which the SPEC fixes.
    pub attention: f32,
}

/// The scene at one step and what the attention and the policy made of it.
#[derive(Debug, Clone, Serialize)]
pub struct Explanation {
    /// The policy's name.
    pub policy: String,
    /// Obstacles in the scene.
    pub obstacles: usize,
    /// The episode seed.
    pub seed: u64,
    /// The step explained (0: the first observation).
    pub step: u32,
    /// The node features `(px, py, vx, vy, hx, hy)` at that step, in node order.
    pub nodes: Vec<[f32; 6]>,
    /// The obstacle nearest the robot (its node index).
    pub nearest_obstacle: usize,
    /// Every edge from or to the robot, src-major.
    pub edges: Vec<EdgeExplanation>,
    /// The policy's action (left, right wheel), before the world clips it to `[-1, 1]`.
    pub action: [f32; 2],
}

fn node_name(i: usize) -> String {
    match node_type(i) {
        NodeType::Robot => "robot".into(),
        NodeType::Target => "target".into(),
        NodeType::Obstacle => format!("obstacle {}", i - 2),
    }
}

/// Runs the episode seeded `seed` under `policy` to step `step` and explains
/// the robot's edges there.
pub fn explain(
    config: &Config,
    policy: &mut dyn Policy,
    seed: u64,
    step: u32,
) -> anyhow::Result<Explanation> {
    let fam = Fam::new(&config.fam);
    let mut world = World::new(&config.world, &config.reward)?;
    world.reset(seed);
    let mut obs = GraphObservation::default();
    obs.observe(&world, &fam);
    for t in 0..step {
        let s = world.step(policy.act(&obs)?)?;
        if s.terminated || s.truncated {
            anyhow::bail!(
                "the episode of seed {seed} ended after {} steps ({:?}), before step {step}",
                t + 1,
                s.info.cause.expect("an ended episode has a cause")
            );
        }
        obs.observe(&world, &fam);
    }
    let n = obs.n_nodes();
    let nodes: Vec<[f32; 6]> = obs.nodes[..n].to_vec();
    let mut edges = Vec::new();
    for (src, dst) in (1..n).map(|o| (0, o)).chain((1..n).map(|o| (o, 0))) {
        let e = fam.edge(src, dst, &nodes[src], &nodes[dst]);
        let fixed = node_type(src) != NodeType::Obstacle && node_type(dst) != NodeType::Obstacle;
        let rules = if fixed {
            Vec::new()
        } else {
            let f = fam.fire(e.x1, e.x2);
            let (strengths, weights) = (f.true_strengths(), f.weights());
            (0..9)
                .map(|k| RuleFiring {
                    rule: format!("x1 {} and x2 {}", LEVELS[k / 3], LEVELS[k % 3]),
                    strength: strengths[k],
                    weight: weights[k],
                    consequent: f.consequent[k],
                })
                .collect()
        };
        edges.push(EdgeExplanation {
            src,
            dst,
            edge: format!("{} -> {}", node_name(src), node_name(dst)),
            x1: e.x1,
            x2: e.x2,
            rules,
            attention: e.attention,
        });
    }
    let robot = glam::Vec2::new(nodes[0][0], nodes[0][1]);
    let nearest_obstacle = (2..n)
        .min_by(|&a, &b| {
            let d = |i: usize| robot.distance(glam::Vec2::new(nodes[i][0], nodes[i][1]));
            d(a).total_cmp(&d(b))
        })
        .expect("a scene has an obstacle");
    Ok(Explanation {
        policy: policy.name(),
        obstacles: n - 2,
        seed,
        step,
        nodes,
        nearest_obstacle,
        edges,
        action: policy.act(&obs)?,
    })
}

impl Explanation {
    /// The explanation as text: a line per edge, and a table of the rules of
    /// every edge (or, with `nearest_only`, of the nearest obstacle's edges).
    pub fn to_text(&self, nearest_only: bool) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} at step {} of the episode of seed {} ({} obstacles); the nearest obstacle is node {}",
            self.policy, self.step, self.seed, self.obstacles, self.nearest_obstacle
        );
        let shown = |e: &&EdgeExplanation| {
            !nearest_only || e.src == self.nearest_obstacle || e.dst == self.nearest_obstacle
        };
        for e in self.edges.iter().filter(shown) {
            let _ = writeln!(
                s,
                "\n{} (node {} -> node {}): x1 = {:.3} m, x2 = {:.1} deg, attention {:.4}{}",
                e.edge,
                e.src,
                e.dst,
                e.x1,
                e.x2,
                e.attention,
                if e.rules.is_empty() {
                    " (fixed: the robot-target pair)"
                } else {
                    ""
                }
            );
            if e.rules.is_empty() {
                continue;
            }
            let _ = writeln!(
                s,
                "| rule | firing strength | weight | consequent | weight x consequent |"
            );
            let _ = writeln!(s, "|---|---:|---:|---:|---:|");
            for r in &e.rules {
                let _ = writeln!(
                    s,
                    "| {} | {:.4} | {:.4} | {:.4} | {:.4} |",
                    r.rule,
                    r.strength,
                    r.weight,
                    r.consequent,
                    r.weight * r.consequent
                );
            }
        }
        let _ = writeln!(
            s,
            "\naction (left, right wheel): ({:.4}, {:.4}), clipped to ({:.4}, {:.4})",
            self.action[0],
            self.action[1],
            self.action[0].clamp(-1.0, 1.0),
            self.action[1].clamp(-1.0, 1.0)
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::apf::Apf;

    #[test]
    fn the_rules_weigh_to_one_and_give_the_attention() {
        let c = Config::default();
        let mut apf = Apf::new(&c.apf, &c.world);
        let x = explain(&c, &mut apf, 3, 40).unwrap();
        assert_eq!(x.edges.len(), 2 * (c.world.obstacles + 1));
        for e in &x.edges {
            if e.rules.is_empty() {
                assert_eq!(e.attention, 1.0, "{}", e.edge);
                continue;
            }
            let total: f32 = e.rules.iter().map(|r| r.weight).sum();
            assert!((total - 1.0).abs() < 1e-5, "{}: weights sum to {total}", e.edge);
            let mean: f32 = e.rules.iter().map(|r| r.weight * r.consequent).sum();
            assert!(
                (mean - e.attention).abs() < 1e-5,
                "{}: {mean} against {}",
                e.edge,
                e.attention
            );
        }
        assert!(x
            .to_text(true)
            .contains(&format!("obstacle {}", x.nearest_obstacle - 2)));
        assert!(
            explain(&c, &mut apf, 3, 100_000).is_err(),
            "past the episode's end"
        );
    }
}
