//! The heterogeneous graph of a scene (SPEC section 6): node types, the seven
//! edge types, and the fixed node order every batch relies on.
//!
//! Node `0` is the robot, node `1` the target, nodes `2..` the obstacles. The
//! graph is complete (every ordered pair `v -> u`, `v != u`), so a scene's
//! edges follow from its node count alone; edges are listed src-major with
//! the destination ascending, which is also the order of `fam_vectors.json`.

/// The kind of a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum NodeType {
    /// The robot (type 0).
    Robot = 0,
    /// The target (type 1).
    Target = 1,
    /// An obstacle (type 2).
    Obstacle = 2,
}

/// Number of node types.
pub const NODE_TYPES: usize = 3;

/// Number of edge types.
pub const EDGE_TYPES: usize = 7;

/// The type of node `index` in the fixed node order.
pub fn node_type(index: usize) -> NodeType {
    match index {
        0 => NodeType::Robot,
        1 => NodeType::Target,
        _ => NodeType::Obstacle,
    }
}

/// The edge type of `src -> dst` (SPEC section 6): 0 robot->target,
/// 1 target->robot, 2 robot->obstacle, 3 obstacle->robot,
/// 4 target->obstacle, 5 obstacle->target, 6 obstacle->obstacle.
///
/// # Panics
/// On a self-loop of the robot or of the target, which the graph never has.
pub fn edge_type(src: NodeType, dst: NodeType) -> u8 {
    use NodeType::*;
    match (src, dst) {
        (Robot, Target) => 0,
        (Target, Robot) => 1,
        (Robot, Obstacle) => 2,
        (Obstacle, Robot) => 3,
        (Target, Obstacle) => 4,
        (Obstacle, Target) => 5,
        (Obstacle, Obstacle) => 6,
        (Robot, Robot) | (Target, Target) => panic!("no edge type for a self-loop of {src:?}"),
    }
}

/// One directed edge of a scene graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Edge {
    /// Source node index.
    pub src: usize,
    /// Destination node index.
    pub dst: usize,
    /// Edge type, `0..EDGE_TYPES`.
    pub edge_type: u8,
}

/// Every directed edge of a scene with `n_nodes` nodes, src-major, dst ascending.
pub fn edges(n_nodes: usize) -> impl Iterator<Item = Edge> {
    (0..n_nodes).flat_map(move |src| {
        (0..n_nodes).filter(move |&dst| dst != src).map(move |dst| Edge {
            src,
            dst,
            edge_type: edge_type(node_type(src), node_type(dst)),
        })
    })
}

/// Number of directed edges of a complete graph on `n_nodes` nodes.
pub fn edge_count(n_nodes: usize) -> usize {
    n_nodes * n_nodes.saturating_sub(1)
}

/// Position of the edge `src -> dst` in the [`edges`] order.
pub fn edge_index(n_nodes: usize, src: usize, dst: usize) -> usize {
    debug_assert!(src != dst && src < n_nodes && dst < n_nodes);
    src * (n_nodes - 1) + if dst < src { dst } else { dst - 1 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_three_obstacle_graph_has_the_spec_edge_types() {
        // Nodes: 0 robot, 1 target, 2-4 obstacles; 5 * 4 = 20 edges.
        let all: Vec<Edge> = edges(5).collect();
        assert_eq!(all.len(), 20);
        assert_eq!(all.len(), edge_count(5));
        let types: Vec<(usize, usize, u8)> = all.iter().map(|e| (e.src, e.dst, e.edge_type)).collect();
        #[rustfmt::skip]
        let expected = vec![
            (0, 1, 0), (0, 2, 2), (0, 3, 2), (0, 4, 2),
            (1, 0, 1), (1, 2, 4), (1, 3, 4), (1, 4, 4),
            (2, 0, 3), (2, 1, 5), (2, 3, 6), (2, 4, 6),
            (3, 0, 3), (3, 1, 5), (3, 2, 6), (3, 4, 6),
            (4, 0, 3), (4, 1, 5), (4, 2, 6), (4, 3, 6),
        ];
        assert_eq!(types, expected);
        // Counts per type: 1, 1, n, n, n, n, n (n - 1).
        let mut count = [0; EDGE_TYPES];
        for e in &all {
            count[e.edge_type as usize] += 1;
        }
        assert_eq!(count, [1, 1, 3, 3, 3, 3, 6]);
    }

    #[test]
    fn edge_index_follows_the_listing_order() {
        for n in 2..=18 {
            for (i, e) in edges(n).enumerate() {
                assert_eq!(edge_index(n, e.src, e.dst), i);
            }
        }
    }

    #[test]
    fn node_types_follow_the_fixed_order() {
        assert_eq!(node_type(0), NodeType::Robot);
        assert_eq!(node_type(1), NodeType::Target);
        assert!((2..18).all(|i| node_type(i) == NodeType::Obstacle));
    }
}
