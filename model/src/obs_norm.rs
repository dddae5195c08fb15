//! Observation normalisation (`model.normalize_observations`, beyond the
//! paper): every node feature shifted by its running mean and scaled by its
//! running standard deviation, per node type (robot, target, obstacle), then
//! clipped to `[-CLIP, CLIP]`, as Stable-Baselines3's `VecNormalize` does
//! for flat observations.
//!
//! The shift and the scale are parameters of the model that no gradient
//! reaches (they enter the forward pass detached), so they travel with the
//! weights: into every checkpoint and, by the weights broadcast, to every
//! actor. The learner sets them after each update from [`RunningStats`],
//! which it keeps in the checkpoint too, so that a resume continues the
//! statistics bit for bit.

use candle_core::{Device, Result, Tensor};
use serde::{Deserialize, Serialize};
use shm_types::NODE_FEATURES;

use crate::params::ParamSet;
use crate::GraphBatch;

/// Robot, target, obstacle.
pub const NODE_TYPES: usize = 3;

/// Normalised features are clipped to `[-CLIP, CLIP]` (SB3's `clip_obs`).
pub const CLIP: f32 = 10.0;

/// Added to the variance before its square root (SB3's `epsilon`).
pub const EPSILON: f64 = 1e-8;

/// The parameter of the shift.
pub const SHIFT: &str = "obs_norm.shift";

/// The parameter of the scale.
pub const SCALE: &str = "obs_norm.scale";

/// The type of a graph's node `row`: row 0 is the robot, row 1 the target,
/// the rest obstacles.
pub fn node_type(row: usize) -> usize {
    row.min(NODE_TYPES - 1)
}

/// The normalisation's parameters, `[NODE_TYPES, NODE_FEATURES]` each.
#[derive(Debug, Clone)]
pub struct ObsNorm {
    shift: Tensor,
    scale: Tensor,
}

impl ObsNorm {
    /// Registers `obs_norm.shift` (zeros) and `obs_norm.scale` (ones): the
    /// identity until the first statistics arrive.
    pub fn new(params: &mut ParamSet) -> Result<Self> {
        let shape = [NODE_TYPES, NODE_FEATURES];
        let n = NODE_TYPES * NODE_FEATURES;
        Ok(Self {
            shift: params.add(SHIFT, vec![0.0; n], &shape)?,
            scale: params.add(SCALE, vec![1.0; n], &shape)?,
        })
    }

    /// The batch with its node features normalised.
    pub fn apply(&self, batch: &GraphBatch) -> Result<GraphBatch> {
        let n = batch.n_nodes();
        let types: Vec<u32> = (0..n).map(|row| node_type(row) as u32).collect();
        let types = Tensor::from_vec(types, n, &Device::Cpu)?;
        let shift = self.shift.detach().index_select(&types, 0)?;
        let scale = self.scale.detach().index_select(&types, 0)?;
        let nodes = batch
            .nodes
            .broadcast_sub(&shift)?
            .broadcast_mul(&scale)?
            .clamp(-CLIP, CLIP)?;
        Ok(GraphBatch {
            nodes,
            attention: batch.attention.clone(),
        })
    }
}

/// Running mean and variance of each node feature per node type, over every
/// node of every transition so far (Chan et al.'s parallel update of
/// Welford's sums, in f64: a run adds tens of millions of nodes).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunningStats {
    count: [f64; NODE_TYPES],
    mean: [[f64; NODE_FEATURES]; NODE_TYPES],
    m2: [[f64; NODE_FEATURES]; NODE_TYPES],
}

impl RunningStats {
    /// Adds the graphs of `nodes`, each `graph_nodes[k]` rows of
    /// [`NODE_FEATURES`] in a slot of `slot_rows` rows.
    pub fn add_graphs(
        &mut self,
        nodes: &[f32],
        slot_rows: usize,
        graphs: impl Iterator<Item = (usize, usize)>,
    ) {
        // This batch's own sums, then merged: one pass, stable.
        let mut batch = RunningStats::default();
        for (slot, rows) in graphs {
            for row in 0..rows {
                let at = (slot * slot_rows + row) * NODE_FEATURES;
                let t = node_type(row);
                batch.count[t] += 1.0;
                for (f, &x) in nodes[at..at + NODE_FEATURES].iter().enumerate() {
                    let x = f64::from(x);
                    let delta = x - batch.mean[t][f];
                    batch.mean[t][f] += delta / batch.count[t];
                    batch.m2[t][f] += delta * (x - batch.mean[t][f]);
                }
            }
        }
        self.merge(&batch);
    }

    fn merge(&mut self, other: &RunningStats) {
        for t in 0..NODE_TYPES {
            let (na, nb) = (self.count[t], other.count[t]);
            if nb == 0.0 {
                continue;
            }
            let n = na + nb;
            for f in 0..NODE_FEATURES {
                let delta = other.mean[t][f] - self.mean[t][f];
                self.mean[t][f] += delta * nb / n;
                self.m2[t][f] += other.m2[t][f] + delta * delta * na * nb / n;
            }
            self.count[t] = n;
        }
    }

    /// The nodes seen of each type.
    pub fn count(&self) -> [f64; NODE_TYPES] {
        self.count
    }

    /// The shift (the mean) and the scale (`1 / sqrt(var + EPSILON)`), flat
    /// `[NODE_TYPES, NODE_FEATURES]`; the identity for a type not seen yet.
    pub fn shift_and_scale(&self) -> (Vec<f32>, Vec<f32>) {
        let mut shift = Vec::with_capacity(NODE_TYPES * NODE_FEATURES);
        let mut scale = Vec::with_capacity(NODE_TYPES * NODE_FEATURES);
        for t in 0..NODE_TYPES {
            for f in 0..NODE_FEATURES {
                if self.count[t] == 0.0 {
                    shift.push(0.0);
                    scale.push(1.0);
                } else {
                    let var = self.m2[t][f] / self.count[t];
                    shift.push(self.mean[t][f] as f32);
                    scale.push((1.0 / (var + EPSILON).sqrt()) as f32);
                }
            }
        }
        (shift, scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_statistics_are_the_two_pass_mean_and_variance_of_each_type() {
        // Three graphs of 4 nodes (slots of 5 rows), added in two parts.
        let rows = 5;
        let nodes: Vec<f32> = (0..3 * rows * NODE_FEATURES)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.37)
            .collect();
        let mut stats = RunningStats::default();
        stats.add_graphs(&nodes, rows, [(0, 4), (1, 4)].into_iter());
        stats.add_graphs(&nodes, rows, [(2, 4)].into_iter());
        assert_eq!(stats.count(), [3.0, 3.0, 6.0]);
        let (shift, scale) = stats.shift_and_scale();
        for t in 0..NODE_TYPES {
            for f in 0..NODE_FEATURES {
                let xs: Vec<f64> = (0..3)
                    .flat_map(|g| (0..4).map(move |row| (g, row)))
                    .filter(|&(_, row)| node_type(row) == t)
                    .map(|(g, row)| f64::from(nodes[(g * rows + row) * NODE_FEATURES + f]))
                    .collect();
                let mean = xs.iter().sum::<f64>() / xs.len() as f64;
                let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
                let k = t * NODE_FEATURES + f;
                assert!((f64::from(shift[k]) - mean).abs() < 1e-6, "{t} {f}");
                let want = 1.0 / (var + EPSILON).sqrt();
                assert!((f64::from(scale[k]) - want).abs() < 1e-5 * want, "{t} {f}");
            }
        }
        // A type never seen is left as it is.
        let (shift, scale) = RunningStats::default().shift_and_scale();
        assert!(shift.iter().all(|&s| s == 0.0) && scale.iter().all(|&s| s == 1.0));
    }

    #[test]
    fn each_node_is_normalised_by_its_type_and_clipped() {
        let mut params = ParamSet::default();
        let norm = ObsNorm::new(&mut params).unwrap();
        let n = NODE_TYPES * NODE_FEATURES;
        let shift: Vec<f32> = (0..n).map(|i| i as f32 * 0.1).collect();
        let scale: Vec<f32> = (0..n).map(|i| 1.0 + i as f32).collect();
        params.set_flat(&[shift.clone(), scale.clone()].concat()).unwrap();
        let nodes: Vec<f32> = (0..4 * NODE_FEATURES).map(|i| i as f32 * 0.05).collect();
        let attention = vec![0.0; 16];
        let batch = GraphBatch::from_slices(&nodes, &attention, 4).unwrap();
        let out = norm.apply(&batch).unwrap();
        let got = out.nodes.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for row in 0..4 {
            for f in 0..NODE_FEATURES {
                let k = node_type(row) * NODE_FEATURES + f;
                let x = nodes[row * NODE_FEATURES + f];
                let want = ((x - shift[k]) * scale[k]).clamp(-CLIP, CLIP);
                assert_eq!(got[row * NODE_FEATURES + f], want, "row {row}, feature {f}");
            }
        }
        assert!(
            got.iter().any(|&v| v == CLIP || v == -CLIP),
            "some value is clipped"
        );
    }
}
