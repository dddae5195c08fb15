//! Acting in a group of environments with a policy network: the rollout
//! step shared by the learner's in-process source and the actor process, so
//! that both make the very same transitions from the same seed.
//!
//! Each step: one batched forward pass over the group's current graphs,
//! then, environment by environment, a Gaussian sample (noise from the
//! group's RNG, in environment order; drawn afresh every step unless
//! `ppo.noise_repeat` holds it), the world step, and on a time-limit
//! truncation the value of the final observation.

use anyhow::Context;
use model::{gaussian_sample, ActorCritic, GraphBatch};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use shm_types::NODE_FEATURES;

use crate::world::fam::Fam;
use crate::world::observation::GraphObservation;
use crate::world::{EndCause, World, WorldState};
use model::config::Config;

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

/// What one environment did in one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepRecord {
    /// The unclipped action sampled.
    pub action: [f32; 2],
    /// Its log-probability.
    pub log_prob: f32,
    /// The value of the observation the action was taken in.
    pub value: f32,
    /// The reward.
    pub reward: f32,
    /// The episode ended by termination.
    pub terminated: bool,
    /// The episode ended by the time limit.
    pub truncated: bool,
    /// The robot is in some obstacle's collision range after the step.
    pub collided_now: bool,
    /// On a truncation, the value of the final observation; else zero.
    pub truncation_value: f32,
    /// The episode that ended here, if one did.
    pub episode: Option<(EpisodeRecord, EndCause)>,
}

/// Where a collector's transitions go.
pub trait TransitionSink {
    /// Environment `env` (index within the group) took `step` in `obs`.
    fn record(&mut self, env: usize, obs: &GraphObservation, step: &StepRecord) -> anyhow::Result<()>;
}

struct Env {
    world: World,
    obs: GraphObservation,
    global_index: usize,
    episodes: u64,
    noise: HeldNoise,
}

/// The standard-normal noise of an environment's actions and the steps it
/// has been used for (`ppo.noise_repeat`: drawn again once that many).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
struct HeldNoise {
    noise: [f32; 2],
    used: u32,
}

impl HeldNoise {
    /// The noise of the next step: a fresh draw from `rng` when the last
    /// one has been held `repeat` steps (or none is held yet).
    fn next(&mut self, repeat: u32, rng: &mut Pcg64Mcg) -> [f32; 2] {
        if self.used == 0 || self.used >= repeat {
            self.noise = [StandardNormal.sample(&mut *rng), StandardNormal.sample(&mut *rng)];
            self.used = 0;
        }
        self.used += 1;
        self.noise
    }
}

/// The saved state of a [`Collector`]: worlds mid-episode and the RNG.
#[derive(Serialize, Deserialize)]
struct CollectorState {
    worlds: Vec<WorldState>,
    episodes: Vec<u64>,
    noise: Vec<HeldNoise>,
    rng: Pcg64Mcg,
}

/// A group of environments acting under one policy.
pub struct Collector {
    envs: Vec<Env>,
    world_cfg: model::config::WorldConfig,
    fam: Fam,
    rng: Pcg64Mcg,
    noise_repeat: u32,
    seed: u64,
    nodes: Vec<f32>,
    attention: Vec<f32>,
}

/// Seed of episode `episode` of environment `env` (its index in the run) in a run seeded `seed`.
pub fn env_episode_seed(seed: u64, env: usize, episode: u64) -> u64 {
    model::seed::derive(seed, &[0xE0, env as u64, episode])
}

/// Actor `k`'s share when `total` environments are split over `actors`: a
/// contiguous block each, the first `total % actors` actors one more.
pub fn env_share(total: usize, actors: usize, k: usize) -> std::ops::Range<usize> {
    let (base, extra) = (total / actors, total % actors);
    let start = k * base + k.min(extra);
    start..start + base + usize::from(k < extra)
}

impl Collector {
    /// The environments `envs` of the run (global indices), each at the start
    /// of its first episode; `stream` names the group's sampling RNG.
    pub fn new(config: &Config, envs: std::ops::Range<usize>, stream: u64) -> anyhow::Result<Self> {
        let fam = Fam::new(&config.fam);
        let seed = config.run.seed;
        let mut group = Vec::new();
        for e in envs {
            let mut world = World::new(&config.world, &config.reward)?;
            start_episode(&mut world, &config.world, env_episode_seed(seed, e, 0))?;
            let mut obs = GraphObservation::default();
            obs.observe(&world, &fam);
            group.push(Env {
                world,
                obs,
                global_index: e,
                episodes: 0,
                noise: HeldNoise::default(),
            });
        }
        Ok(Self {
            envs: group,
            world_cfg: config.world.clone(),
            fam,
            rng: Pcg64Mcg::seed_from_u64(model::seed::derive(seed, &[0xA0, stream])),
            noise_repeat: u32::try_from(config.ppo.noise_repeat).context("ppo.noise_repeat is too large")?,
            seed,
            nodes: Vec::new(),
            attention: Vec::new(),
        })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether the group is empty.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Global index of environment `env` of the group.
    pub fn global_index(&self, env: usize) -> usize {
        self.envs[env].global_index
    }

    /// The current graphs of the environments `members` (all of one size), as one batch.
    fn batch_of(&mut self, members: &[usize]) -> anyhow::Result<GraphBatch> {
        let n = self.envs[members[0]].obs.n_nodes();
        let (nf, na) = (n * NODE_FEATURES, n * n);
        self.nodes.resize(members.len() * nf, 0.0);
        self.attention.resize(members.len() * na, 0.0);
        for (k, &e) in members.iter().enumerate() {
            self.envs[e].obs.write_compact(
                &mut self.nodes[k * nf..(k + 1) * nf],
                &mut self.attention[k * na..(k + 1) * na],
            );
        }
        Ok(GraphBatch::from_slices(&self.nodes, &self.attention, n)?)
    }

    /// The policy's means and values for every environment's current graph:
    /// one batched forward pass per graph size (one in all, unless the
    /// obstacle count is mixed).
    fn act_all(&mut self, policy: &ActorCritic) -> anyhow::Result<(Vec<[f32; 2]>, Vec<f32>)> {
        let mut sizes: Vec<usize> = self.envs.iter().map(|e| e.obs.n_nodes()).collect();
        sizes.sort_unstable();
        sizes.dedup();
        if sizes.len() == 1 {
            let all: Vec<usize> = (0..self.envs.len()).collect();
            return Ok(policy.act(&self.batch_of(&all)?)?);
        }
        let (mut means, mut values) = (vec![[0.0; 2]; self.envs.len()], vec![0.0; self.envs.len()]);
        for n in sizes {
            let members: Vec<usize> = (0..self.envs.len())
                .filter(|&e| self.envs[e].obs.n_nodes() == n)
                .collect();
            let (m, v) = policy.act(&self.batch_of(&members)?)?;
            for (k, &e) in members.iter().enumerate() {
                means[e] = m[k];
                values[e] = v[k];
            }
        }
        Ok((means, values))
    }

    /// One step of every environment under `policy`, each reported to `sink`.
    pub fn step(&mut self, policy: &ActorCritic, sink: &mut dyn TransitionSink) -> anyhow::Result<()> {
        let log_std = policy.log_std_values()?;
        let log_std = [log_std[0], log_std[1]];
        let squash = policy.config().squash;
        let (means, values) = self.act_all(policy)?;
        for (e, env) in self.envs.iter_mut().enumerate() {
            let noise = env.noise.next(self.noise_repeat, &mut self.rng);
            let (action, log_prob) = gaussian_sample(means[e], log_std, noise, squash);
            let before = env.obs.clone();
            let step = env
                .world
                .step(squash.apply(action))
                .with_context(|| format!("environment {}", env.global_index))?;
            env.obs.observe(&env.world, &self.fam);
            let truncation_value = if step.truncated {
                policy.act(&single(&env.obs)?)?.1[0]
            } else {
                0.0
            };
            let episode = step.info.cause.map(|cause| {
                let record = EpisodeRecord {
                    episode_return: env.world.episode_return(),
                    success: step.info.success,
                    length: env.world.steps(),
                };
                (record, cause)
            });
            let record = StepRecord {
                action,
                log_prob,
                value: values[e],
                reward: step.reward,
                terminated: step.terminated,
                truncated: step.truncated,
                collided_now: step.info.collided_now,
                truncation_value,
                episode,
            };
            sink.record(e, &before, &record)?;
            if episode.is_some() {
                env.episodes += 1;
                let seed = env_episode_seed(self.seed, env.global_index, env.episodes);
                start_episode(&mut env.world, &self.world_cfg, seed)?;
                env.obs.observe(&env.world, &self.fam);
                env.noise = HeldNoise::default();
            }
        }
        Ok(())
    }

    /// The values of every environment's current observation (the GAE
    /// bootstrap at the end of a segment).
    pub fn values(&mut self, policy: &ActorCritic) -> anyhow::Result<Vec<f32>> {
        Ok(self.act_all(policy)?.1)
    }

    /// The group's state, for a checkpoint.
    pub fn save_state(&self) -> anyhow::Result<Vec<u8>> {
        let state = CollectorState {
            worlds: self.envs.iter().map(|e| e.world.state()).collect(),
            episodes: self.envs.iter().map(|e| e.episodes).collect(),
            noise: self.envs.iter().map(|e| e.noise).collect(),
            rng: self.rng.clone(),
        };
        Ok(postcard::to_stdvec(&state)?)
    }

    /// Continues from a saved state.
    pub fn restore_state(&mut self, bytes: &[u8]) -> anyhow::Result<()> {
        let state: CollectorState =
            postcard::from_bytes(bytes).context("the saved environment state is unreadable")?;
        anyhow::ensure!(
            state.worlds.len() == self.envs.len(),
            "the saved state holds {} environments, the config asks for {}",
            state.worlds.len(),
            self.envs.len()
        );
        for (((env, world), episodes), noise) in self
            .envs
            .iter_mut()
            .zip(&state.worlds)
            .zip(&state.episodes)
            .zip(&state.noise)
        {
            env.world.restore(world)?;
            env.episodes = *episodes;
            env.noise = *noise;
            env.obs.observe(&env.world, &self.fam);
        }
        self.rng = state.rng;
        Ok(())
    }
}

/// Resets `world` for the episode seeded `seed`, first drawing its obstacle
/// count when the run mixes counts.
fn start_episode(world: &mut World, cfg: &model::config::WorldConfig, seed: u64) -> anyhow::Result<()> {
    if !cfg.mixed_obstacles.is_empty() {
        world.set_obstacle_count(cfg.obstacles_of_episode(seed))?;
    }
    world.reset(seed);
    Ok(())
}

fn single(obs: &GraphObservation) -> anyhow::Result<GraphBatch> {
    let n = obs.n_nodes();
    let (mut nodes, mut att) = (vec![0.0; n * NODE_FEATURES], vec![0.0; n * n]);
    obs.write_compact(&mut nodes, &mut att);
    Ok(GraphBatch::from_vecs(nodes, att, n)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_cover_every_environment_once() {
        for total in 1..12 {
            for actors in 1..=total {
                let mut next = 0;
                for k in 0..actors {
                    let r = env_share(total, actors, k);
                    assert_eq!(r.start, next);
                    assert!(!r.is_empty());
                    next = r.end;
                }
                assert_eq!(next, total);
            }
        }
        assert_eq!(env_share(4, 2, 1), 2..4);
    }

    /// Log-probs of one environment's steps, in order.
    struct LogProbs(Vec<f32>);

    impl TransitionSink for LogProbs {
        fn record(&mut self, _env: usize, _obs: &GraphObservation, step: &StepRecord) -> anyhow::Result<()> {
            self.0.push(step.log_prob);
            Ok(())
        }
    }

    /// The log-probs of `steps` steps of one environment whose episodes last 4 steps.
    fn log_probs(noise_repeat: usize, steps: usize) -> Vec<f32> {
        let mut config = Config::default();
        config.world.max_steps = 4;
        config.ppo.noise_repeat = noise_repeat;
        config.validate().unwrap();
        let policy = ActorCritic::new(&config.model).unwrap();
        let mut collector = Collector::new(&config, 0..1, 0).unwrap();
        let mut sink = LogProbs(Vec::new());
        for _ in 0..steps {
            collector.step(&policy, &mut sink).unwrap();
        }
        sink.0
    }

    #[test]
    fn held_noise_repeats_within_its_steps_and_is_drawn_afresh_in_a_new_episode() {
        // The log-prob of a state-independent Gaussian depends on the noise
        // alone: equal log-probs are one noise draw held.
        let fresh = log_probs(1, 8);
        for k in 1..8 {
            assert_ne!(fresh[k], fresh[k - 1], "step {k} drew afresh");
        }
        let held = log_probs(3, 8);
        assert_eq!(held[0], fresh[0], "the first draw is the same");
        assert_eq!(held[1], held[0]);
        assert_eq!(held[2], held[0]);
        assert_ne!(held[3], held[2], "drawn again after 3 steps");
        // Steps 0-3 are the first episode (truncated after 4 steps).
        assert_ne!(held[4], held[3], "a new episode draws afresh");
        assert_eq!(held[5], held[4]);
        assert_eq!(held[6], held[4]);
        assert_ne!(held[7], held[6]);
    }
}
