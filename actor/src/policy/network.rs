//! A trained FAM-HGNN as a [`Policy`]: loaded from a checkpoint, acting
//! deterministically with the Gaussian's mean (SPEC section 9), or with a
//! sample of the Gaussian, as Stable-Baselines3's `predict` does by default
//! (the world clips either to the action bounds).

use std::path::Path;

use anyhow::Context;
use model::checkpoint::Checkpoint;
use model::{ActorCritic, GraphBatch};
use shm_types::NODE_FEATURES;

use crate::policy::Policy;
use crate::world::observation::GraphObservation;
use model::config::{Config, ModelKind};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;

/// How a network turns its Gaussian into an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionMode {
    /// The mean: the SPEC's deterministic policy.
    #[default]
    Mean,
    /// A sample `mean + std * N(0, 1)`, its noise seeded by the episode.
    Sample,
}

/// Which of a checkpoint's weights a policy plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Weights {
    /// The policy the run validated: the weights' moving average where the
    /// run kept one (`ppo.ema_decay`), else the trained weights.
    #[default]
    Evaluated,
    /// The trained weights, even where a moving average is kept: what the
    /// actors collected with.
    Trained,
}

/// A checkpointed network acting with its mean action (or a sample).
pub struct NetworkPolicy {
    model: ActorCritic,
    name: String,
    nodes: Vec<f32>,
    attention: Vec<f32>,
    mode: ActionMode,
    /// The sampling noise of each slot's episode ([`Policy::begin_episode_in`]).
    rngs: Vec<Pcg64Mcg>,
}

/// Episodes a network evaluates side by side, their graphs in one forward
/// pass: a few graphs cost little more than one, and up to
/// [`model::SAME_AS_ALONE`] each acts exactly as it does alone.
pub const LOCKSTEP: usize = model::SAME_AS_ALONE;

impl NetworkPolicy {
    /// Loads the evaluated weights of a checkpoint (the weights' moving
    /// average where its config keeps one); the model is rebuilt from the run
    /// config the checkpoint carries. Returns the policy and that config.
    pub fn load(path: &Path) -> anyhow::Result<(Self, Config)> {
        Self::load_weights(path, Weights::Evaluated)
    }

    /// [`NetworkPolicy::load`] with the choice of weights.
    pub fn load_weights(path: &Path, weights: Weights) -> anyhow::Result<(Self, Config)> {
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
        match weights {
            Weights::Evaluated => ckpt.load_evaluated(&config, &model.params),
            Weights::Trained => ckpt.load_params("", &model.params),
        }
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        model
            .params
            .check_finite()
            .with_context(|| format!("{} is not a usable policy", path.display()))?;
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
            mode: ActionMode::Mean,
            rngs: vec![Pcg64Mcg::seed_from_u64(0); LOCKSTEP],
        }
    }

    /// The policy acting in `mode`.
    pub fn with_mode(mut self, mode: ActionMode) -> Self {
        self.mode = mode;
        self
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

    fn act(&mut self, obs: &GraphObservation) -> anyhow::Result<[f32; 2]> {
        Ok(self.act_slots(&[(0, obs)])?[0])
    }

    fn lockstep(&self) -> usize {
        LOCKSTEP
    }

    fn begin_episode_in(&mut self, slot: usize, seed: u64) {
        self.rngs[slot] = Pcg64Mcg::seed_from_u64(model::seed::derive(seed, &[0x5A3]));
    }

    /// One forward pass for all the graphs (each graph's mean is the same in
    /// any batch: the network computes every graph on its own).
    fn act_slots(&mut self, obs: &[(usize, &GraphObservation)]) -> anyhow::Result<Vec<[f32; 2]>> {
        let Some((_, first)) = obs.first() else {
            return Ok(Vec::new());
        };
        let n = first.n_nodes();
        let (nf, na) = (n * NODE_FEATURES, n * n);
        self.nodes.resize(obs.len() * nf, 0.0);
        self.attention.resize(obs.len() * na, 0.0);
        for (k, (_, o)) in obs.iter().enumerate() {
            anyhow::ensure!(
                o.n_nodes() == n,
                "the episodes of one forward pass share their graph size"
            );
            o.write_compact(
                &mut self.nodes[k * nf..(k + 1) * nf],
                &mut self.attention[k * na..(k + 1) * na],
            );
        }
        let batch = GraphBatch::from_slices(&self.nodes, &self.attention, n)?;
        let (means, _) = self.model.act(&batch)?;
        let log_std = match self.mode {
            ActionMode::Mean => None,
            ActionMode::Sample => Some(self.model.log_std_values()?),
        };
        let squash = self.model.config().squash;
        Ok(obs
            .iter()
            .zip(means)
            .map(|(&(slot, _), mean)| {
                let mut a = mean;
                if let Some(log_std) = &log_std {
                    for (k, x) in a.iter_mut().enumerate() {
                        let noise: f32 = StandardNormal.sample(&mut self.rngs[slot]);
                        *x += log_std[k].exp() * noise;
                    }
                }
                squash.apply(a)
            })
            .collect())
    }

    fn fork(&self) -> Option<Box<dyn Policy + Send>> {
        Some(Box::new(NetworkPolicy {
            model: self.model.clone(),
            name: self.name.clone(),
            nodes: Vec::new(),
            attention: Vec::new(),
            mode: self.mode,
            rngs: self.rngs.clone(),
        }))
    }

    fn begin_episode(&mut self, seed: u64) {
        self.begin_episode_in(0, seed);
    }

    fn check_obstacles(&self, obstacles: usize) -> anyhow::Result<()> {
        let m = self.model.config();
        if m.kind == ModelKind::Mlp && obstacles != m.mlp_obstacles {
            anyhow::bail!(
                "{} is an MLP trained at {} obstacles: it takes no other count, got {obstacles}",
                self.name,
                m.mlp_obstacles
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::fam::Fam;
    use crate::world::World;

    #[test]
    fn a_checkpoint_saved_and_loaded_gives_the_same_actions() {
        let mut config = Config::default();
        config.model.init_seed = 17;
        let model = ActorCritic::new(&config.model).unwrap();
        // Move the weights off their initial values, so that loading matters.
        let flat: Vec<f32> = model
            .params
            .to_flat()
            .unwrap()
            .iter()
            .map(|w| w * 1.3 + 0.01)
            .collect();
        model.params.set_flat(&flat).unwrap();
        let mut ckpt = Checkpoint::default();
        ckpt.add_params("", &model.params).unwrap();
        ckpt.metadata.insert("config".into(), config.to_toml());
        let dir = std::env::temp_dir().join(format!("netpolicy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.safetensors");
        ckpt.save(&path).unwrap();

        let (mut loaded, loaded_config) = NetworkPolicy::load(&path).unwrap();
        assert_eq!(loaded_config, config);
        let mut original = NetworkPolicy::from_model(model, "original".into());
        let fam = Fam::new(&config.fam);
        for n in [3, 7, 12] {
            let mut wc = config.world.clone();
            wc.obstacles = n;
            let mut world = World::new(&wc, &config.reward).unwrap();
            world.reset(n as u64);
            let mut obs = GraphObservation::default();
            for _ in 0..50 {
                obs.observe(&world, &fam);
                let a = original.act(&obs).unwrap();
                assert_eq!(a, loaded.act(&obs).unwrap());
                world.step(a).unwrap();
            }
        }
        std::fs::remove_dir_all(dir).unwrap();
        assert!(NetworkPolicy::load(Path::new("/nonexistent.safetensors")).is_err());
    }

    #[test]
    fn a_run_that_averages_its_weights_is_evaluated_by_the_average() {
        let mut config = Config::default();
        config.ppo.ema_decay = 0.9;
        let model = ActorCritic::new(&config.model).unwrap();
        let weights = model.params.to_flat().unwrap();
        let average: Vec<f32> = weights.iter().map(|w| 0.5 * w - 0.02).collect();
        let mut ckpt = Checkpoint::default();
        ckpt.add_params("", &model.params).unwrap();
        ckpt.add_flat(model::checkpoint::EMA_PREFIX, &model.params, &average);
        ckpt.metadata.insert("config".into(), config.to_toml());
        let dir = std::env::temp_dir().join(format!("netpolicy-ema-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.safetensors");
        ckpt.save(&path).unwrap();
        let (loaded, _) = NetworkPolicy::load(&path).unwrap();
        assert_eq!(loaded.model.params.to_flat().unwrap(), average);
        // Asked for, the trained weights instead.
        let (loaded, _) = NetworkPolicy::load_weights(&path, Weights::Trained).unwrap();
        assert_eq!(loaded.model.params.to_flat().unwrap(), weights);
        // Without the average in its config, the same file acts by its weights.
        config.ppo.ema_decay = 0.0;
        ckpt.metadata.insert("config".into(), config.to_toml());
        ckpt.save(&path).unwrap();
        let (loaded, _) = NetworkPolicy::load(&path).unwrap();
        assert_eq!(loaded.model.params.to_flat().unwrap(), weights);
        std::fs::remove_dir_all(dir).unwrap();
    }
}
