//! `learner report --run-dir D`: `D/report.html`, one self-contained page of
//! a run (its pictures embedded): the curves, the validation success, the
//! latest validation episode drawn with the robot's attention edges, the
//! size-transfer table where the run has one, and the config. Training
//! rewrites it after each validation, so a browser reload shows the run live.

use std::fmt::Write;
use std::path::{Path, PathBuf};

use actor::policy::network::NetworkPolicy;
use actor::tools::eval::{episode_seed, EvalRow};
use anyhow::Context;
use base64::Engine;
use model::config::Config;

use super::plot::plot_runs;
use crate::train::checkpoint::{latest_checkpoint, numbered_checkpoint, write_into_place};
use crate::train::metrics::MetricsTable;

/// The page's path in a run directory.
pub fn report_path(run_dir: &Path) -> PathBuf {
    run_dir.join("report.html")
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Writes `run_dir/report.html` (through a temporary file and a rename, so
/// that a reload never shows half a page); returns its path.
pub fn write_run_page(run_dir: &Path) -> anyhow::Result<PathBuf> {
    let config_text = std::fs::read_to_string(run_dir.join("config.toml"))
        .with_context(|| format!("{} is not a run directory", run_dir.display()))?;
    let config = Config::from_toml(&config_text)?;
    let name = run_dir
        .file_name()
        .map_or("run".into(), |n| n.to_string_lossy().into_owned());
    let mut html = String::new();
    writeln!(
        html,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{n}</title>\n<style>\
         body{{font-family:sans-serif;max-width:960px;margin:2em auto;color:#222}}\
         table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}\
         pre{{background:#f6f6f6;padding:1em;overflow:auto}}img,svg{{max-width:100%;height:auto}}</style></head>\n<body>\
         <h1>{n}</h1>",
        n = escape(&name)
    )?;

    let metrics = MetricsTable::read(&run_dir.join("metrics.csv")).ok();
    let iterations = metrics.as_ref().map_or(0, |m| m.rows.len());
    writeln!(
        html,
        "<p>{iterations} of {} iterations, seed {}, model {}.</p>",
        config.ppo.iterations,
        config.run.seed,
        config.model.kind.name()
    )?;

    html.push_str("<h2>Training curves</h2>\n");
    if iterations > 0 {
        let png = run_dir.join("curves.png");
        plot_runs(&[run_dir], &png)?;
        let data = base64::engine::general_purpose::STANDARD.encode(std::fs::read(&png)?);
        writeln!(
            html,
            "<img id=\"curves\" alt=\"training curves\" src=\"data:image/png;base64,{data}\">"
        )?;
    } else {
        html.push_str("<p>No iteration has finished yet.</p>\n");
    }

    html.push_str("<h2>Validation</h2>\n");
    let validation = MetricsTable::read(&run_dir.join("validation.csv")).ok();
    match &validation {
        Some(v) if !v.rows.is_empty() => {
            write_validation_table(&mut html, v)?;
            let last = v.rows.last().expect("a row");
            let iteration = last[0] as usize;
            write_episode(&mut html, run_dir, &config, iteration)?;
        }
        _ => html.push_str("<p>No validation yet (<code>[validation] every</code> iterations).</p>\n"),
    }

    for file in ["size-transfer.json", "transfer.json"] {
        if let Ok(text) = std::fs::read_to_string(run_dir.join(file)) {
            let report: serde_json::Value = serde_json::from_str(&text).with_context(|| file.to_string())?;
            let rows: Vec<EvalRow> =
                serde_json::from_value(report["rows"].clone()).with_context(|| file.to_string())?;
            writeln!(
                html,
                "<h2>Size transfer</h2>\n<p><code>{file}</code>: {}</p>",
                escape(report["policy"].as_str().unwrap_or(""))
            )?;
            write_eval_table(&mut html, &rows)?;
            break;
        }
    }

    writeln!(
        html,
        "<h2>Config</h2>\n<pre id=\"config\">{}</pre>",
        escape(&config_text)
    )?;
    // Says on the page whether every picture loaded (the tests read it).
    html.push_str(
        "<script>window.addEventListener('load',function(){var imgs=[].slice.call(document.images);\
         var ok=imgs.every(function(i){return i.complete&&i.naturalWidth>0;});\
         document.body.setAttribute('data-pictures',ok?'loaded':'broken');});</script>\n</body></html>\n",
    );
    let path = report_path(run_dir);
    write_into_place(&path, html)?;
    Ok(path)
}

fn write_validation_table(html: &mut String, v: &MetricsTable) -> anyhow::Result<()> {
    let col = |name: &str| v.column(name);
    let (it, tr, succ, ret) = (
        col("iteration")?,
        col("transitions")?,
        col("success_rate")?,
        col("mean_return")?,
    );
    let best = col("best")?;
    html.push_str(
        "<table id=\"validation\"><tr><th>iteration</th><th>transitions</th><th>success (deterministic)</th>\
         <th>mean return</th><th></th></tr>\n",
    );
    for k in 0..it.len() {
        writeln!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{:.0}%</td><td>{:.2}</td><td>{}</td></tr>",
            it[k],
            super::plot::si(tr[k]),
            100.0 * succ[k],
            ret[k],
            if best[k] == 1.0 { "best so far" } else { "" }
        )?;
    }
    html.push_str("</table>\n");
    Ok(())
}

/// The first validation episode of iteration `iteration`'s checkpoint (or
/// the latest one), drawn inline.
fn write_episode(html: &mut String, run_dir: &Path, config: &Config, iteration: usize) -> anyhow::Result<()> {
    let numbered = numbered_checkpoint(run_dir, iteration);
    let path = if numbered.exists() {
        numbered
    } else {
        latest_checkpoint(run_dir)
    };
    if !path.exists() {
        return Ok(());
    }
    let (mut policy, trained) = NetworkPolicy::load(&path)?;
    let v = &config.validation;
    let mut world = trained;
    world.world.obstacles = v.obstacles;
    let seed = episode_seed(v.scene_seed, v.obstacles, 0);
    let (svg, outcome) = actor::tools::render::render_episode(&world, &mut policy, seed)?;
    writeln!(
        html,
        "<h3>The first validation episode of {} ({} obstacles): {:?} after {} steps</h3>\n<div id=\"episode\">{svg}</div>",
        escape(&path.file_name().unwrap_or_default().to_string_lossy()),
        v.obstacles,
        outcome.cause,
        outcome.steps
    )?;
    Ok(())
}

fn write_eval_table(html: &mut String, rows: &[EvalRow]) -> anyhow::Result<()> {
    html.push_str(
        "<table id=\"transfer\"><tr><th>obstacles</th><th>episodes</th><th>success</th><th>collided</th>\
         <th>timeout</th><th>out of map</th><th>mean return</th></tr>\n",
    );
    for r in rows {
        writeln!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{:.1}%</td><td>{:.1}%</td><td>{:.1}%</td><td>{:.1}%</td><td>{:.2}</td></tr>",
            r.obstacles,
            r.episodes,
            100.0 * r.success_rate,
            100.0 * r.collision_rate,
            100.0 * r.timeout_rate,
            100.0 * r.out_of_map_rate,
            r.mean_return
        )?;
    }
    html.push_str("</table>\n");
    Ok(())
}
