//! `learner seeds-report`: the report of a seed study (`scripts/seeds.sh`).
//! Every seed of a config is trained alike and its **final** checkpoint
//! evaluated on scenes no training or validation used, so nothing is picked;
//! the report lists every seed, then the median, the mean and the
//! interquartile mean over seeds with their bootstrap 95% intervals
//! (Agarwal et al. 2021), and all seeds' curves.
//!
//! Layout: `<dir>/<config>/seed-<K>/` with `metrics.csv`, `config.toml`,
//! `final.safetensors` and the evaluations `eval-mean*.json`,
//! `eval-sample*.json` and, for a run that keeps a moving average of its
//! weights, `eval-trained*.json` (`actor eval --json`; the rows of a mode's
//! files are merged, so 7 obstacles can have more episodes than the other
//! counts).

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;

use crate::report::evaluation::read_evaluation;
use crate::report::results::curves_png;
use crate::stats::{iqm, mean, mean_ci, median, stratified_bootstrap_ci, BOOTSTRAP_RESAMPLES};
use crate::train::metrics::MetricsTable;

/// One evaluated count: success rate, its Wilson interval, episodes.
#[derive(Debug, Clone, Copy)]
struct Row {
    success: f64,
    ci: [f64; 2],
    episodes: u64,
}

/// One seed's run and evaluations.
struct Seed {
    seed: u64,
    metrics: MetricsTable,
    /// mode (`mean`, `sample`) -> obstacles -> row.
    eval: BTreeMap<String, BTreeMap<u64, Row>>,
    /// The evaluation seeds (`actor eval --seed`) of its files: the scenes.
    scene_seeds: BTreeSet<u64>,
}

/// A seed's evaluations, and the evaluation seeds they were played on.
type Evaluations = (BTreeMap<String, BTreeMap<u64, Row>>, BTreeSet<u64>);

/// The rows of every `eval-<mode>*.json` in `dir`, merged per mode, and
/// their evaluation seeds.
fn read_evaluations(dir: &Path) -> anyhow::Result<Evaluations> {
    let mut eval: BTreeMap<String, BTreeMap<u64, Row>> = BTreeMap::new();
    let mut scene_seeds = BTreeSet::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let path = entry?.path();
        let name = path
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        let Some(rest) = name.strip_prefix("eval-").and_then(|r| r.strip_suffix(".json")) else {
            continue;
        };
        let mode = rest.split('-').next().unwrap_or(rest).to_string();
        let evaluation = read_evaluation(&path)?;
        scene_seeds.extend(evaluation.seed);
        for r in evaluation.rows {
            let row = Row {
                success: r.success,
                ci: r.success_ci,
                episodes: r.episodes,
            };
            eval.entry(mode.clone()).or_default().insert(r.obstacles, row);
        }
    }
    Ok((eval, scene_seeds))
}

/// The seeds of one config, in seed order; the unevaluated ones by name.
fn read_config(dir: &Path) -> anyhow::Result<(Vec<Seed>, Vec<String>)> {
    let (mut seeds, mut pending) = (Vec::new(), Vec::new());
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let path = entry?.path();
        let name = path
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        let Some(seed) = name.strip_prefix("seed-").and_then(|k| k.parse::<u64>().ok()) else {
            continue;
        };
        let (eval, scene_seeds) = read_evaluations(&path)?;
        if !path.join("metrics.csv").exists() || !eval.contains_key("mean") {
            pending.push(name);
            continue;
        }
        seeds.push(Seed {
            seed,
            metrics: MetricsTable::read(&path.join("metrics.csv"))?,
            eval,
            scene_seeds,
        });
    }
    seeds.sort_by_key(|s| s.seed);
    pending.sort();
    Ok((seeds, pending))
}

fn percent(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

/// Writes `out` and the curves (into `plots`) from every config in `dir`.
pub fn write_seed_report(dir: &Path, out: &Path, plots: &Path) -> anyhow::Result<()> {
    let mut configs: Vec<(String, Vec<Seed>, Vec<String>)> = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let path = entry?.path();
        if !path.is_dir() {
            continue;
        }
        let (seeds, pending) = read_config(&path)?;
        if seeds.is_empty() && pending.is_empty() {
            continue;
        }
        let name = path
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        configs.push((name, seeds, pending));
    }
    configs.sort_by(|a, b| a.0.cmp(&b.0));
    anyhow::ensure!(
        configs.iter().any(|c| !c.1.is_empty()),
        "no evaluated seed in {}",
        dir.display()
    );
    std::fs::create_dir_all(plots)?;
    actor::tools::font::register_plot_font()?;
    let rel = |p: &Path| -> String {
        let base = out.parent().unwrap_or(Path::new("."));
        p.strip_prefix(base).unwrap_or(p).display().to_string()
    };

    let evaluated = configs.iter().flat_map(|c| &c.1);
    let scene_seeds: BTreeSet<u64> = evaluated
        .clone()
        .flat_map(|s| s.scene_seeds.iter().copied())
        .collect();
    let scenes = match scene_seeds
        .iter()
        .map(u64::to_string)
        .collect::<Vec<_>>()
        .as_slice()
    {
        [] => "evaluation seed unknown".to_string(),
        [one] => format!("evaluation seed {one}"),
        many => format!("evaluation seeds {}", many.join(", ")),
    };
    let sampled = evaluated.clone().any(|s| s.eval.contains_key("sample"));
    let mut md = String::new();
    writeln!(md, "# Seed studies\n")?;
    writeln!(
        md,
        "Written by `learner seeds-report` from the runs `scripts/seeds.sh` trained in {}. Every seed's \
         **final** checkpoint is evaluated (none picked), on scenes no training or validation used ({scenes}), \
         deterministically (the Gaussian's mean){}. Each cell gives the success rate and its Wilson 95% interval; \
         below the seeds, the median, the mean and the interquartile mean (IQM: the mean of the middle half of the \
         seeds) over seeds, with bootstrap 95% intervals over seeds.\n",
        match rel(dir).as_str() {
            "" => "this folder (one subfolder a config)".to_string(),
            other => format!("`{other}`"),
        },
        if sampled { " and with sampled actions" } else { "" },
    )?;
    let series: Vec<(String, Vec<&MetricsTable>)> = configs
        .iter()
        .filter(|c| !c.1.is_empty())
        .map(|(name, seeds, _)| (name.clone(), seeds.iter().map(|s| &s.metrics).collect()))
        .collect();
    let curves = plots.join("seed-curves.png");
    curves_png(&curves, "every seed (mean, min-max band)", &series)?;
    writeln!(md, "![every seed's training curves]({})\n", rel(&curves))?;

    for (name, seeds, pending) in &configs {
        writeln!(md, "## {name}\n")?;
        if seeds.is_empty() {
            writeln!(md, "No seed evaluated yet ({}).\n", pending.join(", "))?;
            continue;
        }
        let walls: Vec<f64> = seeds.iter().map(|s| s.metrics.last("wall_s")).collect();
        writeln!(
            md,
            "{} seeds ({}), {:.0} iterations ({} transitions) each; training wall time per seed: median {:.0} s, \
             {:.0}-{:.0} s.\n",
            seeds.len(),
            seeds.iter().map(|s| s.seed.to_string()).collect::<Vec<_>>().join(", "),
            seeds[0].metrics.last("iteration"),
            crate::report::benchmarks::thousands(seeds[0].metrics.last("transitions")),
            median(&walls),
            walls.iter().copied().fold(f64::INFINITY, f64::min),
            walls.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        )?;
        for (mode, title) in [
            ("mean", "deterministic (the Gaussian's mean)"),
            ("sample", "sampled actions"),
            (
                "trained",
                "the trained weights, deterministic (a run that keeps a moving average of its weights plays the \
                 average above; these are the weights its actors collected with)",
            ),
        ] {
            let counts: Vec<u64> = {
                let mut c: Vec<u64> = seeds
                    .iter()
                    .filter_map(|s| s.eval.get(mode))
                    .flat_map(|e| e.keys().copied())
                    .collect();
                c.sort_unstable();
                c.dedup();
                c
            };
            if counts.is_empty() {
                continue;
            }
            let scores = |n: u64| -> Vec<f64> {
                seeds
                    .iter()
                    .filter_map(|s| s.eval.get(mode)?.get(&n).map(|r| r.success))
                    .collect()
            };
            let episodes: Vec<String> = counts
                .iter()
                .map(|&n| {
                    let e = seeds
                        .iter()
                        .find_map(|s| s.eval.get(mode)?.get(&n).map(|r| r.episodes));
                    format!("{n}: {}", e.unwrap_or(0))
                })
                .collect();
            writeln!(md, "### {title}\n")?;
            writeln!(
                md,
                "Episodes per seed at each obstacle count: {}.\n",
                episodes.join(", ")
            )?;
            write!(md, "| seed | training success (last 100) |")?;
            for n in &counts {
                write!(md, " {n} obstacles |")?;
            }
            writeln!(md)?;
            writeln!(md, "|---:|---:|{}", "---:|".repeat(counts.len()))?;
            for s in seeds {
                write!(md, "| {} | {} |", s.seed, percent(s.metrics.last("success_rate")))?;
                for n in &counts {
                    let cell = s.eval.get(mode).and_then(|e| e.get(n)).map_or("n/a".into(), |r| {
                        format!(
                            "{} [{:.1}, {:.1}]",
                            percent(r.success),
                            100.0 * r.ci[0],
                            100.0 * r.ci[1]
                        )
                    });
                    write!(md, " {cell} |")?;
                }
                writeln!(md)?;
            }
            let summary = |label: &str, f: &dyn Fn(&[f64]) -> String| -> anyhow::Result<String> {
                let mut line = format!("| **{label}** | |");
                for &n in &counts {
                    write!(line, " {} |", f(&scores(n)))?;
                }
                Ok(line)
            };
            writeln!(md, "{}", summary("median", &|v| percent(median(v)))?)?;
            writeln!(
                md,
                "{}",
                summary("mean [95%]", &|v| {
                    let (lo, hi) = mean_ci(v);
                    format!("{} [{:.1}, {:.1}]", percent(mean(v)), 100.0 * lo, 100.0 * hi)
                })?
            )?;
            writeln!(
                md,
                "{}",
                summary("IQM [95%]", &|v| {
                    let (lo, hi) =
                        stratified_bootstrap_ci(&[v.to_vec()], |s| iqm(&s[0]), BOOTSTRAP_RESAMPLES, 0);
                    format!("{} [{:.1}, {:.1}]", percent(iqm(v)), 100.0 * lo, 100.0 * hi)
                })?
            )?;
            let worst = counts
                .iter()
                .map(|&n| (n, scores(n).into_iter().fold(f64::INFINITY, f64::min)))
                .collect::<Vec<_>>();
            writeln!(
                md,
                "{}\n",
                summary("worst seed", &|v| percent(
                    v.iter().copied().fold(f64::INFINITY, f64::min)
                ))?
            )?;
            // One figure over every count: the IQM of all (count, seed)
            // scores, the counts as strata of the bootstrap.
            let strata: Vec<Vec<f64>> = counts.iter().map(|&n| scores(n)).collect();
            let all = |s: &[Vec<f64>]| iqm(&s.concat());
            let (lo, hi) = stratified_bootstrap_ci(&strata, all, BOOTSTRAP_RESAMPLES, 0);
            writeln!(
                md,
                "Over every count and seed: IQM {} [{:.1}, {:.1}] (stratified bootstrap, the counts as strata); the \
                 weakest seed's lowest count: {}.\n",
                percent(all(&strata)),
                100.0 * lo,
                100.0 * hi,
                worst
                    .iter()
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map_or("n/a".into(), |(n, w)| format!("{} at {n} obstacles", percent(*w)))
            )?;
        }
        if !pending.is_empty() {
            writeln!(md, "Not evaluated yet, left out above: {}.\n", pending.join(", "))?;
        }
    }
    std::fs::write(out, md).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seed_dir(dir: &Path, seed: u64, success: &[(u64, f64, u64)], mode: &str, file: &str) {
        scene_seed_dir(dir, seed, success, mode, file, 0);
    }

    /// [`seed_dir`] with evaluations played on the scenes of `scenes`.
    fn scene_seed_dir(
        dir: &Path,
        seed: u64,
        success: &[(u64, f64, u64)],
        mode: &str,
        file: &str,
        scenes: u64,
    ) {
        let run = dir.join(format!("seed-{seed}"));
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(
            run.join("metrics.csv"),
            "iteration,transitions,mean_return,success_rate,wall_s\n1,81920,1.0,0.5,100\n2,163840,2.0,0.9,200\n",
        )
        .unwrap();
        let rows: Vec<serde_json::Value> = success
            .iter()
            .map(|&(n, s, e)| {
                serde_json::json!({"obstacles": n, "success_rate": s, "episodes": e, "mean_return": 1.0, "success_ci": [s - 0.01, s + 0.01]})
            })
            .collect();
        let v = serde_json::json!({"mode": mode, "rows": rows, "seed": scenes});
        std::fs::write(run.join(file), v.to_string()).unwrap();
    }

    #[test]
    fn every_seed_is_listed_and_a_mode_s_files_are_merged() {
        let dir = std::env::temp_dir().join(format!("seeds-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config = dir.join("reliable");
        for (seed, s7) in [(0, 0.96), (1, 0.91), (2, 0.98), (3, 0.40)] {
            seed_dir(&config, seed, &[(7, s7, 1000)], "mean", "eval-mean-7.json");
            seed_dir(
                &config,
                seed,
                &[(3, 0.99, 500), (13, 0.85, 500)],
                "mean",
                "eval-mean-others.json",
            );
            seed_dir(&config, seed, &[(7, 0.97, 1000)], "sample", "eval-sample-7.json");
            seed_dir(
                &config,
                seed,
                &[(7, s7 - 0.05, 1000)],
                "mean",
                "eval-trained-mean-7.json",
            );
        }
        // Trained, not yet evaluated.
        std::fs::create_dir_all(config.join("seed-4")).unwrap();
        let out = dir.join("README.md");
        write_seed_report(&dir, &out, &dir).unwrap();
        let md = std::fs::read_to_string(&out).unwrap();
        for needle in [
            "## reliable",
            "4 seeds (0, 1, 2, 3)",
            "| 3 | 90.0% | 99.0% [98.0, 100.0] | 40.0% [39.0, 41.0] | 85.0% [84.0, 86.0] |",
            // Median of 0.40, 0.91, 0.96, 0.98; IQM of four cuts one each end.
            "| **median** | | 99.0% | 93.5% | 85.0% |",
            "| **IQM [95%]** | | 99.0% [99.0, 99.0] | 93.5%",
            "| **worst seed** | | 99.0% | 40.0% | 85.0% |",
            "Episodes per seed at each obstacle count: 3: 500, 7: 1000, 13: 500.",
            "the weakest seed's lowest count: 40.0% at 7 obstacles",
            "### sampled actions",
            // The trained weights of a run that keeps an average: their own table.
            "### the trained weights, deterministic",
            "| 3 | 90.0% | 35.0% [34.0, 36.0] |",
            "Not evaluated yet, left out above: seed-4.",
            "trained in this folder (one subfolder a config)",
            "(evaluation seed 0), deterministically (the Gaussian's mean) and with sampled actions.",
        ] {
            assert!(md.contains(needle), "no `{needle}` in:\n{md}");
        }
        assert!(dir.join("seed-curves.png").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_report_names_the_scenes_and_the_modes_it_read() {
        let dir = std::env::temp_dir().join(format!("seeds-report-scenes-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for seed in [0, 1] {
            scene_seed_dir(
                &dir.join("a"),
                seed,
                &[(7, 0.9, 1000)],
                "mean",
                "eval-mean-7.json",
                2,
            );
        }
        let out = dir.join("README.md");
        write_seed_report(&dir, &out, &dir).unwrap();
        let md = std::fs::read_to_string(&out).unwrap();
        assert!(
            md.contains("(evaluation seed 2), deterministically (the Gaussian's mean). Each cell"),
            "{md}"
        );
        // Another config on other scenes: both seeds named.
        scene_seed_dir(
            &dir.join("b"),
            0,
            &[(7, 0.8, 1000)],
            "mean",
            "eval-mean-7.json",
            5,
        );
        write_seed_report(&dir, &out, &dir).unwrap();
        let md = std::fs::read_to_string(&out).unwrap();
        assert!(md.contains("(evaluation seeds 2, 5)"), "{md}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
