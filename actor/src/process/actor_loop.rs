//! The one loop of every actor process, whichever transport carries its
//! messages: wait for weights newer than the last ones acted with, step this
//! actor's share of the environments with them, write each transition into
//! its environment's open chunk, send a full chunk at once and, at the end
//! of the segment, each last chunk with its bootstrap value.
//!
//! A transport is an [`ActorLink`]: iceoryx2 shared memory ([`super::shm`])
//! or Zenoh ([`super::zenoh`]).

use std::time::Instant;

use model::ActorCritic;
use shm_types::{flags, ChunkHeader, Transition, WeightsMessage, CHUNK_CAPACITY, LAYOUT_VERSION};

use crate::collector::{Collector, StepRecord, TransitionSink};
use crate::world::observation::GraphObservation;
use crate::world::EndCause;

/// How an actor process ended without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorExit {
    /// Ctrl-C or SIGTERM.
    Terminated,
    /// The learner ended the run.
    Finished,
}

/// What waiting for weights came to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightsEvent {
    /// Weights of this policy version are loaded into the model.
    Loaded(u64),
    /// The learner ended the run.
    Finished,
    /// The process was asked to stop.
    Stop,
}

/// What carries an actor's messages to and from the learner.
pub trait ActorLink {
    /// Waits for weights newer than `newer_than` (any, if `None`) and loads
    /// them into `model` (with [`load_weights`]).
    fn wait_for_weights(
        &mut self,
        model: &ActorCritic,
        newer_than: Option<u64>,
    ) -> anyhow::Result<WeightsEvent>;

    /// A new segment starts: environment `env`'s chunks carry `headers[env]`
    /// (with their own sequence numbers, from 0).
    fn begin_segment(&mut self, headers: Vec<ChunkHeader>) -> anyhow::Result<()>;

    /// Appends `t` to environment `env`'s open chunk (opening one if none);
    /// returns how many transitions the chunk now holds.
    fn write(&mut self, env: usize, t: &Transition) -> anyhow::Result<usize>;

    /// Sends environment `env`'s open chunk, if it holds any transition,
    /// with the value of the observation after its last transition (NaN
    /// where the segment goes on).
    fn send(&mut self, env: usize, next_value: f32) -> anyhow::Result<()>;

    /// Called after every step: `false` when the process should stop.
    fn keep_going(&mut self) -> anyhow::Result<bool> {
        Ok(true)
    }
}

/// Runs the actor until the learner finishes the run, the process is asked
/// to stop, or an error.
pub fn run_actor_loop(
    link: &mut impl ActorLink,
    collector: &mut Collector,
    model: &ActorCritic,
    actor_id: usize,
    n_steps: usize,
) -> anyhow::Result<ActorExit> {
    let mut last_version: Option<u64> = None;
    loop {
        let waiting_since = Instant::now();
        let version = match link.wait_for_weights(model, last_version)? {
            WeightsEvent::Loaded(v) => v,
            WeightsEvent::Finished => return Ok(ActorExit::Finished),
            WeightsEvent::Stop => return Ok(ActorExit::Terminated),
        };
        last_version = Some(version);
        let weights_wait_ns = waiting_since.elapsed().as_nanos() as u64;

        link.begin_segment(chunk_headers(collector, actor_id, version, weights_wait_ns))?;
        for steps_left in (1..=n_steps).rev() {
            collector.step(
                model,
                &mut SegmentSink {
                    link: &mut *link,
                    steps_left,
                },
            )?;
            if !link.keep_going()? {
                return Ok(ActorExit::Terminated);
            }
        }
        for (env, value) in collector.values(model)?.into_iter().enumerate() {
            link.send(env, value)?;
        }
    }
}

/// The collector's steps of one segment, into a link's chunks.
struct SegmentSink<'a, L> {
    link: &'a mut L,
    /// Steps of the segment still to go, this one included.
    steps_left: usize,
}

impl<L: ActorLink> TransitionSink for SegmentSink<'_, L> {
    fn record(&mut self, env: usize, obs: &GraphObservation, s: &StepRecord) -> anyhow::Result<()> {
        let fill = self.link.write(env, &transition_of(obs, s))?;
        // A full chunk goes out at once, unless it is the segment's last: that
        // one waits for the bootstrap value of the next observation.
        if fill == CHUNK_CAPACITY && self.steps_left > 1 {
            self.link.send(env, f32::NAN)?;
        }
        Ok(())
    }
}

/// The transition of one step, as it goes over any transport.
pub fn transition_of(obs: &GraphObservation, s: &StepRecord) -> Transition {
    let mut f = 0;
    if s.terminated {
        f |= flags::TERMINATED;
    }
    if s.truncated {
        f |= flags::TRUNCATED;
    }
    if s.collided_now {
        f |= flags::COLLIDED_NOW;
    }
    if let Some((record, cause)) = s.episode {
        if record.success {
            f |= flags::SUCCESS;
        }
        match cause {
            EndCause::Reached => f |= flags::REACHED,
            EndCause::OutOfMap => f |= flags::OUT_OF_MAP,
            EndCause::Timeout => {}
        }
    }
    Transition {
        nodes: obs.nodes,
        attention: obs.attention,
        action: s.action,
        log_prob: s.log_prob,
        value: s.value,
        reward: s.reward,
        truncation_value: s.truncation_value,
        n_obstacles: obs.n_obstacles as u32,
        flags: f,
    }
}

/// The `--poison` test hook's defect for a copy of a chunk (`header` and
/// its transitions) of an actor whose share starts at `first_env` and holds
/// `share` environments: the kind cycles with the policy version through a
/// NaN reward, 40 obstacles, an unknown flag, another actor's environment
/// and an attention of 1.5. The learner must refuse each.
pub fn poison(header: &mut ChunkHeader, transitions: &mut [Transition], first_env: u32, share: usize) {
    match header.policy_version % 5 {
        0 => transitions[0].reward = f32::NAN,
        1 => transitions[0].n_obstacles = 40,
        2 => transitions[0].flags |= 1 << 9,
        // Past this actor's share: another actor's environment (or none).
        3 => header.env_id = first_env + share as u32,
        _ => transitions[0].attention[0][2] = 1.5,
    }
}

/// Loads the learner's weights into `model`, refusing another parameter
/// layout and non-finite values (the learner never sends them; a message
/// that holds them is not the learner's policy).
pub fn load_weights(model: &ActorCritic, w: &WeightsMessage) -> anyhow::Result<()> {
    let hash = model.params.layout_hash();
    anyhow::ensure!(
        w.param_layout_hash == hash && w.valid().len() == model.params.len(),
        "the learner's policy has another parameter layout ({:016x}, {} values) than this actor's \
         ({hash:016x}, {}): are both built from the same sources and config?",
        w.param_layout_hash,
        w.len,
        model.params.len()
    );
    if let Some(name) = model.params.first_non_finite(w.valid()) {
        anyhow::bail!(
            "weights version {} hold a non-finite `{name}`: refused",
            w.version
        );
    }
    model.params.set_flat(w.valid())?;
    Ok(())
}

/// The chunk header of each of `collector`'s environments for policy
/// `version` (sequence, length and values are filled at each send).
fn chunk_headers(
    collector: &Collector,
    actor_id: usize,
    version: u64,
    weights_wait_ns: u64,
) -> Vec<ChunkHeader> {
    (0..collector.len())
        .map(|e| ChunkHeader {
            layout_version: LAYOUT_VERSION,
            actor_id: actor_id as u32,
            env_id: collector.global_index(e) as u32,
            policy_version: version as u32,
            weights_wait_ns,
            ..ChunkHeader::default()
        })
        .collect()
}
