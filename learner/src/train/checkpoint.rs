//! A run's checkpoints: what a checkpoint holds (weights, Adam's moments,
//! the trainer's state), and where each lives in the run directory.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use model::checkpoint::{Checkpoint, EMA_PREFIX};
use model::config::Config;
use model::obs_norm::RunningStats;
use model::ActorCritic;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::ppo::adam::Adam;
use crate::ppo::rollout::RolloutBuffer;
use crate::source::{EpisodeRecord, TransitionSource};

/// Identifies the checkpoint format in its metadata.
pub const CHECKPOINT_FORMAT: &str = "fam-hgnn-checkpoint-v1";

/// The blob of the node features' running statistics.
const OBS_STATS_BLOB: &str = "obs_norm.stats";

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
    /// The weights' moving average (`ppo.ema_decay` above 0), flat in the
    /// parameters' order.
    pub(crate) ema: Option<Vec<f32>>,
    /// The node features' running statistics (`model.normalize_observations`).
    pub(crate) obs_stats: Option<RunningStats>,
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
        let ema = match config.ppo.ema_decay > 0.0 {
            true => Some(model.params.to_flat()?),
            false => None,
        };
        let obs_stats = config.model.normalize_observations.then(RunningStats::default);
        Ok(Self {
            config: config.clone(),
            model,
            adam,
            state,
            ema,
            obs_stats,
        })
    }

    /// Adds an iteration's node features to the running statistics and sets
    /// the model's normalisation from them, after the update that used the
    /// normalisation the rollout was collected with.
    pub(crate) fn update_obs_norm(&mut self, buffer: &RolloutBuffer) -> anyhow::Result<()> {
        if let Some(stats) = &mut self.obs_stats {
            let graphs = buffer
                .active_indices()
                .into_iter()
                .map(|i| (i, buffer.graph_nodes[i]));
            stats.add_graphs(&buffer.nodes, buffer.n_nodes, graphs);
            self.model.set_obs_norm(stats)?;
        }
        Ok(())
    }

    /// Moves the weights' average towards the weights, after an update.
    pub(crate) fn update_ema(&mut self) -> anyhow::Result<()> {
        if let Some(ema) = &mut self.ema {
            let decay = self.config.ppo.ema_decay;
            let weights = self.model.params.to_flat()?;
            for (e, w) in ema.iter_mut().zip(weights) {
                *e = decay * *e + (1.0 - decay) * w;
            }
        }
        Ok(())
    }

    /// Writes the run as it stands (with the source state last stored in
    /// `state.source`) to `path`; refuses non-finite weights, so that no
    /// checkpoint ever holds a diverged policy.
    pub(crate) fn save(&mut self, path: &Path) -> anyhow::Result<()> {
        self.model
            .params
            .check_finite()
            .context("refusing to save the weights")?;
        self.state.adam_step = self.adam.step;
        let mut ckpt = Checkpoint::default();
        ckpt.add_params("", &self.model.params)?;
        ckpt.add_flat("adam.m.", &self.model.params, &self.adam.m);
        ckpt.add_flat("adam.v.", &self.model.params, &self.adam.v);
        if let Some(ema) = &self.ema {
            ckpt.add_flat(EMA_PREFIX, &self.model.params, ema);
        }
        ckpt.blobs
            .push(("trainer.state".into(), postcard::to_stdvec(&self.state)?));
        if let Some(stats) = &self.obs_stats {
            ckpt.blobs
                .push((OBS_STATS_BLOB.into(), postcard::to_stdvec(stats)?));
        }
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

    /// The run a checkpoint holds, which must be of `config`: a checkpoint
    /// of another config is refused naming the first field that differs.
    pub(crate) fn load(
        path: &Path,
        ckpt: &Checkpoint,
        config: &Config,
        source: &mut dyn TransitionSource,
    ) -> anyhow::Result<Self> {
        let stored = ckpt
            .metadata
            .get("config")
            .with_context(|| format!("{} carries no run config", path.display()))?;
        let stored =
            Config::from_toml(stored).with_context(|| format!("the config inside {}", path.display()))?;
        if let Some(field) = stored.first_difference(config) {
            bail!(
                "{} was trained with another config than the run's: `{field}` differs",
                path.display()
            );
        }
        let mut run = Self::fresh(config, source)?;
        let tensors = |e: String| {
            anyhow::anyhow!(
                "{}: its tensors do not fit a {} model: {e}",
                path.display(),
                config.model.kind.name()
            )
        };
        ckpt.load_params("", &run.model.params).map_err(tensors)?;
        run.adam.m = ckpt.flat("adam.m.", &run.model.params).map_err(tensors)?;
        run.adam.v = ckpt.flat("adam.v.", &run.model.params).map_err(tensors)?;
        if run.ema.is_some() {
            run.ema = Some(ckpt.flat(EMA_PREFIX, &run.model.params).map_err(tensors)?);
        }
        let blob = ckpt
            .blob("trainer.state")
            .with_context(|| format!("{} has no trainer state", path.display()))?;
        run.state = postcard::from_bytes(blob)
            .with_context(|| format!("the trainer state in {} is unreadable", path.display()))?;
        run.adam.step = run.state.adam_step;
        if run.obs_stats.is_some() {
            let blob = ckpt
                .blob(OBS_STATS_BLOB)
                .with_context(|| format!("{} has no observation statistics", path.display()))?;
            run.obs_stats = Some(postcard::from_bytes(blob).with_context(|| {
                format!("the observation statistics in {} are unreadable", path.display())
            })?);
        }
        source.restore_state(&run.state.source)?;
        Ok(run)
    }
}

/// The checkpoint a resume starts from: `latest.safetensors`, or where that
/// is missing or unreadable (a disk that filled up, a file cut short), the
/// newest readable numbered checkpoint. `None` where the run has none yet.
pub(crate) fn newest_resumable(run_dir: &Path) -> anyhow::Result<Option<(PathBuf, Checkpoint)>> {
    let readable = |path: &Path| {
        Checkpoint::load(path)
            .ok()
            .filter(|c| c.blob("trainer.state").is_some())
    };
    let latest = latest_checkpoint(run_dir);
    if let Some(ckpt) = readable(&latest) {
        return Ok(Some((latest, ckpt)));
    }
    let mut numbered: Vec<(usize, PathBuf)> = match std::fs::read_dir(run_dir.join("checkpoints")) {
        Ok(entries) => entries
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                let k = name
                    .strip_prefix("iter-")?
                    .strip_suffix(".safetensors")?
                    .parse()
                    .ok()?;
                Some((k, e.path()))
            })
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(e).with_context(|| format!("cannot list {}", run_dir.display())),
    };
    numbered.sort_by_key(|n| std::cmp::Reverse(n.0));
    Ok(numbered
        .into_iter()
        .find_map(|(_, path)| readable(&path).map(|c| (path, c))))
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

/// Replaces `path` with `contents`, atomically: written under its staging
/// name, then renamed into place.
pub(crate) fn write_into_place(path: &Path, contents: impl AsRef<[u8]>) -> anyhow::Result<()> {
    let tmp = staging(path);
    std::fs::write(&tmp, contents).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))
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
