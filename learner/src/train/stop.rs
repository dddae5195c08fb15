//! Ctrl-C, SIGTERM and SIGHUP as a request to stop: the training loop
//! finishes or abandons the iteration in progress, checkpoints the last
//! complete one, and returns. A second signal while the first is pending
//! exits at once.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use signal_hook::consts::{SIGINT, SIGTERM};

static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();

/// A collection or update abandoned on a stop request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("interrupted by a stop signal")]
pub struct Interrupted;

/// Turns SIGINT and SIGTERM (and SIGHUP, raised again as a SIGTERM) into a
/// stop request, from now on. iceoryx2's handler goes first, so that its
/// WaitSets report the request too: call this before the first node.
pub fn install() -> anyhow::Result<()> {
    if FLAG.get().is_some() {
        return Ok(());
    }
    actor::process::transport::catch_termination_requests()?;
    let flag = FLAG.get_or_init(|| Arc::new(AtomicBool::new(false)));
    for signal in [SIGINT, SIGTERM] {
        // The order matters: the second signal exits because the first set the flag.
        signal_hook::flag::register_conditional_shutdown(signal, 130, flag.clone())?;
        signal_hook::flag::register(signal, flag.clone())?;
    }
    Ok(())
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
