//! `actor fam`: the FAM of every edge of scenes given as JSON, in the format
//! of `shared/fam_vectors.json` (`{"scenes": [{"nodes": [[px, py, vx, vy, hx, hy], ...]}]}`).

use anyhow::{bail, Context};
use serde_json::{json, Value};

use crate::world::fam::{Fam, NodeFeatures};

/// Returns `input` with each scene's `edges` replaced by the project's own:
/// every ordered pair, src-major, dst ascending, with `x1`, `x2` and `attention`.
/// Every other field is kept as it is.
pub fn annotate_scenes(fam: &Fam, mut input: Value) -> anyhow::Result<Value> {
    let scenes = input
        .get_mut("scenes")
        .and_then(Value::as_array_mut)
        .context("the input has no `scenes` array")?;
    for (k, scene) in scenes.iter_mut().enumerate() {
        let nodes = parse_nodes(scene).with_context(|| format!("scenes[{k}]"))?;
        let mut edges = Vec::with_capacity(nodes.len() * nodes.len().saturating_sub(1));
        fam.for_each_edge(&nodes, |src, dst, e| {
            edges.push(json!({"src": src, "dst": dst, "x1": e.x1, "x2": e.x2, "attention": e.attention}));
        });
        scene
            .as_object_mut()
            .context("a scene is not an object")?
            .insert("edges".into(), Value::Array(edges));
    }
    Ok(input)
}

fn parse_nodes(scene: &Value) -> anyhow::Result<Vec<NodeFeatures>> {
    let rows = scene
        .get("nodes")
        .and_then(Value::as_array)
        .context("no `nodes` array")?;
    if rows.len() < 2 {
        bail!(
            "`nodes` needs at least the robot and the target, got {} nodes",
            rows.len()
        );
    }
    rows.iter()
        .enumerate()
        .map(|(i, row)| {
            let values = row
                .as_array()
                .with_context(|| format!("nodes[{i}] is not an array"))?;
            if values.len() != 6 {
                bail!(
                    "nodes[{i}] has {} values, expected 6 (px, py, vx, vy, hx, hy)",
                    values.len()
                );
            }
            let mut node = [0.0f32; 6];
            for (slot, v) in node.iter_mut().zip(values) {
                *slot = v
                    .as_f64()
                    .with_context(|| format!("nodes[{i}] holds a non-number"))?
                    as f32;
            }
            Ok(node)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::config::FamConfig;

    #[test]
    fn malformed_scenes_are_refused_with_their_place() {
        let fam = Fam::new(&FamConfig::default());
        let err = annotate_scenes(
            &fam,
            json!({"scenes": [{"nodes": [[0, 0, 0, 0, 0, 0], [1, 1, 0, 0]]}]}),
        )
        .unwrap_err();
        assert!(
            format!("{err:#}").contains("scenes[0]: nodes[1] has 4 values"),
            "{err:#}"
        );
        assert!(annotate_scenes(&fam, json!({"nodes": []})).is_err());
    }

    #[test]
    fn other_fields_are_kept() {
        let fam = Fam::new(&FamConfig::default());
        let out = annotate_scenes(
            &fam,
            json!({"seed": 3, "scenes": [{"id": "a", "nodes": [[0, 0, 1, 0, 1, 0], [1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0]]}]}),
        )
        .unwrap();
        assert_eq!(out["seed"], 3);
        assert_eq!(out["scenes"][0]["id"], "a");
        assert_eq!(out["scenes"][0]["edges"].as_array().unwrap().len(), 6);
    }
}
