//! Where transitions come from. PPO asks a [`TransitionSource`] for one
//! iteration of on-policy transitions and knows nothing of how they were
//! made: stepped here ([`LocalSource`]) or gathered from actor processes.

use std::time::Instant;

use actor::config::Config;
use actor::fam::Fam;
use actor::observation::GraphObservation;
use actor::world::{EndCause, World, WorldState};
use anyhow::Context;
use model::{gaussian_sample, ActorCritic, GraphBatch};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use shm_types::NODE_FEATURES;

use crate::rollout::RolloutBuffer;

/// How one episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Undiscounted return.
    pub episode_return: f32,
    /// Reached without a collision.
    pub success: bool,
    /// Steps.
    pub length: u32,
}

/// What a collection reports besides the transitions.
#[derive(Debug, Clone, Default)]
pub struct Collected {
    /// Episodes that ended during the collection, in order.
    pub episodes: Vec<EpisodeRecord>,
    /// Seconds it took.
    pub seconds: f64,
    /// Chunks dropped for being of an old policy version (transports only).
    pub stale_dropped: usize,
}

/// A source of on-policy transitions.
pub trait TransitionSource {
    /// Fills `buffer` with one iteration of transitions collected with `policy`
    /// (whose parameters are at version `version`).
    fn collect(
        &mut self,
        policy: &ActorCritic,
        version: u64,
        buffer: &mut RolloutBuffer,
    ) -> anyhow::Result<Collected>;

    /// The source's state, for a checkpoint (empty where a source keeps none).
    fn save_state(&self) -> anyhow::Result<Vec<u8>>;

    /// Continues from a saved state.
    fn restore_state(&mut self, state: &[u8]) -> anyhow::Result<()>;
}

/// One environment of the local source.
struct Env {
    world: World,
    obs: GraphObservation,
    episodes: u64,
}

/// The saved state of a [`LocalSource`].
#[derive(Serialize, Deserialize)]
struct LocalState {
    worlds: Vec<WorldState>,
    episodes: Vec<u64>,
    rng: Pcg64Mcg,
}

/// Steps `ppo.n_envs` worlds in this process, acting with a batched forward pass.
pub struct LocalSource {
    envs: Vec<Env>,
    fam: Fam,
    rng: Pcg64Mcg,
    seed: u64,
    n_steps: usize,
    nodes: Vec<f32>,
    attention: Vec<f32>,
}

/// Seed of episode `episode` of environment `env` in a run seeded `seed`.
pub fn env_episode_seed(seed: u64, env: usize, episode: u64) -> u64 {
    actor::seed::derive(seed, &[0xE0, env as u64, episode])
}

impl LocalSource {
    /// The environments of `config`, each at the start of its first episode.
    pub fn new(config: &Config) -> anyhow::Result<Self> {
        let fam = Fam::new(&config.fam);
        let seed = config.run.seed;
        let mut envs = Vec::new();
        for e in 0..config.ppo.n_envs {
            let mut world = World::new(&config.world, &config.reward)?;
            world.reset(env_episode_seed(seed, e, 0));
            let mut obs = GraphObservation::default();
            obs.observe(&world, &fam);
            envs.push(Env {
                world,
                obs,
                episodes: 0,
            });
        }
        Ok(Self {
            envs,
            fam,
            rng: Pcg64Mcg::seed_from_u64(actor::seed::derive(seed, &[0xA0])),
            seed,
            n_steps: config.ppo.n_steps,
            nodes: Vec::new(),
            attention: Vec::new(),
        })
    }

    fn batch_of_current(&mut self) -> anyhow::Result<GraphBatch> {
        let n = self.envs[0].obs.n_nodes();
        self.nodes.resize(self.envs.len() * n * NODE_FEATURES, 0.0);
        self.attention.resize(self.envs.len() * n * n, 0.0);
        for (k, env) in self.envs.iter().enumerate() {
            env.obs.write_compact(
                &mut self.nodes[k * n * NODE_FEATURES..(k + 1) * n * NODE_FEATURES],
                &mut self.attention[k * n * n..(k + 1) * n * n],
            );
        }
        Ok(GraphBatch::from_slices(&self.nodes, &self.attention, n)?)
    }
}

fn single(obs: &GraphObservation) -> anyhow::Result<GraphBatch> {
    let n = obs.n_nodes();
    let (mut nodes, mut att) = (vec![0.0; n * NODE_FEATURES], vec![0.0; n * n]);
    obs.write_compact(&mut nodes, &mut att);
    Ok(GraphBatch::from_slices(&nodes, &att, n)?)
}

impl TransitionSource for LocalSource {
    fn collect(
        &mut self,
        policy: &ActorCritic,
        _version: u64,
        buffer: &mut RolloutBuffer,
    ) -> anyhow::Result<Collected> {
        let start = Instant::now();
        anyhow::ensure!(
            buffer.n_envs == self.envs.len() && buffer.n_steps == self.n_steps,
            "the rollout buffer is shaped for {} x {} transitions, the source makes {} x {}",
            buffer.n_envs,
            buffer.n_steps,
            self.envs.len(),
            self.n_steps
        );
        let log_std: Vec<f32> = policy.log_std_values()?;
        let log_std = [log_std[0], log_std[1]];
        let mut episodes = Vec::new();
        for t in 0..self.n_steps {
            let (means, values) = policy.act(&self.batch_of_current()?)?;
            for (e, env) in self.envs.iter_mut().enumerate() {
                let noise = [
                    StandardNormal.sample(&mut self.rng),
                    StandardNormal.sample(&mut self.rng),
                ];
                let (action, log_prob) = gaussian_sample(means[e], log_std, noise);
                let i = buffer.index(e, t);
                buffer.record_action(i, &env.obs, action, log_prob, values[e]);
                let step = env.world.step(action);
                env.obs.observe(&env.world, &self.fam);
                let truncation_value = if step.truncated {
                    policy.act(&single(&env.obs)?)?.1[0]
                } else {
                    0.0
                };
                buffer.record_outcome(
                    i,
                    step.reward,
                    step.terminated || step.truncated,
                    truncation_value,
                );
                if let Some(cause) = step.info.cause {
                    episodes.push(EpisodeRecord {
                        episode_return: env.world.episode_return(),
                        success: cause == EndCause::Reached && !step.info.collided,
                        length: env.world.steps(),
                    });
                    env.episodes += 1;
                    env.world.reset(env_episode_seed(self.seed, e, env.episodes));
                    env.obs.observe(&env.world, &self.fam);
                }
            }
        }
        buffer.next_values = policy.act(&self.batch_of_current()?)?.1;
        Ok(Collected {
            episodes,
            seconds: start.elapsed().as_secs_f64(),
            stale_dropped: 0,
        })
    }

    fn save_state(&self) -> anyhow::Result<Vec<u8>> {
        let state = LocalState {
            worlds: self.envs.iter().map(|e| e.world.state()).collect(),
            episodes: self.envs.iter().map(|e| e.episodes).collect(),
            rng: self.rng.clone(),
        };
        Ok(postcard::to_stdvec(&state)?)
    }

    fn restore_state(&mut self, bytes: &[u8]) -> anyhow::Result<()> {
        let state: LocalState =
            postcard::from_bytes(bytes).context("the checkpoint's source state is unreadable")?;
        anyhow::ensure!(
            state.worlds.len() == self.envs.len(),
            "the checkpoint holds {} environments, the config asks for {}",
            state.worlds.len(),
            self.envs.len()
        );
        for ((env, world), episodes) in self.envs.iter_mut().zip(&state.worlds).zip(&state.episodes) {
            env.world.restore(world)?;
            env.episodes = *episodes;
            env.obs.observe(&env.world, &self.fam);
        }
        self.rng = state.rng;
        Ok(())
    }
}
