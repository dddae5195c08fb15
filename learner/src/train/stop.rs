//! Ctrl-C, SIGTERM and SIGHUP as a request to stop: the training loop
//! finishes or abandons the iteration in progress, checkpoints the last
//! complete one, and returns. A second request, [`SECOND_REQUEST_AFTER`] or
//! more after the first, exits at once.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use anyhow::Context;
use signal_hook::consts::{SIGINT, SIGTERM};
use signal_hook::iterator::Signals;

static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
/// Whether [`install`] has run: apart from the flag, which [`request`] may
/// create first.
static INSTALLED: AtomicBool = AtomicBool::new(false);

/// The stop flag, created on first use.
fn flag() -> &'static Arc<AtomicBool> {
    FLAG.get_or_init(|| Arc::new(AtomicBool::new(false)))
}

/// Signals closer than this to the first are the same request: a terminal's
/// Ctrl-C or hang-up reaches the learner both from the terminal and through
/// `launch.sh`, which passes it on.
pub const SECOND_REQUEST_AFTER: Duration = Duration::from_secs(1);

/// A collection or update abandoned on a stop request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("interrupted by a stop signal")]
pub struct Interrupted;

/// Turns SIGINT and SIGTERM (and SIGHUP, raised again as a SIGTERM) into a
/// stop request, from now on. iceoryx2's handler goes first, so that its
/// WaitSets report the request too: call this before the first node.
pub fn install() -> anyhow::Result<()> {
    if INSTALLED.load(Ordering::Relaxed) {
        return Ok(());
    }
    actor::process::transport::catch_termination_requests()?;
    let flag = flag();
    for signal in [SIGINT, SIGTERM] {
        // Set in the handler itself: a loop checking between steps sees it at once.
        signal_hook::flag::register(signal, flag.clone())?;
    }
    let mut signals = Signals::new([SIGINT, SIGTERM])?;
    std::thread::Builder::new()
        .name("stop-requests".into())
        .spawn(move || {
            let mut first: Option<Instant> = None;
            for _ in signals.forever() {
                match first {
                    None => first = Some(Instant::now()),
                    Some(at) if at.elapsed() >= SECOND_REQUEST_AFTER => {
                        actor::say!("learner: a second stop request: exiting without a checkpoint");
                        std::process::exit(130);
                    }
                    Some(_) => {}
                }
            }
        })
        .context("cannot start the thread that watches for stop requests")?;
    INSTALLED.store(true, Ordering::Relaxed);
    Ok(())
}

/// Records a stop request that a wait reported first: iceoryx2's
/// WaitSet sees a termination signal through its own handler, which may run
/// on another thread a moment before this module's flag is set.
pub fn request() {
    flag().store(true, Ordering::Relaxed);
}

/// Whether a stop was requested.
pub fn requested() -> bool {
    FLAG.get().is_some_and(|f| f.load(Ordering::Relaxed))
}

/// `Err(Interrupted)` once a stop was requested: for the loops that check
/// between steps.
pub fn check() -> Result<(), Interrupted> {
    if requested() {
        Err(Interrupted)
    } else {
        Ok(())
    }
}
