//! GAT (SPEC section 7 baseline): attention learned from the embeddings
//! instead of FAM's, over every node of the (complete) scene graph and
//! itself, with several heads.
//!
//! Per head `k`: `z_v = W_k h_v`, `e_vu = LeakyReLU_0.2(a_k . [z_u || z_v])`,
//! `alpha_vu = softmax_v(e_vu)`, `h'_u = sum_v alpha_vu z_v`. Hidden layers
//! concatenate their heads (width `heads x size`), the last one averages
//! them (width `size`, so that the readout matches the other models); a
//! bias and the activation follow.

use candle_core::{Result, Tensor, D};
use rand::Rng;
use rand_pcg::Pcg64Mcg;
use shm_types::NODE_FEATURES;

use crate::batch::GraphBatch;
use crate::config::{Activation, ModelConfig};
use crate::ops;
use crate::params::{xavier_uniform, ParamSet};

/// One multi-head attention layer.
#[derive(Debug, Clone)]
pub struct GatLayer {
    /// `[heads * out, in]`: every head's projection.
    pub w: Tensor,
    /// `[heads, out]`: the attention vector's half for the source.
    pub a_src: Tensor,
    /// `[heads, out]`: the attention vector's half for the destination.
    pub a_dst: Tensor,
    /// `[width]`.
    pub bias: Tensor,
    heads: usize,
    out: usize,
    concat: bool,
}

/// The GAT layers.
#[derive(Debug, Clone)]
pub struct Gat {
    /// Input first.
    pub layers: Vec<GatLayer>,
    activation: Activation,
}

impl Gat {
    /// Builds the layers of `cfg` under `gat.`.
    pub fn new(params: &mut ParamSet, rng: &mut Pcg64Mcg, cfg: &ModelConfig) -> Result<Self> {
        let heads = cfg.gat_heads;
        let mut layers = Vec::new();
        let mut inp = NODE_FEATURES;
        for (l, &out) in cfg.gnn_sizes.iter().enumerate() {
            let concat = l + 1 < cfg.gnn_sizes.len();
            let name = format!("gat.{l}");
            let w = params.add(
                format!("{name}.weight"),
                xavier_uniform(rng, heads * out, inp),
                &[heads * out, inp],
            )?;
            // Xavier-uniform over the `[1, 2 * out]` attention vector of each head.
            let bound = (6.0 / (1 + 2 * out) as f64).sqrt() as f32;
            let mut att = || -> Vec<f32> {
                (0..heads * out)
                    .map(|_| rng.random_range(-bound..bound))
                    .collect()
            };
            let a_src = params.add(format!("{name}.att_src"), att(), &[heads, out])?;
            let a_dst = params.add(format!("{name}.att_dst"), att(), &[heads, out])?;
            let width = if concat { heads * out } else { out };
            let bias = params.add(format!("{name}.bias"), vec![0.0; width], &[width])?;
            layers.push(GatLayer {
                w,
                a_src,
                a_dst,
                bias,
                heads,
                out,
                concat,
            });
            inp = width;
        }
        Ok(Self {
            layers,
            activation: cfg.activation,
        })
    }

    /// The last layer's width.
    pub fn out(&self) -> usize {
        self.layers.last().map_or(NODE_FEATURES, |l| l.out)
    }

    /// The node embeddings `[B, N, F]`.
    pub fn embed(&self, batch: &GraphBatch) -> Result<Tensor> {
        let mut h = batch.nodes.clone();
        for layer in &self.layers {
            let pre = layer.forward(&h)?;
            h = match self.activation {
                Activation::Relu => pre.relu()?,
                Activation::Tanh => ops::fast_tanh(&pre)?,
            };
        }
        Ok(h)
    }
}

impl GatLayer {
    /// `[B, N, in] -> [B, N, width]`, before the activation.
    pub fn forward(&self, h: &Tensor) -> Result<Tensor> {
        let (b, n, inp) = h.dims3()?;
        let (heads, out) = (self.heads, self.out);
        let z = h
            .reshape((b * n, inp))?
            .matmul(&self.w.t()?)?
            .reshape((b, n, heads, out))?;
        let score = |a: &Tensor| z.broadcast_mul(&a.reshape((1, 1, heads, out))?)?.sum(D::Minus1);
        let (s_src, s_dst) = (score(&self.a_src)?, score(&self.a_dst)?);
        // e[b, v, u, k] = s_src[b, v, k] + s_dst[b, u, k]
        let e = s_src
            .reshape((b, n, 1, heads))?
            .broadcast_add(&s_dst.reshape((b, 1, n, heads))?)?;
        let e = e.maximum(&(&e * 0.2)?)?;
        // Softmax over the sources v (dim 1); the max is a constant shift.
        let e = e.broadcast_sub(&e.max_keepdim(1)?.detach())?.exp()?;
        let alpha = e.broadcast_div(&e.sum_keepdim(1)?)?;
        // h'[b, u, k, :] = sum_v alpha[b, v, u, k] z[b, v, k, :]
        let mixed = alpha
            .reshape((b, n, n, heads, 1))?
            .broadcast_mul(&z.reshape((b, n, 1, heads, out))?)?
            .sum(1)?;
        let merged = if self.concat {
            mixed.reshape((b, n, heads * out))?
        } else {
            mixed.mean(2)?
        };
        merged.broadcast_add(&self.bias)
    }
}
