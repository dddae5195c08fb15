//! Command-line values both binaries parse the same way.

use std::path::PathBuf;
use std::time::Duration;

/// How a remote (Zenoh) link is secured: `--tls DIR` for a `tls/` endpoint,
/// or `--insecure` for plain `tcp/`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct LinkFlags {
    /// The folder of this host's certificates, for a tls/ endpoint: the
    /// learner's from `learner certs init`, an actor host's from `actor
    /// certs request` and the signed `actor.pem` beside the run's `ca.pem`.
    #[arg(long, value_name = "DIR")]
    pub tls: Option<PathBuf>,
    /// Accept a plain tcp/ endpoint: anyone who reaches the port can join the
    /// run, receive its config and weights, and send it chunks.
    #[arg(long)]
    pub insecure: bool,
}

/// The longest duration a flag takes: a day. Past it a number is a typo (or
/// `inf`), and `Duration` itself cannot hold every float.
pub const MAX_SECONDS: f64 = 86_400.0;

/// A duration in seconds (`--absent-after 5`, `--join-wait 0.5`): a finite
/// number from 0 to [`MAX_SECONDS`]; NaN, negative and infinite values are
/// refused with the reason.
pub fn seconds(text: &str) -> Result<Duration, String> {
    let s: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("`{text}` is not a number of seconds"))?;
    if !s.is_finite() || !(0.0..=MAX_SECONDS).contains(&s) {
        return Err(format!(
            "{text} seconds: a duration must lie between 0 and {MAX_SECONDS} seconds"
        ));
    }
    Ok(Duration::from_secs_f64(s))
}

/// A positive duration in seconds (a measurement's length).
pub fn positive_seconds(text: &str) -> Result<Duration, String> {
    let d = seconds(text)?;
    if d.is_zero() {
        return Err(format!("{text} seconds: must be more than 0"));
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_are_checked_with_a_reason() {
        assert_eq!(seconds("1.5"), Ok(Duration::from_millis(1500)));
        assert_eq!(seconds("0"), Ok(Duration::ZERO));
        for bad in ["inf", "-1", "NaN", "1e300", "five", "-inf"] {
            let err = seconds(bad).unwrap_err();
            assert!(err.contains(bad) || err.contains("not a number"), "{bad}: {err}");
        }
        assert!(positive_seconds("0").is_err());
        assert!(positive_seconds("1e300").is_err());
        assert_eq!(positive_seconds("2"), Ok(Duration::from_secs(2)));
    }
}
