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
        if n_nodes < 3 {
            candle_core::bail!("a scene graph needs at least one obstacle (3 nodes), got {n_nodes}");
        }
        let b = nodes.len() / (n_nodes * NODE_FEATURES);
        if nodes.len() != b * n_nodes * NODE_FEATURES || attention.len() != b * n_nodes * n_nodes {
            candle_core::bail!(
                "{} node values and {} attention values do not make whole graphs of {n_nodes} nodes",
                nodes.len(),
                attention.len()
            );
        }
        Ok(Self {
            nodes: Tensor::from_slice(nodes, (b, n_nodes, NODE_FEATURES), &Device::Cpu)?,
            attention: Tensor::from_slice(attention, (b, n_nodes, n_nodes), &Device::Cpu)?,
        })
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
