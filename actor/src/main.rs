//! The `actor` command: FAM on given scenes, policy evaluation, world
//! benchmarks and episode rendering.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use actor::policy::apf::Apf;
use actor::policy::network::{ActionMode, NetworkPolicy, Weights};
use actor::policy::Policy;
use actor::tools::eval::{evaluate, EvalRow};
use actor::world::fam::Fam;
use model::config::{check_obstacle_count, Config};

/// candle allocates a fresh buffer for every op; glibc's malloc returns and
/// re-faults those pages constantly, mimalloc keeps them (measured in
/// bench/tried.md).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "actor",
    version,
    about = "FAM-HGNN actor: the obstacle-avoidance world, FAM, APF"
)]
struct Cli {
    /// TOML config (default: the built-in SPEC values, as in configs/paper.toml).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Computes x1, x2 and the attention of every edge of scenes in the
    /// format of shared/fam_vectors.json; prints the same JSON to stdout.
    Fam {
        /// JSON file with `{"scenes": [{"nodes": [[px, py, vx, vy, hx, hy], ...]}]}`.
        #[arg(long)]
        input: PathBuf,
    },
    /// Evaluates a policy over obstacle counts (the size-transfer table).
    Eval {
        /// `apf`, or the path of a trained checkpoint.
        #[arg(long)]
        policy: String,
        /// Comma-separated obstacle counts.
        #[arg(long, value_delimiter = ',', default_value = "3,5,7,9,11,13")]
        obstacles: Vec<usize>,
        /// Episodes per obstacle count.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Evaluation seed; episode seeds derive from it, the count and the index.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// How a checkpoint acts: `mean`, the SPEC's deterministic policy, or
        /// `sample`, the clipped Gaussian sample (SB3's `predict` default).
        #[arg(long, value_enum, default_value = "mean")]
        mode: ActionMode,
        /// Which weights a checkpoint plays: `evaluated`, the policy its run
        /// validated (the weights' moving average where the run kept one), or
        /// `trained`, the weights the actors collected with.
        #[arg(long, value_enum, default_value = "evaluated")]
        weights: Weights,
        /// Threads the episodes run on (default: one per core); the rows are
        /// the same for every count.
        #[arg(long)]
        threads: Option<usize>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Measures world steps per second on one thread, alone and with FAM.
    BenchEnv {
        /// Obstacle count.
        #[arg(long, default_value_t = 7)]
        obstacles: usize,
        /// Seconds per measurement.
        #[arg(long, default_value = "3", value_parser = actor::cli::positive_seconds)]
        seconds: std::time::Duration,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Runs one actor process of a run: steps its share of the environments
    /// with the learner's weights and sends the transitions over shared memory.
    Run {
        /// The run id (the learner's `--run-id`): prefix of every service.
        #[arg(long)]
        run: String,
        /// This actor's index, `0..actors`.
        #[arg(long)]
        actor_id: usize,
        /// Actor processes in the run.
        #[arg(long)]
        actors: usize,
        /// Seconds to wait for a learner that has not appeared yet.
        #[arg(long, default_value = "30", value_parser = actor::cli::seconds)]
        startup_timeout: std::time::Duration,
        /// Claim another payload layout version (a test hook for the mismatch check).
        #[arg(long, hide = true)]
        layout_version: Option<u32>,
        /// Also send one malformed chunk per iteration (a test hook for the
        /// learner's chunk check).
        #[arg(long, hide = true)]
        poison: bool,
    },
    /// Runs one actor on this host for a learner on another (over Zenoh;
    /// needs a build with `--features zenoh`): the learner hands it a slot,
    /// the run id and the run's config.
    Connect {
        /// The learner's `--listen` endpoint: `tls/ADDRESS:PORT` (with
        /// `--tls DIR`) or `tcp/ADDRESS:PORT` (with `--insecure`).
        #[arg(long)]
        connect: String,
        /// How the link is secured.
        #[command(flatten)]
        link: actor::cli::LinkFlags,
        /// Seconds to keep trying to join, and to wait for a learner gone
        /// silent (its link may come back), before giving up.
        #[arg(long, default_value = "60", value_parser = actor::cli::seconds)]
        learner_timeout: std::time::Duration,
        /// Also put one malformed chunk per iteration (a test hook for the
        /// learner's chunk check).
        #[arg(long, hide = true)]
        poison: bool,
        /// Put no chunk of this weights version or a later one until the
        /// session is renewed (a test hook: a data path that broke while the
        /// weights still arrive).
        #[arg(long, hide = true)]
        withhold_from: Option<u64>,
    },
    /// This host's key and certificate request for a learner over TLS
    /// (needs a build with `--features zenoh`): send DIR/actor.csr to the
    /// learner's host (`learner certs sign`) and put what comes back, the
    /// signed certificate as DIR/actor.pem and the run's ca.pem, beside it.
    Certs {
        #[command(subcommand)]
        action: CertsAction,
    },
    /// What a host that reaches a learner's endpoint receives in a while,
    /// as JSON, without joining (a test hook).
    #[command(hide = true)]
    Probe {
        #[arg(long)]
        connect: String,
        #[command(flatten)]
        link: actor::cli::LinkFlags,
        /// Over TLS, present no certificate (as a stranger's client would),
        /// trusting the learner's by this CA file.
        #[arg(long, conflicts_with_all = ["tls", "insecure"])]
        no_certificate_trusting: Option<std::path::PathBuf>,
        #[arg(long, default_value = "5", value_parser = actor::cli::seconds)]
        listen_for: std::time::Duration,
    },
    /// Removes what the dead processes of a run left in shared memory.
    Cleanup {
        /// The run id (launch.sh prints it).
        #[arg(long)]
        run: String,
    },
    /// Draws one episode as an SVG.
    Render {
        #[command(flatten)]
        episode: EpisodeArgs,
        /// Output file: `.svg` (the path and a few moments' attention) or
        /// `.gif` (the episode animated).
        #[arg(long)]
        out: PathBuf,
        /// With a `.gif`: a frame every this many steps.
        #[arg(long, default_value_t = 12)]
        every: usize,
    },
    /// The FAM attention of the robot's edges at one step of an episode,
    /// rule by rule, and the policy's action there.
    Explain {
        #[command(flatten)]
        episode: EpisodeArgs,
        /// The step to explain (0: the episode's first observation).
        #[arg(long, default_value_t = 0)]
        step: u32,
        /// Only the edges between the robot and its nearest obstacle.
        #[arg(long)]
        nearest: bool,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// One episode of a policy, as `render` and `explain` take it.
#[derive(clap::Args)]
struct EpisodeArgs {
    /// `apf`, or the path of a trained checkpoint.
    #[arg(long)]
    policy: String,
    /// Obstacle count.
    #[arg(long, default_value_t = 7)]
    obstacles: usize,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn main() {
    actor::log::main_of(|| run(Cli::parse()));
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let config = match &cli.config {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    };
    let config_name = cli.config.as_ref().map_or_else(
        || "built-in SPEC defaults".to_string(),
        |p| Config::describe_file(p),
    );
    match cli.command {
        Command::Fam { input } => {
            let text = std::fs::read_to_string(&input)
                .with_context(|| format!("cannot read {}", input.display()))?;
            let scenes =
                serde_json::from_str(&text).with_context(|| format!("{} is not JSON", input.display()))?;
            let out = actor::tools::fam_io::annotate_scenes(&Fam::new(&config.fam), scenes)?;
            let mut stdout = std::io::stdout().lock();
            serde_json::to_writer(&mut stdout, &out)?;
            writeln!(stdout)?;
        }
        Command::Eval {
            policy,
            obstacles,
            episodes,
            seed,
            mode,
            weights,
            threads,
            json,
        } => {
            let threads = match threads {
                Some(0) => bail!("--threads must be at least 1"),
                Some(t) => t,
                None => std::thread::available_parallelism().map_or(1, |n| n.get()),
            };
            if weights == Weights::Trained && policy == "apf" {
                bail!("--weights trained needs a trained policy, not APF");
            }
            for &n in &obstacles {
                check_obstacle_count("--obstacles", n)?;
            }
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            // Without --config a checkpoint acts in the world it was trained in.
            let config = match (&cli.config, policy.as_str()) {
                (None, path) if path != "apf" => {
                    let (_, trained) = NetworkPolicy::load(std::path::Path::new(path))?;
                    actor::say!(
                        "actor eval: policy {path}, seed {seed}, mode {mode:?}, weights {weights:?}, config the checkpoint's own"
                    );
                    trained
                }
                _ => {
                    actor::say!(
                        "actor eval: policy {policy}, seed {seed}, mode {mode:?}, config {config_name}"
                    );
                    config
                }
            };
            let mut policy = load_policy(&policy, &config, mode, weights)?;
            let bar = if json {
                ProgressBar::hidden()
            } else {
                progress_bar((obstacles.len() * episodes) as u64)
            };
            for &n in &obstacles {
                policy.check_obstacles(n)?;
            }
            // One count at a time, so that the rows that finished are shown
            // even where a later one fails.
            let mut rows = Vec::new();
            let mut failure = None;
            for &n in &obstacles {
                match evaluate(&config, policy.as_mut(), &[n], episodes, seed, threads, || {
                    bar.inc(1)
                }) {
                    Ok(row) => rows.extend(row),
                    Err(e) => {
                        failure = Some(e.context(format!("evaluating at {n} obstacles")));
                        break;
                    }
                }
            }
            bar.finish_and_clear();
            if json {
                let report = serde_json::json!({"policy": policy.name(), "mode": mode, "weights": weights, "seed": seed, "rows": rows});
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print_table(&policy.name(), &rows);
            }
            if let Some(e) = failure {
                return Err(e);
            }
        }
        Command::BenchEnv {
            obstacles,
            seconds,
            json,
        } => {
            check_obstacle_count("--obstacles", obstacles)?;
            let r = actor::tools::bench::bench_env(&config, obstacles, seconds)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{} obstacles, one thread: world {:.0} steps/s, world + graph + FAM {:.0} steps/s",
                    r.obstacles, r.env_steps_per_s, r.env_fam_steps_per_s
                );
            }
        }
        Command::Run {
            run,
            actor_id,
            actors,
            startup_timeout,
            layout_version,
            poison,
        } => {
            actor::process::shm::check_run_id(&run)?;
            let opts = actor::process::shm::ActorOptions {
                run,
                actor_id,
                actors,
                startup_timeout,
                layout_version: layout_version.unwrap_or(shm_types::LAYOUT_VERSION),
                poison,
            };
            actor::say!("actor run: config {config_name}");
            let r = actor::process::shm::run_actor(&config, &opts);
            actor::process::shm::in_actor(r, &opts)?;
        }
        Command::Connect {
            connect,
            link,
            learner_timeout,
            poison,
            withhold_from,
        } => connect_remote(connect, &link, learner_timeout, poison, withhold_from)?,
        Command::Certs { action } => certs(action)?,
        Command::Probe {
            connect,
            link,
            no_certificate_trusting,
            listen_for,
        } => probe(&connect, &link, no_certificate_trusting, listen_for)?,
        Command::Cleanup { run } => {
            actor::process::shm::check_run_id(&run)?;
            let removed = actor::process::transport::cleanup_run(&run)?;
            actor::say!("actor cleanup: removed the resources of {removed} dead processes of run {run}");
        }
        Command::Render {
            episode:
                EpisodeArgs {
                    policy,
                    obstacles,
                    seed,
                },
            out,
            every,
        } => {
            check_obstacle_count("--obstacles", obstacles)?;
            let extension = out.extension().and_then(|e| e.to_str()).unwrap_or("");
            if !matches!(extension, "svg" | "gif") {
                bail!(
                    "--out {}: the format follows the extension, .svg or .gif",
                    out.display()
                );
            }
            actor::say!("actor render: policy {policy}, seed {seed}, config {config_name}");
            let mut config = config;
            config.world.obstacles = obstacles;
            let mut policy = load_policy(&policy, &config, ActionMode::Mean, Weights::Evaluated)?;
            policy.check_obstacles(obstacles)?;
            let (bytes, outcome, what) = if extension == "gif" {
                let (gif, outcome, frames) =
                    actor::tools::render::render_gif(&config, policy.as_mut(), seed, every)?;
                (gif, outcome, format!("{frames} frames"))
            } else {
                let (svg, outcome) = actor::tools::render::render_episode(&config, policy.as_mut(), seed)?;
                (svg.into_bytes(), outcome, "the path".to_string())
            };
            std::fs::write(&out, bytes).with_context(|| format!("cannot write {}", out.display()))?;
            actor::say!(
                "wrote {} ({what}): {:?} after {} steps, return {:.2}",
                out.display(),
                outcome.cause,
                outcome.steps,
                outcome.episode_return
            );
        }
        Command::Explain {
            episode:
                EpisodeArgs {
                    policy,
                    obstacles,
                    seed,
                },
            step,
            nearest,
            json,
        } => {
            check_obstacle_count("--obstacles", obstacles)?;
            actor::say!("actor explain: policy {policy}, seed {seed}, step {step}, config {config_name}");
            let mut config = config;
            config.world.obstacles = obstacles;
            let mut policy = load_policy(&policy, &config, ActionMode::Mean, Weights::Evaluated)?;
            policy.check_obstacles(obstacles)?;
            let x = actor::tools::explain::explain(&config, policy.as_mut(), seed, step)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&x)?);
            } else {
                print!("{}", x.to_text(nearest));
            }
        }
    }
    Ok(())
}

/// `apf`, or a checkpoint file (its `weights`) acting in `mode`. A
/// checkpoint acts in the world of `config`.
fn load_policy(
    name: &str,
    config: &Config,
    mode: ActionMode,
    weights: Weights,
) -> anyhow::Result<Box<dyn Policy>> {
    match name {
        "apf" if mode == ActionMode::Sample => {
            bail!("--mode sample needs a trained policy; APF is deterministic")
        }
        "apf" => Ok(Box::new(Apf::new(&config.apf, &config.world))),
        path => {
            let path = std::path::Path::new(path);
            if !path.exists() {
                bail!(
                    "unknown policy `{}`: neither `apf` nor an existing checkpoint file",
                    path.display()
                );
            }
            let (policy, _trained_with) = NetworkPolicy::load_weights(path, weights)?;
            Ok(Box::new(policy.with_mode(mode)))
        }
    }
}

fn progress_bar(total: u64) -> ProgressBar {
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {elapsed} (eta {eta})")
            .expect("a valid template"),
    );
    bar
}

fn print_table(policy: &str, rows: &[EvalRow]) {
    println!("policy: {policy}");
    println!(
        "{:>9} {:>8} {:>8} {:>15} {:>8} {:>9} {:>8} {:>10} {:>11} {:>13}",
        "obstacles",
        "episodes",
        "success",
        "95% interval",
        "reached",
        "collided",
        "timeout",
        "out-of-map",
        "mean return",
        "steps (succ.)"
    );
    for r in rows {
        let interval = format!("{:.1}-{:.1}%", 100.0 * r.success_ci[0], 100.0 * r.success_ci[1]);
        let steps = r
            .mean_steps_success
            .map_or("-".to_string(), |s| format!("{s:.0}"));
        println!(
            "{:>9} {:>8} {:>7.1}% {:>15} {:>7.1}% {:>8.1}% {:>7.1}% {:>9.1}% {:>11.2} {:>13}",
            r.obstacles,
            r.episodes,
            100.0 * r.success_rate,
            interval,
            100.0 * r.reached_rate,
            100.0 * r.collision_rate,
            100.0 * r.timeout_rate,
            100.0 * r.out_of_map_rate,
            r.mean_return,
            steps
        );
    }
}

#[derive(Subcommand)]
enum CertsAction {
    /// Creates DIR/actor-key.pem (never to leave this host) and
    /// DIR/actor.csr (to send to the learner's host).
    Request {
        /// The folder to create them in (nothing in it is overwritten).
        #[arg(long)]
        dir: std::path::PathBuf,
        /// This host's name in its certificate.
        #[arg(long)]
        name: String,
    },
}

/// The learner's endpoint, with the actor side's files of `--tls DIR`.
#[cfg(feature = "zenoh")]
fn actor_security(
    connect: &str,
    link: &actor::cli::LinkFlags,
) -> anyhow::Result<actor::process::zenoh::LinkSecurity> {
    use actor::process::zenoh::{LinkSecurity, TlsFiles};
    LinkSecurity::from_flags(
        connect,
        link.tls.as_deref(),
        link.insecure,
        TlsFiles::actor,
        "`actor certs request --dir DIR --name HOST` makes the key and the request; the learner's host signs \
         the request into actor.pem and gives ca.pem",
    )
}

#[cfg(feature = "zenoh")]
fn certs(action: CertsAction) -> anyhow::Result<()> {
    match action {
        CertsAction::Request { dir, name } => {
            let csr = actor::process::certs::request(&dir, &name)?;
            actor::say!(
                "actor certs: {name}'s key and request in {}. Send {} to the learner's host (learner certs sign \
                 --csr ...), then put the certificate it returns at {}/actor.pem and the run's ca.pem at {}/ca.pem",
                dir.display(),
                csr.display(),
                dir.display(),
                dir.display()
            );
            Ok(())
        }
    }
}

#[cfg(feature = "zenoh")]
fn probe(
    connect: &str,
    link: &actor::cli::LinkFlags,
    no_certificate_trusting: Option<std::path::PathBuf>,
    listen_for: std::time::Duration,
) -> anyhow::Result<()> {
    let security = match no_certificate_trusting {
        Some(ca) => actor::process::zenoh::LinkSecurity::TlsWithoutCertificate { ca },
        None => actor_security(connect, link)?,
    };
    let report = actor::process::zenoh::probe(connect, &security, listen_for)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

#[cfg(not(feature = "zenoh"))]
fn certs(_: CertsAction) -> anyhow::Result<()> {
    bail!("certs needs an actor built with `cargo build --release -p actor --features zenoh`")
}

#[cfg(not(feature = "zenoh"))]
fn probe(
    _: &str,
    _: &actor::cli::LinkFlags,
    _: Option<std::path::PathBuf>,
    _: std::time::Duration,
) -> anyhow::Result<()> {
    bail!("probe needs an actor built with `cargo build --release -p actor --features zenoh`")
}

#[cfg(feature = "zenoh")]
fn connect_remote(
    connect: String,
    link: &actor::cli::LinkFlags,
    learner_timeout: std::time::Duration,
    poison: bool,
    withhold_from: Option<u64>,
) -> anyhow::Result<()> {
    let opts = actor::process::zenoh::RemoteOptions {
        security: actor_security(&connect, link)?,
        connect,
        learner_timeout,
        poison,
        withhold_from,
    };
    actor::process::zenoh::run_remote_actor(&opts)
        .with_context(|| format!("remote actor via {}", opts.connect))?;
    Ok(())
}

#[cfg(not(feature = "zenoh"))]
fn connect_remote(
    _connect: String,
    _link: &actor::cli::LinkFlags,
    _learner_timeout: std::time::Duration,
    _poison: bool,
    _withhold_from: Option<u64>,
) -> anyhow::Result<()> {
    bail!(
        "this actor is built without Zenoh: build it with `cargo build --release -p actor --features zenoh`"
    )
}
