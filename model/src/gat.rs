//! GAT (SPEC section 7 baseline): attention learned from the embeddings
//! instead of FAM's, over every node of the (complete) scene graph and
//! itself, with several heads.
//!
//! Per head `k`: `z_v = W_k h_v`, `e_vu = LeakyReLU_0.2(a_k . [z_u || z_v])`,
//! `alpha_vu = softmax_v(e_vu)`, `h'_u = sum_v alpha_vu z_v`. Hidden layers
//! concatenate their heads (width `heads x size`), the last one averages
//! them (width `size`, so that the readout matches the other models); a
//! bias and the activation follow.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rand::Rng;
use rand_pcg::Pcg64Mcg;
use shm_types::NODE_FEATURES;

use crate::batch::GraphBatch;
use crate::config::{Activation, ModelConfig};
use crate::ops;
use crate::params::{xavier_uniform, ParamSet};

/// One multi-head attention layer.
#[derive(Debug, Clone)]
pub struct GatLayer {
    /// `[heads * out, in]`: every head's projection.
    pub w: Tensor,
    /// `[heads, out]`: the attention vector's half for the source.
    pub a_src: Tensor,
    /// `[heads, out]`: the attention vector's half for the destination.
    pub a_dst: Tensor,
    /// `[width]`.
    pub bias: Tensor,
    heads: usize,
    out: usize,
    concat: bool,
}

/// The GAT layers.
#[derive(Debug, Clone)]
pub struct Gat {
    /// Input first.
    pub layers: Vec<GatLayer>,
    activation: Activation,
}

impl Gat {
    /// Builds the layers of `cfg` under `gat.`.
    pub fn new(params: &mut ParamSet, rng: &mut Pcg64Mcg, cfg: &ModelConfig) -> Result<Self> {
        let heads = cfg.gat_heads;
        let mut layers = Vec::new();
        let mut inp = NODE_FEATURES;
        for (l, &out) in cfg.gnn_sizes.iter().enumerate() {
            let concat = l + 1 < cfg.gnn_sizes.len();
            let name = format!("gat.{l}");
            let w = params.add(
                format!("{name}.weight"),
                xavier_uniform(rng, heads * out, inp),
                &[heads * out, inp],
            )?;
            // Xavier-uniform over the `[1, 2 * out]` attention vector of each head.
            let bound = (6.0 / (1 + 2 * out) as f64).sqrt() as f32;
            let mut att = || -> Vec<f32> {
                (0..heads * out)
                    .map(|_| rng.random_range(-bound..bound))
                    .collect()
            };
            let a_src = params.add(format!("{name}.att_src"), att(), &[heads, out])?;
            let a_dst = params.add(format!("{name}.att_dst"), att(), &[heads, out])?;
            let width = if concat { heads * out } else { out };
            let bias = params.add(format!("{name}.bias"), vec![0.0; width], &[width])?;
            layers.push(GatLayer {
                w,
                a_src,
                a_dst,
                bias,
                heads,
                out,
                concat,
            });
            inp = width;
        }
        Ok(Self {
            layers,
            activation: cfg.activation,
        })
    }

    /// The last layer's width.
    pub fn out(&self) -> usize {
        self.layers.last().map_or(NODE_FEATURES, |l| l.out)
    }

    /// The node embeddings `[B, N, F]`.
    pub fn embed(&self, batch: &GraphBatch) -> Result<Tensor> {
        let mut h = batch.nodes.clone();
        for layer in &self.layers {
            let pre = layer.forward(&h)?;
            h = match self.activation {
                Activation::Relu => pre.relu()?,
                Activation::Tanh => ops::fast_tanh(&pre)?,
            };
        }
        Ok(h)
    }
}

impl GatLayer {
    /// `[B, N, in] -> [B, N, width]`, before the activation.
    pub fn forward(&self, h: &Tensor) -> Result<Tensor> {
        let (b, n, inp) = h.dims3()?;
        let (heads, out) = (self.heads, self.out);
        let z = h
            .reshape((b * n, inp))?
            .matmul(&self.w.t()?)?
            .reshape((b, n, heads, out))?;
        let mixed = z.apply_op3(
            &self.a_src.contiguous()?,
            &self.a_dst.contiguous()?,
            GatAttention::default(),
        )?;
        let merged = if self.concat {
            mixed.reshape((b, n, heads * out))?
        } else {
            mixed.mean(2)?
        };
        merged.broadcast_add(&self.bias)
    }
}

/// Scores, softmax over the sources and the weighted sum of one GAT layer in
/// one pass (candle's broadcasts over `[B, N, N, heads, F]` were 20 times
/// slower): `(z [B, N, H, F], a_src [H, F], a_dst [H, F]) -> [B, N, H, F]`,
/// with a hand-written backward for all three.
#[derive(Default)]
struct GatAttention {
    /// The forward pass's attention of every graph, for the backward of the
    /// same application (each application builds its own op).
    cache: std::sync::Mutex<Option<Vec<GraphAttention>>>,
}

/// One graph's `(alpha, e)`, as [`gat_alpha`] returns them.
type GraphAttention = (Vec<f32>, Vec<f32>);

/// The attention of one graph: `alpha[(v * n + u) * h + k]` and the raw
/// scores `e` (for the LeakyReLU's slope in the backward).
fn gat_alpha(z: &[f32], a_src: &[f32], a_dst: &[f32], n: usize, h: usize, f: usize) -> (Vec<f32>, Vec<f32>) {
    let score = |a: &[f32], v: usize, k: usize| -> f32 {
        (0..f).map(|j| a[k * f + j] * z[(v * h + k) * f + j]).sum()
    };
    let mut e = vec![0.0f32; n * n * h];
    let mut alpha = vec![0.0f32; n * n * h];
    for k in 0..h {
        let src: Vec<f32> = (0..n).map(|v| score(a_src, v, k)).collect();
        for u in 0..n {
            let dst = score(a_dst, u, k);
            let mut top = f32::MIN;
            for v in 0..n {
                let x = src[v] + dst;
                e[(v * n + u) * h + k] = x;
                top = top.max(if x > 0.0 { x } else { 0.2 * x });
            }
            let mut total = 0.0;
            for v in 0..n {
                let x = e[(v * n + u) * h + k];
                let w = ((if x > 0.0 { x } else { 0.2 * x }) - top).exp();
                alpha[(v * n + u) * h + k] = w;
                total += w;
            }
            for v in 0..n {
                alpha[(v * n + u) * h + k] /= total;
            }
        }
    }
    (alpha, e)
}

impl CustomOp3 for GatAttention {
    fn name(&self) -> &'static str {
        "gat-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let z = ops::f32_slice(s1, l1, self.name())?;
        let (a_src, a_dst) = (
            ops::f32_slice(s2, l2, self.name())?,
            ops::f32_slice(s3, l3, self.name())?,
        );
        let (b, n, h, f) = l1.shape().dims4()?;
        if l2.dims() != [h, f] || l3.dims() != [h, f] {
            candle_core::bail!(
                "gat-attention: z {:?}, a_src {:?}, a_dst {:?}",
                l1.dims(),
                l2.dims(),
                l3.dims()
            );
        }
        let per = n * h * f;
        let mut out = vec![0.0f32; b * per];
        let mut cache = Vec::with_capacity(b);
        for g in 0..b {
            let zg = &z[g * per..(g + 1) * per];
            let (alpha, e) = gat_alpha(zg, a_src, a_dst, n, h, f);
            let o = &mut out[g * per..(g + 1) * per];
            for v in 0..n {
                for u in 0..n {
                    for k in 0..h {
                        let w = alpha[(v * n + u) * h + k];
                        let zrow = &zg[(v * h + k) * f..(v * h + k + 1) * f];
                        let orow = &mut o[(u * h + k) * f..(u * h + k + 1) * f];
                        for (acc, &x) in orow.iter_mut().zip(zrow) {
                            *acc += w * x;
                        }
                    }
                }
            }
            cache.push((alpha, e));
        }
        *self.cache.lock().expect("the cache lock") = Some(cache);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        z: &Tensor,
        a_src: &Tensor,
        a_dst: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, n, h, f) = z.dims4()?;
        let zs = z.flatten_all()?.to_vec1::<f32>()?;
        let (asrc, adst) = (
            a_src.flatten_all()?.to_vec1::<f32>()?,
            a_dst.flatten_all()?.to_vec1::<f32>()?,
        );
        let gs = grad.flatten_all()?.to_vec1::<f32>()?;
        let per = n * h * f;
        let mut dz = vec![0.0f32; b * per];
        let (mut da_src, mut da_dst) = (vec![0.0f32; h * f], vec![0.0f32; h * f]);
        let mut dalpha = vec![0.0f32; n * n * h];
        let cached = self
            .cache
            .lock()
            .expect("the cache lock")
            .take()
            .filter(|c| c.len() == b);
        for g in 0..b {
            let zg = &zs[g * per..(g + 1) * per];
            let gg = &gs[g * per..(g + 1) * per];
            let dzg = &mut dz[g * per..(g + 1) * per];
            let computed;
            let (alpha, e) = match &cached {
                Some(c) => (&c[g].0, &c[g].1),
                None => {
                    computed = gat_alpha(zg, &asrc, &adst, n, h, f);
                    (&computed.0, &computed.1)
                }
            };
            // Through the weighted sum: to z directly and to alpha.
            for v in 0..n {
                for u in 0..n {
                    for k in 0..h {
                        let i = (v * n + u) * h + k;
                        let (zr, gr) = ((v * h + k) * f, (u * h + k) * f);
                        let (zrow, grow) = (&zg[zr..zr + f], &gg[gr..gr + f]);
                        let mut d = 0.0;
                        for ((dz, &x), &gv) in dzg[zr..zr + f].iter_mut().zip(zrow).zip(grow) {
                            *dz += alpha[i] * gv;
                            d += x * gv;
                        }
                        dalpha[i] = d;
                    }
                }
            }
            // Through the softmax over v and the LeakyReLU, to the two scores.
            let mut ds_src = vec![0.0f32; n * h];
            let mut ds_dst = vec![0.0f32; n * h];
            for u in 0..n {
                for k in 0..h {
                    let dot: f32 = (0..n)
                        .map(|v| alpha[(v * n + u) * h + k] * dalpha[(v * n + u) * h + k])
                        .sum();
                    for v in 0..n {
                        let i = (v * n + u) * h + k;
                        let slope = if e[i] > 0.0 { 1.0 } else { 0.2 };
                        let de = alpha[i] * (dalpha[i] - dot) * slope;
                        ds_src[v * h + k] += de;
                        ds_dst[u * h + k] += de;
                    }
                }
            }
            // Through the scores s = a . z.
            for v in 0..n {
                for k in 0..h {
                    for j in 0..f {
                        let zi = (v * h + k) * f + j;
                        da_src[k * f + j] += ds_src[v * h + k] * zg[zi];
                        da_dst[k * f + j] += ds_dst[v * h + k] * zg[zi];
                        dzg[zi] += ds_src[v * h + k] * asrc[k * f + j] + ds_dst[v * h + k] * adst[k * f + j];
                    }
                }
            }
        }
        let dev = z.device();
        Ok((
            Some(Tensor::from_vec(dz, (b, n, h, f), dev)?),
            Some(Tensor::from_vec(da_src, (h, f), dev)?),
            Some(Tensor::from_vec(da_dst, (h, f), dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The fused attention's gradients against central differences.
    #[test]
    fn the_attention_gradient_checks() {
        let dev = Device::Cpu;
        let (b, n, h, f) = (2, 4, 3, 2);
        let v = |i: usize, salt: usize| ((i * 7919 + salt * 104729) % 1000) as f32 / 500.0 - 1.0;
        let z0: Vec<f32> = (0..b * n * h * f).map(|i| v(i, 1)).collect();
        let s0: Vec<f32> = (0..h * f).map(|i| v(i, 2)).collect();
        let d0: Vec<f32> = (0..h * f).map(|i| v(i, 3)).collect();
        let weights: Vec<f32> = (0..b * n * h * f).map(|i| v(i, 4)).collect();
        let wt = Tensor::from_vec(weights, (b, n, h, f), &dev).unwrap();
        let loss = |z: &Tensor, s: &Tensor, d: &Tensor| -> Tensor {
            (z.apply_op3(s, d, GatAttention::default()).unwrap() * &wt)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let (z, s, d) = (
            Var::from_vec(z0.clone(), (b, n, h, f), &dev).unwrap(),
            Var::from_vec(s0.clone(), (h, f), &dev).unwrap(),
            Var::from_vec(d0.clone(), (h, f), &dev).unwrap(),
        );
        let grads = loss(z.as_tensor(), s.as_tensor(), d.as_tensor())
            .backward()
            .unwrap();
        let eps = 1e-2f32;
        for (which, x0, shape) in [
            (0, &z0, vec![b, n, h, f]),
            (1, &s0, vec![h, f]),
            (2, &d0, vec![h, f]),
        ] {
            let var = [&z, &s, &d][which];
            let analytic = grads
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for i in 0..x0.len() {
                let at = |delta: f32| -> f32 {
                    let mut x = x0.clone();
                    x[i] += delta;
                    let t = Tensor::from_vec(x, shape.as_slice(), &dev).unwrap();
                    let mut args = [
                        z.as_tensor().clone(),
                        s.as_tensor().clone(),
                        d.as_tensor().clone(),
                    ];
                    args[which] = t;
                    loss(&args[0], &args[1], &args[2]).to_scalar::<f32>().unwrap()
                };
                let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
                assert!(
                    (numeric - analytic[i]).abs() < 2e-2 * (1.0 + numeric.abs()),
                    "input {which}, [{i}]: numeric {numeric}, analytic {}",
                    analytic[i]
                );
            }
        }
    }
}
