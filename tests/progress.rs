//! `scripts/launch.sh` in a terminal, as a new user runs it: driven in tmux,
//! its screen shows a progress bar that moves, with the iterations, the
//! transitions per second and an ETA; closing the terminal stops the run as
//! Ctrl-C does. Piped, it prints log lines, with `-` where no episode has
//! ended yet.

use std::process::Command;
use std::time::{Duration, Instant};

use e2e::{assert_run_gone, bin_dir, metrics, root, small_config, temp_dir, wait_until};

/// `script` in a detached 160 x 40 terminal of tmux session `session`.
fn start_terminal(session: &str, script: &str) {
    tmux(&[
        "new-session",
        "-d",
        "-s",
        session,
        "-x",
        "160",
        "-y",
        "40",
        script,
    ]);
}

fn tmux_missing() -> bool {
    let missing = Command::new("tmux").arg("-V").output().is_err();
    if missing {
        eprintln!("skipped: tmux is not installed (apt-get install tmux; .ci/run installs it)");
    }
    missing
}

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
    if tmux_missing() {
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
    start_terminal(&session, &script);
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
}

/// The terminal closed under a run (a hang-up: SIGHUP to every process of
/// it) stops it as Ctrl-C does: a checkpoint of the last complete iteration,
/// nothing of the run left in `/dev/shm` or the process table, and
/// `--resume` completes it with every iteration once.
#[test]
fn closing_the_terminal_stops_the_run_cleanly_and_it_resumes() {
    if tmux_missing() {
        return;
    }
    let dir = temp_dir("hangup");
    let config = small_config(&dir, 4, 2000, 6);
    let run_dir = dir.join("run");
    let out = dir.join("stdout.txt");
    let session = format!("fam-hgnn-hangup-{}", std::process::id());
    // stdout to a file (it names the run id); stderr, the bar, on the terminal.
    let script = format!(
        "FAM_HGNN_BIN={} {}/scripts/launch.sh --config {} --actors 2 --run-dir {} > {}",
        bin_dir().display(),
        root().display(),
        config.display(),
        run_dir.display(),
        out.display()
    );
    start_terminal(&session, &script);
    wait_until(Duration::from_secs(60), "the first iteration", || {
        !metrics(&run_dir).is_empty()
    });
    tmux(&["kill-session", "-t", &session]);
    let stdout = || std::fs::read_to_string(&out).unwrap_or_default();
    wait_until(
        Duration::from_secs(30),
        "launch.sh to finish after the hang-up",
        || stdout().contains("learner exited"),
    );
    let stdout = stdout();
    let start = stdout.find("(run id ").expect("launch.sh prints its run id") + "(run id ".len();
    let run = stdout[start..].split([',', ')']).next().unwrap().to_string();
    wait_until(
        Duration::from_secs(10),
        "every process of the run to exit",
        || {
            let ps = Command::new("pgrep").args(["-f", &run]).output().unwrap();
            ps.stdout.is_empty()
        },
    );
    assert_run_gone(&run);
    let log = std::fs::read_to_string(run_dir.join("train.log")).unwrap();
    assert!(log.contains("stopped by a signal"), "{log}");
    let stopped_at = metrics(&run_dir).len();
    assert!(
        stopped_at < 6,
        "the run was stopped, not finished: {stopped_at} iterations"
    );

    let resumed = Command::new(root().join("scripts/launch.sh"))
        .env("FAM_HGNN_BIN", bin_dir())
        .args(["--resume", "--actors", "2", "--run-dir"])
        .arg(&run_dir)
        .output()
        .unwrap();
    assert!(
        resumed.status.success(),
        "{}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    let iterations: Vec<String> = metrics(&run_dir)
        .iter()
        .map(|row| row.split(',').next().unwrap().to_string())
        .collect();
    let expected: Vec<String> = (1..=6).map(|i| i.to_string()).collect();
    assert_eq!(iterations, expected);
}

/// A Ctrl-C or hang-up reaches the learner twice, from the terminal and
/// through launch.sh, a moment apart: that is one stop, with its checkpoint
/// and its line in train.log, not the second request that exits at once.
#[test]
fn a_stop_request_that_arrives_twice_is_one_clean_stop() {
    let dir = temp_dir("twice");
    let config = small_config(&dir, 2, 1000, 50);
    let run_dir = dir.join("run");
    let mut learner = e2e::command("learner")
        .args(["train", "--config", config.to_str().unwrap(), "--run-dir"])
        .arg(&run_dir)
        .arg("--no-progress")
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    wait_until(Duration::from_secs(60), "the first iteration", || {
        !metrics(&run_dir).is_empty()
    });
    let pid = learner.id() as libc::pid_t;
    for signal in [libc::SIGTERM, libc::SIGINT] {
        // SAFETY: kill(2) on our own child, which has not been waited for.
        assert_eq!(unsafe { libc::kill(pid, signal) }, 0);
    }
    let status = e2e::wait_for(
        &mut learner,
        Duration::from_secs(30),
        "the learner after the stop",
    );
    let log = std::fs::read_to_string(run_dir.join("train.log")).unwrap();
    assert!(status.success(), "{status}: {log}");
    assert!(log.contains("stopped by a signal"), "{log}");
    assert!(metrics(&run_dir).len() < 50, "the run was stopped, not finished");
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
}
