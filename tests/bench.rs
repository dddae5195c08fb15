//! The benchmarks as a user runs them: real processes on real shared memory,
//! checked for complete, consistent reports and for leaving nothing behind.
//! (The figures themselves are not asserted: speed belongs in the reports.)

use std::time::Duration;

use e2e::{assert_run_gone, bin_dir, command, root, run_id, temp_dir, wait_for};
use serde_json::Value;

fn json_of(args: &[&str]) -> Value {
    let mut child = command("learner")
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let status = wait_for(&mut child, Duration::from_secs(120), args[0]);
    let out = child.wait_with_output().unwrap();
    assert!(status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

fn f(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("no number {key} in {v}"))
}

#[test]
fn bench_transport_times_every_message_of_both_transports() {
    let run = run_id("bench-transport");
    let r = json_of(&[
        "bench-transport",
        "--messages",
        "300",
        "--warmup",
        "20",
        "--actors",
        "2",
        "--run-id",
        &run,
        "--json",
    ]);
    for (what, receivers) in [("chunk", 1.0), ("weights", 2.0)] {
        for via in ["iceoryx2", "uds"] {
            let p = &r[what][via];
            assert_eq!(f(p, "count"), 280.0 * receivers, "{what} {via}: {p}");
            let q: Vec<f64> = ["p50_us", "p90_us", "p99_us", "p999_us", "max_us"]
                .iter()
                .map(|k| f(p, k))
                .collect();
            assert!(q[0] > 0.0, "{what} {via}: {p}");
            assert!(
                q.windows(2).all(|w| w[0] <= w[1]),
                "{what} {via}: percentiles out of order: {p}"
            );
        }
    }
    assert_eq!(
        f(&r, "chunk_bytes"),
        std::mem::size_of::<shm_types::TrajectoryChunk>() as f64
    );
    assert_run_gone(&run);
}

#[test]
fn bench_collect_reports_every_point_of_the_grid() {
    let run = run_id("bench-collect");
    let points = json_of(&[
        "bench-collect",
        "--actors",
        "1,2",
        "--envs",
        "2",
        "--steps",
        "256",
        "--iterations",
        "2",
        "--run-id",
        &run,
        "--json",
    ]);
    let points = points.as_array().expect("an array of points");
    assert_eq!(points.len(), 2);
    for (p, actors) in points.iter().zip([1.0, 2.0]) {
        assert_eq!(f(p, "actors"), actors);
        assert_eq!(f(p, "transitions"), actors * 2.0 * 256.0 * 2.0, "{p}");
        assert!(
            f(p, "transitions_per_s") > 0.0 && f(p, "chunk_p50_us") > 0.0,
            "{p}"
        );
        assert_run_gone(&format!("{run}-{actors}x2"));
    }
}

#[test]
fn bench_sh_quick_writes_a_complete_report_with_its_plots() {
    let dir = temp_dir("bench-sh");
    let out = dir.join("BENCHMARKS.md");
    let status = std::process::Command::new("bash")
        .arg(root().join("scripts/bench.sh"))
        .args(["--quick", "--out", out.to_str().unwrap()])
        .env("FAM_HGNN_BIN", bin_dir())
        .status()
        .unwrap();
    assert!(status.success());
    let md = std::fs::read_to_string(&out).unwrap();
    for section in [
        "## The host's speed during this run",
        "| (the end of the run) | ",
        "## 1. The world",
        "## 2. Transport latency",
        "## 3. Collection throughput",
        "## 4. The learner",
        "## 5. End to end",
        "quick run",
        "the learner's check on arrival",
        "### 2b. A remote actor's chunk over Zenoh",
        "Zenoh, TLS with mutual authentication",
        "Zenoh, plain TCP",
        "Each model's step on one thread",
        "The same step in PyTorch",
        "| FAM-HGNN | ",
        "| GAT | ",
        "| MLP | ",
        "Its training success rate over its last 1 iteration: **",
        "No in-process run of 1 iterations in `",
    ] {
        assert!(md.contains(section), "no `{section}` in:\n{md}");
    }
    // The measured sections, not the notes on what was tried (prose).
    let figures = md
        .split("## The two slowest stages, and what was tried")
        .next()
        .unwrap();
    assert!(
        !figures.contains("NaN") && !figures.contains("n/a"),
        "a figure is missing:\n{md}"
    );
    for png in ["latency.png", "scaling.png"] {
        let bytes = std::fs::read(dir.join("bench").join(png)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "{png} is no PNG");
    }
}
