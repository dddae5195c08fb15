//! A run's checkpoints: what a checkpoint holds (weights, Adam's moments,
//! the trainer's state), and where each lives in the run directory.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use anyhow::Context;
use model::checkpoint::Checkpoint;
use model::config::Config;
use model::ActorCritic;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::ppo::adam::Adam;
use crate::source::{EpisodeRecord, TransitionSource};

/// Identifies the checkpoint format in its metadata.
pub const CHECKPOINT_FORMAT: &str = "fam-hgnn-checkpoint-v1";

/// The trainer's state besides the weights and Adam's moments.
#[derive(Serialize, Deserialize)]
pub(crate) struct TrainerState {
    pub(crate) iteration: usize,
    pub(crate) transitions: u64,
    pub(crate) episodes: u64,
    pub(crate) window: VecDeque<EpisodeRecord>,
    pub(crate) rng: Pcg64Mcg,
    pub(crate) source: Vec<u8>,
    pub(crate) adam_step: u64,
    pub(crate) wall_seconds: f64,
}

/// Everything that evolves over a run.
pub(crate) struct Run {
    pub(crate) config: Config,
    pub(crate) model: ActorCritic,
    pub(crate) adam: Adam,
    pub(crate) state: TrainerState,
}

impl Run {
    pub(crate) fn fresh(config: &Config, source: &dyn TransitionSource) -> anyhow::Result<Self> {
        let model = ActorCritic::new(&config.model)?;
        let adam = Adam::new(model.params.len(), config.ppo.learning_rate, config.ppo.adam_eps);
        let state = TrainerState {
            iteration: 0,
            transitions: 0,
            episodes: 0,
            window: VecDeque::new(),
            rng: Pcg64Mcg::seed_from_u64(model::seed::derive(config.run.seed, &[0xB0])),
            source: source.save_state()?,
            adam_step: 0,
            wall_seconds: 0.0,
        };
        Ok(Self {
            config: config.clone(),
            model,
            adam,
            state,
        })
    }

    pub(crate) fn save(&mut self, path: &Path, source: &dyn TransitionSource) -> anyhow::Result<()> {
        self.state.source = source.save_state()?;
        self.state.adam_step = self.adam.step;
        let mut ckpt = Checkpoint::default();
        ckpt.add_params("", &self.model.params)?;
        ckpt.add_flat("adam.m.", &self.model.params, &self.adam.m);
        ckpt.add_flat("adam.v.", &self.model.params, &self.adam.v);
        ckpt.blobs
            .push(("trainer.state".into(), postcard::to_stdvec(&self.state)?));
        let meta = &mut ckpt.metadata;
        meta.insert("format".into(), CHECKPOINT_FORMAT.into());
        meta.insert("config".into(), self.config.to_toml());
        meta.insert("iteration".into(), self.state.iteration.to_string());
        meta.insert("transitions".into(), self.state.transitions.to_string());
        meta.insert(
            "layout_hash".into(),
            format!("{:016x}", self.model.params.layout_hash()),
        );
        ckpt.save(path)?;
        Ok(())
    }

    pub(crate) fn load(
        path: &Path,
        config: &Config,
        source: &mut dyn TransitionSource,
    ) -> anyhow::Result<Self> {
        let ckpt = Checkpoint::load(path)?;
        let mut run = Self::fresh(config, source)?;
        ckpt.load_params("", &run.model.params)
            .map_err(anyhow::Error::msg)?;
        run.adam.m = ckpt
            .flat("adam.m.", &run.model.params)
            .map_err(anyhow::Error::msg)?;
        run.adam.v = ckpt
            .flat("adam.v.", &run.model.params)
            .map_err(anyhow::Error::msg)?;
        let blob = ckpt
            .blob("trainer.state")
            .context("the checkpoint has no trainer state")?;
        run.state = postcard::from_bytes(blob).context("the checkpoint's trainer state is unreadable")?;
        run.adam.step = run.state.adam_step;
        source.restore_state(&run.state.source)?;
        Ok(run)
    }
}

/// The latest checkpoint of a run directory.
pub fn latest_checkpoint(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints").join("latest.safetensors")
}

/// Where `path` is written before it is renamed into place, so that a
/// reader (or a resume after a crash) never sees half a file.
pub(crate) fn staging(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".tmp");
    PathBuf::from(name)
}

/// Replaces `to` with a copy of `from`, atomically.
pub(crate) fn copy_into_place(from: &Path, to: &Path) -> std::io::Result<()> {
    let tmp = staging(to);
    std::fs::copy(from, &tmp)?;
    std::fs::rename(&tmp, to)
}

/// The checkpoint a run directory keeps after iteration `iteration` (every
/// `run.checkpoint_every` iterations, and the last).
pub fn numbered_checkpoint(run_dir: &Path, iteration: usize) -> PathBuf {
    run_dir
        .join("checkpoints")
        .join(format!("iter-{iteration:05}.safetensors"))
}
