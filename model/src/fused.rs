//! The whole graph network (every layer and the Eq. 19 readout) as one candle
//! custom op with a hand-written backward.
//!
//! candle's op-by-op autograd spends three to four times the forward pass on
//! the backward of this small network (many tiny ops, each allocating, and
//! gradients of the constant attention). Here the network runs graph group by
//! graph group, eight graphs side by side in the lanes of `[f32; 8]`, so that
//! every multiply-add is a vector operation over the batch. The backward
//! recomputes a group's forward pass and walks it back; only the parameters
//! get a gradient (the node features and the attention are inputs).
//!
//! The arithmetic is the one of [`crate::fam_hgnn`] (the dense per-node-type
//! form) and is tested against it, value for value and gradient for gradient.

use candle_core::{Result, Tensor};
use shm_types::NODE_FEATURES;

use crate::config::Activation;

use crate::lanes::{
    fma_lanes, fma_scalar, lanes_mut, load_group, prefetch, Avx2, GroupedNetwork, GroupedOp, Spares, L,
    LANES, ZERO,
};
use wide::f32x8 as V;

/// Offsets of one layer's parameters in the flat vector (the `ParamSet`
/// order: message weight and bias of edge types 0..7, then self-loop weight
/// and bias of node types 0..3).
#[derive(Debug, Clone, Copy)]
struct LayerShape {
    inp: usize,
    out: usize,
    offset: usize,
}

impl LayerShape {
    fn w_msg(&self, c: usize) -> usize {
        self.offset + c * (self.out * self.inp + self.out)
    }
    fn b_msg(&self, c: usize) -> usize {
        self.w_msg(c) + self.out * self.inp
    }
    fn w_self(&self, p: usize) -> usize {
        self.w_msg(7 + p)
    }
    fn b_self(&self, p: usize) -> usize {
        self.b_msg(7 + p)
    }
    fn len(&self) -> usize {
        10 * (self.out * self.inp + self.out)
    }
}

/// The fused graph network: `(params, nodes [B, N, 6], attention [B, N, N]) -> [B, 5F]`.
#[derive(Debug, Clone)]
pub struct FusedGnn {
    layers: Vec<LayerShape>,
    activation: Activation,
    spares: Spares<Group>,
}

impl FusedGnn {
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
    pub fn apply(&self, params: &Tensor, nodes: &Tensor, attention: &Tensor) -> Result<Tensor> {
        GroupedOp::apply(self.clone(), params, nodes, attention)
    }

    fn last_out(&self) -> usize {
        self.layers.last().map_or(NODE_FEATURES, |l| l.out)
    }
}

/// `acc[j] += sum_i w[j * inp + i] * x[i]` for `j < out` (times `scale`,
/// lane by lane, where given). Four rows at a time: four independent sums
/// share each load of `x` (one row alone is a chain of dependent adds).
/// Each sum runs over `i` in order, as a row alone would.
///
/// The input widths of the paper's layers (6, 10, 8) get their own copies
/// with the width a constant, so that the loop over `i` unrolls and `x`
/// stays in registers; the arithmetic is the same.
#[inline(always)]
pub(crate) fn matvec_acc(acc: &mut [L], w: &[f32], x: &[L], inp: usize, scale: Option<&L>) {
    match inp {
        6 => matvec_acc_n::<6>(acc, w, x, scale),
        8 => matvec_acc_n::<8>(acc, w, x, scale),
        10 => matvec_acc_n::<10>(acc, w, x, scale),
        _ => matvec_acc_dyn(acc, w, x, inp, scale),
    }
}

#[inline(always)]
fn matvec_acc_n<const N: usize>(acc: &mut [L], w: &[f32], x: &[L], scale: Option<&L>) {
    let x: &[L; N] = x[..N].try_into().expect("N inputs");
    matvec_acc_dyn(acc, w, x, N, scale)
}

#[inline(always)]
fn matvec_acc_dyn(acc: &mut [L], w: &[f32], x: &[L], inp: usize, scale: Option<&L>) {
    let x = &x[..inp];
    // Four rows at a time, then a pair, then one: the last rows of a width
    // such as 10 run as one pair of sums instead of two chains one after
    // the other.
    let mut j = 0;
    let mut blocks = acc.chunks_exact_mut(4);
    for block in &mut blocks {
        matvec_rows::<4>(block, &w[j * inp..], x, scale);
        j += 4;
    }
    let mut pairs = blocks.into_remainder().chunks_exact_mut(2);
    for pair in &mut pairs {
        matvec_rows::<2>(pair, &w[j * inp..], x, scale);
        j += 2;
    }
    let last = pairs.into_remainder();
    if !last.is_empty() {
        matvec_rows::<1>(last, &w[j * inp..], x, scale);
    }
}

/// The `R` rows of [`matvec_acc_dyn`] from `acc[0]` on, their weights
/// from `w[0]` on: `R` independent sums over `i`, each in order.
#[inline(always)]
fn matvec_rows<const R: usize>(acc: &mut [L], w: &[f32], x: &[L], scale: Option<&L>) {
    let inp = x.len();
    let rows: [&[f32]; R] = std::array::from_fn(|r| &w[r * inp..(r + 1) * inp]);
    let mut s = [ZERO; R];
    for (i, xi) in x.iter().enumerate() {
        for r in 0..R {
            fma_scalar(&mut s[r], rows[r][i], xi);
        }
    }
    for (a, s) in acc.iter_mut().zip(&s) {
        match scale {
            Some(y) => (0..LANES).for_each(|l| a[l] += y[l] * s[l]),
            None => (0..LANES).for_each(|l| a[l] += s[l]),
        }
    }
}

/// Back through `y_u = W x_u + s_u b` for `rows` rows side by side (`dy` is
/// `[rows * out]`, `x` `[rows * inp]`, the bias right after the weight at
/// `w`): the weight's gradient `sum_u dy_u x_u^T` and the bias's
/// `sum_u s_u dy_u` go into `dp`, each summed over the rows in a register and
/// written once; the inputs' `W^T dy_u` go into `dx` where one is wanted
/// (none for the first layer, whose input is data).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn linear_back(
    p: &[f32],
    dp: &mut [L],
    w: usize,
    inp: usize,
    dy: &[L],
    x: &[L],
    s: Option<&[L]>,
    dx: Option<&mut [L]>,
) {
    let rows = x.len() / inp;
    let out = dy.len() / rows;
    debug_assert_eq!((rows * out, rows * inp), (dy.len(), x.len()));
    // The paper's layers (6 -> 10 -> 8) with their widths as constants, as
    // in `matvec_acc`.
    match (inp, out) {
        (6, 10) => linear_back_sized::<6, 10>(p, dp, w, dy, x, s, dx, rows),
        (10, 8) => linear_back_sized::<10, 8>(p, dp, w, dy, x, s, dx, rows),
        _ => linear_back_dyn(p, dp, w, inp, out, dy, x, s, dx, rows),
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn linear_back_sized<const I: usize, const O: usize>(
    p: &[f32],
    dp: &mut [L],
    w: usize,
    dy: &[L],
    x: &[L],
    s: Option<&[L]>,
    dx: Option<&mut [L]>,
    rows: usize,
) {
    let (dw, db) = dp[w..w + O * I + O].split_at_mut(O * I);
    param_grads_sized::<I, O>(dw, db, dy, x, s, rows);
    input_grad(p, w, I, O, dy, dx, rows);
}

/// The weight's gradient `dw += sum_u dy_u x_u^T` and the bias's
/// `db += sum_u s_u dy_u`, with the widths constants: one output's `I`
/// weight sums (and all `O` bias sums) stay in registers while the rows
/// pass once, where a sum at a time went over the rows `I * O` times, each
/// pass a loop of its own. Every element still sums the rows in order.
#[inline(always)]
fn param_grads_sized<const I: usize, const O: usize>(
    dw: &mut [L],
    db: &mut [L],
    dy: &[L],
    x: &[L],
    s: Option<&[L]>,
    rows: usize,
) {
    for j in 0..O {
        let row: &mut [L; I] = (&mut dw[j * I..(j + 1) * I]).try_into().expect("a row of I");
        let mut acc = *row;
        for u in 0..rows {
            let d = &dy[u * O + j];
            let xu: &[L; I] = x[u * I..(u + 1) * I].try_into().expect("a row of I");
            for (a, xi) in acc.iter_mut().zip(xu) {
                fma_lanes(a, d, xi);
            }
        }
        *row = acc;
    }
    let db: &mut [L; O] = db.try_into().expect("O biases");
    let mut acc = *db;
    for u in 0..rows {
        let dyu: &[L; O] = dy[u * O..(u + 1) * O].try_into().expect("a row of O");
        for (a, d) in acc.iter_mut().zip(dyu) {
            match s {
                Some(s) => fma_lanes(a, d, &s[u]),
                None => (0..LANES).for_each(|l| a[l] += d[l]),
            }
        }
    }
    *db = acc;
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn linear_back_dyn(
    p: &[f32],
    dp: &mut [L],
    w: usize,
    inp: usize,
    out: usize,
    dy: &[L],
    x: &[L],
    s: Option<&[L]>,
    dx: Option<&mut [L]>,
    rows: usize,
) {
    let dw = &mut dp[w..w + out * inp];
    for j in 0..out {
        for i in 0..inp {
            let mut acc = dw[j * inp + i];
            for u in 0..rows {
                fma_lanes(&mut acc, &dy[u * out + j], &x[u * inp + i]);
            }
            dw[j * inp + i] = acc;
        }
    }
    let db = &mut dp[w + out * inp..w + out * inp + out];
    for (j, acc) in db.iter_mut().enumerate() {
        let mut t = *acc;
        for u in 0..rows {
            match s {
                Some(s) => fma_lanes(&mut t, &dy[u * out + j], &s[u]),
                None => (0..LANES).for_each(|l| t[l] += dy[u * out + j][l]),
            }
        }
        *acc = t;
    }
    input_grad(p, w, inp, out, dy, dx, rows);
}

/// `dx_u += W^T dy_u` for each row, where an input gradient is wanted.
#[inline(always)]
fn input_grad(p: &[f32], w: usize, inp: usize, out: usize, dy: &[L], dx: Option<&mut [L]>, rows: usize) {
    let Some(dx) = dx else { return };
    let wt = &p[w..w + out * inp];
    for u in 0..rows {
        for i in 0..inp {
            let mut acc = dx[u * inp + i];
            for j in 0..out {
                fma_scalar(&mut acc, wt[j * inp + i], &dy[u * out + j]);
            }
            dx[u * inp + i] = acc;
        }
    }
}

/// `dst[k] += sum_(v, w) w * x[v * dst.len() + k]` over the weighted rows
/// `rows`, each sum in the order of `rows`, held in a register and written
/// once; four `k` at a time, so that four independent sums share the loop
/// (one alone is a chain of dependent adds).
#[inline(always)]
pub(crate) fn weighted_rows_acc(dst: &mut [L], x: &[L], rows: impl Iterator<Item = (usize, L)> + Clone) {
    // The paper's widths (6, 10, 8) all at once: every sum held while the
    // rows pass once, where blocks of four went over them three or four
    // times (the iterator's filter and lookups each time).
    match dst.len() {
        6 => weighted_rows_all::<6>(dst, x, rows),
        8 => weighted_rows_all::<8>(dst, x, rows),
        10 => weighted_rows_all::<10>(dst, x, rows),
        _ => weighted_rows_blocks(dst, x, rows),
    }
}

/// [`weighted_rows_acc`] of `W` values, one pass over the rows.
#[inline(always)]
fn weighted_rows_all<const W: usize>(dst: &mut [L], x: &[L], rows: impl Iterator<Item = (usize, L)>) {
    let dst: &mut [L; W] = dst.try_into().expect("W values");
    let mut acc = *dst;
    for (v, w) in rows {
        let src: &[L; W] = x[v * W..(v + 1) * W].try_into().expect("a row of W");
        for (a, s) in acc.iter_mut().zip(src) {
            fma_lanes(a, &w, s);
        }
    }
    *dst = acc;
}

/// [`weighted_rows_acc`] of any width, four values at a time.
#[inline(always)]
fn weighted_rows_blocks(dst: &mut [L], x: &[L], rows: impl Iterator<Item = (usize, L)> + Clone) {
    let width = dst.len();
    let mut blocks = dst.chunks_exact_mut(4);
    let mut k = 0;
    // Fixed-size copies in and out: a slice copy of a run-time length was a
    // call to `memmove` per block.
    for block in &mut blocks {
        let mut acc: [L; 4] = (&*block).try_into().expect("a block of four");
        for (v, w) in rows.clone() {
            let src: &[L; 4] = x[v * width + k..v * width + k + 4].try_into().expect("four");
            for r in 0..4 {
                fma_lanes(&mut acc[r], &w, &src[r]);
            }
        }
        block.copy_from_slice(&acc);
        k += 4;
    }
    for d in blocks.into_remainder() {
        let mut acc = *d;
        for (v, w) in rows.clone() {
            fma_lanes(&mut acc, &w, &x[v * width + k]);
        }
        *d = acc;
        k += 1;
    }
}

/// A refilled group's inputs: its per-layer buffers sized (`layers + 1`
/// layer inputs, `layers` aggregates, each refilled by its layer), the
/// graphs' node features loaded into `h[0]` and their edge weights into
/// `edge_lanes`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn load_inputs(
    h: &mut Vec<Vec<L>>,
    agg: &mut Vec<Vec<L>>,
    edge_lanes: &mut Vec<L>,
    layers: usize,
    (nodes, edges): (&[f32], &[f32]),
    b: usize,
    n: usize,
    first: usize,
) {
    h.resize_with(layers + 1, Vec::new);
    agg.resize_with(layers, Vec::new);
    load_group(nodes, b, n * NODE_FEATURES, first, &mut h[0]);
    load_group(edges, b, n * n, first, edge_lanes);
}

/// `d` where a gradient is wanted, none where it would go unused.
#[inline(always)]
pub(crate) fn wanted(on: bool, d: &mut [L]) -> Option<&mut [L]> {
    on.then_some(d)
}

#[inline(always)]
pub(crate) fn add_bias(acc: &mut [L], b: &[f32], scale: Option<&L>) {
    // As `wide` vectors: the lane loops, inlined into the layers, were
    // vectorised across the outputs or not at all.
    for (a, &bj) in acc.iter_mut().zip(b) {
        let sum = match scale {
            Some(y) => V::from(*a) + V::from(*y) * V::splat(bj),
            None => V::from(*a) + V::splat(bj),
        };
        *a = sum.to_array();
    }
}

/// The activation of a layer's pre-activations, in place.
#[inline(always)]
pub(crate) fn activate(activation: Activation, pre: &mut [L]) {
    match activation {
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
}

/// Back through [`activate`]: `d` times the derivative, which follows from
/// the output `y` (ReLU's as `y > 0`, which holds exactly where the
/// pre-activation is positive; tanh's as `1 - y^2`).
#[inline(always)]
pub(crate) fn activation_back(activation: Activation, d: &mut [L], y: &[L]) {
    match activation {
        Activation::Relu => {
            for (d, y) in d.iter_mut().zip(y) {
                (0..LANES).for_each(|l| d[l] *= if y[l] > 0.0 { 1.0 } else { 0.0 });
            }
        }
        Activation::Tanh => {
            for (d, y) in d.iter_mut().zip(y) {
                (0..LANES).for_each(|l| d[l] *= 1.0 - y[l] * y[l]);
            }
        }
    }
}

/// The Eq. (19) readout of a group's last embeddings `h` (`[node * f + k]`,
/// robot first, target second), `[5F]`, and per feature the first obstacle
/// holding its max and its min (the readout's gradient goes to them), into
/// `out`, `amax` and `amin` (their old values dropped, their room kept).
#[inline(always)]
pub(crate) fn eq19_readout(
    h: &[L],
    n: usize,
    f: usize,
    out: &mut Vec<L>,
    amax: &mut Vec<[usize; LANES]>,
    amin: &mut Vec<[usize; LANES]>,
) {
    let n_obs = n - 2;
    let out = zeroed(out, 5 * f);
    for a in [&mut *amax, &mut *amin] {
        a.clear();
        a.resize(f, [0; LANES]);
    }
    out[..f].copy_from_slice(&h[..f]);
    out[f..2 * f].copy_from_slice(&h[f..2 * f]);
    // Lane by lane, as vectors: the running sum, max and min, and the
    // first obstacle holding each extremum.
    for k in 0..f {
        let first = h[2 * f + k];
        let (mut sum, mut max, mut min) = (ZERO, first, first);
        let (mut imax, mut imin) = ([0u32; LANES], [0u32; LANES]);
        for o in 0..n_obs {
            let v = h[(o + 2) * f + k];
            for l in 0..LANES {
                sum[l] += v[l];
                if v[l] > max[l] {
                    (max[l], imax[l]) = (v[l], o as u32);
                }
                if v[l] < min[l] {
                    (min[l], imin[l]) = (v[l], o as u32);
                }
            }
        }
        out[2 * f + k] = sum.map(|x| x / n_obs as f32);
        (out[3 * f + k], out[4 * f + k]) = (max, min);
        amax[k] = imax.map(|i| i as usize);
        amin[k] = imin.map(|i| i as usize);
    }
}

/// Back through [`eq19_readout`]: the readout's gradient `dr` to the last
/// embeddings' `dh` (zeroed, `[n * f]`): the mean's share to every obstacle,
/// then each extremum's to the obstacle holding it.
#[inline(always)]
pub(crate) fn eq19_readout_back(
    dr: &[L],
    amax: &[[usize; LANES]],
    amin: &[[usize; LANES]],
    n: usize,
    f: usize,
    dh: &mut [L],
) {
    let n_obs = n - 2;
    dh[..2 * f].copy_from_slice(&dr[..2 * f]);
    for k in 0..f {
        let mean = dr[2 * f + k].map(|d| d / n_obs as f32);
        for o in 0..n_obs {
            let d = &mut dh[(o + 2) * f + k];
            (0..LANES).for_each(|l| d[l] += mean[l]);
        }
        for l in 0..LANES {
            dh[(amax[k][l] + 2) * f + k][l] += dr[3 * f + k][l];
            dh[(amin[k][l] + 2) * f + k][l] += dr[4 * f + k][l];
        }
    }
}

/// One group of up to eight graphs: inputs and every intermediate a backward needs.
#[derive(Debug, Default)]
pub(crate) struct Group {
    n: usize,
    /// `y[src * n + dst]`.
    y: Vec<L>,
    /// Layer inputs: `h[layer][node * f + k]`, and the last layer's output.
    /// (No pre-activations: both activations' derivatives follow from the
    /// output, ReLU's as `h > 0`, which holds exactly where `pre > 0` does.)
    h: Vec<Vec<L>>,
    /// Per layer: aggregated obstacle features at each node, `[node * inp + k]`.
    agg: Vec<Vec<L>>,
    /// `sum_o y(o -> u)` for each node.
    ysum: Vec<L>,
    /// The robot's and the target's messages to every obstacle, one layer's
    /// at a time (the forward's scratch, kept with the group's buffers).
    s24: Vec<L>,
    /// The Eq. (19) readout, `[5F]`.
    readout: Vec<L>,
    /// Per feature, the obstacle holding the max and the min (the readout's
    /// gradient goes to them).
    argmax: Vec<[usize; LANES]>,
    argmin: Vec<[usize; LANES]>,
}

/// The backward pass's working buffers, reused from group to group (fresh
/// ones per group were a fifth of the backward's instructions under
/// callgrind, most of it in the allocator's zeroing path).
#[derive(Debug, Default)]
pub(crate) struct BackScratch {
    dh: Vec<L>,
    dpre: Vec<L>,
    dh_in: Vec<L>,
    dagg: Vec<L>,
    dr_scaled: Vec<L>,
    dt_scaled: Vec<L>,
    ds2: Vec<L>,
    ds4: Vec<L>,
}

/// `v` as `len` zeros, keeping its allocation.
#[inline(always)]
pub(crate) fn zeroed(v: &mut Vec<L>, len: usize) -> &mut [L] {
    v.clear();
    v.resize(len, ZERO);
    v
}

impl FusedGnn {
    /// [`FusedGnn::forward_group`], compiled for AVX2 where the CPU has it
    /// (the lane loops then run eight wide); the arithmetic, and so every
    /// result, is the same on either path.
    #[allow(clippy::too_many_arguments)]
    fn forward_group_fast(
        &self,
        spare: Group,
        p: &[f32],
        nodes: &[f32],
        att: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        #[cfg(target_arch = "x86_64")]
        if Avx2::detect().is_some() {
            // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
            return unsafe { self.forward_group_avx2(spare, p, nodes, att, b, n, first) };
        }
        self.forward_group(spare, p, nodes, att, b, n, first)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn forward_group_avx2(
        &self,
        spare: Group,
        p: &[f32],
        nodes: &[f32],
        att: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        self.forward_group(spare, p, nodes, att, b, n, first)
    }

    /// [`FusedGnn::backward_group`], compiled for AVX2 where the CPU has it.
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
        att: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        let layers = self.layers.len();
        g.n = n;
        let Group {
            y,
            h: hs,
            agg: aggs,
            ysum,
            s24,
            readout,
            argmax,
            argmin,
            ..
        } = &mut g;
        load_inputs(hs, aggs, y, layers, (nodes, att), b, n, first);
        let n_obs = n - 2;
        let ysum = zeroed(ysum, n);
        for (u, s) in ysum.iter_mut().enumerate() {
            for o in 0..n_obs {
                let w = &y[(o + 2) * n + u];
                (0..LANES).for_each(|l| s[l] += w[l]);
            }
        }
        let ysum = &*ysum;
        for (li, shape) in self.layers.iter().enumerate() {
            let (inp, out) = (shape.inp, shape.out);
            let (done, next) = hs.split_at_mut(li + 1);
            let h = &done[li];
            let y = &*y;
            // Obstacle features summed at every node, weighted by attention.
            let agg = zeroed(&mut aggs[li], n * inp);
            for u in 0..n {
                let from = (2..n).filter(|&v| v != u).map(|v| (v, y[v * n + u]));
                weighted_rows_acc(&mut agg[u * inp..(u + 1) * inp], h, from);
            }
            let agg = &*agg;
            let pre = zeroed(&mut next[0], n * out);
            let node = |v: usize| &h[v * inp..(v + 1) * inp];
            {
                let (r, rest) = pre.split_at_mut(out);
                let (t, obs) = rest.split_at_mut(out);
                // robot: target (type 1, weight y(t->r)), obstacles (3), self (0)
                let y10 = y[n];
                matvec_acc(r, &p[shape.w_msg(1)..], node(1), inp, Some(&y10));
                add_bias(r, &p[shape.b_msg(1)..shape.b_msg(1) + out], Some(&y10));
                matvec_acc(r, &p[shape.w_msg(3)..], &agg[..inp], inp, None);
                add_bias(r, &p[shape.b_msg(3)..shape.b_msg(3) + out], Some(&ysum[0]));
                matvec_acc(r, &p[shape.w_self(0)..], node(0), inp, None);
                add_bias(r, &p[shape.b_self(0)..shape.b_self(0) + out], None);
                // target: robot (0, y(r->t)), obstacles (5), self (1)
                let y01 = y[1];
                matvec_acc(t, &p[shape.w_msg(0)..], node(0), inp, Some(&y01));
                add_bias(t, &p[shape.b_msg(0)..shape.b_msg(0) + out], Some(&y01));
                matvec_acc(t, &p[shape.w_msg(5)..], &agg[inp..2 * inp], inp, None);
                add_bias(t, &p[shape.b_msg(5)..shape.b_msg(5) + out], Some(&ysum[1]));
                matvec_acc(t, &p[shape.w_self(1)..], node(1), inp, None);
                add_bias(t, &p[shape.b_self(1)..shape.b_self(1) + out], None);
                // obstacles: robot (2) and target (4) messages computed once
                let (s2, s4) = zeroed(s24, 2 * out).split_at_mut(out);
                matvec_acc(s2, &p[shape.w_msg(2)..], node(0), inp, None);
                add_bias(s2, &p[shape.b_msg(2)..shape.b_msg(2) + out], None);
                matvec_acc(s4, &p[shape.w_msg(4)..], node(1), inp, None);
                add_bias(s4, &p[shape.b_msg(4)..shape.b_msg(4) + out], None);
                for u in 0..n_obs {
                    let o = &mut obs[u * out..(u + 1) * out];
                    // As `wide` vectors (see `add_bias`): the lane loop
                    // was vectorised across the outputs, a lane at a time.
                    let (y0u, y1u) = (V::from(y[u + 2]), V::from(y[n + u + 2]));
                    for (oj, (a, b)) in o.iter_mut().zip(s2.iter().zip(&*s4)) {
                        let t = V::from(*oj) + y0u * V::from(*a);
                        *oj = (t + y1u * V::from(*b)).to_array();
                    }
                    matvec_acc(
                        o,
                        &p[shape.w_msg(6)..],
                        &agg[(u + 2) * inp..(u + 3) * inp],
                        inp,
                        None,
                    );
                    add_bias(o, &p[shape.b_msg(6)..shape.b_msg(6) + out], Some(&ysum[u + 2]));
                    matvec_acc(o, &p[shape.w_self(2)..], node(u + 2), inp, None);
                    add_bias(o, &p[shape.b_self(2)..shape.b_self(2) + out], None);
                }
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
        let f = self.last_out();
        let (n, n_obs) = (g.n, g.n - 2);
        let (amax, amin) = (&g.argmax, &g.argmin);
        let BackScratch {
            dh: dh_v,
            dpre,
            dh_in: dh_in_v,
            dagg: dagg_v,
            dr_scaled,
            dt_scaled,
            ds2,
            ds4,
        } = scratch;
        eq19_readout_back(dr, amax, amin, n, f, zeroed(dh_v, n * f));
        let y = &g.y;
        for (li, shape) in self.layers.iter().enumerate().rev() {
            let (inp, out) = (shape.inp, shape.out);
            let (h, next, agg) = (&g.h[li], &g.h[li + 1], &g.agg[li]);
            // Through the activation.
            dpre.clear();
            dpre.extend_from_slice(dh_v);
            activation_back(self.activation, dpre, next);
            let dh_in = zeroed(dh_in_v, n * inp);
            let dagg = zeroed(dagg_v, n * inp);
            let scaled = |to: &mut Vec<L>, d: &[L], s: &L| {
                to.clear();
                to.extend(d.iter().map(|x| -> L { std::array::from_fn(|l| x[l] * s[l]) }));
            };
            let (w_msg, w_self) = (|c| shape.w_msg(c), |t| shape.w_self(t));
            let (r, t, o) = (0..inp, inp..2 * inp, 2 * inp..n * inp);
            let (dr_, dt, dobs) = (&dpre[..out], &dpre[out..2 * out], &dpre[2 * out..]);
            // The first layer's input is data: no gradient to pass down.
            let down = li > 0;
            // robot: from the target (1, scaled by its attention), the obstacles (3), itself
            let (dh_r, rest) = dh_in.split_at_mut(inp);
            let (dh_t, dh_o) = rest.split_at_mut(inp);
            let (da_r, rest) = dagg.split_at_mut(inp);
            let (da_t, da_o) = rest.split_at_mut(inp);
            let ys = &g.ysum;
            scaled(dr_scaled, dr_, &y[n]);
            scaled(dt_scaled, dt, &y[1]);
            linear_back(
                p,
                dp,
                w_msg(1),
                inp,
                dr_scaled,
                &h[t.clone()],
                None,
                wanted(down, dh_t),
            );
            linear_back(
                p,
                dp,
                w_msg(3),
                inp,
                dr_,
                &agg[r.clone()],
                Some(&ys[..1]),
                wanted(down, da_r),
            );
            linear_back(
                p,
                dp,
                w_self(0),
                inp,
                dr_,
                &h[r.clone()],
                None,
                wanted(down, dh_r),
            );
            // target: from the robot (0, scaled), the obstacles (5), itself
            linear_back(
                p,
                dp,
                w_msg(0),
                inp,
                dt_scaled,
                &h[r.clone()],
                None,
                wanted(down, dh_r),
            );
            linear_back(
                p,
                dp,
                w_msg(5),
                inp,
                dt,
                &agg[t.clone()],
                Some(&ys[1..2]),
                wanted(down, da_t),
            );
            linear_back(p, dp, w_self(1), inp, dt, &h[t.clone()], None, wanted(down, dh_t));
            // obstacles, all at once: the other obstacles (6), themselves, and
            // the shared robot (2) and target (4) messages, whose gradients
            // sum over them
            linear_back(
                p,
                dp,
                w_msg(6),
                inp,
                dobs,
                &agg[o.clone()],
                Some(&ys[2..]),
                wanted(down, da_o),
            );
            linear_back(p, dp, w_self(2), inp, dobs, &h[o], None, wanted(down, dh_o));
            let (ds2, ds4) = (zeroed(ds2, out), zeroed(ds4, out));
            for u in 0..n_obs {
                let du = &dobs[u * out..(u + 1) * out];
                let (y0u, y1u) = (y[u + 2], y[n + u + 2]);
                for (j, d) in du.iter().enumerate() {
                    fma_lanes(&mut ds2[j], &y0u, d);
                    fma_lanes(&mut ds4[j], &y1u, d);
                }
            }
            linear_back(p, dp, w_msg(2), inp, ds2, &h[r], None, wanted(down, dh_r));
            linear_back(p, dp, w_msg(4), inp, ds4, &h[t], None, wanted(down, dh_t));
            if !down {
                break;
            }
            // The aggregation back to the obstacles' inputs.
            for v in 2..n {
                let to = (0..n).filter(|&u| u != v).map(|u| (u, y[v * n + u]));
                weighted_rows_acc(&mut dh_in[v * inp..(v + 1) * inp], dagg, to);
            }
            std::mem::swap(dh_v, dh_in_v);
        }
    }
}

impl GroupedNetwork for FusedGnn {
    const NAME: &'static str = "fused-gnn";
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
        prefetch(&g.y);
        g.h.iter().chain(&g.agg).for_each(|v| prefetch(v));
        prefetch(&g.ysum);
        prefetch(&g.readout);
        prefetch(&g.argmax);
        prefetch(&g.argmin);
    }

    fn group_backward(&self, p: &[f32], g: &Group, dout: &[L], dp: &mut [V], scratch: &mut BackScratch) {
        self.backward_group_fast(p, g, dout, lanes_mut(dp), scratch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `len` lane vectors of a sine wave (its step and phase given).
    fn wave_lanes(len: usize, step: f32, phase: f32) -> Vec<L> {
        (0..len)
            .map(|j| std::array::from_fn(|l| ((j * LANES + l) as f32 * step + phase).sin()))
            .collect()
    }

    /// Each width's one-pass sums are the blocks' bit for bit, onto values
    /// already there, with rows skipped as the aggregation skips a node.
    #[test]
    fn the_one_pass_weighted_rows_are_the_blocked_ones_bit_for_bit() {
        let lanes_of = |len: usize, salt: f32| wave_lanes(len, 0.53, salt);
        for width in [6, 8, 10] {
            let n = 9;
            let (x, y) = (lanes_of(n * width, 1.0), lanes_of(n, 2.0));
            let rows = (0..n).filter(|&v| v != 4).map(|v| (v, y[v]));
            let mut one_pass = lanes_of(width, 3.0);
            let mut blocked = one_pass.clone();
            weighted_rows_acc(&mut one_pass, &x, rows.clone());
            weighted_rows_blocks(&mut blocked, &x, rows);
            let bits = |v: &[L]| -> Vec<u32> { v.iter().flatten().map(|x| x.to_bits()).collect() };
            assert_eq!(bits(&one_pass), bits(&blocked), "width {width}");
        }
    }

    /// Every output width's rows (blocks of four, a pair, a single row)
    /// give each row's own sum bit for bit: `acc += scale * sum_i w_i x_i`,
    /// the sum over `i` in order, for the paper's input widths and another.
    #[test]
    fn a_matvec_of_any_width_is_each_row_alone_bit_for_bit() {
        for inp in [6, 8, 10, 3] {
            for out in 1..=11 {
                let w: Vec<f32> = (0..out * inp).map(|k| (k as f32 * 0.37 + 0.2).sin()).collect();
                let x = wave_lanes(inp, 0.71, 1.5);
                let scale = wave_lanes(1, 0.29, 0.4)[0];
                let start = wave_lanes(out, 0.43, 2.5);
                for sc in [None, Some(&scale)] {
                    let mut acc = start.clone();
                    matvec_acc(&mut acc, &w, &x, inp, sc);
                    for (j, got) in acc.iter().enumerate() {
                        let want: L = std::array::from_fn(|l| {
                            let sum = (0..inp).fold(0.0f32, |s, i| s + w[j * inp + i] * x[i][l]);
                            start[j][l] + sc.map_or(sum, |y| y[l] * sum)
                        });
                        assert_eq!(
                            got.map(f32::to_bits),
                            want.map(f32::to_bits),
                            "{inp} -> {out}, row {j}"
                        );
                    }
                }
            }
        }
    }

    /// A used group, refilled, holds what a new one does, whatever graph
    /// size it held before (larger or smaller).
    #[test]
    fn a_refilled_group_is_a_new_one_bit_for_bit() {
        let net = FusedGnn::new(&[10, 8], Activation::Relu);
        let wave = |len: usize, salt: f32| -> Vec<f32> {
            (0..len).map(|k| (k as f32 * 0.61 + salt).sin()).collect()
        };
        let p = wave(net.param_count(), 0.5);
        let bits = |g: &Group| -> Vec<u32> {
            let lanes =
                g.h.iter()
                    .chain(&g.agg)
                    .flatten()
                    .chain(&g.y)
                    .chain(&g.ysum)
                    .chain(&g.readout);
            let values = lanes.flatten().map(|x| x.to_bits());
            let extrema = g.argmax.iter().chain(&g.argmin).flatten().map(|&i| i as u32);
            values.chain(extrema).collect()
        };
        let mut used = Group::default();
        for (n, b) in [(9, 8), (5, 3), (12, 11), (9, 5)] {
            let (nodes, att) = (wave(b * n * NODE_FEATURES, n as f32), wave(b * n * n, b as f32));
            let fresh = net.forward_group(Group::default(), &p, &nodes, &att, b, n, 0);
            used = net.forward_group(used, &p, &nodes, &att, b, n, 0);
            assert_eq!(bits(&used), bits(&fresh), "{b} graphs of {n} nodes");
        }
    }

    /// The paper's widths' register-held gradient sums are the general
    /// loop's bit for bit, onto gradients already there, with and without
    /// the bias scale and the input gradient.
    #[test]
    fn the_sized_linear_backward_is_the_general_one_bit_for_bit() {
        let lanes_of = |len: usize, salt: f32| wave_lanes(len, 0.37, salt);
        let bits = |v: &[L]| -> Vec<u32> { v.iter().flatten().map(|x| x.to_bits()).collect() };
        for (inp, out) in [(6, 10), (10, 8)] {
            for rows in [1, 7] {
                for scaled in [false, true] {
                    let w = 3;
                    let p: Vec<f32> = (0..w + out * inp + out)
                        .map(|k| (k as f32 * 0.71).cos())
                        .collect();
                    let (dy, x, s) = (
                        lanes_of(rows * out, 1.0),
                        lanes_of(rows * inp, 2.0),
                        lanes_of(rows, 3.0),
                    );
                    let s = scaled.then_some(&s[..]);
                    let mut sized = (lanes_of(p.len(), 4.0), lanes_of(rows * inp, 5.0));
                    let mut general = sized.clone();
                    linear_back(&p, &mut sized.0, w, inp, &dy, &x, s, Some(&mut sized.1));
                    linear_back_dyn(
                        &p,
                        &mut general.0,
                        w,
                        inp,
                        out,
                        &dy,
                        &x,
                        s,
                        Some(&mut general.1),
                        rows,
                    );
                    let case = format!("{inp} -> {out}, {rows} rows, scaled {scaled}");
                    assert_eq!(bits(&sized.0), bits(&general.0), "parameters, {case}");
                    assert_eq!(bits(&sized.1), bits(&general.1), "inputs, {case}");
                }
            }
        }
    }
}
