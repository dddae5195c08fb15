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
