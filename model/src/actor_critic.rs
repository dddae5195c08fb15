//! The policy and value heads on the graph network's readout, and the
//! Gaussian policy they define (SPEC section 7, SB3 conventions).

use candle_core::{Result, Tensor, D};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use shm_types::ACTION_DIM;

use crate::batch::GraphBatch;
use crate::config::{ActionSquash, ModelConfig, NodeFrame};
use crate::encoder::Encoder;
use crate::fam_hgnn::{Dense, Pass};
use crate::fused_mlp::FusedMlp;
use crate::obs_norm::{ObsNorm, RunningStats};
use crate::ops;
use crate::params::{orthogonal, ActValues, ParamSet};

/// `ln(2 pi) / 2`.
const HALF_LN_TWO_PI: f32 = 0.918_938_5;

/// Up to this many graphs, a forward pass gives each graph exactly the
/// numbers it gets alone (the heads' `gemm` computes a product of at most
/// four rows as it computes one; larger ones in another order). Evaluations
/// batch this many episodes, so they play each as it plays alone.
pub const SAME_AS_ALONE: usize = 4;

/// The encoder (a graph network and its readout, or the flat MLP), a policy
/// MLP for the action means, a value MLP, and a state-independent log
/// standard deviation. The encoder is shared by both heads.
#[derive(Debug, Clone)]
pub struct ActorCritic {
    /// Every trainable parameter, in a fixed order.
    pub params: ParamSet,
    /// The network before the heads.
    pub encoder: Encoder,
    policy_head: Head,
    value_head: Head,
    /// `[ACTION_DIM]`.
    pub log_std: Tensor,
    /// The input's normalisation, where `model.normalize_observations` asks for it.
    pub obs_norm: Option<ObsNorm>,
    config: ModelConfig,
}

/// What one forward pass gives.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// Action means, `[B, ACTION_DIM]`.
    pub mean: Tensor,
    /// Value estimates, `[B]`.
    pub value: Tensor,
}

impl ActorCritic {
    /// A freshly initialised model: Xavier-uniform graph weights, orthogonal
    /// heads (gain sqrt 2 hidden, 0.01 action, 1 value), zero biases.
    pub fn new(cfg: &ModelConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let mut rng = Pcg64Mcg::seed_from_u64(cfg.init_seed);
        let mut params = ParamSet::default();
        let encoder = Encoder::new(&mut params, &mut rng, cfg)?;
        let policy_head = Head::new(
            &mut params,
            &mut rng,
            "pi",
            encoder.out_dim(),
            &cfg.head_sizes,
            ACTION_DIM,
            0.01,
        )?;
        let value_head = Head::new(
            &mut params,
            &mut rng,
            "vf",
            encoder.out_dim(),
            &cfg.head_sizes,
            1,
            1.0,
        )?;
        let log_std = params.add("log_std", vec![cfg.log_std_init; ACTION_DIM], &[ACTION_DIM])?;
        // Last: the other parameters keep the names, order and initial
        // values they have without it.
        let obs_norm = match cfg.normalize_observations {
            true => Some(ObsNorm::new(&mut params)?),
            false => None,
        };
        Ok(Self {
            params,
            encoder,
            policy_head,
            value_head,
            log_std,
            obs_norm,
            config: cfg.clone(),
        })
    }

    /// The configuration the model was built from.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Action means and values of a batch.
    pub fn forward(&self, batch: &GraphBatch) -> Result<PolicyOutput> {
        self.forward_pass(batch, Pass::Train)
    }

    /// [`ActorCritic::forward`] for a [`Pass`]: an actor's takes the
    /// parameters as plain values, the same numbers without the graph.
    fn forward_pass(&self, batch: &GraphBatch, pass: Pass) -> Result<PolicyOutput> {
        self.heads_pass(&self.encode(batch, pass)?, pass)
    }

    /// Sets the input normalisation from `stats` (where the model has one).
    pub fn set_obs_norm(&self, stats: &RunningStats) -> Result<()> {
        let (shift, scale) = stats.shift_and_scale();
        for p in self.params.iter() {
            let values = match p.name.as_str() {
                crate::obs_norm::SHIFT => &shift,
                crate::obs_norm::SCALE => &scale,
                _ => continue,
            };
            p.var
                .set(&Tensor::from_slice(values, p.var.dims(), p.var.device())?)?;
        }
        self.params.values_changed();
        Ok(())
    }

    /// The encoder's output for a batch, its positions in the robot's frame
    /// first where the model reads them so, and normalised where it
    /// normalises.
    fn encode(&self, batch: &GraphBatch, pass: Pass) -> Result<Tensor> {
        let framed;
        let batch = match self.config.frame {
            NodeFrame::World => batch,
            NodeFrame::Robot => {
                framed = crate::frame::to_robot_frame(batch)?;
                &framed
            }
        };
        match &self.obs_norm {
            Some(norm) => self.encoder.forward(&norm.apply(batch)?, pass),
            None => self.encoder.forward(batch, pass),
        }
    }

    /// Action means and values of several batches (of different graph
    /// sizes), concatenated in order: the heads run once on all of them.
    pub fn forward_groups(&self, batches: &[GraphBatch]) -> Result<PolicyOutput> {
        if let [batch] = batches {
            return self.forward(batch);
        }
        let features = batches
            .iter()
            .map(|b| self.encode(b, Pass::Train))
            .collect::<Result<Vec<_>>>()?;
        self.heads(&Tensor::cat(&features, 0)?)
    }

    /// The policy and value heads on the encoder's output (the fused op).
    pub fn heads(&self, features: &Tensor) -> Result<PolicyOutput> {
        self.heads_pass(features, Pass::Train)
    }

    fn heads_pass(&self, features: &Tensor, pass: Pass) -> Result<PolicyOutput> {
        let mean = self.policy_head.forward(features, pass)?;
        let value = self.value_head.forward(features, pass)?.squeeze(D::Minus1)?;
        Ok(PolicyOutput { mean, value })
    }

    /// [`ActorCritic::heads`] op by op in candle: the reference the fused
    /// heads are tested against.
    pub fn heads_unfused(&self, features: &Tensor) -> Result<PolicyOutput> {
        let mean = self.policy_head.forward_unfused(features)?;
        let value = self.value_head.forward_unfused(features)?.squeeze(D::Minus1)?;
        Ok(PolicyOutput { mean, value })
    }

    /// Log-density, `[B]`, of the commands of the samples `actions`
    /// `[B, ACTION_DIM]` of `N(mean, exp(log_std))`: the Gaussian's, less the
    /// squash's log-det-Jacobian (a constant of the samples, so PPO's ratio
    /// is the Gaussian's either way).
    pub fn log_prob(&self, mean: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let inv_std = self.log_std.neg()?.exp()?;
        let z = (actions - mean)?.broadcast_mul(&inv_std)?;
        let per_dim = ((z.sqr()? * -0.5)?.broadcast_sub(&self.log_std)? - HALF_LN_TWO_PI as f64)?;
        let gaussian = per_dim.sum(D::Minus1)?;
        if self.config.squash == ActionSquash::Clip {
            return Ok(gaussian);
        }
        let log_det: Vec<f32> = actions
            .to_vec2::<f32>()?
            .into_iter()
            .map(|u| self.config.squash.log_det([u[0], u[1]]))
            .collect();
        let log_det = Tensor::from_vec(log_det, gaussian.dims1()?, gaussian.device())?;
        gaussian - log_det
    }

    /// The log standard deviation as numbers.
    pub fn log_std_values(&self) -> Result<Vec<f32>> {
        self.log_std.to_vec1::<f32>()
    }
}

/// One head: hidden layers with tanh, then a linear output layer.
#[derive(Debug, Clone)]
struct Head {
    layers: Vec<Dense>,
    fused: FusedMlp,
    act_values: ActValues,
}

impl Head {
    /// Orthogonal weights (gain sqrt 2 hidden, `out_gain` for the output), zero biases.
    fn new(
        params: &mut ParamSet,
        rng: &mut Pcg64Mcg,
        name: &str,
        inp: usize,
        hidden: &[usize],
        out: usize,
        out_gain: f32,
    ) -> Result<Self> {
        let mut layers = Vec::new();
        let mut prev = inp;
        let sizes = hidden
            .iter()
            .map(|&h| (h, std::f32::consts::SQRT_2))
            .chain([(out, out_gain)]);
        for (k, (size, gain)) in sizes.enumerate() {
            let w = params.add(
                format!("{name}.{k}.weight"),
                orthogonal(rng, size, prev, gain),
                &[size, prev],
            )?;
            let b = params.add(format!("{name}.{k}.bias"), vec![0.0; size], &[size])?;
            layers.push(Dense { w, b });
            prev = size;
        }
        let widths = std::iter::once(inp).chain(hidden.iter().copied()).chain([out]);
        Ok(Self {
            act_values: ActValues::new(params),
            layers,
            fused: FusedMlp::new(widths.collect()),
        })
    }

    /// The fused op ([`crate::fused_mlp`]).
    fn forward(&self, x: &Tensor, pass: Pass) -> Result<Tensor> {
        self.fused
            .apply(x, &Dense::flat(&self.layers, pass, &self.act_values)?)
    }

    /// Op by op, each layer a `candle_nn::Linear`.
    fn forward_unfused(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (k, layer) in self.layers.iter().enumerate() {
            h = candle_nn::Module::forward(&layer.linear(), &h)?;
            if k + 1 < self.layers.len() {
                h = ops::fast_tanh(&h)?;
            }
        }
        Ok(h)
    }
}

/// A Gaussian sample `u = mean + exp(log_std) * noise` (with `noise`
/// standard normal) and the log-density of its command `squash.apply(u)`, as
/// the rollout stores them: `u` itself, which the collector squashes on its
/// way to the world (the world clips it).
pub fn gaussian_sample(
    mean: [f32; ACTION_DIM],
    log_std: [f32; ACTION_DIM],
    noise: [f32; ACTION_DIM],
    squash: ActionSquash,
) -> ([f32; ACTION_DIM], f32) {
    let mut action = [0.0; ACTION_DIM];
    let mut log_prob = 0.0;
    for k in 0..ACTION_DIM {
        action[k] = mean[k] + log_std[k].exp() * noise[k];
        log_prob += -0.5 * noise[k] * noise[k] - log_std[k] - HALF_LN_TWO_PI;
    }
    (action, log_prob - squash.log_det(action))
}

impl ActorCritic {
    /// The Gaussian's entropy, `sum(log_std + (1 + ln 2 pi) / 2)`, a scalar
    /// tensor (with `tanh` that of the samples before the squash, which has
    /// no closed form after it; the paper's recipe gives it no weight).
    pub fn entropy(&self) -> Result<Tensor> {
        (self.log_std.clone() + (0.5 + HALF_LN_TWO_PI) as f64)?.sum_all()
    }

    /// Means and values of a batch as plain numbers. A batch of at most
    /// [`SAME_AS_ALONE`] graphs gives each graph the bits it gets alone.
    pub fn act(&self, batch: &GraphBatch) -> Result<(Vec<[f32; ACTION_DIM]>, Vec<f32>)> {
        let out = self.forward_pass(batch, Pass::Act)?;
        let means = out
            .mean
            .to_vec2::<f32>()?
            .into_iter()
            .map(|m| [m[0], m[1]])
            .collect();
        Ok((means, out.value.to_vec1::<f32>()?))
    }
}
