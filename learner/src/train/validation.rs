//! Validation during training: the deterministic policy on scenes of its
//! own every few iterations, and the best checkpoint by it (what
//! Stable-Baselines3's `EvalCallback` does with `best_model`).
//!
//! Why: under SPEC section 8 the deterministic policy of a run moves a lot
//! from one checkpoint to the next (results/README.md); picking the
//! checkpoint to keep on validation scenes, never on the evaluation scenes
//! of the reported tables, is the honest way to choose one.
//!
//! It only observes: it steps worlds of its own and reads the weights, so
//! a run with validation on trains exactly as one with it off.
//!
//! Files of the run directory:
//! - `validation.csv`: one row per validation (the size-transfer columns of
//!   `actor eval` at one obstacle count, and whether it was the best so far);
//! - `checkpoints/best.safetensors`: the checkpoint of the best row (highest
//!   success rate, then highest mean return; the earlier one on a tie).

use std::path::{Path, PathBuf};

use actor::policy::network::NetworkPolicy;
use actor::tools::eval::{evaluate, EvalRow};
use anyhow::Context;
use model::checkpoint::Checkpoint;
use model::config::Config;
use model::ActorCritic;

use super::checkpoint::{copy_into_place, latest_checkpoint, numbered_checkpoint};
use super::row_log::RowLog;

/// The columns of `validation.csv`.
pub const COLUMNS: [&str; 10] = [
    "iteration",
    "transitions",
    "episodes",
    "success_rate",
    "reached_rate",
    "collision_rate",
    "timeout_rate",
    "out_of_map_rate",
    "mean_return",
    "best",
];

/// A validation's score: success rate first, then mean return.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    /// Fraction of episodes reached without a collision.
    pub success_rate: f64,
    /// Mean undiscounted return.
    pub mean_return: f64,
    /// The iteration it was measured after.
    pub iteration: usize,
}

impl Score {
    /// Whether `self` beats `other` (strictly: a tie keeps the earlier one).
    pub fn beats(&self, other: &Score) -> bool {
        (self.success_rate, self.mean_return) > (other.success_rate, other.mean_return)
    }
}

/// What one validation found.
#[derive(Debug, Clone)]
pub struct Validated {
    /// The evaluation's row.
    pub row: EvalRow,
    /// Its score.
    pub score: Score,
    /// The best score so far, this one included.
    pub best: Score,
    /// Whether this validation is the new best (its checkpoint is to be kept).
    pub is_best: bool,
}

/// Runs the validations of one run and keeps its `validation.csv`.
pub struct Validator {
    config: Config,
    log: RowLog,
    best: Option<Score>,
}

impl Validator {
    /// Opens the validation of a run starting after iteration `start` (0 for
    /// a new run): rows of later iterations, left by a run stopped between
    /// a validation and its checkpoint, are dropped, as `metrics.csv` drops
    /// them. `None` when the config turns validation off.
    pub fn open(config: &Config, run_dir: &Path, start: usize) -> anyhow::Result<Option<Self>> {
        if config.validation.every == 0 {
            return Ok(None);
        }
        let path = run_dir.join("validation.csv");
        let (log, kept) = RowLog::open(&path, &COLUMNS.join(","), start)?;
        let mut best: Option<Score> = None;
        for (n, line) in kept.iter().enumerate() {
            let score = parse_score(line)
                .with_context(|| format!("{} line {}: not a validation row", path.display(), n + 2))?;
            if best.is_none_or(|b| score.beats(&b)) {
                best = Some(score);
            }
        }
        Ok(Some(Self {
            config: config.clone(),
            log,
            best,
        }))
    }

    /// Whether iteration `iteration` (1-based, of the run's `total`) is one
    /// to validate after.
    pub fn is_due(&self, iteration: usize, total: usize) -> bool {
        iteration.is_multiple_of(self.config.validation.every) || iteration == total
    }

    /// Evaluates `model` deterministically on the validation scenes and
    /// appends the row.
    pub fn validate(
        &mut self,
        model: &ActorCritic,
        iteration: usize,
        transitions: u64,
    ) -> anyhow::Result<Validated> {
        let v = &self.config.validation;
        let mut policy = NetworkPolicy::from_model(model.clone(), format!("iteration {iteration}"));
        let rows = evaluate(
            &self.config,
            &mut policy,
            &[v.obstacles],
            v.episodes,
            v.scene_seed,
            // The actors wait while the learner validates: every gradient
            // thread's core is free.
            self.config.ppo.gradient_threads(),
            || {},
        )?;
        let row = rows
            .into_iter()
            .next()
            .context("an evaluation at one obstacle count")?;
        let score = Score {
            success_rate: row.success_rate,
            mean_return: row.mean_return,
            iteration,
        };
        let is_best = self.best.is_none_or(|b| score.beats(&b));
        if is_best {
            self.best = Some(score);
        }
        self.log.append(&format!(
            "{iteration},{transitions},{},{},{},{},{},{},{},{}",
            row.episodes,
            row.success_rate,
            row.reached_rate,
            row.collision_rate,
            row.timeout_rate,
            row.out_of_map_rate,
            row.mean_return,
            is_best as u8
        ))?;
        Ok(Validated {
            row,
            score,
            best: self.best.expect("set above"),
            is_best,
        })
    }
}

/// The best checkpoint of a run directory.
pub fn best_checkpoint(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints").join("best.safetensors")
}

/// What [`validate_checkpoints`] did.
#[derive(Debug, Clone)]
pub struct Replayed {
    /// Iterations due whose checkpoint is not in the run directory.
    pub missing: Vec<usize>,
    /// The best of the validations, if any.
    pub best: Option<Score>,
}

/// Validates a finished (or stopped) run afterwards, from its numbered
/// checkpoints of iteration `first` on (1: all) up to its latest one: the
/// same rows and the same best checkpoint as validation during training
/// would have given, for a run trained without it or to try other
/// validation settings (`config.validation`), such as every iteration of a
/// run's late part. Rewrites `validation.csv` and
/// `checkpoints/best.safetensors`; `on_row` sees each row as it is measured.
pub fn validate_checkpoints(
    config: &Config,
    run_dir: &Path,
    first: usize,
    mut on_row: impl FnMut(&Validated),
) -> anyhow::Result<Replayed> {
    if config.validation.every == 0 {
        anyhow::bail!("validation.every is 0: nothing to validate");
    }
    let latest = latest_checkpoint(run_dir);
    let last: usize = Checkpoint::load(&latest)?
        .metadata
        .get("iteration")
        .and_then(|i| i.parse().ok())
        .with_context(|| format!("{} names no iteration", latest.display()))?;
    // Checked before `Validator::open` rewrites validation.csv: a range
    // with no checkpoint in it would leave the run an empty file.
    if !(1..=last).contains(&first) {
        anyhow::bail!(
            "the first iteration to validate is {first}: this run's checkpoints are iterations 1 to {last}"
        );
    }
    let mut validator = Validator::open(config, run_dir, 0)?.expect("validation is on");
    let total = config.ppo.iterations;
    let mut replayed = Replayed {
        missing: Vec::new(),
        best: None,
    };
    let model = ActorCritic::new(&config.model)?;
    for iteration in first..=last {
        if !validator.is_due(iteration, total) {
            continue;
        }
        let path = numbered_checkpoint(run_dir, iteration);
        if !path.exists() {
            replayed.missing.push(iteration);
            continue;
        }
        let ckpt = Checkpoint::load(&path)?;
        ckpt.load_evaluated(config, &model.params)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let transitions = ckpt
            .metadata
            .get("transitions")
            .and_then(|t| t.parse().ok())
            .unwrap_or(0);
        let done = validator.validate(&model, iteration, transitions)?;
        if done.is_best {
            copy_into_place(&path, &best_checkpoint(run_dir))?;
        }
        on_row(&done);
        replayed.best = Some(done.best);
    }
    Ok(replayed)
}

fn parse_score(line: &str) -> Option<Score> {
    let cells: Vec<&str> = line.split(',').collect();
    if cells.len() != COLUMNS.len() {
        return None;
    }
    Some(Score {
        iteration: cells[0].parse().ok()?,
        success_rate: cells[3].parse().ok()?,
        mean_return: cells[8].parse().ok()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(success_rate: f64, mean_return: f64, iteration: usize) -> Score {
        Score {
            success_rate,
            mean_return,
            iteration,
        }
    }

    #[test]
    fn success_ranks_first_then_return_and_a_tie_keeps_the_earlier() {
        assert!(score(0.9, 10.0, 2).beats(&score(0.8, 100.0, 1)));
        assert!(score(0.9, 11.0, 2).beats(&score(0.9, 10.0, 1)));
        assert!(!score(0.9, 10.0, 2).beats(&score(0.9, 10.0, 1)));
        assert!(!score(0.7, 200.0, 2).beats(&score(0.8, 1.0, 1)));
    }

    #[test]
    fn a_reopened_validation_keeps_earlier_rows_and_their_best() {
        let dir = std::env::temp_dir().join(format!("validation-reopen-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut config = Config::default();
        config.validation.every = 1;
        config.validation.episodes = 2;
        config.validation.obstacles = 3;
        let model = ActorCritic::new(&config.model).unwrap();
        let mut v = Validator::open(&config, &dir, 0).unwrap().unwrap();
        let first = v.validate(&model, 1, 100).unwrap();
        assert!(first.is_best, "the first validation is the best so far");
        let second = v.validate(&model, 2, 200).unwrap();
        assert_eq!(first.row, second.row, "the same weights on the same scenes");
        assert!(!second.is_best, "a tie keeps the earlier checkpoint");
        assert_eq!(second.best.iteration, 1);
        drop(v);
        // Resuming after iteration 1 drops the row of iteration 2 and keeps
        // iteration 1 as the best to beat.
        let mut v = Validator::open(&config, &dir, 1).unwrap().unwrap();
        let text = std::fs::read_to_string(dir.join("validation.csv")).unwrap();
        assert_eq!(text.lines().count(), 2, "{text}");
        let again = v.validate(&model, 2, 200).unwrap();
        assert!(!again.is_best);
        assert_eq!(again.best.iteration, 1);
        config.validation.every = 0;
        assert!(Validator::open(&config, &dir, 2).unwrap().is_none());
        std::fs::write(
            dir.join("validation.csv"),
            format!("{}\n1,2,3\n", COLUMNS.join(",")),
        )
        .unwrap();
        config.validation.every = 1;
        let err = Validator::open(&config, &dir, 1)
            .err()
            .expect("a malformed row is refused");
        assert!(err.to_string().contains("line 2"), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
