//! `metrics.csv`: one row per iteration, the figures SPEC section 9 plots.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use anyhow::Context;

use super::row_log::RowLog;
use crate::ppo::UpdateStats;
use crate::source::{EpisodeRecord, TransportStats};

/// The columns of `metrics.csv`, in order.
pub const COLUMNS: [&str; 27] = [
    "iteration",
    "transitions",
    "episodes",
    "mean_return",
    "success_rate",
    "approx_kl",
    "clip_fraction",
    "policy_loss",
    "value_loss",
    "explained_variance",
    "epochs_completed",
    "minibatches",
    "kl_stopped",
    "grad_norm",
    "rejected_chunks",
    "collect_s",
    "update_s",
    "transitions_per_s",
    "wall_s",
    "batch_s",
    "forward_s",
    "backward_s",
    "optimizer_s",
    "publish_s",
    "actor_wait_s",
    "chunk_p50_us",
    "chunk_p99_us",
];

/// The columns that depend on the machine's speed, not on the computation:
/// every column from `collect_s` on (the last four are NaN for the
/// in-process source).
pub const TIMING_COLUMNS: &[&str] = COLUMNS.split_at(FIRST_TIMING_COLUMN).1;

/// Where the timing columns start in [`COLUMNS`].
const FIRST_TIMING_COLUMN: usize = 15;

/// One iteration's figures.
#[derive(Debug, Clone, PartialEq)]
pub struct IterationMetrics {
    /// Iterations done.
    pub iteration: usize,
    /// Transitions collected so far.
    pub transitions: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Mean return of the last 100 finished episodes (NaN before the first).
    pub mean_return: f64,
    /// Success rate of the last 100 finished episodes.
    pub success_rate: f64,
    /// The update's statistics.
    pub update: UpdateStats,
    /// Explained variance of the rollout's values.
    pub explained_variance: f32,
    /// Seconds collecting.
    pub collect_s: f64,
    /// Seconds updating.
    pub update_s: f64,
    /// Transitions per second of the whole iteration.
    pub transitions_per_s: f64,
    /// Seconds of training so far (across resumes).
    pub wall_s: f64,
    /// What the transport measured, if the transitions came through one.
    pub transport: Option<TransportStats>,
    /// Chunks refused on arrival (the transports' check).
    pub rejected_chunks: usize,
}

impl IterationMetrics {
    /// Assembles a row.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        iteration: usize,
        transitions: u64,
        episodes: u64,
        window: &VecDeque<EpisodeRecord>,
        update: &UpdateStats,
        explained_variance: f32,
        collect_s: f64,
        update_s: f64,
        transitions_per_s: f64,
        wall_s: f64,
        transport: Option<TransportStats>,
        rejected_chunks: usize,
    ) -> Self {
        let n = window.len() as f64;
        let (mean_return, success_rate) = if window.is_empty() {
            (f64::NAN, f64::NAN)
        } else {
            (
                window.iter().map(|e| e.episode_return as f64).sum::<f64>() / n,
                window.iter().filter(|e| e.success).count() as f64 / n,
            )
        };
        Self {
            iteration,
            transitions,
            episodes,
            mean_return,
            success_rate,
            update: update.clone(),
            explained_variance,
            collect_s,
            update_s,
            transitions_per_s,
            wall_s,
            transport,
            rejected_chunks,
        }
    }

    /// The mean return of the window, `-` before the first episode ends.
    pub fn return_text(&self) -> String {
        if self.mean_return.is_nan() {
            "-".into()
        } else {
            format!("{:.2}", self.mean_return)
        }
    }

    /// The success rate of the window in percent, `-` before the first episode ends.
    pub fn success_text(&self) -> String {
        if self.success_rate.is_nan() {
            "-".into()
        } else {
            format!("{:.0}%", 100.0 * self.success_rate)
        }
    }

    /// The CSV row.
    pub fn csv(&self) -> String {
        let u = &self.update;
        [
            self.iteration.to_string(),
            self.transitions.to_string(),
            self.episodes.to_string(),
            format!("{:.6}", self.mean_return),
            format!("{:.4}", self.success_rate),
            format!("{:.7}", u.approx_kl),
            format!("{:.5}", u.clip_fraction),
            format!("{:.6}", u.policy_loss),
            format!("{:.6}", u.value_loss),
            format!("{:.5}", self.explained_variance),
            u.epochs_completed.to_string(),
            u.minibatches.to_string(),
            (u.kl_stopped as u8).to_string(),
            format!("{:.5}", u.grad_norm),
            self.rejected_chunks.to_string(),
            format!("{:.3}", self.collect_s),
            format!("{:.3}", self.update_s),
            format!("{:.1}", self.transitions_per_s),
            format!("{:.2}", self.wall_s),
            format!("{:.3}", u.times.batch_s),
            format!("{:.3}", u.times.forward_s),
            format!("{:.3}", u.times.backward_s),
            format!("{:.3}", u.times.optimizer_s),
        ]
        .into_iter()
        .chain(match &self.transport {
            Some(t) => [
                format!("{:.5}", t.publish_s),
                format!("{:.3}", t.actor_wait_s),
                format!("{:.0}", t.chunk_p50_us),
                format!("{:.0}", t.chunk_p99_us),
            ],
            None => std::array::from_fn(|_| "NaN".to_string()),
        })
        .collect::<Vec<_>>()
        .join(",")
    }

    /// A one-line summary for the log.
    pub fn summary(&self) -> String {
        let u = &self.update;
        format!(
            "iteration {}: {} transitions, {} episodes, return {}, success {}, kl {:.5}, clip {:.3}, \
             pg {:.4}, vf {:.4}, ev {:.3}, epochs {} ({} minibatches{}), {:.0} transitions/s",
            self.iteration,
            self.transitions,
            self.episodes,
            self.return_text(),
            self.success_text(),
            u.approx_kl,
            u.clip_fraction,
            u.policy_loss,
            u.value_loss,
            self.explained_variance,
            u.epochs_completed,
            u.minibatches,
            if u.kl_stopped { ", KL stop" } else { "" },
            self.transitions_per_s
        )
    }
}

/// An open `metrics.csv`, appended row by row.
pub struct MetricsFile {
    log: RowLog,
}

impl MetricsFile {
    /// Opens the file for a run at iteration `start`: rows past `start` (from
    /// an interrupted run) are dropped, so a resumed run never repeats one.
    pub fn open(path: &Path, start: usize) -> anyhow::Result<Self> {
        let (log, _) = RowLog::open(path, &COLUMNS.join(","), start)?;
        Ok(Self { log })
    }

    /// Appends a row.
    pub fn append(&mut self, row: &IterationMetrics) -> anyhow::Result<()> {
        self.log.append(&row.csv())
    }
}

/// A parsed `metrics.csv`: the header and the rows as numbers.
#[derive(Debug, Clone)]
pub struct MetricsTable {
    /// Column names.
    pub columns: Vec<String>,
    /// Rows, NaN where a value did not parse.
    pub rows: Vec<Vec<f64>>,
    /// Where it was read from.
    pub path: PathBuf,
}

impl MetricsTable {
    /// Reads a `metrics.csv`.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let mut lines = text.lines();
        let columns: Vec<String> = lines
            .next()
            .context("empty metrics file")?
            .split(',')
            .map(String::from)
            .collect();
        let rows = lines
            .map(|l| l.split(',').map(|v| v.parse().unwrap_or(f64::NAN)).collect())
            .collect();
        Ok(Self {
            columns,
            rows,
            path: path.to_path_buf(),
        })
    }

    /// A column by name.
    pub fn column(&self, name: &str) -> anyhow::Result<Vec<f64>> {
        let k = self
            .columns
            .iter()
            .position(|c| c == name)
            .with_context(|| format!("{} has no column `{name}`", self.path.display()))?;
        Ok(self
            .rows
            .iter()
            .map(|r| r.get(k).copied().unwrap_or(f64::NAN))
            .collect())
    }

    /// The last row's value of a column: NaN without that column or any row
    /// (a report shows it as missing rather than failing).
    pub fn last(&self, name: &str) -> f64 {
        self.column(name)
            .ok()
            .and_then(|c| c.last().copied())
            .unwrap_or(f64::NAN)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_timing_columns_are_the_tail_from_collect_s_on() {
        assert_eq!(TIMING_COLUMNS.first(), Some(&"collect_s"));
        assert_eq!(TIMING_COLUMNS.last(), Some(&"chunk_p99_us"));
        assert_eq!(TIMING_COLUMNS.len(), 12);
        assert!(COLUMNS[..FIRST_TIMING_COLUMN].iter().all(|c| !c.ends_with("_s")));
    }
}
