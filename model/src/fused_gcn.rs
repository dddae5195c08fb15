//! GCN and FAM-GCN (every layer and the Eq. 19 readout) as one candle custom
//! op with a hand-written backward, eight graphs side by side in the lanes of
//! `[f32; 8]`, as [`crate::fused`] runs FAM-HGNN.
//!
//! A layer is `h'_u = act(W sum_v A_vu h_v + b)` with `A` the normalised
//! adjacency of [`crate::gcn::normalised_adjacency`] (self-loops included), an
//! input of the op like the attention of the typed networks. The arithmetic is
//! the one of [`crate::gcn::Gcn::embed`], op by op in candle, and is tested
//! against it value for value and gradient for gradient; the sums over the
//! sources run in the same order, the dense layers' in the order of
//! [`crate::fused`]'s kernels rather than `gemm`'s, so a value may differ from
//! the op-by-op one in its last bits.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use shm_types::NODE_FEATURES;

use crate::config::Activation;
use crate::fused::{
    add_bias, eq19_readout, eq19_readout_back, linear_back, matvec_acc, wanted, weighted_rows_acc, zeroed,
};
use crate::lanes::{L, LANES, ZERO};

/// One layer's place in the flat parameters (`Dense::flat` of the layers:
/// the weight `[out, in]` row-major, then the bias).
#[derive(Debug, Clone, Copy)]
struct LayerShape {
    inp: usize,
    out: usize,
    offset: usize,
}

impl LayerShape {
    fn bias(&self) -> usize {
        self.offset + self.out * self.inp
    }
    fn len(&self) -> usize {
        self.out * self.inp + self.out
    }
}

/// The fused GCN: `(params, nodes [B, N, 6], adjacency [B, N, N]) -> [B, 5F]`.
#[derive(Debug, Clone)]
pub struct FusedGcn {
    layers: Vec<LayerShape>,
    activation: Activation,
    /// The forward pass's groups, kept for the backward of the same call
    /// (each application gets its own op, hence its own cache).
    cache: std::sync::Arc<std::sync::Mutex<Option<Vec<Group>>>>,
}

/// One group of up to eight graphs and what its backward needs.
#[derive(Debug)]
struct Group {
    n: usize,
    /// The normalised adjacency, `a[src * n + dst]`.
    a: Vec<L>,
    /// Layer inputs `h[layer][node * f + k]`, and the last layer's output.
    /// (Both activations' derivatives follow from the output.)
    h: Vec<Vec<L>>,
    /// Per layer: the propagated inputs `sum_v A_vu h_v`, `[node * inp + k]`.
    agg: Vec<Vec<L>>,
    readout: Vec<L>,
    argmax: Vec<[usize; LANES]>,
    argmin: Vec<[usize; LANES]>,
}

/// The backward pass's working buffers, reused from group to group.
#[derive(Debug, Default)]
struct BackScratch {
    dh: Vec<L>,
    dpre: Vec<L>,
    dh_in: Vec<L>,
    dagg: Vec<L>,
}

impl FusedGcn {
    /// The op for layers of the given output sizes.
    pub fn new(sizes: &[usize], activation: Activation) -> Self {
        let mut layers = Vec::new();
        let (mut inp, mut offset) = (NODE_FEATURES, 0);
        for &out in sizes {
            let l = LayerShape { inp, out, offset };
            offset += l.len();
            layers.push(l);
            inp = out;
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
    pub fn apply(&self, params: &Tensor, nodes: &Tensor, adjacency: &Tensor) -> Result<Tensor> {
        let op = Self {
            cache: Default::default(),
            ..self.clone()
        };
        params
            .contiguous()?
            .apply_op3(&nodes.contiguous()?, &adjacency.contiguous()?, op)
    }

    fn last_out(&self) -> usize {
        self.layers.last().map_or(NODE_FEATURES, |l| l.out)
    }

    /// [`FusedGcn::forward_group`], compiled for AVX2 where the CPU has it;
    /// the arithmetic, and so every result, is the same on either path.
    fn forward_group_fast(
        &self,
        p: &[f32],
        nodes: &[f32],
        adj: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { self.forward_group_avx2(p, nodes, adj, b, n, first) };
        }
        self.forward_group(p, nodes, adj, b, n, first)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn forward_group_avx2(
        &self,
        p: &[f32],
        nodes: &[f32],
        adj: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        self.forward_group(p, nodes, adj, b, n, first)
    }

    /// [`FusedGcn::backward_group`], compiled for AVX2 where the CPU has it.
    fn backward_group_fast(&self, p: &[f32], g: &Group, dr: &[L], dp: &mut [L], scratch: &mut BackScratch) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { self.backward_group_avx2(p, g, dr, dp, scratch) };
        }
        self.backward_group(p, g, dr, dp, scratch)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn backward_group_avx2(
        &self,
        p: &[f32],
        g: &Group,
        dr: &[L],
        dp: &mut [L],
        scratch: &mut BackScratch,
    ) {
        self.backward_group(p, g, dr, dp, scratch)
    }

    /// Loads graphs `first..first + 8` (zero-padded past `b`) and runs the forward pass.
    #[inline(always)]
    fn forward_group(
        &self,
        p: &[f32],
        nodes: &[f32],
        adj: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        let nf = n * NODE_FEATURES;
        let mut h0 = vec![ZERO; nf];
        let mut a = vec![ZERO; n * n];
        for l in 0..LANES.min(b - first) {
            let g = first + l;
            for (k, v) in nodes[g * nf..(g + 1) * nf].iter().enumerate() {
                h0[k][l] = *v;
            }
            for (k, v) in adj[g * n * n..(g + 1) * n * n].iter().enumerate() {
                a[k][l] = *v;
            }
        }
        let mut h = vec![h0];
        let mut aggs = Vec::with_capacity(self.layers.len());
        for shape in &self.layers {
            let (inp, out) = (shape.inp, shape.out);
            let x = h.last().expect("the input");
            // Every node's sources, itself included, in the order of
            // `ops::weighted_aggregate`.
            let mut agg = vec![ZERO; n * inp];
            for u in 0..n {
                let from = (0..n).map(|v| (v, a[v * n + u]));
                weighted_rows_acc(&mut agg[u * inp..(u + 1) * inp], x, from);
            }
            let mut pre = vec![ZERO; n * out];
            let bias = &p[shape.bias()..shape.bias() + out];
            for u in 0..n {
                let row = &mut pre[u * out..(u + 1) * out];
                matvec_acc(row, &p[shape.offset..], &agg[u * inp..(u + 1) * inp], inp, None);
                add_bias(row, bias, None);
            }
            // The activation, in place: `pre` becomes the next layer's input.
            match self.activation {
                Activation::Relu => {
                    for v in pre.iter_mut() {
                        (0..LANES).for_each(|l| v[l] = v[l].max(0.0));
                    }
                }
                Activation::Tanh => {
                    for v in pre.iter_mut() {
                        (0..LANES).for_each(|l| v[l] = crate::ops::tanh_approx(v[l]));
                    }
                }
            }
            aggs.push(agg);
            h.push(pre);
        }
        let (readout, argmax, argmin) = eq19_readout(h.last().expect("the output"), n, self.last_out());
        Group {
            n,
            a,
            h,
            agg: aggs,
            readout,
            argmax,
            argmin,
        }
    }

    /// Accumulates the parameter gradients of one group into `dp` (lanes).
    #[inline(always)]
    fn backward_group(&self, p: &[f32], g: &Group, dr: &[L], dp: &mut [L], scratch: &mut BackScratch) {
        let (f, n) = (self.last_out(), g.n);
        let BackScratch {
            dh: dh_v,
            dpre,
            dh_in: dh_in_v,
            dagg: dagg_v,
        } = scratch;
        eq19_readout_back(dr, &g.argmax, &g.argmin, n, f, zeroed(dh_v, n * f));
        for (li, shape) in self.layers.iter().enumerate().rev() {
            let inp = shape.inp;
            let (next, agg) = (&g.h[li + 1], &g.agg[li]);
            // Through the activation.
            dpre.clear();
            dpre.extend_from_slice(dh_v);
            match self.activation {
                Activation::Relu => {
                    for (d, y) in dpre.iter_mut().zip(next) {
                        (0..LANES).for_each(|l| d[l] *= if y[l] > 0.0 { 1.0 } else { 0.0 });
                    }
                }
                Activation::Tanh => {
                    for (d, y) in dpre.iter_mut().zip(next) {
                        (0..LANES).for_each(|l| d[l] *= 1.0 - y[l] * y[l]);
                    }
                }
            }
            // The first layer's input is data: no gradient to pass down.
            let down = li > 0;
            let dagg = zeroed(dagg_v, n * inp);
            linear_back(p, dp, shape.offset, inp, dpre, agg, None, wanted(down, dagg));
            if !down {
                break;
            }
            // The propagation back: node `v` fed every `u` with weight `A_vu`.
            let dh_in = zeroed(dh_in_v, n * inp);
            for v in 0..n {
                let to = (0..n).map(|u| (u, g.a[v * n + u]));
                weighted_rows_acc(&mut dh_in[v * inp..(v + 1) * inp], dagg, to);
            }
            std::mem::swap(dh_v, dh_in_v);
        }
    }
}

impl CustomOp3 for FusedGcn {
    fn name(&self) -> &'static str {
        "fused-gcn"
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
        let slice = |s, l| crate::ops::f32_slice(s, l, "fused-gcn");
        let (p, nodes, adj) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        let (b, n, _) = l2.shape().dims3()?;
        if p.len() != self.param_count() || n < 3 || l3.shape().dims3()? != (b, n, n) {
            candle_core::bail!(
                "fused-gcn: {} parameters for {}, graphs {:?}, adjacency {:?}",
                p.len(),
                self.param_count(),
                l2.dims(),
                l3.dims()
            );
        }
        let width = 5 * self.last_out();
        let mut out = vec![0.0f32; b * width];
        let mut groups = Vec::with_capacity(b.div_ceil(LANES));
        for first in (0..b).step_by(LANES) {
            let g = self.forward_group_fast(p, nodes, adj, b, n, first);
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
        adj: &Tensor,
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
                let adj_v = adj.flatten_all()?.to_vec1::<f32>()?;
                (0..b)
                    .step_by(LANES)
                    .map(|first| self.forward_group_fast(&p, &nodes_v, &adj_v, b, n, first))
                    .collect()
            }
        };
        let mut dp = vec![ZERO; p.len()];
        let (mut dr, mut scratch) = (Vec::new(), BackScratch::default());
        for (g, first) in groups.into_iter().zip((0..b).step_by(LANES)) {
            let dr = zeroed(&mut dr, width);
            for l in 0..LANES.min(b - first) {
                for (k, d) in dr.iter_mut().enumerate() {
                    d[l] = gr[(first + l) * width + k];
                }
            }
            self.backward_group_fast(&p, &g, dr, &mut dp, &mut scratch);
        }
        let flat: Vec<f32> = dp.iter().map(|x| x.iter().sum()).collect();
        Ok((
            Some(Tensor::from_vec(flat, p.len(), params.device())?),
            None,
            None,
        ))
    }
}
