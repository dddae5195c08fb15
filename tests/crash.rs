//! The learner killed with SIGKILL at many different write calls of a short
//! run, through strace's fault injection: after every kill `--resume`
//! succeeds, and the run that results is the uninterrupted one, every
//! iteration once in `metrics.csv` and the same final weights.

use std::path::Path;
use std::process::{Command, Stdio};

use e2e::{bin_dir, temp_dir};
use model::checkpoint::Checkpoint;

const ITERATIONS: usize = 60;

fn have_strace() -> bool {
    Command::new("strace")
        .arg("-V")
        .output()
        .is_ok_and(|o| o.status.success())
}

fn config(dir: &Path) -> String {
    let path = dir.join("tiny.toml");
    std::fs::write(
        &path,
        format!(
            "[world]\nobstacles = 4\n[ppo]\nn_envs = 3\nn_steps = 128\nminibatch_size = 96\nepochs = 3\n\
             target_kl = 0.05\niterations = {ITERATIONS}\n[run]\nseed = 9\ncheckpoint_every = 2\n\
             [validation]\nevery = 2\nepisodes = 2\nobstacles = 4\nscene_seed = 77\n"
        ),
    )
    .unwrap();
    path.to_string_lossy().into_owned()
}

/// `learner train` of `run` (fresh, or `--resume` once its config is there)
/// under strace: every write traced into `trace` (or nowhere), the
/// `kill_at`-th write call killing the process.
fn traced_train(config: &str, run: &Path, trace: &str, kill_at: Option<usize>) -> std::process::Output {
    let mut cmd = Command::new("strace");
    cmd.args(["-f", "-qq", "-o", trace, "-e", "trace=write"]);
    if let Some(n) = kill_at {
        cmd.arg("-e").arg(format!("inject=write:signal=SIGKILL:when={n}"));
    }
    cmd.arg("--").arg(bin_dir().join("learner")).arg("train");
    if run.join("config.toml").exists() {
        cmd.arg("--resume");
    } else {
        cmd.args(["--config", config]);
    }
    cmd.arg("--run-dir").arg(run).arg("--no-progress");
    cmd.stdout(Stdio::null()).output().expect("strace runs")
}

fn column(csv: &Path) -> Vec<usize> {
    std::fs::read_to_string(csv)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect()
}

#[test]
fn a_learner_killed_at_any_write_resumes_to_the_uninterrupted_run() {
    if !have_strace() {
        eprintln!("skipped: strace is not installed (apt-get install strace; .ci/run installs it)");
        return;
    }
    let dir = temp_dir("crash");
    let config = config(&dir);

    // The uninterrupted run, and how many write calls it makes.
    let straight = dir.join("straight");
    let trace = dir.join("writes.txt");
    let out = traced_train(&config, &straight, trace.to_str().unwrap(), None);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let writes = std::fs::read_to_string(&trace).unwrap().lines().count();
    let per_iteration = (writes / ITERATIONS).max(1);

    // Kills at pseudo-random write calls, each run resuming the last one's.
    let run = dir.join("run");
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let (mut kills, mut trials) = (0, 0);
    let mut kill_points = std::collections::BTreeSet::new();
    loop {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let at = 1 + (state % (5 * per_iteration) as u64) as usize;
        let out = traced_train(&config, &run, "/dev/null", Some(at));
        trials += 1;
        if out.status.success() {
            break;
        }
        use std::os::unix::process::ExitStatusExt;
        let killed =
            out.status.signal() == Some(libc::SIGKILL) || out.status.code() == Some(128 + libc::SIGKILL);
        assert!(
            killed,
            "trial {trials} (a kill at write {at}) failed otherwise: {:?}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        kills += 1;
        kill_points.insert(at);
        assert!(trials < 600, "the run made no progress in {trials} trials");
    }
    eprintln!(
        "{kills} kills at {} different write calls of {writes}",
        kill_points.len()
    );
    assert!(kills >= 30, "only {kills} kills: the test needs at least 30");

    assert_eq!(
        column(&run.join("metrics.csv")),
        (1..=ITERATIONS).collect::<Vec<_>>()
    );
    assert_eq!(
        column(&run.join("validation.csv")),
        (2..=ITERATIONS).step_by(2).collect::<Vec<_>>()
    );
    let weights = |d: &Path| {
        Checkpoint::load(&d.join("checkpoints/latest.safetensors"))
            .unwrap()
            .tensors
    };
    assert!(
        weights(&run) == weights(&straight),
        "the resumed run's final weights differ"
    );
}
