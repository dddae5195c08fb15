//! A batch of scene graphs of one obstacle count, as the network consumes it.

use candle_core::{Device, Result, Tensor};
use shm_types::NODE_FEATURES;

/// `B` graphs of `N` nodes each (robot, target, `N - 2` obstacles).
#[derive(Debug, Clone)]
pub struct GraphBatch {
    /// Node features `[B, N, 6]`.
    pub nodes: Tensor,
    /// FAM attention `[B, N, N]`, `[src][dst]`.
    pub attention: Tensor,
}

impl GraphBatch {
    /// A batch from row-major buffers: `nodes` holds `B * N * 6` values and
    /// `attention` `B * N * N`.
    pub fn from_slices(nodes: &[f32], attention: &[f32], n_nodes: usize) -> Result<Self> {
        let b = Self::graphs_of(nodes.len(), attention.len(), n_nodes)?;
        Ok(Self {
            nodes: Tensor::from_slice(nodes, (b, n_nodes, NODE_FEATURES), &Device::Cpu)?,
            attention: Tensor::from_slice(attention, (b, n_nodes, n_nodes), &Device::Cpu)?,
        })
    }

    /// [`Self::from_slices`], taking the buffers over instead of copying them.
    pub fn from_vecs(nodes: Vec<f32>, attention: Vec<f32>, n_nodes: usize) -> Result<Self> {
        let b = Self::graphs_of(nodes.len(), attention.len(), n_nodes)?;
        Ok(Self {
            nodes: Tensor::from_vec(nodes, (b, n_nodes, NODE_FEATURES), &Device::Cpu)?,
            attention: Tensor::from_vec(attention, (b, n_nodes, n_nodes), &Device::Cpu)?,
        })
    }

    /// How many whole graphs of `n_nodes` nodes `nodes` node values and
    /// `attention` attention values make.
    fn graphs_of(nodes: usize, attention: usize, n_nodes: usize) -> Result<usize> {
        if n_nodes < 3 {
            candle_core::bail!("a scene graph needs at least one obstacle (3 nodes), got {n_nodes}");
        }
        let b = nodes / (n_nodes * NODE_FEATURES);
        if nodes != b * n_nodes * NODE_FEATURES || attention != b * n_nodes * n_nodes {
            candle_core::bail!(
                "{nodes} node values and {attention} attention values do not make whole graphs of {n_nodes} nodes"
            );
        }
        Ok(b)
    }

    /// Number of graphs.
    pub fn len(&self) -> usize {
        self.nodes.dims()[0]
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Nodes per graph.
    pub fn n_nodes(&self) -> usize {
        self.nodes.dims()[1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_takes_its_buffers_over_as_it_copies_them() {
        let nodes: Vec<f32> = (0..2 * 3 * NODE_FEATURES).map(|v| v as f32).collect();
        let attention: Vec<f32> = (0..2 * 3 * 3).map(|v| v as f32 * 0.5).collect();
        let copied = GraphBatch::from_slices(&nodes, &attention, 3).unwrap();
        let owned = GraphBatch::from_vecs(nodes.clone(), attention.clone(), 3).unwrap();
        assert_eq!((owned.len(), owned.n_nodes()), (2, 3));
        for (a, b) in [
            (&copied.nodes, &owned.nodes),
            (&copied.attention, &owned.attention),
        ] {
            assert_eq!(a.dims(), b.dims());
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(flat(a), flat(b));
        }
        // Part of a graph, or too few nodes for one: an error either way.
        assert!(GraphBatch::from_vecs(nodes[1..].to_vec(), attention.clone(), 3).is_err());
        assert!(GraphBatch::from_vecs(nodes, attention[1..].to_vec(), 3).is_err());
        assert!(GraphBatch::from_vecs(vec![0.0; 2 * NODE_FEATURES], vec![0.0; 4], 2).is_err());
    }
}
