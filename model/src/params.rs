//! Named parameters in a fixed order, viewable as one flat f32 vector.
//!
//! The flat view is what the optimiser steps, what a checkpoint stores and
//! what the learner publishes to the actors; the order is the insertion
//! order, the same in every process that builds the same model.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use candle_core::{Device, Result, Tensor, Var};
use rand::Rng;
use rand_distr::StandardNormal;
use rand_pcg::Pcg64Mcg;

/// One named parameter.
#[derive(Debug, Clone)]
pub struct Param {
    /// Dotted name, e.g. `gnn.0.msg.3.weight`.
    pub name: String,
    /// The trainable tensor. Change its values through its [`ParamSet`]
    /// only ([`ParamSet::set_flat`], or then [`ParamSet::values_changed`]):
    /// an actor's pass keeps a copy of them until then ([`ActValues`]).
    pub var: Var,
}

/// The flat parameter values an actor's pass ([`crate::fam_hgnn::Pass::Act`])
/// hands a fused op, kept from pass to pass until a parameter of its
/// [`ParamSet`] changes: copying them out anew was a quarter of a small
/// batch's forward pass.
#[derive(Debug)]
pub struct ActValues {
    version: Arc<AtomicU64>,
    kept: Mutex<Option<(u64, Tensor)>>,
}

impl Clone for ActValues {
    /// An empty copy following the same parameters: the clone builds its
    /// own values on its first pass.
    fn clone(&self) -> Self {
        Self {
            version: self.version.clone(),
            kept: Mutex::new(None),
        }
    }
}

impl ActValues {
    /// Values of `params` (built on first use).
    pub fn new(params: &ParamSet) -> Self {
        Self {
            version: params.version.clone(),
            kept: Mutex::new(None),
        }
    }

    /// The kept values, or those of `build` where a parameter changed since.
    pub fn get(&self, build: impl FnOnce() -> Result<Tensor>) -> Result<Tensor> {
        // Read before building: a change during the build leaves an older
        // version beside the values, so the next pass rebuilds them.
        let version = self.version.load(Ordering::SeqCst);
        let mut kept = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((v, values)) = kept.as_ref() {
            if *v == version {
                return Ok(values.clone());
            }
        }
        let values = build()?;
        *kept = Some((version, values.clone()));
        Ok(values)
    }
}

/// The parameters of a model, in creation order. Clones share the
/// parameters (and so their [`ActValues`] follow either's changes).
#[derive(Debug, Clone, Default)]
pub struct ParamSet {
    params: Vec<Param>,
    /// Moves with every change of the values.
    version: Arc<AtomicU64>,
}

impl ParamSet {
    /// Adds a parameter holding `values` of `shape`; returns its tensor.
    pub fn add(&mut self, name: impl Into<String>, values: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
        let name = name.into();
        assert!(
            self.params.iter().all(|p| p.name != name),
            "duplicate parameter {name}"
        );
        let var = Var::from_vec(values, shape, &Device::Cpu)?;
        let t = var.as_tensor().clone();
        self.params.push(Param { name, var });
        Ok(t)
    }

    /// The parameters in order.
    pub fn iter(&self) -> impl Iterator<Item = &Param> {
        self.params.iter()
    }

    /// Every parameter with the slots it takes in the flat vector.
    fn with_flat_ranges(&self) -> impl Iterator<Item = (&Param, std::ops::Range<usize>)> {
        self.params.iter().scan(0, |offset, p| {
            let start = *offset;
            *offset += p.var.elem_count();
            Some((p, start..*offset))
        })
    }

    /// Where the parameter `name` lies in the flat vector, if there is one.
    pub fn flat_range(&self, name: &str) -> Option<std::ops::Range<usize>> {
        self.with_flat_ranges()
            .find(|(p, _)| p.name == name)
            .map(|(_, range)| range)
    }

    /// Total number of scalars.
    pub fn len(&self) -> usize {
        self.params.iter().map(|p| p.var.elem_count()).sum()
    }

    /// Whether there are no parameters.
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// A hash of the names and shapes: two processes agree on the flat
    /// layout exactly when their hashes agree.
    pub fn layout_hash(&self) -> u64 {
        // FNV-1a over "name:dims;" for every parameter.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for p in &self.params {
            let entry = format!("{}:{:?};", p.name, p.var.dims());
            for byte in entry.bytes() {
                h ^= byte as u64;
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        }
        h
    }

    /// Marks the values as changed, after a parameter's `var` was set
    /// directly: every [`ActValues`] of them is rebuilt on its next use.
    pub fn values_changed(&self) {
        self.version.fetch_add(1, Ordering::SeqCst);
    }

    /// All values as one vector, in order.
    pub fn to_flat(&self) -> Result<Vec<f32>> {
        let mut flat = Vec::with_capacity(self.len());
        for p in &self.params {
            flat.extend(p.var.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(flat)
    }

    /// Overwrites every value from a flat vector of [`ParamSet::len`] values.
    pub fn set_flat(&self, flat: &[f32]) -> Result<()> {
        if flat.len() != self.len() {
            candle_core::bail!("{} values for {} parameters", flat.len(), self.len());
        }
        for (p, range) in self.with_flat_ranges() {
            p.var
                .set(&Tensor::from_slice(&flat[range], p.var.shape(), &Device::Cpu)?)?;
        }
        self.values_changed();
        Ok(())
    }

    /// The name of the first parameter holding a NaN or an infinity in the
    /// flat vector `flat` (laid out as [`ParamSet::to_flat`]), if any.
    pub fn first_non_finite(&self, flat: &[f32]) -> Option<&str> {
        for (p, range) in self.with_flat_ranges() {
            if flat.get(range)?.iter().any(|v| !v.is_finite()) {
                return Some(&p.name);
            }
        }
        None
    }

    /// Fails, naming the parameter, unless every value is finite: what is
    /// saved, published or loaded must be a usable policy.
    pub fn check_finite(&self) -> Result<()> {
        match self.first_non_finite(&self.to_flat()?) {
            Some(name) => candle_core::bail!("parameter `{name}` holds a non-finite value (NaN or infinity)"),
            None => Ok(()),
        }
    }

    /// The gradients of every parameter as one flat vector (zero where a
    /// parameter got none).
    pub fn flat_grads(&self, grads: &candle_core::backprop::GradStore) -> Result<Vec<f32>> {
        let mut flat = Vec::with_capacity(self.len());
        for p in &self.params {
            match grads.get(p.var.as_tensor()) {
                Some(g) => flat.extend(g.flatten_all()?.to_vec1::<f32>()?),
                None => flat.extend(std::iter::repeat_n(0.0, p.var.elem_count())),
            }
        }
        Ok(flat)
    }
}

/// Xavier-uniform values for a `[fan_out, fan_in]` weight.
pub fn xavier_uniform(rng: &mut Pcg64Mcg, fan_out: usize, fan_in: usize) -> Vec<f32> {
    let a = (6.0 / (fan_in + fan_out) as f64).sqrt() as f32;
    (0..fan_out * fan_in).map(|_| rng.random_range(-a..a)).collect()
}

/// An orthogonal `[rows, cols]` matrix scaled by `gain`, as
/// `torch.nn.init.orthogonal_`: the Q of a Gaussian matrix's QR, with the
/// signs of R's diagonal folded in.
pub fn orthogonal(rng: &mut Pcg64Mcg, rows: usize, cols: usize, gain: f32) -> Vec<f32> {
    // Orthonormalise the vectors of the longer side of the matrix.
    let (n, m) = if rows < cols { (rows, cols) } else { (cols, rows) };
    let mut q: Vec<Vec<f64>> = (0..n)
        .map(|_| (0..m).map(|_| rng.sample::<f64, _>(StandardNormal)).collect())
        .collect();
    for i in 0..n {
        let (done, rest) = q.split_at_mut(i);
        let qi = &mut rest[0];
        for qj in done.iter() {
            let dot: f64 = qi.iter().zip(qj).map(|(a, b)| a * b).sum();
            for (a, b) in qi.iter_mut().zip(qj) {
                *a -= dot * b;
            }
        }
        let norm = qi.iter().map(|v| v * v).sum::<f64>().sqrt();
        for v in qi.iter_mut() {
            *v /= norm;
        }
    }
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let v = if rows < cols { q[r][c] } else { q[c][r] };
            out[r * cols + c] = (v * gain as f64) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn act_values_are_kept_until_a_parameter_changes() {
        let mut a = ParamSet::default();
        a.add("w", vec![1.0, 2.0], &[2]).unwrap();
        let kept = ActValues::new(&a);
        let builds = std::cell::Cell::new(0);
        let get = || {
            kept.get(|| {
                builds.set(builds.get() + 1);
                Tensor::new(a.to_flat()?, &Device::Cpu)
            })
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
        };
        assert_eq!(get(), [1.0, 2.0]);
        assert_eq!(get(), [1.0, 2.0]);
        assert_eq!(builds.get(), 1, "kept while nothing changed");
        a.set_flat(&[3.0, 4.0]).unwrap();
        assert_eq!(get(), [3.0, 4.0], "rebuilt after the change");
        assert_eq!(builds.get(), 2);
        // Another model's changes leave them; a clone's are this model's.
        let mut b = ParamSet::default();
        b.add("v", vec![0.0], &[1]).unwrap();
        b.set_flat(&[5.0]).unwrap();
        get();
        assert_eq!(builds.get(), 2);
        a.clone().set_flat(&[6.0, 7.0]).unwrap();
        assert_eq!(get(), [6.0, 7.0]);
        assert_eq!(builds.get(), 3);
    }

    use super::*;
    use rand::SeedableRng;

    #[test]
    fn orthogonal_rows_or_columns_are_orthonormal() {
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        for (rows, cols) in [(64, 40), (2, 64), (64, 64), (1, 64)] {
            let w = orthogonal(&mut rng, rows, cols, 1.0);
            let (n, m) = if rows < cols { (rows, cols) } else { (cols, rows) };
            let at = |i: usize, k: usize| if rows < cols { w[i * cols + k] } else { w[k * cols + i] } as f64;
            for i in 0..n {
                for j in 0..n {
                    let dot: f64 = (0..m).map(|k| at(i, k) * at(j, k)).sum();
                    let expected = if i == j { 1.0 } else { 0.0 };
                    assert!((dot - expected).abs() < 1e-5, "{rows}x{cols} ({i},{j}) {dot}");
                }
            }
        }
    }

    #[test]
    fn flat_round_trips_and_the_layout_hash_names_the_layout() {
        let mut a = ParamSet::default();
        a.add("w", vec![1.0, 2.0, 3.0, 4.0], &[2, 2]).unwrap();
        a.add("b", vec![5.0], &[1]).unwrap();
        assert_eq!(a.to_flat().unwrap(), vec![1.0, 2.0, 3.0, 4.0, 5.0]);
        a.set_flat(&[9.0, 8.0, 7.0, 6.0, 5.5]).unwrap();
        assert_eq!(a.to_flat().unwrap(), vec![9.0, 8.0, 7.0, 6.0, 5.5]);
        assert!(a.set_flat(&[1.0]).is_err());
        let mut b = ParamSet::default();
        b.add("w", vec![0.0; 4], &[4, 1]).unwrap();
        b.add("b", vec![0.0], &[1]).unwrap();
        assert_ne!(a.layout_hash(), b.layout_hash());
    }

    #[test]
    fn a_non_finite_value_is_found_by_its_parameter_name() {
        let mut a = ParamSet::default();
        a.add("w", vec![1.0, 2.0], &[2]).unwrap();
        a.add("b", vec![3.0], &[1]).unwrap();
        assert_eq!(a.first_non_finite(&[1.0, 2.0, 3.0]), None);
        a.check_finite().unwrap();
        assert_eq!(a.first_non_finite(&[1.0, 2.0, f32::NAN]), Some("b"));
        assert_eq!(a.first_non_finite(&[f32::INFINITY, 2.0, 3.0]), Some("w"));
        a.set_flat(&[1.0, f32::NEG_INFINITY, 0.0]).unwrap();
        let err = a.check_finite().unwrap_err().to_string();
        assert!(err.contains("`w`"), "{err}");
    }
}
