//! The `actor` command line, run as a user runs it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

fn actor(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_actor"))
        .args(args)
        .output()
        .expect("the actor binary runs")
}

fn stdout_json(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actor-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The reference scenes: the committed copy, and the shared original when
/// it sits beside the checkout.
fn reference_files() -> Vec<PathBuf> {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = vec![here.join("tests/data/fam_vectors.json")];
    let shared = here.join("../../shared/fam_vectors.json");
    if shared.exists() {
        files.push(shared);
    }
    files
}

#[test]
fn fam_matches_every_reference_edge() {
    for file in reference_files() {
        let reference: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        let ours = stdout_json(&actor(&["fam", "--input", file.to_str().unwrap()]));
        assert_eq!(ours["seed"], reference["seed"]);
        let (ref_scenes, our_scenes) = (
            reference["scenes"].as_array().unwrap(),
            ours["scenes"].as_array().unwrap(),
        );
        assert_eq!(ref_scenes.len(), our_scenes.len());
        let mut checked = 0;
        for (r, o) in ref_scenes.iter().zip(our_scenes) {
            assert_eq!(r["nodes"], o["nodes"]);
            let (re, oe) = (r["edges"].as_array().unwrap(), o["edges"].as_array().unwrap());
            let n = r["nodes"].as_array().unwrap().len();
            assert_eq!(oe.len(), n * (n - 1));
            assert_eq!(re.len(), oe.len());
            for (a, b) in re.iter().zip(oe) {
                assert_eq!((&a["src"], &a["dst"]), (&b["src"], &b["dst"]));
                let f = |v: &Value, k: &str| v[k].as_f64().unwrap();
                assert!((f(a, "attention") - f(b, "attention")).abs() < 1e-5, "{a} vs {b}");
                assert!((f(a, "x2") - f(b, "x2")).abs() < 1e-2, "{a} vs {b}");
                assert!((f(a, "x1") - f(b, "x1")).abs() < 1e-4, "{a} vs {b}");
                checked += 1;
            }
        }
        assert!(checked > 1000, "{} holds {checked} edges", file.display());
    }
}

#[test]
fn fam_refuses_a_malformed_input_clearly() {
    let dir = temp_dir("fam-bad");
    let file = dir.join("bad.json");
    std::fs::write(
        &file,
        r#"{"scenes": [{"nodes": [[0, 0, 0, 0, 0, 0], [1, 2, 3]]}]}"#,
    )
    .unwrap();
    let out = actor(&["fam", "--input", file.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nodes[1] has 3 values"));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn apf_success_falls_as_obstacles_are_added() {
    let out = actor(&[
        "eval",
        "--policy",
        "apf",
        "--obstacles",
        "3,7,13",
        "--episodes",
        "100",
        "--seed",
        "5",
        "--json",
    ]);
    let report = stdout_json(&out);
    assert_eq!(report["policy"], "apf");
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    let mut success = vec![];
    for (row, n) in rows.iter().zip([3, 7, 13]) {
        assert_eq!(row["obstacles"], n);
        assert_eq!(row["episodes"], 100);
        let f = |k: &str| row[k].as_f64().unwrap();
        assert!((f("reached_rate") + f("timeout_rate") + f("out_of_map_rate") - 1.0).abs() < 1e-9);
        assert!(f("success_rate") <= f("reached_rate"));
        assert!(f("collision_rate") >= 0.0 && f("mean_return").is_finite());
        success.push(f("success_rate"));
    }
    assert!(success[0] > success[1] && success[1] > success[2], "{success:?}");
    assert!(success[0] - success[2] > 0.2, "{success:?}");
}

#[test]
fn eval_is_deterministic_in_its_seed() {
    let args = [
        "eval",
        "--policy",
        "apf",
        "--obstacles",
        "5",
        "--episodes",
        "20",
        "--seed",
        "9",
        "--json",
    ];
    assert_eq!(stdout_json(&actor(&args)), stdout_json(&actor(&args)));
    let mut other = args;
    other[8] = "10";
    assert_ne!(stdout_json(&actor(&args)), stdout_json(&actor(&other)));
}

#[test]
fn eval_prints_a_table_without_json() {
    let out = actor(&["eval", "--policy", "apf", "--obstacles", "3,5", "--episodes", "5"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("success") && text.contains("out-of-map"), "{text}");
    assert_eq!(text.lines().count(), 4, "{text}");
}

#[test]
fn bad_arguments_and_configs_are_refused_by_name() {
    let out = actor(&["eval", "--policy", "apf", "--obstacles", "17", "--episodes", "1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--obstacles"));
    let out = actor(&["eval", "--policy", "nonsense.safetensors", "--episodes", "1"]);
    assert!(!out.status.success());
    let dir = temp_dir("config-bad");
    let file = dir.join("bad.toml");
    std::fs::write(&file, "[world]\nobstacle_radius = -1.0\n").unwrap();
    let out = actor(&[
        "--config",
        file.to_str().unwrap(),
        "eval",
        "--policy",
        "apf",
        "--episodes",
        "1",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("world.obstacle_radius"));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn bench_env_reports_both_rates() {
    let r = stdout_json(&actor(&[
        "bench-env",
        "--obstacles",
        "3",
        "--seconds",
        "0.2",
        "--json",
    ]));
    assert_eq!(r["obstacles"], 3);
    assert!(r["env_steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(r["env_fam_steps_per_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn render_writes_an_svg_of_the_episode() {
    let dir = temp_dir("render");
    let file = dir.join("episode.svg");
    let out = actor(&[
        "render",
        "--policy",
        "apf",
        "--obstacles",
        "5",
        "--seed",
        "2",
        "--out",
        file.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let svg = std::fs::read_to_string(&file).unwrap();
    assert!(svg.starts_with("<svg"));
    assert_eq!(svg.matches("<title>obstacle").count(), 5);
    std::fs::remove_dir_all(dir).unwrap();
}

/// The committed checkpoint of `results/`.
fn committed_checkpoint() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../results/fam-hgnn-7obs.safetensors")
        .to_string_lossy()
        .into_owned()
}

#[test]
fn render_animates_an_episode_as_a_gif() {
    let dir = temp_dir("gif");
    let gif = dir.join("episode.gif");
    let out = actor(&[
        "render",
        "--policy",
        &committed_checkpoint(),
        "--seed",
        "3",
        "--every",
        "20",
        "--out",
        gif.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let said = String::from_utf8_lossy(&out.stderr);
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::RGBA);
    let mut decoder = options.read_info(std::fs::File::open(&gif).unwrap()).unwrap();
    let mut frames = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        frames += 1;
    }
    // One frame every 20 steps and the last: the count follows the episode's length.
    let steps: usize = said
        .split(" after ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .expect("the steps are said");
    assert_eq!(
        frames,
        steps.div_ceil(20) + usize::from(!(steps - 1).is_multiple_of(20)),
        "{said}"
    );
    assert!(said.contains(&format!("{frames} frames")), "{said}");
    let bad = actor(&[
        "render",
        "--policy",
        "apf",
        "--out",
        dir.join("x.png").to_str().unwrap(),
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains(".svg or .gif"));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn explain_gives_the_attention_of_actor_fam_and_normalised_rules() {
    let dir = temp_dir("explain");
    let explained = stdout_json(&actor(&[
        "explain",
        "--policy",
        &committed_checkpoint(),
        "--obstacles",
        "7",
        "--seed",
        "3",
        "--step",
        "150",
        "--json",
    ]));
    // The same scene through `actor fam`.
    let scene = serde_json::json!({"scenes": [{"nodes": explained["nodes"]}]});
    let input = dir.join("scene.json");
    std::fs::write(&input, scene.to_string()).unwrap();
    let fam = stdout_json(&actor(&["fam", "--input", input.to_str().unwrap()]));
    let edges = fam["scenes"][0]["edges"].as_array().expect("fam's edges");
    let n = explained["nodes"].as_array().unwrap().len();
    let explained_edges = explained["edges"].as_array().unwrap();
    assert_eq!(explained_edges.len(), 2 * (n - 1), "every edge of the robot");
    for e in explained_edges {
        let (src, dst) = (e["src"].as_u64().unwrap(), e["dst"].as_u64().unwrap());
        let same = edges
            .iter()
            .find(|f| f["src"].as_u64() == Some(src) && f["dst"].as_u64() == Some(dst))
            .unwrap_or_else(|| panic!("actor fam has no edge {src} -> {dst}"));
        let a = e["attention"].as_f64().unwrap();
        assert_eq!(
            a as f32,
            same["attention"].as_f64().unwrap() as f32,
            "{src} -> {dst}"
        );
        let rules = e["rules"].as_array().unwrap();
        if src + dst == 1 {
            assert!(
                rules.is_empty() && a == 1.0,
                "the robot-target pair is fixed at 1"
            );
            continue;
        }
        assert_eq!(rules.len(), 9);
        let weights: f64 = rules.iter().map(|r| r["weight"].as_f64().unwrap()).sum();
        assert!(
            (weights - 1.0).abs() < 1e-5,
            "{src} -> {dst}: the weights sum to {weights}"
        );
        let mean: f64 = rules
            .iter()
            .map(|r| r["weight"].as_f64().unwrap() * r["consequent"].as_f64().unwrap())
            .sum();
        assert!((mean - a).abs() < 1e-5, "{src} -> {dst}: {mean} against {a}");
    }
    let text = actor(&[
        "explain",
        "--policy",
        &committed_checkpoint(),
        "--seed",
        "3",
        "--step",
        "150",
        "--nearest",
    ]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert_eq!(text.matches("| rule |").count(), 2, "{text}");
    assert!(text.contains("action (left, right wheel)"), "{text}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn eval_samples_or_takes_the_mean_and_says_how_sure_each_rate_is() {
    let run = |mode: &str| {
        stdout_json(&actor(&[
            "eval",
            "--policy",
            &committed_checkpoint(),
            "--obstacles",
            "5,9",
            "--episodes",
            "20",
            "--seed",
            "4",
            "--mode",
            mode,
            "--json",
        ]))
    };
    let (mean, sample) = (run("mean"), run("sample"));
    assert_eq!(sample, run("sample"), "sampling is seeded by the episode");
    assert_eq!(
        (mean["mode"].as_str(), sample["mode"].as_str()),
        (Some("mean"), Some("sample"))
    );
    assert_ne!(mean["rows"], sample["rows"], "the sample acts otherwise");
    for row in mean["rows"]
        .as_array()
        .unwrap()
        .iter()
        .chain(sample["rows"].as_array().unwrap())
    {
        let rate = row["success_rate"].as_f64().unwrap();
        let ci = row["success_ci"].as_array().unwrap();
        let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
        assert!(lo <= rate && rate <= hi && hi - lo > 0.05, "{row}");
        if rate > 0.0 {
            let steps = row["mean_steps_success"].as_f64().unwrap();
            assert!(steps > 0.0 && steps <= 2000.0, "{row}");
        }
    }
    let table = actor(&[
        "eval",
        "--policy",
        &committed_checkpoint(),
        "--obstacles",
        "5",
        "--episodes",
        "5",
    ]);
    let table = String::from_utf8_lossy(&table.stdout);
    assert!(
        table.contains("95% interval") && table.contains("steps (succ.)"),
        "{table}"
    );
    let apf = actor(&["eval", "--policy", "apf", "--mode", "sample", "--episodes", "1"]);
    assert!(!apf.status.success());
    assert!(String::from_utf8_lossy(&apf.stderr).contains("--mode sample"));
}
