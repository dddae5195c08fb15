//! Evaluation over obstacle counts: the size-transfer table of SPEC section 9.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use anyhow::Context;
use serde::Serialize;

use crate::policy::Policy;
use crate::world::fam::Fam;
use crate::world::observation::GraphObservation;
use crate::world::{EndCause, World};
use model::config::{Config, WorldConfig};
use model::seed;

/// How one episode ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeOutcome {
    /// Why it ended.
    pub cause: EndCause,
    /// Whether it ever collided.
    pub collided: bool,
    /// Undiscounted return.
    pub episode_return: f32,
    /// Steps taken.
    pub steps: u32,
}

impl EpisodeOutcome {
    /// The outcome of `world`'s episode, which ended on its last step for
    /// `cause` (`collided`: whether it ever collided).
    fn of_ended(world: &World, cause: EndCause, collided: bool) -> Self {
        Self {
            cause,
            collided,
            episode_return: world.episode_return(),
            steps: world.steps(),
        }
    }
}

/// One row of the size-transfer table: rates are fractions of the episodes.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct EvalRow {
    /// Obstacle count.
    pub obstacles: usize,
    /// Episodes run.
    pub episodes: usize,
    /// Reached without ever colliding.
    pub success_rate: f64,
    /// Reached the target.
    pub reached_rate: f64,
    /// Collided at least once.
    pub collision_rate: f64,
    /// Ended by the step limit.
    pub timeout_rate: f64,
    /// Left the map.
    pub out_of_map_rate: f64,
    /// Mean undiscounted return.
    pub mean_return: f64,
    /// The Wilson 95% interval of `success_rate`: how sure the rate is for
    /// this many episodes.
    #[serde(default)]
    pub success_ci: [f64; 2],
    /// Mean length of the successful episodes, steps (path efficiency);
    /// `None` where none succeeded.
    #[serde(default)]
    pub mean_steps_success: Option<f64>,
}

/// The Wilson score interval of `successes` in `n` trials at 95%: unlike the
/// normal approximation it stays inside `[0, 1]` and is sound at 0 and `n`.
pub fn wilson_interval(successes: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    const Z: f64 = 1.959_963_984_540_054;
    let (k, n) = (successes as f64, n as f64);
    let p = k / n;
    let denom = 1.0 + Z * Z / n;
    let centre = (p + Z * Z / (2.0 * n)) / denom;
    let half = Z * (p * (1.0 - p) / n + Z * Z / (4.0 * n * n)).sqrt() / denom;
    // At no success (or all) the bound is 0 (or 1) exactly; the formula
    // leaves a rounding error there, which would put the rate itself outside.
    let lo = if successes == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if successes as f64 == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    [lo, hi]
}

impl EvalRow {
    /// Summarises a set of outcomes.
    pub fn from_outcomes(obstacles: usize, outcomes: &[EpisodeOutcome]) -> Self {
        let n = outcomes.len().max(1) as f64;
        let rate = |f: &dyn Fn(&EpisodeOutcome) -> bool| outcomes.iter().filter(|o| f(o)).count() as f64 / n;
        let successful: Vec<f64> = outcomes
            .iter()
            .filter(|o| o.cause == EndCause::Reached && !o.collided)
            .map(|o| o.steps as f64)
            .collect();
        Self {
            success_ci: wilson_interval(successful.len(), outcomes.len()),
            mean_steps_success: (!successful.is_empty())
                .then(|| successful.iter().sum::<f64>() / successful.len() as f64),
            obstacles,
            episodes: outcomes.len(),
            success_rate: rate(&|o| o.cause == EndCause::Reached && !o.collided),
            reached_rate: rate(&|o| o.cause == EndCause::Reached),
            collision_rate: rate(&|o| o.collided),
            timeout_rate: rate(&|o| o.cause == EndCause::Timeout),
            out_of_map_rate: rate(&|o| o.cause == EndCause::OutOfMap),
            mean_return: outcomes.iter().map(|o| o.episode_return as f64).sum::<f64>() / n,
        }
    }
}

/// The seed of episode `episode` at `obstacles` obstacles of an evaluation
/// seeded with `base`.
pub fn episode_seed(base: u64, obstacles: usize, episode: usize) -> u64 {
    seed::derive(base, &[obstacles as u64, episode as u64])
}

/// Runs one episode of `world` from `seed` under `policy`, calling `on_step`
/// with the observation each action was taken in.
pub fn run_episode(
    world: &mut World,
    fam: &Fam,
    policy: &mut dyn Policy,
    seed: u64,
    mut on_step: impl FnMut(&World, &GraphObservation),
) -> anyhow::Result<EpisodeOutcome> {
    world.reset(seed);
    policy.begin_episode(seed);
    let mut obs = GraphObservation::default();
    loop {
        obs.observe(world, fam);
        on_step(world, &obs);
        let step = world.step(policy.act(&obs)?)?;
        if let Some(cause) = step.info.cause {
            return Ok(EpisodeOutcome::of_ended(world, cause, step.info.collided));
        }
    }
}

/// Evaluates `policy` for `episodes` episodes at each obstacle count,
/// calling `progress` after each episode.
///
/// The episodes run on `threads` threads, each with a [`Policy::fork`] of
/// its own, where the policy forks (else on this thread alone), and each
/// thread runs [`Policy::lockstep`] episodes side by side, a world each, their
/// actions from one call. An episode depends on its seed alone, so the rows
/// are the same for every thread count.
pub fn evaluate(
    config: &Config,
    policy: &mut dyn Policy,
    obstacle_counts: &[usize],
    episodes: usize,
    base_seed: u64,
    threads: usize,
    progress: impl Fn() + Sync,
) -> anyhow::Result<Vec<EvalRow>> {
    let fam = Fam::new(&config.fam);
    for &n in obstacle_counts {
        policy.check_obstacles(n)?;
    }
    let threads = threads.clamp(1, episodes.max(1));
    let mut forks = match threads {
        1 => None,
        _ => (0..threads).map(|_| policy.fork()).collect::<Option<Vec<_>>>(),
    };
    let mut rows = Vec::with_capacity(obstacle_counts.len());
    for &n in obstacle_counts {
        let queue = EpisodeQueue::new(config, &fam, n, episodes, base_seed);
        let parts = match forks.as_mut() {
            None => vec![queue.work(policy, &progress)],
            Some(forks) => std::thread::scope(|scope| {
                let workers: Vec<_> = forks
                    .iter_mut()
                    .map(|fork| scope.spawn(|| queue.work(fork.as_mut(), &progress)))
                    .collect();
                workers
                    .into_iter()
                    .map(|w| w.join().expect("an evaluation thread panicked"))
                    .collect()
            }),
        };
        rows.push(EvalRow::from_outcomes(n, &in_episode_order(parts)?));
    }
    Ok(rows)
}

/// The episodes of one obstacle count, handed out by index to whichever
/// worker asks next, so that a slow episode never idles the other threads.
struct EpisodeQueue<'a> {
    config: &'a Config,
    fam: &'a Fam,
    obstacles: usize,
    episodes: usize,
    base_seed: u64,
    next: AtomicUsize,
    /// Set by the first worker that fails, so that the others stop early.
    failed: AtomicBool,
}

impl<'a> EpisodeQueue<'a> {
    fn new(config: &'a Config, fam: &'a Fam, obstacles: usize, episodes: usize, base_seed: u64) -> Self {
        Self {
            config,
            fam,
            obstacles,
            episodes,
            base_seed,
            next: AtomicUsize::new(0),
            failed: AtomicBool::new(false),
        }
    }

    /// The next episode's index, or `None` when none is left (or a worker failed).
    fn take(&self) -> Option<usize> {
        let e = self.next.fetch_add(1, Ordering::Relaxed);
        (e < self.episodes && !self.failed.load(Ordering::Relaxed)).then_some(e)
    }

    /// Runs episodes under `policy` until none is left, [`Policy::lockstep`]
    /// of them side by side, each in a world of its own, their actions from
    /// one call; returns each with its index. Every episode steps as
    /// [`run_episode`] would step it alone.
    fn work(
        &self,
        policy: &mut dyn Policy,
        progress: &(impl Fn() + Sync),
    ) -> anyhow::Result<Vec<(usize, EpisodeOutcome)>> {
        let result = self.work_in_lockstep(policy, progress);
        if result.is_err() {
            self.failed.store(true, Ordering::Relaxed);
        }
        result
    }

    fn work_in_lockstep(
        &self,
        policy: &mut dyn Policy,
        progress: &(impl Fn() + Sync),
    ) -> anyhow::Result<Vec<(usize, EpisodeOutcome)>> {
        let world_config = WorldConfig {
            obstacles: self.obstacles,
            ..self.config.world.clone()
        };
        /// One slot's episode in progress.
        struct Running {
            episode: usize,
            world: World,
            obs: GraphObservation,
        }
        let mut slots: Vec<Option<Running>> = Vec::new();
        let mut idle_worlds = Vec::new();
        for _ in 0..policy.lockstep().max(1) {
            idle_worlds.push(World::new(&world_config, &self.config.reward)?);
            slots.push(None);
        }
        let mut done = Vec::new();
        loop {
            // Every empty slot starts the next episode, while any is left.
            for (k, slot) in slots.iter_mut().enumerate().filter(|(_, s)| s.is_none()) {
                let Some(e) = self.take() else { break };
                let mut world = idle_worlds.pop().expect("a world for every empty slot");
                let seed = episode_seed(self.base_seed, self.obstacles, e);
                world.reset(seed);
                policy.begin_episode_in(k, seed);
                let mut obs = GraphObservation::default();
                obs.observe(&world, self.fam);
                *slot = Some(Running {
                    episode: e,
                    world,
                    obs,
                });
            }
            let running: Vec<(usize, &GraphObservation)> = slots
                .iter()
                .enumerate()
                .filter_map(|(k, s)| s.as_ref().map(|r| (k, &r.obs)))
                .collect();
            if running.is_empty() {
                return Ok(done);
            }
            let stepped: Vec<usize> = running.iter().map(|&(k, _)| k).collect();
            let actions = policy.act_slots(&running).with_context(|| {
                let episodes: Vec<usize> = stepped
                    .iter()
                    .filter_map(|&k| slots[k].as_ref().map(|r| r.episode))
                    .collect();
                format!("episodes {episodes:?}")
            })?;
            for (k, action) in stepped.into_iter().zip(actions) {
                let r = slots[k].as_mut().expect("a running slot");
                let step = r
                    .world
                    .step(action)
                    .with_context(|| format!("episode {}", r.episode))?;
                match step.info.cause {
                    None => r.obs.observe(&r.world, self.fam),
                    Some(cause) => {
                        let r = slots[k].take().expect("a running slot");
                        done.push((
                            r.episode,
                            EpisodeOutcome::of_ended(&r.world, cause, step.info.collided),
                        ));
                        idle_worlds.push(r.world);
                        progress();
                    }
                }
            }
        }
    }
}

/// The workers' outcomes merged back into episode order, or the first
/// worker's error.
fn in_episode_order(
    parts: Vec<anyhow::Result<Vec<(usize, EpisodeOutcome)>>>,
) -> anyhow::Result<Vec<EpisodeOutcome>> {
    let mut outcomes = Vec::new();
    for part in parts {
        outcomes.extend(part?);
    }
    outcomes.sort_by_key(|(e, _)| *e);
    Ok(outcomes.into_iter().map(|(_, o)| o).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::apf::Apf;
    use crate::policy::network::{ActionMode, NetworkPolicy};

    #[test]
    fn the_wilson_interval_matches_hand_values() {
        // (p + z^2/2n -/+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), z = 1.959964.
        let close = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9;
        assert!(close(
            wilson_interval(90, 100),
            [0.825_634_338_495_086_5, 0.944_770_862_939_324_9]
        ));
        assert!(close(
            wilson_interval(500, 1000),
            [0.469_069_600_368_104_2, 0.530_930_399_631_895_8]
        ));
        assert!(close(wilson_interval(0, 10), [0.0, 0.277_532_799_862_889_2]));
        assert!(close(wilson_interval(10, 10), [0.722_467_200_137_110_7, 1.0]));
        assert_eq!(wilson_interval(0, 0), [0.0, 1.0]);
        // Exactly, not within rounding: a rate of 0 (or 1) lies inside its interval.
        assert_eq!(wilson_interval(0, 500)[0], 0.0);
        assert_eq!(wilson_interval(500, 500)[1], 1.0);
    }

    #[test]
    fn the_end_rates_partition_the_episodes() {
        let c = Config::default();
        let mut apf = Apf::new(&c.apf, &c.world);
        let rows = evaluate(&c, &mut apf, &[3, 9], 10, 11, 1, || {}).unwrap();
        for r in &rows {
            assert_eq!(r.episodes, 10);
            assert!((r.reached_rate + r.timeout_rate + r.out_of_map_rate - 1.0).abs() < 1e-12);
            assert!(r.success_rate <= r.reached_rate);
            assert!(r.success_rate + r.collision_rate >= r.reached_rate - 1e-12);
        }
        assert_eq!(rows, evaluate(&c, &mut apf, &[3, 9], 10, 11, 1, || {}).unwrap());
    }

    #[test]
    fn every_thread_count_gives_the_same_rows() {
        let c = Config::default();
        let mut apf = Apf::new(&c.apf, &c.world);
        let one = evaluate(&c, &mut apf, &[3, 9], 7, 5, 1, || {}).unwrap();
        assert_eq!(one, evaluate(&c, &mut apf, &[3, 9], 7, 5, 3, || {}).unwrap());
        // A sampling network: its noise follows the episode, not the thread.
        let model = model::ActorCritic::new(&c.model).unwrap();
        let mut net = NetworkPolicy::from_model(model, "untrained".into()).with_mode(ActionMode::Sample);
        let one = evaluate(&c, &mut net, &[5], 6, 2, 1, || {}).unwrap();
        let steps = std::sync::atomic::AtomicUsize::new(0);
        let four = evaluate(&c, &mut net, &[5], 6, 2, 4, || {
            steps.fetch_add(1, Ordering::Relaxed);
        })
        .unwrap();
        assert_eq!(one, four);
        assert_eq!(steps.into_inner(), 6, "progress once an episode");
    }

    #[test]
    fn a_network_plays_each_episode_as_it_does_alone() {
        let mut c = Config::default();
        c.world.max_steps = 1500;
        c.model.init_seed = 9;
        let model = model::ActorCritic::new(&c.model).unwrap();
        // Weights off their initial values, so that episodes end at different steps.
        let flat: Vec<f32> = model.params.to_flat().unwrap().iter().map(|w| 3.0 * w).collect();
        model.params.set_flat(&flat).unwrap();
        let fam = Fam::new(&c.fam);
        for mode in [ActionMode::Mean, ActionMode::Sample] {
            let mut net = NetworkPolicy::from_model(model.clone(), "net".into()).with_mode(mode);
            assert!(net.lockstep() > 1, "the network batches its episodes");
            let (n, episodes) = (4, 11);
            let mut alone = NetworkPolicy::from_model(model.clone(), "net".into()).with_mode(mode);
            let wc = WorldConfig {
                obstacles: n,
                ..c.world.clone()
            };
            let mut world = World::new(&wc, &c.reward).unwrap();
            let one_at_a_time: Vec<EpisodeOutcome> = (0..episodes)
                .map(|e| run_episode(&mut world, &fam, &mut alone, episode_seed(3, n, e), |_, _| {}).unwrap())
                .collect();
            let lengths: std::collections::HashSet<_> = one_at_a_time.iter().map(|o| o.steps).collect();
            // Episodes that end at different steps: slots refill out of step.
            assert!(
                lengths.len() > 1,
                "{mode:?}: episodes of several lengths, {lengths:?}"
            );
            let rows = evaluate(&c, &mut net, &[n], episodes, 3, 1, || {}).unwrap();
            assert_eq!(rows[0], EvalRow::from_outcomes(n, &one_at_a_time), "{mode:?}");
        }
    }

    #[test]
    fn outcomes_summarise_by_cause() {
        let o = |cause, collided, ret| EpisodeOutcome {
            cause,
            collided,
            episode_return: ret,
            steps: 1,
        };
        let row = EvalRow::from_outcomes(
            5,
            &[
                o(EndCause::Reached, false, 60.0),
                o(EndCause::Reached, true, 40.0),
                o(EndCause::Timeout, true, -5.0),
                o(EndCause::OutOfMap, false, -15.0),
            ],
        );
        assert_eq!(row.success_rate, 0.25);
        assert_eq!(row.reached_rate, 0.5);
        assert_eq!(row.collision_rate, 0.5);
        assert_eq!(row.timeout_rate, 0.25);
        assert_eq!(row.out_of_map_rate, 0.25);
        assert_eq!(row.mean_return, 20.0);
    }
}
