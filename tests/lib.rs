//! Helpers of the end-to-end tests: where the binaries are, unique run ids,
//! temporary folders, and waiting with a deadline.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

/// The folder of the `actor` and `learner` binaries of this build.
pub fn bin_dir() -> PathBuf {
    // target/<profile>/deps/transport-<hash> -> target/<profile>
    let exe = std::env::current_exe().expect("the test binary's path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>")
        .to_path_buf();
    for b in ["actor", "learner"] {
        assert!(
            dir.join(b).exists(),
            "{} is not built: run the tests with `cargo test --workspace`",
            dir.join(b).display()
        );
    }
    dir
}

/// The repository root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A run id no other test (or run) uses.
pub fn run_id(test: &str) -> String {
    format!("e2e-{test}-{}", std::process::id())
}

/// A test's own temporary folder: removed when the test passes, kept (and its
/// path printed) when it fails, so that the runs it held can be looked into.
pub struct Scratch(tempfile::TempDir);

impl std::ops::Deref for Scratch {
    type Target = Path;

    fn deref(&self) -> &Path {
        self.0.path()
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        self.0.path()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.disable_cleanup(true);
            eprintln!("the failed test's files are kept in {}", self.0.path().display());
        }
    }
}

/// A fresh temporary folder named after the test.
pub fn temp_dir(test: &str) -> Scratch {
    let dir = tempfile::Builder::new()
        .prefix(&format!("fam-hgnn-{}-", run_id(test)))
        .tempdir()
        .expect("a temporary folder");
    Scratch(dir)
}

/// `actor` or `learner` as a command.
pub fn command(bin: &str) -> Command {
    Command::new(bin_dir().join(bin))
}

/// Waits for a child at most `limit`; kills it and panics past that.
pub fn wait_for(child: &mut Child, limit: Duration, what: &str) -> ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what} did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits until `cond` holds, at most `limit`.
pub fn wait_until(limit: Duration, what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Rows of a run's metrics.csv without the timing columns.
pub fn metrics(run_dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap_or_default();
    text.lines()
        .skip(1)
        .map(|l| l.split(',').take(14).collect::<Vec<_>>().join(","))
        .collect()
}

/// Asserts that nothing of the run is left in shared memory: no node, alive
/// or dead (this check cleans nothing up itself).
pub fn assert_run_gone(run: &str) {
    actor::process::transport::quiet_logging();
    let left = actor::process::transport::run_nodes(run).unwrap();
    assert!(left.is_empty(), "run {run} left nodes behind: {left:?}");
    let prefix = actor::process::transport::domain_prefix(run);
    let files: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default();
    assert!(files.is_empty(), "run {run} left files in /dev/shm: {files:?}");
}

/// A small config: `iterations` iterations of `n_envs x n_steps`.
pub fn small_config(dir: &Path, n_envs: usize, n_steps: usize, iterations: usize) -> PathBuf {
    let path = dir.join("small.toml");
    std::fs::write(
        &path,
        format!(
            "[world]\nobstacles = 4\n[ppo]\nn_envs = {n_envs}\nn_steps = {n_steps}\nminibatch_size = 256\n\
             epochs = 2\ntarget_kl = 0.05\niterations = {iterations}\n[run]\nseed = 3\ncheckpoint_every = 1\n"
        ),
    )
    .unwrap();
    path
}

/// One column of a run's metrics.csv, by name.
pub fn column(run_dir: &Path, name: &str) -> Vec<f64> {
    let text = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let k = lines
        .next()
        .unwrap()
        .split(',')
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("metrics.csv has no column {name}"));
    lines
        .map(|l| l.split(',').nth(k).unwrap().parse().unwrap())
        .collect()
}
