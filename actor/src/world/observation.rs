//! What a policy sees of a world: the graph's node features and the FAM
//! attention of every edge, in the fixed-capacity layout of the
//! shared-memory [`shm_types::Transition`], so that it is copied there as is.

use shm_types::{MAX_NODES, NODE_FEATURES};

use crate::world::fam::Fam;
use crate::world::World;

/// The graph observation of one world, kept up to date step by step.
#[derive(Debug, Clone)]
pub struct GraphObservation {
    /// Node features: robot, target, obstacles; zero past `n_nodes()`.
    pub nodes: [[f32; NODE_FEATURES]; MAX_NODES],
    /// `attention[src][dst]` of the edge `src -> dst`; zero on the diagonal
    /// and past `n_nodes()`.
    pub attention: [[f32; MAX_NODES]; MAX_NODES],
    /// Number of obstacles in the scene.
    pub n_obstacles: usize,
    /// The world scene the static edges were computed for.
    scene: Option<u64>,
}

impl Default for GraphObservation {
    fn default() -> Self {
        Self {
            nodes: [[0.0; NODE_FEATURES]; MAX_NODES],
            attention: [[0.0; MAX_NODES]; MAX_NODES],
            n_obstacles: 0,
            scene: None,
        }
    }
}

impl GraphObservation {
    /// Reads the world's current state.
    ///
    /// The first read of a scene computes every edge; later reads of the same
    /// scene recompute only the robot's edges, since nothing else moves.
    pub fn observe(&mut self, world: &World, fam: &Fam) {
        world.write_nodes(&mut self.nodes);
        self.n_obstacles = world.obstacle_count();
        let n = self.n_nodes();
        if self.scene == Some(world.scene_id()) {
            fam.update_robot_edges(&self.nodes, n, &mut self.attention);
        } else {
            fam.dense(&self.nodes, n, &mut self.attention);
            self.scene = Some(world.scene_id());
        }
    }

    /// Number of graph nodes: robot, target and obstacles.
    pub fn n_nodes(&self) -> usize {
        self.n_obstacles + 2
    }

    /// Writes the compact form of a graph of `N = n_nodes()` nodes: `N * 6`
    /// node values and the `N * N` attention block, row-major, as a
    /// [`model::GraphBatch`] row.
    pub fn write_compact(&self, nodes: &mut [f32], attention: &mut [f32]) {
        let n = self.n_nodes();
        assert_eq!(nodes.len(), n * NODE_FEATURES, "node buffer size");
        assert_eq!(attention.len(), n * n, "attention buffer size");
        for (dst, src) in nodes.chunks_exact_mut(NODE_FEATURES).zip(&self.nodes) {
            dst.copy_from_slice(src);
        }
        for (dst, src) in attention.chunks_exact_mut(n).zip(&self.attention) {
            dst.copy_from_slice(&src[..n]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::config::Config;

    #[test]
    fn the_incremental_observation_equals_a_fresh_one_every_step() {
        let c = Config::default();
        let fam = Fam::new(&c.fam);
        let mut world = World::new(&c.world, &c.reward).unwrap();
        let mut running = GraphObservation::default();
        for seed in 0..3 {
            world.reset(seed);
            running.observe(&world, &fam);
            for i in 0..300 {
                if world.is_done() {
                    break;
                }
                world.step([(i % 7) as f32 / 3.5 - 1.0, 0.4]).unwrap();
                running.observe(&world, &fam);
                let mut fresh = GraphObservation::default();
                fresh.observe(&world, &fam);
                assert_eq!(running.nodes, fresh.nodes);
                assert_eq!(running.attention, fresh.attention, "seed {seed} step {i}");
            }
        }
    }
}
