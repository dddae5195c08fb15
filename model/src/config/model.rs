//! `[model]`: the policy network (SPEC section 7).

use super::checks::invalid;
use super::ConfigError;
use serde::{Deserialize, Serialize};

/// Which network embeds the observation (SPEC section 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// The paper's method: typed messages weighted by FAM.
    FamHgnn,
    /// The ablation: FAM-HGNN with every attention 1.
    Hgnn,
    /// R-GCN: a weight per edge type (7 relations), one shared self-loop,
    /// messages averaged per relation.
    Rgcn,
    /// R-GCN with its messages weighted by FAM instead of averaged.
    FamRgcn,
    /// GCN: the symmetric-normalised adjacency with self-loops, one shared weight.
    Gcn,
    /// GCN with FAM as the edge weights of the normalised adjacency.
    FamGcn,
    /// GAT: learned attention over every node and itself, several heads.
    Gat,
    /// No graph: the flat node features into an MLP (one obstacle count only).
    Mlp,
}

impl ModelKind {
    /// Every kind, in the order of the paper's tables.
    pub const ALL: [ModelKind; 8] = [
        ModelKind::FamHgnn,
        ModelKind::Hgnn,
        ModelKind::Rgcn,
        ModelKind::FamRgcn,
        ModelKind::Gcn,
        ModelKind::FamGcn,
        ModelKind::Gat,
        ModelKind::Mlp,
    ];

    /// The config name, e.g. `fam-hgnn`.
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::FamHgnn => "fam-hgnn",
            ModelKind::Hgnn => "hgnn",
            ModelKind::Rgcn => "rgcn",
            ModelKind::FamRgcn => "fam-rgcn",
            ModelKind::Gcn => "gcn",
            ModelKind::FamGcn => "fam-gcn",
            ModelKind::Gat => "gat",
            ModelKind::Mlp => "mlp",
        }
    }
}

/// What the graph network hands the heads (the sensitivity study of the
/// paper's Fig. 12); `F` is the last graph layer's size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Readout {
    /// Eq. (19): robot, target, and the obstacles' mean, max and min (5F).
    Eq19,
    /// The robot and the target embeddings (2F).
    RobotTarget,
    /// The mean of the obstacle embeddings (F).
    Mean,
    /// The max of the obstacle embeddings (F).
    Max,
    /// The min of the obstacle embeddings (F).
    Min,
}

impl Readout {
    /// The columns of the Eq. (19) readout `[robot, target, mean, max, min]`
    /// (each `F` wide) this readout keeps: `(first block, blocks)`.
    pub fn blocks(self) -> (usize, usize) {
        match self {
            Readout::Eq19 => (0, 5),
            Readout::RobotTarget => (0, 2),
            Readout::Mean => (2, 1),
            Readout::Max => (3, 1),
            Readout::Min => (4, 1),
        }
    }
}

/// The nonlinearity of the graph layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    /// `max(0, x)`, the default.
    Relu,
    /// `tanh(x)`.
    Tanh,
}

/// How a sample `u` of the policy's Gaussian becomes the wheel command in
/// `[-1, 1]` (SPEC section 7 clips; a bounded distribution is a candidate of
/// the reliable recipe, Andrychowicz et al. 2021).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionSquash {
    /// The world clips `u`; the policy's density is the Gaussian's (as
    /// Stable-Baselines3's).
    Clip,
    /// `tanh(u)`, its log-det-Jacobian part of the density.
    Tanh,
}

impl ActionSquash {
    /// The command the world receives for the sample `u` (the world still
    /// clips it, which leaves `tanh`'s untouched).
    pub fn apply(self, u: [f32; shm_types::ACTION_DIM]) -> [f32; shm_types::ACTION_DIM] {
        match self {
            ActionSquash::Clip => u,
            ActionSquash::Tanh => u.map(f32::tanh),
        }
    }

    /// `ln |det d apply(u) / du|`, which the density of the command
    /// subtracts: none for the clip, `sum ln(1 - tanh(u)^2)` for tanh,
    /// computed as `2 (ln 2 - u - softplus(-2u))`, finite for any `u`.
    pub fn log_det(self, u: [f32; shm_types::ACTION_DIM]) -> f32 {
        match self {
            ActionSquash::Clip => 0.0,
            ActionSquash::Tanh => u
                .iter()
                .map(|&x| 2.0 * (std::f32::consts::LN_2 - x - softplus(-2.0 * x)))
                .sum(),
        }
    }
}

/// The frame the network reads the target's and the obstacles' positions in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NodeFrame {
    /// The world frame, as SPEC section 4 observes them.
    #[default]
    World,
    /// The robot's: each target and obstacle position relative to the robot,
    /// rotated so that its heading is `+x` (ahead, then left); the robot's
    /// own node stays in the world frame, so the map's edges stay in view.
    /// Beyond the paper; see [`crate::frame`].
    Robot,
}

/// `ln(1 + e^x)` without overflow.
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// The model: graph network, readout and heads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// The network (`model = "..."` is accepted for it too).
    #[serde(alias = "model")]
    pub kind: ModelKind,
    /// What the graph network hands the heads.
    pub readout: Readout,
    /// Attention heads of GAT (hidden layers concatenate them, the last averages).
    pub gat_heads: usize,
    /// Hidden sizes of the MLP baseline's shared network (tanh).
    pub mlp_sizes: Vec<usize>,
    /// The obstacle count of the MLP baseline's flat input (it takes no other).
    pub mlp_obstacles: usize,
    /// Output size of each graph layer (the input is the 6 node features).
    pub gnn_sizes: Vec<usize>,
    /// Nonlinearity of the graph layers.
    pub activation: Activation,
    /// Hidden sizes of the policy and of the value MLP (tanh).
    pub head_sizes: Vec<usize>,
    /// Initial value of the state-independent log standard deviation.
    pub log_std_init: f32,
    /// How a Gaussian sample becomes the wheel command (`clip`, the SPEC's,
    /// or `tanh`).
    pub squash: ActionSquash,
    /// Normalise the node features by running statistics per node type
    /// (beyond the paper: false), as [`crate::obs_norm`] says.
    pub normalize_observations: bool,
    /// The frame of the node positions the network reads (`world`, the
    /// SPEC's, or `robot`); FAM's attention is computed in the world frame
    /// either way.
    pub frame: NodeFrame,
    /// Seed of the weight initialisation.
    pub init_seed: u64,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            kind: ModelKind::FamHgnn,
            readout: Readout::Eq19,
            gat_heads: 3,
            mlp_sizes: vec![64, 64],
            mlp_obstacles: 7,
            gnn_sizes: vec![10, 8],
            activation: Activation::Relu,
            head_sizes: vec![64],
            log_std_init: 0.0,
            squash: ActionSquash::Clip,
            normalize_observations: false,
            frame: NodeFrame::World,
            init_seed: 0,
        }
    }
}

impl ModelConfig {
    /// Checks every value of `[model]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.gnn_sizes.is_empty() || self.gnn_sizes.contains(&0) {
            return invalid(
                "model.gnn_sizes",
                format!("must be non-empty and positive, got {:?}", self.gnn_sizes),
            );
        }
        if self.head_sizes.contains(&0) {
            return invalid(
                "model.head_sizes",
                format!("must be positive, got {:?}", self.head_sizes),
            );
        }
        if self.gat_heads == 0 {
            return invalid("model.gat_heads", "must be positive");
        }
        if self.mlp_sizes.is_empty() || self.mlp_sizes.contains(&0) {
            return invalid(
                "model.mlp_sizes",
                format!("must be non-empty and positive, got {:?}", self.mlp_sizes),
            );
        }
        if self.kind == ModelKind::Mlp && self.readout != Readout::Eq19 {
            return invalid(
                "model.readout",
                "applies to the graph models only; the MLP has none",
            );
        }
        if !(1..=shm_types::MAX_OBSTACLES).contains(&self.mlp_obstacles) {
            return invalid(
                "model.mlp_obstacles",
                format!(
                    "must be 1..={}, got {}",
                    shm_types::MAX_OBSTACLES,
                    self.mlp_obstacles
                ),
            );
        }
        if self.frame == NodeFrame::Robot && self.normalize_observations {
            return invalid(
                "model.frame",
                "\"robot\" does not combine with model.normalize_observations, whose statistics are of world-frame features",
            );
        }
        if !self.log_std_init.is_finite() {
            return invalid(
                "model.log_std_init",
                format!("must be finite, got {}", self.log_std_init),
            );
        }
        Ok(())
    }
}
