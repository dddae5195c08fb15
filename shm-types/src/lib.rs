//! The payloads that cross iceoryx2 shared memory between actors and the learner.
//!
//! Everything here is `#[repr(C)]`, fixed-size and free of pointers, so that a
//! sample can be written in place by one process and read in place by another.
//! The layout is part of the protocol: any change to a field, a capacity or an
//! order bumps [`LAYOUT_VERSION`] and the version in the `type_name`, so that a
//! process built against another layout is refused by iceoryx2 at service
//! opening (`IncompatibleTypes`) instead of reading garbage.
//!
//! This crate knows nothing of physics or of neural networks: it only fixes the
//! bytes. The actor writes the world straight into a [`Transition`]; the
//! learner batches from the same memory.

#![deny(missing_docs)]

use iceoryx2::prelude::ZeroCopySend;

/// Version of the memory layout of every payload in this crate.
///
/// It is repeated in each payload's `type_name` (checked by a test).
pub const LAYOUT_VERSION: u32 = 2;

/// Largest number of obstacles a transition can carry.
pub const MAX_OBSTACLES: usize = 16;

/// Largest number of graph nodes: robot, target and the obstacles.
pub const MAX_NODES: usize = MAX_OBSTACLES + 2;

/// Features per node: `(px, py, vx, vy, hx, hy)` (SPEC section 6).
pub const NODE_FEATURES: usize = 6;

/// Action dimension: the left and right wheel commands.
pub const ACTION_DIM: usize = 2;

/// Transitions per trajectory chunk.
///
/// 256 transitions of one environment make a chunk of about 450 KB: large
/// enough that the per-sample cost of a send and a wake-up is amortised over
/// many steps, small enough that a learner never waits long for the last one.
pub const CHUNK_CAPACITY: usize = 256;

/// Bit flags of a [`Transition`].
pub mod flags {
    /// The episode ended at this step by termination (reached or out of map).
    pub const TERMINATED: u32 = 1 << 0;
    /// The episode ended at this step by the time limit.
    pub const TRUNCATED: u32 = 1 << 1;
    /// The robot was inside an obstacle's collision range at this step.
    pub const COLLIDED_NOW: u32 = 1 << 2;
    /// The episode ended successfully: target reached, never collided.
    pub const SUCCESS: u32 = 1 << 3;
    /// The episode ended by reaching the target (with or without collisions).
    pub const REACHED: u32 = 1 << 4;
    /// The episode ended by leaving the map.
    pub const OUT_OF_MAP: u32 = 1 << 5;
    /// Every flag there is: a transition with another bit set is malformed.
    pub const ALL: u32 = TERMINATED | TRUNCATED | COLLIDED_NOW | SUCCESS | REACHED | OUT_OF_MAP;
}

/// One step of one environment, as the learner needs it for PPO.
///
/// Node `0` is the robot, node `1` the target, nodes `2..2 + n_obstacles`
/// the obstacles; slots past the scene's node count are zero.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("fam_hgnn::Transition@v2")]
#[repr(C)]
pub struct Transition {
    /// Node features of the observation the action was taken in.
    pub nodes: [[f32; NODE_FEATURES]; MAX_NODES],
    /// FAM attention `attention[src][dst]` of the edge `src -> dst`
    /// (the diagonal and padded slots are zero).
    pub attention: [[f32; MAX_NODES]; MAX_NODES],
    /// The unclipped Gaussian sample the policy drew.
    pub action: [f32; ACTION_DIM],
    /// Log-probability of `action` under the policy that drew it.
    pub log_prob: f32,
    /// The value estimate of the observation.
    pub value: f32,
    /// The environment's reward for this step.
    pub reward: f32,
    /// On a truncated step, the value of the final observation (for the
    /// time-limit bootstrap); zero otherwise.
    pub truncation_value: f32,
    /// Number of obstacles in this scene.
    pub n_obstacles: u32,
    /// Bit set of [`flags`].
    pub flags: u32,
}

/// Header of a [`TrajectoryChunk`].
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("fam_hgnn::ChunkHeader@v2")]
#[repr(C)]
pub struct ChunkHeader {
    /// Must equal [`LAYOUT_VERSION`]; checked on arrival as a second guard.
    pub layout_version: u32,
    /// The actor process that collected the chunk.
    pub actor_id: u32,
    /// The environment slot within that actor.
    pub env_id: u32,
    /// The policy version the transitions were collected with.
    pub policy_version: u32,
    /// Sequence number of this chunk within its environment.
    pub seq: u64,
    /// Number of valid transitions, at most [`CHUNK_CAPACITY`].
    pub len: u32,
    /// Value of the observation that follows the last transition (the GAE
    /// bootstrap at a segment's end).
    pub next_value: f32,
    /// [`monotonic_ns`] just before the send: the learner measures each
    /// chunk's latency from it (one clock for every process of a host).
    pub sent_at_ns: u64,
    /// How long the actor waited for the weights this chunk was collected
    /// with, in nanoseconds: the actors' idle share of a run.
    pub weights_wait_ns: u64,
}

/// A contiguous segment of one environment's trajectory: the unit an actor
/// sends to the learner.
#[derive(Debug, ZeroCopySend)]
#[type_name("fam_hgnn::TrajectoryChunk@v2")]
#[repr(C)]
pub struct TrajectoryChunk {
    /// Who sent it, with which policy, and how much of it is valid.
    pub header: ChunkHeader,
    /// The transitions, in time order; only `header.len` are valid.
    pub transitions: [Transition; CHUNK_CAPACITY],
}

/// Largest number of policy parameters a [`WeightsMessage`] carries.
pub const MAX_PARAMS: usize = 1 << 16;

/// The [`WeightsMessage::version`] that ends a run: actors exit cleanly.
pub const FINISHED_VERSION: u64 = u64::MAX;

/// The policy's parameters, flat, as the learner publishes them after an update.
#[derive(Debug, ZeroCopySend)]
#[type_name("fam_hgnn::WeightsMessage@v2")]
#[repr(C)]
pub struct WeightsMessage {
    /// Must equal [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// Number of valid entries of `params`.
    pub len: u32,
    /// The policy version: 0 for the initial weights, +1 per update.
    pub version: u64,
    /// Hash of the parameters' names and shapes: actors refuse other layouts.
    pub param_layout_hash: u64,
    /// [`monotonic_ns`] just before the send.
    pub sent_at_ns: u64,
    /// The flat parameters, in the model's order.
    pub params: [f32; MAX_PARAMS],
}

/// `CLOCK_MONOTONIC` in nanoseconds: the clock `std::time::Instant` reads
/// on Linux, shared by every process of a host, hence comparable across the
/// shared-memory boundary (an `Instant` itself cannot be sent).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

impl WeightsMessage {
    /// The valid parameters.
    pub fn valid(&self) -> &[f32] {
        &self.params[..(self.len as usize).min(MAX_PARAMS)]
    }
}

impl TrajectoryChunk {
    /// The valid transitions.
    pub fn valid(&self) -> &[Transition] {
        &self.transitions[..(self.header.len as usize).min(CHUNK_CAPACITY)]
    }
}

/// Why bytes from a wire are not a payload of this build.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PayloadError {
    /// Its layout version is not [`LAYOUT_VERSION`].
    Layout {
        /// The version the bytes carry.
        found: u32,
    },
    /// Its length does not match the count of valid entries it declares.
    Length {
        /// Bytes received.
        found: usize,
        /// Bytes the declared count needs.
        expected: usize,
    },
}

impl std::fmt::Display for PayloadError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Layout { found } => write!(
                f,
                "payload layout v{found} reached a process of layout v{LAYOUT_VERSION}: rebuild both from the same sources"
            ),
            Self::Length { found, expected } => {
                write!(f, "payload of {found} bytes where its header declares {expected}")
            }
        }
    }
}

impl std::error::Error for PayloadError {}

/// The first `len` bytes of `value`.
///
/// # Safety
/// `T` is one of this crate's payloads: `repr(C)`, without padding (the
/// size asserts below) and made of `f32`, `u32` and `u64` only, so each of
/// its bytes is initialised; `len <= size_of::<T>()`.
unsafe fn prefix_bytes<T>(value: &T, len: usize) -> &[u8] {
    debug_assert!(len <= std::mem::size_of::<T>());
    std::slice::from_raw_parts((value as *const T).cast::<u8>(), len)
}

/// A zeroed `T` with `bytes` copied over its start, once `check` accepts
/// the zeroed-then-filled header.
///
/// # Safety
/// As [`prefix_bytes`]; in addition every bit pattern is a valid `T`.
unsafe fn from_prefix<T>(
    bytes: &[u8],
    header_len: usize,
    expected: impl Fn(&T) -> usize,
) -> Result<Box<T>, PayloadError> {
    if bytes.len() < header_len || bytes.len() > std::mem::size_of::<T>() {
        return Err(PayloadError::Length {
            found: bytes.len(),
            expected: header_len.max(bytes.len().min(std::mem::size_of::<T>())),
        });
    }
    let layout = u32::from_ne_bytes(bytes[..4].try_into().expect("4 bytes"));
    if layout != LAYOUT_VERSION {
        return Err(PayloadError::Layout { found: layout });
    }
    let mut boxed = Box::<T>::new_zeroed();
    std::ptr::copy_nonoverlapping(bytes.as_ptr(), boxed.as_mut_ptr().cast::<u8>(), header_len);
    let value = boxed.assume_init();
    let want = expected(&value);
    if bytes.len() != want {
        return Err(PayloadError::Length {
            found: bytes.len(),
            expected: want,
        });
    }
    let ptr = Box::into_raw(value);
    std::ptr::copy_nonoverlapping(bytes.as_ptr(), ptr.cast::<u8>(), bytes.len());
    Ok(Box::from_raw(ptr))
}

impl TrajectoryChunk {
    /// Bytes of the header and the valid transitions: the chunk as it
    /// travels over a network (its prefix of the shared-memory layout).
    pub fn as_bytes(&self) -> &[u8] {
        let len = self.header.len.min(CHUNK_CAPACITY as u32) as usize;
        // SAFETY: a payload of this crate; the prefix ends within the struct.
        unsafe { prefix_bytes(self, CHUNK_HEADER_BYTES + len * std::mem::size_of::<Transition>()) }
    }

    /// The chunk whose bytes [`TrajectoryChunk::as_bytes`] gave, after
    /// checking the layout version and that the length matches the header.
    pub fn from_bytes(bytes: &[u8]) -> Result<Box<Self>, PayloadError> {
        // SAFETY: a payload of this crate, valid for any bits.
        unsafe {
            from_prefix::<Self>(bytes, CHUNK_HEADER_BYTES, |c| {
                CHUNK_HEADER_BYTES
                    + (c.header.len as usize).min(CHUNK_CAPACITY + 1) * std::mem::size_of::<Transition>()
            })
        }
    }
}

impl WeightsMessage {
    /// Bytes of the header and the valid parameters (see
    /// [`TrajectoryChunk::as_bytes`]).
    pub fn as_bytes(&self) -> &[u8] {
        let len = (self.len as usize).min(MAX_PARAMS);
        // SAFETY: a payload of this crate; the prefix ends within the struct.
        unsafe { prefix_bytes(self, WEIGHTS_HEADER_BYTES + 4 * len) }
    }

    /// The message whose bytes [`WeightsMessage::as_bytes`] gave, checked as
    /// [`TrajectoryChunk::from_bytes`] checks a chunk.
    pub fn from_bytes(bytes: &[u8]) -> Result<Box<Self>, PayloadError> {
        // SAFETY: a payload of this crate, valid for any bits.
        unsafe {
            from_prefix::<Self>(bytes, WEIGHTS_HEADER_BYTES, |w| {
                WEIGHTS_HEADER_BYTES + 4 * (w.len as usize).min(MAX_PARAMS + 1)
            })
        }
    }

    /// Writes a whole message of `params` at `version` into `slot` (a loaned
    /// shared-memory sample, say), stamped with [`monotonic_ns`], without a
    /// copy of the message elsewhere: afterwards `slot` is initialised.
    pub fn write_in_place(
        slot: &mut std::mem::MaybeUninit<Self>,
        version: u64,
        param_layout_hash: u64,
        params: &[f32],
    ) {
        assert!(
            params.len() <= MAX_PARAMS,
            "{} parameters exceed {MAX_PARAMS}",
            params.len()
        );
        let ptr = slot.as_mut_ptr();
        // SAFETY: `ptr` is valid and aligned for a message, and every field
        // is written (the parameters past `len` zeroed).
        unsafe {
            std::ptr::addr_of_mut!((*ptr).layout_version).write(LAYOUT_VERSION);
            std::ptr::addr_of_mut!((*ptr).len).write(params.len() as u32);
            std::ptr::addr_of_mut!((*ptr).version).write(version);
            std::ptr::addr_of_mut!((*ptr).param_layout_hash).write(param_layout_hash);
            let dst = std::ptr::addr_of_mut!((*ptr).params) as *mut f32;
            std::ptr::copy_nonoverlapping(params.as_ptr(), dst, params.len());
            std::ptr::write_bytes(dst.add(params.len()), 0, MAX_PARAMS - params.len());
            std::ptr::addr_of_mut!((*ptr).sent_at_ns).write(monotonic_ns());
        }
    }

    /// A message of `params` at `version`, on the heap (it is 256 KiB).
    pub fn boxed(version: u64, param_layout_hash: u64, params: &[f32]) -> Box<Self> {
        let mut w = Box::<Self>::new_uninit();
        Self::write_in_place(&mut w, version, param_layout_hash, params);
        // SAFETY: written whole just above.
        unsafe { w.assume_init() }
    }
}

/// Bytes before a chunk's first transition.
const CHUNK_HEADER_BYTES: usize = std::mem::offset_of!(TrajectoryChunk, transitions);
/// Bytes before a weights message's first parameter.
const WEIGHTS_HEADER_BYTES: usize = std::mem::offset_of!(WeightsMessage, params);

impl Transition {
    /// A transition with every field zero.
    pub const ZERO: Transition = Transition {
        nodes: [[0.0; NODE_FEATURES]; MAX_NODES],
        attention: [[0.0; MAX_NODES]; MAX_NODES],
        action: [0.0; ACTION_DIM],
        log_prob: 0.0,
        value: 0.0,
        reward: 0.0,
        truncation_value: 0.0,
        n_obstacles: 0,
        flags: 0,
    };

    /// Whether the episode ended at this step, for any reason.
    pub fn done(&self) -> bool {
        self.flags & (flags::TERMINATED | flags::TRUNCATED) != 0
    }
}

impl Default for Transition {
    fn default() -> Self {
        Self::ZERO
    }
}

// Compile-time guards of the layout: a change here must be deliberate, and
// comes with a new LAYOUT_VERSION.
const _: () = {
    use core::mem::{align_of, size_of};
    assert!(
        size_of::<Transition>() == 4 * (MAX_NODES * NODE_FEATURES + MAX_NODES * MAX_NODES + ACTION_DIM + 6)
    );
    assert!(size_of::<Transition>() == 1760);
    assert!(align_of::<Transition>() == 4);
    assert!(size_of::<ChunkHeader>() == 48);
    assert!(align_of::<ChunkHeader>() == 8);
    assert!(size_of::<TrajectoryChunk>() == 48 + CHUNK_CAPACITY * 1760);
    assert!(align_of::<TrajectoryChunk>() == 8);
    assert!(MAX_NODES == 18);
    assert!(size_of::<WeightsMessage>() == 32 + 4 * MAX_PARAMS);
    assert!(align_of::<WeightsMessage>() == 8);
    // The byte views start with the layout version.
    assert!(core::mem::offset_of!(TrajectoryChunk, header) == 0);
    assert!(core::mem::offset_of!(ChunkHeader, layout_version) == 0);
    assert!(core::mem::offset_of!(WeightsMessage, layout_version) == 0);
    assert!(CHUNK_HEADER_BYTES == 48);
    assert!(WEIGHTS_HEADER_BYTES == 32);
};

#[cfg(test)]
mod tests {
    use super::*;

    fn type_name_of<T: ZeroCopySend>() -> &'static str {
        // SAFETY: only reads the derive's constant string.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn every_type_name_carries_the_layout_version() {
        let suffix = format!("@v{LAYOUT_VERSION}");
        for name in [
            type_name_of::<Transition>(),
            type_name_of::<ChunkHeader>(),
            type_name_of::<TrajectoryChunk>(),
            type_name_of::<WeightsMessage>(),
        ] {
            assert!(name.ends_with(&suffix), "{name} lacks {suffix}");
        }
    }

    #[test]
    fn valid_never_reads_past_capacity() {
        let mut chunk: Box<TrajectoryChunk> = Box::new(TrajectoryChunk {
            header: ChunkHeader::default(),
            transitions: [Transition::ZERO; CHUNK_CAPACITY],
        });
        chunk.header.len = 3;
        assert_eq!(chunk.valid().len(), 3);
        chunk.header.len = u32::MAX;
        assert_eq!(chunk.valid().len(), CHUNK_CAPACITY);
    }

    #[test]
    fn a_chunk_survives_its_byte_view_and_a_bad_one_is_refused() {
        let mut chunk: Box<TrajectoryChunk> = Box::new(TrajectoryChunk {
            header: ChunkHeader {
                layout_version: LAYOUT_VERSION,
                actor_id: 3,
                env_id: 5,
                len: 2,
                next_value: 1.5,
                ..ChunkHeader::default()
            },
            transitions: [Transition::ZERO; CHUNK_CAPACITY],
        });
        chunk.transitions[1].reward = 7.0;
        chunk.transitions[2].reward = 9.0; // past len: not sent
        let bytes = chunk.as_bytes();
        assert_eq!(bytes.len(), 48 + 2 * 1760);
        let back = TrajectoryChunk::from_bytes(bytes).unwrap();
        assert_eq!(back.header.actor_id, 3);
        assert_eq!(back.header.next_value, 1.5);
        assert_eq!(back.transitions[1].reward, 7.0);
        assert_eq!(back.transitions[2].reward, 0.0);

        let short = &bytes[..bytes.len() - 4];
        assert_eq!(
            TrajectoryChunk::from_bytes(short).unwrap_err(),
            PayloadError::Length {
                found: bytes.len() - 4,
                expected: bytes.len()
            }
        );
        let mut other = bytes.to_vec();
        other[..4].copy_from_slice(&(LAYOUT_VERSION + 1).to_ne_bytes());
        assert_eq!(
            TrajectoryChunk::from_bytes(&other).unwrap_err(),
            PayloadError::Layout {
                found: LAYOUT_VERSION + 1
            }
        );
        assert!(TrajectoryChunk::from_bytes(&bytes[..10]).is_err());
    }

    #[test]
    fn weights_survive_their_byte_view() {
        let w = WeightsMessage::boxed(4, 0xabc, &[1.0, -2.0, 3.5]);
        let bytes = w.as_bytes();
        assert_eq!(bytes.len(), 32 + 12);
        let back = WeightsMessage::from_bytes(bytes).unwrap();
        assert_eq!((back.version, back.param_layout_hash), (4, 0xabc));
        assert_eq!(back.valid(), &[1.0, -2.0, 3.5]);
        let mut lying = bytes.to_vec();
        lying[4..8].copy_from_slice(&4u32.to_ne_bytes());
        assert!(matches!(
            WeightsMessage::from_bytes(&lying),
            Err(PayloadError::Length { expected: 48, .. })
        ));
    }

    #[test]
    fn the_monotonic_clock_advances_with_time() {
        let a = monotonic_ns();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let b = monotonic_ns();
        assert!(b >= a + 2_000_000, "{a} -> {b}");
    }

    #[test]
    fn done_covers_both_endings() {
        let mut t = Transition::ZERO;
        assert!(!t.done());
        t.flags = flags::TRUNCATED;
        assert!(t.done());
        t.flags = flags::TERMINATED | flags::SUCCESS;
        assert!(t.done());
    }
}
