//! Checkpoint files: named f32 tensors, named byte blobs and string
//! metadata in one safetensors file.
//!
//! The model's parameters are stored under their own names (`gnn.0.msg.3.weight`,
//! ...), so any safetensors reader sees the weights; the learner adds its
//! optimiser moments and its serialised state, and the resolved run config
//! goes into the metadata, so that a checkpoint alone rebuilds its model.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use crate::params::ParamSet;

/// The largest file [`Checkpoint::load`] reads (a checkpoint of the largest
/// model is a few megabytes).
pub const MAX_CHECKPOINT_BYTES: u64 = 256 << 20;

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file could not be read or written.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a valid safetensors file.
    #[error("checkpoint {path}: {message}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// The contents of a checkpoint.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Checkpoint {
    /// f32 tensors: name, shape, values.
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    /// Byte blobs by name.
    pub blobs: Vec<(String, Vec<u8>)>,
    /// String metadata.
    pub metadata: HashMap<String, String>,
}

/// The prefix of the weights' moving average (`ppo.ema_decay`) in a
/// checkpoint: the evaluated policy where the config keeps one.
pub const EMA_PREFIX: &str = "ema.";

impl Checkpoint {
    /// Adds the current values of every parameter under its own name, with `prefix`.
    pub fn add_params(&mut self, prefix: &str, params: &ParamSet) -> candle_core::Result<()> {
        for p in params.iter() {
            let values = p.var.flatten_all()?.to_vec1::<f32>()?;
            self.tensors
                .push((format!("{prefix}{}", p.name), p.var.dims().to_vec(), values));
        }
        Ok(())
    }

    /// Adds a flat vector cut into the shapes of `params`, under their names with `prefix`
    /// (an optimiser moment, say).
    pub fn add_flat(&mut self, prefix: &str, params: &ParamSet, flat: &[f32]) {
        let mut offset = 0;
        for p in params.iter() {
            let n = p.var.elem_count();
            self.tensors.push((
                format!("{prefix}{}", p.name),
                p.var.dims().to_vec(),
                flat[offset..offset + n].to_vec(),
            ));
            offset += n;
        }
    }

    /// The values stored for every parameter of `params` under `prefix`, as one flat
    /// vector in the parameters' order; the shapes must match.
    pub fn flat(&self, prefix: &str, params: &ParamSet) -> Result<Vec<f32>, String> {
        let mut flat = Vec::with_capacity(params.len());
        for p in params.iter() {
            let name = format!("{prefix}{}", p.name);
            let (_, shape, values) = self
                .tensors
                .iter()
                .find(|(n, _, _)| *n == name)
                .ok_or_else(|| format!("the checkpoint has no tensor `{name}`"))?;
            if shape.as_slice() != p.var.dims() {
                return Err(format!(
                    "`{name}` has shape {shape:?}, the model expects {:?}",
                    p.var.dims()
                ));
            }
            flat.extend_from_slice(values);
        }
        Ok(flat)
    }

    /// Loads the parameters stored under `prefix` into `params`.
    pub fn load_params(&self, prefix: &str, params: &ParamSet) -> Result<(), String> {
        let flat = self.flat(prefix, params)?;
        params.set_flat(&flat).map_err(|e| e.to_string())
    }

    /// Loads the evaluated policy's weights into `params`: the weights'
    /// moving average where `config` keeps one (`ppo.ema_decay`), else the
    /// weights.
    pub fn load_evaluated(&self, config: &crate::config::Config, params: &ParamSet) -> Result<(), String> {
        let prefix = if config.ppo.ema_decay > 0.0 {
            EMA_PREFIX
        } else {
            ""
        };
        self.load_params(prefix, params)
    }

    /// A blob by name.
    pub fn blob(&self, name: &str) -> Option<&[u8]> {
        self.blobs
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, b)| b.as_slice())
    }

    /// Writes the file atomically: to a temporary name, then renamed, so that
    /// a crash mid-write never leaves a torn checkpoint.
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let io = |source| CheckpointError::Io {
            path: path.display().to_string(),
            source,
        };
        let bytes: Vec<(String, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(name, _, values)| {
                (
                    name.clone(),
                    values.iter().flat_map(|v| v.to_le_bytes()).collect(),
                )
            })
            .collect();
        let mut views = Vec::new();
        for ((name, shape, _), (_, data)) in self.tensors.iter().zip(&bytes) {
            views.push((name.clone(), view(Dtype::F32, shape.clone(), data, path)?));
        }
        for (name, data) in &self.blobs {
            views.push((name.clone(), view(Dtype::U8, vec![data.len()], data, path)?));
        }
        let buffer = safetensors::tensor::serialize(views, Some(self.metadata.clone())).map_err(|e| {
            CheckpointError::Format {
                path: path.display().to_string(),
                message: e.to_string(),
            }
        })?;
        let tmp = path.with_extension("safetensors.tmp");
        std::fs::write(&tmp, buffer).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Reads a file written by [`Checkpoint::save`].
    pub fn load(path: &Path) -> Result<Self, CheckpointError> {
        let format = |message: String| CheckpointError::Format {
            path: path.display().to_string(),
            message,
        };
        let io = |source| CheckpointError::Io {
            path: path.display().to_string(),
            source,
        };
        // A policy is megabytes: refuse what cannot be one (a device, a pipe,
        // a huge file) before reading it all.
        let meta = std::fs::metadata(path).map_err(io)?;
        if !meta.is_file() {
            return Err(format("not a regular file".into()));
        }
        if meta.len() > MAX_CHECKPOINT_BYTES {
            return Err(format(format!(
                "{} bytes, more than any checkpoint's {MAX_CHECKPOINT_BYTES}",
                meta.len()
            )));
        }
        let buffer = std::fs::read(path).map_err(io)?;
        let (_, header) = SafeTensors::read_metadata(&buffer).map_err(|e| format(e.to_string()))?;
        let st = SafeTensors::deserialize(&buffer).map_err(|e| format(e.to_string()))?;
        let mut ckpt = Checkpoint {
            metadata: header.metadata().clone().unwrap_or_default(),
            ..Default::default()
        };
        let mut names = st.names();
        names.sort();
        for name in names {
            let t = st.tensor(name).map_err(|e| format(e.to_string()))?;
            match t.dtype() {
                Dtype::F32 => {
                    let values = t
                        .data()
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect();
                    ckpt.tensors.push((name.to_string(), t.shape().to_vec(), values));
                }
                Dtype::U8 => ckpt.blobs.push((name.to_string(), t.data().to_vec())),
                other => {
                    return Err(format(format!(
                        "tensor `{name}` has dtype {other:?}, expected F32 or U8"
                    )))
                }
            }
        }
        Ok(ckpt)
    }
}

fn view<'a>(
    dtype: Dtype,
    shape: Vec<usize>,
    data: &'a [u8],
    path: &Path,
) -> Result<TensorView<'a>, CheckpointError> {
    TensorView::new(dtype, shape, data).map_err(|e| CheckpointError::Format {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ActorCritic, ModelConfig};

    #[test]
    fn a_checkpoint_round_trips_parameters_blobs_and_metadata() {
        let model = ActorCritic::new(&ModelConfig::default()).unwrap();
        let mut ckpt = Checkpoint::default();
        ckpt.add_params("", &model.params).unwrap();
        let moment: Vec<f32> = (0..model.params.len()).map(|i| i as f32 * 0.5).collect();
        ckpt.add_flat("adam.m.", &model.params, &moment);
        ckpt.blobs.push(("state".into(), vec![1, 2, 3, 250]));
        ckpt.metadata.insert("iteration".into(), "7".into());
        let dir = std::env::temp_dir().join(format!("ckpt-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.safetensors");
        ckpt.save(&path).unwrap();
        let back = Checkpoint::load(&path).unwrap();
        assert_eq!(back.metadata["iteration"], "7");
        assert_eq!(back.blob("state"), Some(&[1u8, 2, 3, 250][..]));
        assert_eq!(back.flat("adam.m.", &model.params).unwrap(), moment);
        let other = ActorCritic::new(&ModelConfig {
            init_seed: 9,
            ..ModelConfig::default()
        })
        .unwrap();
        assert_ne!(other.params.to_flat().unwrap(), model.params.to_flat().unwrap());
        back.load_params("", &other.params).unwrap();
        assert_eq!(other.params.to_flat().unwrap(), model.params.to_flat().unwrap());
        let wrong = ActorCritic::new(&ModelConfig {
            gnn_sizes: vec![4],
            ..ModelConfig::default()
        })
        .unwrap();
        assert!(back.load_params("", &wrong.params).unwrap_err().contains("shape"));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
