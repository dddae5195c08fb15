//! GAT (every layer and the Eq. 19 readout) as one candle custom op with a
//! hand-written backward, eight graphs side by side in `wide::f32x8` lanes.
//!
//! Per layer: the heads' projections `z_v = W h_v`, the attention of
//! [`crate::gat`] (its scores, softmax, weighted sum and heads' merge, the
//! same group functions its own op runs), the bias and the activation; then
//! the readout of [`crate::fused`]. Op by op in candle, the projection and
//! the bias and activation of a layer were a dozen tensors of the whole
//! minibatch, each allocated and walked again by its backward. The
//! arithmetic is the one of [`crate::gat::Gat::embed`] and is tested against
//! it value for value and gradient for gradient; the projection sums in
//! order without fused multiply-adds, where `gemm` uses them, so a value may
//! differ from the op-by-op one in its last bits.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use shm_types::NODE_FEATURES;
use wide::f32x8 as V;

use crate::config::Activation;
use crate::fused::{eq19_readout, eq19_readout_back, matvec_acc};
use crate::gat::{Dims, GatAttention, GroupAttention, VectorGrads, Vectors};
use crate::lanes::{fma_lanes, fma_scalar, load_vectors, L, LANES, ZERO};

/// One layer's place in the flat parameters: its projection `[H * F, in]`
/// (row-major), the attention vectors' halves `[H, F]` for the source and
/// the destination, and the bias `[width]`, in the order of
/// [`crate::gat::GatLayer`]'s fields.
#[derive(Debug, Clone, Copy)]
struct LayerShape {
    inp: usize,
    heads: usize,
    out: usize,
    concat: bool,
    offset: usize,
}

impl LayerShape {
    fn hf(&self) -> usize {
        self.heads * self.out
    }
    fn width(&self) -> usize {
        if self.concat {
            self.hf()
        } else {
            self.out
        }
    }
    fn a_src(&self) -> usize {
        self.offset + self.hf() * self.inp
    }
    fn a_dst(&self) -> usize {
        self.a_src() + self.hf()
    }
    fn bias(&self) -> usize {
        self.a_dst() + self.hf()
    }
    fn len(&self) -> usize {
        self.hf() * self.inp + 2 * self.hf() + self.width()
    }
    fn dims(&self, n: usize) -> Dims {
        Dims {
            n,
            h: self.heads,
            f: self.out,
        }
    }
    fn vectors<'a>(&self, p: &'a [f32]) -> Vectors<'a> {
        Vectors {
            src: &p[self.a_src()..self.a_dst()],
            dst: &p[self.a_dst()..self.bias()],
        }
    }
}

/// The fused GAT: `(params, nodes [B, N, 6], unused [B, N, N]) -> [B, 5F]`
/// (the third input, the batch's attention, keeps the op's shape of
/// [`crate::fused`]; GAT learns its own).
#[derive(Debug, Clone)]
pub struct FusedGat {
    layers: Vec<LayerShape>,
    activation: Activation,
    /// The forward pass's groups, kept for the backward of the same call.
    cache: std::sync::Arc<std::sync::Mutex<Option<Vec<Group>>>>,
}

/// One group of up to eight graphs and what its backward needs.
#[derive(Debug)]
struct Group {
    n: usize,
    /// Layer inputs `h[layer][node * in + k]`, and the last layer's output.
    h: Vec<Vec<V>>,
    /// Per layer: the projections `z[node * H * F + head * F + j]`.
    z: Vec<Vec<V>>,
    /// Per layer: the attention.
    attention: Vec<GroupAttention>,
    readout: Vec<L>,
    argmax: Vec<[usize; LANES]>,
    argmin: Vec<[usize; LANES]>,
}

impl FusedGat {
    /// The op for layers of the given output sizes and heads (hidden layers
    /// concatenate their heads, the last averages them).
    pub fn new(sizes: &[usize], heads: usize, activation: Activation) -> Self {
        let mut layers = Vec::new();
        let (mut inp, mut offset) = (NODE_FEATURES, 0);
        for (l, &out) in sizes.iter().enumerate() {
            let shape = LayerShape {
                inp,
                heads,
                out,
                concat: l + 1 < sizes.len(),
                offset,
            };
            offset += shape.len();
            inp = shape.width();
            layers.push(shape);
        }
        Self {
            layers,
            activation,
            cache: Default::default(),
        }
    }

    /// Number of parameters the op expects.
    pub fn param_count(&self) -> usize {
        self.layers.iter().map(LayerShape::len).sum()
    }

    /// Applies the op.
    pub fn apply(&self, params: &Tensor, nodes: &Tensor, attention: &Tensor) -> Result<Tensor> {
        let op = Self {
            cache: Default::default(),
            ..self.clone()
        };
        params
            .contiguous()?
            .apply_op3(&nodes.contiguous()?, &attention.contiguous()?, op)
    }

    fn last_out(&self) -> usize {
        self.layers.last().map_or(NODE_FEATURES, |l| l.out)
    }

    fn activate(&self, x: V) -> V {
        match self.activation {
            Activation::Relu => x.max(V::ZERO),
            Activation::Tanh => V::new(x.to_array().map(crate::ops::tanh_approx)),
        }
    }

    /// [`FusedGat::forward_group`], compiled for AVX2 where the CPU has it;
    /// the arithmetic, and so every result, is the same on either path.
    fn forward_group_fast(&self, p: &[f32], nodes: &[f32], b: usize, n: usize, first: usize) -> Group {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { self.forward_group_avx2(p, nodes, b, n, first) };
        }
        self.forward_group(p, nodes, b, n, first)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn forward_group_avx2(&self, p: &[f32], nodes: &[f32], b: usize, n: usize, first: usize) -> Group {
        self.forward_group(p, nodes, b, n, first)
    }

    /// [`FusedGat::backward_group`], compiled for AVX2 where the CPU has it.
    fn backward_group_fast(&self, p: &[f32], g: &Group, dr: &[L], dp: &mut [V]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { self.backward_group_avx2(p, g, dr, dp) };
        }
        self.backward_group(p, g, dr, dp)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn backward_group_avx2(&self, p: &[f32], g: &Group, dr: &[L], dp: &mut [V]) {
        self.backward_group(p, g, dr, dp)
    }

    /// Loads graphs `first..first + 8` (zero-padded past `b`) and runs the forward pass.
    #[inline(always)]
    fn forward_group(&self, p: &[f32], nodes: &[f32], b: usize, n: usize, first: usize) -> Group {
        let (mut scratch, mut h0) = (Vec::new(), Vec::new());
        load_vectors(nodes, b, n * NODE_FEATURES, first, &mut scratch, &mut h0);
        let mut h = vec![h0];
        let (mut zs, mut attention) = (Vec::new(), Vec::new());
        for shape in &self.layers {
            let (inp, hf) = (shape.inp, shape.hf());
            let x = h.last().expect("the input");
            let w = &p[shape.offset..shape.a_src()];
            let mut z = vec![V::ZERO; n * hf];
            {
                // The dense kernels of `fused` on the same lanes as plain
                // arrays, which the compiler vectorises eight wide under AVX2
                // (`wide`'s own vectors there run as two halves).
                let (zl, xl) = (lanes_mut(&mut z), lanes(x));
                for v in 0..n {
                    matvec_acc(
                        &mut zl[v * hf..(v + 1) * hf],
                        w,
                        &xl[v * inp..(v + 1) * inp],
                        inp,
                        None,
                    );
                }
            }
            let (mut merged, att) =
                GatAttention::new(shape.concat).forward_group(&z, shape.vectors(p), shape.dims(n));
            let width = shape.width();
            let bias = &p[shape.bias()..shape.bias() + width];
            for row in merged.chunks_exact_mut(width) {
                for (y, &bj) in row.iter_mut().zip(bias) {
                    *y = self.activate(*y + V::splat(bj));
                }
            }
            zs.push(z);
            attention.push(att);
            h.push(merged);
        }
        let last: Vec<L> = h
            .last()
            .expect("the output")
            .iter()
            .map(|x| x.to_array())
            .collect();
        let (readout, argmax, argmin) = eq19_readout(&last, n, self.last_out());
        Group {
            n,
            h,
            z: zs,
            attention,
            readout,
            argmax,
            argmin,
        }
    }

    /// Accumulates the parameter gradients of one group into `dp` (lanes).
    #[inline(always)]
    fn backward_group(&self, p: &[f32], g: &Group, dr: &[L], dp: &mut [V]) {
        let (f, n) = (self.last_out(), g.n);
        let mut dh_last = vec![ZERO; n * f];
        eq19_readout_back(dr, &g.argmax, &g.argmin, n, f, &mut dh_last);
        let mut dh: Vec<V> = dh_last.iter().map(|&x| V::new(x)).collect();
        for (li, shape) in self.layers.iter().enumerate().rev() {
            let (inp, hf, width) = (shape.inp, shape.hf(), shape.width());
            let (x, y) = (&g.h[li], &g.h[li + 1]);
            // Through the activation.
            for (d, &y) in dh.iter_mut().zip(y) {
                *d = match self.activation {
                    Activation::Relu => y.simd_gt(V::ZERO).select(*d, V::ZERO),
                    Activation::Tanh => *d * (V::ONE - y * y),
                };
            }
            for row in dh.chunks_exact(width) {
                for (db, &d) in dp[shape.bias()..shape.bias() + width].iter_mut().zip(row) {
                    *db += d;
                }
            }
            // Through the attention, to the projections and the attention vectors.
            let mut grads = VectorGrads {
                src: vec![V::ZERO; hf],
                dst: vec![V::ZERO; hf],
            };
            let dz = GatAttention::new(shape.concat).backward_group(
                &g.z[li],
                &g.attention[li],
                &dh,
                shape.vectors(p),
                shape.dims(n),
                &mut grads,
            );
            for (d, s) in dp[shape.a_src()..shape.a_dst()].iter_mut().zip(&grads.src) {
                *d += *s;
            }
            for (d, s) in dp[shape.a_dst()..shape.bias()].iter_mut().zip(&grads.dst) {
                *d += *s;
            }
            // Through the projection: the weight's gradient summed over the
            // nodes in a register, and the input's where one is wanted (none
            // for the first layer, whose input is data).
            let (dzl, xl) = (lanes(&dz), lanes(x));
            let dw = lanes_mut(&mut dp[shape.offset..shape.a_src()]);
            for r in 0..hf {
                for i in 0..inp {
                    let mut acc = dw[r * inp + i];
                    for v in 0..n {
                        fma_lanes(&mut acc, &dzl[v * hf + r], &xl[v * inp + i]);
                    }
                    dw[r * inp + i] = acc;
                }
            }
            if li == 0 {
                break;
            }
            let w = &p[shape.offset..shape.a_src()];
            let mut dx = vec![V::ZERO; n * inp];
            let dxl = lanes_mut(&mut dx);
            for v in 0..n {
                let dzv = &dzl[v * hf..(v + 1) * hf];
                for (i, dxi) in dxl[v * inp..(v + 1) * inp].iter_mut().enumerate() {
                    let mut acc = ZERO;
                    for (r, d) in dzv.iter().enumerate() {
                        fma_scalar(&mut acc, w[r * inp + i], d);
                    }
                    *dxi = acc;
                }
            }
            dh = dx;
        }
    }
}

/// Vectors as plain lane arrays (the same bytes).
#[inline(always)]
fn lanes(v: &[V]) -> &[L] {
    bytemuck::cast_slice(v)
}

/// [`lanes`], mutable.
#[inline(always)]
fn lanes_mut(v: &mut [V]) -> &mut [L] {
    bytemuck::cast_slice_mut(v)
}

impl CustomOp3 for FusedGat {
    fn name(&self) -> &'static str {
        "fused-gat"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        _s3: &CpuStorage,
        _l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let slice = |s, l| crate::ops::f32_slice(s, l, "fused-gat");
        let (p, nodes) = (slice(s1, l1)?, slice(s2, l2)?);
        let (b, n, _) = l2.shape().dims3()?;
        if p.len() != self.param_count() || n < 3 {
            candle_core::bail!(
                "fused-gat: {} parameters for {}, graphs {:?}",
                p.len(),
                self.param_count(),
                l2.dims()
            );
        }
        let width = 5 * self.last_out();
        let mut out = vec![0.0f32; b * width];
        let mut groups = Vec::with_capacity(b.div_ceil(LANES));
        for first in (0..b).step_by(LANES) {
            let g = self.forward_group_fast(p, nodes, b, n, first);
            for l in 0..LANES.min(b - first) {
                for (k, v) in g.readout.iter().enumerate() {
                    out[(first + l) * width + k] = v[l];
                }
            }
            groups.push(g);
        }
        *self.cache.lock().expect("the cache lock") = Some(groups);
        Ok((CpuStorage::F32(out), Shape::from((b, width))))
    }

    fn bwd(
        &self,
        params: &Tensor,
        nodes: &Tensor,
        _attention: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let p = params.to_vec1::<f32>()?;
        let (b, n, _) = nodes.dims3()?;
        let gr = grad.flatten_all()?.to_vec1::<f32>()?;
        let width = 5 * self.last_out();
        let cached = self.cache.lock().expect("the cache lock").take();
        let groups = match cached.filter(|c| c.len() == b.div_ceil(LANES)) {
            Some(groups) => groups,
            // No forward pass of this op to reuse: redo it.
            None => {
                let nodes_v = nodes.flatten_all()?.to_vec1::<f32>()?;
                (0..b)
                    .step_by(LANES)
                    .map(|first| self.forward_group_fast(&p, &nodes_v, b, n, first))
                    .collect()
            }
        };
        let mut dp = vec![V::ZERO; p.len()];
        let mut dr = vec![ZERO; width];
        for (g, first) in groups.into_iter().zip((0..b).step_by(LANES)) {
            dr.iter_mut().for_each(|d| *d = ZERO);
            for l in 0..LANES.min(b - first) {
                for (k, d) in dr.iter_mut().enumerate() {
                    d[l] = gr[(first + l) * width + k];
                }
            }
            self.backward_group_fast(&p, &g, &dr, &mut dp);
        }
        // Lanes past the batch carry a zero gradient, hence zero sums.
        let flat: Vec<f32> = dp.iter().map(|x| x.to_array().iter().sum()).collect();
        Ok((
            Some(Tensor::from_vec(flat, p.len(), params.device())?),
            None,
            None,
        ))
    }
}
