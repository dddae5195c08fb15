//! Nothing lost, nothing poisoned: a diverged update, torn and rewritten run
//! files, two learners on one run directory, a stop signal, untrustworthy
//! resumes, an MLP at another obstacle count, bad durations and bad paths.
//! Each test names the item of the crash-safety issue it covers.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use model::checkpoint::Checkpoint;

fn learner(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(args)
        .output()
        .expect("the learner binary runs")
}

fn actor(args: &[&str]) -> Output {
    let exe = Path::new(env!("CARGO_BIN_EXE_learner")).with_file_name("actor");
    Command::new(exe)
        .args(args)
        .output()
        .expect("the actor binary runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn ok(out: &Output) {
    assert!(out.status.success(), "stderr: {}", stderr(out));
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("crash-safety-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A tiny run: `iterations` iterations of 384 transitions, validated every
/// iteration, checkpointed every `checkpoint_every`.
fn tiny_config(dir: &Path, iterations: usize, checkpoint_every: usize, extra: &str) -> String {
    let path = dir.join(format!("tiny-{iterations}-{checkpoint_every}.toml"));
    std::fs::write(
        &path,
        format!(
            "[world]\nobstacles = 4\n[ppo]\nn_envs = 3\nn_steps = 128\nminibatch_size = 96\nepochs = 3\n\
             target_kl = 0.05\niterations = {iterations}\n{extra}[run]\nseed = 5\ncheckpoint_every = {checkpoint_every}\n\
             [validation]\nevery = 1\nepisodes = 2\nobstacles = 4\nscene_seed = 77\n"
        ),
    )
    .unwrap();
    path.to_string_lossy().into_owned()
}

fn train(config: &str, run: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--config",
        config,
        "--run-dir",
        run.to_str().unwrap(),
        "--no-progress",
    ];
    args.extend_from_slice(extra);
    learner(&args)
}

fn resume(run: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--resume",
        "--run-dir",
        run.to_str().unwrap(),
        "--no-progress",
    ];
    args.extend_from_slice(extra);
    learner(&args)
}

fn iterations_in(csv: &Path) -> Vec<usize> {
    std::fs::read_to_string(csv)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect()
}

fn weights(path: &Path) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    Checkpoint::load(path).unwrap().tensors
}

fn latest(run: &Path) -> PathBuf {
    run.join("checkpoints/latest.safetensors")
}

fn iteration_of(path: &Path) -> usize {
    Checkpoint::load(path).unwrap().metadata["iteration"]
        .parse()
        .unwrap()
}

/// Item 1: a diverging run stops with an error naming the iteration and the
/// quantity; nothing non-finite is saved; eval refuses non-finite weights.
#[test]
fn a_diverged_update_stops_the_run_and_nothing_non_finite_is_saved() {
    let dir = temp_dir("nan");
    let smoke =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml")).unwrap();
    let config = dir.join("diverge.toml");
    std::fs::write(
        &config,
        smoke
            .replace("learning_rate = 1e-3", "learning_rate = 1e3")
            .replace("checkpoint_every = 50", "checkpoint_every = 1"),
    )
    .unwrap();
    let run = dir.join("run");
    let out = train(config.to_str().unwrap(), &run, &["--stop-after", "4"]);
    let err = stderr(&out);
    assert!(!out.status.success(), "a diverged run must not exit 0: {err}");
    assert!(err.contains("not finite"), "{err}");
    assert!(err.contains("stopped the run"), "{err}");
    let rows = iterations_in(&run.join("metrics.csv"));
    assert!(rows.len() < 4, "the run went on: {rows:?}");
    // Every checkpoint on disk is finite, and latest is the last row's.
    for entry in std::fs::read_dir(run.join("checkpoints")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "safetensors") {
            for (name, _, values) in weights(&path) {
                assert!(
                    values.iter().all(|v| v.is_finite()),
                    "{} holds a non-finite {name}",
                    path.display()
                );
            }
        }
    }
    if latest(&run).exists() {
        assert_eq!(iteration_of(&latest(&run)), *rows.last().unwrap());
    }

    // actor eval refuses a checkpoint with a NaN weight, by name.
    let healthy = dir.join("healthy");
    ok(&train(&tiny_config(&dir, 1, 1, ""), &healthy, &[]));
    let mut ckpt = Checkpoint::load(&latest(&healthy)).unwrap();
    let (name, _, values) = ckpt
        .tensors
        .iter_mut()
        .find(|(n, _, _)| n.ends_with("weight") && !n.starts_with("adam."))
        .unwrap();
    values[0] = f32::NAN;
    let name = name.clone();
    let poisoned = dir.join("poisoned.safetensors");
    ckpt.save(&poisoned).unwrap();
    let out = actor(&[
        "eval",
        "--policy",
        poisoned.to_str().unwrap(),
        "--obstacles",
        "3",
        "--episodes",
        "2",
    ]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains(&format!("`{name}`")), "{}", stderr(&out));
    std::fs::remove_dir_all(dir).unwrap();
}

/// Items 2 and 3: a torn last row and a rewrite cut short leave a run that
/// resumes, with every iteration once.
#[test]
fn torn_rows_and_a_cut_rewrite_leave_a_resumable_run() {
    let dir = temp_dir("torn");
    let config = tiny_config(&dir, 4, 2, "");
    let run = dir.join("run");
    ok(&train(&config, &run, &["--stop-after", "2"]));
    // A kill mid-row in iteration 3: half a row in each file, no newline.
    for file in ["metrics.csv", "validation.csv"] {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(run.join(file))
            .unwrap();
        f.write_all(b"3,1536,0.").unwrap();
    }
    // And a kill during an earlier rewrite left its temporary file.
    std::fs::write(run.join("metrics.csv.tmp"), "garbage").unwrap();
    ok(&resume(&run, &[]));
    assert_eq!(iterations_in(&run.join("metrics.csv")), [1, 2, 3, 4]);
    assert_eq!(iterations_in(&run.join("validation.csv")), [1, 2, 3, 4]);
    std::fs::remove_dir_all(dir).unwrap();
}

/// Item 4: a second learner on the same run directory is refused by name.
#[test]
fn a_second_learner_on_one_run_directory_is_refused() {
    let dir = temp_dir("two");
    let config = tiny_config(&dir, 400, 1000, "");
    let run = dir.join("run");
    let mut first = Command::new(env!("CARGO_BIN_EXE_learner"))
        .args([
            "train",
            "--config",
            &config,
            "--run-dir",
            run.to_str().unwrap(),
            "--no-progress",
        ])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while !run.join("metrics.csv").exists() && started.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(20));
    }
    for second in [train(&config, &run, &[]), resume(&run, &[])] {
        assert!(!second.status.success());
        assert!(stderr(&second).contains("another learner"), "{}", stderr(&second));
        assert!(
            stderr(&second).contains(&format!("pid {}", first.id())),
            "{}",
            stderr(&second)
        );
    }
    first.kill().unwrap();
    first.wait().unwrap();
    // The killed learner's lock went with it.
    ok(&resume(&run, &["--stop-after", "1"]));
    std::fs::remove_dir_all(dir).unwrap();
}

/// Item 5: SIGTERM writes a checkpoint of the last complete iteration, and
/// the resumed run equals an uninterrupted one.
#[test]
fn a_stop_signal_checkpoints_the_last_complete_iteration() {
    let dir = temp_dir("sigterm");
    let iterations = 6;
    let config = tiny_config(&dir, iterations, 1000, "");
    let straight = dir.join("straight");
    ok(&train(&config, &straight, &[]));
    let run = dir.join("run");
    let child = Command::new(env!("CARGO_BIN_EXE_learner"))
        .args([
            "train",
            "--config",
            &config,
            "--run-dir",
            run.to_str().unwrap(),
            "--no-progress",
        ])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while iterations_in_if_any(&run.join("metrics.csv")).len() < 2
        && started.elapsed() < Duration::from_secs(60)
    {
        std::thread::sleep(Duration::from_millis(5));
    }
    // SAFETY: a plain kill(2) of our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = child.wait_with_output().unwrap();
    ok(&out);
    assert!(stderr(&out).contains("stopped by a signal"), "{}", stderr(&out));
    let rows = iterations_in(&run.join("metrics.csv"));
    assert!(
        rows.len() < iterations,
        "the signal came too late to test anything: {rows:?}"
    );
    assert_eq!(
        iteration_of(&latest(&run)),
        *rows.last().unwrap(),
        "the last complete iteration"
    );
    ok(&resume(&run, &[]));
    assert_eq!(
        iterations_in(&run.join("metrics.csv")),
        (1..=iterations).collect::<Vec<_>>()
    );
    assert_eq!(weights(&latest(&run)), weights(&latest(&straight)));
    std::fs::remove_dir_all(dir).unwrap();
}

fn iterations_in_if_any(csv: &Path) -> Vec<usize> {
    std::fs::read_to_string(csv)
        .map(|t| t.lines().skip(1).filter(|l| !l.is_empty()).count())
        .map(|n| (1..=n).collect())
        .unwrap_or_default()
}

/// Item 6: resume falls back from a bad latest checkpoint, names a config
/// field that differs, creates nothing without a run, and a fresh run does
/// not wipe a history it finds.
#[test]
fn resume_trusts_nothing_it_has_not_checked() {
    let dir = temp_dir("resume");
    let config = tiny_config(&dir, 3, 1, "");
    let run = dir.join("run");
    ok(&train(&config, &run, &["--stop-after", "2"]));
    // A truncated latest: the newest readable numbered checkpoint takes over.
    let bytes = std::fs::read(latest(&run)).unwrap();
    std::fs::write(latest(&run), &bytes[..bytes.len() / 2]).unwrap();
    let out = resume(&run, &["--stop-after", "2"]);
    ok(&out);
    assert!(
        stderr(&out).contains("iter-00002.safetensors"),
        "{}",
        stderr(&out)
    );
    // A config that differs is named by its field.
    let other = tiny_config(&dir, 3, 1, "gamma = 0.95\n");
    let out = learner(&[
        "train",
        "--resume",
        "--config",
        &other,
        "--run-dir",
        run.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("ppo.gamma"), "{}", stderr(&out));
    // So is a checkpoint of another run's config.
    let elsewhere = dir.join("elsewhere");
    ok(&train(&other, &elsewhere, &["--stop-after", "1"]));
    std::fs::copy(latest(&elsewhere), latest(&run)).unwrap();
    let out = resume(&run, &[]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("`ppo.gamma` differs"), "{}", stderr(&out));
    // --resume on a directory without a run creates nothing.
    let nothing = dir.join("nothing");
    assert!(!resume(&nothing, &[]).status.success());
    assert!(!nothing.exists());
    // A fresh run into a history without a checkpoint refuses, and keeps it.
    let history = dir.join("history");
    std::fs::create_dir_all(&history).unwrap();
    std::fs::write(history.join("metrics.csv"), "iteration\n1\n").unwrap();
    let out = train(&config, &history, &[]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("already holds a run"), "{}", stderr(&out));
    assert_eq!(
        std::fs::read_to_string(history.join("metrics.csv")).unwrap(),
        "iteration\n1\n"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

/// Item 7: an MLP checkpoint asked for another obstacle count is refused
/// with an error, not a panic.
#[test]
fn an_mlp_at_another_obstacle_count_is_an_error_not_a_panic() {
    let dir = temp_dir("mlp");
    let config = dir.join("mlp.toml");
    std::fs::write(
        &config,
        "[world]\nobstacles = 3\n[model]\nkind = \"mlp\"\nmlp_obstacles = 3\n[ppo]\nn_envs = 2\nn_steps = 64\n\
         minibatch_size = 64\nepochs = 1\niterations = 1\n[validation]\nevery = 0\n",
    )
    .unwrap();
    let run = dir.join("run");
    ok(&train(config.to_str().unwrap(), &run, &[]));
    let out = actor(&[
        "eval",
        "--policy",
        latest(&run).to_str().unwrap(),
        "--obstacles",
        "3,7",
        "--episodes",
        "2",
    ]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("MLP trained at 3 obstacles"),
        "{}",
        stderr(&out)
    );
    assert!(!stderr(&out).contains("panicked"), "{}", stderr(&out));
    std::fs::remove_dir_all(dir).unwrap();
}

/// Item 8: infinite, huge, negative and NaN durations are refused by flag.
#[test]
fn bad_durations_are_refused_by_flag() {
    for (flag, value) in [
        ("--absent-after", "inf"),
        ("--absent-after", "-1"),
        ("--join-wait", "NaN"),
    ] {
        let arg = format!("{flag}={value}");
        let out = learner(&["train", "--config", "x.toml", "--transport", "shm", &arg]);
        assert_eq!(out.status.code(), Some(2), "{flag} {value}: {}", stderr(&out));
        assert!(stderr(&out).contains(flag), "{}", stderr(&out));
        assert!(!stderr(&out).contains("panicked"), "{}", stderr(&out));
    }
    for args in [
        ["bench-env", "--seconds", "1e300"],
        ["run", "--startup-timeout", "inf"],
    ] {
        let out = actor(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        assert!(stderr(&out).contains(args[1]), "{}", stderr(&out));
    }
}

/// Item 9: a missing config names its OS error once; an empty one is said
/// to be the defaults; a checkpoint path that is no regular file is refused.
#[test]
fn small_things_are_said_plainly() {
    let dir = temp_dir("small");
    let out = learner(&[
        "train",
        "--config",
        "/nonexistent/x.toml",
        "--run-dir",
        dir.join("r").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert_eq!(
        stderr(&out).matches("No such file").count(),
        1,
        "{}",
        stderr(&out)
    );
    let empty = dir.join("empty.toml");
    std::fs::write(&empty, "").unwrap();
    let out = actor(&[
        "--config",
        empty.to_str().unwrap(),
        "eval",
        "--policy",
        "apf",
        "--obstacles",
        "3",
        "--episodes",
        "1",
    ]);
    ok(&out);
    assert!(stderr(&out).contains("sets no value"), "{}", stderr(&out));
    let out = actor(&[
        "eval",
        "--policy",
        "/dev/zero",
        "--obstacles",
        "3",
        "--episodes",
        "1",
    ]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("not a regular file"), "{}", stderr(&out));
    std::fs::remove_dir_all(dir).unwrap();
}
