//! The `learner` command: train, validate, plot, benchmark.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

use learner::source::LocalSource;
use learner::train::{train, RunOptions};
use model::config::Config;
use model::ModelKind;

/// candle allocates a fresh buffer for every op; glibc's malloc returns and
/// re-faults those pages constantly, mimalloc keeps them (measured in
/// bench/tried.md).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(name = "learner", version, about = "FAM-HGNN learner: PPO on candle")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Transport {
    Local,
    Shm,
}

#[derive(Subcommand)]
enum Command {
    /// Trains a policy, stepping the worlds in this process.
    Train {
        /// TOML config (with --resume, optional: the run directory's own is used).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run directory (default: runs/<config name>-seed<seed>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Continue the run directory's run from its latest checkpoint.
        #[arg(long)]
        resume: bool,
        /// Stop after this iteration (a budget; --resume continues).
        #[arg(long)]
        stop_after: Option<usize>,
        /// Print one line per iteration instead of a progress bar.
        #[arg(long)]
        no_progress: bool,
        /// Where transitions come from: `local` (worlds stepped in this
        /// process) or `shm` (actor processes over iceoryx2).
        #[arg(long, default_value = "local")]
        transport: Transport,
        /// With `--transport shm`: the run id, prefix of every service.
        #[arg(long)]
        run_id: Option<String>,
        /// With `--transport shm`: the number of actor processes.
        #[arg(long, default_value_t = 1)]
        actors: usize,
        /// With `--transport shm`: seconds after which a dead actor's
        /// environments are left out of the iteration (and a remote one's
        /// that is connected but has sent nothing of it).
        #[arg(long, default_value = "5", value_parser = actor::cli::seconds)]
        absent_after: std::time::Duration,
        /// With `--transport shm`: also take actors on other hosts, which
        /// connect to this Zenoh endpoint (`tls/ADDRESS:PORT` with `--tls
        /// DIR`, or `tcp/ADDRESS:PORT` with `--insecure`; needs a build with
        /// `--features zenoh`). `--actors` may then be 0.
        #[arg(long)]
        listen: Option<String>,
        /// With `--listen`: remote actor slots (ids after the local actors').
        #[arg(long, default_value_t = 1)]
        remote_actors: usize,
        /// With `--listen`: seconds to wait for the remote actors to join
        /// before the first iteration.
        #[arg(long, default_value = "30", value_parser = actor::cli::seconds)]
        join_wait: std::time::Duration,
        /// With `--listen`: how the link is secured.
        #[command(flatten)]
        link: actor::cli::LinkFlags,
    },
    /// The run's certificates for remote actors over TLS (needs a build
    /// with `--features zenoh`): `init` on the learner's host, `actor certs
    /// request` on each actor host, then `sign` here for each request.
    Certs {
        #[command(subcommand)]
        action: CertsAction,
    },
    /// Validates a run afterwards from its numbered checkpoints: writes
    /// validation.csv and checkpoints/best.safetensors as `[validation]`
    /// does during training (the run's own settings unless overridden).
    Validate {
        /// The run directory.
        #[arg(long)]
        run_dir: PathBuf,
        /// Validate every this many iterations (and the last).
        #[arg(long)]
        every: Option<usize>,
        /// Episodes per validation.
        #[arg(long)]
        episodes: Option<usize>,
        /// Obstacles in the validation scenes.
        #[arg(long)]
        obstacles: Option<usize>,
        /// Base seed of the validation scenes.
        #[arg(long)]
        scene_seed: Option<u64>,
        /// The first iteration to validate (earlier checkpoints are skipped).
        #[arg(long, default_value_t = 1)]
        from: usize,
    },
    /// Draws return and success rate against transitions (mean and spread over runs).
    ///
    /// `--run-dir A B` draws one setup's runs; `--compare paper=A,B
    /// --compare reliable=C,D` draws labelled setups side by side.
    Plot {
        /// Run directories (one or more seeds of one setup).
        #[arg(long = "run-dir", num_args = 1.., required_unless_present = "compare")]
        run_dirs: Vec<PathBuf>,
        /// A labelled setup, `LABEL=DIR[,DIR...]` (repeat it for each setup).
        #[arg(long, conflicts_with = "run_dirs")]
        compare: Vec<String>,
        /// Output PNG (default: curves.png in the first run directory).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Writes the run's page, D/report.html: curves, validation, the latest
    /// validation episode, the size transfer, the config (training rewrites
    /// it after each validation).
    Report {
        /// The run directory.
        #[arg(long)]
        run_dir: PathBuf,
    },
    /// Times one PPO minibatch step and actor-side forward passes.
    BenchUpdate {
        /// TOML config (default: the built-in SPEC values).
        #[arg(long)]
        config: Option<PathBuf>,
        /// The gradient's threads (default: the config's `ppo.threads`).
        #[arg(long)]
        threads: Option<usize>,
        /// The network (default: the config's `model.kind`), as in a config:
        /// fam-hgnn, hgnn, rgcn, fam-rgcn, gcn, fam-gcn, gat or mlp.
        #[arg(long)]
        model: Option<String>,
        /// Graphs per minibatch.
        #[arg(long, default_value_t = 2048)]
        minibatch: usize,
        /// Repetitions (the median is reported).
        #[arg(long, default_value_t = 20)]
        reps: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Latency of a chunk (actor -> learner) and of a weights broadcast
    /// (learner -> every actor), iceoryx2 against a Unix-domain socket.
    BenchTransport {
        /// Messages of each kind per transport (the first --warmup not timed).
        #[arg(long, default_value_t = 10_000)]
        messages: usize,
        /// Receivers of the weights broadcast.
        #[arg(long, default_value_t = 2)]
        actors: usize,
        /// Messages sent before the timing starts.
        #[arg(long, default_value_t = 100)]
        warmup: usize,
        /// The run id of the services (default: bench-transport-<pid>).
        #[arg(long)]
        run_id: Option<String>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Latency and throughput of a chunk from a remote actor over Zenoh,
    /// across a veth link into a network namespace (needs root; loopback
    /// TCP otherwise) and a build with `--features zenoh`.
    BenchZenoh {
        /// Chunks sent one at a time (the first --warmup not timed).
        #[arg(long, default_value_t = 2_000)]
        messages: usize,
        /// Chunks sent one at a time before the timing starts.
        #[arg(long, default_value_t = 100)]
        warmup: usize,
        /// Chunks then sent back to back, for the throughput.
        #[arg(long, default_value_t = 2_000)]
        stream: usize,
        /// Measure over loopback TCP, without a network namespace.
        #[arg(long)]
        loopback: bool,
        /// Over TLS with mutual authentication (throwaway certificates), not plain TCP.
        #[arg(long)]
        tls: bool,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The sender of bench-zenoh.
    #[command(hide = true)]
    BenchZenohPeer {
        #[arg(long)]
        connect: String,
        #[command(flatten)]
        link: actor::cli::LinkFlags,
        #[arg(long)]
        run: String,
        #[arg(long)]
        messages: usize,
        #[arg(long)]
        stream: usize,
    },
    /// Writes RESULTS.md and its plots from the experiments of scripts/reproduce.sh.
    Results {
        /// The folder of experiments (one sub-folder each, and apf.json).
        #[arg(long)]
        dir: PathBuf,
        /// A folder of the same experiments under another recipe
        /// (`reproduce.sh --config`), reported as a section of its own.
        #[arg(long = "recipe-dir")]
        recipe_dirs: Vec<PathBuf>,
        /// The markdown file to write.
        #[arg(long, default_value = "RESULTS.md")]
        out: PathBuf,
        /// Folder of the PNG plots.
        #[arg(long, default_value = "results/plots")]
        plots: PathBuf,
    },
    /// Prints a config resolved (its file's values over the SPEC defaults,
    /// validated), whole as TOML or one field's value, for scripts.
    Config {
        /// TOML config (default: the built-in SPEC values).
        #[arg(long)]
        config: Option<PathBuf>,
        /// One dotted field (`ppo.iterations`) or table (`ppo`) instead of the whole config.
        #[arg(long)]
        get: Option<String>,
    },
    /// Writes a seed study's report (scripts/seeds.sh): every seed's final
    /// checkpoint, the median, mean and IQM over seeds with intervals.
    SeedsReport {
        /// The folder of the study (one sub-folder per config, seed-K inside).
        #[arg(long)]
        dir: PathBuf,
        /// The markdown file to write.
        #[arg(long)]
        out: PathBuf,
        /// Folder of the curves' PNG (default: beside `out`).
        #[arg(long)]
        plots: Option<PathBuf>,
    },
    /// Writes BENCHMARKS.md and its plots from the measurements of scripts/bench.sh.
    BenchReport {
        /// The folder of measurements.
        #[arg(long)]
        dir: PathBuf,
        /// The markdown file to write.
        #[arg(long, default_value = "BENCHMARKS.md")]
        out: PathBuf,
        /// Folder of the PNG plots.
        #[arg(long, default_value = "bench")]
        plots: PathBuf,
        /// Hand-written notes appended as they are (what was tried).
        #[arg(long)]
        notes: Option<PathBuf>,
        /// In-process runs of the end-to-end run's config (`fam-hgnn-s*/metrics.csv`):
        /// its final success rate is set beside theirs.
        #[arg(long)]
        in_process: Option<PathBuf>,
    },
    /// A peer process of bench-transport.
    #[command(hide = true)]
    BenchTransportPeer(learner::bench::transport::PeerArgs),
    /// Collection throughput of actor processes (the learner only receiving)
    /// for each actor count and environments per actor.
    BenchCollect {
        /// TOML config (default: the built-in SPEC values).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Actor counts, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,2,3,4")]
        actors: Vec<usize>,
        /// Environments per actor, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,4")]
        envs: Vec<usize>,
        /// Steps per environment and iteration.
        #[arg(long, default_value_t = 1024)]
        steps: usize,
        /// Iterations timed per point (after one warm-up iteration).
        #[arg(long, default_value_t = 3)]
        iterations: usize,
        /// Prefix of each point's run id (default: bench-collect-<pid>).
        #[arg(long)]
        run_id: Option<String>,
        /// Print JSON (one array of points).
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum CertsAction {
    /// Creates the run's CA and the learner's certificate in DIR: ca.pem
    /// (to give each actor host), ca-key.pem and learner-key.pem (never to
    /// leave this host), learner.pem.
    Init {
        /// The folder to create them in (nothing in it is overwritten).
        #[arg(long)]
        dir: PathBuf,
        /// An address or name actor hosts connect to (repeat it for each).
        #[arg(long = "host", required = true)]
        hosts: Vec<String>,
    },
    /// Signs an actor host's request (its actor.csr) with the CA in DIR.
    Sign {
        /// The folder of `certs init`.
        #[arg(long)]
        dir: PathBuf,
        /// The actor host's actor.csr.
        #[arg(long)]
        csr: PathBuf,
        /// The certificate to write (send it to the actor host as actor.pem, with ca.pem).
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() {
    actor::log::main_of(|| run(Cli::parse()));
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Train {
            config,
            run_dir,
            resume,
            stop_after,
            no_progress,
            transport,
            run_id,
            actors,
            absent_after,
            listen,
            remote_actors,
            join_wait,
            link,
        } => {
            let (config_path, run_dir) = match (config, run_dir, resume) {
                (_, None, true) => anyhow::bail!("--resume needs the --run-dir of the run to continue"),
                (None, Some(dir), true) => {
                    let path = dir.join("config.toml");
                    anyhow::ensure!(
                        path.exists(),
                        "{} holds no run to resume (no config.toml)",
                        dir.display()
                    );
                    (path, dir)
                }
                (Some(path), dir, _) => {
                    let stem = path
                        .file_stem()
                        .map_or("run".into(), |s| s.to_string_lossy().into_owned());
                    let seed = Config::load(&path)?.run.seed;
                    let dir = dir.unwrap_or_else(|| PathBuf::from("runs").join(format!("{stem}-seed{seed}")));
                    (path, dir)
                }
                (None, _, false) => anyhow::bail!("--config is required for a new run"),
            };
            let config = Config::load(&config_path)?;
            // Before any node exists: a stop signal from here on is a clean stop.
            learner::train::stop::install()?;
            let opts = RunOptions {
                run_dir,
                resume,
                stop_after,
                progress: !no_progress,
                config_source: Config::describe_file(&config_path),
            };
            match transport {
                Transport::Local if listen.is_some() => {
                    anyhow::bail!("--listen takes remote actors beside local ones: it needs --transport shm")
                }
                Transport::Local => train(&config, &mut LocalSource::new(&config)?, &opts),
                Transport::Shm if listen.is_some() => {
                    let run_id = run_id.context("--transport shm needs --run-id")?;
                    let absent = absent_after;
                    let listen = listen.expect("matched");
                    remote_train(
                        &config,
                        &opts,
                        &run_id,
                        actors,
                        remote_actors,
                        &listen,
                        &link,
                        absent,
                        join_wait,
                    )
                }
                Transport::Shm => {
                    let run_id = run_id.context("--transport shm needs --run-id")?;
                    let absent = absent_after;
                    let mut source = learner::source::shm::ShmSource::new(&config, &run_id, actors, absent)?;
                    actor::say!("learner: run id {run_id}, {actors} actor processes");
                    train(&config, &mut source, &opts)
                }
            }
        }
        Command::Validate {
            run_dir,
            every,
            episodes,
            obstacles,
            scene_seed,
            from,
        } => {
            let mut config = Config::load(&run_dir.join("config.toml"))
                .with_context(|| format!("{} is not a run directory", run_dir.display()))?;
            let v = &mut config.validation;
            v.every = every.unwrap_or(v.every);
            v.episodes = episodes.unwrap_or(v.episodes);
            v.obstacles = obstacles.unwrap_or(v.obstacles);
            v.scene_seed = scene_seed.unwrap_or(v.scene_seed);
            config.validate()?;
            let v = &config.validation;
            actor::say!(
                "learner validate: {} every {} iterations from {from}, {} episodes at {} obstacles, scene seed {}",
                run_dir.display(),
                v.every,
                v.episodes,
                v.obstacles,
                v.scene_seed
            );
            let replayed =
                learner::train::validation::validate_checkpoints(&config, &run_dir, from, |done| {
                    actor::say!(
                        "iteration {}: success {:.0}%, return {:.1}{}",
                        done.score.iteration,
                        100.0 * done.score.success_rate,
                        done.score.mean_return,
                        if done.is_best { " (best so far)" } else { "" }
                    );
                })?;
            if !replayed.missing.is_empty() {
                actor::say!(
                    "no checkpoint for iterations {:?}: not validated",
                    replayed.missing
                );
            }
            match replayed.best {
                Some(best) => actor::say!(
                    "best: iteration {} ({:.0}% success, return {:.1}): {}",
                    best.iteration,
                    100.0 * best.success_rate,
                    best.mean_return,
                    learner::train::validation::best_checkpoint(&run_dir).display()
                ),
                None => anyhow::bail!("{} has no checkpoint due for validation", run_dir.display()),
            }
            Ok(())
        }
        Command::Plot {
            run_dirs,
            compare,
            out,
        } => {
            let groups: Vec<(String, Vec<PathBuf>)> = if compare.is_empty() {
                vec![(String::new(), run_dirs)]
            } else {
                compare
                    .iter()
                    .map(|c| {
                        let (label, dirs) = c
                            .split_once('=')
                            .with_context(|| format!("--compare {c}: write LABEL=DIR[,DIR...]"))?;
                        Ok((label.to_string(), dirs.split(',').map(PathBuf::from).collect()))
                    })
                    .collect::<anyhow::Result<_>>()?
            };
            let out = out.unwrap_or_else(|| groups[0].1[0].join("curves.png"));
            learner::report::plot::plot_groups(&groups, &out)?;
            actor::say!("wrote {}", out.display());
            Ok(())
        }
        Command::Report { run_dir } => {
            let path = learner::report::run_page::write_run_page(&run_dir)?;
            actor::say!("wrote {}", path.display());
            Ok(())
        }
        Command::BenchUpdate {
            config,
            threads,
            model,
            minibatch,
            reps,
            json,
        } => {
            let mut config = match config {
                Some(p) => Config::load(&p).context("bench-update config")?,
                None => Config::default(),
            };
            config.ppo.threads = threads.unwrap_or(config.ppo.threads);
            if let Some(name) = model {
                config.model.kind = ModelKind::ALL
                    .into_iter()
                    .find(|k| k.name() == name)
                    .with_context(|| {
                        let names: Vec<_> = ModelKind::ALL.iter().map(|k| k.name()).collect();
                        format!("--model {name}: not one of {}", names.join(", "))
                    })?;
            }
            anyhow::ensure!(
                minibatch > 0 && reps > 0,
                "--minibatch and --reps must be positive"
            );
            let r = learner::bench::update::bench_update(&config, minibatch, reps)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "minibatch step ({} graphs of {} nodes, {} gradient threads): {:.2} ms (batch {:.2}, forward \
                     and loss {:.2}, backward {:.2}, optimiser {:.2}); forward 1 / 16 / 64 graphs: {:.0} / {:.0} / \
                     {:.0} us",
                    r.minibatch,
                    r.nodes,
                    r.threads,
                    r.update_ms,
                    r.batch_ms,
                    r.forward_ms,
                    r.backward_ms,
                    r.optimizer_ms,
                    r.infer_us_b1,
                    r.infer_us_b16,
                    r.infer_us_b64
                );
            }
            Ok(())
        }
        Command::BenchTransport {
            messages,
            actors,
            warmup,
            run_id,
            json,
        } => {
            let run = run_id.unwrap_or_else(|| format!("bench-transport-{}", std::process::id()));
            let r = learner::bench::transport::run(&run, messages, actors, warmup)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                for (what, c) in [("chunk", &r.chunk), ("weights", &r.weights)] {
                    for (via, p) in [("iceoryx2", &c.iceoryx2), ("socket", &c.uds)] {
                        println!(
                            "{what:8} {via:9} p50 {:8.1} us  p99 {:8.1} us  p99.9 {:8.1} us  max {:8.1} us  ({} messages)",
                            p.p50_us, p.p99_us, p.p999_us, p.max_us, p.count
                        );
                    }
                }
            }
            Ok(())
        }
        Command::BenchZenoh {
            messages,
            warmup,
            stream,
            loopback,
            tls,
            json,
        } => bench_zenoh(messages, warmup, stream, loopback, tls, json),
        Command::BenchZenohPeer {
            connect,
            link,
            run,
            messages,
            stream,
        } => bench_zenoh_peer(&connect, &link, &run, messages, stream),
        Command::Certs { action } => certs(action),
        Command::Results {
            dir,
            recipe_dirs,
            out,
            plots,
        } => {
            let recipes: Vec<&std::path::Path> = recipe_dirs.iter().map(PathBuf::as_path).collect();
            learner::report::results::write_results(&dir, &recipes, &out, &plots)?;
            actor::say!("wrote {}", out.display());
            Ok(())
        }
        Command::Config { config, get } => {
            let resolved = match &config {
                Some(p) => Config::load(p)?,
                None => Config::default(),
            };
            match get {
                Some(field) => println!("{}", resolved.value_at(&field).map_err(anyhow::Error::msg)?),
                None => print!("{}", resolved.to_toml()),
            }
            Ok(())
        }
        Command::SeedsReport { dir, out, plots } => {
            let plots =
                plots.unwrap_or_else(|| out.parent().unwrap_or(std::path::Path::new(".")).to_path_buf());
            learner::report::seeds::write_seed_report(&dir, &out, &plots)?;
            actor::say!("wrote {}", out.display());
            Ok(())
        }
        Command::BenchReport {
            dir,
            out,
            plots,
            notes,
            in_process,
        } => {
            learner::report::benchmarks::write_report(
                &dir,
                &out,
                &plots,
                notes.as_deref(),
                in_process.as_deref(),
            )?;
            actor::say!("wrote {}", out.display());
            Ok(())
        }
        Command::BenchTransportPeer(args) => learner::bench::transport::peer(&args),
        Command::BenchCollect {
            config,
            actors,
            envs,
            steps,
            iterations,
            run_id,
            json,
        } => {
            let prefix = run_id.unwrap_or_else(|| format!("bench-collect-{}", std::process::id()));
            let config = match config {
                Some(p) => Config::load(&p).context("bench-collect config")?,
                None => Config::default(),
            };
            let actor_exe = learner::bench::collect::actor_binary()?;
            let mut points = Vec::new();
            for &a in &actors {
                for &e in &envs {
                    let p = learner::bench::collect::measure(
                        &prefix, &config, &actor_exe, a, e, steps, iterations,
                    )?;
                    if !json {
                        println!(
                            "{a} actors x {e} envs: {:.0} transitions/s (chunk p50 {:.0} us, actors waited {:.3} s per iteration)",
                            p.transitions_per_s, p.chunk_p50_us, p.actor_wait_s
                        );
                    }
                    points.push(p);
                }
            }
            if json {
                println!("{}", serde_json::to_string(&points)?);
            }
            Ok(())
        }
    }
}

/// Trains with local and remote actors.
#[cfg(feature = "zenoh")]
#[allow(clippy::too_many_arguments)]
fn remote_train(
    config: &Config,
    opts: &RunOptions,
    run_id: &str,
    local: usize,
    remote: usize,
    listen: &str,
    link: &actor::cli::LinkFlags,
    absent: std::time::Duration,
    join_wait: std::time::Duration,
) -> anyhow::Result<()> {
    use actor::process::zenoh::{LinkSecurity, TlsFiles};
    actor::process::shm::check_run_id(run_id)?;
    let security = LinkSecurity::from_flags(
        listen,
        link.tls.as_deref(),
        link.insecure,
        TlsFiles::learner,
        "`learner certs init --dir DIR --host ADDRESS` makes the learner's files",
    )?;
    let mut source = learner::source::zenoh::ZenohSource::new(
        config, run_id, local, remote, listen, &security, absent, join_wait,
    )?;
    actor::say!("learner: run id {run_id}, {local} local and {remote} remote actor processes");
    train(config, &mut source, opts)
}

#[cfg(not(feature = "zenoh"))]
#[allow(clippy::too_many_arguments)]
fn remote_train(
    _config: &Config,
    _opts: &RunOptions,
    _run_id: &str,
    _local: usize,
    _remote: usize,
    _listen: &str,
    _link: &actor::cli::LinkFlags,
    _absent: std::time::Duration,
    _join_wait: std::time::Duration,
) -> anyhow::Result<()> {
    anyhow::bail!(
        "--listen needs a learner built with Zenoh: `cargo build --release -p learner -p actor --features zenoh` \
         (scripts/launch.sh --listen does it)"
    )
}

#[cfg(feature = "zenoh")]
fn bench_zenoh(
    messages: usize,
    warmup: usize,
    stream: usize,
    loopback: bool,
    tls: bool,
    json: bool,
) -> anyhow::Result<()> {
    let r = learner::bench::zenoh::run(messages, warmup, stream, !loopback, tls)?;
    if json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        let p = &r.latency;
        println!(
            "chunk over Zenoh ({}): p50 {:.1} us  p99 {:.1} us  p99.9 {:.1} us  max {:.1} us  ({} messages); \
             back to back {:.0} chunks/s, {:.0} MB/s",
            r.link, p.p50_us, p.p99_us, p.p999_us, p.max_us, p.count, r.chunks_per_s, r.mb_per_s
        );
    }
    Ok(())
}

#[cfg(feature = "zenoh")]
fn bench_zenoh_peer(
    connect: &str,
    link: &actor::cli::LinkFlags,
    run: &str,
    messages: usize,
    stream: usize,
) -> anyhow::Result<()> {
    use actor::process::zenoh::{LinkSecurity, TlsFiles};
    let security =
        LinkSecurity::from_flags(connect, link.tls.as_deref(), link.insecure, TlsFiles::actor, "")?;
    learner::bench::zenoh::peer(connect, &security, run, messages, stream)
}

#[cfg(feature = "zenoh")]
fn certs(action: CertsAction) -> anyhow::Result<()> {
    use actor::process::certs;
    match action {
        CertsAction::Init { dir, hosts } => {
            certs::init(&dir, &hosts)?;
            actor::say!(
                "learner certs: a run CA and the learner's certificate for {} in {}. Give each actor host \
                 {}/ca.pem; keep ca-key.pem and learner-key.pem here. Then sign each host's request: \
                 learner certs sign --dir {} --csr actor.csr --out HOST.pem",
                hosts.join(", "),
                dir.display(),
                dir.display(),
                dir.display()
            );
        }
        CertsAction::Sign { dir, csr, out } => {
            let name = certs::sign(&dir, &csr, &out)?;
            actor::say!(
                "learner certs: signed {name}'s request into {}: send it to that host as actor.pem, with {}/ca.pem",
                out.display(),
                dir.display()
            );
        }
    }
    Ok(())
}

#[cfg(not(feature = "zenoh"))]
fn certs(_: CertsAction) -> anyhow::Result<()> {
    anyhow::bail!("certs needs a learner built with `--features zenoh`")
}

#[cfg(not(feature = "zenoh"))]
fn bench_zenoh(_: usize, _: usize, _: usize, _: bool, _: bool, _: bool) -> anyhow::Result<()> {
    anyhow::bail!("bench-zenoh needs a learner built with `--features zenoh`")
}

#[cfg(not(feature = "zenoh"))]
fn bench_zenoh_peer(_: &str, _: &actor::cli::LinkFlags, _: &str, _: usize, _: usize) -> anyhow::Result<()> {
    anyhow::bail!("bench-zenoh-peer needs a learner built with `--features zenoh`")
}
