//! `learner bench-report`: turns the measurements `scripts/bench.sh` leaves
//! in a folder into `BENCHMARKS.md` with its plots. Nothing here measures;
//! every figure comes from a file of that folder.
//!
//! The folder holds `commands.tsv` (`key<TAB>command` per measurement, and
//! `mode`), `env.jsonl` (`actor bench-env --json`, one line per run),
//! `update.jsonl` (`learner bench-update --json`), `transport.json`,
//! `collect.json`, `torch.jsonl` (`bench/torch_step.py`, or
//! `torch-skipped.txt` saying why not), `e2e/` (a `scripts/launch.sh` run
//! directory, with `e2e.json`: its wall seconds and actor count) and
//! `probes.jsonl` (`{"before": section, "step": bench-update's JSON}`, the
//! same step before each section: how fast the host ran at the time).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;
use serde_json::Value;

use crate::report::plot::PALETTE;
use crate::stats::{mean, median};
use crate::train::metrics::MetricsTable;

/// Writes `out` (markdown) and its plots into `plots` from the folder `dir`;
/// `notes` (markdown, optional) is included as the section on what was tried.
/// `in_process`, optional, is a folder of in-process runs of the same
/// config (`fam-hgnn-s*/metrics.csv`), whose final success rates the
/// end-to-end run's is set beside.
pub fn write_report(
    dir: &Path,
    out: &Path,
    plots: &Path,
    notes: Option<&Path>,
    in_process: Option<&Path>,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(plots)?;
    actor::tools::font::register_plot_font()?;
    let commands = read_commands(&dir.join("commands.tsv"))?;
    let cmd = |key: &str| {
        commands
            .get(key)
            .cloned()
            .unwrap_or_else(|| "(not recorded)".into())
    };
    let rel = |p: &Path| -> String {
        let base = out.parent().unwrap_or(Path::new("."));
        p.strip_prefix(base).unwrap_or(p).display().to_string()
    };
    let mut md = String::new();
    let mode = cmd("mode");
    writeln!(md, "# Benchmarks\n")?;
    writeln!(
        md,
        "Every figure below was measured by `scripts/bench.sh{}` on this machine: {}. \
         Rerun it to regenerate this file and its plots (`--quick` for a short check). \
         Timings on a shared virtual machine are noisy: the world and update figures are medians of \
         repeated runs, the rest single runs.\n",
        if mode == "quick" { " --quick" } else { "" },
        machine()
    )?;
    if mode == "quick" {
        writeln!(
            md,
            "**This is a quick run**: short measurements, for checking the script, not for quoting.\n"
        )?;
    }

    host_speed(&mut md, dir, &cmd("probe"))?;

    // 1. The world.
    writeln!(md, "## 1. The world, one core\n\nCommand: `{}`\n", cmd("env"))?;
    writeln!(
        md,
        "| obstacles | world steps/s | world + graph + FAM steps/s | FAM's share of a step |"
    )?;
    writeln!(md, "|---:|---:|---:|---:|")?;
    let env = read_jsonl(&dir.join("env.jsonl"))?;
    let mut by_obstacles: BTreeMap<u64, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
    for row in &env {
        let e = by_obstacles.entry(num(row, "obstacles")? as u64).or_default();
        e.0.push(num(row, "env_steps_per_s")?);
        e.1.push(num(row, "env_fam_steps_per_s")?);
    }
    for (k, (world, fam)) in &by_obstacles {
        let (w, f) = (median(world), median(fam));
        writeln!(
            md,
            "| {k} | {} | {} | {:.0}% |",
            thousands(w),
            thousands(f),
            100.0 * (1.0 - f / w)
        )?;
    }
    writeln!(
        md,
        "\n(medians of {} runs each)\n",
        by_obstacles.values().map(|v| v.0.len()).min().unwrap_or(0)
    )?;

    // 2. Transport latency.
    let t: Value = read_json(&dir.join("transport.json"))?;
    writeln!(
        md,
        "## 2. Transport latency, one way\n\nCommands: `{}`; `{}`\n",
        cmd("transport"),
        cmd("transport_one_core")
    )?;
    writeln!(
        md,
        "A chunk is a full `TrajectoryChunk` ({} bytes, 256 transitions), timed from the actor's `send` to the \
         learner holding it after its WaitSet woke up; the weights ({} bytes of parameters) from the learner's \
         `send` to each of {} actors holding them. Each message is acknowledged before the next goes out. The \
         socket baseline serialises the same payload (its bytes, the cheapest serialisation), writes it \
         through a Unix-domain socket and deserialises it into the struct on arrival. Microseconds:\n",
        num(&t, "chunk_bytes")?,
        num(&t, "weights_bytes")?,
        num(&t, "actors")?
    )?;
    writeln!(
        md,
        "| message | transport | placement | p50 | p90 | p99 | p99.9 | max | messages |"
    )?;
    writeln!(md, "|---|---|---|---:|---:|---:|---:|---:|---:|")?;
    let one_core: Option<Value> = read_json(&dir.join("transport-one-core.json")).ok();
    let placements: Vec<(&str, &Value)> = std::iter::once(("unpinned", &t))
        .chain(one_core.as_ref().map(|v| ("one core", v)))
        .collect();
    let mut series = Vec::new();
    for (placement, t) in &placements {
        for what in ["chunk", "weights"] {
            for (via, label) in [("iceoryx2", "iceoryx2"), ("uds", "Unix socket")] {
                let p = &t[what][via];
                let q: Vec<f64> = ["p50_us", "p90_us", "p99_us", "p999_us", "max_us"]
                    .iter()
                    .map(|k| num(p, k))
                    .collect::<anyhow::Result<_>>()?;
                writeln!(
                    md,
                    "| {what} | {label} | {placement} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {} |",
                    q[0],
                    q[1],
                    q[2],
                    q[3],
                    q[4],
                    num(p, "count")?
                )?;
                series.push((format!("{what}, {label}, {placement}"), q));
            }
        }
        // The learner's check of each arriving chunk, whichever transport brought it.
        if let Some(p) = t.get("chunk_check") {
            writeln!(
                md,
                "| chunk | + the learner's check on arrival | {placement} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {} |",
                num(p, "p50_us")?,
                num(p, "p90_us")?,
                num(p, "p99_us")?,
                num(p, "p999_us")?,
                num(p, "max_us")?,
                num(p, "count")?
            )?;
        }
    }
    writeln!(
        md,
        "\nThe check (finite values, obstacle counts, attention range, flags and the sender's environments of \
         every transition) reads the whole chunk once, in the learner, after any transport: it adds to each \
         chunk's latency the time of its row."
    )?;
    writeln!(md)?;
    for (placement, t) in &placements {
        for what in ["chunk", "weights"] {
            let ratio = |k: &str| -> anyhow::Result<f64> {
                Ok(num(&t[what]["uds"], k)? / num(&t[what]["iceoryx2"], k)?)
            };
            writeln!(
                md,
                "- {what}, {placement}: the socket takes {:.1}x iceoryx2's time at the median, {:.1}x at p99.",
                ratio("p50_us")?,
                ratio("p99_us")?
            )?;
        }
    }
    writeln!(
        md,
        "\nUnpinned, the sender and the receiver usually run on different cores, and a wake-up across cores \
         costs tens of microseconds on this virtual machine (`../shared/notes/iceoryx2.md`), for both \
         transports alike. On one core (`taskset -c 0`) the wake-up is cheap and what remains is the transport \
         itself: for the 450 KB chunk, the socket's copies against iceoryx2 handing over an offset. The \
         weights travel the socket small ({} bytes: only the valid parameters), so there the two are close.",
        num(&t, "weights_bytes")?
    )?;
    let latency_png = plots.join("latency.png");
    plot_latency(&latency_png, &series)?;
    writeln!(md, "\n![latency percentiles]({})\n", rel(&latency_png))?;

    // 2b. Zenoh: a remote actor's chunk.
    if let Ok(z) = read_json::<Value>(&dir.join("zenoh.json")) {
        let tls = read_json::<Value>(&dir.join("zenoh-tls.json")).ok();
        let command = match tls {
            Some(_) => format!("{}`; `{}", cmd("zenoh"), cmd("zenoh_tls")),
            None => cmd("zenoh"),
        };
        write_zenoh(&mut md, &z, tls.as_ref(), &t, &command)?;
    }

    // 3. Collection throughput.
    let points: Vec<Value> = read_json::<Value>(&dir.join("collect.json"))?
        .as_array()
        .context("collect.json is no array")?
        .clone();
    writeln!(
        md,
        "## 3. Collection throughput against actor processes\n\nCommand: `{}`\n\n\
         Real `actor run` processes (each steps its environments, one batched forward pass of the policy per \
         step, FAM, chunks written in place); the learner only receives and republishes the weights after each \
         iteration, so the actors' wait for weights is included.\n",
        cmd("collect")
    )?;
    writeln!(
        md,
        "| actors | envs per actor | transitions/s | chunk p50 (us) | actor wait per iteration (s) |"
    )?;
    writeln!(md, "|---:|---:|---:|---:|---:|")?;
    let mut curves: BTreeMap<u64, Vec<(f64, f64)>> = BTreeMap::new();
    for p in &points {
        let (a, e, r) = (
            num(p, "actors")?,
            num(p, "envs_per_actor")?,
            num(p, "transitions_per_s")?,
        );
        writeln!(
            md,
            "| {a} | {e} | {} | {:.0} | {:.3} |",
            thousands(r),
            num(p, "chunk_p50_us")?,
            num(p, "actor_wait_s")?
        )?;
        curves.entry(e as u64).or_default().push((a, r));
    }
    for (e, c) in &curves {
        let at = |n: f64| c.iter().find(|(a, _)| *a == n).map(|p| p.1);
        if let (Some(one), Some(two)) = (at(1.0), at(2.0)) {
            writeln!(
                md,
                "\n{e} environments per actor: 2 actors give {:.2}x the transitions/s of 1.",
                two / one
            )?;
        }
    }
    let scaling_png = plots.join("scaling.png");
    plot_scaling(&scaling_png, &curves)?;
    writeln!(md, "\n![collection scaling]({})\n", rel(&scaling_png))?;

    // 4. The learner.
    let updates = read_jsonl(&dir.join("update.jsonl"))?;
    let med = |k: &str| -> anyhow::Result<f64> {
        Ok(median(
            &updates
                .iter()
                .map(|u| num(u, k))
                .collect::<anyhow::Result<Vec<_>>>()?,
        ))
    };
    writeln!(md, "## 4. The learner\n\nCommand: `{}`\n", cmd("update"))?;
    writeln!(
        md,
        "One PPO minibatch step (2048 graphs of 9 nodes: forward, loss, backward, gradient clip, Adam): \
         **{:.2} ms** (median of {} runs). Actor-side forward pass: {:.0} us for 1 graph, {:.0} us for 16, \
         {:.0} us for 64.\n",
        med("update_ms")?,
        updates.len(),
        med("infer_us_b1")?,
        med("infer_us_b16")?,
        med("infer_us_b64")?
    )?;
    // The same step with the gradient data-parallel over every core.
    if let Ok(threaded) = read_jsonl(&dir.join("update-threads.jsonl")) {
        let step: Vec<f64> = threaded
            .iter()
            .map(|u| num(u, "update_ms"))
            .collect::<anyhow::Result<_>>()?;
        let threads = threaded.first().map_or(Ok(1.0), |u| num(u, "threads"))?;
        let (one, many) = (med("update_ms")?, median(&step));
        writeln!(
            md,
            "With the gradient data-parallel over {threads} threads (`ppo.threads`, each a share of the graphs; \
             runs interleaved with the one-thread ones): **{many:.2} ms**, {:.2}x. Two single-thread processes side \
             by side run about 1.26x slower each on this machine (`../shared/notes/two-cores.md`: the shared L3 \
             and memory path), which bounds two threads near 1.6x; each share is gathered on its own thread, and the \
             gradient sum and Adam stay on one.\n",
            one / many.max(1e-9)
        )?;
    }
    torch_comparison(&mut md, dir, &cmd("torch"), med("update_ms")?)?;
    // Every model's step, interleaved runs (`update-models.jsonl`).
    if let Ok(runs) = read_jsonl(&dir.join("update-models.jsonl")) {
        let mut steps: Vec<(String, Vec<f64>)> = Vec::new();
        for r in &runs {
            let model = r["model"].as_str().context("a model's step without its model")?;
            let ms = num(r, "update_ms")?;
            match steps.iter_mut().find(|(m, _)| m == model) {
                Some((_, v)) => v.push(ms),
                None => steps.push((model.to_string(), vec![ms])),
            }
        }
        let reference = steps
            .iter()
            .find(|(m, _)| m == "fam-hgnn")
            .map(|(_, v)| median(v));
        writeln!(
            md,
            "Each model's step on one thread (`{}`):\n\n| model | minibatch step | against FAM-HGNN |\n|---|---:|---:|",
            cmd("update_models")
        )?;
        for (model, v) in &steps {
            let step = median(v);
            let ratio = reference.map_or("-".to_string(), |r| format!("{:.2}x", step / r.max(1e-9)));
            writeln!(
                md,
                "| {} | {step:.2} ms | {ratio} |",
                super::results::paper_name(model)
            )?;
        }
        writeln!(md)?;
    }
    let e2e_dir = dir.join("e2e");
    let m = MetricsTable::read(&e2e_dir.join("metrics.csv"))?;
    let e2e: Value = read_json(&dir.join("e2e.json"))?;
    let mean = |k: &str| -> anyhow::Result<f64> {
        let v = m.column(k)?;
        Ok(v.iter().sum::<f64>() / v.len().max(1) as f64)
    };
    let (collect, update) = (mean("collect_s")?, mean("update_s")?);
    let iteration = collect + update;
    let parts = [
        ("weights publish (write + send + notify)", mean("publish_s")?),
        (
            "waiting for the actors' chunks (and copying them into the batch)",
            collect - mean("publish_s")?,
        ),
        (
            "minibatch gathering (graphs and columns into tensors)",
            mean("batch_s")?,
        ),
        (
            "forward pass and loss (on several threads: the first share's part of the step)",
            mean("forward_s")?,
        ),
        ("backward pass (likewise)", mean("backward_s")?),
        (
            "optimiser (gradients flattened, clipped, Adam, written back)",
            mean("optimizer_s")?,
        ),
        (
            "the rest (GAE, permutations)",
            update - mean("batch_s")? - mean("forward_s")? - mean("backward_s")? - mean("optimizer_s")?,
        ),
    ];
    writeln!(
        md,
        "A whole iteration of `configs/paper.toml` ({} transitions; {:.0} minibatches per iteration on \
         average, the KL stop permitting), mean over the {} iterations of section 5:\n",
        thousands(m.column("transitions")?.first().copied().unwrap_or(f64::NAN)),
        mean("minibatches")?,
        m.rows.len()
    )?;
    writeln!(md, "| part | seconds | share |")?;
    writeln!(md, "|---|---:|---:|")?;
    for (name, s) in parts {
        writeln!(md, "| {name} | {s:.3} | {:.1}% |", 100.0 * s / iteration)?;
    }
    writeln!(md, "| **iteration** | **{iteration:.3}** | 100% |\n")?;

    // 5. End to end.
    let wall = num(&e2e, "seconds")?;
    let iterations_s = iteration * m.rows.len() as f64;
    let transitions = m.column("transitions")?.last().copied().unwrap_or(0.0);
    writeln!(md, "## 5. End to end\n\nCommand: `{}`\n", cmd("e2e"))?;
    writeln!(
        md,
        "{} iterations with {} actor processes: {} transitions in {:.1} s of wall time including start-up \
         ({} transitions/s; {} transitions/s over the iterations' collection and update alone, {:.1} s). Per \
         iteration, the actors waited {:.1}% of the time for weights (they are idle while the learner updates: PPO is synchronous), and the \
         learner {:.1}% for data.\n",
        m.rows.len(),
        num(&e2e, "actors")?,
        thousands(transitions),
        wall,
        thousands(transitions / wall),
        thousands(transitions / iterations_s),
        iterations_s,
        100.0 * mean("actor_wait_s")? / iteration,
        100.0 * (collect - mean("publish_s")?) / iteration
    )?;
    writeln!(
        md,
        "Chunk latency inside the run (learner side, every chunk): median {:.0} us, p99 {:.0} us (means over \
         iterations).\n",
        mean("chunk_p50_us")?,
        mean("chunk_p99_us")?
    )?;
    end_to_end_success(&mut md, &m, in_process.map(|p| (p, rel(p))))?;

    if let Some(notes) = notes {
        let text =
            std::fs::read_to_string(notes).with_context(|| format!("cannot read {}", notes.display()))?;
        writeln!(md, "{}", text.trim_end())?;
    }
    std::fs::write(out, md).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

/// The Zenoh subsection: a remote actor's chunk, over TLS and plain TCP,
/// beside the local transports.
fn write_zenoh(
    md: &mut String,
    z: &Value,
    tls: Option<&Value>,
    local: &Value,
    command: &str,
) -> anyhow::Result<()> {
    writeln!(
        md,
        "### 2b. A remote actor's chunk over Zenoh\n\nCommand: `{command}`\n\n\
         The same full chunk ({} bytes) from a remote actor to the learner the way a run sends it (its byte \
         view, `put` with blocking congestion control, decoded and layout-checked on arrival), over {}. One at \
         a time (acknowledged before the next, as above) for the latency; back to back for the throughput. \
         Beside it the unpinned local figures of the table above; their rate is one message at a time \
         (1 / mean latency), the only way they were measured.\n",
        num(z, "chunk_bytes")?,
        z["link"].as_str().unwrap_or("?")
    )?;
    writeln!(
        md,
        "| transport | p50 (us) | p90 | p99 | p99.9 | max | one at a time (chunks/s) | back to back (chunks/s) | back to back (MB/s) |"
    )?;
    writeln!(md, "|---|---:|---:|---:|---:|---:|---:|---:|---:|")?;
    let mut rows = vec![
        ("iceoryx2 (this host)", &local["chunk"]["iceoryx2"], None),
        ("Unix socket (this host)", &local["chunk"]["uds"], None),
    ];
    if let Some(t) = tls {
        rows.push((
            "Zenoh, TLS with mutual authentication (across the link)",
            &t["latency"],
            Some(t),
        ));
    }
    rows.push((
        "Zenoh, plain TCP, `--insecure` (across the link)",
        &z["latency"],
        Some(z),
    ));
    for (label, p, stream) in rows {
        let mean = num(p, "mean_us")?;
        let (cps, mbps) = match stream {
            Some(z) => (thousands(num(z, "chunks_per_s")?), thousands(num(z, "mb_per_s")?)),
            None => ("-".to_string(), "-".to_string()),
        };
        writeln!(
            md,
            "| {label} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {cps} | {mbps} |",
            num(p, "p50_us")?,
            num(p, "p90_us")?,
            num(p, "p99_us")?,
            num(p, "p999_us")?,
            num(p, "max_us")?,
            thousands(1e6 / mean.max(1e-9))
        )?;
    }
    writeln!(
        md,
        "\nAn environment sends a chunk every 256 steps: one actor of 4 environments collecting at full speed \
         sends a few hundred chunks per second (section 3), so the back-to-back rate bounds how many such remote \
         actors one link can feed, and the remote median stays well below the time between two chunks.\n"
    )?;
    if let Some(t) = tls {
        let ratio = |k: &str| -> anyhow::Result<f64> { Ok(num(&t["latency"], k)? / num(&z["latency"], k)?) };
        writeln!(
            md,
            "TLS (the README's recipe; `--insecure` TCP is what anyone who reaches the port could join) takes \
             {:.2}x plain TCP's median latency and {:.2}x its back-to-back time per chunk: the price of encrypting \
             and authenticating every byte.\n",
            ratio("p50_us")?,
            num(z, "chunks_per_s")? / num(t, "chunks_per_s")?.max(1e-9)
        )?;
    }
    Ok(())
}

fn read_commands(path: &Path) -> anyhow::Result<BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(text
        .lines()
        .filter_map(|l| l.split_once('\t'))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect())
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is no valid JSON", path.display()))
}

fn read_jsonl(path: &Path) -> anyhow::Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            serde_json::from_str(l).with_context(|| format!("a line of {} is no valid JSON", path.display()))
        })
        .collect()
}

fn num(v: &Value, key: &str) -> anyhow::Result<f64> {
    v.get(key)
        .and_then(Value::as_f64)
        .with_context(|| format!("no number `{key}` in {v}"))
}

/// `1234567.8` as `1,234,568`.
pub(crate) fn thousands(x: f64) -> String {
    if !x.is_finite() {
        return "n/a".into();
    }
    let digits = format!("{:.0}", x.abs());
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(c);
    }
    if x < 0.0 {
        out.insert(0, '-');
    }
    out
}

/// The CPU model and the core count, as `/proc/cpuinfo` and the scheduler say.
pub(crate) fn machine() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cores} cores of an {model}")
}

fn plot_latency(out: &Path, series: &[(String, Vec<f64>)]) -> anyhow::Result<()> {
    let root = BitMapBackend::new(out, (820, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let hi = series
        .iter()
        .flat_map(|s| s.1.iter().copied())
        .fold(1.0, f64::max)
        * 2.0;
    let lo = series
        .iter()
        .flat_map(|s| s.1.iter().copied())
        .fold(f64::MAX, f64::min)
        .max(0.1)
        / 2.0;
    let labels = ["p50", "p90", "p99", "p99.9", "max"];
    let mut chart = ChartBuilder::on(&root)
        .caption("one-way latency (us, log scale)", ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.2f64..4.2f64, (lo..hi).log_scale())?;
    chart
        .configure_mesh()
        .x_labels(5)
        .x_label_formatter(&|x| {
            labels
                .get(x.round() as usize)
                .map_or(String::new(), |s| s.to_string())
        })
        .y_desc("microseconds")
        .label_style(("sans-serif", 13))
        .draw()?;
    for (k, (name, q)) in series.iter().enumerate() {
        let color = PALETTE[k % PALETTE.len()];
        let pts: Vec<(f64, f64)> = q
            .iter()
            .enumerate()
            .map(|(i, &v)| (i as f64, v.max(lo)))
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
        chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, color.filled())))?;
    }
    crate::report::plot::legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
    root.present()
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

fn plot_scaling(out: &Path, curves: &BTreeMap<u64, Vec<(f64, f64)>>) -> anyhow::Result<()> {
    let root = BitMapBackend::new(out, (820, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let x_max = curves.values().flatten().map(|p| p.0).fold(1.0, f64::max);
    let y_max = curves.values().flatten().map(|p| p.1).fold(1.0, f64::max) * 1.15;
    let mut chart = ChartBuilder::on(&root)
        .caption("collection throughput, all actors together", ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(70)
        .build_cartesian_2d(0.5f64..x_max + 0.5, 0f64..y_max)?;
    chart
        .configure_mesh()
        .x_desc("actor processes")
        .y_desc("transitions/s")
        .x_labels(x_max as usize + 1)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .label_style(("sans-serif", 13))
        .draw()?;
    for (k, (envs, pts)) in curves.iter().enumerate() {
        let color = PALETTE[k % PALETTE.len()];
        let mut pts = pts.clone();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
            .label(format!("{envs} environments per actor"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
        chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, color.filled())))?;
    }
    crate::report::plot::legend(&mut chart, SeriesLabelPosition::LowerRight)?;
    root.present()
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

/// Iterations at the end of a run whose training success rates make its
/// final figure: one iteration's 40 or so episodes swing by tens of points.
const FINAL_ITERATIONS: usize = 10;

/// The mean training success rate of the last [`FINAL_ITERATIONS`] of a
/// run (iterations where no episode ended skipped); `None` if none ended.
fn final_success(m: &MetricsTable) -> anyhow::Result<Option<f64>> {
    let rates = m.column("success_rate")?;
    let last: Vec<f64> = rates[rates.len().saturating_sub(FINAL_ITERATIONS)..]
        .iter()
        .copied()
        .filter(|r| r.is_finite())
        .collect();
    Ok((!last.is_empty()).then(|| mean(&last)))
}

/// The end-to-end run's final training success rate, beside the in-process
/// runs' of `in_process` (the same config, one process) where given: the
/// actor processes and shared memory must not change what is learned.
/// `in_process` is the folder of in-process runs and how the report names it.
fn end_to_end_success(
    md: &mut String,
    m: &MetricsTable,
    in_process: Option<(&Path, String)>,
) -> anyhow::Result<()> {
    let Some(ours) = final_success(m)? else {
        writeln!(
            md,
            "No episode ended in the run's last {FINAL_ITERATIONS} iterations.\n"
        )?;
        return Ok(());
    };
    let k = FINAL_ITERATIONS.min(m.rows.len());
    write!(
        md,
        "Its training success rate over its last {k} iteration{}: **{:.1}%**.",
        if k == 1 { "" } else { "s" },
        100.0 * ours
    )?;
    let mut theirs = Vec::new();
    if let Some((folder, _)) = &in_process {
        let mut runs: Vec<_> = std::fs::read_dir(folder)
            .with_context(|| format!("cannot read {}", folder.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .and_then(|n| n.strip_prefix("fam-hgnn-s"))
                    .is_some_and(|seed| seed.parse::<u32>().is_ok())
            })
            .collect();
        runs.sort();
        for run in runs {
            let metrics = MetricsTable::read(&run.join("metrics.csv"))?;
            if metrics.rows.len() == m.rows.len() {
                if let Some(rate) = final_success(&metrics)? {
                    theirs.push(rate);
                }
            }
        }
    }
    match (in_process, theirs.is_empty()) {
        (Some((_, shown)), false) => {
            let (lo, hi) = extent(&theirs);
            writeln!(
                md,
                " The in-process runs of the same config and length (`{}/fam-hgnn-s*`, {} seeds): {:.1}% to \
                 {:.1}%, median {:.1}%; this run is {} their range.\n",
                shown,
                theirs.len(),
                100.0 * lo,
                100.0 * hi,
                100.0 * median(&theirs),
                if (lo..=hi).contains(&ours) {
                    "inside"
                } else {
                    "outside"
                }
            )?;
        }
        (Some((_, shown)), true) => writeln!(
            md,
            " No in-process run of {} iterations in `{shown}` to set it beside.\n",
            m.rows.len(),
        )?,
        (None, _) => writeln!(md, "\n")?,
    }
    Ok(())
}

/// The smallest and the largest of `v`.
fn extent(v: &[f64]) -> (f64, f64) {
    v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
        (lo.min(x), hi.max(x))
    })
}

/// The host-speed probes as a table: the same one-thread step before each
/// section and at the end. A shared VM runs the same code up to twice as
/// slow from one quarter of an hour to the next, so figures from different
/// sections compare only through these; none where the folder has no probes.
fn host_speed(md: &mut String, dir: &Path, command: &str) -> anyhow::Result<()> {
    let Ok(probes) = read_jsonl(&dir.join("probes.jsonl")) else {
        return Ok(());
    };
    let steps: Vec<(String, f64)> = probes
        .iter()
        .map(|p| -> anyhow::Result<(String, f64)> {
            let when = p["before"].as_str().context("a probe without `before`")?;
            Ok((when.to_string(), num(&p["step"], "update_ms")?))
        })
        .collect::<anyhow::Result<_>>()?;
    let Some(&(_, first)) = steps.first() else {
        return Ok(());
    };
    writeln!(
        md,
        "## The host's speed during this run\n\nCommand: `{command}`: the same one-thread minibatch step \
         (section 4) measured between the sections.\n\n| measured before | step | against the first |\n|---|---:|---:|"
    )?;
    for (when, ms) in &steps {
        let when = if when == "the end" {
            "(the end of the run)"
        } else {
            when
        };
        writeln!(md, "| {when} | {ms:.2} ms | {:.2}x |", ms / first)?;
    }
    let (fastest, slowest) = extent(&steps.iter().map(|s| s.1).collect::<Vec<_>>());
    let spread = slowest / fastest;
    if spread < 1.15 {
        writeln!(
            md,
            "\nThe host kept its speed through the run (within {:.0}%): its sections compare as they stand.\n",
            100.0 * (spread - 1.0)
        )?;
    } else {
        writeln!(
            md,
            "\n**The host's speed changed during the run**: the same step took {spread:.2}x as long at the \
             slowest probe as at the fastest. Compare figures of different sections through these probes, not \
             as they stand; within one table the runs are interleaved, so its ratios hold.\n"
        )?;
    }
    Ok(())
}

/// The same minibatch step in PyTorch (`bench/torch_step.py`, runs
/// interleaved with ours: `torch.jsonl` and `update-threads.jsonl`), as a
/// ratio per thread count; or why it was skipped (`torch-skipped.txt`).
fn torch_comparison(md: &mut String, dir: &Path, command: &str, ours_one_thread: f64) -> anyhow::Result<()> {
    if let Ok(why) = std::fs::read_to_string(dir.join("torch-skipped.txt")) {
        writeln!(md, "The same step in PyTorch: skipped ({}).\n", why.trim())?;
        return Ok(());
    }
    let Ok(runs) = read_jsonl(&dir.join("torch.jsonl")) else {
        return Ok(());
    };
    let ours_threaded = read_jsonl(&dir.join("update-threads.jsonl")).unwrap_or_default();
    let version = runs
        .first()
        .and_then(|r| r["version"].as_str())
        .unwrap_or("?")
        .to_string();
    let mut threads: Vec<f64> = Vec::new();
    for r in &runs {
        let t = num(r, "threads")?;
        if !threads.contains(&t) {
            threads.push(t);
        }
    }
    writeln!(
        md,
        "The same step in PyTorch {version} (`{command}`): FAM-HGNN written op by op as a PyTorch user would \
         (a `Linear` per edge and node type, the obstacles' sum as a batched matmul), the heads, the clipped \
         loss, backward, clipping and Adam, on the same sizes; runs interleaved with ours.\n\n\
         | threads | ours | PyTorch | PyTorch / ours |\n|---:|---:|---:|---:|"
    )?;
    for t in threads {
        let theirs: Vec<f64> = runs
            .iter()
            .filter(|r| num(r, "threads").is_ok_and(|x| x == t))
            .map(|r| num(r, "step_ms"))
            .collect::<anyhow::Result<_>>()?;
        let ours = if t == 1.0 {
            Some(ours_one_thread)
        } else {
            let v: Vec<f64> = ours_threaded
                .iter()
                .filter(|u| num(u, "threads").is_ok_and(|x| x == t))
                .map(|u| num(u, "update_ms"))
                .collect::<anyhow::Result<_>>()?;
            (!v.is_empty()).then(|| median(&v))
        };
        let theirs = median(&theirs);
        match ours {
            Some(ours) => writeln!(
                md,
                "| {t} | {ours:.2} ms | {theirs:.2} ms | {:.1}x |",
                theirs / ours.max(1e-9)
            )?,
            None => writeln!(md, "| {t} | - | {theirs:.2} ms | - |")?,
        }
    }
    writeln!(md)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thousands_groups_digits() {
        assert_eq!(thousands(1234567.8), "1,234,568");
        assert_eq!(thousands(999.0), "999");
        assert_eq!(thousands(-1000.0), "-1,000");
        assert_eq!(thousands(f64::NAN), "n/a");
    }

    #[test]
    fn the_pytorch_step_is_a_ratio_per_thread_count_or_says_why_it_is_missing() {
        let dir = std::env::temp_dir().join(format!("bench-torch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let line =
            |t: u32, ms: f64| format!("{{\"version\": \"2.0\", \"threads\": {t}, \"step_ms\": {ms}}}\n");
        let torch = [
            line(1, 30.0),
            line(2, 20.0),
            line(1, 34.0),
            line(2, 22.0),
            line(1, 32.0),
            line(2, 21.0),
        ];
        std::fs::write(dir.join("torch.jsonl"), torch.concat()).unwrap();
        std::fs::write(
            dir.join("update-threads.jsonl"),
            "{\"threads\": 2, \"update_ms\": 4.0}\n{\"threads\": 2, \"update_ms\": 5.0}\n",
        )
        .unwrap();
        let mut md = String::new();
        torch_comparison(&mut md, &dir, "torch_step.py", 8.0).unwrap();
        assert!(md.contains("PyTorch 2.0"), "{md}");
        // Medians: PyTorch 32 and 21 ms against ours 8 and 4.5.
        assert!(md.contains("| 1 | 8.00 ms | 32.00 ms | 4.0x |"), "{md}");
        assert!(md.contains("| 2 | 4.50 ms | 21.00 ms | 4.7x |"), "{md}");

        std::fs::write(dir.join("torch-skipped.txt"), "no python3 on this machine\n").unwrap();
        let mut md = String::new();
        torch_comparison(&mut md, &dir, "torch_step.py", 8.0).unwrap();
        assert_eq!(
            md,
            "The same step in PyTorch: skipped (no python3 on this machine).\n\n"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_host_speed_table_says_whether_the_sections_compare_as_they_stand() {
        let dir = tempfile::tempdir().unwrap();
        let probe = |before: &str, ms: f64| {
            format!("{{\"before\": \"{before}\", \"step\": {{\"update_ms\": {ms}}}}}\n")
        };
        let mut md = String::new();
        host_speed(&mut md, dir.path(), "bench-update").unwrap();
        assert_eq!(md, "", "no probes, no section");

        std::fs::write(
            dir.path().join("probes.jsonl"),
            [
                probe("1. the world", 5.0),
                probe("5. end to end", 5.2),
                probe("the end", 5.1),
            ]
            .concat(),
        )
        .unwrap();
        host_speed(&mut md, dir.path(), "bench-update").unwrap();
        assert!(md.contains("| 1. the world | 5.00 ms | 1.00x |"), "{md}");
        assert!(md.contains("| (the end of the run) | 5.10 ms | 1.02x |"), "{md}");
        assert!(md.contains("kept its speed through the run (within 4%)"), "{md}");

        std::fs::write(
            dir.path().join("probes.jsonl"),
            [probe("1. the world", 5.0), probe("4. the learner", 9.0)].concat(),
        )
        .unwrap();
        let mut md = String::new();
        host_speed(&mut md, dir.path(), "bench-update").unwrap();
        assert!(md.contains("| 4. the learner | 9.00 ms | 1.80x |"), "{md}");
        assert!(md.contains("took 1.80x as long at the slowest probe"), "{md}");
    }

    #[test]
    fn the_end_to_end_success_is_set_beside_the_in_process_seeds_of_its_length() {
        let dir = tempfile::tempdir().unwrap();
        let write = |path: &Path, rates: &[&str]| {
            let rows: Vec<String> = rates
                .iter()
                .enumerate()
                .map(|(i, r)| format!("{},{r}\n", i + 1))
                .collect();
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(path, format!("iteration,success_rate\n{}", rows.concat())).unwrap();
        };
        // Twelve iterations: the first two fall outside the last ten.
        let ours: Vec<&str> = ["0.0", "0.0"]
            .into_iter()
            .chain(["0.9"; 9])
            .chain(["NaN"])
            .collect();
        write(&dir.path().join("e2e.csv"), &ours);
        let runs = dir.path().join("experiments");
        write(
            &runs.join("fam-hgnn-s0/metrics.csv"),
            &[["0.5"; 11].as_slice(), &["0.7"]].concat(),
        );
        write(&runs.join("fam-hgnn-s1/metrics.csv"), &["0.95"; 12]);
        write(&runs.join("fam-hgnn-s2/metrics.csv"), &["0.1"; 5]); // another length
        write(&runs.join("fam-hgnn-heads-32-s0/metrics.csv"), &["0.0"; 12]); // a study
        let m = MetricsTable::read(&dir.path().join("e2e.csv")).unwrap();

        let mut md = String::new();
        end_to_end_success(&mut md, &m, Some((&runs, "results/experiments".into()))).unwrap();
        assert!(md.contains("last 10 iterations: **90.0%**"), "{md}");
        assert!(
            md.contains("(`results/experiments/fam-hgnn-s*`, 2 seeds): 52.0% to 95.0%, median 73.5%; this run is inside"),
            "{md}"
        );

        let mut md = String::new();
        end_to_end_success(&mut md, &m, None).unwrap();
        assert_eq!(
            md,
            "Its training success rate over its last 10 iterations: **90.0%**.\n\n"
        );
    }
}
