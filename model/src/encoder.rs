//! The network before the heads, one of the models of SPEC section 7, and
//! the readout that turns its node embeddings into the heads' input.

use candle_core::{Result, Tensor, D};
use rand_pcg::Pcg64Mcg;
use shm_types::NODE_FEATURES;

use crate::batch::GraphBatch;
use crate::config::{ModelConfig, ModelKind, Readout};
use crate::fam_hgnn::{Dense, FamHgnn, Pass};
use crate::gat::Gat;
use crate::gcn::Gcn;
use crate::ops;
use crate::params::{orthogonal, ParamSet};

/// Which network, with its parameters.
#[derive(Debug, Clone)]
pub enum Network {
    /// Typed message passing: FAM-HGNN, HGNN, RGCN, FAM-RGCN (the fused op).
    Typed(FamHgnn),
    /// GCN, FAM-GCN.
    Gcn(Gcn),
    /// GAT.
    Gat(Gat),
    /// The flat observation (no graph).
    Mlp(FlatMlp),
}

/// The network and its readout.
#[derive(Debug, Clone)]
pub struct Encoder {
    /// The network.
    pub network: Network,
    readout: Readout,
}

impl Encoder {
    /// The network of `cfg.kind`, its parameters registered in `params`.
    pub fn new(params: &mut ParamSet, rng: &mut Pcg64Mcg, cfg: &ModelConfig) -> Result<Self> {
        let network = match cfg.kind {
            ModelKind::FamHgnn | ModelKind::Hgnn | ModelKind::Rgcn | ModelKind::FamRgcn => {
                Network::Typed(FamHgnn::new(params, rng, cfg)?)
            }
            ModelKind::Gcn | ModelKind::FamGcn => Network::Gcn(Gcn::new(params, rng, cfg)?),
            ModelKind::Gat => Network::Gat(Gat::new(params, rng, cfg)?),
            ModelKind::Mlp => Network::Mlp(FlatMlp::new(params, rng, cfg)?),
        };
        Ok(Self {
            network,
            readout: cfg.readout,
        })
    }

    /// Width of what the heads receive.
    pub fn out_dim(&self) -> usize {
        let per_block = match &self.network {
            Network::Typed(g) => g.readout_dim() / 5,
            Network::Gcn(g) => g.out(),
            Network::Gat(g) => g.out(),
            Network::Mlp(m) => return m.out(),
        };
        per_block * self.readout.blocks().1
    }

    /// The heads' input for a batch, `[B, out_dim]`.
    pub fn forward(&self, batch: &GraphBatch, pass: Pass) -> Result<Tensor> {
        let (eq19, f) = match &self.network {
            Network::Typed(g) => (g.forward(batch, pass)?, g.readout_dim() / 5),
            Network::Gcn(g) => (g.forward(batch, pass)?, g.out()),
            Network::Gat(g) => (g.forward(batch, pass)?, g.out()),
            Network::Mlp(m) => return m.forward(batch),
        };
        select(&eq19, f, self.readout)
    }

    /// The typed message-passing network, if that is the model.
    pub fn typed(&self) -> Option<&FamHgnn> {
        match &self.network {
            Network::Typed(g) => Some(g),
            _ => None,
        }
    }
}

/// Eq. (19) of node embeddings `[B, N, F]` (robot first, target second):
/// `h_robot || h_target || mean_o || max_o || min_o`, `[B, 5F]`.
pub fn eq19_of_nodes(h: &Tensor) -> Result<Tensor> {
    let (b, n, f) = h.dims3()?;
    let robot = h.narrow(1, 0, 1)?.reshape((b, f))?;
    let target = h.narrow(1, 1, 1)?.reshape((b, f))?;
    let pooled = ops::obstacle_pool(&h.narrow(1, 2, n - 2)?)?;
    Tensor::cat(&[&robot, &target, &pooled], D::Minus1)
}

/// The blocks of an Eq. (19) readout `[B, 5F]` that `readout` keeps.
pub fn select(eq19: &Tensor, f: usize, readout: Readout) -> Result<Tensor> {
    match readout.blocks() {
        (0, 5) => Ok(eq19.clone()),
        (first, blocks) => eq19.narrow(1, first * f, blocks * f),
    }
}

/// The MLP baseline: every node's features side by side into a shared tanh
/// network. It knows one obstacle count only.
#[derive(Debug, Clone)]
pub struct FlatMlp {
    /// Input first.
    pub layers: Vec<Dense>,
    obstacles: usize,
}

impl FlatMlp {
    /// Orthogonal weights (gain sqrt 2, as SB3's shared layers), zero biases, under `mlp.`.
    pub fn new(params: &mut ParamSet, rng: &mut Pcg64Mcg, cfg: &ModelConfig) -> Result<Self> {
        let mut layers = Vec::new();
        let mut inp = (cfg.mlp_obstacles + 2) * NODE_FEATURES;
        for (l, &out) in cfg.mlp_sizes.iter().enumerate() {
            let w = params.add(
                format!("mlp.{l}.weight"),
                orthogonal(rng, out, inp, std::f32::consts::SQRT_2),
                &[out, inp],
            )?;
            let b = params.add(format!("mlp.{l}.bias"), vec![0.0; out], &[out])?;
            layers.push(Dense { w, b });
            inp = out;
        }
        Ok(Self {
            layers,
            obstacles: cfg.mlp_obstacles,
        })
    }

    /// The last layer's size.
    pub fn out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.w.dims()[0])
    }

    /// `[B, (n + 2) * 6] -> [B, out]`; fails on another obstacle count.
    pub fn forward(&self, batch: &GraphBatch) -> Result<Tensor> {
        let (b, n, f) = batch.nodes.dims3()?;
        if n != self.obstacles + 2 {
            candle_core::bail!(
                "the MLP baseline takes scenes of exactly {} obstacles (model.mlp_obstacles), got {}",
                self.obstacles,
                n - 2
            );
        }
        let mut h = batch.nodes.reshape((b, n * f))?;
        for layer in &self.layers {
            h = ops::fast_tanh(&layer.apply(&h)?)?;
        }
        Ok(h)
    }
}
