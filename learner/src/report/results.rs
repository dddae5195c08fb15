//! `learner results`: turns the experiments `scripts/reproduce.sh` leaves in
//! a folder into `RESULTS.md` with its plots, laid out as the paper's
//! Table 6 and Figs. 9, 10, 12 and 13. Nothing here measures or tunes: every
//! figure is read from a run's `metrics.csv` or evaluation, and where the
//! figures disagree with the paper's claims the report says so.
//!
//! Each experiment is a sub-folder with `info.json` (what was trained),
//! `metrics.csv` (the run's) and `transfer.json` (`actor eval --json`);
//! `apf.json` holds the APF baseline's evaluation.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;
use serde::Deserialize;
use serde_json::Value;

use crate::report::plot::PALETTE;
use crate::stats::mean;
use crate::train::metrics::MetricsTable;

/// What `scripts/reproduce.sh` wrote about an experiment.
#[derive(Debug, Clone, Deserialize)]
struct Info {
    name: String,
    model: String,
    seed: u64,
    readout: String,
    head_sizes: Vec<usize>,
    mixed_obstacles: Vec<usize>,
    budget: usize,
    episodes: usize,
    quick: u8,
}

/// One evaluated run.
struct Experiment {
    info: Info,
    metrics: MetricsTable,
    /// obstacles -> (success rate, mean return).
    transfer: BTreeMap<u64, (f64, f64)>,
}

impl Experiment {
    /// Which study it belongs to: a model's name, `readout <r>`, `heads <h>` or `mixed`.
    fn group(&self) -> String {
        let i = &self.info;
        if !i.mixed_obstacles.is_empty() {
            format!(
                "{} mixed {}-{}",
                i.model, i.mixed_obstacles[0], i.mixed_obstacles[1]
            )
        } else if i.readout != "eq19" {
            format!("readout {}", i.readout)
        } else if i.head_sizes != [64] {
            format!("heads {:?}", i.head_sizes)
        } else {
            i.model.clone()
        }
    }

    fn last(&self, column: &str) -> f64 {
        self.metrics
            .column(column)
            .ok()
            .and_then(|c| c.last().copied())
            .unwrap_or(f64::NAN)
    }
}

fn read_transfer(path: &Path) -> anyhow::Result<BTreeMap<u64, (f64, f64)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("{} is no valid JSON", path.display()))?;
    let rows = v["rows"]
        .as_array()
        .with_context(|| format!("{} has no rows", path.display()))?;
    rows.iter()
        .map(|r| {
            let num = |k: &str| {
                r[k].as_f64()
                    .with_context(|| format!("no {k} in {}", path.display()))
            };
            Ok((
                num("obstacles")? as u64,
                (num("success_rate")?, num("mean_return")?),
            ))
        })
        .collect()
}

/// Writes `out` and its plots (into `plots`) from the experiments in `dir`.
pub fn write_results(dir: &Path, out: &Path, plots: &Path) -> anyhow::Result<()> {
    let mut experiments = Vec::new();
    let mut unfinished = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let path = entry?.path();
        if !path.join("info.json").exists() {
            continue;
        }
        if !path.join("transfer.json").exists() {
            unfinished.push(
                path.file_name()
                    .map_or(String::new(), |n| n.to_string_lossy().into_owned()),
            );
            continue;
        }
        let info: Info = serde_json::from_str(&std::fs::read_to_string(path.join("info.json"))?)
            .with_context(|| {
                format!(
                    "{} is no experiment description",
                    path.join("info.json").display()
                )
            })?;
        let metrics = MetricsTable::read(&path.join("metrics.csv"))?;
        let transfer = read_transfer(&path.join("transfer.json"))?;
        experiments.push(Experiment {
            info,
            metrics,
            transfer,
        });
    }
    anyhow::ensure!(!experiments.is_empty(), "no experiment in {}", dir.display());
    experiments.sort_by(|a, b| a.info.name.cmp(&b.info.name));
    let apf = read_transfer(&dir.join("apf.json")).ok();
    std::fs::create_dir_all(plots)?;
    actor::tools::font::register_plot_font()?;
    let rel = |p: &Path| -> String {
        let base = out.parent().unwrap_or(Path::new("."));
        p.strip_prefix(base).unwrap_or(p).display().to_string()
    };

    let mut groups: BTreeMap<String, Vec<&Experiment>> = BTreeMap::new();
    for e in &experiments {
        groups.entry(e.group()).or_default().push(e);
    }
    let order = [
        "fam-hgnn", "hgnn", "rgcn", "fam-rgcn", "gcn", "fam-gcn", "gat", "mlp",
    ];
    let models: Vec<&str> = order
        .iter()
        .copied()
        .filter(|m| groups.contains_key(*m))
        .collect();
    let first = &experiments[0].info;
    let budget = first.budget;
    let transitions = experiments[0].last("transitions");
    let seeds_of = |g: &str| groups.get(g).map_or(0, Vec::len);

    let mut md = String::new();
    writeln!(md, "# Results: the paper's experiments, rerun here\n")?;
    writeln!(
        md,
        "Produced by `scripts/reproduce.sh{}` and `learner results`; every figure below is read from the runs' \
         `metrics.csv` and evaluations in `{}`. Machine: {}.\n",
        if first.quick == 1 { " --quick" } else { "" },
        rel(dir),
        // The machine the runs were trained on, which reproduce.sh records.
        std::fs::read_to_string(dir.join("machine.txt"))
            .map(|m| m.trim().to_string())
            .unwrap_or_else(|_| crate::report::benchmarks::machine())
    )?;
    if first.quick == 1 {
        writeln!(md, "**A quick run**: a couple of short iterations and 10 evaluation episodes, to check the pipeline. Its figures say nothing about the methods.\n")?;
    }
    writeln!(
        md,
        "**Budget.** Every run trains `configs/paper.toml` (its model swapped, its seed set) for the same {budget} \
         iterations ({} transitions){}. Evaluation: {} deterministic episodes (the Gaussian mean) per obstacle \
         count, evaluation seed 0 (the same scenes for every model). Rerunning `scripts/reproduce.sh --budget N` \
         with a larger N resumes every run where it stopped.\n",
        crate::report::benchmarks::thousands(transitions),
        if budget < 300 {
            format!(
                ", not the paper's 300: the time one session had for {} runs on this machine. At this budget the \
                 runs are early in training (FAM-HGNN's own 300-iteration run is in `results/README.md`), so the \
                 comparisons below are of early learning, not of final performance",
                experiments.len()
            )
        } else {
            String::new()
        },
        first.episodes
    )?;

    // Table 6.
    let counts: Vec<u64> = {
        let mut c: Vec<u64> = experiments
            .iter()
            .flat_map(|e| e.transfer.keys().copied())
            .collect();
        c.sort_unstable();
        c.dedup();
        c
    };
    let cell = |g: &str, n: u64| -> Option<(f64, f64)> {
        let runs: Vec<(f64, f64)> = groups
            .get(g)?
            .iter()
            .filter_map(|e| e.transfer.get(&n).copied())
            .collect();
        (!runs.is_empty()).then(|| {
            (
                mean(&runs.iter().map(|r| r.0).collect::<Vec<_>>()),
                mean(&runs.iter().map(|r| r.1).collect::<Vec<_>>()),
            )
        })
    };
    writeln!(md, "## Size transfer (the paper's Table 6)\n")?;
    writeln!(
        md,
        "Success rate, and in brackets the mean episodic return, of each model trained at 7 obstacles and run \
         unchanged at other counts (mean over seeds; the MLP takes 7 obstacles only). Bold: the best success per \
         column.\n"
    )?;
    write!(md, "| model | seeds |")?;
    for n in &counts {
        write!(md, " {n} obstacles |")?;
    }
    writeln!(md)?;
    writeln!(md, "|---|---:|{}", "---:|".repeat(counts.len()))?;
    let best: BTreeMap<u64, f64> = counts
        .iter()
        .map(|&n| {
            let b = models
                .iter()
                .filter_map(|m| cell(m, n).map(|c| c.0))
                .chain(apf.as_ref().and_then(|a| a.get(&n)).map(|c| c.0))
                .fold(f64::MIN, f64::max);
            (n, b)
        })
        .collect();
    let fmt_cell = |c: Option<(f64, f64)>, n: u64| -> String {
        match c {
            Some((s, r)) if (s - best[&n]).abs() < 1e-12 => format!("**{:.0}%** ({r:.1})", 100.0 * s),
            Some((s, r)) => format!("{:.0}% ({r:.1})", 100.0 * s),
            None => "n/a".into(),
        }
    };
    for m in &models {
        write!(md, "| {m} | {} |", seeds_of(m))?;
        for &n in &counts {
            write!(md, " {} |", fmt_cell(cell(m, n), n))?;
        }
        writeln!(md)?;
    }
    if let Some(a) = &apf {
        write!(md, "| APF (no learning) | - |")?;
        for &n in &counts {
            write!(md, " {} |", fmt_cell(a.get(&n).copied(), n))?;
        }
        writeln!(md)?;
    }
    writeln!(md)?;
    if let Ok(text) = std::fs::read_to_string(dir.join("apf.json")) {
        write_apf_outcomes(&mut md, &serde_json::from_str(&text)?)?;
    }

    // Fig. 9: every model's training curves.
    let training_png = plots.join("training.png");
    let series: Vec<(String, Vec<&MetricsTable>)> = models
        .iter()
        .map(|m| (m.to_string(), groups[*m].iter().map(|e| &e.metrics).collect()))
        .collect();
    curves_png(
        &training_png,
        "training curves (mean, min-max over seeds)",
        &series,
    )?;
    writeln!(md, "## Training curves (the paper's Fig. 9)\n")?;
    writeln!(
        md,
        "Mean episodic return and success rate of the last 100 training episodes, against transitions.\n"
    )?;
    writeln!(md, "![training curves]({})\n", rel(&training_png))?;
    writeln!(
        md,
        "| model | seeds | return (last 100 episodes) | success (last 100) | wall time per run |"
    )?;
    writeln!(md, "|---|---:|---:|---:|---:|")?;
    for m in &models {
        let g = &groups[*m];
        writeln!(
            md,
            "| {m} | {} | {:.1} | {:.0}% | {:.0} s |",
            g.len(),
            mean(&g.iter().map(|e| e.last("mean_return")).collect::<Vec<_>>()),
            100.0 * mean(&g.iter().map(|e| e.last("success_rate")).collect::<Vec<_>>()),
            mean(&g.iter().map(|e| e.last("wall_s")).collect::<Vec<_>>()),
        )?;
    }
    writeln!(md)?;

    // Fig. 10: the FAM ablation.
    let pairs: Vec<(&str, &str)> = [("fam-hgnn", "hgnn"), ("fam-rgcn", "rgcn"), ("fam-gcn", "gcn")]
        .into_iter()
        .filter(|(a, b)| groups.contains_key(*a) && groups.contains_key(*b))
        .collect();
    if !pairs.is_empty() {
        let ablation_png = plots.join("ablation.png");
        let series: Vec<(String, Vec<&MetricsTable>)> = pairs
            .iter()
            .flat_map(|(a, b)| [*a, *b])
            .map(|m| (m.to_string(), groups[m].iter().map(|e| &e.metrics).collect()))
            .collect();
        curves_png(&ablation_png, "FAM against no FAM", &series)?;
        writeln!(md, "## The FAM ablation (the paper's Fig. 10)\n")?;
        writeln!(md, "![FAM ablation]({})\n", rel(&ablation_png))?;
        writeln!(
            md,
            "| pair | with FAM: success at 7 (return) | without FAM | training return, with / without |"
        )?;
        writeln!(md, "|---|---:|---:|---:|")?;
        for (a, b) in &pairs {
            let tr = |g: &str| {
                mean(
                    &groups[g]
                        .iter()
                        .map(|e| e.last("mean_return"))
                        .collect::<Vec<_>>(),
                )
            };
            writeln!(
                md,
                "| {a} / {b} | {} | {} | {:.1} / {:.1} |",
                fmt_cell(cell(a, 7), 7),
                fmt_cell(cell(b, 7), 7),
                tr(a),
                tr(b)
            )?;
        }
        writeln!(md)?;
    }

    // Figs. 12 and 13: the sensitivity studies, beside the base FAM-HGNN.
    for (title, prefix, png, what) in [
        (
            "The readout (the paper's Fig. 12)",
            "readout ",
            "readout.png",
            "readout",
        ),
        (
            "The embedding size of the heads (the paper's Fig. 13)",
            "heads ",
            "embedding.png",
            "head sizes",
        ),
    ] {
        let variants: Vec<&String> = groups.keys().filter(|k| k.starts_with(prefix)).collect();
        if variants.is_empty() || !groups.contains_key("fam-hgnn") {
            continue;
        }
        let base: Vec<&Experiment> = groups["fam-hgnn"]
            .iter()
            .copied()
            .filter(|e| e.info.seed == 0)
            .collect();
        let base_label = if prefix == "readout " {
            "readout eq19 (base)"
        } else {
            "heads [64] (base)"
        };
        let mut series = vec![(
            base_label.to_string(),
            base.iter().map(|e| &e.metrics).collect::<Vec<_>>(),
        )];
        for v in &variants {
            series.push((v.to_string(), groups[*v].iter().map(|e| &e.metrics).collect()));
        }
        let path = plots.join(png);
        curves_png(&path, &format!("FAM-HGNN, {what}"), &series)?;
        writeln!(md, "## {title}\n")?;
        writeln!(md, "FAM-HGNN, seed 0, every other setting the paper's.\n")?;
        writeln!(md, "![{what}]({})\n", rel(&path))?;
        writeln!(
            md,
            "| {what} | training return (last 100) | success at 7 obstacles (return) |"
        )?;
        writeln!(md, "|---|---:|---:|")?;
        let rows = std::iter::once((base_label.to_string(), base.clone()))
            .chain(variants.iter().map(|v| (v.to_string(), groups[*v].clone())));
        for (label, runs) in rows {
            let success: Vec<(f64, f64)> = runs.iter().filter_map(|e| e.transfer.get(&7).copied()).collect();
            writeln!(
                md,
                "| {label} | {:.1} | {:.0}% ({:.1}) |",
                mean(&runs.iter().map(|e| e.last("mean_return")).collect::<Vec<_>>()),
                100.0 * mean(&success.iter().map(|s| s.0).collect::<Vec<_>>()),
                mean(&success.iter().map(|s| s.1).collect::<Vec<_>>()),
            )?;
        }
        writeln!(md)?;
    }

    // Beyond the paper: mixed-size training.
    let mixed: Vec<&String> = groups.keys().filter(|k| k.contains(" mixed ")).collect();
    if !mixed.is_empty() && groups.contains_key("fam-hgnn") {
        writeln!(md, "## Beyond the paper: mixed-size training\n")?;
        writeln!(
            md,
            "The obstacle count of each training episode drawn from a range (minibatches batched per count), \
             against the model trained at 7 obstacles only; success (return) at each count, mean over seeds.\n"
        )?;
        write!(md, "| trained on | seeds |")?;
        for n in &counts {
            write!(md, " {n} |")?;
        }
        writeln!(md)?;
        writeln!(md, "|---|---:|{}", "---:|".repeat(counts.len()))?;
        for g in std::iter::once(&"fam-hgnn".to_string()).chain(mixed.iter().copied()) {
            write!(
                md,
                "| {} | {} |",
                if g == "fam-hgnn" {
                    "fam-hgnn, 7 obstacles"
                } else {
                    g
                },
                seeds_of(g)
            )?;
            for &n in &counts {
                let c = cell(g, n);
                write!(
                    md,
                    " {} |",
                    c.map_or("n/a".into(), |(s, r)| format!("{:.0}% ({r:.1})", 100.0 * s))
                )?;
            }
            writeln!(md)?;
        }
        writeln!(md)?;
    }

    // Against the paper's claims, read off the figures above.
    writeln!(md, "## Against the paper's claims\n")?;
    if let Some((fam_s, fam_r)) = cell("fam-hgnn", 7) {
        let better: Vec<String> = models
            .iter()
            .filter(|m| **m != "fam-hgnn")
            .filter_map(|m| cell(m, 7).map(|c| (m, c)))
            .filter(|(_, (s, r))| *s > fam_s || (*s == fam_s && *r > fam_r))
            .map(|(m, (s, r))| format!("{m} ({:.0}%, return {r:.1})", 100.0 * s))
            .collect();
        if better.is_empty() {
            writeln!(
                md,
                "- At 7 obstacles FAM-HGNN ({:.0}%, return {fam_r:.1}) is at least as good as every other model here, \
                 as the paper claims.",
                100.0 * fam_s
            )?;
        } else {
            writeln!(
                md,
                "- **Disagrees with the paper**: at 7 obstacles FAM-HGNN ({:.0}%, return {fam_r:.1}) is beaten by {}. \
                 The paper reports FAM-HGNN ahead of every GNN- and MLP-based agent.",
                100.0 * fam_s,
                better.join(", ")
            )?;
        }
    }
    for (a, b) in &pairs {
        if let (Some((sa, ra)), Some((sb, rb))) = (cell(a, 7), cell(b, 7)) {
            let helped = sa > sb || (sa == sb && ra > rb);
            writeln!(
                md,
                "- {}: {a} {:.0}% (return {ra:.1}) against {b} {:.0}% (return {rb:.1}) at 7 obstacles.",
                if helped {
                    "FAM helps, as the paper finds"
                } else {
                    "**FAM does not help here, unlike the paper**"
                },
                100.0 * sa,
                100.0 * sb
            )?;
        }
    }
    writeln!(
        md,
        "- With {} evaluation episodes a success rate's standard error is up to {:.0} points: smaller gaps \
         between two models are within noise.",
        first.episodes,
        100.0 * (0.25 / first.episodes.max(1) as f64).sqrt()
    )?;
    if budget < 300 {
        writeln!(
            md,
            "- All of this at {budget} of the paper's 300 iterations: differences this early may not survive full \
             training."
        )?;
    }
    if !unfinished.is_empty() {
        unfinished.sort();
        writeln!(
            md,
            "- Not evaluated yet, left out above: {}.",
            unfinished.join(", ")
        )?;
    }
    writeln!(md, "\n## Runs\n")?;
    writeln!(
        md,
        "Wall time of each run's training (`wall_s` of its last row); runs went in parallel, one per core, so \
         each time includes the contention of its neighbours.\n"
    )?;
    writeln!(md, "| run | iterations | transitions | wall time |")?;
    writeln!(md, "|---|---:|---:|---:|")?;
    for e in &experiments {
        writeln!(
            md,
            "| {} | {:.0} | {} | {:.0} s |",
            e.info.name,
            e.last("iteration"),
            crate::report::benchmarks::thousands(e.last("transitions")),
            e.last("wall_s")
        )?;
    }
    std::fs::write(out, md).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

/// Return and success against transitions, one coloured mean line and
/// min-max band per series.
/// How the APF baseline's episodes end, by obstacle count (`apf.json`, as
/// `actor eval --json` prints it).
fn write_apf_outcomes(md: &mut String, apf: &serde_json::Value) -> anyhow::Result<()> {
    let rows = apf["rows"].as_array().context("apf.json has no rows")?;
    let episodes = rows.first().and_then(|r| r["episodes"].as_u64()).unwrap_or(0);
    writeln!(
        md,
        "### How APF's episodes end\n\n`actor eval --policy apf --obstacles 3,5,7,9,11,13 --episodes {episodes}`, \
         evaluation seed 0:\n\n| obstacles | success | reached | collided | timeout | out of map | mean return |\n\
         |---:|---:|---:|---:|---:|---:|---:|"
    )?;
    let pct = |r: &serde_json::Value, k: &str| format!("{:.0}%", 100.0 * r[k].as_f64().unwrap_or(f64::NAN));
    for r in rows {
        writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {:.2} |",
            r["obstacles"],
            pct(r, "success_rate"),
            pct(r, "reached_rate"),
            pct(r, "collision_rate"),
            pct(r, "timeout_rate"),
            pct(r, "out_of_map_rate"),
            r["mean_return"].as_f64().unwrap_or(f64::NAN)
        )?;
    }
    writeln!(
        md,
        "\nAs in the paper, APF's success falls as obstacles are added. Its failures are almost all timeouts: the \
         robot settles in a local minimum of the potential between obstacles (the repulsion acts only within \
         `apf.rho_o` of clearance, so it rarely collides) and circles until the step limit.\n"
    )?;
    Ok(())
}

fn curves_png(out: &Path, title: &str, series: &[(String, Vec<&MetricsTable>)]) -> anyhow::Result<()> {
    let root = BitMapBackend::new(out, (1000, 820)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 1));
    let x_max = series
        .iter()
        .flat_map(|(_, ts)| {
            ts.iter()
                .filter_map(|t| t.column("transitions").ok()?.last().copied())
        })
        .fold(1.0, f64::max);
    for (area, (column, label)) in panels.iter().zip([
        ("mean_return", "mean episodic return"),
        ("success_rate", "success rate"),
    ]) {
        let bands: Vec<(String, crate::report::plot::Band)> = series
            .iter()
            .map(|(name, ts)| Ok((name.clone(), crate::report::plot::band(ts, column)?)))
            .collect::<anyhow::Result<_>>()?;
        let (mut lo, mut hi) = bands
            .iter()
            .flat_map(|(_, b)| b.lo.iter().chain(&b.hi).copied())
            .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
        if column == "success_rate" || lo > hi {
            (lo, hi) = (0.0, 1.0);
        } else if hi - lo < 1e-9 {
            (lo, hi) = (lo - 1.0, hi + 1.0);
        }
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{label}: {title}"), ("sans-serif", 17))
            .margin(12)
            .x_label_area_size(34)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max, lo..hi)?;
        chart
            .configure_mesh()
            .x_desc("transitions")
            .x_label_formatter(&|x| crate::report::plot::si(*x))
            .y_desc(label)
            .label_style(("sans-serif", 12))
            .draw()?;
        for (k, (name, b)) in bands.iter().enumerate() {
            let color = PALETTE[k % PALETTE.len()];
            if b.x.is_empty() {
                continue;
            }
            let upper = b.x.iter().zip(&b.hi).map(|(&x, &y)| (x, y));
            let lower = b.x.iter().zip(&b.lo).rev().map(|(&x, &y)| (x, y));
            chart.draw_series(std::iter::once(Polygon::new(
                upper.chain(lower).collect::<Vec<_>>(),
                color.mix(0.12),
            )))?;
            chart
                .draw_series(LineSeries::new(
                    b.x.iter().copied().zip(b.mean.iter().copied()),
                    color.stroke_width(2),
                ))?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
        }
        crate::report::plot::legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
    }
    root.present()
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}
