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

use candle_core::{Result, Tensor};
use shm_types::NODE_FEATURES;
use wide::f32x8 as V;

use crate::config::Activation;
use crate::fused::{eq19_readout, eq19_readout_back, matvec_acc};
use crate::gat::{Dims, GatAttention, GroupAttention, VectorGrads, Vectors};
use crate::lanes::{
    fma_lanes, fma_scalar, lanes, lanes_mut, load_vectors, prefetch, Avx2, GroupedNetwork, GroupedOp, L,
    LANES, ZERO,
};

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
}

/// One group of up to eight graphs and what its backward needs.
#[derive(Debug, Default)]
pub(crate) struct Group {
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
        Self { layers, activation }
    }

    /// Applies the op.
    pub fn apply(&self, params: &Tensor, nodes: &Tensor, attention: &Tensor) -> Result<Tensor> {
        GroupedOp::apply(self.clone(), params, nodes, attention)
    }

    fn last_out(&self) -> usize {
        self.layers.last().map_or(NODE_FEATURES, |l| l.out)
    }

    /// `f(x + b)` for every value `x` of `merged` (rows of `width`, the bias
    /// `b` a column's), where `f` is the activation.
    #[inline(always)]
    fn bias_and_activation(&self, merged: &mut [V], bias: &[f32], width: usize) {
        // The activation chosen outside the loop, so that the loop is one
        // function's and vectorises (matched per value, it ran scalar).
        match self.activation {
            Activation::Relu => bias_then(merged, bias, width, relu),
            Activation::Tanh => bias_then(merged, bias, width, crate::ops::tanh_approx),
        }
    }

    /// The gradient `d` through the activation whose output was `y`, in
    /// place.
    #[inline(always)]
    fn activation_back(&self, d: &mut [V], y: &[V]) {
        match self.activation {
            Activation::Relu => back_through(d, y, |d, y| if y > 0.0 { d } else { 0.0 }),
            Activation::Tanh => back_through(d, y, |d, y| d * (1.0 - y * y)),
        }
    }

    /// [`FusedGat::forward_group`], compiled for AVX2 where the CPU has it;
    /// the arithmetic, and so every result, is the same on either path.
    fn forward_group_fast(&self, p: &[f32], nodes: &[f32], b: usize, n: usize, first: usize) -> Group {
        #[cfg(target_arch = "x86_64")]
        if let Some(avx2) = Avx2::detect() {
            // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
            return unsafe { self.forward_group_avx2(p, nodes, b, n, first, avx2) };
        }
        self.forward_group(p, nodes, b, n, first, None)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn forward_group_avx2(
        &self,
        p: &[f32],
        nodes: &[f32],
        b: usize,
        n: usize,
        first: usize,
        avx2: Avx2,
    ) -> Group {
        self.forward_group(p, nodes, b, n, first, Some(avx2))
    }

    /// [`FusedGat::backward_group`], compiled for AVX2 where the CPU has it.
    fn backward_group_fast(&self, p: &[f32], g: &Group, dr: &[L], dp: &mut [V]) {
        #[cfg(target_arch = "x86_64")]
        if let Some(avx2) = Avx2::detect() {
            // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
            return unsafe { self.backward_group_avx2(p, g, dr, dp, avx2) };
        }
        self.backward_group(p, g, dr, dp, None)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn backward_group_avx2(&self, p: &[f32], g: &Group, dr: &[L], dp: &mut [V], avx2: Avx2) {
        self.backward_group(p, g, dr, dp, Some(avx2))
    }

    /// Loads graphs `first..first + 8` (zero-padded past `b`) and runs the forward pass.
    /// Given `avx2`, the attention's sums run in AVX2 intrinsics.
    #[inline(always)]
    fn forward_group(
        &self,
        p: &[f32],
        nodes: &[f32],
        b: usize,
        n: usize,
        first: usize,
        avx2: Option<Avx2>,
    ) -> Group {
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
                GatAttention::with(shape.concat, avx2).forward_group(&z, shape.vectors(p), shape.dims(n));
            let width = shape.width();
            let bias = &p[shape.bias()..shape.bias() + width];
            self.bias_and_activation(&mut merged, bias, width);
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
        let (mut readout, mut argmax, mut argmin) = Default::default();
        eq19_readout(&last, n, self.last_out(), &mut readout, &mut argmax, &mut argmin);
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
    /// Given `avx2`, the attention's and the projection's sums run in AVX2
    /// intrinsics.
    #[inline(always)]
    fn backward_group(&self, p: &[f32], g: &Group, dr: &[L], dp: &mut [V], avx2: Option<Avx2>) {
        let (f, n) = (self.last_out(), g.n);
        let mut dh_last = vec![ZERO; n * f];
        eq19_readout_back(dr, &g.argmax, &g.argmin, n, f, &mut dh_last);
        let mut dh: Vec<V> = dh_last.iter().map(|&x| V::new(x)).collect();
        for (li, shape) in self.layers.iter().enumerate().rev() {
            let (inp, hf, width) = (shape.inp, shape.hf(), shape.width());
            let (x, y) = (&g.h[li], &g.h[li + 1]);
            self.activation_back(&mut dh, y);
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
            let dz = GatAttention::with(shape.concat, avx2).backward_group(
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
            weight_gradient(avx2, lanes_mut(&mut dp[shape.offset..shape.a_src()]), dzl, xl, n);
            if li == 0 {
                break;
            }
            let w = &p[shape.offset..shape.a_src()];
            let mut dx = vec![V::ZERO; n * inp];
            input_gradient(avx2, lanes_mut(&mut dx), w, dzl, n);
            dh = dx;
        }
    }
}

/// `dw[r][i] += sum_v dz[v][r] * x[v][i]`, each weight's terms in node
/// order; register-blocked in AVX2 intrinsics given `avx2`, the same values
/// bit for bit.
#[inline(always)]
fn weight_gradient(avx2: Option<Avx2>, dw: &mut [L], dz: &[L], x: &[L], n: usize) {
    #[cfg(target_arch = "x86_64")]
    if avx2.is_some() {
        // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
        return unsafe { weight_gradient_avx2(dw, dz, x, n) };
    }
    let _ = avx2;
    weight_gradient_of(dw, dz, x, n, |_, _| true);
}

/// [`weight_gradient`]'s plain loop, for the weights `(r, i)` that `which`
/// picks.
#[inline(always)]
fn weight_gradient_of(dw: &mut [L], dz: &[L], x: &[L], n: usize, which: impl Fn(usize, usize) -> bool) {
    let (hf, inp) = (dz.len() / n, x.len() / n);
    for r in 0..hf {
        for i in (0..inp).filter(|&i| which(r, i)) {
            let mut acc = dw[r * inp + i];
            for v in 0..n {
                fma_lanes(&mut acc, &dz[v * hf + r], &x[v * inp + i]);
            }
            dw[r * inp + i] = acc;
        }
    }
}

/// [`weight_gradient`] of every weight in AVX2, blocks of `ROWS x COLS`
/// weights held in registers while the nodes pass (each node's values then
/// load once a block, where one weight at a time every sum was one chain of
/// dependent adds); the weights outside the blocks one at a time. Each sum
/// adds its terms in node order, a multiply then an add: the same values bit
/// for bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn weight_gradient_avx2(dw: &mut [L], dz: &[L], x: &[L], n: usize) {
    use std::arch::x86_64::*;
    const ROWS: usize = 2;
    const COLS: usize = 6;
    let (hf, inp) = (dz.len() / n, x.len() / n);
    let (rows, cols) = (hf - hf % ROWS, inp - inp % COLS);
    for r0 in (0..rows).step_by(ROWS) {
        for i0 in (0..cols).step_by(COLS) {
            let mut acc = [[_mm256_setzero_ps(); COLS]; ROWS];
            for (a, row) in acc.iter_mut().enumerate() {
                for (b, acc) in row.iter_mut().enumerate() {
                    *acc = _mm256_loadu_ps(dw[(r0 + a) * inp + i0 + b].as_ptr());
                }
            }
            for v in 0..n {
                // One bounds check a node for each operand, not one a value.
                let dv: &[L; ROWS] = dz[v * hf + r0..][..ROWS].try_into().expect("ROWS values");
                let xv: &[L; COLS] = x[v * inp + i0..][..COLS].try_into().expect("COLS values");
                let d = dv.map(|d| _mm256_loadu_ps(d.as_ptr()));
                for (b, xb) in xv.iter().enumerate() {
                    let xb = _mm256_loadu_ps(xb.as_ptr());
                    for (row, &d) in acc.iter_mut().zip(&d) {
                        row[b] = _mm256_add_ps(row[b], _mm256_mul_ps(d, xb));
                    }
                }
            }
            for (a, row) in acc.iter().enumerate() {
                for (b, acc) in row.iter().enumerate() {
                    _mm256_storeu_ps(dw[(r0 + a) * inp + i0 + b].as_mut_ptr(), *acc);
                }
            }
        }
    }
    weight_gradient_of(dw, dz, x, n, |r, i| r >= rows || i >= cols);
}

/// `dx[v][i] = sum_r w[r][i] * dz[v][r]`, each sum's terms in the order of
/// `r`; six inputs at a time in AVX2 intrinsics given `avx2`, the same
/// values bit for bit.
#[inline(always)]
fn input_gradient(avx2: Option<Avx2>, dx: &mut [L], w: &[f32], dz: &[L], n: usize) {
    #[cfg(target_arch = "x86_64")]
    if avx2.is_some() {
        // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
        return unsafe { input_gradient_avx2(dx, w, dz, n) };
    }
    let _ = avx2;
    input_gradient_from(dx, w, dz, n, 0);
}

/// [`input_gradient`]'s plain loop, for the inputs `i >= from`.
#[inline(always)]
fn input_gradient_from(dx: &mut [L], w: &[f32], dz: &[L], n: usize, from: usize) {
    let (inp, hf) = (dx.len() / n, dz.len() / n);
    for v in 0..n {
        let dzv = &dz[v * hf..(v + 1) * hf];
        for i in from..inp {
            let mut acc = ZERO;
            for (r, d) in dzv.iter().enumerate() {
                fma_scalar(&mut acc, w[r * inp + i], d);
            }
            dx[v * inp + i] = acc;
        }
    }
}

/// [`input_gradient`] in AVX2: six inputs' sums side by side (one chain of
/// dependent adds each, where one at a time the chain was the whole loop),
/// the inputs left one at a time; the same values bit for bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn input_gradient_avx2(dx: &mut [L], w: &[f32], dz: &[L], n: usize) {
    use std::arch::x86_64::*;
    const COLS: usize = 6;
    let (inp, hf) = (dx.len() / n, dz.len() / n);
    let blocked = inp - inp % COLS;
    for v in 0..n {
        let dzv = &dz[v * hf..(v + 1) * hf];
        for i0 in (0..blocked).step_by(COLS) {
            let mut acc = [_mm256_setzero_ps(); COLS];
            for (d, w_row) in dzv.iter().zip(w.chunks_exact(inp)) {
                let d = _mm256_loadu_ps(d.as_ptr());
                // One bounds check a row, not one a weight.
                let w_cols: &[f32; COLS] = w_row[i0..i0 + COLS].try_into().expect("COLS weights");
                for (acc, &w) in acc.iter_mut().zip(w_cols) {
                    *acc = _mm256_add_ps(*acc, _mm256_mul_ps(_mm256_set1_ps(w), d));
                }
            }
            for (b, acc) in acc.iter().enumerate() {
                _mm256_storeu_ps(dx[v * inp + i0 + b].as_mut_ptr(), *acc);
            }
        }
    }
    input_gradient_from(dx, w, dz, n, blocked);
}

/// ReLU as `x > 0 ? x : 0`, which is what `maxps(x, 0)` gives for every
/// input, NaN and -0 included.
#[inline(always)]
fn relu(x: f32) -> f32 {
    if x > 0.0 {
        x
    } else {
        0.0
    }
}

/// `x = f(x + b)` over rows of `width` values, `b` the column's bias. On
/// plain lane arrays: in `wide`'s two-half vectors this loop stored each
/// half apart and loaded them back as one, a stall.
#[inline(always)]
fn bias_then(merged: &mut [V], bias: &[f32], width: usize, f: impl Fn(f32) -> f32) {
    for row in lanes_mut(merged).chunks_exact_mut(width) {
        for (y, &bj) in row.iter_mut().zip(bias) {
            let mut t = *y;
            for x in &mut t {
                *x = f(*x + bj);
            }
            *y = t;
        }
    }
}

/// `d = back(d, y)` value by value, on plain lane arrays.
#[inline(always)]
fn back_through(d: &mut [V], y: &[V], back: impl Fn(f32, f32) -> f32) {
    for (d, y) in lanes_mut(d).iter_mut().zip(lanes(y)) {
        let mut t = *d;
        for (dl, &yl) in t.iter_mut().zip(y) {
            *dl = back(*dl, yl);
        }
        *d = t;
    }
}

impl GroupedNetwork for FusedGat {
    const NAME: &'static str = "fused-gat";
    type Group = Group;
    type Scratch = ();

    fn param_count(&self) -> usize {
        self.layers.iter().map(LayerShape::len).sum()
    }

    fn out_width(&self) -> usize {
        5 * self.last_out()
    }

    fn group_forward(
        &self,
        _spare: Group,
        p: &[f32],
        nodes: &[f32],
        _edges: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Group {
        self.forward_group_fast(p, nodes, b, n, first)
    }

    fn group_output<'a>(&self, g: &'a Group) -> &'a [L] {
        &g.readout
    }

    fn prefetch_group(&self, g: &Group) {
        g.h.iter().chain(&g.z).for_each(|v| prefetch(v));
        g.attention.iter().for_each(GroupAttention::prefetch);
        prefetch(&g.readout);
        prefetch(&g.argmax);
        prefetch(&g.argmin);
    }

    fn group_backward(&self, p: &[f32], g: &Group, dout: &[L], dp: &mut [V], _scratch: &mut ()) {
        self.backward_group_fast(p, g, dout, dp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Widths that leave weights outside the blocks on both sides.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_blocked_weight_gradient_is_the_plain_one_bit_for_bit() {
        let Some(avx2) = Avx2::detect() else {
            return; // the plain sum is the only one there
        };
        let (n, hf, inp) = (5, 7, 13);
        let values = |len: usize, salt: f32| -> Vec<L> {
            (0..len)
                .map(|j| std::array::from_fn(|l| ((j * LANES + l) as f32 * 0.61 + salt).sin()))
                .collect()
        };
        let (dz, x) = (values(n * hf, 1.0), values(n * inp, 2.0));
        let mut blocked = values(hf * inp, 3.0);
        let mut plain = blocked.clone();
        weight_gradient(Some(avx2), &mut blocked, &dz, &x, n);
        weight_gradient(None, &mut plain, &dz, &x, n);
        assert_eq!(blocked, plain);
    }

    /// Widths that leave inputs outside the blocks of six.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_blocked_input_gradient_is_the_plain_one_bit_for_bit() {
        let Some(avx2) = Avx2::detect() else {
            return; // the plain sum is the only one there
        };
        let (n, hf, inp) = (4, 9, 14);
        let dz: Vec<L> = (0..n * hf)
            .map(|j| std::array::from_fn(|l| ((j * LANES + l) as f32 * 0.29).sin()))
            .collect();
        let w: Vec<f32> = (0..hf * inp).map(|j| (j as f32 * 0.71).cos()).collect();
        let (mut blocked, mut plain) = (vec![ZERO; n * inp], vec![ZERO; n * inp]);
        input_gradient(Some(avx2), &mut blocked, &w, &dz, n);
        input_gradient(None, &mut plain, &w, &dz, n);
        assert_eq!(blocked, plain);
    }
}
