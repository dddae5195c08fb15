//! The `[model]` section of a run config (SPEC section 7).

use serde::{Deserialize, Serialize};

/// Which network embeds the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// The paper's method: typed messages weighted by FAM.
    FamHgnn,
    /// The ablation: FAM-HGNN with every attention 1.
    Hgnn,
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

/// The model: graph network, readout and heads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// The graph network.
    pub kind: ModelKind,
    /// Output size of each graph layer (the input is the 6 node features).
    pub gnn_sizes: Vec<usize>,
    /// Nonlinearity of the graph layers.
    pub activation: Activation,
    /// Hidden sizes of the policy and of the value MLP (tanh).
    pub head_sizes: Vec<usize>,
    /// Initial value of the state-independent log standard deviation.
    pub log_std_init: f32,
    /// Seed of the weight initialisation.
    pub init_seed: u64,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            kind: ModelKind::FamHgnn,
            gnn_sizes: vec![10, 8],
            activation: Activation::Relu,
            head_sizes: vec![64],
            log_std_init: 0.0,
            init_seed: 0,
        }
    }
}

impl ModelConfig {
    /// Checks the sizes; an error is the field's dotted name and the problem.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if self.gnn_sizes.is_empty() || self.gnn_sizes.contains(&0) {
            return Err((
                "model.gnn_sizes",
                format!("must be non-empty and positive, got {:?}", self.gnn_sizes),
            ));
        }
        if self.head_sizes.contains(&0) {
            return Err((
                "model.head_sizes",
                format!("must be positive, got {:?}", self.head_sizes),
            ));
        }
        if !self.log_std_init.is_finite() {
            return Err((
                "model.log_std_init",
                format!("must be finite, got {}", self.log_std_init),
            ));
        }
        Ok(())
    }
}
