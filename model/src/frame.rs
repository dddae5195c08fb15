//! The robot's frame for the network's input (`model.frame = "robot"`,
//! beyond the paper): the target's and the obstacles' positions relative to
//! the robot, rotated so that its heading is `+x`.
//!
//! Why: in the world frame (SPEC section 4) the bearing of the target, what
//! steering needs, is a product of the robot's heading and the offset to the
//! target, which the small graph network can only approximate; in the robot's
//! frame it is a feature (the offset's second coordinate). The robot's node
//! keeps its world-frame position, velocity and heading, so that the map's
//! edges stay in view. FAM's attention comes from the world-frame features
//! as before: only what the network reads changes.

use candle_core::{Result, Tensor};
use shm_types::NODE_FEATURES;

use crate::GraphBatch;

/// `batch` with every non-robot node's position `p` replaced by
/// `R(-psi) (p - p_robot)`, `psi` the robot's heading; the other features
/// (zero for those nodes) and the attention unchanged.
pub fn to_robot_frame(batch: &GraphBatch) -> Result<GraphBatch> {
    let dims = batch.nodes.dims3()?;
    let mut nodes = batch.nodes.flatten_all()?.to_vec1::<f32>()?;
    for graph in nodes.chunks_exact_mut(dims.1 * NODE_FEATURES) {
        let (robot, others) = graph.split_at_mut(NODE_FEATURES);
        let (px, py, hx, hy) = (robot[0], robot[1], robot[4], robot[5]);
        for node in others.chunks_exact_mut(NODE_FEATURES) {
            let (dx, dy) = (node[0] - px, node[1] - py);
            node[0] = hx * dx + hy * dy;
            node[1] = hx * dy - hy * dx;
        }
    }
    Ok(GraphBatch {
        nodes: Tensor::from_vec(nodes, dims, batch.nodes.device())?,
        attention: batch.attention.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_come_out_ahead_and_to_the_left_of_the_robot() {
        // Robot at (1, 1) heading +y; the target 2 m ahead of it, one
        // obstacle 0.5 m to its right (+x in the world) and one behind.
        #[rustfmt::skip]
        let nodes = [
            1.0, 1.0, 0.0, 0.7, 0.0, 1.0,
            1.0, 3.0, 0.0, 0.0, 0.0, 0.0,
            1.5, 1.0, 0.0, 0.0, 0.0, 0.0,
            1.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        let batch = GraphBatch::from_slices(&nodes, &[0.5; 16], 4).unwrap();
        let out = to_robot_frame(&batch).unwrap();
        let v: Vec<f32> = out.nodes.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(&v[..6], &nodes[..6], "the robot's node stays as it was");
        assert_eq!(&v[6..8], &[2.0, 0.0], "the target straight ahead");
        assert_eq!(&v[12..14], &[0.0, -0.5], "the obstacle to the right");
        assert_eq!(&v[18..20], &[-1.0, 0.0], "the obstacle behind");
        let attention: Vec<f32> = out.attention.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(attention, vec![0.5; 16]);
    }

    #[test]
    fn a_robot_frame_model_reads_the_framed_batch() {
        use crate::config::{ModelConfig, NodeFrame};
        use crate::ActorCritic;
        let world = ModelConfig::default();
        let robot = ModelConfig {
            frame: NodeFrame::Robot,
            ..world.clone()
        };
        #[rustfmt::skip]
        let nodes = [
            0.3, -0.4, 0.5, 0.2, 0.8, 0.6,
            1.7, 1.1, 0.0, 0.0, 0.0, 0.0,
            0.2, 0.9, 0.0, 0.0, 0.0, 0.0,
        ];
        let attention = [0.0, 1.0, 0.2, 1.0, 0.0, 0.4, 0.3, 0.1, 0.0];
        let batch = GraphBatch::from_slices(&nodes, &attention, 3).unwrap();
        let (framed_model, world_model) = (
            ActorCritic::new(&robot).unwrap(),
            ActorCritic::new(&world).unwrap(),
        );
        let framed = framed_model.act(&batch).unwrap();
        assert_eq!(framed, world_model.act(&to_robot_frame(&batch).unwrap()).unwrap());
        assert_ne!(
            framed,
            world_model.act(&batch).unwrap(),
            "the frame changes what the network reads"
        );
    }

    #[test]
    fn every_graph_of_a_batch_takes_its_own_robot() {
        // Two graphs of 3 nodes: the second's robot at the origin heading -x.
        #[rustfmt::skip]
        let nodes = [
            0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            1.0, 2.0, 0.0, 0.0, 0.0, 0.0,
            -1.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, -1.0, 0.0,
            1.0, 2.0, 0.0, 0.0, 0.0, 0.0,
            -1.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        let batch = GraphBatch::from_slices(&nodes, &[0.0; 18], 3).unwrap();
        let v: Vec<f32> = to_robot_frame(&batch)
            .unwrap()
            .nodes
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(&v[6..8], &[1.0, 2.0], "heading +x at the origin: the world frame");
        assert_eq!(&v[12..14], &[-1.0, 0.0]);
        assert_eq!(&v[24..26], &[-1.0, -2.0], "heading -x: ahead and left flip");
        assert_eq!(&v[30..32], &[1.0, 0.0]);
    }
}
