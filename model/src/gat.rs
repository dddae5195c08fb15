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
use wide::f32x8 as V;

use crate::batch::GraphBatch;
use crate::config::{Activation, ModelConfig};
use crate::fam_hgnn::Pass;
#[cfg(target_arch = "x86_64")]
use crate::lanes::exp_avx2_many;
use crate::lanes::{
    add_lanes, exp_lanes, fma_lanes, fma_scalar, lanes, lanes_mut, load_vectors, mul_lanes, store_vectors,
    zip_lanes, Avx2, L, LANES, ZERO,
};
use crate::ops;
use crate::params::{xavier_uniform, ActValues, ParamSet};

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
    fused: crate::fused_gat::FusedGat,
    act_values: ActValues,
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
            act_values: ActValues::new(params),
            layers,
            activation: cfg.activation,
            fused: crate::fused_gat::FusedGat::new(&cfg.gnn_sizes, heads, cfg.activation),
        })
    }

    /// The layers and the Eq. 19 readout, `[B, 5F]`: the fused op
    /// ([`crate::fused_gat`]), one pass over the batch with a hand-written
    /// backward.
    pub fn forward(&self, batch: &GraphBatch, pass: Pass) -> Result<Tensor> {
        let params = if pass == Pass::Act {
            self.act_values.get(|| {
                ops::concat_values(
                    self.layers
                        .iter()
                        .flat_map(|l| [&l.w, &l.a_src, &l.a_dst, &l.bias]),
                )
            })?
        } else {
            let mut parts = Vec::new();
            for l in &self.layers {
                parts.extend([
                    l.w.flatten_all()?,
                    l.a_src.flatten_all()?,
                    l.a_dst.flatten_all()?,
                    l.bias.clone(),
                ]);
            }
            Tensor::cat(&parts, 0)?
        };
        self.fused.apply(&params, &batch.nodes, &batch.attention)
    }

    /// The same op by op in candle (its attention as [`GatAttention`]): the
    /// reference the fused op is tested against.
    pub fn forward_unfused(&self, batch: &GraphBatch) -> Result<Tensor> {
        crate::encoder::eq19_of_nodes(&self.embed(batch)?)
    }

    /// The last layer's width.
    pub fn out(&self) -> usize {
        self.layers.last().map_or(NODE_FEATURES, |l| l.out)
    }

    /// The node embeddings `[B, N, F]`, op by op.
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
        let merged = z.apply_op3(
            &self.a_src.contiguous()?,
            &self.a_dst.contiguous()?,
            GatAttention::new(self.concat),
        )?;
        let width = merged.dims3()?.2;
        ops::add_bias(&merged.reshape((b * n, width))?, &self.bias)?.reshape((b, n, width))
    }
}

/// Scores, softmax over the sources, the weighted sum and the heads' merge
/// of one GAT layer in one pass, eight graphs side by side in the lanes of
/// an `f32x8`: `(z [B, N, H, F], a_src [H, F], a_dst [H, F]) -> [B, N, W]`,
/// `W` being `H * F` (concatenated heads) or `F` (their mean), with a
/// hand-written backward for all three inputs. Per graph this is a few
/// thousand multiply-adds on rows of eight to ten values: one graph at a
/// time they neither vectorise nor amortise candle's per-op cost. The
/// arithmetic runs on plain `[f32; 8]` lanes, each step through a local
/// copy (see [`crate::lanes`]), which compiles eight wide under AVX2: in a
/// build without `target-cpu`, `wide`'s own vectors run as two halves.
pub(crate) struct GatAttention {
    concat: bool,
    /// Where the CPU runs AVX2: the weighted sums and dots then run in its
    /// intrinsics.
    avx2: Option<Avx2>,
    /// The forward pass's attention of every group, for the backward of the
    /// same application (each application builds its own op).
    cache: std::sync::Mutex<Option<Vec<GroupAttention>>>,
}

/// One group's attention `alpha[(v * n + u) * h + k]` (source `v`, node
/// `u`, head `k`). The backward recomputes the scores (for the LeakyReLU's
/// slope): a few multiply-adds per node, where keeping them would double
/// the memory the forward pass fills.
#[derive(Debug)]
pub(crate) struct GroupAttention {
    alpha: Vec<L>,
}

impl GroupAttention {
    /// Brings the attention into the caches ([`crate::lanes::prefetch`]).
    pub(crate) fn prefetch(&self) {
        crate::lanes::prefetch(&self.alpha);
    }
}

/// The sizes of one application.
#[derive(Clone, Copy)]
pub(crate) struct Dims {
    pub(crate) n: usize,
    pub(crate) h: usize,
    pub(crate) f: usize,
}

impl Dims {
    /// The features of node `v`, head `k`: a row of `z`.
    #[inline(always)]
    fn row(&self, v: usize, k: usize) -> std::ops::Range<usize> {
        let at = (v * self.h + k) * self.f;
        at..at + self.f
    }
    /// The edge `v -> u` of head `k`.
    #[inline(always)]
    fn edge(&self, v: usize, u: usize, k: usize) -> usize {
        (v * self.n + u) * self.h + k
    }
}

/// A layer's attention vectors, `[H, F]` each: the source's half and the
/// destination's.
#[derive(Clone, Copy)]
pub(crate) struct Vectors<'a> {
    pub(crate) src: &'a [f32],
    pub(crate) dst: &'a [f32],
}

/// The gradients of the attention vectors, lane by lane, summed over groups.
pub(crate) struct VectorGrads {
    pub(crate) src: Vec<V>,
    pub(crate) dst: Vec<V>,
}

#[inline(always)]
fn leaky(x: L) -> L {
    let mut out = x;
    for l in 0..LANES {
        out[l] = if x[l] > 0.0 { x[l] } else { x[l] * 0.2 };
    }
    out
}

/// The LeakyReLU's slope at `x`.
#[inline(always)]
fn leaky_slope(x: L) -> L {
    let mut out = x;
    for l in 0..LANES {
        out[l] = if x[l] > 0.0 { 1.0 } else { 0.2 };
    }
    out
}

/// `a . z_vk` for every node `v` and head `k` of a group.
#[inline(always)]
fn scores(a: &[f32], z: &[L], d: Dims) -> Vec<L> {
    let mut s = vec![ZERO; d.n * d.h];
    for v in 0..d.n {
        for k in 0..d.h {
            let mut acc = ZERO;
            for (&a, z) in a[k * d.f..(k + 1) * d.f].iter().zip(&z[d.row(v, k)]) {
                fma_scalar(&mut acc, a, z);
            }
            s[v * d.h + k] = acc;
        }
    }
    s
}

/// The source's and the destination's scores of a group, `(s_src, s_dst)`;
/// given `avx2`, both in one pass over `z` in AVX2 intrinsics (each row
/// loaded once for the two), the same values bit for bit.
#[inline(always)]
fn both_scores(a: Vectors, z: &[L], d: Dims, avx2: Option<Avx2>) -> (Vec<L>, Vec<L>) {
    #[cfg(target_arch = "x86_64")]
    if avx2.is_some() {
        // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
        return unsafe { both_scores_avx2(a, z, d) };
    }
    let _ = avx2;
    (scores(a.src, z, d), scores(a.dst, z, d))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn both_scores_avx2(a: Vectors, z: &[L], d: Dims) -> (Vec<L>, Vec<L>) {
    use std::arch::x86_64::*;
    let (mut src, mut dst) = (vec![ZERO; d.n * d.h], vec![ZERO; d.n * d.h]);
    for v in 0..d.n {
        for k in 0..d.h {
            let head = k * d.f..(k + 1) * d.f;
            let (a_src, a_dst, row) = (&a.src[head.clone()], &a.dst[head], &z[d.row(v, k)]);
            let (mut s, mut t) = (_mm256_setzero_ps(), _mm256_setzero_ps());
            for ((&a_s, &a_d), z) in a_src.iter().zip(a_dst).zip(row) {
                let z = _mm256_loadu_ps(z.as_ptr());
                s = _mm256_add_ps(s, _mm256_mul_ps(_mm256_set1_ps(a_s), z));
                t = _mm256_add_ps(t, _mm256_mul_ps(_mm256_set1_ps(a_d), z));
            }
            _mm256_storeu_ps(src[v * d.h + k].as_mut_ptr(), s);
            _mm256_storeu_ps(dst[v * d.h + k].as_mut_ptr(), t);
        }
    }
    (src, dst)
}

/// The attention of a group: the softmax over the sources `v` of
/// `LeakyReLU(s_src[v] + s_dst[u])`, for every node `u` and head `k`. Given
/// `avx2`, each softmax runs in AVX2 intrinsics, the same values bit for bit.
#[inline(always)]
fn group_attention(z: &[L], a: Vectors, d: Dims, avx2: Option<Avx2>) -> GroupAttention {
    let (s_src, s_dst) = both_scores(a, z, d, avx2);
    let mut e = vec![ZERO; d.n];
    let mut alpha = vec![ZERO; d.n * d.n * d.h];
    for u in 0..d.n {
        for k in 0..d.h {
            #[cfg(target_arch = "x86_64")]
            if avx2.is_some() {
                // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
                unsafe { softmax_avx2(&mut alpha, &mut e, &s_src, s_dst[u * d.h + k], u, k, d) };
                continue;
            }
            let _ = avx2;
            let mut top = [f32::MIN; LANES];
            for (v, e) in e.iter_mut().enumerate() {
                *e = leaky(add_lanes(s_src[v * d.h + k], s_dst[u * d.h + k]));
                top = zip_lanes(top, *e, |t, e| if e > t { e } else { t });
            }
            let mut total = ZERO;
            for (v, &e) in e.iter().enumerate() {
                let w = exp_lanes(zip_lanes(e, top, |e, t| e - t));
                alpha[d.edge(v, u, k)] = w;
                total = add_lanes(total, w);
            }
            for v in 0..d.n {
                let i = d.edge(v, u, k);
                alpha[i] = zip_lanes(alpha[i], total, |w, t| w / t);
            }
        }
    }
    GroupAttention { alpha }
}

/// The softmax of [`group_attention`] for node `u` and head `k`, in AVX2:
/// the exponentials [`SOFTMAX_SIDE`] at a time (see [`exp_avx2_many`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn softmax_avx2(alpha: &mut [L], e: &mut [L], s_src: &[L], s_dst: L, u: usize, k: usize, d: Dims) {
    use std::arch::x86_64::*;
    let load = |x: &L| _mm256_loadu_ps(x.as_ptr());
    let zero = _mm256_setzero_ps();
    let dst = load(&s_dst);
    let mut top = _mm256_set1_ps(f32::MIN);
    for (v, e) in e.iter_mut().enumerate() {
        let x = _mm256_add_ps(load(&s_src[v * d.h + k]), dst);
        // LeakyReLU: `x` where it is positive, `0.2 x` elsewhere.
        let leaky = _mm256_blendv_ps(
            _mm256_mul_ps(x, _mm256_set1_ps(0.2)),
            x,
            _mm256_cmp_ps::<_CMP_GT_OQ>(x, zero),
        );
        _mm256_storeu_ps(e.as_mut_ptr(), leaky);
        // `e > top ? e : top`, as the plain loop's comparison.
        top = _mm256_max_ps(leaky, top);
    }
    let mut total = zero;
    let blocked = d.n - d.n % SOFTMAX_SIDE;
    for v0 in (0..blocked).step_by(SOFTMAX_SIDE) {
        let w = exp_avx2_many::<SOFTMAX_SIDE>(std::array::from_fn(|i| _mm256_sub_ps(load(&e[v0 + i]), top)));
        for (i, w) in w.into_iter().enumerate() {
            _mm256_storeu_ps(alpha[d.edge(v0 + i, u, k)].as_mut_ptr(), w);
            total = _mm256_add_ps(total, w);
        }
    }
    for v in blocked..d.n {
        let [w] = exp_avx2_many([_mm256_sub_ps(load(&e[v]), top)]);
        _mm256_storeu_ps(alpha[d.edge(v, u, k)].as_mut_ptr(), w);
        total = _mm256_add_ps(total, w);
    }
    for v in 0..d.n {
        let a = &mut alpha[d.edge(v, u, k)];
        _mm256_storeu_ps(a.as_mut_ptr(), _mm256_div_ps(load(a), total));
    }
}

/// Exponentials computed side by side in [`softmax_avx2`].
#[cfg(target_arch = "x86_64")]
const SOFTMAX_SIDE: usize = 4;

/// Every `step`-th element from `first`: a weight or row of each term of a
/// weighted sum.
#[derive(Clone, Copy)]
struct Strided {
    first: usize,
    step: usize,
}

/// `out[j] += sum_t w[t] * row_t[j]` over `count` terms, in their order: the
/// weights `w[weights.first + t * weights.step]`, the rows of `out.len()`
/// values from `rows.first + t * rows.step`. In AVX2 intrinsics given `avx2`
/// (a multiply then an add, as here: the same values bit for bit); the
/// compiler's own vectorisation of this loop over `[f32; 8]` rows changed
/// from build to build, at times into byte-mask shuffles.
#[inline(always)]
fn weighted_rows(
    avx2: Option<Avx2>,
    out: &mut [L],
    w: &[L],
    weights: Strided,
    rows_of: &[L],
    rows: Strided,
    count: usize,
) {
    #[cfg(target_arch = "x86_64")]
    if avx2.is_some() {
        // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
        return unsafe { weighted_rows_avx2(out, w, weights, rows_of, rows, count) };
    }
    let _ = avx2;
    let f = out.len();
    for t in 0..count {
        let wt = w[weights.first + t * weights.step];
        let first = rows.first + t * rows.step;
        for (o, x) in out.iter_mut().zip(&rows_of[first..first + f]) {
            fma_lanes(o, &wt, x);
        }
    }
}

/// [`weighted_rows`] in AVX2: up to [`HELD_COLUMNS`] columns of `out` held
/// in registers while the terms pass (a row of the paper's widths at once,
/// where four at a time left the rest one by one), block after block.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn weighted_rows_avx2(
    out: &mut [L],
    w: &[L],
    weights: Strided,
    rows_of: &[L],
    rows: Strided,
    count: usize,
) {
    let f = out.len();
    let mut j0 = 0;
    while j0 < f {
        let cols = (f - j0).min(HELD_COLUMNS);
        let out = &mut out[j0..j0 + cols];
        let rows = Strided {
            first: rows.first + j0,
            ..rows
        };
        // A block of `cols` columns, a size the compiler knows.
        macro_rules! block_of {
            ($($c:literal)*) => {
                match cols {
                    $($c => weighted_block::<$c>(out, w, weights, rows_of, rows, count),)*
                    _ => unreachable!("at most HELD_COLUMNS columns"),
                }
            };
        }
        block_of!(1 2 3 4 5 6 7 8 9 10 11 12);
        j0 += cols;
    }
}

/// Columns a block of [`weighted_rows_avx2`] holds in registers: with the
/// weight and a row's value, fourteen of the sixteen.
#[cfg(target_arch = "x86_64")]
const HELD_COLUMNS: usize = 12;

/// [`weighted_rows`] of `C` columns, each column's sum in a register, the
/// terms in order: one bounds check a term, not one a value.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn weighted_block<const C: usize>(
    out: &mut [L],
    w: &[L],
    weights: Strided,
    rows_of: &[L],
    rows: Strided,
    count: usize,
) {
    use std::arch::x86_64::*;
    let out: &mut [L; C] = out.try_into().expect("C columns");
    let mut acc = [_mm256_setzero_ps(); C];
    for (acc, o) in acc.iter_mut().zip(out.iter()) {
        *acc = _mm256_loadu_ps(o.as_ptr());
    }
    for t in 0..count {
        let wt = _mm256_loadu_ps(w[weights.first + t * weights.step].as_ptr());
        let row: &[L; C] = rows_of[rows.first + t * rows.step..][..C]
            .try_into()
            .expect("C values");
        for (acc, x) in acc.iter_mut().zip(row) {
            *acc = _mm256_add_ps(*acc, _mm256_mul_ps(wt, _mm256_loadu_ps(x.as_ptr())));
        }
    }
    for (o, acc) in out.iter_mut().zip(acc) {
        _mm256_storeu_ps(o.as_mut_ptr(), acc);
    }
}

/// `out[at.first + t * at.step] = x . row_t` over `count` rows (of
/// `x.len()` values from `rows.first + t * rows.step`), each dot's terms in
/// order; in AVX2 intrinsics given `avx2`, four dots side by side, the same
/// values bit for bit.
#[inline(always)]
fn row_dots(
    avx2: Option<Avx2>,
    out: &mut [L],
    at: Strided,
    x: &[L],
    rows_of: &[L],
    rows: Strided,
    count: usize,
) {
    #[cfg(target_arch = "x86_64")]
    if avx2.is_some() {
        // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
        return unsafe { row_dots_avx2(out, at, x, rows_of, rows, count) };
    }
    let _ = avx2;
    row_dots_from(out, at, x, rows_of, rows, 0..count);
}

/// [`row_dots`] of the rows `terms`, one at a time.
#[inline(always)]
fn row_dots_from(
    out: &mut [L],
    at: Strided,
    x: &[L],
    rows_of: &[L],
    rows: Strided,
    terms: std::ops::Range<usize>,
) {
    for t in terms {
        let first = rows.first + t * rows.step;
        let mut sum = ZERO;
        for (x, r) in x.iter().zip(&rows_of[first..first + x.len()]) {
            fma_lanes(&mut sum, x, r);
        }
        out[at.first + t * at.step] = sum;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn row_dots_avx2(out: &mut [L], at: Strided, x: &[L], rows_of: &[L], rows: Strided, count: usize) {
    use std::arch::x86_64::*;
    const SIDE: usize = 4;
    let f = x.len();
    let blocked = count - count % SIDE;
    for t0 in (0..blocked).step_by(SIDE) {
        // The block's rows as slices of `f`, checked once each.
        let mut side: [&[L]; SIDE] = [&[]; SIDE];
        for (b, r) in side.iter_mut().enumerate() {
            *r = &rows_of[rows.first + (t0 + b) * rows.step..][..f];
        }
        let mut acc = [_mm256_setzero_ps(); SIDE];
        for (j, xj) in x.iter().enumerate() {
            let xj = _mm256_loadu_ps(xj.as_ptr());
            for (acc, r) in acc.iter_mut().zip(&side) {
                *acc = _mm256_add_ps(*acc, _mm256_mul_ps(xj, _mm256_loadu_ps(r[j].as_ptr())));
            }
        }
        for (b, acc) in acc.iter().enumerate() {
            _mm256_storeu_ps(out[at.first + (t0 + b) * at.step].as_mut_ptr(), *acc);
        }
    }
    row_dots_from(out, at, x, rows_of, rows, blocked..count);
}

impl GatAttention {
    pub(crate) fn new(concat: bool) -> Self {
        Self::with(concat, Avx2::detect())
    }

    /// The op of a caller that checked the CPU already (`None`: the plain loops).
    pub(crate) fn with(concat: bool, avx2: Option<Avx2>) -> Self {
        Self {
            concat,
            avx2,
            cache: Default::default(),
        }
    }

    fn width(&self, d: Dims) -> usize {
        if self.concat {
            d.h * d.f
        } else {
            d.f
        }
    }

    /// The merged output of one group (`[N, W]` per lane) and its attention.
    #[inline(always)]
    pub(crate) fn forward_group(&self, z: &[V], a: Vectors, d: Dims) -> (Vec<V>, GroupAttention) {
        let z = lanes(z);
        let att = group_attention(z, a, d, self.avx2);
        let mut mixed = vec![V::ZERO; d.n * d.h * d.f];
        let m = lanes_mut(&mut mixed);
        // `h'_u = sum_v alpha_vu z_v`, the sources in order.
        for u in 0..d.n {
            for k in 0..d.h {
                let weights = Strided {
                    first: u * d.h + k,
                    step: d.n * d.h,
                };
                let rows = Strided {
                    first: k * d.f,
                    step: d.h * d.f,
                };
                weighted_rows(self.avx2, &mut m[d.row(u, k)], &att.alpha, weights, z, rows, d.n);
            }
        }
        if self.concat {
            return (mixed, att);
        }
        let heads = [d.h as f32; LANES];
        let mut mean = vec![V::ZERO; d.n * d.f];
        let means = lanes_mut(&mut mean);
        for u in 0..d.n {
            for k in 0..d.h {
                for (m, &x) in means[u * d.f..(u + 1) * d.f].iter_mut().zip(&m[d.row(u, k)]) {
                    *m = add_lanes(*m, x);
                }
            }
            for m in &mut means[u * d.f..(u + 1) * d.f] {
                *m = zip_lanes(*m, heads, |m, h| m / h);
            }
        }
        (mean, att)
    }

    /// The gradients of one group: `dz` (returned) and, summed into
    /// `da_src`, `da_dst`, the attention vectors', from `g`, the merged
    /// output's.
    #[inline(always)]
    pub(crate) fn backward_group(
        &self,
        z: &[V],
        att: &GroupAttention,
        g: &[V],
        a: Vectors,
        d: Dims,
        grads: &mut VectorGrads,
    ) -> Vec<V> {
        let (z, g) = (lanes(z), lanes(g));
        // The gradient of every head's mix: the merge's backward.
        let g_mixed: Vec<L> = if self.concat {
            g.to_vec()
        } else {
            let heads = [d.h as f32; LANES];
            let mut full = vec![ZERO; d.n * d.h * d.f];
            for u in 0..d.n {
                for k in 0..d.h {
                    for (x, &g) in full[d.row(u, k)].iter_mut().zip(&g[u * d.f..(u + 1) * d.f]) {
                        *x = zip_lanes(g, heads, |g, h| g / h);
                    }
                }
            }
            full
        };
        // Through the weighted sum: to z directly and to alpha.
        let mut dz_out = vec![V::ZERO; d.n * d.h * d.f];
        let dz = lanes_mut(&mut dz_out);
        let mut dalpha = vec![ZERO; d.n * d.n * d.h];
        for v in 0..d.n {
            for k in 0..d.h {
                let weights = Strided {
                    first: v * d.n * d.h + k,
                    step: d.h,
                };
                let rows = Strided {
                    first: k * d.f,
                    step: d.h * d.f,
                };
                weighted_rows(
                    self.avx2,
                    &mut dz[d.row(v, k)],
                    &att.alpha,
                    weights,
                    &g_mixed,
                    rows,
                    d.n,
                );
                let edges = Strided {
                    first: d.edge(v, 0, k),
                    step: d.h,
                };
                row_dots(
                    self.avx2,
                    &mut dalpha,
                    edges,
                    &z[d.row(v, k)],
                    &g_mixed,
                    rows,
                    d.n,
                );
            }
        }
        // Through the softmax over v and the LeakyReLU, to the two scores.
        let (s_src, s_dst) = both_scores(a, z, d, self.avx2);
        let mut ds_src = vec![ZERO; d.n * d.h];
        let mut ds_dst = vec![ZERO; d.n * d.h];
        for u in 0..d.n {
            for k in 0..d.h {
                let mut dot = ZERO;
                for v in 0..d.n {
                    let i = d.edge(v, u, k);
                    fma_lanes(&mut dot, &att.alpha[i], &dalpha[i]);
                }
                // `u`'s sum in a register: in place, each term waited for
                // the last one's store.
                let mut to_dst = ds_dst[u * d.h + k];
                for v in 0..d.n {
                    let i = d.edge(v, u, k);
                    let slope = leaky_slope(add_lanes(s_src[v * d.h + k], s_dst[u * d.h + k]));
                    let centred = zip_lanes(dalpha[i], dot, |a, b| a - b);
                    let de = mul_lanes(mul_lanes(att.alpha[i], centred), slope);
                    ds_src[v * d.h + k] = add_lanes(ds_src[v * d.h + k], de);
                    to_dst = add_lanes(to_dst, de);
                }
                ds_dst[u * d.h + k] = to_dst;
            }
        }
        // Through the scores s = a . z.
        let (gsrc, gdst) = (lanes_mut(&mut grads.src), lanes_mut(&mut grads.dst));
        for v in 0..d.n {
            for k in 0..d.h {
                let (s, t) = (ds_src[v * d.h + k], ds_dst[v * d.h + k]);
                let head = k * d.f..(k + 1) * d.f;
                let sums = gsrc[head.clone()].iter_mut().zip(&mut gdst[head.clone()]);
                let vectors = a.src[head.clone()].iter().zip(&a.dst[head]);
                let rows = dz[d.row(v, k)].iter_mut().zip(&z[d.row(v, k)]);
                for (((dz, z), (ds, dd)), (&a_s, &a_d)) in rows.zip(sums).zip(vectors) {
                    fma_lanes(ds, &s, z);
                    fma_lanes(dd, &t, z);
                    let mut both = ZERO;
                    for l in 0..LANES {
                        both[l] = a_s * s[l] + a_d * t[l];
                    }
                    *dz = add_lanes(*dz, both);
                }
            }
        }
        dz_out
    }

    /// [`GatAttention::forward_group`], compiled for AVX2 where the CPU has
    /// it (the vectors' halves then merge into one register); the
    /// arithmetic, and so every result, is the same on either path.
    fn forward_group_fast(&self, z: &[V], a: Vectors, d: Dims) -> (Vec<V>, GroupAttention) {
        #[cfg(target_arch = "x86_64")]
        if self.avx2.is_some() {
            // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
            return unsafe { self.forward_group_avx2(z, a, d) };
        }
        self.forward_group(z, a, d)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn forward_group_avx2(&self, z: &[V], a: Vectors, d: Dims) -> (Vec<V>, GroupAttention) {
        self.forward_group(z, a, d)
    }

    /// [`GatAttention::backward_group`], compiled for AVX2 where the CPU has it.
    fn backward_group_fast(
        &self,
        z: &[V],
        att: &GroupAttention,
        g: &[V],
        a: Vectors,
        d: Dims,
        grads: &mut VectorGrads,
    ) -> Vec<V> {
        #[cfg(target_arch = "x86_64")]
        if self.avx2.is_some() {
            // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
            return unsafe { self.backward_group_avx2(z, att, g, a, d, grads) };
        }
        self.backward_group(z, att, g, a, d, grads)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn backward_group_avx2(
        &self,
        z: &[V],
        att: &GroupAttention,
        g: &[V],
        a: Vectors,
        d: Dims,
        grads: &mut VectorGrads,
    ) -> Vec<V> {
        self.backward_group(z, att, g, a, d, grads)
    }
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
        let d = Dims { n, h, f };
        let width = self.width(d);
        let mut out = vec![0.0f32; b * n * width];
        let mut cache = Vec::with_capacity(b.div_ceil(LANES));
        let (mut scratch, mut zv) = (Vec::new(), Vec::new());
        for first in (0..b).step_by(LANES) {
            load_vectors(z, b, n * h * f, first, &mut scratch, &mut zv);
            let (merged, att) = self.forward_group_fast(
                &zv,
                Vectors {
                    src: a_src,
                    dst: a_dst,
                },
                d,
            );
            store_vectors(&merged, b, first, &mut scratch, &mut out);
            cache.push(att);
        }
        *self.cache.lock().expect("the cache lock") = Some(cache);
        Ok((CpuStorage::F32(out), Shape::from((b, n, width))))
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
        let d = Dims { n, h, f };
        let zs = z.flatten_all()?.to_vec1::<f32>()?;
        let (asrc, adst) = (
            a_src.flatten_all()?.to_vec1::<f32>()?,
            a_dst.flatten_all()?.to_vec1::<f32>()?,
        );
        let gs = grad.flatten_all()?.to_vec1::<f32>()?;
        let mut dz = vec![0.0f32; zs.len()];
        let mut grads = VectorGrads {
            src: vec![V::ZERO; h * f],
            dst: vec![V::ZERO; h * f],
        };
        let a = Vectors {
            src: &asrc,
            dst: &adst,
        };
        let cached = self
            .cache
            .lock()
            .expect("the cache lock")
            .take()
            .filter(|c| c.len() == b.div_ceil(LANES));
        let (mut scratch, mut zv, mut gv) = (Vec::new(), Vec::new(), Vec::new());
        for (group, first) in (0..b).step_by(LANES).enumerate() {
            load_vectors(&zs, b, n * h * f, first, &mut scratch, &mut zv);
            load_vectors(&gs, b, n * self.width(d), first, &mut scratch, &mut gv);
            let computed;
            let att = match &cached {
                Some(c) => &c[group],
                None => {
                    computed = group_attention(lanes(&zv), a, d, self.avx2);
                    &computed
                }
            };
            let dzv = self.backward_group_fast(&zv, att, &gv, a, d, &mut grads);
            store_vectors(&dzv, b, first, &mut scratch, &mut dz);
        }
        // Lanes past the batch carry a zero gradient, hence zero sums.
        let total = |v: &[V]| -> Vec<f32> { v.iter().map(|x| x.to_array().iter().sum()).collect() };
        let dev = z.device();
        Ok((
            Some(Tensor::from_vec(dz, (b, n, h, f), dev)?),
            Some(Tensor::from_vec(total(&grads.src), (h, f), dev)?),
            Some(Tensor::from_vec(total(&grads.dst), (h, f), dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn values(len: usize, salt: usize) -> Vec<f32> {
        (0..len)
            .map(|i| ((i * 7919 + salt * 104729) % 1000) as f32 / 500.0 - 1.0)
            .collect()
    }

    /// The layer's attention op by op in candle: scores, LeakyReLU, softmax
    /// over the sources, weighted sum, merge.
    fn op_by_op(z: &Tensor, a_src: &Tensor, a_dst: &Tensor, concat: bool) -> Tensor {
        let (b, n, h, f) = z.dims4().unwrap();
        let score = |a: &Tensor| {
            z.broadcast_mul(&a.unsqueeze(0).unwrap().unsqueeze(0).unwrap())
                .unwrap()
                .sum(3)
                .unwrap()
        };
        let (s_src, s_dst) = (score(a_src), score(a_dst));
        // e[b, v, u, k] = s_src[b, v, k] + s_dst[b, u, k]
        let e = s_src
            .unsqueeze(2)
            .unwrap()
            .broadcast_add(&s_dst.unsqueeze(1).unwrap())
            .unwrap();
        let leaky = (e.relu().unwrap() - (e.neg().unwrap().relu().unwrap() * 0.2).unwrap()).unwrap();
        let alpha = candle_nn::ops::softmax(&leaky, 1).unwrap();
        // [B, K, U, V] x [B, K, V, J] -> [B, K, U, J]
        let mixed = alpha
            .permute((0, 3, 2, 1))
            .unwrap()
            .contiguous()
            .unwrap()
            .matmul(&z.permute((0, 2, 1, 3)).unwrap().contiguous().unwrap())
            .unwrap()
            .permute((0, 2, 1, 3))
            .unwrap();
        if concat {
            mixed.contiguous().unwrap().reshape((b, n, h * f)).unwrap()
        } else {
            mixed.mean(2).unwrap()
        }
    }

    /// `len` lanes of distinct values, from `salt`.
    fn test_lanes(len: usize, salt: f32) -> Vec<L> {
        (0..len)
            .map(|j| std::array::from_fn(|l| ((j * LANES + l) as f32 * 0.43 + salt).cos()))
            .collect()
    }

    /// The weighted rows and the dots in intrinsics, on widths and counts
    /// outside their blocks of four.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_attention_kernels_in_intrinsics_are_the_plain_ones_bit_for_bit() {
        let Some(avx2) = Avx2::detect() else {
            return; // the plain loops are the only ones there
        };
        let bits = |x: &[L]| -> Vec<u32> { x.iter().flatten().map(|v| v.to_bits()).collect() };
        // Widths of one block, of a whole one, and of more than one.
        for f in [1, 4, 11, 12, 13, 30] {
            let count = 6;
            let (w, rows_of) = (test_lanes(3 * count + 1, 1.0), test_lanes(2 * f * count, 2.0));
            let (weights, rows) = (
                Strided { first: 1, step: 3 },
                Strided {
                    first: 3,
                    step: 2 * f - 1,
                },
            );
            let mut ours = test_lanes(f, 3.0);
            let mut plain = ours.clone();
            weighted_rows(Some(avx2), &mut ours, &w, weights, &rows_of, rows, count);
            weighted_rows(None, &mut plain, &w, weights, &rows_of, rows, count);
            assert_eq!(bits(&ours), bits(&plain), "{f} columns");
        }

        // Dots: a count of rows outside the blocks of four.
        let (count, f) = (7, 10);
        let (x, rows_of) = (test_lanes(f, 1.0), test_lanes(3 * f * count, 2.0));
        let (at, rows) = (
            Strided { first: 2, step: 3 },
            Strided {
                first: 5,
                step: 3 * f - 2,
            },
        );
        let (mut ours, mut plain) = (vec![ZERO; 3 * count], vec![ZERO; 3 * count]);
        row_dots(Some(avx2), &mut ours, at, &x, &rows_of, rows, count);
        row_dots(None, &mut plain, at, &x, &rows_of, rows, count);
        assert_eq!(bits(&ours), bits(&plain));
    }

    /// The softmax in intrinsics, side by side, for node counts inside and
    /// outside its blocks, on scores wide enough that some weights underflow
    /// to subnormals and zero.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_attention_softmax_in_intrinsics_is_the_plain_one_bit_for_bit() {
        let Some(avx2) = Avx2::detect() else {
            return; // the plain loops are the only ones there
        };
        let mut smallest = f32::MAX;
        for n in [1, 2, 3, 4, 5, 8, 9, 15] {
            let d = Dims { n, h: 3, f: 5 };
            let z: Vec<L> = test_lanes(n * d.h * d.f, n as f32)
                .into_iter()
                .enumerate()
                .map(|(j, x)| x.map(|x| x * (1 + j % 7) as f32 * 30.0))
                .collect();
            let (src, dst) = (values(d.h * d.f, 1), values(d.h * d.f, 2));
            let a = Vectors { src: &src, dst: &dst };
            let ours = group_attention(&z, a, d, Some(avx2)).alpha;
            let plain = group_attention(&z, a, d, None).alpha;
            let bits = |x: &[L]| -> Vec<u32> { x.iter().flatten().map(|v| v.to_bits()).collect() };
            assert_eq!(bits(&ours), bits(&plain), "{n} nodes");
            let (ours, plain) = (both_scores(a, &z, d, Some(avx2)), both_scores(a, &z, d, None));
            assert_eq!(bits(&ours.0), bits(&plain.0), "{n} nodes' source scores");
            assert_eq!(bits(&ours.1), bits(&plain.1), "{n} nodes' destination scores");
            let ours = group_attention(&z, a, d, Some(avx2)).alpha;
            smallest = ours.iter().flatten().fold(smallest, |m, &w| m.min(w));
        }
        assert_eq!(smallest, 0.0, "no weight underflowed");
    }

    /// Values and all three gradients equal the op-by-op network's, with
    /// concatenated and averaged heads, for a batch that is not a whole
    /// number of groups.
    #[test]
    fn the_fused_attention_is_the_op_by_op_one() {
        let dev = Device::Cpu;
        let (b, n, h, f) = (11, 9, 3, 10);
        for concat in [true, false] {
            let z = Var::from_vec(values(b * n * h * f, 1), (b, n, h, f), &dev).unwrap();
            let s = Var::from_vec(values(h * f, 2), (h, f), &dev).unwrap();
            let d = Var::from_vec(values(h * f, 3), (h, f), &dev).unwrap();
            let width = if concat { h * f } else { f };
            let weights = Tensor::from_vec(values(b * n * width, 4), (b, n, width), &dev).unwrap();
            let fused = z
                .as_tensor()
                .apply_op3(s.as_tensor(), d.as_tensor(), GatAttention::new(concat))
                .unwrap();
            let reference = op_by_op(z.as_tensor(), s.as_tensor(), d.as_tensor(), concat);
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (x, y) in flat(&fused).iter().zip(flat(&reference)) {
                assert!((x - y).abs() < 1e-5, "concat {concat}: {x} against {y}");
            }
            let grads_of = |out: &Tensor| (out * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            let (gf, gr) = (grads_of(&fused), grads_of(&reference));
            for var in [&z, &s, &d] {
                let (x, y) = (flat(gf.get(var).unwrap()), flat(gr.get(var).unwrap()));
                let scale = y.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                for (x, y) in x.iter().zip(&y) {
                    assert!(
                        (x - y).abs() <= 1e-5 * scale.max(1.0),
                        "concat {concat}: {x} against {y}"
                    );
                }
            }
        }
    }

    /// The fused attention's gradients against central differences.
    #[test]
    fn the_attention_gradient_checks() {
        let dev = Device::Cpu;
        let (b, n, h, f) = (2, 4, 3, 2);
        for concat in [true, false] {
            let (z0, s0, d0) = (values(b * n * h * f, 1), values(h * f, 2), values(h * f, 3));
            let width = if concat { h * f } else { f };
            let wt = Tensor::from_vec(values(b * n * width, 4), (b, n, width), &dev).unwrap();
            let loss = |z: &Tensor, s: &Tensor, d: &Tensor| -> Tensor {
                (z.apply_op3(s, d, GatAttention::new(concat)).unwrap() * &wt)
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
                        "concat {concat}, input {which}, [{i}]: numeric {numeric}, analytic {}",
                        analytic[i]
                    );
                }
            }
        }
    }
}
