//! The training loop: collect, estimate advantages, update, report, checkpoint.
//!
//! A run directory holds everything of a run:
//! - `config.toml`: the resolved config (every value, defaults included);
//! - `metrics.csv`: one row per iteration;
//! - `train.log`: the seed and config at the start, then one line per iteration;
//! - `checkpoints/latest.safetensors` (and `iter-NNNNN.safetensors` every
//!   `run.checkpoint_every` iterations): weights, Adam's moments, and the
//!   trainer's state (iteration, RNG, the environments mid-episode), so that
//!   `--resume` continues exactly where the checkpoint left off;
//! - with `[validation]` on, `validation.csv` and `checkpoints/best.safetensors`
//!   (see [`super::validation`]).

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};
use model::config::Config;
use model::ActorCritic;

use super::checkpoint::{
    copy_into_place, latest_checkpoint, newest_resumable, numbered_checkpoint, write_into_place, Run,
};
use super::lock::RunLock;
use super::metrics::{IterationMetrics, MetricsFile, COLUMNS};
use super::stop::{self, Interrupted};
use super::tensorboard::EventWriter;
use super::validation::{best_checkpoint, Validator};
use crate::ppo;
use crate::ppo::rollout::{explained_variance, RolloutBuffer};
use crate::report::run_page::write_run_page;
use crate::source::TransitionSource;

/// Episodes in the moving window of the reported return and success rate.
pub const EPISODE_WINDOW: usize = 100;

/// Where a run lives and how far it should go this time.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Continue from the run directory's latest checkpoint.
    pub resume: bool,
    /// Stop after this iteration even if the config asks for more (a budget;
    /// `--resume` goes on from there).
    pub stop_after: Option<usize>,
    /// Show a progress bar.
    pub progress: bool,
    /// Where the config came from, as the first log line says it
    /// ([`Config::describe_file`]).
    pub config_source: String,
}

/// Opens the run directory for this learner: locked, and either a fresh run
/// or the state to resume. Nothing is created for a `--resume` of a
/// directory that holds no run, and a fresh run never overwrites one.
fn open_run(
    config: &Config,
    source: &mut dyn TransitionSource,
    opts: &RunOptions,
) -> anyhow::Result<(RunLock, Run)> {
    let dir = &opts.run_dir;
    let config_path = dir.join("config.toml");
    if opts.resume {
        if !config_path.exists() {
            bail!("{} holds no run to resume (no config.toml)", dir.display());
        }
        let lock = RunLock::acquire(dir)?;
        let saved =
            Config::load(&config_path).with_context(|| format!("cannot resume from {}", dir.display()))?;
        if let Some(field) = saved.first_difference(config) {
            bail!(
                "{} holds another config than the one given (`{field}` differs); resume with the run's own config",
                config_path.display()
            );
        }
        let run = match newest_resumable(dir)? {
            Some((path, ckpt)) => {
                if path != latest_checkpoint(dir) {
                    actor::say!(
                        "learner: {} is missing or unreadable; resuming from {}",
                        latest_checkpoint(dir).display(),
                        path.display()
                    );
                }
                Run::load(&path, &ckpt, config, source)?
            }
            None => {
                actor::say!(
                    "learner: {} has no checkpoint yet; the run starts again from iteration 0",
                    dir.display()
                );
                Run::fresh(config, source)?
            }
        };
        return Ok((lock, run));
    }
    std::fs::create_dir_all(dir.join("checkpoints"))
        .with_context(|| format!("cannot create {}", dir.display()))?;
    let lock = RunLock::acquire(dir)?;
    let holds_a_run =
        config_path.exists() || dir.join("metrics.csv").exists() || newest_resumable(dir)?.is_some();
    if holds_a_run {
        bail!(
            "{} already holds a run: pass --resume to continue it, or choose another --run-dir",
            dir.display()
        );
    }
    write_into_place(&config_path, config.to_toml())?;
    Ok((lock, Run::fresh(config, source)?))
}

/// Trains `config` with transitions from `source`, in `opts.run_dir`.
///
/// A stop signal (Ctrl-C, SIGTERM) ends the run after a checkpoint of the
/// last complete iteration, from which `--resume` continues; a diverged
/// update (a NaN or an infinity in its loss, KL or gradient) ends it with an
/// error naming the iteration, and nothing of that iteration is saved.
pub fn train(config: &Config, source: &mut dyn TransitionSource, opts: &RunOptions) -> anyhow::Result<()> {
    let dir = &opts.run_dir;
    let (_lock, mut run) = open_run(config, source, opts)?;
    stop::install()?;
    let mut metrics = MetricsFile::open(&dir.join("metrics.csv"), run.state.iteration)?;
    let mut events = EventWriter::create(dir)?;
    events.text(
        run.state.transitions,
        "config",
        &format!(
            "Seed {}, config {}:\n\n```toml\n{}```",
            config.run.seed,
            opts.config_source,
            config.to_toml()
        ),
    )?;
    let mut validator = Validator::open(config, dir, run.state.iteration)?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("train.log"))?;
    // The gradient's thread count decides the summation order: said with the seed.
    let threads = config.ppo.gradient_threads();
    let header = format!(
        "{} run: seed {}, {threads} gradient threads, from iteration {}, config {}\n{}",
        if opts.resume { "resumed" } else { "new" },
        config.run.seed,
        run.state.iteration,
        opts.config_source,
        config.to_toml()
    );
    log.write_all(header.as_bytes())?;
    actor::say!(
        "learner: config {}; seed {}; {threads} gradient threads; run {} from iteration {}",
        opts.config_source,
        config.run.seed,
        dir.display(),
        run.state.iteration
    );

    let total = config.ppo.iterations;
    let last = opts.stop_after.map_or(total, |s| s.min(total));
    let bar = if opts.progress {
        ProgressBar::new(total as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} it  {msg}  [{elapsed}, ETA {eta}]")
            .expect("a valid template"),
    );
    bar.set_position(run.state.iteration as u64);

    let n_nodes = config.world.max_obstacles() + 2;
    let mut buffer = RolloutBuffer::new(config.ppo.n_envs, config.ppo.n_steps, n_nodes);
    // The iteration of the newest checkpoint on disk.
    let mut checkpointed = run.state.iteration;
    // What validation plays where the run keeps a moving average: the average.
    let averaged = match run.ema {
        Some(_) => Some(ActorCritic::new(&config.model)?),
        None => None,
    };
    while run.state.iteration < last {
        let started = Instant::now();
        // The source as the last complete iteration left it: what a stop
        // during this collection checkpoints.
        let source_before = source.save_state()?;
        let collected = match source.collect(&run.model, run.state.iteration as u64, &mut buffer) {
            Err(e) if e.is::<Interrupted>() => {
                // A source stops only on a termination request, whichever
                // handler saw it first.
                stop::request();
                run.state.source = source_before;
                break;
            }
            other => other?,
        };
        let update_start = Instant::now();
        let (adv, returns) = buffer.advantages_and_returns(config.ppo.gamma, config.ppo.gae_lambda);
        run.adam.lr = ppo::learning_rate(&config.ppo, run.state.iteration);
        let clamp =
            ppo::LogStdClamp::new(&run.model, ppo::log_std_ceiling(&config.ppo, run.state.iteration))?;
        let stats = ppo::update(
            &run.model,
            &mut run.adam,
            &buffer,
            &adv,
            &returns,
            &config.ppo,
            clamp.as_ref(),
            &mut run.state.rng,
        )
        .with_context(|| {
            format!(
                "iteration {} stopped the run; its last finite checkpoint is {} (iteration {checkpointed})",
                run.state.iteration + 1,
                latest_checkpoint(dir).display()
            )
        })?;
        run.update_obs_norm(&buffer)?;
        run.update_ema()?;
        let update_seconds = update_start.elapsed().as_secs_f64();
        let s = &mut run.state;
        s.iteration += 1;
        let active = buffer.active_indices();
        s.transitions += active.len() as u64;
        s.episodes += collected.episodes.len() as u64;
        for e in collected.episodes {
            s.window.push_back(e);
            if s.window.len() > EPISODE_WINDOW {
                s.window.pop_front();
            }
        }
        let seconds = started.elapsed().as_secs_f64();
        s.wall_seconds += seconds;
        let row = IterationMetrics::new(
            s.iteration,
            s.transitions,
            s.episodes,
            &s.window,
            &stats,
            explained_variance(
                &active.iter().map(|&i| buffer.values[i]).collect::<Vec<_>>(),
                &active.iter().map(|&i| returns[i]).collect::<Vec<_>>(),
            ),
            collected.seconds,
            update_seconds,
            active.len() as f64 / seconds,
            s.wall_seconds,
            collected.transport.clone(),
            collected.rejected.iter().map(|r| r.chunks).sum(),
        );
        metrics.append(&row)?;
        let csv = row.csv();
        let values: Vec<(String, f32)> = COLUMNS
            .iter()
            .zip(csv.split(','))
            .map(|(c, v)| (format!("train/{c}"), v.parse().unwrap_or(f32::NAN)))
            .collect();
        events.scalars(row.transitions, values.iter().map(|(t, v)| (t.as_str(), *v)))?;
        writeln!(log, "{}", row.summary())?;
        bar.set_position(s.iteration as u64);
        bar.set_message(format!(
            "{:.0} transitions/s, return {}, success {}",
            row.transitions_per_s,
            row.return_text(),
            row.success_text()
        ));
        if !opts.progress {
            actor::say!("{}", row.summary());
        }
        for r in &collected.rejected {
            let note = format!(
                "iteration {}: refused {} chunks of {} (the first: {})",
                row.iteration,
                r.chunks,
                r.actor
                    .map_or("an unknown actor".to_string(), |a| format!("actor {a}")),
                r.reason
            );
            writeln!(log, "{note}")?;
            actor::say!("learner: {note}");
        }
        if collected.stale_dropped > 0 || !collected.missing_envs.is_empty() {
            let note = format!(
                "iteration {}: dropped {} stale chunks; environments without transitions: {:?}",
                row.iteration, collected.stale_dropped, collected.missing_envs
            );
            writeln!(log, "{note}")?;
            actor::say!("{note}");
        }

        let iteration = run.state.iteration;
        // This iteration's checkpoint once serialised (as the new best), so
        // that the numbered one below is a copy of it, not a second encoding.
        let mut saved_best = false;
        let mut validated = false;
        // Before the checkpoint: a checkpoint after iteration k implies that
        // its validation is in validation.csv (a resume redoes both otherwise).
        if let Some(v) = validator.as_mut().filter(|v| v.is_due(iteration, total)) {
            let started = Instant::now();
            let evaluated = match (&averaged, &run.ema) {
                (Some(model), Some(ema)) => {
                    model.params.set_flat(ema)?;
                    model
                }
                _ => &run.model,
            };
            let done = v.validate(evaluated, iteration, run.state.transitions)?;
            events.scalars(
                run.state.transitions,
                [
                    ("validation/success_rate", done.row.success_rate as f32),
                    ("validation/mean_return", done.row.mean_return as f32),
                ],
            )?;
            if done.is_best {
                run.state.source = source.save_state()?;
                run.save(&best_checkpoint(dir))?;
                saved_best = true;
            }
            let note = format!(
                "validation after iteration {iteration}: success {:.0}%, return {:.1} at {} obstacles, {} episodes{} ({:.1} s)",
                100.0 * done.row.success_rate,
                done.row.mean_return,
                done.row.obstacles,
                done.row.episodes,
                if done.is_best {
                    ", the best so far: checkpoints/best.safetensors".to_string()
                } else {
                    format!(
                        "; best {:.0}% after iteration {}",
                        100.0 * done.best.success_rate,
                        done.best.iteration
                    )
                },
                started.elapsed().as_secs_f64()
            );
            writeln!(log, "{note}")?;
            if opts.progress {
                bar.println(&note);
            } else {
                actor::say!("{note}");
            }
            validated = true;
        }
        let stopping = stop::requested();
        if iteration % config.run.checkpoint_every == 0 || iteration == last || stopping {
            let numbered = numbered_checkpoint(dir, iteration);
            if saved_best {
                copy_into_place(&best_checkpoint(dir), &numbered)?;
            } else {
                run.state.source = source.save_state()?;
                run.save(&numbered)?;
            }
            copy_into_place(&numbered, &latest_checkpoint(dir))?;
            checkpointed = iteration;
        }
        // The run page shows the run live, after each validation and its
        // checkpoint; a page that cannot be drawn is said, and training goes on.
        if validated {
            if let Err(e) = write_run_page(dir) {
                actor::say!(
                    "learner: cannot write {}: {e:#}",
                    dir.join("report.html").display()
                );
            }
        }
        if stopping {
            break;
        }
    }
    bar.finish();
    if stop::requested() {
        // A stop during a collection abandoned it: the last complete
        // iteration (whose source state was kept) may still need its checkpoint.
        if checkpointed < run.state.iteration {
            let numbered = numbered_checkpoint(dir, run.state.iteration);
            run.save(&numbered)?;
            copy_into_place(&numbered, &latest_checkpoint(dir))?;
        }
        let note = format!(
            "stopped by a signal after iteration {} of {total}: checkpoint {}; --resume continues from it",
            run.state.iteration,
            latest_checkpoint(dir).display()
        );
        writeln!(log, "{note}")?;
        actor::say!("learner: {note}");
    } else {
        writeln!(log, "stopped after iteration {} of {total}", run.state.iteration)?;
    }
    source.finish()?;
    Ok(())
}
