//! The run page in a real browser: a short run's `report.html` (written by
//! training after each validation, and by `learner report`) opened in
//! headless Chromium, its DOM checked for the curves, the validation table,
//! the episode and the size transfer with every picture loaded, a
//! screenshot checked for the plots' and the episode's colours, and no
//! console message.

use std::path::Path;
use std::process::{Command, Output};

use e2e::{command, temp_dir};

fn chromium(profile: &Path, args: &[&str], page: &Path) -> Output {
    Command::new("chromium")
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--enable-logging=stderr",
            "--v=0",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .arg(format!("file://{}", page.display()))
        .output()
        .expect("chromium runs")
}

/// Pixels of the screenshot within a few levels of `rgb`.
fn count_colour(png_path: &Path, rgb: [u8; 3]) -> usize {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png_path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    buf[..info.buffer_size()]
        .chunks(channels)
        .filter(|p| p.iter().zip(rgb).all(|(&a, b)| a.abs_diff(b) <= 6))
        .count()
}

#[test]
fn the_run_page_opens_in_chromium_with_its_plots_and_episode() {
    if Command::new("chromium").arg("--version").output().is_err() {
        eprintln!("skipped: chromium is not installed (apt-get install chromium; .ci/run installs it)");
        return;
    }
    let dir = temp_dir("run-page");
    let config = dir.join("tiny.toml");
    std::fs::write(
        &config,
        "[world]\nobstacles = 4\n[ppo]\nn_envs = 3\nn_steps = 128\nminibatch_size = 96\nepochs = 3\niterations = 4\n\
         [validation]\nevery = 2\nepisodes = 2\nobstacles = 4\n",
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
    let page = run.join("report.html");
    assert!(page.exists(), "training writes the page after a validation");

    let eval = command("actor")
        .args(["eval", "--policy"])
        .arg(run.join("checkpoints/latest.safetensors"))
        .args(["--obstacles", "3,5", "--episodes", "3", "--json"])
        .output()
        .unwrap();
    assert!(eval.status.success());
    std::fs::write(run.join("size-transfer.json"), &eval.stdout).unwrap();
    let out = command("learner")
        .args(["report", "--run-dir", run.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let dom = chromium(&dir.join("profile-dom"), &["--dump-dom"], &page);
    let html = String::from_utf8_lossy(&dom.stdout);
    let log = String::from_utf8_lossy(&dom.stderr);
    assert!(
        html.contains("data-pictures=\"loaded\""),
        "a picture did not load"
    );
    for id in ["curves", "validation", "episode", "transfer", "config"] {
        assert!(html.contains(&format!("id=\"{id}\"")), "no #{id} on the page");
    }
    assert!(html.contains("<svg"), "the episode is drawn inline");
    assert!(!log.contains(":CONSOLE"), "console messages:\n{log}");

    let shot = dir.join("shot.png");
    let screen = chromium(
        &dir.join("profile-shot"),
        &[
            "--window-size=1000,2600",
            &format!("--screenshot={}", shot.display()),
        ],
        &page,
    );
    assert!(shot.exists(), "{}", String::from_utf8_lossy(&screen.stderr));
    // The validation series of the curves (matplotlib orange) and the
    // episode's attention edges (a darker orange) are both on the screen.
    assert!(
        count_colour(&shot, [255, 127, 14]) > 20,
        "no validation series in the screenshot"
    );
    assert!(
        count_colour(&shot, [224, 112, 0]) > 50,
        "no attention edges in the screenshot"
    );
}
