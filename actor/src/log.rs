//! Diagnostic lines on stderr, each written in one piece.
//!
//! The actors and the learner of a run share one terminal or pipe. `eprintln!`
//! may write a line in several pieces, so two processes' lines can interleave
//! mid-line; a single write of at most `PIPE_BUF` bytes never does.

use std::io::Write;

/// Writes `msg` and a newline to stderr with one `write` call.
pub fn line(msg: &str) {
    let mut text = String::with_capacity(msg.len() + 1);
    text.push_str(msg);
    text.push('\n');
    let _ = std::io::stderr().lock().write_all(text.as_bytes());
}

/// `eprintln!`, but the line is written in one piece (see [`line`]).
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {
        $crate::log::line(&format!($($arg)*))
    };
}

/// The body of a binary's `main`: candle's thread settings first (before any
/// thread exists), iceoryx2's logging quietened, then `run`; an error is
/// printed as one line and the process exits with status 1.
pub fn main_of(run: impl FnOnce() -> anyhow::Result<()>) {
    model::configure_threads();
    crate::process::transport::quiet_logging();
    if let Err(err) = run() {
        line(&format!("error: {err:#}"));
        std::process::exit(1);
    }
}
