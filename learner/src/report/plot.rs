//! `learner plot`: training curves of one or more runs (mean and spread over
//! seeds), as the paper's Figs. 8-10 draw them.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use plotters::prelude::*;

use crate::train::metrics::MetricsTable;

/// The colours of the plots' series, in order (matplotlib's first eight).
pub(crate) const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Mean, min and max across runs at each iteration all of them reached.
pub(crate) struct Band {
    pub(crate) x: Vec<f64>,
    pub(crate) mean: Vec<f64>,
    pub(crate) lo: Vec<f64>,
    pub(crate) hi: Vec<f64>,
}

/// The `column` of every run against its transitions, as a [`Band`].
pub(crate) fn band(tables: &[&MetricsTable], column: &str) -> anyhow::Result<Band> {
    let xs: Vec<Vec<f64>> = tables
        .iter()
        .map(|t| t.column("transitions"))
        .collect::<anyhow::Result<_>>()?;
    let ys: Vec<Vec<f64>> = tables
        .iter()
        .map(|t| t.column(column))
        .collect::<anyhow::Result<_>>()?;
    let n = xs.iter().map(Vec::len).min().unwrap_or(0);
    let mut b = Band {
        x: vec![],
        mean: vec![],
        lo: vec![],
        hi: vec![],
    };
    for i in 0..n {
        let v: Vec<f64> = ys.iter().map(|y| y[i]).filter(|v| v.is_finite()).collect();
        if v.is_empty() {
            continue;
        }
        b.x.push(xs[0][i]);
        b.mean.push(v.iter().sum::<f64>() / v.len() as f64);
        b.lo.push(v.iter().cloned().fold(f64::MAX, f64::min));
        b.hi.push(v.iter().cloned().fold(f64::MIN, f64::max));
    }
    Ok(b)
}

/// The legend of a chart's labelled series, drawn the same way on every plot.
pub(crate) fn legend<'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, CT>,
    position: SeriesLabelPosition,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.3))
        .label_font(("sans-serif", 13))
        .draw()?;
    Ok(())
}

/// A count as people read it on an axis: `5M`, `250k`, `800`.
pub fn si(x: f64) -> String {
    let (v, unit) = match x.abs() {
        a if a >= 1e9 => (x / 1e9, "G"),
        a if a >= 1e6 => (x / 1e6, "M"),
        a if a >= 1e3 => (x / 1e3, "k"),
        _ => (x, ""),
    };
    let text = format!("{v:.1}");
    format!("{}{unit}", text.strip_suffix(".0").unwrap_or(&text))
}

/// Draws the return and the success rate against transitions into `out`
/// (PNG), for one setup's runs (the mean and the min-max band over them).
/// Where every run has a `validation.csv`, the success panel also shows the
/// deterministic success on the validation scenes.
pub fn plot_runs(run_dirs: &[impl AsRef<Path>], out: &Path) -> anyhow::Result<()> {
    let dirs: Vec<PathBuf> = run_dirs.iter().map(|d| d.as_ref().to_path_buf()).collect();
    plot_groups(&[(String::new(), dirs)], out)
}

/// [`plot_runs`] for several setups side by side, each `(label, its runs)`
/// in a colour of its own (the paper's config against a recipe, say).
pub fn plot_groups(groups: &[(String, Vec<PathBuf>)], out: &Path) -> anyhow::Result<()> {
    if groups.is_empty() || groups.iter().any(|(_, d)| d.is_empty()) {
        bail!("no run directory given");
    }
    let tables: Vec<Vec<MetricsTable>> = groups
        .iter()
        .map(|(_, dirs)| {
            dirs.iter()
                .map(|d| MetricsTable::read(&d.join("metrics.csv")))
                .collect()
        })
        .collect::<anyhow::Result<_>>()?;
    // Validation success, where every run of a group has one.
    let validation: Vec<Option<Vec<MetricsTable>>> = groups
        .iter()
        .map(|(_, dirs)| {
            dirs.iter()
                .map(|d| {
                    let path = d.join("validation.csv");
                    path.exists().then(|| MetricsTable::read(&path))
                })
                .collect::<Option<anyhow::Result<_>>>()
                .transpose()
        })
        .collect::<anyhow::Result<_>>()?;
    actor::tools::font::register_plot_font()?;
    let root = BitMapBackend::new(out, (900, 760)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 1));
    let runs: usize = tables.iter().map(Vec::len).sum();
    let title = if runs == 1 {
        "1 run".to_string()
    } else {
        format!("{runs} runs: mean, min-max band")
    };
    let labelled = groups.len() > 1 || !groups[0].0.is_empty();
    for (area, (column, label)) in panels.iter().zip([
        ("mean_return", "average episodic return"),
        ("success_rate", "success rate"),
    ]) {
        let bands: Vec<Band> = tables
            .iter()
            .map(|t| band(&t.iter().collect::<Vec<_>>(), column))
            .collect::<anyhow::Result<_>>()?;
        let x_max = tables
            .iter()
            .flat_map(|t| {
                t.iter()
                    .filter_map(|m| m.column("transitions").ok()?.last().copied())
            })
            .fold(1.0, f64::max);
        let (mut y_min, mut y_max) = (
            bands
                .iter()
                .flat_map(|b| b.lo.iter().cloned())
                .fold(f64::MAX, f64::min),
            bands
                .iter()
                .flat_map(|b| b.hi.iter().cloned())
                .fold(f64::MIN, f64::max),
        );
        let empty = bands.iter().all(|b| b.x.is_empty());
        if empty {
            (y_min, y_max) = (0.0, 1.0);
        }
        if column == "success_rate" {
            (y_min, y_max) = (0.0, 1.0);
        } else if y_max - y_min < 1e-9 {
            (y_min, y_max) = (y_min - 1.0, y_max + 1.0);
        }
        // Headroom above the curves for the legend, so that it covers none.
        let legend_room = 0.28 * (y_max - y_min);
        let caption = format!(
            "{label} ({title}{})",
            if empty { ", no episode finished yet" } else { "" }
        );
        let mut chart = ChartBuilder::on(area)
            .caption(caption, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max, y_min..y_max + legend_room)
            .context("cannot lay out the chart")?;
        chart
            .configure_mesh()
            .x_desc("transitions")
            .y_desc(label)
            .x_label_formatter(&|x| si(*x))
            .y_label_formatter(&|y| {
                if *y > y_max + 1e-9 {
                    String::new()
                } else {
                    format!("{y:.1}")
                }
            })
            .label_style(("sans-serif", 13))
            .draw()?;
        let mut has_legend = false;
        for (g, ((name, _), b)) in groups.iter().zip(&bands).enumerate() {
            let colour = PALETTE[(2 * g) % PALETTE.len()];
            let upper = b.x.iter().zip(&b.hi).map(|(&x, &y)| (x, y));
            let lower = b.x.iter().zip(&b.lo).rev().map(|(&x, &y)| (x, y));
            chart.draw_series(std::iter::once(Polygon::new(
                upper.chain(lower).collect::<Vec<_>>(),
                colour.mix(0.18),
            )))?;
            let training = chart.draw_series(LineSeries::new(
                b.x.iter().cloned().zip(b.mean.iter().cloned()),
                colour.stroke_width(2),
            ))?;
            let prefix = if name.is_empty() {
                String::new()
            } else {
                format!("{name}: ")
            };
            let validated = validation[g].as_ref().filter(|_| column == "success_rate");
            if labelled || validated.is_some() {
                training
                    .label(format!("{prefix}training, last 100 episodes, sampled actions"))
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(2)));
                has_legend = true;
            }
            if let Some(tables) = validated {
                let v = band(&tables.iter().collect::<Vec<_>>(), column)?;
                let other = PALETTE[(2 * g + 1) % PALETTE.len()];
                let points: Vec<(f64, f64)> = v.x.iter().cloned().zip(v.mean.iter().cloned()).collect();
                chart
                    .draw_series(LineSeries::new(points.clone(), other.stroke_width(1)))?
                    .label(format!("{prefix}validation, deterministic, validation scenes"))
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], other.stroke_width(2)));
                chart.draw_series(points.into_iter().map(|p| Circle::new(p, 3, other.filled())))?;
            }
        }
        if has_legend {
            legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        }
    }
    root.present()
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_read_as_people_write_them() {
        assert_eq!(si(5_000_000.0), "5M");
        assert_eq!(si(24_576_000.0), "24.6M");
        assert_eq!(si(250_000.0), "250k");
        assert_eq!(si(800.0), "800");
        assert_eq!(si(0.0), "0");
    }
}
