//! `scripts/launch.sh` in a terminal, as a new user runs it: driven in tmux,
//! its screen shows a progress bar that moves, with the iterations, the
//! transitions per second and an ETA. Piped, it prints log lines, with `-`
//! where no episode has ended yet.

use std::process::Command;
use std::time::{Duration, Instant};

use e2e::{bin_dir, root, temp_dir};

fn tmux(args: &[&str]) -> String {
    let out = Command::new("tmux").args(args).output().expect("tmux runs");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The iteration count the bar shows (`12/200 it`), if any. Lines printed
/// beside the bar can leave an old copy of it higher up the screen: the
/// largest count is the bar's.
fn bar_position(screen: &str) -> Option<usize> {
    screen
        .lines()
        .filter_map(|l| {
            let at = l.find("/200 it")?;
            l[..at].rsplit(|c: char| !c.is_ascii_digit()).next()?.parse().ok()
        })
        .max()
}

#[test]
fn launch_shows_a_moving_progress_bar_on_a_terminal() {
    if Command::new("tmux").arg("-V").output().is_err() {
        eprintln!("skipped: tmux is not installed (apt-get install tmux; .ci/run installs it)");
        return;
    }
    let dir = temp_dir("progress");
    let session = format!("fam-hgnn-progress-{}", std::process::id());
    let script = format!(
        "FAM_HGNN_BIN={} {}/scripts/launch.sh --config {}/configs/smoke.toml --actors 2 --run-dir {}/run",
        bin_dir().display(),
        root().display(),
        root().display(),
        dir.display()
    );
    tmux(&[
        "new-session",
        "-d",
        "-s",
        &session,
        "-x",
        "160",
        "-y",
        "40",
        &script,
    ]);
    let started = Instant::now();
    let (mut first, mut moved, mut screen) = (None, false, String::new());
    while started.elapsed() < Duration::from_secs(120) && !moved {
        std::thread::sleep(Duration::from_millis(250));
        screen = tmux(&["capture-pane", "-p", "-t", &session]);
        if let Some(p) = bar_position(&screen) {
            let p0 = *first.get_or_insert(p);
            moved = p > p0;
        }
    }
    // Ctrl-C: the run stops cleanly.
    tmux(&["send-keys", "-t", &session, "C-c", ""]);
    let stop = Instant::now();
    while stop.elapsed() < Duration::from_secs(30) && tmux(&["list-sessions"]).contains(&session) {
        std::thread::sleep(Duration::from_millis(200));
    }
    tmux(&["kill-session", "-t", &session]);
    assert!(moved, "no moving bar on the screen:\n{screen}");
    let bar = screen.lines().rfind(|l| l.contains("/200 it")).unwrap();
    assert!(bar.contains("transitions/s"), "{bar}");
    assert!(bar.contains("ETA"), "{bar}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn piped_it_prints_log_lines_with_a_dash_before_the_first_episode() {
    let dir = temp_dir("piped");
    let config = dir.join("first.toml");
    // Iterations far shorter than an episode: none ends in the first.
    std::fs::write(
        &config,
        "[world]\nobstacles = 3\n[ppo]\nn_envs = 2\nn_steps = 64\nminibatch_size = 64\nepochs = 1\niterations = 2\n\
         [validation]\nevery = 0\n",
    )
    .unwrap();
    let out = Command::new(root().join("scripts/launch.sh"))
        .env("FAM_HGNN_BIN", bin_dir())
        .args(["--config", config.to_str().unwrap(), "--actors", "1", "--run-dir"])
        .arg(dir.join("run"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let line = err
        .lines()
        .find(|l| l.contains("iteration 1:"))
        .unwrap_or_else(|| panic!("{err}"));
    assert!(line.contains("return -, success -"), "{line}");
    assert!(!err.contains("NaN"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}
