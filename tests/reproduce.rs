//! `scripts/reproduce.sh --quick` as a user runs it: every model and study
//! trained, evaluated and written up, into the folder given and nowhere else.

use e2e::{bin_dir, root, temp_dir};

#[test]
fn reproduce_quick_writes_a_complete_results_file_into_its_folder_only() {
    let committed = std::fs::read(root().join("RESULTS.md")).ok();
    let dir = temp_dir("reproduce");
    let reproduce_quick = || {
        let status = std::process::Command::new("bash")
            .arg(root().join("scripts/reproduce.sh"))
            .args(["--quick", "--out", dir.to_str().unwrap()])
            .env("FAM_HGNN_BIN", bin_dir())
            .status()
            .unwrap();
        assert!(status.success());
    };
    reproduce_quick();
    let md = std::fs::read_to_string(dir.join("RESULTS.md")).unwrap();
    for needle in [
        "## Size transfer",
        "| FAM-HGNN | 1 |",
        "| HGNN | 1 |",
        "| RGCN | 1 |",
        "| FAM-RGCN | 1 |",
        "| GCN | 1 |",
        "| FAM-GCN | 1 |",
        "| GAT | 1 |",
        "| MLP | 1 |",
        "| APF (no learning) |",
        "### sampled actions",
        "### Every seed at 7 obstacles",
        "on other scenes (seed 1): deterministic / sampled",
        "no claim either way",
        "## The FAM ablation",
        "## The readout",
        "## The embedding size",
        "mixed-size training",
        "## Against the paper's claims",
        "A quick run",
    ] {
        assert!(md.contains(needle), "no `{needle}` in:\n{md}");
    }
    for png in ["training.png", "ablation.png", "readout.png", "embedding.png"] {
        let bytes = std::fs::read(dir.join("results/plots").join(png)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "{png} is no PNG");
    }
    assert_eq!(
        std::fs::read(root().join("RESULTS.md")).ok(),
        committed,
        "the committed RESULTS.md was left alone"
    );
    // Another recipe's runs go into a folder of their own and come into the
    // report as a section after the paper config's.
    let paper_section = md[..md.find("## Runs").unwrap()].to_string();
    let status = std::process::Command::new("bash")
        .arg(root().join("scripts/reproduce.sh"))
        .args([
            "--quick",
            "--config",
            "configs/reliable.toml",
            "--models",
            "fam-hgnn,mlp",
        ])
        .args(["--out", dir.to_str().unwrap()])
        .current_dir(root())
        .env("FAM_HGNN_BIN", bin_dir())
        .status()
        .unwrap();
    assert!(status.success());
    let recipe_run = dir.join("results/experiments-reliable/mlp-s0");
    assert!(recipe_run.join("final.safetensors").exists());
    let info = std::fs::read_to_string(recipe_run.join("info.json")).unwrap();
    assert!(info.contains("\"recipe\": \"reliable\""), "{info}");
    let md = std::fs::read_to_string(dir.join("RESULTS.md")).unwrap();
    let recipe = &md[md
        .find("## Beyond the paper: the models under `configs/reliable.toml`")
        .expect("no recipe section")..];
    for needle in [
        "| FAM-HGNN | 1 |",
        "| MLP | 1 |",
        "### The ranking at 7 obstacles, deterministic",
        "Not trained and evaluated under it yet: HGNN, RGCN, FAM-RGCN, GCN, FAM-GCN, GAT.",
    ] {
        assert!(recipe.contains(needle), "no `{needle}` in:\n{recipe}");
    }
    assert!(
        md.starts_with(&paper_section),
        "the paper config's part is unchanged"
    );
    // A rerun resumes: a run finished at this budget is not started again,
    // and the report is rewritten.
    let report = dir.join("RESULTS.md");
    std::fs::remove_file(&report).unwrap();
    reproduce_quick();
    let log = std::fs::read_to_string(dir.join("runs/reproduce/fam-hgnn-s0/train.log")).unwrap();
    assert_eq!(log.matches("stopped after iteration 2").count(), 1, "{log}");
    assert_eq!(log.matches("new run").count(), 1, "{log}");
    assert!(report.exists(), "the report is written again");
}

/// A run stopped part-way (a signal, a session's end) leaves its resumable
/// state beside the finished runs; a rerun on a machine without the run
/// folders, as a later session's is, goes on from it instead of from
/// iteration 0.
#[test]
fn a_run_stopped_part_way_goes_on_from_its_saved_state_on_a_fresh_machine() {
    use e2e::{metrics, wait_for, wait_until};
    use std::time::Duration;
    let dir = temp_dir("reproduce-resume");
    let reproduce = || {
        let mut command = std::process::Command::new("bash");
        command
            .arg(root().join("scripts/reproduce.sh"))
            .args([
                "--quick",
                "--models",
                "mlp",
                "--no-studies",
                "--budget",
                "8",
                "--jobs",
                "1",
            ])
            .args(["--out", dir.to_str().unwrap()])
            .env("FAM_HGNN_BIN", bin_dir());
        command
    };
    let run = dir.join("runs/reproduce/mlp-s0");
    let mut first = reproduce().spawn().unwrap();
    wait_until(Duration::from_secs(300), "the first iteration", || {
        !metrics(&run).is_empty()
    });
    let stopped = std::process::Command::new("pkill")
        .args(["-TERM", "-f", &format!("run-dir {}", run.display())])
        .status()
        .unwrap();
    assert!(stopped.success(), "no learner of {} to stop", run.display());
    let status = wait_for(&mut first, Duration::from_secs(300), "the stopped reproduce.sh");
    assert!(!status.success(), "a run stopped short fails the script");
    let done = dir.join("results/experiments/mlp-s0");
    let saved = done.join("unfinished");
    assert!(saved.join("checkpoints/latest.safetensors").exists());
    assert!(!done.join("final.safetensors").exists());
    let kept = metrics(&saved);
    // Eight iterations leave the signal time to arrive before the last one.
    assert!((1..8).contains(&kept.len()), "{} rows saved", kept.len());

    std::fs::remove_dir_all(dir.join("runs")).unwrap();
    assert!(reproduce().status().unwrap().success());
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    assert!(
        log.contains(&format!(
            "resumed run: seed 0, 1 gradient threads, from iteration {}",
            kept.len()
        )),
        "{log}"
    );
    assert!(!log.contains("new run"), "{log}");
    let rows = metrics(&done);
    assert_eq!(rows.len(), 8);
    assert_eq!(
        rows[..kept.len()],
        kept[..],
        "the saved iterations are kept as they were"
    );
    assert!(done.join("final.safetensors").exists());
    assert!(!saved.exists(), "the saved state goes once the run is finished");
}

/// The budget comes from the recipe as the learner resolves it, so a recipe
/// the learner rejects stops the script before anything trains, with the
/// field named.
#[test]
fn a_recipe_the_learner_rejects_stops_the_script_naming_the_field() {
    let dir = temp_dir("reproduce-bad-recipe");
    let recipe = dir.join("zero.toml");
    std::fs::write(&recipe, "[ppo]\niterations = 0\n").unwrap();
    let out = std::process::Command::new("bash")
        .arg(root().join("scripts/reproduce.sh"))
        .args([
            "--config",
            recipe.to_str().unwrap(),
            "--models",
            "mlp",
            "--seeds",
            "1",
        ])
        .args(["--out", dir.to_str().unwrap()])
        .env("FAM_HGNN_BIN", bin_dir())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the script went on: {stderr}");
    assert!(
        stderr.contains("ppo.iterations"),
        "the field is not named: {stderr}"
    );
    assert!(!dir.join("runs").exists(), "something was set up for training");
}
