//! The rows of an evaluation as `actor eval --json` prints them: the one
//! reader of every report.

use std::path::Path;

use anyhow::Context;
use serde_json::Value;

/// One obstacle count of an evaluation.
#[derive(Debug, Clone, Copy)]
pub struct EvalRow {
    /// Obstacles in each scene.
    pub obstacles: u64,
    /// Episodes evaluated.
    pub episodes: u64,
    /// Success rate.
    pub success: f64,
    /// Its Wilson 95% interval (NaN where an older evaluation did not record it).
    pub success_ci: [f64; 2],
    /// Mean episode return.
    pub mean_return: f64,
}

/// An evaluation file: its rows, and the evaluation seed (`actor eval
/// --seed`, which names the scenes) they were played on, `None` for a file
/// written without one.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The evaluation seed.
    pub seed: Option<u64>,
    /// One row per obstacle count.
    pub rows: Vec<EvalRow>,
}

/// The evaluation at `path`, read and parsed once.
pub fn read_evaluation(path: &Path) -> anyhow::Result<Evaluation> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("{} is no valid JSON", path.display()))?;
    let rows = v["rows"]
        .as_array()
        .with_context(|| format!("{} has no rows", path.display()))?;
    let rows = rows
        .iter()
        .map(|r| {
            let num = |k: &str| {
                r[k].as_f64()
                    .with_context(|| format!("no {k} in {}", path.display()))
            };
            let ci = |i: usize| r["success_ci"][i].as_f64().unwrap_or(f64::NAN);
            Ok(EvalRow {
                obstacles: num("obstacles")? as u64,
                episodes: num("episodes")? as u64,
                success: num("success_rate")?,
                success_ci: [ci(0), ci(1)],
                mean_return: num("mean_return")?,
            })
        })
        .collect::<anyhow::Result<_>>()?;
    Ok(Evaluation {
        seed: v["seed"].as_u64(),
        rows,
    })
}

/// The rows of the evaluation at `path`.
pub fn read_rows(path: &Path) -> anyhow::Result<Vec<EvalRow>> {
    Ok(read_evaluation(path)?.rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_read_with_a_missing_interval_as_nan_and_a_missing_rate_refused() {
        let dir = std::env::temp_dir().join(format!("eval-rows-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("eval.json");
        std::fs::write(
            &path,
            r#"{"rows": [{"obstacles": 7, "episodes": 500, "success_rate": 0.5, "mean_return": 3.0,
                "success_ci": [0.46, 0.54]}, {"obstacles": 3, "episodes": 100, "success_rate": 0.9,
                "mean_return": 9.0}]}"#,
        )
        .unwrap();
        let rows = read_rows(&path).unwrap();
        assert_eq!((rows[0].obstacles, rows[0].episodes), (7, 500));
        assert_eq!(rows[0].success_ci, [0.46, 0.54]);
        assert!(rows[1].success_ci[0].is_nan());
        std::fs::write(
            &path,
            r#"{"rows": [{"obstacles": 7, "episodes": 5, "mean_return": 1.0}]}"#,
        )
        .unwrap();
        let err = read_rows(&path).unwrap_err().to_string();
        assert!(err.contains("no success_rate"), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
