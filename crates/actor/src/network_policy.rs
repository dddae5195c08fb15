//! A trained FAM-HGNN as a [`Policy`]: loaded from a checkpoint, acting
//! deterministically with the Gaussian's mean (SPEC section 9).

use std::path::Path;

use anyhow::Context;
use model::checkpoint::Checkpoint;
use model::{ActorCritic, GraphBatch};
use shm_types::NODE_FEATURES;

use crate::config::Config;
use crate::observation::GraphObservation;
use crate::policy::Policy;

/// A checkpointed network acting with its mean action.
pub struct NetworkPolicy {
    model: ActorCritic,
    name: String,
    nodes: Vec<f32>,
    attention: Vec<f32>,
}

impl NetworkPolicy {
    /// Loads the weights of a checkpoint; the model is rebuilt from the run
    /// config the checkpoint carries. Returns the policy and that config.
    pub fn load(path: &Path) -> anyhow::Result<(Self, Config)> {
        let ckpt = Checkpoint::load(path)?;
        let config_text = ckpt.metadata.get("config").with_context(|| {
            format!(
                "{} carries no run config: not a checkpoint of this project",
                path.display()
            )
        })?;
        let config = Config::from_toml(config_text)
            .with_context(|| format!("the config inside {}", path.display()))?;
        let model = ActorCritic::new(&config.model)?;
        ckpt.load_params("", &model.params)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let name = path
            .file_name()
            .map_or("network".into(), |n| n.to_string_lossy().into_owned());
        Ok((Self::from_model(model, name), config))
    }

    /// Wraps a model.
    pub fn from_model(model: ActorCritic, name: String) -> Self {
        Self {
            model,
            name,
            nodes: Vec::new(),
            attention: Vec::new(),
        }
    }

    /// The underlying model.
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }
}

impl Policy for NetworkPolicy {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn act(&mut self, obs: &GraphObservation) -> [f32; 2] {
        let n = obs.n_nodes();
        self.nodes.resize(n * NODE_FEATURES, 0.0);
        self.attention.resize(n * n, 0.0);
        obs.write_compact(&mut self.nodes, &mut self.attention);
        let batch = GraphBatch::from_slices(&self.nodes, &self.attention, n).expect("a whole graph");
        let (means, _) = self
            .model
            .act(&batch)
            .expect("the forward pass of a loaded model");
        means[0]
    }
}
