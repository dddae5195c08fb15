//! GCN and FAM-GCN (SPEC section 7 baselines): one weight shared by every
//! node and edge, propagation by a normalised adjacency with self-loops,
//! `H' = sigma(D^-1/2 (A + I) D^-1/2 H W + b)`.
//!
//! The scene graph is complete, so GCN's adjacency is all ones and every
//! node averages all nodes. FAM-GCN takes FAM's attention as the edge
//! weights (`A = Y`, directed `src -> dst`, the degree of `u` its weighted
//! in-degree plus its self-loop), so that GCN is FAM-GCN with every
//! attention 1.

use candle_core::{Result, Tensor};
use rand_pcg::Pcg64Mcg;
use shm_types::NODE_FEATURES;

use crate::batch::GraphBatch;
use crate::config::{Activation, ModelConfig, ModelKind};
use crate::fam_hgnn::{Dense, Pass};
use crate::fused_gcn::FusedGcn;
use crate::ops;
use crate::params::{ActValues, ParamSet};

/// The GCN layers.
#[derive(Debug, Clone)]
pub struct Gcn {
    /// One shared weight per layer, input first.
    pub layers: Vec<Dense>,
    activation: Activation,
    fam: bool,
    fused: FusedGcn,
    act_values: ActValues,
}

impl Gcn {
    /// Builds the layers of `cfg` (`gcn` or `fam-gcn`) under `gcn.`.
    pub fn new(params: &mut ParamSet, rng: &mut Pcg64Mcg, cfg: &ModelConfig) -> Result<Self> {
        let mut layers = Vec::new();
        let mut inp = NODE_FEATURES;
        for (l, &out) in cfg.gnn_sizes.iter().enumerate() {
            layers.push(Dense::xavier(params, &format!("gcn.{l}"), rng, out, inp)?);
            inp = out;
        }
        Ok(Self {
            act_values: ActValues::new(params),
            layers,
            activation: cfg.activation,
            fam: cfg.kind == ModelKind::FamGcn,
            fused: FusedGcn::new(&cfg.gnn_sizes, cfg.activation),
        })
    }

    /// The last layer's size.
    pub fn out(&self) -> usize {
        self.layers.last().map_or(NODE_FEATURES, |l| l.w.dims()[0])
    }

    /// The layers and the Eq. 19 readout, `[B, 5F]`: the fused op
    /// ([`crate::fused_gcn`]), one pass over the batch with a hand-written
    /// backward.
    pub fn forward(&self, batch: &GraphBatch, pass: Pass) -> Result<Tensor> {
        let adjacency = normalised_adjacency(&batch.attention, self.fam)?;
        let params = Dense::flat(&self.layers, pass, &self.act_values)?;
        self.fused.apply(&params, &batch.nodes, &adjacency)
    }

    /// The same op by op in candle: the reference the fused op is tested against.
    pub fn forward_unfused(&self, batch: &GraphBatch) -> Result<Tensor> {
        crate::encoder::eq19_of_nodes(&self.embed(batch)?)
    }

    /// The node embeddings `[B, N, F]`, op by op.
    pub fn embed(&self, batch: &GraphBatch) -> Result<Tensor> {
        let (b, n, _) = batch.nodes.dims3()?;
        let norm = normalised_adjacency(&batch.attention, self.fam)?;
        let mut h = batch.nodes.clone();
        for layer in &self.layers {
            let f = h.dims3()?.2;
            let agg = ops::weighted_aggregate(&norm, &h)?.reshape((b * n, f))?;
            let pre = layer.apply(&agg)?.reshape((b, n, layer.w.dims()[0]))?;
            h = match self.activation {
                Activation::Relu => pre.relu()?,
                Activation::Tanh => ops::fast_tanh(&pre)?,
            };
        }
        Ok(h)
    }
}

/// `D^-1/2 (A + I) D^-1/2` as `[B, N, N]` (`[src][dst]`), with `A` the
/// attention (`fam`) or all ones off the diagonal.
pub fn normalised_adjacency(attention: &Tensor, fam: bool) -> Result<Tensor> {
    let (b, n, _) = attention.dims3()?;
    let y = attention.flatten_all()?.to_vec1::<f32>()?;
    let mut out = vec![0.0f32; b * n * n];
    // `1 / sqrt(d_u)` per node: n roots a graph, where one per edge was a
    // noticeable part of a GCN minibatch step.
    let mut inv_sqrt_degree = vec![0.0f32; n];
    for (a, y) in out.chunks_exact_mut(n * n).zip(y.chunks_exact(n * n)) {
        for v in 0..n {
            for u in 0..n {
                a[v * n + u] = if v == u {
                    1.0
                } else if fam {
                    y[v * n + u]
                } else {
                    1.0
                };
            }
        }
        for (u, s) in inv_sqrt_degree.iter_mut().enumerate() {
            *s = 1.0 / (0..n).map(|v| a[v * n + u]).sum::<f32>().sqrt();
        }
        for v in 0..n {
            for u in 0..n {
                a[v * n + u] *= inv_sqrt_degree[v] * inv_sqrt_degree[u];
            }
        }
    }
    Tensor::from_vec(out, (b, n, n), attention.device())
}
