//! `learner` and `actor` as a user runs them: training, resuming, plotting,
//! evaluating a checkpoint, and the learning test.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn learner(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(args)
        .output()
        .expect("the learner binary runs")
}

fn actor_bin() -> PathBuf {
    // The actor binary sits beside the learner's in the same target directory.
    Path::new(env!("CARGO_BIN_EXE_learner")).with_file_name("actor")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("learner-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn repo_file(rel: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(rel)
        .to_string_lossy()
        .into_owned()
}

/// A config of a few tiny iterations, validated after each. Its rollout
/// noise is held for 7 steps, so that a hold straddles every iteration's end
/// and a resume has to restore it.
fn tiny_config(dir: &Path) -> String {
    tiny_config_validated_every(dir, 1)
}

fn tiny_config_validated_every(dir: &Path, every: usize) -> String {
    let path = dir.join(format!("tiny-{every}.toml"));
    std::fs::write(
        &path,
        format!(
            "[world]\nobstacles = 4\n[ppo]\nn_envs = 3\nn_steps = 128\nminibatch_size = 96\nepochs = 3\n\
             target_kl = 0.05\niterations = 3\nnoise_repeat = 7\n[run]\nseed = 5\ncheckpoint_every = 1\n\
             [validation]\nevery = {every}\nepisodes = 3\nobstacles = 4\nscene_seed = 77\n"
        ),
    )
    .unwrap();
    path.to_string_lossy().into_owned()
}

/// metrics.csv without the columns that measure the machine's speed.
fn metrics_without_timing(dir: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&k| !learner::train::metrics::TIMING_COLUMNS.contains(&header[k]))
        .collect();
    lines
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&k| cells[k].to_string()).collect()
        })
        .collect()
}

fn checkpoint(dir: &Path, name: &str) -> model::checkpoint::Checkpoint {
    model::checkpoint::Checkpoint::load(&dir.join("checkpoints").join(name)).unwrap()
}

#[test]
fn resuming_after_iteration_k_gives_the_same_iteration_k_plus_one() {
    let dir = temp_dir("resume");
    let config = tiny_config(&dir);
    let straight = dir.join("straight");
    let resumed = dir.join("resumed");
    let s = straight.to_str().unwrap();
    let r = resumed.to_str().unwrap();
    ok(&learner(&[
        "train",
        "--config",
        &config,
        "--run-dir",
        s,
        "--no-progress",
        "--stop-after",
        "2",
    ]));
    ok(&learner(&[
        "train",
        "--config",
        &config,
        "--run-dir",
        r,
        "--no-progress",
        "--stop-after",
        "1",
    ]));
    ok(&learner(&[
        "train",
        "--run-dir",
        r,
        "--resume",
        "--no-progress",
        "--stop-after",
        "2",
    ]));
    let (a, b) = (
        metrics_without_timing(&straight),
        metrics_without_timing(&resumed),
    );
    assert_eq!(a.len(), 2);
    assert_eq!(a, b, "metrics differ after the resume");
    let (ca, cb) = (
        checkpoint(&straight, "iter-00002.safetensors"),
        checkpoint(&resumed, "iter-00002.safetensors"),
    );
    assert_eq!(ca.tensors, cb.tensors, "weights or Adam moments differ");
    // Iterations go on from the checkpoint: a third iteration of both agrees too.
    ok(&learner(&["train", "--run-dir", s, "--resume", "--no-progress"]));
    ok(&learner(&["train", "--run-dir", r, "--resume", "--no-progress"]));
    assert_eq!(
        metrics_without_timing(&straight),
        metrics_without_timing(&resumed)
    );
    assert_eq!(metrics_without_timing(&straight).len(), 3);
    let validation = |d: &Path| std::fs::read_to_string(d.join("validation.csv")).unwrap();
    assert_eq!(validation(&straight).lines().count(), 4, "a header and 3 rows");
    assert_eq!(validation(&straight), validation(&resumed));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_moving_average_and_observation_statistics_are_kept_and_resumed_bit_for_bit() {
    let dir = temp_dir("resume-ema");
    let tiny = std::fs::read_to_string(tiny_config(&dir)).unwrap();
    let config = dir.join("tiny-ema.toml");
    let tiny = tiny.replacen("[ppo]\n", "[ppo]\nema_decay = 0.75\n", 1);
    let tiny = tiny + "[model]\nnormalize_observations = true\n";
    std::fs::write(&config, tiny).unwrap();
    let config = config.to_str().unwrap();
    let (straight, resumed) = (dir.join("straight"), dir.join("resumed"));
    let (s, r) = (straight.to_str().unwrap(), resumed.to_str().unwrap());
    let train = ["train", "--no-progress", "--stop-after"];
    ok(&learner(
        &[&train[..], &["2", "--config", config, "--run-dir", s]].concat(),
    ));
    ok(&learner(
        &[&train[..], &["1", "--config", config, "--run-dir", r]].concat(),
    ));
    ok(&learner(
        &[&train[..], &["2", "--run-dir", r, "--resume"]].concat(),
    ));
    let (one, two) = (
        checkpoint(&straight, "iter-00001.safetensors"),
        checkpoint(&straight, "iter-00002.safetensors"),
    );
    let resumed_two = checkpoint(&resumed, "iter-00002.safetensors");
    assert_eq!(
        two.tensors, resumed_two.tensors,
        "weights, Adam moments, the average or the normalisation differ after the resume"
    );
    let stats = |c: &model::checkpoint::Checkpoint| c.blob("obs_norm.stats").unwrap().to_vec();
    assert_eq!(stats(&two), stats(&resumed_two), "the running statistics differ");
    assert_ne!(stats(&one), stats(&two), "iteration 2 added to the statistics");
    assert_eq!(
        metrics_without_timing(&straight),
        metrics_without_timing(&resumed)
    );
    // The average after iteration 2 is 0.75 of the one after iteration 1
    // and 0.25 of iteration 2's weights, tensor for tensor.
    let tensor = |c: &model::checkpoint::Checkpoint, name: &str| {
        c.tensors.iter().find(|t| t.0 == name).unwrap().2.clone()
    };
    let mut averaged = 0;
    let is_weight = |name: &str| !name.starts_with("adam.") && !name.starts_with("ema.");
    for (name, _, weights) in two.tensors.iter().filter(|t| is_weight(&t.0)) {
        let before = tensor(&one, &format!("ema.{name}"));
        let expected: Vec<f32> = before
            .iter()
            .zip(weights)
            .map(|(e, w)| 0.75 * e + (1.0 - 0.75) * w)
            .collect();
        assert_eq!(tensor(&two, &format!("ema.{name}")), expected, "{name}");
        averaged += 1;
    }
    assert!(averaged > 5, "every weight tensor has its average");
    assert_ne!(tensor(&two, "ema.log_std"), tensor(&two, "log_std"));
    // The normalisation is set from the statistics: no longer the identity.
    assert!(tensor(&two, "obs_norm.shift").iter().any(|&s| s != 0.0));
    assert!(tensor(&two, "obs_norm.scale").iter().any(|&s| s != 1.0));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn validation_keeps_the_best_checkpoint_and_leaves_training_alone() {
    let dir = temp_dir("validation");
    let run = |config: &str, name: &str| {
        let run_dir = dir.join(name);
        ok(&learner(&[
            "train",
            "--config",
            config,
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--no-progress",
        ]));
        run_dir
    };
    let validated = run(&tiny_config(&dir), "validated");
    let unvalidated = run(&tiny_config_validated_every(&dir, 0), "unvalidated");
    assert_eq!(
        metrics_without_timing(&validated),
        metrics_without_timing(&unvalidated),
        "validation changed the training"
    );
    assert!(!unvalidated.join("validation.csv").exists());
    assert!(!learner::train::validation::best_checkpoint(&unvalidated).exists());

    let table = learner::train::metrics::MetricsTable::read(&validated.join("validation.csv")).unwrap();
    assert_eq!(table.rows.len(), 3);
    let col = |name: &str| table.columns.iter().position(|c| c == name).unwrap();
    let (success, ret, best, iteration) = (
        col("success_rate"),
        col("mean_return"),
        col("best"),
        col("iteration"),
    );
    let top = table.rows.iter().rfind(|r| r[best] == 1.0).expect("a best row");
    for r in &table.rows {
        assert!(
            (r[success], r[ret]) <= (top[success], top[ret]),
            "a better row than the best: {r:?}"
        );
    }
    // The best checkpoint is that iteration's weights, and `actor eval` on
    // the validation scenes gives that row again.
    let best_path = learner::train::validation::best_checkpoint(&validated);
    let kept = model::checkpoint::Checkpoint::load(&best_path).unwrap();
    let numbered = checkpoint(
        &validated,
        &format!("iter-{:05}.safetensors", top[iteration] as usize),
    );
    assert_eq!(kept.tensors, numbered.tensors);
    let out = Command::new(actor_bin())
        .args(["eval", "--policy", best_path.to_str().unwrap()])
        .args(["--obstacles", "4", "--episodes", "3", "--seed", "77", "--json"])
        .output()
        .unwrap();
    let eval: serde_json::Value = serde_json::from_str(&ok(&out)).unwrap();
    let row = &eval["rows"][0];
    assert_eq!(row["success_rate"].as_f64().unwrap(), top[success]);
    assert_eq!(row["mean_return"].as_f64().unwrap(), top[ret]);
    let log = std::fs::read_to_string(validated.join("train.log")).unwrap();
    assert_eq!(log.matches("validation after iteration").count(), 3, "{log}");

    // `learner validate` afterwards, on the run trained without validation,
    // with the same settings: the same rows and the same best checkpoint.
    let during = std::fs::read_to_string(validated.join("validation.csv")).unwrap();
    let u = unvalidated.to_str().unwrap();
    let settings = [
        "--every",
        "1",
        "--episodes",
        "3",
        "--obstacles",
        "4",
        "--scene-seed",
        "77",
    ];
    ok(&learner(&[&["validate", "--run-dir", u][..], &settings].concat()));
    let after = std::fs::read_to_string(unvalidated.join("validation.csv")).unwrap();
    assert_eq!(during, after);
    let replayed =
        model::checkpoint::Checkpoint::load(&learner::train::validation::best_checkpoint(&unvalidated))
            .unwrap();
    assert_eq!(replayed.tensors, kept.tensors);
    // `--from 2`: the same rows for iterations 2 on (the best column is
    // the best of these alone), none before.
    ok(&learner(
        &[&["validate", "--run-dir", u, "--from", "2"][..], &settings].concat(),
    ));
    let late = std::fs::read_to_string(unvalidated.join("validation.csv")).unwrap();
    let without_best = |line: &str| line.rsplit_once(',').unwrap().0.to_string();
    let rows_from_2: Vec<String> = during
        .lines()
        .skip(1)
        .filter(|l| l.split(',').next().unwrap().parse::<usize>().unwrap() >= 2)
        .map(without_best)
        .collect();
    assert_eq!(rows_from_2.len(), 2, "{during}");
    assert_eq!(
        late.lines().skip(1).map(without_best).collect::<Vec<_>>(),
        rows_from_2
    );
    let zero = learner(&[&["validate", "--run-dir", u, "--from", "0"][..], &settings].concat());
    assert!(!zero.status.success());
    assert!(String::from_utf8_lossy(&zero.stderr).contains("iteration"));
    // Past the last checkpoint: refused, and validation.csv left as it was.
    let beyond = learner(&[&["validate", "--run-dir", u, "--from", "4"][..], &settings].concat());
    assert!(!beyond.status.success());
    assert!(String::from_utf8_lossy(&beyond.stderr).contains("iterations 1 to 3"));
    assert_eq!(
        std::fs::read_to_string(unvalidated.join("validation.csv")).unwrap(),
        late
    );
    let bad = learner(&["validate", "--run-dir", u, "--obstacles", "40"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("validation.obstacles"));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_run_directory_is_never_overwritten_and_bad_input_is_named() {
    let dir = temp_dir("guard");
    let config = tiny_config(&dir);
    let run = dir.join("run");
    let r = run.to_str().unwrap();
    ok(&learner(&[
        "train",
        "--config",
        &config,
        "--run-dir",
        r,
        "--no-progress",
        "--stop-after",
        "1",
    ]));
    let again = learner(&["train", "--config", &config, "--run-dir", r, "--no-progress"]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[ppo]\nclip_range = -0.2\n").unwrap();
    let out = learner(&[
        "train",
        "--config",
        bad.to_str().unwrap(),
        "--run-dir",
        dir.join("x").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("ppo.clip_range"));
    let out = learner(&[
        "train",
        "--resume",
        "--run-dir",
        dir.join("nothing").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_trained_checkpoint_evaluates_and_plots() {
    let dir = temp_dir("eval");
    let config = tiny_config(&dir);
    let run = dir.join("run");
    let r = run.to_str().unwrap();
    ok(&learner(&[
        "train",
        "--config",
        &config,
        "--run-dir",
        r,
        "--no-progress",
    ]));
    for name in [
        "config.toml",
        "metrics.csv",
        "train.log",
        "checkpoints/latest.safetensors",
    ] {
        assert!(run.join(name).exists(), "{name} missing");
    }
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    assert!(
        log.contains("seed 5") && log.contains("[ppo]"),
        "the log starts with the seed and config"
    );
    let ckpt = run.join("checkpoints/latest.safetensors");
    let eval = |seed: &str| {
        let out = Command::new(actor_bin())
            .args([
                "eval",
                "--policy",
                ckpt.to_str().unwrap(),
                "--obstacles",
                "3,9",
                "--episodes",
                "3",
            ])
            .args(["--seed", seed, "--json"])
            .output()
            .unwrap();
        let text = ok(&out);
        serde_json::from_str::<serde_json::Value>(&text).unwrap()
    };
    let first = eval("4");
    assert_eq!(first["rows"].as_array().unwrap().len(), 2);
    assert_eq!(first, eval("4"), "deterministic actions give the same table");
    let png = dir.join("curves.png");
    ok(&learner(&[
        "plot",
        "--run-dir",
        r,
        r,
        "--out",
        png.to_str().unwrap(),
    ]));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn bench_update_reports_its_figures() {
    let out = ok(&learner(&[
        "bench-update",
        "--minibatch",
        "64",
        "--reps",
        "2",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for key in ["update_ms", "infer_us_b1", "infer_us_b16", "infer_us_b64"] {
        assert!(v[key].as_f64().unwrap() > 0.0, "{key}");
    }
}

/// The learning test: PPO on configs/smoke.toml (fixed seed) must lift the
/// return well above what the untrained policy gets.
#[test]
fn ppo_learns_on_the_smoke_config() {
    let dir = temp_dir("learn");
    let run = dir.join("run");
    let smoke = repo_file("configs/smoke.toml");
    ok(&learner(&[
        "train",
        "--config",
        &smoke,
        "--run-dir",
        run.to_str().unwrap(),
        "--no-progress",
    ]));
    let table = learner::train::metrics::MetricsTable::read(&run.join("metrics.csv")).unwrap();
    let ret = table.column("mean_return").unwrap();
    let success = table.column("success_rate").unwrap();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    // The untrained policy: the first iterations' episodes (the rows before
    // any episode ended are NaN). The trained one: the last 10 rows, as one
    // row's window of 100 episodes swings by several points.
    let early: Vec<f64> = ret.iter().copied().filter(|v| v.is_finite()).take(15).collect();
    let random = mean(&early);
    let last = mean(&ret[ret.len() - 10..]);
    assert!(
        last > random + 15.0,
        "return {last:.2} is not clearly above the untrained {random:.2}"
    );
    // The untrained policy seldom reaches the target unharmed; over seeds
    // 1-10 of this config the last 10 rows' success was 7.5-20%.
    let last_success = mean(&success[success.len() - 10..]);
    assert!(last_success > 0.05, "success {last_success:.3}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_mixed_size_run_trains_on_several_graph_sizes_and_transfers() {
    let dir = temp_dir("mixed");
    let config = dir.join("mixed.toml");
    std::fs::write(
        &config,
        "[world]\nobstacles = 7\nmixed_obstacles = [3, 13]\nmax_steps = 60\n[ppo]\nn_envs = 6\nn_steps = 128\n\
         minibatch_size = 256\nepochs = 2\ntarget_kl = 0.05\niterations = 2\n[run]\nseed = 2\n",
    )
    .unwrap();
    let run = dir.join("run");
    ok(&learner(&[
        "train",
        "--config",
        config.to_str().unwrap(),
        "--run-dir",
        run.to_str().unwrap(),
        "--no-progress",
    ]));
    let rows = metrics_without_timing(&run);
    assert_eq!(rows.len(), 2);
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    assert!(
        log.contains("mixed_obstacles = [\n    3,\n    13,\n]") || log.contains("mixed_obstacles = [3, 13]"),
        "{log}"
    );
    // The policy of a mixed run acts on any obstacle count.
    let out = Command::new(actor_bin())
        .args(["eval", "--policy"])
        .arg(run.join("checkpoints/latest.safetensors"))
        .args(["--obstacles", "3,13", "--episodes", "2", "--json"])
        .output()
        .unwrap();
    let text = ok(&out);
    assert!(text.contains("\"obstacles\": 13"), "{text}");
    std::fs::remove_dir_all(dir).unwrap();
}
