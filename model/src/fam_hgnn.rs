//! FAM-HGNN (paper Eqs. 16-19, SPEC section 7) in a dense, per-node-type
//! formulation for batches of graphs of one size.
//!
//! Eq. (17) sums `y_vu (W_c h_v + B_c)` over the sources `v` of `u`. Since
//! the message is linear, the attention-weighted sum of the *features* can be
//! taken first and the edge type's weight applied once:
//! `sum_v y_vu (W_c h_v + B_c) = W_c (sum_v y_vu h_v) + (sum_v y_vu) B_c`.
//! Each destination type receives a fixed set of edge types (robot: 1 from the
//! target, 3 from obstacles; target: 0, 5; obstacle: 2, 4, 6), so a layer is
//! a handful of dense matmuls plus one fused aggregation of obstacle features
//! ([`crate::ops::attention_aggregate`]). The attention comes in with the
//! batch and is shared by both layers; the model never recomputes it.

use candle_core::{Device, Result, Tensor, D};
use rand_pcg::Pcg64Mcg;
use shm_types::NODE_FEATURES;

use crate::batch::GraphBatch;
use crate::config::{Activation, ModelConfig, ModelKind};
use crate::ops;
use crate::params::{xavier_uniform, ActValues, ParamSet};

/// The edge types of SPEC section 6.
pub mod edge {
    /// robot -> target
    pub const ROBOT_TARGET: usize = 0;
    /// target -> robot
    pub const TARGET_ROBOT: usize = 1;
    /// robot -> obstacle
    pub const ROBOT_OBSTACLE: usize = 2;
    /// obstacle -> robot
    pub const OBSTACLE_ROBOT: usize = 3;
    /// target -> obstacle
    pub const TARGET_OBSTACLE: usize = 4;
    /// obstacle -> target
    pub const OBSTACLE_TARGET: usize = 5;
    /// obstacle -> obstacle
    pub const OBSTACLE_OBSTACLE: usize = 6;
}

/// A weight `[out, in]` and a bias `[out]`.
#[derive(Debug, Clone)]
pub struct Dense {
    /// `[out, in]`.
    pub w: Tensor,
    /// `[out]`.
    pub b: Tensor,
}

impl Dense {
    /// A Xavier-uniform weight and a zero bias.
    pub fn xavier(
        params: &mut ParamSet,
        name: &str,
        rng: &mut Pcg64Mcg,
        out: usize,
        inp: usize,
    ) -> Result<Self> {
        let w = params.add(
            format!("{name}.weight"),
            xavier_uniform(rng, out, inp),
            &[out, inp],
        )?;
        let b = params.add(format!("{name}.bias"), vec![0.0; out], &[out])?;
        Ok(Self { w, b })
    }

    /// `x W^T` for `x` of shape `[rows, in]`.
    pub fn matmul(&self, x: &Tensor) -> Result<Tensor> {
        x.matmul(&self.w.t()?)
    }

    /// `x W^T + b` for `x` of shape `[rows, in]`.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        crate::ops::add_bias(&self.matmul(x)?, &self.b)
    }

    /// The layer as a `candle_nn::Linear` (the same tensors): what the
    /// op-by-op reference networks run.
    pub fn linear(&self) -> candle_nn::Linear {
        candle_nn::Linear::new(self.w.clone(), Some(self.b.clone()))
    }

    /// The layers' parameters as one flat tensor `[W_0, b_0, W_1, b_1, ...]`
    /// (each weight row-major): what the fused ops take, with the gradient
    /// flowing back to every layer's tensors in [`Pass::Train`], as plain
    /// values in [`Pass::Act`].
    pub fn flat<'a>(
        layers: impl IntoIterator<Item = &'a Dense>,
        pass: Pass,
        kept: &ActValues,
    ) -> Result<Tensor> {
        if pass == Pass::Act {
            return kept.get(|| ops::concat_values(layers.into_iter().flat_map(|l| [&l.w, &l.b])));
        }
        let mut parts = Vec::new();
        for layer in layers {
            parts.push(layer.w.flatten_all()?);
            parts.push(layer.b.clone());
        }
        Tensor::cat(&parts, 0)
    }
}

/// What a forward pass is for: a training step's, whose gradient flows back
/// to every parameter, or an actor's, which needs none and so takes the
/// parameters as plain values (the same numbers, the same kernels).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    /// With the gradient.
    Train,
    /// Without it.
    Act,
}

/// One heterogeneous graph layer: a message weight per edge type, a
/// self-loop weight per node type.
#[derive(Debug, Clone)]
pub struct GraphLayer {
    /// Message weights `W_c, B_c`, by edge type.
    pub msg: Vec<Dense>,
    /// Self-loop weights `W_p, B_p`, by node type (robot, target, obstacle).
    pub self_loop: Vec<Dense>,
    out: usize,
}

/// The attention a batch brings, cut into what each node type receives.
/// Computed once per batch and shared by every layer.
struct EdgeWeights {
    attention: Tensor,
    /// `y(target -> robot)`, `[B, 1]`.
    target_robot: Tensor,
    /// `y(robot -> target)`, `[B, 1]`.
    robot_target: Tensor,
    /// `y(robot -> obstacle u)`, `[B, n, 1]`.
    robot_obstacle: Tensor,
    /// `y(target -> obstacle u)`, `[B, n, 1]`.
    target_obstacle: Tensor,
    /// `sum_o y(o -> robot)`, `[B, 1]`.
    into_robot: Tensor,
    /// `sum_o y(o -> target)`, `[B, 1]`.
    into_target: Tensor,
    /// `sum_o y(o -> obstacle u)`, `[B, n, 1]`.
    into_obstacle: Tensor,
}

impl EdgeWeights {
    fn new(attention: Tensor) -> Result<Self> {
        let (b, n_nodes, _) = attention.dims3()?;
        let n = n_nodes - 2;
        let block = |src: usize, sn: usize, dst: usize, dn: usize| -> Result<Tensor> {
            attention.narrow(1, src, sn)?.narrow(2, dst, dn)?.contiguous()
        };
        Ok(Self {
            target_robot: block(1, 1, 0, 1)?.reshape((b, 1))?,
            robot_target: block(0, 1, 1, 1)?.reshape((b, 1))?,
            robot_obstacle: block(0, 1, 2, n)?.reshape((b, n, 1))?,
            target_obstacle: block(1, 1, 2, n)?.reshape((b, n, 1))?,
            into_robot: block(2, n, 0, 1)?.sum(1)?.reshape((b, 1))?,
            into_target: block(2, n, 1, 1)?.sum(1)?.reshape((b, 1))?,
            into_obstacle: block(2, n, 2, n)?.sum(1)?.reshape((b, n, 1))?,
            attention,
        })
    }
}

/// The node embeddings of a batch, split by node type.
#[derive(Debug, Clone)]
pub struct Embeddings {
    /// Robot, `[B, F]`.
    pub robot: Tensor,
    /// Target, `[B, F]`.
    pub target: Tensor,
    /// Obstacles, `[B, n, F]`.
    pub obstacles: Tensor,
}

impl GraphLayer {
    /// A heterogeneous layer (a message weight and bias per edge type, a
    /// self-loop per node type), or with `relational` an R-GCN layer (a
    /// message weight per edge type without bias, one self-loop shared by
    /// every node type: the same tensors three times, so that their
    /// gradients add up).
    fn new(
        params: &mut ParamSet,
        name: &str,
        rng: &mut Pcg64Mcg,
        inp: usize,
        out: usize,
        relational: bool,
    ) -> Result<Self> {
        if relational {
            let msg = (0..7)
                .map(|c| {
                    let w = params.add(
                        format!("{name}.rel.{c}.weight"),
                        xavier_uniform(rng, out, inp),
                        &[out, inp],
                    )?;
                    Ok(Dense {
                        w,
                        b: Tensor::zeros(out, candle_core::DType::F32, &Device::Cpu)?,
                    })
                })
                .collect::<Result<_>>()?;
            let shared = Dense::xavier(params, &format!("{name}.self"), rng, out, inp)?;
            return Ok(Self {
                msg,
                self_loop: vec![shared.clone(), shared.clone(), shared],
                out,
            });
        }
        let msg = (0..7)
            .map(|c| Dense::xavier(params, &format!("{name}.msg.{c}"), rng, out, inp))
            .collect::<Result<_>>()?;
        let self_loop = (0..3)
            .map(|p| Dense::xavier(params, &format!("{name}.self.{p}"), rng, out, inp))
            .collect::<Result<_>>()?;
        Ok(Self { msg, self_loop, out })
    }

    /// Eqs. (16)-(18) for every node; returns the pre-activations.
    fn forward(&self, h: &Embeddings, y: &EdgeWeights) -> Result<Embeddings> {
        use edge::*;
        let (b, n, f) = h.obstacles.dims3()?;
        let out = self.out;
        let m = &self.msg;
        let agg = ops::attention_aggregate(&y.attention, &h.obstacles)?;
        let agg_robot = agg.narrow(1, 0, 1)?.reshape((b, f))?;
        let agg_target = agg.narrow(1, 1, 1)?.reshape((b, f))?;
        let agg_obstacles = agg.narrow(1, 2, n)?.reshape((b * n, f))?;
        let obstacles_2d = h.obstacles.reshape((b * n, f))?;

        let robot = (y.target_robot.broadcast_mul(&m[TARGET_ROBOT].apply(&h.target)?)?
            + m[OBSTACLE_ROBOT].matmul(&agg_robot)?
            + y.into_robot.broadcast_mul(&m[OBSTACLE_ROBOT].b)?
            + self.self_loop[0].apply(&h.robot)?)?;
        let target = (y.robot_target.broadcast_mul(&m[ROBOT_TARGET].apply(&h.robot)?)?
            + m[OBSTACLE_TARGET].matmul(&agg_target)?
            + y.into_target.broadcast_mul(&m[OBSTACLE_TARGET].b)?
            + self.self_loop[1].apply(&h.target)?)?;
        let from_robot = m[ROBOT_OBSTACLE].apply(&h.robot)?.reshape((b, 1, out))?;
        let from_target = m[TARGET_OBSTACLE].apply(&h.target)?.reshape((b, 1, out))?;
        let obstacles = (y.robot_obstacle.broadcast_mul(&from_robot)?
            + y.target_obstacle.broadcast_mul(&from_target)?)?;
        let obstacles = (obstacles
            + m[OBSTACLE_OBSTACLE]
                .matmul(&agg_obstacles)?
                .reshape((b, n, out))?
            + y.into_obstacle.broadcast_mul(&m[OBSTACLE_OBSTACLE].b)?
            + self.self_loop[2].apply(&obstacles_2d)?.reshape((b, n, out))?)?;
        Ok(Embeddings {
            robot,
            target,
            obstacles,
        })
    }
}

/// The graph network: layers of typed, attention-weighted message passing
/// and the readout of Eq. (19).
#[derive(Debug, Clone)]
pub struct FamHgnn {
    /// The layers, input first.
    pub layers: Vec<GraphLayer>,
    activation: Activation,
    kind: ModelKind,
    fused: crate::fused::FusedGnn,
    act_values: ActValues,
}

impl FamHgnn {
    /// Builds the layers of `cfg`, registering their parameters under `gnn.`.
    pub fn new(params: &mut ParamSet, rng: &mut Pcg64Mcg, cfg: &ModelConfig) -> Result<Self> {
        let mut layers = Vec::new();
        let mut inp = NODE_FEATURES;
        for (l, &out) in cfg.gnn_sizes.iter().enumerate() {
            let relational = matches!(cfg.kind, ModelKind::Rgcn | ModelKind::FamRgcn);
            layers.push(GraphLayer::new(
                params,
                &format!("gnn.{l}"),
                rng,
                inp,
                out,
                relational,
            )?);
            inp = out;
        }
        let fused = crate::fused::FusedGnn::new(&cfg.gnn_sizes, cfg.activation);
        Ok(Self {
            act_values: ActValues::new(params),
            layers,
            activation: cfg.activation,
            kind: cfg.kind,
            fused,
        })
    }

    /// Size of the readout: robot, target, and mean, max, min of the obstacles.
    pub fn readout_dim(&self) -> usize {
        5 * self.layers.last().map_or(NODE_FEATURES, |l| l.out)
    }

    /// The final node embeddings of a batch.
    pub fn embed(&self, batch: &GraphBatch) -> Result<Embeddings> {
        let (b, n_nodes, f) = batch.nodes.dims3()?;
        let y = EdgeWeights::new(self.edge_weights(batch)?)?;
        let n = n_nodes - 2;
        let mut h = Embeddings {
            robot: batch.nodes.narrow(1, 0, 1)?.reshape((b, f))?,
            target: batch.nodes.narrow(1, 1, 1)?.reshape((b, f))?,
            obstacles: batch.nodes.narrow(1, 2, n)?.contiguous()?,
        };
        for layer in &self.layers {
            let pre = layer.forward(&h, &y)?;
            h = Embeddings {
                robot: self.activate(&pre.robot)?,
                target: self.activate(&pre.target)?,
                obstacles: self.activate(&pre.obstacles)?,
            };
        }
        Ok(h)
    }

    /// Eq. (19): `h_robot || h_target || mean_o || max_o || min_o`, `[B, 5F]`.
    pub fn readout(&self, h: &Embeddings) -> Result<Tensor> {
        Tensor::cat(
            &[&h.robot, &h.target, &ops::obstacle_pool(&h.obstacles)?],
            D::Minus1,
        )
    }

    /// Embedding and readout: the fused op ([`crate::fused`]), one pass
    /// over the batch with a hand-written backward.
    pub fn forward(&self, batch: &GraphBatch, pass: Pass) -> Result<Tensor> {
        let attention = self.edge_weights(batch)?;
        let params = Dense::flat(
            self.layers
                .iter()
                .flat_map(|layer| layer.msg.iter().chain(&layer.self_loop)),
            pass,
            &self.act_values,
        )?;
        self.fused.apply(&params, &batch.nodes, &attention)
    }

    /// The weight of every edge: FAM's attention (FAM-HGNN, FAM-RGCN), 1
    /// (HGNN), or R-GCN's per-relation mean `1 / |N_r(u)|` (RGCN).
    pub fn edge_weights(&self, batch: &GraphBatch) -> Result<Tensor> {
        let (b, n_nodes, _) = batch.nodes.dims3()?;
        match self.kind {
            ModelKind::Hgnn => all_ones_attention(b, n_nodes),
            ModelKind::Rgcn => relation_mean_weights(b, n_nodes),
            _ => Ok(batch.attention.clone()),
        }
    }

    /// Embedding and readout op by op in candle: the reference the fused op
    /// is tested against.
    pub fn forward_unfused(&self, batch: &GraphBatch) -> Result<Tensor> {
        self.readout(&self.embed(batch)?)
    }

    fn activate(&self, x: &Tensor) -> Result<Tensor> {
        match self.activation {
            Activation::Relu => x.relu(),
            Activation::Tanh => ops::fast_tanh(x),
        }
    }
}

/// R-GCN's normalisation `1 / c_{u,r}` on every edge `v -> u`, with `c_{u,r}`
/// the number of sources of `u` of the edge's relation: 1 from the robot or
/// the target, `n` from the obstacles into the robot or the target, `n - 1`
/// from the other obstacles into an obstacle. 0 on the diagonal.
fn relation_mean_weights(b: usize, n_nodes: usize) -> Result<Tensor> {
    let n_obs = (n_nodes - 2) as f32;
    let mut one = vec![0.0f32; n_nodes * n_nodes];
    for v in 0..n_nodes {
        for u in (0..n_nodes).filter(|&u| u != v) {
            one[v * n_nodes + u] = match (v < 2, u < 2) {
                (true, _) => 1.0,
                (false, true) => 1.0 / n_obs,
                (false, false) => 1.0 / (n_obs - 1.0),
            };
        }
    }
    let values: Vec<f32> = (0..b).flat_map(|_| one.iter().copied()).collect();
    Tensor::from_vec(values, (b, n_nodes, n_nodes), &Device::Cpu)
}

/// Attention 1 on every edge (the HGNN ablation), 0 on the diagonal.
fn all_ones_attention(b: usize, n: usize) -> Result<Tensor> {
    let mut values = vec![1.0f32; b * n * n];
    for g in 0..b {
        for i in 0..n {
            values[g * n * n + i * n + i] = 0.0;
        }
    }
    Tensor::from_vec(values, (b, n, n), &Device::Cpu)
}
