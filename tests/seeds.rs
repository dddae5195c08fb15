//! `scripts/seeds.sh --quick` as a user runs it: two seeds of a config
//! trained side by side, every final checkpoint evaluated in both modes, the
//! report written, and a second call resuming instead of training again.

use e2e::{bin_dir, root, temp_dir};

fn seeds_quick(out: &std::path::Path, config: &std::path::Path) -> std::process::Output {
    seeds_quick_with(out, config, &["--seeds", "2", "--jobs", "2"])
}

fn seeds_quick_with(out: &std::path::Path, config: &std::path::Path, args: &[&str]) -> std::process::Output {
    std::process::Command::new("bash")
        .arg(root().join("scripts/seeds.sh"))
        .arg("--quick")
        .args(args)
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(out)
        .env("FAM_HGNN_BIN", bin_dir())
        .output()
        .unwrap()
}

#[test]
fn a_quick_seed_study_evaluates_every_final_checkpoint_and_resumes() {
    let dir = temp_dir("seeds");
    let config = root().join("configs/paper.toml");
    let first = seeds_quick(&dir, &config);
    let stderr = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "{stderr}");
    let study = dir.join("results/seeds/paper");
    for k in 0..2 {
        let seed = study.join(format!("seed-{k}"));
        for file in [
            "metrics.csv",
            "config.toml",
            &format!("seed-{k}-final.safetensors"),
        ] {
            assert!(seed.join(file).exists(), "no {file} for seed {k}");
        }
        let trained = std::fs::read_to_string(seed.join("config.toml")).unwrap();
        assert!(
            trained.contains(&format!("\nseed = {k}")),
            "seed {k}'s config:\n{trained}"
        );
        assert!(
            trained.contains(&format!("\ninit_seed = {k}")),
            "seed {k}'s config:\n{trained}"
        );
        for (mode, part, count) in [("mean", "7", 7), ("sample", "others", 13)] {
            let v: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(seed.join(format!("eval-{mode}-{part}.json"))).unwrap(),
            )
            .unwrap();
            let rows = v["rows"].as_array().unwrap();
            assert!(rows.iter().any(|r| r["obstacles"].as_u64() == Some(count)), "{v}");
        }
    }
    let md = std::fs::read_to_string(dir.join("results/seeds/README.md")).unwrap();
    for needle in [
        "## paper",
        "2 seeds (0, 1), 2 iterations",
        "| **median** |",
        "| **IQM [95%]** |",
        "### sampled actions",
        "Episodes per seed at each obstacle count: 3: 20, 5: 20, 7: 20",
    ] {
        assert!(md.contains(needle), "no `{needle}` in:\n{md}");
    }
    assert!(dir.join("results/seeds/seed-curves.png").exists());

    // Again: nothing is trained or evaluated twice.
    let log = dir.join("runs/seeds/paper/seed-0.log");
    let before = std::fs::read_to_string(&log).unwrap();
    let second = seeds_quick(&dir, &config);
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert!(second.status.success(), "{stderr}");
    assert!(stderr.contains("paper seed 1: trained before"), "{stderr}");
    assert_eq!(
        std::fs::read_to_string(&log).unwrap(),
        before,
        "seed 0 was not trained or evaluated again"
    );
}

/// `--from K` trains only the seeds from K on; a run that keeps a moving
/// average of its weights (configs/reliable.toml) has its trained weights
/// evaluated beside the average, and the report gives them their own table.
#[test]
fn a_study_from_a_later_seed_evaluates_an_averaging_run_both_ways() {
    let dir = temp_dir("seeds-from");
    let out = seeds_quick_with(
        &dir,
        &root().join("configs/reliable.toml"),
        &["--seeds", "2", "--from", "1"],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let study = dir.join("results/seeds/reliable");
    assert!(!study.join("seed-0").exists(), "seed 0 trained despite --from 1");
    for (file, weights) in [
        ("eval-mean-7.json", "evaluated"),
        ("eval-trained-mean-7.json", "trained"),
    ] {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(study.join("seed-1").join(file)).unwrap()).unwrap();
        assert_eq!(v["weights"], weights, "{file}: {v}");
        assert_eq!(v["mode"], "mean", "{file}: {v}");
    }
    let md = std::fs::read_to_string(dir.join("results/seeds/README.md")).unwrap();
    for needle in ["1 seeds (1)", "### the trained weights, deterministic"] {
        assert!(md.contains(needle), "no `{needle}` in:\n{md}");
    }
}

/// Each seed's config gets its seeds and one gradient thread whether the
/// study's config lists those keys, lists only their table, or neither (a
/// config may list only what it changes): `set_key` of scripts/lib.sh.
#[test]
fn a_seed_s_keys_are_set_in_any_config() {
    let dir = temp_dir("set-key");
    let cases = [
        (
            "listed",
            "[model]\ninit_seed = 0 # a comment\n[run]\nseed = 0\n[ppo]\nthreads = 0\n",
        ),
        (
            "tables",
            "[model]\nsquash = \"tanh\"\n[run]\ncheckpoint_every = 5\n[ppo] # Table 4\nepochs = 3\n",
        ),
        ("bare", "[world]\nobstacles = 5\n"),
    ];
    for (name, text) in cases {
        let file = dir.join(format!("{name}.toml"));
        std::fs::write(&file, text).unwrap();
        let out = std::process::Command::new("bash")
            .arg("-c")
            .arg(format!(
                ". {}/scripts/lib.sh; f={}; set_key $f run seed 7 && set_key $f model init_seed 7 && set_key $f ppo threads 1",
                root().display(),
                file.display()
            ))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let config = model::config::Config::load(&file).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert_eq!(config.run.seed, 7, "{name}");
        assert_eq!(config.model.init_seed, 7, "{name}");
        assert_eq!(config.ppo.threads, 1, "{name}");
    }
    let tables = std::fs::read_to_string(dir.join("tables.toml")).unwrap();
    assert!(
        tables.contains("squash = \"tanh\"") && tables.contains("epochs = 3"),
        "{tables}"
    );
}

/// A learner stopped by a signal exits cleanly (status 0) short of its last
/// iteration: the scripts' `train_to` (scripts/lib.sh) says so and fails, and
/// `finished` does not take such a run for a trained one, so that a study
/// resumes it instead of evaluating and committing it.
#[test]
fn a_run_stopped_short_is_not_taken_for_a_finished_one() {
    let dir = temp_dir("stopped-short");
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    // A learner that trains one iteration, as one stopped by a signal after
    // it; what the scripts ask of a config, the real learner answers.
    let learner = bin.join("learner");
    std::fs::write(
        &learner,
        format!(
            "#!/usr/bin/env bash\n[ \"$1\" = config ] && exec {} \"$@\"\n\
             while [ $# -gt 0 ] && [ \"$1\" != --run-dir ]; do shift; done\nmkdir -p \"$2\"\n\
             printf 'iteration,transitions\\n1,8\\n' > \"$2/metrics.csv\"\n\
             printf '[ppo]\\niterations = 300\\n' > \"$2/config.toml\"\n",
            bin_dir().join("learner").display()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&learner, std::fs::Permissions::from_mode(0o755)).unwrap();
    let run = |script: &str| {
        std::process::Command::new("bash")
            .arg("-c")
            .arg(format!(". {}/scripts/lib.sh; {script}", root().display()))
            .current_dir(&dir)
            .output()
            .unwrap()
    };
    for target in ["2", ""] {
        let out = run(&format!("train_to bin run none.toml '{target}' log"));
        assert!(
            !out.status.success(),
            "a run stopped at iteration 1 passed for finished"
        );
        let log = std::fs::read_to_string(dir.join("log")).unwrap();
        let want = if target.is_empty() { "of 300" } else { "of 2" };
        assert!(log.contains(&format!("stopped at iteration 1 {want}")), "{log}");
    }
    std::fs::write(dir.join("run/final.safetensors"), b"").unwrap();
    assert!(!run("finished run 300").status.success());
    assert!(run("finished run 1").status.success());
    assert_eq!(
        String::from_utf8_lossy(&run("last_iteration run").stdout).trim(),
        "1"
    );
}
