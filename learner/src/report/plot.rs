//! `learner plot`: training curves of one or more runs (mean and spread over
//! seeds), as the paper's Figs. 8-10 draw them.

use std::path::Path;

use anyhow::{bail, Context};
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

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

/// Registers the embedded DejaVu Sans as plotters' `sans-serif`, so that
/// every plot draws text without a system font.
pub(crate) fn register_plot_font() -> anyhow::Result<()> {
    static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
    register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow::anyhow!("cannot load the plot font"))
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

/// Draws the return and the success rate against transitions into `out`
/// (PNG). Where every run has a `validation.csv`, the success panel also
/// shows the deterministic success on the validation scenes.
pub fn plot_runs(run_dirs: &[impl AsRef<Path>], out: &Path) -> anyhow::Result<()> {
    if run_dirs.is_empty() {
        bail!("no run directory given");
    }
    let tables: Vec<MetricsTable> = run_dirs
        .iter()
        .map(|d| MetricsTable::read(&d.as_ref().join("metrics.csv")))
        .collect::<anyhow::Result<_>>()?;
    let validation: Option<Vec<MetricsTable>> = run_dirs
        .iter()
        .map(|d| {
            let path = d.as_ref().join("validation.csv");
            path.exists().then(|| MetricsTable::read(&path))
        })
        .collect::<Option<anyhow::Result<_>>>()
        .transpose()?;
    register_plot_font()?;
    let root = BitMapBackend::new(out, (900, 760)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 1));
    let title = format!(
        "{} run{}",
        tables.len(),
        if tables.len() == 1 {
            ""
        } else {
            "s: mean, min-max band"
        }
    );
    for (area, (column, label)) in panels.iter().zip([
        ("mean_return", "average episodic return"),
        ("success_rate", "success rate"),
    ]) {
        let b = band(&tables.iter().collect::<Vec<_>>(), column)?;
        let x_max = tables[0]
            .column("transitions")?
            .last()
            .copied()
            .unwrap_or(1.0)
            .max(1.0);
        let (mut y_min, mut y_max) = (
            b.lo.iter().cloned().fold(f64::MAX, f64::min),
            b.hi.iter().cloned().fold(f64::MIN, f64::max),
        );
        let empty = if b.x.is_empty() {
            ", no episode finished yet"
        } else {
            ""
        };
        if b.x.is_empty() {
            (y_min, y_max) = (0.0, 1.0);
        }
        if column == "success_rate" {
            (y_min, y_max) = (0.0, 1.0);
        } else if y_max - y_min < 1e-9 {
            (y_min, y_max) = (y_min - 1.0, y_max + 1.0);
        }
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{label} ({title}{empty})"), ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max, y_min..y_max)
            .context("cannot lay out the chart")?;
        chart
            .configure_mesh()
            .x_desc("transitions")
            .y_desc(label)
            .label_style(("sans-serif", 13))
            .draw()?;
        let upper = b.x.iter().zip(&b.hi).map(|(&x, &y)| (x, y));
        let lower = b.x.iter().zip(&b.lo).rev().map(|(&x, &y)| (x, y));
        chart.draw_series(std::iter::once(Polygon::new(
            upper.chain(lower).collect::<Vec<_>>(),
            BLUE.mix(0.18),
        )))?;
        let training = chart.draw_series(LineSeries::new(
            b.x.iter().cloned().zip(b.mean.iter().cloned()),
            BLUE.stroke_width(2),
        ))?;
        if let (Some(tables), "success_rate") = (&validation, column) {
            training.label("training: last 100 episodes, sampled actions");
            training.legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLUE.stroke_width(2)));
            let v = band(&tables.iter().collect::<Vec<_>>(), column)?;
            let orange = PALETTE[1];
            let points: Vec<(f64, f64)> = v.x.iter().cloned().zip(v.mean.iter().cloned()).collect();
            chart
                .draw_series(LineSeries::new(points.clone(), orange.stroke_width(1)))?
                .label("validation: deterministic, validation scenes")
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], orange.stroke_width(2)));
            chart.draw_series(points.into_iter().map(|p| Circle::new(p, 3, orange.filled())))?;
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.3))
                .label_font(("sans-serif", 13))
                .draw()?;
        }
    }
    root.present()
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}
