//! A learner with one local (iceoryx2) and one remote (Zenoh) actor, the
//! remote one in its own network namespace joined by a veth pair:
//! - the README's two-host recipe (certificates, `launch.sh --listen tls/`,
//!   `launch-actors.sh --connect`) with `configs/smoke.toml` run for 400
//!   iterations, the link cut mid-run and restored;
//! - hosts without the run's certificate (none, another CA's) refused while
//!   a signed one trains, receiving nothing;
//! - a remote actor's malformed chunks refused (over `--insecure` TCP).
//!
//! Needs root and iproute2; skipped with a message where a namespace cannot
//! be made. Built only with `--features zenoh` (the README's test command
//! has it).

use std::io::Write;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use learner::bench::netns::Netns;

use e2e::{assert_run_gone, bin_dir, column, command, root, temp_dir, wait_for, wait_until};

/// A script in a process group of its own, the whole group killed if the
/// test fails before the script exits.
struct Reaped(std::process::Child);

impl Reaped {
    fn spawn(command: &mut Command) -> Self {
        use std::os::unix::process::CommandExt;
        Self(command.process_group(0).spawn().unwrap())
    }
}

impl Drop for Reaped {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let group = format!("-{}", self.0.id());
            let _ = Command::new("kill").args(["-KILL", "--", &group]).status();
            let _ = self.0.wait();
        }
    }
}

/// Removes what a failed test's killed processes left of the run in shared
/// memory (dropped after the processes, which are declared later).
struct CleanupOnDrop(Option<String>);

impl Drop for CleanupOnDrop {
    fn drop(&mut self) {
        if let Some(run) = &self.0 {
            let _ = command("actor").args(["cleanup", "--run", run]).output();
        }
    }
}

fn log_has(path: &Path, needle: &str) -> bool {
    std::fs::read_to_string(path).is_ok_and(|t| t.contains(needle))
}

/// Certificates as the README's recipe makes them: the run CA and the
/// learner's certificate for `hosts` in `dir/learner`, and one actor host's
/// key, signed certificate and the CA in `dir/<actor>`.
fn make_certs(dir: &Path, hosts: &[String], actor: &str) -> (PathBuf, PathBuf) {
    let run = |bin: &str, args: &[&str]| {
        let out = command(bin).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{bin} {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let (learner, host) = (dir.join("learner"), dir.join(actor));
    let learner_s = learner.to_str().unwrap();
    let mut init = vec!["certs", "init", "--dir", learner_s];
    for h in hosts {
        init.extend(["--host", h.as_str()]);
    }
    run("learner", &init);
    run(
        "actor",
        &[
            "certs",
            "request",
            "--dir",
            host.to_str().unwrap(),
            "--name",
            actor,
        ],
    );
    let csr = host.join("actor.csr");
    let signed = host.join("actor.pem");
    run(
        "learner",
        &[
            "certs",
            "sign",
            "--dir",
            learner_s,
            "--csr",
            csr.to_str().unwrap(),
            "--out",
            signed.to_str().unwrap(),
        ],
    );
    std::fs::copy(learner.join("ca.pem"), host.join("ca.pem")).unwrap();
    (learner, host)
}

/// A free port on `ip`.
fn free_port(ip: std::net::Ipv4Addr) -> u16 {
    TcpListener::bind((ip, 0)).unwrap().local_addr().unwrap().port()
}

fn rows(run_dir: &Path) -> usize {
    std::fs::read_to_string(run_dir.join("metrics.csv")).map_or(0, |t| t.lines().count().saturating_sub(1))
}

#[test]
fn a_remote_actor_behind_a_cut_link_drops_out_and_rejoins() {
    let ns = match Netns::create("e2e") {
        Ok(ns) => ns,
        Err(e) => {
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED a_remote_actor_behind_a_cut_link_drops_out_and_rejoins: cannot make a network namespace \
                 (needs root and iproute2): {e}"
            );
            return;
        }
    };
    let dir = temp_dir("remote");
    let run_dir = dir.join("run");
    let endpoint = format!("tls/{}:{}", ns.host_ip, free_port(ns.host_ip));
    let (learner_certs, host_certs) = make_certs(&dir, &[ns.host_ip.to_string()], "host-b");
    // configs/smoke.toml, run longer so that the cut and the return both
    // fall well within the run.
    let smoke = std::fs::read_to_string(root().join("configs/smoke.toml")).unwrap();
    let longer = smoke.replacen("iterations = 200", "iterations = 400", 1);
    assert_ne!(
        smoke, longer,
        "configs/smoke.toml no longer says `iterations = 200`"
    );
    let config = dir.join("smoke-longer.toml");
    std::fs::write(&config, longer).unwrap();
    let mut cleanup = CleanupOnDrop(None);
    let launch_out = dir.join("launch.out");
    let err = dir.join("launch.err");

    // The two-host recipe of the README: launch.sh --listen on this host,
    // launch-actors.sh --connect on the other one.
    let mut launch = Reaped::spawn(
        Command::new(root().join("scripts/launch.sh"))
            .env("FAM_HGNN_BIN", bin_dir())
            .arg("--config")
            .arg(&config)
            .arg("--run-dir")
            .arg(&run_dir)
            .args(["--actors", "1", "--listen", &endpoint, "--remote-actors", "1"])
            .arg("--tls")
            .arg(&learner_certs)
            .stdout(std::fs::File::create(&launch_out).unwrap())
            .stderr(std::fs::File::create(&err).unwrap()),
    );
    let remote_log = dir.join("remote.err");
    let mut remote = Reaped::spawn(
        ns.command(root().join("scripts/launch-actors.sh"))
            .args(["--connect", &endpoint, "--actors", "1", "--no-restart"])
            .arg("--tls")
            .arg(&host_certs)
            .env("FAM_HGNN_BIN", bin_dir())
            .stdout(std::fs::File::create(dir.join("remote.out")).unwrap())
            .stderr(std::fs::File::create(&remote_log).unwrap()),
    );
    wait_until(Duration::from_secs(20), "launch.sh to name the run", || {
        log_has(&launch_out, "(run id ")
    });
    let text = std::fs::read_to_string(&launch_out).unwrap();
    let run = text
        .split("(run id ")
        .nth(1)
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .to_string();
    cleanup.0 = Some(run.clone());

    wait_until(Duration::from_secs(60), "the remote actor to join", || {
        log_has(&err, "1 of 1 remote actors joined")
    });
    wait_until(
        Duration::from_secs(60),
        "three iterations with both actors",
        || rows(&run_dir) >= 3,
    );
    let full = column(&run_dir, "transitions")[0];
    assert_eq!(
        full, 4096.0,
        "an iteration with both actors has every environment"
    );

    // Cut the link: the learner notices within a few seconds and goes on.
    let cut = Instant::now();
    ns.set_link(false).unwrap();
    wait_until(Duration::from_secs(10), "the learner to notice the cut", || {
        log_has(
            &err,
            &format!("remote actor 1 of run {run} lost its liveliness token"),
        )
    });
    let noticed = cut.elapsed();
    assert!(
        noticed < Duration::from_secs(6),
        "the cut was noticed after {noticed:?}"
    );
    wait_until(
        Duration::from_secs(30),
        "the learner to give the remote actor up",
        || log_has(&err, "go on without environments 4..8"),
    );
    let at_gone = rows(&run_dir);
    wait_until(
        Duration::from_secs(30),
        "iterations without the remote actor",
        || rows(&run_dir) >= at_gone + 3,
    );

    // Restore it: the same actor process rejoins without a restart.
    ns.set_link(true).unwrap();
    wait_until(Duration::from_secs(30), "the remote actor to come back", || {
        log_has(&err, &format!("remote actor 1 of run {run} is back\n"))
    });
    let at_back = rows(&run_dir);
    wait_until(Duration::from_secs(60), "iterations after the return", || {
        rows(&run_dir) >= at_back + 3
    });
    let transitions = column(&run_dir, "transitions");
    let per_iteration: Vec<f64> = transitions.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(
        per_iteration.contains(&2048.0),
        "some iteration ran with the local actor's environments alone"
    );
    assert_eq!(
        per_iteration.last().copied(),
        Some(4096.0),
        "the remote actor's environments are back in the last iteration: {per_iteration:?}"
    );

    let status = wait_for(&mut launch.0, Duration::from_secs(300), "launch.sh");
    let log = std::fs::read_to_string(&err).unwrap_or_default();
    assert!(status.success(), "launch.sh: {status}\n{log}");
    assert_eq!(rows(&run_dir), 400, "the run completes");
    assert!(log.contains("actor 0: the learner finished the run"), "{log}");
    let remote_status = wait_for(&mut remote.0, Duration::from_secs(20), "launch-actors.sh");
    let remote_text = std::fs::read_to_string(&remote_log).unwrap_or_default();
    assert!(
        remote_status.success(),
        "launch-actors.sh: {remote_status}\n{remote_text}"
    );
    assert!(
        remote_text.contains("remote actor 1: the learner finished the run"),
        "{remote_text}"
    );
    assert!(
        !remote_text.contains("starting it again"),
        "the remote actor rejoined without a restart"
    );
    assert_run_gone(&run);
    drop(ns);
}

#[test]
fn bench_zenoh_measures_a_chunk_across_the_link() {
    let out = command("learner")
        .args(["bench-zenoh", "--messages", "300", "--stream", "200", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["latency"]["count"], 200, "300 messages less the warm-up of 100");
    assert_eq!(r["chunk_bytes"], 48 + 256 * 1760);
    let p50 = r["latency"]["p50_us"].as_f64().unwrap();
    let p99 = r["latency"]["p99_us"].as_f64().unwrap();
    assert!(p50 > 0.0 && p99 >= p50, "{r}");
    assert!(r["chunks_per_s"].as_f64().unwrap() > 0.0, "{r}");
    assert!(r["link"].as_str().unwrap().contains("namespace") || r["link"] == "loopback TCP");
}

/// How the learner listens and the remote actor connects.
struct Link {
    listen: String,
    connect: String,
    learner: Vec<String>,
    remote: Vec<String>,
}

impl Link {
    /// Plain TCP on `ns`'s link, both sides `--insecure`.
    fn insecure(ns: &Netns) -> Self {
        let endpoint = format!("tcp/{}:{}", ns.host_ip, free_port(ns.host_ip));
        Link {
            listen: endpoint.clone(),
            connect: endpoint,
            learner: vec!["--insecure".into()],
            remote: vec!["--insecure".into()],
        }
    }
}

/// One run of `config` with a learner of one local actor and one remote
/// actor (in `ns`, `--poison` or not), with `others` (commands of other
/// hosts) started beside it; its run directory, the learner's log and what
/// the others printed.
fn local_and_remote_run(
    ns: &Netns,
    dir: &Path,
    config: &Path,
    name: &str,
    link: &Link,
    remote_hooks: &[&str],
    others: Vec<Command>,
) -> (PathBuf, String, Vec<String>) {
    let run = e2e::run_id(name);
    let run_dir = dir.join(name);
    let _cleanup = CleanupOnDrop(Some(run.clone()));
    let mut learner = Reaped::spawn(
        command("learner")
            .args([
                "train",
                "--config",
                config.to_str().unwrap(),
                "--run-dir",
                run_dir.to_str().unwrap(),
            ])
            .args([
                "--no-progress",
                "--transport",
                "shm",
                "--run-id",
                &run,
                "--actors",
                "1",
            ])
            .args(["--listen", &link.listen, "--remote-actors", "1"])
            .args(&link.learner)
            .stderr(std::process::Stdio::piped()),
    );
    let mut others: Vec<Reaped> = others
        .into_iter()
        .map(|mut c| {
            Reaped::spawn(
                c.stdout(std::process::Stdio::piped())
                    .stderr(std::process::Stdio::null()),
            )
        })
        .collect();
    let mut local = Reaped::spawn(
        command("actor")
            .args([
                "--config",
                config.to_str().unwrap(),
                "run",
                "--run",
                &run,
                "--actor-id",
                "0",
                "--actors",
                "2",
            ])
            .stderr(std::process::Stdio::null()),
    );
    let mut remote_cmd = ns.command(bin_dir().join("actor"));
    remote_cmd
        .args(["connect", "--connect", &link.connect])
        .args(&link.remote);
    remote_cmd.args(remote_hooks);
    let remote_log = std::fs::File::create(dir.join(format!("{name}.remote.err"))).unwrap();
    let mut remote = Reaped::spawn(remote_cmd.stderr(remote_log));
    assert!(wait_for(&mut remote.0, Duration::from_secs(120), "the remote actor").success());
    assert!(wait_for(&mut local.0, Duration::from_secs(20), "the local actor").success());
    let take = |r: &mut Reaped| {
        std::mem::replace(&mut r.0, Command::new("true").spawn().unwrap())
            .wait_with_output()
            .unwrap()
    };
    let out = take(&mut learner);
    let said = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{said}");
    let heard = others
        .iter_mut()
        .map(|o| String::from_utf8_lossy(&take(o).stdout).into_owned())
        .collect();
    (run_dir, said, heard)
}

/// Skips a test where a namespace cannot be made.
fn namespace(tag: &str, test: &str) -> Option<Netns> {
    match Netns::create(tag) {
        Ok(ns) => Some(ns),
        Err(e) => {
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED {test}: cannot make a network namespace (needs root and iproute2): {e}"
            );
            None
        }
    }
}

/// Three hosts, each in a namespace of its own: one with a certificate of
/// the run's CA, one without a certificate, one with another CA's. The
/// learner listens on every address; the signed host trains as over plain
/// TCP, the others are refused at the handshake, by address, and receive
/// neither a config nor a weights message.
#[test]
fn only_a_host_with_the_run_s_certificate_joins() {
    let test = "only_a_host_with_the_run_s_certificate_joins";
    let Some(signed) = namespace("tls1", test) else {
        return;
    };
    let Some(bare) = namespace("tls2", test) else {
        return;
    };
    let Some(foreign) = namespace("tls3", test) else {
        return;
    };
    let dir = temp_dir("remote-tls");
    let config = e2e::small_config(&dir, 4, 300, 5);
    let hosts: Vec<String> = [&signed, &bare, &foreign]
        .iter()
        .map(|n| n.host_ip.to_string())
        .collect();
    let (learner_certs, signed_certs) = make_certs(&dir, &hosts, "signed");
    let (_, foreign_certs) = make_certs(&dir.join("other"), &[foreign.host_ip.to_string()], "foreign");
    let port = free_port(std::net::Ipv4Addr::UNSPECIFIED);
    let on = |ns: &Netns| format!("tls/{}:{port}", ns.host_ip);
    let link = Link {
        listen: format!("tls/0.0.0.0:{port}"),
        connect: on(&signed),
        learner: vec!["--tls".into(), learner_certs.to_string_lossy().into_owned()],
        remote: vec!["--tls".into(), signed_certs.to_string_lossy().into_owned()],
    };
    let probe = |ns: &Netns, how: &[&str]| {
        let mut c = ns.command(bin_dir().join("actor"));
        c.args(["probe", "--connect", &on(ns), "--listen-for", "8"])
            .args(how);
        c
    };
    let ca = learner_certs.join("ca.pem");
    let strangers = vec![
        probe(&bare, &["--no-certificate-trusting", ca.to_str().unwrap()]),
        probe(&foreign, &["--tls", foreign_certs.to_str().unwrap()]),
    ];
    let (alone, _, _) = local_and_remote_run(&signed, &dir, &config, "alone", &link, &[], Vec::new());
    let (beside, said, heard) = local_and_remote_run(&signed, &dir, &config, "beside", &link, &[], strangers);
    for (ns, what) in [(&bare, "peer sent no certificates"), (&foreign, "UnknownCA")] {
        assert!(
            said.contains(&format!("refused a remote host at {}:", ns.peer_ip)) && said.contains(what),
            "no refusal of {} ({what}):\n{said}",
            ns.peer_ip
        );
    }
    for report in &heard {
        let r: serde_json::Value =
            serde_json::from_str(report.trim()).unwrap_or_else(|e| panic!("{e}: {report}"));
        assert_eq!(r["session"], false, "{r}");
        assert_eq!(r["join_replies"], 0, "a stranger got the config: {r}");
        assert_eq!(r["samples"], 0, "a stranger got weights: {r}");
    }
    assert_eq!(e2e::metrics(&alone), e2e::metrics(&beside));
    let weights = |d: &Path| {
        model::checkpoint::Checkpoint::load(&d.join("checkpoints/latest.safetensors"))
            .unwrap()
            .tensors
    };
    assert!(weights(&alone) == weights(&beside), "the final weights differ");
}

/// Plain TCP needs `--insecure` on both sides, and the learner warns.
#[test]
fn plain_tcp_is_refused_without_insecure() {
    let learner = command("learner")
        .args(["train", "--config"])
        .arg(root().join("configs/smoke.toml"))
        .args([
            "--run-dir",
            "/nonexistent/never-made",
            "--transport",
            "shm",
            "--run-id",
            "e2e-tcp-refused",
        ])
        .args(["--listen", "tcp/127.0.0.1:1", "--actors", "0"])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&learner.stderr);
    assert!(!learner.status.success());
    assert!(
        said.contains("plain TCP") && said.contains("--insecure"),
        "{said}"
    );
    let actor = command("actor")
        .args(["connect", "--connect", "tcp/127.0.0.1:1"])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&actor.stderr);
    assert!(!actor.status.success());
    assert!(
        said.contains("plain TCP") && said.contains("--insecure"),
        "{said}"
    );
    let missing = command("actor")
        .args(["connect", "--connect", "tls/127.0.0.1:1", "--tls", "/nonexistent"])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&missing.stderr);
    assert!(
        said.contains("ca.pem is missing") && said.contains("actor certs request"),
        "{said}"
    );
}

#[test]
fn a_remote_actor_s_malformed_chunks_are_refused_and_change_nothing() {
    let Some(ns) = namespace(
        "e2ep",
        "a_remote_actor_s_malformed_chunks_are_refused_and_change_nothing",
    ) else {
        return;
    };
    let dir = temp_dir("remote-poison");
    let config = e2e::small_config(&dir, 4, 300, 5);
    let link = Link::insecure(&ns);
    let (clean, _, _) = local_and_remote_run(&ns, &dir, &config, "clean", &link, &[], Vec::new());
    let (poisoned, said, _) =
        local_and_remote_run(&ns, &dir, &config, "poisoned", &link, &["--poison"], Vec::new());
    for reason in [
        "reward NaN",
        "40 obstacles",
        "flags 0x",
        "belongs to another actor",
        "an attention outside",
    ] {
        assert!(said.contains(reason), "no refusal for `{reason}`:\n{said}");
    }
    assert!(said.contains("chunks of actor 1"), "{said}");
    assert_eq!(column(&poisoned, "rejected_chunks"), vec![1.0; 5]);
    assert_eq!(e2e::metrics(&clean), e2e::metrics(&poisoned));
    let weights = |d: &Path| {
        model::checkpoint::Checkpoint::load(&d.join("checkpoints/latest.safetensors"))
            .unwrap()
            .tensors
    };
    assert!(weights(&clean) == weights(&poisoned), "the final weights differ");
}

#[test]
fn a_remote_actor_whose_chunks_stop_arriving_renews_its_session() {
    let Some(ns) = namespace(
        "e2eu",
        "a_remote_actor_whose_chunks_stop_arriving_renews_its_session",
    ) else {
        return;
    };
    let dir = temp_dir("remote-unheard");
    let config = e2e::small_config(&dir, 4, 300, 6);
    let link = Link::insecure(&ns);
    // From the second iteration on (weights version 1) the remote actor's
    // first session loses every chunk while the weights still reach it: the
    // data path that only the learner's word mends.
    let hooks = ["--withhold-from", "1"];
    let (run_dir, said, _) = local_and_remote_run(&ns, &dir, &config, "unheard", &link, &hooks, Vec::new());
    let remote = std::fs::read_to_string(dir.join("unheard.remote.err")).unwrap();
    assert!(
        said.contains("is connected but has sent nothing of this iteration"),
        "{said}"
    );
    assert!(
        remote.contains("the learner did not receive the chunks it sent with weights version 1"),
        "{remote}"
    );
    assert!(remote.contains("it opens a new session"), "{remote}");
    let transitions = column(&run_dir, "transitions");
    let per_iteration: Vec<f64> = std::iter::once(transitions[0])
        .chain(transitions.windows(2).map(|w| w[1] - w[0]))
        .collect();
    // Four environments of 300 steps, two an actor: the second iteration
    // went on with the local actor's alone, and every one after it had both.
    assert_eq!(
        per_iteration,
        vec![1200.0, 600.0, 1200.0, 1200.0, 1200.0, 1200.0],
        "{said}\n{remote}"
    );
}
