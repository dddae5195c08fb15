//! What the checkpoint diagnostics share: their arguments,
//! `CHECKPOINT [OBSTACLES] [EPISODES] [SEED]`, and the loaded checkpoint
//! with its config set to that many obstacles in every episode.

use std::path::PathBuf;

use actor::policy::network::NetworkPolicy;
use model::config::Config;

/// A checkpoint and the evaluation episodes to play it on.
pub struct Diagnosis {
    /// The checkpoint's path.
    pub path: PathBuf,
    /// Its policy.
    pub policy: NetworkPolicy,
    /// Its run config, at `obstacles` obstacles (no mixed counts).
    pub config: Config,
    /// Obstacles per episode (default 7).
    pub obstacles: usize,
    /// Episodes (default 100).
    pub episodes: usize,
    /// Evaluation seed, as `actor eval --seed` (default 0).
    pub seed: u64,
}

impl Diagnosis {
    /// From the command line.
    pub fn from_args() -> anyhow::Result<Self> {
        let mut args = std::env::args().skip(1);
        let path = PathBuf::from(args.next().expect("a checkpoint path"));
        let obstacles: usize = args.next().map_or(Ok(7), |s| s.parse())?;
        let episodes: usize = args.next().map_or(Ok(100), |s| s.parse())?;
        let seed: u64 = args.next().map_or(Ok(0), |s| s.parse())?;
        let (policy, mut config) = NetworkPolicy::load(&path)?;
        config.world.obstacles = obstacles;
        config.world.mixed_obstacles = Vec::new();
        Ok(Self {
            path,
            policy,
            config,
            obstacles,
            episodes,
            seed,
        })
    }
}
