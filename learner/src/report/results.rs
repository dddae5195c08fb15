//! `learner results`: turns the experiments `scripts/reproduce.sh` leaves in
//! a folder into `RESULTS.md` with its plots, laid out as the paper's
//! Table 6 and Figs. 9, 10, 12 and 13. Nothing here measures or tunes: every
//! figure is read from a run's `metrics.csv` or evaluation, and where the
//! figures disagree with the paper's claims the report says so.
//!
//! Each experiment is a sub-folder with `info.json` (what was trained),
//! `metrics.csv` (the run's), `transfer.json` (`actor eval --json`, the
//! deterministic policy) and, where it was evaluated so, `transfer-sample.json`
//! (`--mode sample`); `apf.json` holds the APF baseline's evaluation.
//! `recheck.json` and `recheck-sample.json`, where present, evaluate the
//! final checkpoint again at 7 obstacles on other scenes (evaluation seed
//! 1), so that the table shows whether each row holds on scenes it was not
//! measured on.
//!
//! Methods are compared over seeds, as Agarwal et al. (2021) recommend: each
//! cell is the mean over seeds with its bootstrap 95% interval and the
//! interquartile mean, every seed is listed, and a claim that one method
//! beats another is made only where the intervals separate or the
//! probability of improvement's interval excludes a coin flip.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;
use serde::Deserialize;

use crate::report::evaluation::read_rows;
use crate::report::plot::PALETTE;
use crate::stats::{iqm, mean, mean_ci, probability_of_improvement_ci, rates_differ};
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
    /// The commit whose binaries trained the run (`reproduce.sh` records it;
    /// absent in runs from before it did).
    #[serde(default)]
    trained_by: Option<String>,
    /// The config the run started from, `paper` for `configs/paper.toml`
    /// (absent in runs from before `reproduce.sh --config`).
    #[serde(default)]
    recipe: Option<String>,
}

/// One row of an evaluation: what the report reads of it.
#[derive(Debug, Clone, Copy)]
struct Evaluated {
    success: f64,
    /// Wilson 95% interval of the success rate (NaN where an older
    /// evaluation did not record it).
    success_ci: [f64; 2],
    mean_return: f64,
    episodes: u64,
}

/// obstacles -> that count's evaluation.
type Transfer = BTreeMap<u64, Evaluated>;

/// How the evaluated policy acts (`actor eval --mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// The Gaussian's mean: the SPEC's evaluation, `transfer.json`.
    Deterministic,
    /// A clipped Gaussian sample, as Stable-Baselines3's `predict` acts by
    /// default: `transfer-sample.json`.
    Sampled,
}

impl Mode {
    fn describe(self) -> &'static str {
        match self {
            Mode::Deterministic => "deterministic (the Gaussian's mean, the SPEC's evaluation)",
            Mode::Sampled => "sampled actions (`actor eval --mode sample`)",
        }
    }
}

/// One evaluated run.
struct Experiment {
    info: Info,
    metrics: MetricsTable,
    deterministic: Transfer,
    sampled: Option<Transfer>,
    /// Episodes per obstacle count of the deterministic evaluation.
    episodes: Option<usize>,
    /// The 7-obstacle row again on other scenes, deterministic and sampled.
    recheck: [Option<Evaluated>; 2],
}

/// The paper's name of a model (`configs/paper.toml`'s `model.kind`).
pub(crate) fn paper_name(model: &str) -> String {
    match model {
        "fam-hgnn" => "FAM-HGNN".into(),
        "hgnn" => "HGNN".into(),
        "rgcn" => "RGCN".into(),
        "fam-rgcn" => "FAM-RGCN".into(),
        "gcn" => "GCN".into(),
        "fam-gcn" => "FAM-GCN".into(),
        "gat" => "GAT".into(),
        "mlp" => "MLP".into(),
        other => other.into(),
    }
}

/// A method's figure over its seeds.
#[derive(Debug, Clone, Copy)]
struct OverSeeds {
    seeds: usize,
    mean: f64,
    /// Bootstrap 95% interval of the mean over seeds.
    ci: (f64, f64),
    iqm: f64,
}

impl OverSeeds {
    fn of(values: &[f64]) -> Option<Self> {
        (!values.is_empty()).then(|| Self {
            seeds: values.len(),
            mean: mean(values),
            ci: mean_ci(values),
            iqm: iqm(values),
        })
    }

    /// `65% [55, 74], IQM 63%`; a single seed has no interval over seeds.
    fn percent(&self, bold: bool) -> String {
        let m = if bold {
            format!("**{:.0}%**", 100.0 * self.mean)
        } else {
            format!("{:.0}%", 100.0 * self.mean)
        };
        if self.seeds < 2 {
            return m;
        }
        format!(
            "{m} [{:.0}, {:.0}], IQM {:.0}%",
            100.0 * self.ci.0,
            100.0 * self.ci.1,
            100.0 * self.iqm
        )
    }
}

/// What two methods' seeds say about `a` against `b`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verdict {
    /// The bootstrap intervals of the means at 7 obstacles separate, `a` above.
    Ahead,
    /// The probability of improvement over every count is above a coin flip,
    /// its interval included, though the means' intervals overlap.
    LikelyAhead,
    /// Neither: these seeds cannot tell the two apart.
    Unresolved,
    LikelyBehind,
    Behind,
    /// Fewer than two seeds of one of them: no claim either way.
    TooFewSeeds,
}

/// `a` against `b`: at 7 obstacles, and the probability of improvement of
/// `a` over `b` averaged over the obstacle counts both were evaluated at.
#[derive(Debug, Clone, Copy)]
struct Comparison {
    a: OverSeeds,
    b: OverSeeds,
    improvement: f64,
    improvement_ci: (f64, f64),
    counts: usize,
}

/// Whether a claim that one side beats each of the others holds, from the
/// verdicts of that side against each: `against` says what breaks it.
fn claim_status(verdicts: &[Verdict], against: &str) -> String {
    let ahead = |v: &Verdict| matches!(v, Verdict::Ahead | Verdict::LikelyAhead);
    let behind = |v: &Verdict| matches!(v, Verdict::Behind | Verdict::LikelyBehind);
    if verdicts.iter().all(ahead) {
        "holds here".to_string()
    } else if verdicts.iter().any(behind) {
        format!("**does not hold here**: {against}")
    } else {
        "is not settled by these seeds".to_string()
    }
}

impl Comparison {
    fn verdict(&self) -> Verdict {
        if self.a.seeds < 2 || self.b.seeds < 2 {
            Verdict::TooFewSeeds
        } else if self.a.ci.0 > self.b.ci.1 {
            Verdict::Ahead
        } else if self.a.ci.1 < self.b.ci.0 {
            Verdict::Behind
        } else if self.improvement_ci.0 > 0.5 {
            Verdict::LikelyAhead
        } else if self.improvement_ci.1 < 0.5 {
            Verdict::LikelyBehind
        } else {
            Verdict::Unresolved
        }
    }

    /// `65% [55, 74] against 40% [31, 50] at 7 obstacles; P(a > b) = 0.81 [0.60, 0.97] over 6 counts`.
    fn describe(&self, a: &str, b: &str) -> String {
        if self.verdict() == Verdict::TooFewSeeds {
            return format!(
                "{} against {} at 7 obstacles",
                self.a.percent(false),
                self.b.percent(false)
            );
        }
        format!(
            "{} against {} at 7 obstacles; P({a} > {b}) = {:.2} [{:.2}, {:.2}] over {} obstacle count{}",
            self.a.percent(false),
            self.b.percent(false),
            self.improvement,
            self.improvement_ci.0,
            self.improvement_ci.1,
            self.counts,
            if self.counts == 1 { "" } else { "s" }
        )
    }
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
}

/// The episodes per count of an evaluation (its first row's).
fn episodes_evaluated(path: &Path) -> Option<usize> {
    Some(read_rows(path).ok()?.first()?.episodes as usize)
}

fn read_transfer(path: &Path) -> anyhow::Result<Transfer> {
    Ok(read_rows(path)?
        .into_iter()
        .map(|r| {
            let evaluated = Evaluated {
                success: r.success,
                success_ci: r.success_ci,
                mean_return: r.mean_return,
                episodes: r.episodes,
            };
            (r.obstacles, evaluated)
        })
        .collect())
}

impl Experiment {
    /// The 7-obstacle rows, deterministic and sampled, beside their
    /// rechecks on other scenes.
    fn rows_at_seven(&self) -> [(&'static str, Option<&Evaluated>, Option<&Evaluated>); 2] {
        [
            (
                "deterministic",
                self.deterministic.get(&7),
                self.recheck[0].as_ref(),
            ),
            (
                "sampled",
                self.sampled.as_ref().and_then(|t| t.get(&7)),
                self.recheck[1].as_ref(),
            ),
        ]
    }
}

/// Rechecks counted against their rows: how many were compared, which fell
/// outside the row's interval, and which differ from it at the 5% level.
#[derive(Default)]
struct RecheckTally {
    checked: usize,
    outside: Vec<String>,
    differing: Vec<String>,
}

impl RecheckTally {
    /// Counts one recheck of the row `name`; whether it lies inside.
    fn add(&mut self, name: String, (inside, differs): (bool, bool)) -> bool {
        self.checked += 1;
        if differs {
            self.differing.push(name.clone());
        }
        if !inside {
            self.outside.push(name);
        }
        inside
    }
}

/// How a recheck on other scenes compares with its row: whether it lies
/// inside the row's Wilson interval, and whether the two rates differ at
/// the 5% level. `None` for a row without an interval (older evaluations).
fn recheck_verdict(row: &Evaluated, re: &Evaluated) -> Option<(bool, bool)> {
    if row.success_ci[0].is_nan() {
        return None;
    }
    // With a rounding allowance: evaluations before the exact ends of
    // `wilson_interval` put the lower bound of a rate of 0 at about 1e-19.
    let inside = (row.success_ci[0] - 1e-9..=row.success_ci[1] + 1e-9).contains(&re.success);
    Some((
        inside,
        rates_differ(row.success, row.episodes, re.success, re.episodes),
    ))
}

/// The experiments of one folder.
struct Loaded {
    /// Trained and evaluated, sorted by name.
    experiments: Vec<Experiment>,
    /// Trained, not evaluated yet.
    unfinished: Vec<String>,
    /// Stopped part-way: the name and the iteration its saved state reached.
    in_progress: Vec<(String, f64)>,
}

/// Reads every experiment of `dir` (see the module's doc).
fn load_experiments(dir: &Path) -> anyhow::Result<Loaded> {
    let mut experiments = Vec::new();
    let mut unfinished = Vec::new();
    // Runs stopped part-way, with the state reproduce.sh resumes them from.
    let mut in_progress = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let path = entry?.path();
        if !path.join("info.json").exists() {
            if let Ok(saved) = MetricsTable::read(&path.join("unfinished/metrics.csv")) {
                let name = path
                    .file_name()
                    .map_or(String::new(), |n| n.to_string_lossy().into_owned());
                in_progress.push((name, saved.last("iteration")));
            }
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
        let deterministic = read_transfer(&path.join("transfer.json"))?;
        let sample_path = path.join("transfer-sample.json");
        let sampled = if sample_path.exists() {
            Some(read_transfer(&sample_path)?)
        } else {
            None
        };
        let read_recheck = |file: &str| -> anyhow::Result<Option<Evaluated>> {
            let file = path.join(file);
            Ok(match file.exists() {
                true => read_transfer(&file)?.get(&7).copied(),
                false => None,
            })
        };
        let recheck = [
            read_recheck("recheck.json")?,
            read_recheck("recheck-sample.json")?,
        ];
        experiments.push(Experiment {
            info,
            metrics,
            deterministic,
            sampled,
            episodes: episodes_evaluated(&path.join("transfer.json")),
            recheck,
        });
    }
    experiments.sort_by(|a, b| a.info.name.cmp(&b.info.name));
    unfinished.sort();
    in_progress.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(Loaded {
        experiments,
        unfinished,
        in_progress,
    })
}

/// The paper's models, in the order of its Table 6 (`model.kind`).
const MODELS: [&str; 8] = [
    "fam-hgnn", "hgnn", "rgcn", "fam-rgcn", "gcn", "fam-gcn", "gat", "mlp",
];

/// The paper's FAM ablation (Fig. 10): each backbone with FAM and without.
const FAM_PAIRS: [(&str, &str); 3] = [("fam-hgnn", "hgnn"), ("fam-rgcn", "rgcn"), ("fam-gcn", "gcn")];

/// The experiments by [`Experiment::group`].
fn by_group(experiments: &[Experiment]) -> BTreeMap<String, Vec<&Experiment>> {
    let mut groups: BTreeMap<String, Vec<&Experiment>> = BTreeMap::new();
    for e in experiments {
        groups.entry(e.group()).or_default().push(e);
    }
    groups
}

/// The obstacle counts any experiment was evaluated at, ascending.
fn counts_evaluated(experiments: &[Experiment]) -> Vec<u64> {
    let mut c: Vec<u64> = experiments
        .iter()
        .flat_map(|e| e.deterministic.keys().copied())
        .collect();
    c.sort_unstable();
    c.dedup();
    c
}

/// Every run's evaluation at `n` obstacles.
fn evaluations_of(runs: &[&Experiment], n: u64, mode: Mode) -> Vec<Evaluated> {
    runs.iter()
        .filter_map(|e| match mode {
            Mode::Deterministic => Some(&e.deterministic),
            Mode::Sampled => e.sampled.as_ref(),
        })
        .filter_map(|t| t.get(&n).copied())
        .collect()
}

/// The runs' success rate at `n` obstacles over their seeds.
fn success_of(runs: &[&Experiment], n: u64, mode: Mode) -> Option<OverSeeds> {
    OverSeeds::of(
        &evaluations_of(runs, n, mode)
            .iter()
            .map(|e| e.success)
            .collect::<Vec<_>>(),
    )
}

/// Runs `a` against runs `b`, over those of `counts` both were evaluated at.
fn compare_runs(a: &[&Experiment], b: &[&Experiment], counts: &[u64], mode: Mode) -> Option<Comparison> {
    let shared: Vec<u64> = counts
        .iter()
        .copied()
        .filter(|&n| !evaluations_of(a, n, mode).is_empty() && !evaluations_of(b, n, mode).is_empty())
        .collect();
    let scores = |runs: &[&Experiment]| -> Vec<Vec<f64>> {
        shared
            .iter()
            .map(|&n| evaluations_of(runs, n, mode).iter().map(|e| e.success).collect())
            .collect()
    };
    let (improvement, improvement_ci) = probability_of_improvement_ci(&scores(a), &scores(b));
    Some(Comparison {
        a: success_of(a, 7, mode)?,
        b: success_of(b, 7, mode)?,
        improvement,
        improvement_ci,
        counts: shared.len(),
    })
}

/// `a` against `b` in words, from their verdict.
fn phrase(v: Verdict, a: &str, b: &str) -> String {
    match v {
        Verdict::Ahead => format!("{a} is ahead of {b} (the intervals separate)"),
        Verdict::LikelyAhead => format!("{a} is likely ahead of {b} (by the probability of improvement)"),
        Verdict::Unresolved => format!("these seeds cannot tell {a} and {b} apart"),
        Verdict::LikelyBehind => {
            format!("**{a} is likely behind {b}** (by the probability of improvement)")
        }
        Verdict::Behind => format!("**{a} is behind {b}** (the intervals separate)"),
        Verdict::TooFewSeeds => format!("fewer than two seeds of {a} or {b}: no claim either way"),
    }
}

/// The size-transfer tables (the paper's Table 6), one per mode: each
/// model's success over its seeds at every count, APF beneath, the best
/// mean of each column in bold.
fn write_size_transfer(
    md: &mut String,
    groups: &BTreeMap<String, Vec<&Experiment>>,
    models: &[&str],
    counts: &[u64],
    modes: &[Mode],
    apf: Option<&Transfer>,
) -> anyhow::Result<()> {
    let runs_of = |g: &str| -> &[&Experiment] { groups.get(g).map_or(&[], Vec::as_slice) };
    for &mode in modes {
        writeln!(md, "### {}\n", mode.describe())?;
        write!(md, "| model | seeds |")?;
        for n in counts {
            write!(md, " {n} obstacles |")?;
        }
        writeln!(md)?;
        writeln!(md, "|---|---:|{}", "---:|".repeat(counts.len()))?;
        let apf_at = |n: u64| apf.and_then(|a| a.get(&n)).map(|e| e.success);
        let best: BTreeMap<u64, f64> = counts
            .iter()
            .map(|&n| {
                let b = models
                    .iter()
                    .filter_map(|m| success_of(runs_of(m), n, mode).map(|c| c.mean))
                    .chain(apf_at(n))
                    .fold(f64::MIN, f64::max);
                (n, b)
            })
            .collect();
        for m in models {
            write!(md, "| {} | {} |", paper_name(m), runs_of(m).len())?;
            for &n in counts {
                let cell = success_of(runs_of(m), n, mode)
                    .map_or("n/a".into(), |c| c.percent((c.mean - best[&n]).abs() < 1e-12));
                write!(md, " {cell} |")?;
            }
            writeln!(md)?;
        }
        if apf.is_some() {
            write!(md, "| APF (no learning) | - |")?;
            for &n in counts {
                let cell = apf_at(n).map_or("n/a".into(), |s| {
                    let text = format!("{:.0}%", 100.0 * s);
                    if (s - best[&n]).abs() < 1e-12 {
                        format!("**{text}**")
                    } else {
                        text
                    }
                });
                write!(md, " {cell} |")?;
            }
            writeln!(md)?;
        }
        writeln!(md)?;
    }
    Ok(())
}

/// The paper's first claim, FAM-HGNN ahead of every other model in
/// `groups`, tested model by model.
fn write_fam_hgnn_claim(
    md: &mut String,
    groups: &BTreeMap<String, Vec<&Experiment>>,
    models: &[&str],
    counts: &[u64],
    mode: Mode,
) -> anyhow::Result<()> {
    let runs_of = |g: &str| -> &[&Experiment] { groups.get(g).map_or(&[], Vec::as_slice) };
    let against: Vec<(&str, Comparison)> = models
        .iter()
        .copied()
        .filter(|m| *m != "fam-hgnn")
        .filter_map(|m| Some((m, compare_runs(runs_of("fam-hgnn"), runs_of(m), counts, mode)?)))
        .collect();
    if against.is_empty() {
        return Ok(());
    }
    let verdicts: Vec<Verdict> = against.iter().map(|(_, c)| c.verdict()).collect();
    let summary = claim_status(&verdicts, "some model is ahead of FAM-HGNN");
    writeln!(
        md,
        "- The paper's claim that FAM-HGNN beats every GNN- and MLP-based agent {summary}."
    )?;
    for (m, c) in &against {
        let name = paper_name(m);
        writeln!(
            md,
            "  - {}: {}.",
            phrase(c.verdict(), "FAM-HGNN", &name),
            c.describe("FAM-HGNN", &name)
        )?;
    }
    Ok(())
}

/// The paper's ablation claim, FAM helping each backbone, for the pairs
/// with runs in `groups`.
fn write_fam_claims(
    md: &mut String,
    groups: &BTreeMap<String, Vec<&Experiment>>,
    counts: &[u64],
    mode: Mode,
) -> anyhow::Result<()> {
    let runs_of = |g: &str| -> &[&Experiment] { groups.get(g).map_or(&[], Vec::as_slice) };
    for (a, b) in FAM_PAIRS {
        if let Some(c) = compare_runs(runs_of(a), runs_of(b), counts, mode) {
            let (na, nb) = (paper_name(a), paper_name(b));
            let verdict = match c.verdict() {
                Verdict::Ahead | Verdict::LikelyAhead => "FAM helps here, as the paper finds",
                Verdict::Behind | Verdict::LikelyBehind => "**FAM hurts here, unlike the paper**",
                Verdict::Unresolved => "**FAM's help is not seen here**: the seeds cannot tell them apart",
                Verdict::TooFewSeeds => "too few seeds to say whether FAM helps",
            };
            writeln!(md, "- {na} against {nb}: {verdict}; {}.", c.describe(&na, &nb))?;
        }
    }
    Ok(())
}

/// A row of the per-seed table: model, seed, the 7-obstacle rates in both
/// modes (`again`: the recheck cells, if any), training success, wall
/// time, the commit that trained it.
fn seed_row(model: &str, e: &Experiment, again: &str) -> String {
    let rows = e.rows_at_seven();
    format!(
        "| {} | {} | {} | {} |{again} {:.0}% | {:.0} s | {} |",
        paper_name(model),
        e.info.seed,
        with_wilson(rows[0].1),
        with_wilson(rows[1].1),
        100.0 * e.metrics.last("success_rate"),
        e.metrics.last("wall_s"),
        e.info.trained_by.as_deref().unwrap_or("-")
    )
}

/// The runs' training wall time summed, in hours.
fn training_hours(experiments: &[Experiment]) -> f64 {
    experiments
        .iter()
        .map(|e| e.metrics.last("wall_s"))
        .filter(|w| w.is_finite())
        .sum::<f64>()
        / 3600.0
}

/// The paper's names of the models with no evaluated run in `groups`.
fn missing_models(groups: &BTreeMap<String, Vec<&Experiment>>) -> Vec<String> {
    MODELS
        .iter()
        .filter(|m| !groups.contains_key(**m))
        .map(|m| paper_name(m))
        .collect()
}

/// `fam-hgnn-s1 at iteration 120[ of 300], ...`: the runs stopped part-way.
fn part_way(in_progress: &[(String, f64)], budget: Option<usize>) -> String {
    let of = budget.map_or(String::new(), |b| format!(" of {b}"));
    let runs: Vec<String> = in_progress
        .iter()
        .map(|(name, reached)| format!("{name} at iteration {reached}{of}"))
        .collect();
    runs.join(", ")
}

/// A success rate with its Wilson 95% interval, where the evaluation has one.
fn with_wilson(e: Option<&Evaluated>) -> String {
    e.map_or("n/a".into(), |e| {
        if e.success_ci[0].is_nan() {
            format!("{:.1}%", 100.0 * e.success)
        } else {
            format!(
                "{:.1}% [{:.1}, {:.1}]",
                100.0 * e.success,
                100.0 * e.success_ci[0],
                100.0 * e.success_ci[1]
            )
        }
    })
}

/// The section of another recipe's runs (`scripts/reproduce.sh --config`,
/// in `dir`): its size-transfer tables, its ranking beside the paper
/// config's (`paper`, by group), its claims and every seed.
fn write_recipe(
    md: &mut String,
    dir: &Path,
    paper: &BTreeMap<String, Vec<&Experiment>>,
    plots: &Path,
    rel: &dyn Fn(&Path) -> String,
) -> anyhow::Result<()> {
    let Loaded {
        experiments,
        unfinished,
        in_progress,
    } = load_experiments(dir)?;
    let dir_name = dir
        .file_name()
        .map_or(String::new(), |n| n.to_string_lossy().into_owned());
    let name = experiments
        .iter()
        .find_map(|e| e.info.recipe.clone())
        .or_else(|| dir_name.strip_prefix("experiments-").map(str::to_string))
        .unwrap_or(dir_name);
    writeln!(
        md,
        "\n## Beyond the paper: the models under `configs/{name}.toml`\n"
    )?;
    if experiments.is_empty() {
        writeln!(md, "No run of it is evaluated yet (`{}`).\n", rel(dir))?;
    }
    let groups = by_group(&experiments);
    let models: Vec<&str> = MODELS
        .iter()
        .copied()
        .filter(|m| groups.contains_key(*m))
        .collect();
    let counts = counts_evaluated(&experiments);
    if let Some(first) = experiments.first() {
        writeln!(
            md,
            "Every run trains `configs/{name}.toml` (its model swapped, its seed set) for {} iterations ({} \
             transitions), and is evaluated as the paper config's runs are: its final checkpoint, {} episodes per \
             obstacle count on the same scenes (evaluation seed 0), both modes. Where the recipe trains on mixed \
             obstacle counts, the MLP, which reads one count, trains at 7. The question: does the paper's ranking \
             survive another recipe? The runs: `{}`.\n",
            first.info.budget,
            crate::report::benchmarks::thousands(first.metrics.last("transitions")),
            first.episodes.unwrap_or(first.info.episodes),
            rel(dir)
        )?;
    }
    let missing = missing_models(&groups);
    if !missing.is_empty() {
        writeln!(
            md,
            "Not trained and evaluated under it yet: {}.\n",
            missing.join(", ")
        )?;
    }
    if !in_progress.is_empty() {
        writeln!(
            md,
            "Stopped part-way, left out: {}; `scripts/reproduce.sh --config configs/{name}.toml` resumes them.\n",
            part_way(&in_progress, None)
        )?;
    }
    if !unfinished.is_empty() {
        writeln!(
            md,
            "Trained, not evaluated yet, left out: {}.\n",
            unfinished.join(", ")
        )?;
    }
    if experiments.is_empty() {
        return Ok(());
    }
    let modes = [Mode::Deterministic, Mode::Sampled];
    let apf = read_transfer(&dir.join("apf.json")).ok();
    write_size_transfer(md, &groups, &models, &counts, &modes, apf.as_ref())?;

    let png = plots.join(format!("training-{name}.png"));
    let series: Vec<(String, Vec<&MetricsTable>)> = models
        .iter()
        .map(|m| (paper_name(m), groups[*m].iter().map(|e| &e.metrics).collect()))
        .collect();
    curves_png(
        &png,
        &format!("{name}: training curves (mean, min-max over seeds)"),
        &series,
    )?;
    writeln!(md, "![training curves under {name}]({})\n", rel(&png))?;

    // The ranking by mean deterministic success at 7 obstacles, beside the paper config's.
    let ranked = |g: &BTreeMap<String, Vec<&Experiment>>| -> Vec<(String, OverSeeds)> {
        let mut r: Vec<(String, OverSeeds)> = MODELS
            .iter()
            .filter_map(|m| {
                let runs = g.get(*m)?;
                Some((paper_name(m), success_of(runs, 7, Mode::Deterministic)?))
            })
            .collect();
        r.sort_by(|a, b| b.1.mean.total_cmp(&a.1.mean));
        r
    };
    let (theirs, ours) = (ranked(paper), ranked(&groups));
    writeln!(md, "### The ranking at 7 obstacles, deterministic\n")?;
    writeln!(
        md,
        "Each config's models by their mean success over seeds (bootstrap 95% interval, IQM). Neighbouring \
         ranks whose intervals overlap are not told apart by these seeds.\n"
    )?;
    writeln!(md, "| rank | `configs/paper.toml` | `configs/{name}.toml` |")?;
    writeln!(md, "|---:|---|---|")?;
    for rank in 0..theirs.len().max(ours.len()) {
        let cell = |r: &[(String, OverSeeds)]| {
            r.get(rank)
                .map_or("-".into(), |(m, c)| format!("{m}: {}", c.percent(false)))
        };
        writeln!(md, "| {} | {} | {} |", rank + 1, cell(&theirs), cell(&ours))?;
    }
    writeln!(md)?;

    writeln!(md, "### The paper's claims under `configs/{name}.toml`\n")?;
    let fewest = MODELS
        .iter()
        .filter_map(|m| groups.get(*m).map(Vec::len))
        .min()
        .unwrap_or(0);
    if fewest < 5 {
        writeln!(
            md,
            "With as few as {fewest} seed{} of a model, a bootstrap interval over seeds resamples so few values \
             that it is narrow by construction: read these verdicts as provisional.\n",
            if fewest == 1 { "" } else { "s" }
        )?;
    }
    for mode in modes {
        writeln!(md, "{}:\n", mode.describe())?;
        write_fam_hgnn_claim(md, &groups, &models, &counts, mode)?;
        write_fam_claims(md, &groups, &counts, mode)?;
        writeln!(md)?;
    }

    writeln!(md, "### Every seed at 7 obstacles under `configs/{name}.toml`\n")?;
    writeln!(
        md,
        "| model | seed | deterministic | sampled | training success (last 100 episodes) | wall time | trained by |"
    )?;
    writeln!(md, "|---|---:|---:|---:|---:|---:|---|")?;
    for m in &models {
        for e in &groups[*m] {
            writeln!(md, "{}", seed_row(m, e, ""))?;
        }
    }
    writeln!(
        md,
        "\nThese {} runs trained for {:.1} hours together.",
        experiments.len(),
        training_hours(&experiments)
    )?;
    Ok(())
}

/// Writes `out` and its plots (into `plots`) from the experiments in `dir`,
/// and after them, for each of `recipes`, the same models trained with
/// another config, as a table of their own.
pub fn write_results(dir: &Path, recipes: &[&Path], out: &Path, plots: &Path) -> anyhow::Result<()> {
    let Loaded {
        experiments,
        unfinished,
        in_progress,
    } = load_experiments(dir)?;
    anyhow::ensure!(!experiments.is_empty(), "no experiment in {}", dir.display());
    std::fs::create_dir_all(plots)?;
    actor::tools::font::register_plot_font()?;
    let report = Report::of(dir, out, plots, &experiments);
    let mut md = String::new();
    report.write_budget(&mut md)?;
    report.write_size_transfer(&mut md)?;
    report.write_every_seed(&mut md)?;
    report.write_training_curves(&mut md)?;
    report.write_fam_ablation(&mut md)?;
    let studies = report.write_studies(&mut md)?;
    report.write_mixed_sizes(&mut md)?;
    report.write_claims(&mut md, &studies)?;
    report.write_left_out(&mut md, &unfinished, &in_progress)?;
    for recipe in recipes {
        write_recipe(&mut md, recipe, &report.groups, plots, &|p| report.rel(p))?;
    }
    report.write_runs(&mut md)?;
    std::fs::write(out, md).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

/// What every section of RESULTS.md about the paper config's runs reads:
/// the runs by group, the obstacle counts and modes they were evaluated at,
/// APF on the same scenes, and where the file and its plots go.
struct Report<'a> {
    dir: &'a Path,
    out: &'a Path,
    plots: &'a Path,
    experiments: &'a [Experiment],
    groups: BTreeMap<String, Vec<&'a Experiment>>,
    /// The paper's models that have runs, in the paper's order.
    models: Vec<&'static str>,
    counts: Vec<u64>,
    modes: Vec<Mode>,
    apf: Option<Transfer>,
    /// Episodes per count as evaluated (a run re-evaluated after training
    /// says so in its evaluation, not in info.json).
    episodes: usize,
    /// Iterations of every run.
    budget: usize,
}

/// A sensitivity study (readout or head sizes): its group prefix, the base
/// FAM-HGNN runs of its seeds and its variants' groups, for the claims.
struct Study<'a> {
    prefix: &'static str,
    base: Vec<&'a Experiment>,
    variants: Vec<&'a String>,
}

impl<'a> Report<'a> {
    fn of(dir: &'a Path, out: &'a Path, plots: &'a Path, experiments: &'a [Experiment]) -> Self {
        let groups = by_group(experiments);
        let models = MODELS
            .iter()
            .copied()
            .filter(|m| groups.contains_key(*m))
            .collect();
        let modes = if experiments.iter().any(|e| e.sampled.is_some()) {
            vec![Mode::Deterministic, Mode::Sampled]
        } else {
            vec![Mode::Deterministic]
        };
        Self {
            dir,
            out,
            plots,
            experiments,
            counts: counts_evaluated(experiments),
            models,
            modes,
            apf: read_transfer(&dir.join("apf.json")).ok(),
            episodes: experiments[0].episodes.unwrap_or(experiments[0].info.episodes),
            budget: experiments[0].info.budget,
            groups,
        }
    }

    /// `p` as a link from the written file.
    fn rel(&self, p: &Path) -> String {
        let base = self.out.parent().unwrap_or(Path::new("."));
        p.strip_prefix(base).unwrap_or(p).display().to_string()
    }

    fn runs_of(&self, group: &str) -> &[&'a Experiment] {
        self.groups.get(group).map_or(&[], Vec::as_slice)
    }

    fn success(&self, group: &str, n: u64, mode: Mode) -> Option<OverSeeds> {
        success_of(self.runs_of(group), n, mode)
    }

    fn quick(&self) -> bool {
        self.experiments[0].info.quick == 1
    }

    /// The title, the machine and the budget every run trained for.
    fn write_budget(&self, md: &mut String) -> anyhow::Result<()> {
        let (budget, experiments) = (self.budget, self.experiments);
        writeln!(md, "# Results: the paper's experiments, rerun here\n")?;
        writeln!(
            md,
            "Produced by `scripts/reproduce.sh{}` and `learner results`; every figure below is read from the runs' \
             `metrics.csv` and evaluations in `{}`. Machine: {}.\n",
            if self.quick() { " --quick" } else { "" },
            self.rel(self.dir),
            // The machine the runs were trained on, which reproduce.sh records.
            std::fs::read_to_string(self.dir.join("machine.txt"))
                .map(|m| m.trim().to_string())
                .unwrap_or_else(|_| crate::report::benchmarks::machine())
        )?;
        if self.quick() {
            writeln!(md, "**A quick run**: a couple of short iterations and 10 evaluation episodes, to check the pipeline. Its figures say nothing about the methods.\n")?;
        }
        writeln!(
            md,
            "**Budget.** Every run trains `configs/paper.toml` (its model swapped, its seed set) for the same {budget} \
             iterations ({} transitions){}. Evaluation: each run's final checkpoint, {} episodes per obstacle count \
             {}, evaluation seed 0 (the same scenes for every model, none of them seen in training or validation). \
             Rerunning `scripts/reproduce.sh --budget N` \
             with a larger N resumes every run where it stopped.\n",
            crate::report::benchmarks::thousands(experiments[0].metrics.last("transitions")),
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
            self.episodes,
            if self.modes.contains(&Mode::Sampled) {
                "with the deterministic policy (the Gaussian's mean) and again with sampled actions"
            } else {
                "with the deterministic policy (the Gaussian's mean)"
            }
        )?;
        Ok(())
    }

    /// Table 6: success at each count, then the mean episodic return.
    fn write_size_transfer(&self, md: &mut String) -> anyhow::Result<()> {
        let counts = &self.counts;
        writeln!(md, "## Size transfer (the paper's Table 6)\n")?;
        writeln!(
            md,
            "Success rate of each model trained at 7 obstacles and run unchanged at other counts: the mean over \
             seeds, in brackets its bootstrap 95% interval over seeds, then the interquartile mean (IQM; the mean of \
             the middle half of the seeds). The MLP takes 7 obstacles only. Bold: the best mean per column. Every \
             seed is listed below the tables.\n"
        )?;
        let missing = missing_models(&self.groups);
        if !missing.is_empty() {
            writeln!(
                md,
                "Of the paper's nine methods, not trained at this budget yet: {}.\n",
                missing.join(", ")
            )?;
        }
        write_size_transfer(
            md,
            &self.groups,
            &self.models,
            counts,
            &self.modes,
            self.apf.as_ref(),
        )?;
        writeln!(
            md,
            "Mean episodic return of the deterministic policy (mean over seeds), the paper's second figure of Table 6:\n"
        )?;
        let mean_return = |g: &str, n: u64| -> Option<f64> {
            let r: Vec<f64> = evaluations_of(self.runs_of(g), n, Mode::Deterministic)
                .iter()
                .map(|e| e.mean_return)
                .collect();
            (!r.is_empty()).then(|| mean(&r))
        };
        write!(md, "| model |")?;
        for n in counts {
            write!(md, " {n} |")?;
        }
        writeln!(md)?;
        writeln!(md, "|---|{}", "---:|".repeat(counts.len()))?;
        for m in &self.models {
            write!(md, "| {} |", paper_name(m))?;
            for &n in counts {
                write!(
                    md,
                    " {} |",
                    mean_return(m, n).map_or("n/a".into(), |r| format!("{r:.1}"))
                )?;
            }
            writeln!(md)?;
        }
        if let Some(a) = &self.apf {
            write!(md, "| APF (no learning) |")?;
            for &n in counts {
                write!(
                    md,
                    " {} |",
                    a.get(&n)
                        .map_or("n/a".into(), |e| format!("{:.1}", e.mean_return))
                )?;
            }
            writeln!(md)?;
        }
        writeln!(md)?;
        Ok(())
    }

    /// Every seed at 7 obstacles, unpicked, with its recheck on other scenes
    /// and the command that rechecks it; then how APF's episodes end.
    fn write_every_seed(&self, md: &mut String) -> anyhow::Result<()> {
        let (episodes, models, groups) = (self.episodes, &self.models, &self.groups);
        writeln!(md, "### Every seed at 7 obstacles\n")?;
        writeln!(
            md,
            "Each run's final checkpoint (none picked), {episodes} episodes, with the Wilson 95% interval of its success \
             rate.\n"
        )?;
        let rechecked = self
            .experiments
            .iter()
            .any(|e| e.recheck.iter().any(Option::is_some));
        if rechecked {
            writeln!(
                md,
                "| model | seed | deterministic | sampled | on other scenes (seed 1): deterministic / sampled | training \
                 success (last 100 episodes) | wall time | trained by |"
            )?;
            writeln!(md, "|---|---:|---:|---:|---:|---:|---:|---|")?;
        } else {
            writeln!(
                md,
                "| model | seed | deterministic | sampled | training success (last 100 episodes) | wall time | trained by |"
            )?;
            writeln!(md, "|---|---:|---:|---:|---:|---:|---|")?;
        }
        let mut tally = RecheckTally::default();
        for m in models {
            for e in &groups[*m] {
                let rows = e.rows_at_seven();
                let mut again = String::new();
                if rechecked {
                    let cells: Vec<String> = rows
                        .iter()
                        .map(|&(mode, row, re)| {
                            let Some(re) = re else { return "-".into() };
                            let verdict = row.and_then(|row| recheck_verdict(row, re));
                            let name = format!("{} seed {} ({mode})", paper_name(m), e.info.seed);
                            match verdict.map(|v| tally.add(name, v)) {
                                Some(false) => format!("{:.1}% (outside)", 100.0 * re.success),
                                _ => format!("{:.1}%", 100.0 * re.success),
                            }
                        })
                        .collect();
                    again = format!(" {} |", cells.join(" / "));
                }
                writeln!(md, "{}", seed_row(m, e, &again))?;
            }
        }
        writeln!(md)?;
        if tally.checked > 0 {
            self.write_recheck_tally(md, &tally)?;
        }
        writeln!(
            md,
            "To check a row on scenes it was not measured on: `actor eval --policy {dir}/<run>/final.safetensors \
             --obstacles 7 --episodes {episodes} --seed 1` (and `--mode sample` for the sampled column; the checkpoint \
             carries its config); `scripts/reproduce.sh` writes it as the run's `recheck.json` and \
             `recheck-sample.json`, the column \"on other scenes\" above. Evaluation seed 1 plays other scenes than \
             seed 0, which gave the rows, and none that training (its own seed stream) or validation (scene seed \
             1000) played. Two independent evaluations of {episodes} episodes \
             land more than one 95% interval's half-width apart about one time in six, so a few rows of a table \
             this size are expected outside.\n",
            dir = self.dir.display()
        )?;
        if let Ok(text) = std::fs::read_to_string(self.dir.join("apf.json")) {
            write_apf_outcomes(md, &serde_json::from_str(&text)?)?;
        }
        Ok(())
    }

    /// How many rows the rechecks on other scenes confirm, the models' and
    /// then the studies' runs.
    fn write_recheck_tally(&self, md: &mut String, t: &RecheckTally) -> anyhow::Result<()> {
        write!(
            md,
            "On other scenes (evaluation seed 1, {} episodes each), {} of {} rows fall inside their \
             row's 95% interval",
            self.episodes,
            t.checked - t.outside.len(),
            t.checked
        )?;
        if !t.outside.is_empty() {
            write!(md, " (outside: {})", t.outside.join(", "))?;
        }
        write!(
            md,
            ". A two-proportion z-test at the 5% level, which finds a difference one time in twenty by chance, \
             finds one in {} of {}",
            t.differing.len(),
            t.checked
        )?;
        match t.differing.is_empty() {
            true => write!(md, ".")?,
            false => write!(md, ": {}.", t.differing.join(", "))?,
        }
        // The studies' runs (readout, head sizes, mixed sizes), rechecked alike.
        let mut studies = RecheckTally::default();
        for e in self
            .experiments
            .iter()
            .filter(|e| !self.models.contains(&e.group().as_str()))
        {
            for (mode, row, re) in e.rows_at_seven() {
                if let Some(verdict) = row.zip(re).and_then(|(row, re)| recheck_verdict(row, re)) {
                    studies.add(format!("{} ({mode})", e.info.name), verdict);
                }
            }
        }
        if studies.checked > 0 {
            write!(
                md,
                " The studies' runs below, rechecked alike: {} of {} inside, a difference in {}",
                studies.checked - studies.outside.len(),
                studies.checked,
                studies.differing.len()
            )?;
            match studies.differing.is_empty() {
                true => write!(md, ".")?,
                false => write!(md, " ({}).", studies.differing.join(", "))?,
            }
        }
        writeln!(md, "\n")?;
        Ok(())
    }

    /// Fig. 9: every model's training curves and its last figures.
    fn write_training_curves(&self, md: &mut String) -> anyhow::Result<()> {
        let groups = &self.groups;
        let training_png = self.plots.join("training.png");
        let series: Vec<(String, Vec<&MetricsTable>)> = self
            .models
            .iter()
            .map(|m| (paper_name(m), groups[*m].iter().map(|e| &e.metrics).collect()))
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
        writeln!(md, "![training curves]({})\n", self.rel(&training_png))?;
        writeln!(
            md,
            "| model | seeds | return (last 100 episodes) | success (last 100) | wall time per run |"
        )?;
        writeln!(md, "|---|---:|---:|---:|---:|")?;
        for m in &self.models {
            let g = &groups[*m];
            let last = |column: &str| mean(&g.iter().map(|e| e.metrics.last(column)).collect::<Vec<_>>());
            writeln!(
                md,
                "| {} | {} | {:.1} | {:.0}% | {:.0} s |",
                paper_name(m),
                g.len(),
                last("mean_return"),
                100.0 * last("success_rate"),
                last("wall_s"),
            )?;
        }
        writeln!(md)?;
        Ok(())
    }

    /// Fig. 10: each backbone with FAM against it without.
    fn write_fam_ablation(&self, md: &mut String) -> anyhow::Result<()> {
        let groups = &self.groups;
        let pairs: Vec<(&str, &str)> = FAM_PAIRS
            .into_iter()
            .filter(|(a, b)| groups.contains_key(*a) && groups.contains_key(*b))
            .collect();
        if pairs.is_empty() {
            return Ok(());
        }
        let at7 = |g: &str, mode: Mode| {
            self.success(g, 7, mode)
                .map_or("n/a".into(), |c| c.percent(false))
        };
        let ablation_png = self.plots.join("ablation.png");
        let series: Vec<(String, Vec<&MetricsTable>)> = pairs
            .iter()
            .flat_map(|(a, b)| [*a, *b])
            .map(|m| (paper_name(m), groups[m].iter().map(|e| &e.metrics).collect()))
            .collect();
        curves_png(&ablation_png, "FAM against no FAM", &series)?;
        writeln!(md, "## The FAM ablation (the paper's Fig. 10)\n")?;
        writeln!(md, "![FAM ablation]({})\n", self.rel(&ablation_png))?;
        writeln!(
            md,
            "| pair | with FAM: success at 7, deterministic | without FAM | with FAM, sampled | without FAM, sampled | training return, with / without |"
        )?;
        writeln!(md, "|---|---:|---:|---:|---:|---:|")?;
        for (a, b) in &pairs {
            let tr = |g: &str| {
                mean(
                    &groups[g]
                        .iter()
                        .map(|e| e.metrics.last("mean_return"))
                        .collect::<Vec<_>>(),
                )
            };
            writeln!(
                md,
                "| {} / {} | {} | {} | {} | {} | {:.1} / {:.1} |",
                paper_name(a),
                paper_name(b),
                at7(a, Mode::Deterministic),
                at7(b, Mode::Deterministic),
                at7(a, Mode::Sampled),
                at7(b, Mode::Sampled),
                tr(a),
                tr(b)
            )?;
        }
        writeln!(md)?;
        Ok(())
    }

    /// Figs. 13 and 12: the sensitivity studies, beside the base FAM-HGNN;
    /// returns each study's runs for the claims.
    fn write_studies<'s>(&'s self, md: &mut String) -> anyhow::Result<Vec<Study<'s>>> {
        let groups = &self.groups;
        let mut studies = Vec::new();
        for (title, prefix, png, what) in [
            (
                "The readout (the paper's Fig. 13)",
                "readout ",
                "readout.png",
                "readout",
            ),
            (
                "The embedding size of the heads (the paper's Fig. 12)",
                "heads ",
                "embedding.png",
                "head sizes",
            ),
        ] {
            let variants: Vec<&'s String> = self.groups.keys().filter(|k| k.starts_with(prefix)).collect();
            if variants.is_empty() || !groups.contains_key("fam-hgnn") {
                continue;
            }
            // The base FAM-HGNN runs of the seeds the variants were trained with.
            let variant_seeds: Vec<u64> = variants
                .iter()
                .flat_map(|v| groups[*v].iter().map(|e| e.info.seed))
                .collect();
            let base: Vec<&'s Experiment> = groups["fam-hgnn"]
                .iter()
                .copied()
                .filter(|e| variant_seeds.contains(&e.info.seed))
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
            let path = self.plots.join(png);
            curves_png(&path, &format!("FAM-HGNN, {what}"), &series)?;
            writeln!(md, "## {title}\n")?;
            writeln!(
                md,
                "FAM-HGNN, every other setting the paper's; the base row is FAM-HGNN's runs of the variants' seeds.\n"
            )?;
            writeln!(md, "![{what}]({})\n", self.rel(&path))?;
            writeln!(
                md,
                "| {what} | seeds | training return (last 100) | success at 7 obstacles, deterministic | sampled |"
            )?;
            writeln!(md, "|---|---:|---:|---:|---:|")?;
            let rows = std::iter::once((base_label.to_string(), base.clone()))
                .chain(variants.iter().map(|v| (v.to_string(), groups[*v].clone())));
            for (label, runs) in rows {
                let at = |mode: Mode| {
                    let v: Vec<f64> = runs
                        .iter()
                        .filter_map(|e| match mode {
                            Mode::Deterministic => Some(&e.deterministic),
                            Mode::Sampled => e.sampled.as_ref(),
                        })
                        .filter_map(|t| t.get(&7).map(|e| e.success))
                        .collect();
                    OverSeeds::of(&v).map_or("n/a".into(), |c| c.percent(false))
                };
                writeln!(
                    md,
                    "| {label} | {} | {:.1} | {} | {} |",
                    runs.len(),
                    mean(
                        &runs
                            .iter()
                            .map(|e| e.metrics.last("mean_return"))
                            .collect::<Vec<_>>()
                    ),
                    at(Mode::Deterministic),
                    at(Mode::Sampled),
                )?;
            }
            writeln!(md)?;
            studies.push(Study {
                prefix,
                base,
                variants,
            });
        }
        Ok(studies)
    }

    /// Beyond the paper: training on mixed obstacle counts, against
    /// FAM-HGNN trained at 7.
    fn write_mixed_sizes(&self, md: &mut String) -> anyhow::Result<()> {
        let (groups, counts) = (&self.groups, &self.counts);
        let mixed: Vec<&String> = groups.keys().filter(|k| k.contains(" mixed ")).collect();
        if mixed.is_empty() || !groups.contains_key("fam-hgnn") {
            return Ok(());
        }
        writeln!(md, "## Beyond the paper: mixed-size training\n")?;
        writeln!(
            md,
            "The obstacle count of each training episode drawn from a range (minibatches batched per count), \
             against the model trained at 7 obstacles only; deterministic success at each count over seeds.\n"
        )?;
        write!(md, "| trained on | seeds |")?;
        for n in counts {
            write!(md, " {n} |")?;
        }
        writeln!(md)?;
        writeln!(md, "|---|---:|{}", "---:|".repeat(counts.len()))?;
        for g in std::iter::once(&"fam-hgnn".to_string()).chain(mixed.iter().copied()) {
            write!(
                md,
                "| {} | {} |",
                if g == "fam-hgnn" {
                    "FAM-HGNN, 7 obstacles".to_string()
                } else {
                    g.replacen("fam-hgnn", "FAM-HGNN", 1)
                },
                self.runs_of(g).len()
            )?;
            for &n in counts {
                let c = self.success(g, n, Mode::Deterministic);
                write!(md, " {} |", c.map_or("n/a".into(), |c| c.percent(false)))?;
            }
            writeln!(md)?;
        }
        writeln!(md)?;
        Ok(())
    }

    /// The paper's claims, each tested on the figures above, in each mode.
    fn write_claims(&self, md: &mut String, studies: &[Study]) -> anyhow::Result<()> {
        writeln!(md, "## Against the paper's claims\n")?;
        writeln!(
            md,
            "A method is said to beat another only where the bootstrap 95% intervals of their mean success at 7 \
             obstacles separate, or where the probability of improvement (the chance that a seed of one beats a seed \
             of the other, averaged over the obstacle counts both were evaluated at; Agarwal et al. 2021) has a 95% \
             interval above one half. Otherwise these seeds cannot tell the two apart, and the report says so.\n"
        )?;
        for &mode in &self.modes {
            writeln!(md, "### {}\n", mode.describe())?;
            // The paper: FAM-HGNN ahead of every other agent.
            write_fam_hgnn_claim(md, &self.groups, &self.models, &self.counts, mode)?;
            self.write_apf_claim(md, mode)?;
            // The paper: FAM helps every backbone.
            write_fam_claims(md, &self.groups, &self.counts, mode)?;
            for study in studies {
                self.write_study_claim(md, study, mode)?;
            }
            writeln!(md)?;
        }
        writeln!(
            md,
            "- With {} evaluation episodes a single run's success rate has a Wilson interval of up to ±{:.0} points \
             (the per-seed table gives each); the intervals over seeds above are wider, as seeds differ more than \
             evaluations do.",
            self.episodes,
            100.0 * 1.96 * (0.25 / self.episodes.max(1) as f64).sqrt()
        )?;
        if self.budget < 300 {
            writeln!(
                md,
                "- All of this at {} of the paper's 300 iterations: differences this early may not survive full \
                 training.",
                self.budget
            )?;
        }
        Ok(())
    }

    /// The paper: FAM-HGNN ahead of APF too. APF has no seeds: its one
    /// evaluation's Wilson interval stands against the interval over seeds.
    fn write_apf_claim(&self, md: &mut String, mode: Mode) -> anyhow::Result<()> {
        let (Some(fam), Some(apf7)) = (
            self.success("fam-hgnn", 7, mode),
            self.apf.as_ref().and_then(|a| a.get(&7)),
        ) else {
            return Ok(());
        };
        let apf_text = format!(
            "APF's {:.0}% [{:.0}, {:.0}]",
            100.0 * apf7.success,
            100.0 * apf7.success_ci[0],
            100.0 * apf7.success_ci[1]
        );
        let verdict = if fam.seeds < 2 {
            "one seed of FAM-HGNN: no claim either way"
        } else if fam.ci.0 > apf7.success_ci[1] {
            "FAM-HGNN is ahead of APF, as the paper finds"
        } else if fam.ci.1 < apf7.success_ci[0] {
            "**FAM-HGNN is behind APF, unlike the paper**"
        } else {
            "these seeds cannot tell FAM-HGNN and APF apart"
        };
        writeln!(
            md,
            "- FAM-HGNN against APF at 7 obstacles: {verdict}; {} against {apf_text}.",
            fam.percent(false)
        )?;
        Ok(())
    }

    /// A sensitivity study's claim: each variant against the base FAM-HGNN
    /// runs of the same seeds.
    fn write_study_claim(&self, md: &mut String, study: &Study, mode: Mode) -> anyhow::Result<()> {
        let name = |group: &str| match group.strip_prefix("readout ") {
            Some(r) => format!("the {r} readout"),
            None => group.to_string(),
        };
        let readout = study.prefix == "readout ";
        let (base_name, claim, tested) = if readout {
            (
                "Eq. 19's readout",
                "that every other readout does worse than Eq. 19's (Fig. 13)",
                "another readout is ahead of Eq. 19's",
            )
        } else {
            (
                "heads [64]",
                "that FAM-HGNN does best with heads no wider than its 40-wide readout, so wider heads \
                 ([128], [64, 64]) do worse than [64] (Fig. 12)",
                "a wider head size is ahead of [64]",
            )
        };
        let against: Vec<(&String, Comparison)> = study
            .variants
            .iter()
            .filter_map(|v| {
                Some((
                    *v,
                    compare_runs(&study.base, self.runs_of(v), &self.counts, mode)?,
                ))
            })
            .collect();
        // The head-size claim is about the heads wider than [64] only.
        let wider = |v: &str| {
            self.runs_of(v)
                .first()
                .is_some_and(|e| e.info.head_sizes.iter().sum::<usize>() > 64)
        };
        let verdicts: Vec<Verdict> = against
            .iter()
            .filter(|(v, _)| readout || wider(v))
            .map(|(_, c)| c.verdict())
            .collect();
        if verdicts.is_empty() {
            return Ok(());
        }
        writeln!(
            md,
            "- The paper's claim {claim} {}.",
            claim_status(&verdicts, tested)
        )?;
        for (v, c) in &against {
            writeln!(
                md,
                "  - {}: {}.",
                phrase(c.verdict(), base_name, &name(v)),
                c.describe(base_name, &name(v))
            )?;
        }
        Ok(())
    }

    /// The runs the tables above leave out: trained but not evaluated, or
    /// stopped part-way.
    fn write_left_out(
        &self,
        md: &mut String,
        unfinished: &[String],
        in_progress: &[(String, f64)],
    ) -> anyhow::Result<()> {
        if !unfinished.is_empty() {
            writeln!(
                md,
                "- Not evaluated yet, left out above: {}.",
                unfinished.join(", ")
            )?;
        }
        if !in_progress.is_empty() {
            writeln!(
                md,
                "- Stopped part-way, left out above: {}. `scripts/reproduce.sh` resumes each from the state in its \
                 `unfinished/` folder.",
                part_way(in_progress, Some(self.budget))
            )?;
        }
        Ok(())
    }

    /// Every run's wall time, and the study's.
    fn write_runs(&self, md: &mut String) -> anyhow::Result<()> {
        writeln!(md, "\n## Runs\n")?;
        writeln!(
            md,
            "Wall time of each run's training (`wall_s` of its last row: summed over the sessions of a resumed run, \
             its waits between them left out). Runs that went in parallel, one per core, include the contention of their neighbours. All \
             {} runs together trained for {:.1} hours.\n",
            self.experiments.len(),
            training_hours(self.experiments)
        )?;
        writeln!(md, "| run | iterations | transitions | wall time |")?;
        writeln!(md, "|---|---:|---:|---:|")?;
        for e in self.experiments {
            writeln!(
                md,
                "| {} | {:.0} | {} | {:.0} s |",
                e.info.name,
                e.metrics.last("iteration"),
                crate::report::benchmarks::thousands(e.metrics.last("transitions")),
                e.metrics.last("wall_s")
            )?;
        }
        Ok(())
    }
}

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

/// Return and success against transitions, one coloured mean line and
/// min-max band per series.
pub(crate) fn curves_png(
    out: &Path,
    title: &str,
    series: &[(String, Vec<&MetricsTable>)],
) -> anyhow::Result<()> {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes one experiment as `scripts/reproduce.sh` leaves it: success
    /// `at[k]` at obstacle count `counts[k]`, deterministic and sampled.
    fn experiment(dir: &Path, model: &str, seed: u64, counts: &[u64], at: &[f64]) {
        let name = format!("{model}-s{seed}");
        let run = dir.join(&name);
        std::fs::create_dir_all(&run).unwrap();
        let mut info = serde_json::json!({
            "name": name, "model": model, "seed": seed, "readout": "eq19", "head_sizes": [64],
            "mixed_obstacles": [], "budget": 300, "episodes": 500, "quick": 0
        });
        // The MLP run stands for one from before reproduce.sh recorded its commit.
        if model != "mlp" {
            info["trained_by"] = format!("c0ffee{seed}").into();
        }
        std::fs::write(run.join("info.json"), info.to_string()).unwrap();
        std::fs::write(
            run.join("metrics.csv"),
            "iteration,transitions,mean_return,success_rate,wall_s\n1,81920,1.0,0.1,10\n2,163840,2.0,0.5,20\n",
        )
        .unwrap();
        let rows: Vec<serde_json::Value> = counts
            .iter()
            .zip(at)
            .map(|(&n, &s)| {
                serde_json::json!({
                    "obstacles": n, "episodes": 500, "success_rate": s, "mean_return": 10.0 * s,
                    "success_ci": [s - 0.04, s + 0.04]
                })
            })
            .collect();
        for file in ["transfer.json", "transfer-sample.json"] {
            let v = serde_json::json!({ "mode": "mean", "rows": rows });
            std::fs::write(run.join(file), v.to_string()).unwrap();
        }
    }

    fn report(dir: &Path) -> String {
        let out = dir.join("RESULTS.md");
        write_results(dir, &[], &out, &dir.join("plots")).unwrap();
        std::fs::read_to_string(out).unwrap()
    }

    fn study(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("results-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let counts = [3, 7];
        for (seed, s) in [0.90, 0.92, 0.88, 0.95, 0.91].into_iter().enumerate() {
            experiment(&dir, "fam-hgnn", seed as u64, &counts, &[s, s]);
        }
        for (seed, s) in [0.30, 0.42, 0.35, 0.38, 0.33].into_iter().enumerate() {
            experiment(&dir, "hgnn", seed as u64, &counts, &[s, s]);
        }
        // Interleaved with FAM-HGNN's seeds.
        for (seed, s) in [0.89, 0.93, 0.87, 0.96, 0.90].into_iter().enumerate() {
            experiment(&dir, "rgcn", seed as u64, &counts, &[s, s]);
        }
        experiment(&dir, "mlp", 0, &[7], &[0.99]);
        let apf = serde_json::json!({"mode": "mean", "policy": "apf", "rows": [
            {"obstacles": 3, "episodes": 500, "success_rate": 0.9, "mean_return": 9.0, "success_ci": [0.87, 0.92]},
            {"obstacles": 7, "episodes": 500, "success_rate": 0.5, "mean_return": 5.0, "success_ci": [0.46, 0.54]}
        ]});
        std::fs::write(dir.join("apf.json"), apf.to_string()).unwrap();
        dir
    }

    #[test]
    fn another_recipes_runs_are_ranked_beside_the_papers_config() {
        let dir = study("recipe");
        let recipe = dir.join("recipe").join("experiments-reliable");
        // Under the recipe RGCN is ahead of FAM-HGNN, intervals apart, and
        // HGNN is still training.
        for (seed, s) in [0.95, 0.96, 0.94].into_iter().enumerate() {
            experiment(&recipe, "fam-hgnn", seed as u64, &[3, 7], &[s, s]);
        }
        for (seed, s) in [0.99, 0.995, 0.985].into_iter().enumerate() {
            experiment(&recipe, "rgcn", seed as u64, &[3, 7], &[s, s]);
        }
        let saved = recipe.join("hgnn-s0").join("unfinished");
        std::fs::create_dir_all(&saved).unwrap();
        std::fs::write(
            saved.join("metrics.csv"),
            "iteration,success_rate\n1,0.1\n2,0.2\n",
        )
        .unwrap();
        let out = dir.join("RESULTS.md");
        write_results(&dir, &[&recipe], &out, &dir.join("plots")).unwrap();
        let md = std::fs::read_to_string(out).unwrap();
        let section = &md[md
            .find("## Beyond the paper: the models under `configs/reliable.toml`")
            .expect("no recipe section")..];
        assert!(
            section.contains("| 1 | MLP: 99% | RGCN: 99% [98, 100], IQM 99% |"),
            "{section}"
        );
        assert!(
            section.contains("| 2 | FAM-HGNN: 91% [89, 93], IQM 91% | FAM-HGNN: 95% [94, 96], IQM 95% |"),
            "{section}"
        );
        assert!(
            section.contains("FAM-HGNN beats every GNN- and MLP-based agent **does not hold here**"),
            "{section}"
        );
        assert!(
            section.contains("**FAM-HGNN is behind RGCN** (the intervals separate)"),
            "{section}"
        );
        assert!(
            section.contains("Stopped part-way, left out: hgnn-s0 at iteration 2"),
            "{section}"
        );
        assert!(
            section.contains("Not trained and evaluated under it yet: HGNN, FAM-RGCN"),
            "{section}"
        );
        assert!(
            section.contains("| RGCN | 1 | 99.5% [95.5, 103.5] | 99.5% [95.5, 103.5] |"),
            "{section}"
        );
        assert!(dir.join("plots").join("training-reliable.png").exists());
        // The paper config's own claims stay above it, untouched.
        let before = &md[..md.find("## Beyond the paper: the models under").unwrap()];
        assert!(before.contains("| RGCN | 5 |"), "{before}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_claim_is_made_only_where_the_seeds_support_it() {
        let dir = study("unsettled");
        let md = report(&dir);
        for needle in [
            "| FAM-HGNN | 5 |",
            "| HGNN | 5 |",
            "| MLP | 1 |",
            "IQM",
            "FAM-HGNN is ahead of HGNN (the intervals separate)",
            "these seeds cannot tell FAM-HGNN and RGCN apart",
            "fewer than two seeds of FAM-HGNN or MLP: no claim either way",
            "beats every GNN- and MLP-based agent is not settled by these seeds",
            "FAM-HGNN against HGNN: FAM helps here, as the paper finds",
            "P(FAM-HGNN > HGNN) = 1.00 [1.00, 1.00] over 2 obstacle counts",
            "### sampled actions",
            "| FAM-HGNN | 3 | 95.0% [91.0, 99.0] |",
            "FAM-HGNN against APF at 7 obstacles: FAM-HGNN is ahead of APF, as the paper finds",
            "| APF (no learning) | - |",
            "| 20 s | c0ffee3 |",
        ] {
            assert!(md.contains(needle), "no `{needle}` in:\n{md}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_recheck_on_other_scenes_is_shown_against_its_rows_interval() {
        let dir = study("recheck");
        let run = dir.join("fam-hgnn-s0");
        // The row is 90% [86, 94] in both modes: 91% lies inside, 80% outside.
        for (file, s) in [("recheck.json", 0.91), ("recheck-sample.json", 0.80)] {
            let v = serde_json::json!({"mode": "mean", "seed": 1, "rows": [
                {"obstacles": 7, "episodes": 500, "success_rate": s, "mean_return": 1.0, "success_ci": [s - 0.03, s + 0.03]}
            ]});
            std::fs::write(run.join(file), v.to_string()).unwrap();
        }
        let md = report(&dir);
        for needle in [
            "on other scenes (seed 1): deterministic / sampled",
            "| 91.0% / 80.0% (outside) |",
            "1 of 2 rows fall inside their row's 95% interval (outside: FAM-HGNN seed 0 (sampled)). A two-proportion z-test",
            "finds one in 1 of 2: FAM-HGNN seed 0 (sampled).",
            "| FAM-HGNN | 1 | 92.0% [88.0, 96.0] | 92.0% [88.0, 96.0] | - / - |",
        ] {
            assert!(md.contains(needle), "no `{needle}` in:\n{md}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_model_ahead_of_fam_hgnn_is_said_to_break_the_claim() {
        let dir = study("broken");
        for (seed, s) in [0.97, 0.99, 0.98].into_iter().enumerate() {
            experiment(&dir, "gcn", seed as u64, &[3, 7], &[s, s]);
        }
        let md = report(&dir);
        for needle in [
            "**does not hold here**: some model is ahead of FAM-HGNN",
            "**FAM-HGNN is behind GCN** (the intervals separate)",
        ] {
            assert!(md.contains(needle), "no `{needle}` in:\n{md}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A study's run: an experiment of FAM-HGNN under its own name, with
    /// `key` (readout or head_sizes) set to `value` in its info.json.
    fn variant(dir: &Path, name: &str, seed: u64, key: &str, value: serde_json::Value, at: f64) {
        experiment(dir, name, seed, &[3, 7], &[at, at]);
        let info = dir.join(format!("{name}-s{seed}/info.json"));
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
        v["model"] = "fam-hgnn".into();
        v[key] = value;
        std::fs::write(info, v.to_string()).unwrap();
    }

    #[test]
    fn the_studies_claims_are_tested_against_the_base_runs_of_their_seeds() {
        let dir = study("studies");
        // FAM-HGNN's seeds 0-2 are at 88-92%; seeds 3 and 4 (95%, 91%) are no base.
        for (seed, s) in [0.10, 0.05, 0.12].into_iter().enumerate() {
            variant(
                &dir,
                "fam-hgnn-readout-mean",
                seed as u64,
                "readout",
                "mean".into(),
                s,
            );
        }
        for (seed, s) in [0.89, 0.93, 0.87].into_iter().enumerate() {
            variant(
                &dir,
                "fam-hgnn-readout-robot-target",
                seed as u64,
                "readout",
                "robot-target".into(),
                s,
            );
        }
        for (seed, s) in [0.97, 0.98, 0.99].into_iter().enumerate() {
            variant(
                &dir,
                "fam-hgnn-heads-128",
                seed as u64,
                "head_sizes",
                serde_json::json!([128]),
                s,
            );
        }
        let md = report(&dir);
        for needle in [
            "## The readout (the paper's Fig. 13)",
            "## The embedding size of the heads (the paper's Fig. 12)",
            "The paper's claim that every other readout does worse than Eq. 19's (Fig. 13) is not settled by these seeds.",
            "  - Eq. 19's readout is ahead of the mean readout (the intervals separate)",
            "  - these seeds cannot tell Eq. 19's readout and the robot-target readout apart",
            "do worse than [64] (Fig. 12) **does not hold here**: a wider head size is ahead of [64].",
            "  - **heads [64] is behind heads [128]** (the intervals separate)",
        ] {
            assert!(md.contains(needle), "no `{needle}` in:\n{md}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_stopped_part_way_is_named_with_its_iteration_and_left_out() {
        let dir = study("in-progress");
        let saved = dir.join("gat-s0/unfinished");
        std::fs::create_dir_all(&saved).unwrap();
        std::fs::write(
            saved.join("metrics.csv"),
            "iteration,transitions,success_rate\n1,81920,0.1\n2,163840,0.2\n3,245760,0.3\n",
        )
        .unwrap();
        let md = report(&dir);
        assert!(
            md.contains("Stopped part-way, left out above: gat-s0 at iteration 3 of 300."),
            "{md}"
        );
        assert!(!md.contains("| GAT |"), "{md}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
