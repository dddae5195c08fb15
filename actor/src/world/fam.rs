//! The fuzzy attention mechanism (FAM): a fixed Takagi-Sugeno system that
//! weighs each directed edge by how strongly its two nodes are coupled
//! (SPEC section 6, paper Eqs. 9-15).
//!
//! Premises of `src -> dst`: the distance `x1 = |alpha|` and the angle `x2`
//! (degrees) between `alpha = p_dst - p_src` and
//! `beta = (v_src - v_dst) + (h_src - h_dst)`. Nine rules with Gaussian
//! memberships, AND = min, and the weighted mean of linear consequents give
//! the attention. The robot-target pair is fixed at 1.
//!
//! Everything runs in f32 with no allocation. Two numerical choices keep it
//! accurate: the angle comes from `atan2(|alpha x beta|, alpha . beta)`, which
//! stays well-conditioned near 0 and 180 degrees where `acos` does not, and the
//! rule strengths are scaled so that the strongest is 1 before the weighted
//! mean (the min of Gaussians is the Gaussian of the larger exponent), so a
//! far-away pair never divides zero by zero.

use shm_types::{MAX_NODES, NODE_FEATURES};

use crate::world::graph::{node_type, NodeType};
use model::config::FamConfig;

/// Node features `(px, py, vx, vy, hx, hy)`.
pub type NodeFeatures = [f32; NODE_FEATURES];

/// The premises and output of one edge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeAttention {
    /// Distance between the nodes, metres.
    pub x1: f32,
    /// Angle between `alpha` and `beta`, degrees in `[0, 180]`.
    pub x2: f32,
    /// The coupling degree.
    pub attention: f32,
}

/// The nine rules of one edge, x1-major (x1 Small with x2 Small, Medium,
/// Large; then x1 Medium; then Large).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Firing {
    /// Each rule's firing strength scaled by `exp(scale)`, so that the
    /// strongest is 1 (the attention is a ratio, unchanged by the scale).
    pub strength: [f32; 9],
    /// Each rule's linear consequent `A1 x1 + A2 x2 + b`.
    pub consequent: [f32; 9],
    /// The log of the scale: the true strengths are `strength * exp(-scale)`.
    pub scale: f32,
}

impl Firing {
    /// The normalised firing strengths, which sum to 1 (Eq. 12's weights).
    pub fn weights(&self) -> [f32; 9] {
        let total: f32 = self.strength.iter().sum();
        self.strength.map(|w| w / total)
    }

    /// The true firing strengths, `min` of the two memberships (they may
    /// underflow to 0 for a far pair, whose weights stay exact).
    pub fn true_strengths(&self) -> [f32; 9] {
        let k = (-self.scale).exp();
        self.strength.map(|w| w * k)
    }
}

/// The Takagi-Sugeno system with its parameters prepared for evaluation.
#[derive(Debug, Clone)]
pub struct Fam {
    x1_mu: [f32; 3],
    x1_inv_two_var: f32,
    x2_mu: [f32; 3],
    x2_inv_two_var: f32,
    rules: [[f32; 3]; 9],
    eps: f32,
}

impl Fam {
    /// Prepares the system of a config.
    pub fn new(cfg: &FamConfig) -> Self {
        Self {
            x1_mu: cfg.x1_mu,
            x1_inv_two_var: 1.0 / (2.0 * cfg.x1_sigma * cfg.x1_sigma),
            x2_mu: cfg.x2_mu,
            x2_inv_two_var: 1.0 / (2.0 * cfg.x2_sigma * cfg.x2_sigma),
            rules: cfg.rules,
            eps: cfg.eps,
        }
    }

    /// The premises `(x1, x2)` of the edge `src -> dst` (Eqs. 10-11).
    #[inline]
    pub fn premises(&self, src: &NodeFeatures, dst: &NodeFeatures) -> (f32, f32) {
        let (ax, ay) = (dst[0] - src[0], dst[1] - src[1]);
        let bx = (src[2] - dst[2]) + (src[4] - dst[4]);
        let by = (src[3] - dst[3]) + (src[5] - dst[5]);
        let a_len = (ax * ax + ay * ay).sqrt();
        let b_len = (bx * bx + by * by).sqrt();
        let dot = ax * bx + ay * by;
        let norms = a_len * b_len;
        let x2 = if norms >= self.eps {
            let cross = ax * by - ay * bx;
            cross.abs().atan2(dot)
        } else {
            // Eq. (10)'s floor: a vanishing alpha or beta gives acos(~0) = 90 degrees.
            (dot / self.eps).clamp(-1.0, 1.0).acos()
        };
        (a_len, x2.to_degrees())
    }

    /// The nine rules of premises `(x1, x2)`: each one's firing strength
    /// (Eq. 13: the min of its two memberships, AND = min) and consequent
    /// (Eq. 14), rules x1-major as in `fam.rules`.
    #[inline]
    pub fn fire(&self, x1: f32, x2: f32) -> Firing {
        let q1 = self.x1_mu.map(|mu| (x1 - mu) * (x1 - mu) * self.x1_inv_two_var);
        let q2 = self.x2_mu.map(|mu| (x2 - mu) * (x2 - mu) * self.x2_inv_two_var);
        // min(M1, M2) = exp(-max(q1, q2)); scale every strength by exp(s), with
        // s the smallest such max, so that the strongest rule has strength 1.
        let s = min3(q1).max(min3(q2));
        let m1 = q1.map(|q| (s - q).exp());
        let m2 = q2.map(|q| (s - q).exp());
        let mut firing = Firing {
            scale: s,
            strength: [0.0; 9],
            consequent: [0.0; 9],
        };
        for (i, m1_i) in m1.iter().enumerate() {
            for (j, m2_j) in m2.iter().enumerate() {
                let [a1, a2, b] = self.rules[3 * i + j];
                firing.strength[3 * i + j] = m1_i.min(*m2_j);
                firing.consequent[3 * i + j] = a1 * x1 + a2 * x2 + b;
            }
        }
        firing
    }

    /// The Takagi-Sugeno output for premises `(x1, x2)` (Eqs. 12-15): the
    /// firing-weighted mean of the rules' consequents.
    #[inline]
    pub fn infer(&self, x1: f32, x2: f32) -> f32 {
        let f = self.fire(x1, x2);
        let (mut num, mut den) = (0.0f32, 0.0f32);
        for (w, c) in f.strength.iter().zip(&f.consequent) {
            num += w * c;
            den += w;
        }
        num / den
    }

    /// Premises and attention of the edge `src -> dst` between the nodes of
    /// indices `src_index` and `dst_index` in the fixed node order.
    #[inline]
    pub fn edge(
        &self,
        src_index: usize,
        dst_index: usize,
        src: &NodeFeatures,
        dst: &NodeFeatures,
    ) -> EdgeAttention {
        let (x1, x2) = self.premises(src, dst);
        let attention = if is_robot_target_pair(src_index, dst_index) {
            1.0
        } else {
            self.infer(x1, x2)
        };
        EdgeAttention { x1, x2, attention }
    }

    /// Calls `f(src, dst, edge)` for every directed edge of the scene `nodes`
    /// (any node count), src-major with the destination ascending.
    pub fn for_each_edge(&self, nodes: &[NodeFeatures], mut f: impl FnMut(usize, usize, EdgeAttention)) {
        for (src, src_features) in nodes.iter().enumerate() {
            for (dst, dst_features) in nodes.iter().enumerate() {
                if src != dst {
                    f(src, dst, self.edge(src, dst, src_features, dst_features));
                }
            }
        }
    }

    /// Writes the attention of all `N (N - 1)` edges of the first `n_nodes`
    /// nodes into `attention[src][dst]`, zeroing the diagonal and the padding.
    pub fn dense(
        &self,
        nodes: &[NodeFeatures; MAX_NODES],
        n_nodes: usize,
        attention: &mut [[f32; MAX_NODES]; MAX_NODES],
    ) {
        assert!(
            n_nodes <= MAX_NODES,
            "{n_nodes} nodes exceed MAX_NODES = {MAX_NODES}"
        );
        *attention = [[0.0; MAX_NODES]; MAX_NODES];
        self.for_each_edge(&nodes[..n_nodes], |src, dst, e| attention[src][dst] = e.attention);
    }

    /// Recomputes only the edges that touch the robot (node 0), leaving the
    /// others as they are.
    ///
    /// Within an episode only the robot moves: the target and the obstacles
    /// are at rest, so the edges among them keep their attention from the
    /// episode's first [`Fam::dense`]. This is the per-step update of a world.
    pub fn update_robot_edges(
        &self,
        nodes: &[NodeFeatures; MAX_NODES],
        n_nodes: usize,
        attention: &mut [[f32; MAX_NODES]; MAX_NODES],
    ) {
        assert!(
            n_nodes <= MAX_NODES,
            "{n_nodes} nodes exceed MAX_NODES = {MAX_NODES}"
        );
        let robot = &nodes[0];
        for other in 1..n_nodes {
            attention[0][other] = self.edge(0, other, robot, &nodes[other]).attention;
            attention[other][0] = self.edge(other, 0, &nodes[other], robot).attention;
        }
    }
}

fn is_robot_target_pair(a: usize, b: usize) -> bool {
    matches!(
        (node_type(a), node_type(b)),
        (NodeType::Robot, NodeType::Target) | (NodeType::Target, NodeType::Robot)
    )
}

fn min3(v: [f32; 3]) -> f32 {
    v[0].min(v[1]).min(v[2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::config::FamConfig;

    fn fam() -> Fam {
        Fam::new(&FamConfig::default())
    }

    /// The paper's Eq. (12) in f64, straight from its definition.
    fn reference(x1: f64, x2: f64) -> f64 {
        let c = FamConfig::default();
        let m = |x: f64, mu: f32, s: f32| (-(x - mu as f64).powi(2) / (2.0 * (s as f64).powi(2))).exp();
        let (mut num, mut den) = (0.0, 0.0);
        for i in 0..3 {
            for j in 0..3 {
                let w = m(x1, c.x1_mu[i], c.x1_sigma).min(m(x2, c.x2_mu[j], c.x2_sigma));
                let [a1, a2, b] = c.rules[3 * i + j].map(f64::from);
                num += w * (a1 * x1 + a2 * x2 + b);
                den += w;
            }
        }
        num / den
    }

    #[test]
    fn the_attention_stays_within_the_configs_bounds() {
        let (lo, hi) = FamConfig::default().attention_bounds(6.23);
        assert!(lo < -0.011 && hi == 1.0, "{lo} {hi}");
        let f = fam();
        for i in 0..=120 {
            for j in 0..=90 {
                let a = f.infer(6.23 * i as f32 / 120.0, 2.0 * j as f32);
                assert!((lo..=hi).contains(&a), "{a} at {i}, {j}");
            }
        }
    }

    #[test]
    fn inference_matches_the_definition_over_the_premise_range() {
        let f = fam();
        for i in 0..=60 {
            for j in 0..=36 {
                let (x1, x2) = (i as f64 * 0.1, j as f64 * 5.0);
                let got = f.infer(x1 as f32, x2 as f32) as f64;
                assert!((got - reference(x1, x2)).abs() < 2e-6, "x1={x1} x2={x2}");
            }
        }
    }

    #[test]
    fn a_very_far_pair_stays_finite() {
        let f = fam();
        // Every x1 membership underflows a plain f32 exp here. The x1 term is
        // the smaller in every rule, so the three x1-Large rules share the
        // weight equally: the output is the mean of their consequents.
        let y = f.infer(50.0, 170.0) as f64;
        let expected =
            ((-0.055 * 50.0 + 0.0008 * 170.0 + 0.2225) + (-0.01 * 50.0 - 0.0002 * 170.0 + 0.07) + 0.0) / 3.0;
        assert!((y - expected).abs() < 1e-5, "{y} vs {expected}");
    }

    #[test]
    fn a_static_pair_has_an_angle_of_ninety_degrees() {
        // Target and obstacle: no velocity, no heading, so beta = 0.
        let f = fam();
        let (x1, x2) = f.premises(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], &[3.0, 4.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(x1, 5.0);
        assert_eq!(x2, 90.0);
    }

    #[test]
    fn head_on_and_behind_give_zero_and_one_eighty() {
        let f = fam();
        let robot = [0.0, 0.0, 1.0, 0.0, 1.0, 0.0];
        let ahead = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let behind = [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert!(f.premises(&robot, &ahead).1.abs() < 1e-3);
        assert!((f.premises(&robot, &behind).1 - 180.0).abs() < 1e-3);
        // Near-parallel: acos loses digits here, atan2 does not.
        let almost = [1.0, 1e-4, 0.0, 0.0, 0.0, 0.0];
        let x2 = f.premises(&robot, &almost).1 as f64;
        assert!((x2 - (1e-4f64).atan().to_degrees()).abs() < 1e-4, "{x2}");
    }

    #[test]
    fn the_robot_target_pair_is_fixed_at_one() {
        let f = fam();
        let robot = [0.0, 0.0, 1.0, 0.0, 1.0, 0.0];
        let target = [3.0, 2.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(f.edge(0, 1, &robot, &target).attention, 1.0);
        assert_eq!(f.edge(1, 0, &target, &robot).attention, 1.0);
        assert_ne!(f.edge(0, 2, &robot, &target).attention, 1.0);
    }

    #[test]
    fn the_robot_edge_update_equals_a_full_recompute() {
        let f = fam();
        let mut nodes = [[0.0; NODE_FEATURES]; MAX_NODES];
        nodes[0] = [-1.0, 0.3, 0.5, 0.1, 0.98, 0.2];
        nodes[1] = [1.7, -0.4, 0.0, 0.0, 0.0, 0.0];
        for (k, node) in nodes.iter_mut().enumerate().take(9).skip(2) {
            *node = [0.3 * k as f32 - 1.2, 0.7 - 0.2 * k as f32, 0.0, 0.0, 0.0, 0.0];
        }
        let mut full = [[0.0; MAX_NODES]; MAX_NODES];
        f.dense(&nodes, 9, &mut full);
        let mut incremental = full;
        nodes[0] = [-0.8, 0.35, 0.4, 0.3, 0.8, 0.6];
        f.update_robot_edges(&nodes, 9, &mut incremental);
        f.dense(&nodes, 9, &mut full);
        assert_eq!(full, incremental);
        assert!(full[9..].iter().all(|row| row.iter().all(|&a| a == 0.0)));
        assert!((0..9).all(|i| full[i][i] == 0.0));
    }
}
