//! A short run's TensorBoard event files read back with TensorBoard's own
//! reader (`EventAccumulator`, from the `tensorboard` package on PyPI) and
//! compared with `metrics.csv` and `validation.csv`, column by column.
//!
//! The Python that has `tensorboard` comes from `TENSORBOARD_PYTHON`
//! (`.ci/run` sets it to a virtual environment it makes), else `python3`.

use std::path::Path;
use std::process::Command;

use e2e::{command, temp_dir};
use serde_json::Value;

const READER: &str = r#"
import json, math, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
ea = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0, "tensors": 0})
ea.Reload()
tags = ea.Tags()
finite = lambda v: v if math.isfinite(v) else None
scalars = {t: [[e.step, finite(e.value)] for e in ea.Scalars(t)] for t in tags["scalars"]}
texts = {t: ea.Tensors(t)[0].tensor_proto.string_val[0].decode() for t in tags["tensors"]}
print(json.dumps({"scalars": scalars, "texts": texts}))
"#;

fn python() -> Option<String> {
    let py = std::env::var("TENSORBOARD_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&py)
        .args(["-c", "import tensorboard"])
        .output()
        .is_ok_and(|o| o.status.success());
    ok.then_some(py)
}

fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines.map(|l| l.split(',').map(String::from).collect()).collect();
    (header, rows)
}

/// `metrics.csv`'s cell against TensorBoard's f32 scalar.
fn same(cell: &str, tb: &Value) -> bool {
    let want: f64 = cell.parse().unwrap_or(f64::NAN);
    match tb.as_f64() {
        None => want.is_nan(),
        Some(got) => (got - (want as f32) as f64).abs() <= 1e-6 * want.abs().max(1.0),
    }
}

#[test]
fn tensorboards_reader_sees_every_column_of_a_run() {
    let Some(py) = python() else {
        eprintln!("skipped: no Python with the tensorboard package (pip install tensorboard; .ci/run sets TENSORBOARD_PYTHON)");
        return;
    };
    let dir = temp_dir("tensorboard");
    let config = dir.join("tiny.toml");
    std::fs::write(
        &config,
        "[world]\nobstacles = 4\n[ppo]\nn_envs = 3\nn_steps = 128\nminibatch_size = 96\nepochs = 3\n\
         target_kl = 0.05\niterations = 4\n[run]\nseed = 5\n[validation]\nevery = 2\nepisodes = 2\nobstacles = 4\n",
    )
    .unwrap();
    let run = dir.join("run");
    let out = command("learner")
        .args([
            "train",
            "--config",
            config.to_str().unwrap(),
            "--run-dir",
            run.to_str().unwrap(),
            "--no-progress",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let read = Command::new(&py)
        .args(["-c", READER, run.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(read.status.success(), "{}", String::from_utf8_lossy(&read.stderr));
    let tb: Value = serde_json::from_slice(&read.stdout).unwrap();

    let (header, rows) = csv(&run.join("metrics.csv"));
    let transitions = header.iter().position(|c| c == "transitions").unwrap();
    for (k, column) in header.iter().enumerate() {
        let series = tb["scalars"][format!("train/{column}")]
            .as_array()
            .unwrap_or_else(|| panic!("no scalar train/{column}"));
        assert_eq!(series.len(), rows.len(), "{column}");
        for (row, point) in rows.iter().zip(series) {
            assert_eq!(
                point[0].as_u64().unwrap().to_string(),
                row[transitions],
                "{column}: its step"
            );
            assert!(
                same(&row[k], &point[1]),
                "{column}: {} in metrics.csv, {} in TensorBoard",
                row[k],
                point[1]
            );
        }
    }
    let (vheader, vrows) = csv(&run.join("validation.csv"));
    let success = vheader.iter().position(|c| c == "success_rate").unwrap();
    let series = tb["scalars"]["validation/success_rate"].as_array().unwrap();
    assert_eq!(series.len(), vrows.len());
    for (row, point) in vrows.iter().zip(series) {
        assert!(same(&row[success], &point[1]));
    }
    let text = tb["texts"]["config"].as_str().unwrap();
    let resolved = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(
        text.contains(resolved.trim()),
        "the config text holds the resolved config"
    );
}
