//! The iceoryx2 actor-learner transport with real processes on real shared
//! memory: a full launch, equality with the in-process source, crashes of
//! either side, a layout mismatch, and nothing left behind.

use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use e2e::*;

fn learner_shm(config: &std::path::Path, run_dir: &std::path::Path, run: &str, actors: usize) -> Child {
    command("learner")
        .args([
            "train",
            "--config",
            config.to_str().unwrap(),
            "--run-dir",
            run_dir.to_str().unwrap(),
        ])
        .args([
            "--transport",
            "shm",
            "--run-id",
            run,
            "--actors",
            &actors.to_string(),
            "--no-progress",
        ])
        .args(["--absent-after", "1"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn actor_process(config: &std::path::Path, run: &str, k: usize, actors: usize) -> Child {
    command("actor")
        .args(["--config", config.to_str().unwrap(), "run", "--run", run])
        .args(["--actor-id", &k.to_string(), "--actors", &actors.to_string()])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn stderr_of(child: Child) -> String {
    let out = child.wait_with_output().unwrap();
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn launch_sh_runs_the_smoke_config_with_two_actors() {
    let dir = temp_dir("launch");
    let run_dir = dir.join("run");
    let out = std::process::Command::new("bash")
        .arg(root().join("scripts/launch.sh"))
        .args(["--config", root().join("configs/smoke.toml").to_str().unwrap()])
        .args(["--actors", "2", "--run-dir", run_dir.to_str().unwrap()])
        .env("FAM_HGNN_BIN", bin_dir())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "launch.sh failed: {err}");
    assert!(
        String::from_utf8_lossy(&out.stdout).contains(run_dir.to_str().unwrap()),
        "it names the run directory"
    );
    let smoke = model::config::Config::load(&root().join("configs/smoke.toml")).unwrap();
    assert_eq!(
        metrics(&run_dir).len(),
        smoke.ppo.iterations,
        "every iteration ran"
    );
    assert!(err.contains("actor 1: the learner finished the run"), "{err}");
    // The transport's own figures, measured on every iteration.
    for (p50, p99) in column(&run_dir, "chunk_p50_us")
        .into_iter()
        .zip(column(&run_dir, "chunk_p99_us"))
    {
        assert!(
            p50 > 0.0 && p50 <= p99,
            "chunk latency p50 {p50} us, p99 {p99} us"
        );
    }
    let waits = column(&run_dir, "actor_wait_s");
    assert!(waits.iter().all(|w| w.is_finite() && *w >= 0.0), "{waits:?}");
    assert_run_gone(&launched_run_id(&String::from_utf8_lossy(&out.stdout)));
}

/// The run id launch.sh printed.
fn launched_run_id(stdout: &str) -> String {
    let start = stdout.find("(run id ").expect("launch.sh prints its run id") + "(run id ".len();
    stdout[start..].split(',').next().unwrap().to_string()
}

#[test]
fn one_actor_gives_exactly_the_metrics_of_the_in_process_source() {
    let dir = temp_dir("equal");
    let config = small_config(&dir, 3, 300, 3);
    let local = dir.join("local");
    let out = command("learner")
        .args([
            "train",
            "--config",
            config.to_str().unwrap(),
            "--run-dir",
            local.to_str().unwrap(),
            "--no-progress",
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    let run = run_id("equal");
    let shm = dir.join("shm");
    let mut learner = learner_shm(&config, &shm, &run, 1);
    let mut actor = actor_process(&config, &run, 0, 1);
    assert!(wait_for(&mut learner, Duration::from_secs(60), "the learner").success());
    assert!(wait_for(&mut actor, Duration::from_secs(10), "the actor").success());
    assert_eq!(metrics(&local), metrics(&shm));
    assert_eq!(metrics(&shm).len(), 3);
    assert_run_gone(&run);
}

#[test]
fn a_killed_actor_is_restarted_and_the_run_completes() {
    let dir = temp_dir("kill-actor");
    let config = small_config(&dir, 4, 2000, 4);
    let run_dir = dir.join("run");
    let mut launch = std::process::Command::new("bash")
        .arg(root().join("scripts/launch.sh"))
        .args([
            "--config",
            config.to_str().unwrap(),
            "--actors",
            "2",
            "--run-dir",
            run_dir.to_str().unwrap(),
        ])
        .env("FAM_HGNN_BIN", bin_dir())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_until(Duration::from_secs(60), "the first iteration", || {
        !metrics(&run_dir).is_empty()
    });
    // SIGKILL actor 1 mid-iteration.
    let pgrep = std::process::Command::new("pgrep")
        .args(["-f", "actor-id 1 --actors 2"])
        .output()
        .unwrap();
    let pids: Vec<String> = String::from_utf8_lossy(&pgrep.stdout)
        .split_whitespace()
        .map(String::from)
        .collect();
    let ours: Vec<&String> = pids
        .iter()
        .filter(|p| {
            std::fs::read_to_string(format!("/proc/{p}/cmdline"))
                .is_ok_and(|c| c.contains(config.to_str().unwrap()) && c.contains("actor"))
        })
        .collect();
    assert!(!ours.is_empty(), "actor 1 runs");
    for p in ours {
        let _ = std::process::Command::new("kill").args(["-KILL", p]).status();
    }
    let status = wait_for(&mut launch, Duration::from_secs(120), "launch.sh");
    let err = stderr_of(launch);
    assert!(status.success(), "the run completes: {err}");
    assert!(
        err.contains("restarting it"),
        "the launcher restarted the actor: {err}"
    );
    assert_eq!(metrics(&run_dir).len(), 4);
}

#[test]
fn a_killed_learner_makes_every_actor_exit_within_two_seconds() {
    let dir = temp_dir("kill-learner");
    let config = small_config(&dir, 2, 4000, 50);
    let run = run_id("kill-learner");
    let run_dir = dir.join("run");
    let mut learner = learner_shm(&config, &run_dir, &run, 2);
    let mut actors: Vec<Child> = (0..2).map(|k| actor_process(&config, &run, k, 2)).collect();
    wait_until(Duration::from_secs(60), "the first iteration", || {
        !metrics(&run_dir).is_empty()
    });
    learner.kill().unwrap();
    learner.wait().unwrap();
    let killed = Instant::now();
    for (k, a) in actors.iter_mut().enumerate() {
        let status = wait_for(a, Duration::from_secs(2), &format!("actor {k}"));
        assert!(!status.success(), "actor {k} reports the lost learner");
    }
    assert!(killed.elapsed() < Duration::from_secs(2));
    let err = stderr_of(actors.remove(0));
    assert!(
        err.contains("learner of run") && err.contains("this actor stops"),
        "{err}"
    );
    assert_run_gone(&run);
}

#[test]
fn an_actor_of_another_layout_version_is_refused() {
    let dir = temp_dir("layout");
    let config = small_config(&dir, 2, 256, 2);
    let run = run_id("layout");
    let mut learner = learner_shm(&config, &dir.join("run"), &run, 1);
    let mut actor = command("actor")
        .args([
            "--config",
            config.to_str().unwrap(),
            "run",
            "--run",
            &run,
            "--actor-id",
            "0",
            "--actors",
            "1",
        ])
        .args(["--layout-version", "99"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let status = wait_for(&mut actor, Duration::from_secs(10), "the mismatched actor");
    assert!(!status.success());
    let err = stderr_of(actor);
    assert!(
        err.contains("v99") && err.contains(&format!("v{}", shm_types::LAYOUT_VERSION)),
        "both versions are named: {err}"
    );
    // A clean stop: SIGTERM reaches the learner's WaitSet as a termination request.
    let _ = std::process::Command::new("kill")
        .args(["-TERM", &learner.id().to_string()])
        .status();
    wait_for(&mut learner, Duration::from_secs(5), "the learner after SIGTERM");
    assert_run_gone(&run);
}

/// Two actors, the second also sending one malformed chunk per iteration
/// (`actor run --poison`: a NaN reward, 40 obstacles, an unknown flag,
/// another actor's environment, an attention of 1.5, in turn).
fn two_actor_run(
    dir: &std::path::Path,
    config: &std::path::Path,
    name: &str,
    poison: bool,
) -> (std::path::PathBuf, String) {
    let run = run_id(name);
    let run_dir = dir.join(name);
    let mut learner = learner_shm(config, &run_dir, &run, 2);
    let mut a0 = actor_process(config, &run, 0, 2);
    let mut a1 = command("actor")
        .args(["--config", config.to_str().unwrap(), "run", "--run", &run])
        .args(["--actor-id", "1", "--actors", "2"])
        .args(if poison { &["--poison"][..] } else { &[][..] })
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    assert!(wait_for(&mut learner, Duration::from_secs(120), "the learner").success());
    assert!(wait_for(&mut a0, Duration::from_secs(10), "actor 0").success());
    assert!(wait_for(&mut a1, Duration::from_secs(10), "actor 1").success());
    let said = stderr_of(learner);
    assert_run_gone(&run);
    (run_dir, said)
}

#[test]
fn malformed_chunks_are_refused_counted_and_change_nothing() {
    let dir = temp_dir("poison");
    let config = small_config(&dir, 4, 300, 5);
    let (clean, _) = two_actor_run(&dir, &config, "clean", false);
    let (poisoned, said) = two_actor_run(&dir, &config, "poisoned", true);
    // Every kind refused, by name and actor, and counted in metrics.csv.
    for reason in [
        "reward NaN",
        "40 obstacles",
        "flags 0x",
        "belongs to another actor",
        "an attention outside FAM's",
    ] {
        assert!(said.contains(reason), "no refusal for `{reason}`:\n{said}");
    }
    assert!(said.contains("chunks of actor 1"), "{said}");
    assert_eq!(column(&poisoned, "rejected_chunks"), vec![1.0; 5]);
    assert_eq!(column(&clean, "rejected_chunks"), vec![0.0; 5]);
    // Nothing of them reached PPO: the run is the clean run.
    assert_eq!(metrics(&clean), metrics(&poisoned));
    let weights = |d: &std::path::Path| {
        model::checkpoint::Checkpoint::load(&d.join("checkpoints/latest.safetensors"))
            .unwrap()
            .tensors
    };
    assert!(weights(&clean) == weights(&poisoned), "the final weights differ");
}
