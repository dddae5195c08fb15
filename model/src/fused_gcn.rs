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

use candle_core::{Result, Tensor};
use shm_types::NODE_FEATURES;

use crate::config::Activation;
use crate::fused::{
    activate, activation_back, add_bias, eq19_readout, eq19_readout_back, linear_back, load_inputs,
    matvec_acc, wanted, weighted_rows_acc, zeroed,
};
use crate::lanes::{lanes_mut, prefetch, Avx2, GroupedNetwork, GroupedOp, Spares, L, LANES};
use wide::f32x8 as V;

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
    spares: Spares<Group>,
}

/// One group of up to eight graphs and what its backward needs.
#[derive(Debug, Default)]
pub(crate) struct Group {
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
pub(crate) struct BackScratch {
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
            spares: Spares::default(),
        }
    }

    /// Applies the op.
    pub fn apply(&self, params: &Tensor, nodes: &Tensor, adjacency: &Tensor) -> Result<Tensor> {
        GroupedOp::apply(self.clone(), params, nodes, adjacency)
    }

    fn last_out(&self) -> usize {
        self.layers.last().map_or(NODE_FEATURES, |l| l.out)
    }

    /// [`FusedGcn::forward_group`], compiled for AVX2 where the CPU has it;
    /// the arithmetic, and so every result, is the same on either path.
    #[allow(clippy::too_many_arguments)]
    fn forward_group_fast(
        &self,
        spare: Group,
        p: &[f32],
        nodes: &[f32],
        adj: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        #[cfg(target_arch = "x86_64")]
        if Avx2::detect().is_some() {
            // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
            return unsafe { self.forward_group_avx2(spare, p, nodes, adj, b, n, first) };
        }
        self.forward_group(spare, p, nodes, adj, b, n, first)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn forward_group_avx2(
        &self,
        spare: Group,
        p: &[f32],
        nodes: &[f32],
        adj: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        self.forward_group(spare, p, nodes, adj, b, n, first)
    }

    /// [`FusedGcn::backward_group`], compiled for AVX2 where the CPU has it.
    fn backward_group_fast(&self, p: &[f32], g: &Group, dr: &[L], dp: &mut [L], scratch: &mut BackScratch) {
        #[cfg(target_arch = "x86_64")]
        if Avx2::detect().is_some() {
            // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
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

    /// Loads graphs `first..first + 8` (zero-padded past `b`) into `g` and
    /// runs the forward pass there, every buffer refilled in place.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn forward_group(
        &self,
        mut g: Group,
        p: &[f32],
        nodes: &[f32],
        adj: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        let layers = self.layers.len();
        g.n = n;
        let Group {
            a,
            h: hs,
            agg: aggs,
            readout,
            argmax,
            argmin,
            ..
        } = &mut g;
        load_inputs(hs, aggs, a, layers, (nodes, adj), b, n, first);
        for (li, shape) in self.layers.iter().enumerate() {
            let (inp, out) = (shape.inp, shape.out);
            let (done, next) = hs.split_at_mut(li + 1);
            let x = &done[li];
            // Every node's sources, itself included, in the order of
            // `ops::weighted_aggregate`.
            let agg = zeroed(&mut aggs[li], n * inp);
            for u in 0..n {
                let from = (0..n).map(|v| (v, a[v * n + u]));
                weighted_rows_acc(&mut agg[u * inp..(u + 1) * inp], x, from);
            }
            let pre = zeroed(&mut next[0], n * out);
            let bias = &p[shape.bias()..shape.bias() + out];
            for u in 0..n {
                let row = &mut pre[u * out..(u + 1) * out];
                matvec_acc(row, &p[shape.offset..], &agg[u * inp..(u + 1) * inp], inp, None);
                add_bias(row, bias, None);
            }
            // The activation, in place: `pre` becomes the next layer's input.
            activate(self.activation, pre);
        }
        eq19_readout(&hs[layers], n, self.last_out(), readout, argmax, argmin);
        g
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
            activation_back(self.activation, dpre, next);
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

impl GroupedNetwork for FusedGcn {
    const NAME: &'static str = "fused-gcn";
    type Group = Group;
    type Scratch = BackScratch;

    fn param_count(&self) -> usize {
        self.layers.iter().map(LayerShape::len).sum()
    }

    fn out_width(&self) -> usize {
        5 * self.last_out()
    }

    fn spares(&self) -> Option<&Spares<Group>> {
        Some(&self.spares)
    }

    fn group_forward(
        &self,
        spare: Group,
        p: &[f32],
        nodes: &[f32],
        edges: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        self.forward_group_fast(spare, p, nodes, edges, b, n, first)
    }

    fn group_output<'a>(&self, g: &'a Group) -> &'a [L] {
        &g.readout
    }

    fn prefetch_group(&self, g: &Group) {
        prefetch(&g.a);
        g.h.iter().chain(&g.agg).for_each(|v| prefetch(v));
        prefetch(&g.readout);
        prefetch(&g.argmax);
        prefetch(&g.argmin);
    }

    fn group_backward(&self, p: &[f32], g: &Group, dout: &[L], dp: &mut [V], scratch: &mut BackScratch) {
        self.backward_group_fast(p, g, dout, lanes_mut(dp), scratch)
    }
}
