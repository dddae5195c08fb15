//! The learner's side of remote actors (feature `zenoh`): a
//! [`TransitionSource`] that takes chunks from actors on other hosts over
//! Zenoh, and from this host's iceoryx2 actors at the same time.
//!
//! Actor ids `0..local` are the local processes ([`ShmSource`]), ids
//! `local..local + remote` the remote slots, handed out by the join
//! queryable (see `actor::remote`). Every chunk, whichever way it came, goes
//! into one [`Gather`], so PPO sees one stream of on-policy transitions. A
//! remote actor whose liveliness token is gone (process killed, link cut:
//! within the session lease) is given up after `absent_after`, and stays
//! given up without waiting in later iterations until its token returns.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use actor::collector::env_share;
use actor::process::transport::WAIT_SLICE;
use actor::process::zenoh::{key, open_session, zenoh_error, JoinReply, LinkSecurity, Unheard, JOIN_KEY};
use anyhow::{bail, Context};
use crossbeam_channel::Receiver;
use model::config::Config;
use model::ActorCritic;
use shm_types::{TrajectoryChunk, WeightsMessage, LAYOUT_VERSION};
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::Wait;

use crate::ppo::rollout::RolloutBuffer;
use crate::source::gather::{ChunkRules, EpisodeTracker, Gather, Presence, Verdict};
use crate::source::shm::ShmSource;
use crate::source::{Collected, TransitionSource};
use crate::train::stop::{self, Interrupted};

/// How long a slot handed to a joining actor stays reserved for it before
/// its liveliness token shows.
const SLOT_RESERVATION: Duration = Duration::from_secs(10);

/// How long the learner stays at the end of a run for its remote actors to
/// read that it finished and leave.
const FINISH_LINGER: Duration = Duration::from_secs(10);

/// How long it stays at least: an actor that missed the put asks the
/// queryable once a second while it waits for weights.
const FINISH_QUERY_WINDOW: Duration = Duration::from_millis(1500);

/// The remote slots: which have a live token, which were just handed out.
#[derive(Debug)]
struct Slots {
    alive: Vec<bool>,
    handed_out: Vec<Option<Instant>>,
}

/// Local (iceoryx2) and remote (Zenoh) actors of one run.
pub struct ZenohSource {
    local: Option<ShmSource>,
    run: String,
    local_actors: usize,
    remote_actors: usize,
    n_envs: usize,
    n_steps: usize,
    rules: ChunkRules,
    absent_after: Duration,
    slots: Arc<Mutex<Slots>>,
    presence: Vec<Presence>,
    chunks: Receiver<Box<TrajectoryChunk>>,
    latest_weights: Arc<Mutex<Vec<u8>>>,
    weights: zenoh::pubsub::Publisher<'static>,
    unheard: zenoh::pubsub::Publisher<'static>,
    episodes: EpisodeTracker,
    // Declarations live as long as the source, and go before the session
    // (fields drop in order).
    _declarations: (
        zenoh::pubsub::Subscriber<()>,
        zenoh::pubsub::Subscriber<()>,
        zenoh::query::Queryable<()>,
        zenoh::query::Queryable<()>,
        zenoh::liveliness::LivelinessToken,
    ),
    _session: zenoh::Session,
}

impl ZenohSource {
    /// Listens on `listen` (secured by `security`) for `remote` actors of run `run`, beside
    /// `local_actors` iceoryx2 actors (started with `--actors` of the
    /// total), and waits up to `join_wait` for every remote slot to be taken.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        config: &Config,
        run: &str,
        local_actors: usize,
        remote: usize,
        listen: &str,
        security: &LinkSecurity,
        absent_after: Duration,
        join_wait: Duration,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(remote >= 1, "--listen needs --remote-actors of 1 or more");
        let actors = local_actors + remote;
        anyhow::ensure!(
            actors <= config.ppo.n_envs,
            "{actors} actors ({local_actors} local, {remote} remote) for {} environments (ppo.n_envs): \
             each actor needs one at least",
            config.ppo.n_envs
        );
        let local = match local_actors {
            0 => None,
            _ => Some(ShmSource::new(config, run, actors, absent_after)?),
        };
        if *security == LinkSecurity::Insecure {
            actor::say!(
                "learner: WARNING: {listen} is plain TCP (--insecure): anyone who reaches the port can join the run, \
                 receive its config and weights, and send it chunks"
            );
        }
        let session =
            open_session(Some(listen), None, security).with_context(|| format!("listening on {listen}"))?;
        let slots = Arc::new(Mutex::new(Slots {
            alive: vec![false; remote],
            handed_out: vec![None; remote],
        }));

        // Remote actors' liveliness, including tokens declared before this.
        let prefix = key(run, "actors/");
        let table = slots.clone();
        let liveliness = session
            .liveliness()
            .declare_subscriber(key(run, "actors/*"))
            .history(true)
            .callback(move |sample| {
                let id = sample
                    .key_expr()
                    .as_str()
                    .strip_prefix(&prefix)
                    .and_then(|k| k.parse::<usize>().ok());
                if let Some(slot) = id.and_then(|id| id.checked_sub(local_actors)) {
                    let mut t = table.lock().expect("slot table");
                    if slot < t.alive.len() {
                        t.alive[slot] = sample.kind() == SampleKind::Put;
                    }
                }
            })
            .wait()
            .map_err(zenoh_error)?;

        // Slots for joining actors.
        let table = slots.clone();
        let reply_base = JoinReply {
            run: run.to_string(),
            actor_id: 0,
            actors,
            layout_version: LAYOUT_VERSION,
            config: config.to_toml(),
        };
        let join = session
            .declare_queryable(JOIN_KEY)
            .callback(move |query| {
                let mut t = table.lock().expect("slot table");
                let free = (0..t.alive.len()).find(|&s| {
                    !t.alive[s] && t.handed_out[s].is_none_or(|at| at.elapsed() > SLOT_RESERVATION)
                });
                match free {
                    Some(s) => {
                        t.handed_out[s] = Some(Instant::now());
                        let reply = JoinReply {
                            actor_id: local_actors + s,
                            ..reply_base.clone()
                        };
                        let bytes = serde_json::to_vec(&reply).expect("a join reply serialises");
                        let _ = query.reply(JOIN_KEY, bytes).wait();
                    }
                    None => {
                        let _ = query
                            .reply_err(format!(
                                "every one of the {} remote actor slots is taken",
                                t.alive.len()
                            ))
                            .wait();
                    }
                }
            })
            .wait()
            .map_err(zenoh_error)?;

        // Chunks, decoded on Zenoh's threads into the gather loop's channel.
        let (tx, chunks) = crossbeam_channel::unbounded();
        let chunk_sub = session
            .declare_subscriber(key(run, "chunks"))
            .callback(
                move |sample| match TrajectoryChunk::from_bytes(&sample.payload().to_bytes()) {
                    Ok(chunk) => {
                        let _ = tx.send(chunk);
                    }
                    Err(e) => actor::say!("learner: dropped a remote chunk: {e}"),
                },
            )
            .wait()
            .map_err(zenoh_error)?;

        // The latest weights, for actors that ask.
        let latest_weights = Arc::new(Mutex::new(Vec::new()));
        let latest = latest_weights.clone();
        let weights_key = key(run, "weights");
        let answer_key = weights_key.clone();
        let weights_query = session
            .declare_queryable(&weights_key)
            .callback(move |query| {
                let bytes = latest.lock().expect("latest weights").clone();
                // An answer either way: a remote actor takes a session
                // without answers for broken.
                let _ = if bytes.is_empty() {
                    query.reply_err("no weights yet").wait()
                } else {
                    query.reply(&answer_key, bytes).wait()
                };
            })
            .wait()
            .map_err(zenoh_error)?;
        let weights = session
            .declare_publisher(weights_key)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zenoh_error)?;
        let unheard = session
            .declare_publisher(key(run, Unheard::KEY))
            .wait()
            .map_err(zenoh_error)?;
        let token = session
            .liveliness()
            .declare_token(key(run, "learner"))
            .wait()
            .map_err(zenoh_error)?;

        let source = Self {
            local,
            run: run.to_string(),
            local_actors,
            remote_actors: remote,
            n_envs: config.ppo.n_envs,
            n_steps: config.ppo.n_steps,
            rules: ChunkRules::new(config, actors),
            absent_after,
            slots,
            presence: vec![Presence::now(); remote],
            chunks,
            latest_weights,
            weights,
            unheard,
            episodes: EpisodeTracker::new(config.ppo.n_envs),
            _declarations: (liveliness, chunk_sub, join, weights_query, token),
            _session: session,
        };
        source.wait_for_remote(listen, join_wait);
        Ok(source)
    }

    fn alive(&self) -> Vec<bool> {
        self.slots.lock().expect("slot table").alive.clone()
    }

    /// Waits until every remote slot is alive, at most `limit`.
    fn wait_for_remote(&self, listen: &str, limit: Duration) {
        actor::say!(
            "learner: listening on {listen} for {} remote actors (ids {}..{})",
            self.remote_actors,
            self.local_actors,
            self.local_actors + self.remote_actors
        );
        let started = Instant::now();
        while started.elapsed() < limit && !self.alive().iter().all(|&a| a) {
            std::thread::sleep(WAIT_SLICE / 2);
        }
        let joined = self.alive().iter().filter(|&&a| a).count();
        actor::say!(
            "learner: {joined} of {} remote actors joined within {:.1} s",
            self.remote_actors,
            started.elapsed().as_secs_f64()
        );
    }

    /// Puts the weights and keeps them for the queryable.
    fn publish_remote(&self, version: u64, hash: u64, flat: &[f32]) -> anyhow::Result<()> {
        let message = WeightsMessage::boxed(version, hash, flat);
        let bytes = message.as_bytes().to_vec();
        *self.latest_weights.lock().expect("latest weights") = bytes.clone();
        self.weights.put(bytes).wait().map_err(zenoh_error)
    }

    /// Looks at the remote actors whose environments are still awaited.
    fn check_remote(&mut self, gather: &mut Gather) {
        let alive = self.alive();
        let actors = self.local_actors + self.remote_actors;
        for (slot, seen) in self.presence.iter_mut().enumerate() {
            let k = self.local_actors + slot;
            let share = env_share(self.n_envs, actors, k);
            match seen.observe(alive[slot], self.absent_after) {
                // Connected, and silent as long as an absent actor may be:
                // its chunks were lost on the way (a link that came back can
                // lose what was in flight), and it waits for newer weights.
                // Tell it: its chunks go out and never arrive, a path that
                // only a new session mends.
                Verdict::Alive if gather.awaits(share.clone()) && gather.silent_for(k) > self.absent_after => {
                    actor::say!(
                        "learner: remote actor {k} of run {} is connected but has sent nothing of this iteration \
                         for {:?}; this iteration goes on without environments {share:?}",
                        self.run,
                        self.absent_after
                    );
                    gather.give_up(share);
                    let unheard = Unheard {
                        actor_id: k,
                        version: gather.version(),
                    };
                    if let Err(e) = self.unheard.put(unheard.to_bytes()).wait() {
                        actor::say!("learner: could not tell remote actor {k} that it is unheard: {e}");
                    }
                }
                Verdict::Alive | Verdict::Waiting => {}
                Verdict::Back => actor::say!("learner: remote actor {k} of run {} is back", self.run),
                Verdict::Lost => actor::say!(
                    "learner: remote actor {k} of run {} lost its liveliness token; waiting up to {:?} for it",
                    self.run,
                    self.absent_after
                ),
                Verdict::Gone => {
                    actor::say!(
                        "learner: remote actor {k} of run {} is gone; iterations go on without environments \
                         {share:?} until it is back",
                        self.run
                    );
                    gather.give_up(share);
                }
                // Gone in an earlier check or iteration: no wait for it.
                Verdict::StillGone => gather.give_up(share),
            }
        }
    }
}

impl TransitionSource for ZenohSource {
    fn collect(
        &mut self,
        policy: &ActorCritic,
        version: u64,
        buffer: &mut RolloutBuffer,
    ) -> anyhow::Result<Collected> {
        let start = Instant::now();
        anyhow::ensure!(
            buffer.n_envs == self.n_envs && buffer.n_steps == self.n_steps,
            "rollout buffer shape"
        );
        // Chunks of earlier iterations still queued are stale by now.
        while self.chunks.try_recv().is_ok() {}
        if let Some(local) = &self.local {
            local.publish(policy, version)?;
        }
        let flat = policy.params.to_flat()?;
        if let Some(name) = policy.params.first_non_finite(&flat) {
            bail!("refusing to publish weights whose parameter `{name}` is not finite");
        }
        self.publish_remote(version, policy.params.layout_hash(), &flat)?;
        let publish_s = start.elapsed().as_secs_f64();

        let actors = self.local_actors + self.remote_actors;
        let mut gather = Gather::new(version, buffer, self.rules.clone());
        let mut local_presence = vec![Presence::now(); self.local_actors];
        // The remote actors' presence carries over from the last collection:
        // look at once, so that an actor still gone is not waited for.
        self.check_remote(&mut gather);
        let mut last_check = Instant::now();
        while !gather.complete() {
            match &self.local {
                // Both transports: a short wait on each in turn.
                Some(local) => {
                    if !local.receive(Duration::from_millis(1), &mut gather, buffer)? {
                        return Err(Interrupted.into());
                    }
                    for chunk in self.chunks.try_iter() {
                        gather.accept(&chunk, buffer)?;
                    }
                }
                None => {
                    if let Ok(chunk) = self.chunks.recv_timeout(WAIT_SLICE) {
                        gather.accept(&chunk, buffer)?;
                        for chunk in self.chunks.try_iter() {
                            gather.accept(&chunk, buffer)?;
                        }
                    }
                }
            }
            stop::check()?;
            if last_check.elapsed() >= WAIT_SLICE {
                last_check = Instant::now();
                if let Some(local) = &self.local {
                    local.check_actors(&mut gather, &mut local_presence, actors, version)?;
                }
                self.check_remote(&mut gather);
            }
        }
        gather
            .finish(buffer, &mut self.episodes, publish_s)
            .with_context(|| format!("run {}", self.run))
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        if let Some(local) = &mut self.local {
            local.finish()?;
        }
        self.publish_remote(shm_types::FINISHED_VERSION, 0, &[])?;
        // Stay until the remote actors have read it and left, at most
        // FINISH_LINGER, and at least long enough for an actor that missed
        // the put to ask the queryable (it asks every second while it waits).
        let started = Instant::now();
        while started.elapsed() < FINISH_LINGER
            && (started.elapsed() < FINISH_QUERY_WINDOW || self.alive().iter().any(|&a| a))
        {
            std::thread::sleep(WAIT_SLICE / 2);
        }
        Ok(())
    }

    fn save_state(&self) -> anyhow::Result<Vec<u8>> {
        self.episodes.save_state()
    }

    fn restore_state(&mut self, _state: &[u8]) -> anyhow::Result<()> {
        self.episodes.restart();
        Ok(())
    }
}
