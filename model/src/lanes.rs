//! Eight graphs side by side: the lane type of the fused ops, whose every
//! multiply-add is then one vector operation over a group of the batch.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use wide::f32x8;

/// Graphs per group.
pub const LANES: usize = 8;
/// One value of each graph of a group.
pub type L = [f32; LANES];
/// Zero in every lane.
pub const ZERO: L = [0.0; LANES];

/// `d += a * b`, lane by lane. Through a local copy, so that the compiler
/// sees a register-sized value and vectorises it (in place, it may not).
#[inline(always)]
pub fn fma_lanes(d: &mut L, a: &L, b: &L) {
    let mut t = *d;
    for l in 0..LANES {
        t[l] += a[l] * b[l];
    }
    *d = t;
}

/// `d += a * b` with a scalar `a`.
#[inline(always)]
pub fn fma_scalar(d: &mut L, a: f32, b: &L) {
    let mut t = *d;
    for l in 0..LANES {
        t[l] += a * b[l];
    }
    *d = t;
}

/// `f` of two values lane by lane, on a local copy (see [`fma_lanes`]).
#[inline(always)]
pub fn zip_lanes(a: L, b: L, f: impl Fn(f32, f32) -> f32) -> L {
    let mut out = a;
    for l in 0..LANES {
        out[l] = f(a[l], b[l]);
    }
    out
}

/// `a + b`, lane by lane.
#[inline(always)]
pub fn add_lanes(a: L, b: L) -> L {
    zip_lanes(a, b, |x, y| x + y)
}

/// `a * b`, lane by lane.
#[inline(always)]
pub fn mul_lanes(a: L, b: L) -> L {
    zip_lanes(a, b, |x, y| x * y)
}

/// Asks the CPU to bring `values` into its caches; only a hint, it changes
/// nothing else (and does nothing off x86-64).
pub fn prefetch<T>(values: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // Every 64-byte line the values touch, whatever their size: one
        // address a line, and the last byte for the line a misaligned start
        // leaves over.
        let start = values.as_ptr().cast::<i8>();
        let bytes = std::mem::size_of_val(values);
        for offset in (0..bytes).step_by(64).chain(bytes.checked_sub(1)) {
            // SAFETY: a prefetch reads nothing and cannot fault; SSE is part
            // of x86-64. `offset` is inside the slice's bytes.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(start.add(offset)) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = values;
}

/// Proof that this CPU runs AVX2: only [`Avx2::detect`] builds one, after
/// the CPU's check, so that a safe function handed one may call the AVX2
/// kernels (`None` in its place takes the plain loops).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Avx2 {
    _checked: (),
}

impl Avx2 {
    /// `Some` where the CPU runs AVX2.
    pub(crate) fn detect() -> Option<Self> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            return Some(Self { _checked: () });
        }
        None
    }
}

/// `e^x`, lane by lane: `wide::f32x8::exp`, whose every step runs as two
/// halves in a build without `target-cpu` (a third of GAT's forward pass
/// was its softmax's exponential), in 256-bit instructions where the CPU
/// has AVX2. The same steps in the same order, so the same value bit for
/// bit for every finite input (tested); `wide` itself elsewhere.
#[inline(always)]
pub fn exp_lanes(x: L) -> L {
    #[cfg(target_arch = "x86_64")]
    if Avx2::detect().is_some() {
        // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
        return unsafe { exp_avx2(x) };
    }
    f32x8::new(x).exp().to_array()
}

/// [`exp_lanes`] for finite inputs in AVX2: the range reduction by `ln 2`
/// in two parts, the degree-5 polynomial, and the power of two built in the
/// exponent's bits (a subnormal below `2^-126`), as `wide` computes them.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn exp_avx2(x: L) -> L {
    use std::arch::x86_64::*;
    let [e] = exp_avx2_many([_mm256_loadu_ps(x.as_ptr())]);
    let mut out = ZERO;
    _mm256_storeu_ps(out.as_mut_ptr(), e);
    out
}

/// [`exp_avx2`] of `N` vectors at once, step by step side by side: one
/// exponential is a long chain of dependent operations, and `N` independent
/// chains keep the core busy where one leaves it waiting (the softmax's
/// exponentials were its forward pass's largest part). `exp_avx2` is its
/// one-vector case, so every value gets `wide`'s operations whatever `N`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn exp_avx2_many<const N: usize>(
    xv: [std::arch::x86_64::__m256; N],
) -> [std::arch::x86_64::__m256; N] {
    use std::arch::x86_64::*;
    let c = |v: f32| _mm256_set1_ps(v);
    let (mul, add, sub) = (_mm256_mul_ps, _mm256_add_ps, _mm256_sub_ps);
    // One step for each of the `N` values, in a loop the compiler unrolls.
    macro_rules! each {
        (|$i:ident| $step:expr) => {{
            let mut out = [_mm256_setzero_ps(); N];
            for $i in 0..N {
                out[$i] = $step;
            }
            out
        }};
    }
    let r = each!(|i| {
        _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(mul(
            xv[i],
            c(std::f32::consts::LOG2_E),
        ))
    });
    let big = each!(|i| _mm256_cmp_ps::<_CMP_GT_OQ>(r[i], c(127.0)));
    let r_safe = each!(|i| _mm256_blendv_ps(r[i], c(127.0), big[i]));
    let scale = each!(|i| pow2n_avx2(_mm256_and_ps(sub(r[i], c(127.0)), big[i])));
    let y = each!(|i| sub(xv[i], mul(r[i], c(0.693_359_4))));
    let y = each!(|i| sub(y[i], mul(r[i], c(-2.121_944_4e-4))));
    let p = [
        1.0 / 2.0,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
    ];
    let y2 = each!(|i| mul(y[i], y[i]));
    let y4 = each!(|i| mul(y2[i], y2[i]));
    let low = each!(|i| add(mul(c(p[1]), y[i]), c(p[0])));
    let high = each!(|i| add(mul(add(mul(c(p[5]), y[i]), c(p[4])), y4[i]), low[i]));
    let poly = each!(|i| add(mul(add(mul(c(p[3]), y[i]), c(p[2])), y2[i]), high[i]));
    let z = each!(|i| add(mul(poly[i], y2[i]), y[i]));
    let e = each!(|i| mul(mul(add(z[i], c(1.0)), scale[i]), pow2n_avx2(r_safe[i])));
    each!(|i| {
        let e = _mm256_blendv_ps(
            e[i],
            c(f32::INFINITY),
            _mm256_cmp_ps::<_CMP_GT_OQ>(xv[i], c(88.723)),
        );
        _mm256_andnot_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(xv[i], c(-103.63)), e)
    })
}

/// `2^a` for whole `a`, in AVX2 (see [`exp_avx2`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn pow2n_avx2(a: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let biased = _mm256_add_ps(a, _mm256_set1_ps(127.0 + 8_388_608.0));
    let normal = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_castps_si256(biased)));
    let valid = _mm256_cmp_ps::<_CMP_GE_OQ>(a, _mm256_set1_ps(-149.0));
    let shift = _mm256_and_si256(
        _mm256_cvttps_epi32(_mm256_add_ps(a, _mm256_set1_ps(149.0))),
        _mm256_castps_si256(valid),
    );
    let one = _mm256_set1_epi32(1);
    let subnormal = _mm256_and_ps(_mm256_castsi256_ps(_mm256_sllv_epi32(one, shift)), valid);
    let is_sub = _mm256_cmp_ps::<_CMP_LT_OQ>(a, _mm256_set1_ps(-126.0));
    _mm256_blendv_ps(normal, subnormal, is_sub)
}

/// The rows `first..first + LANES` of `src` (rows of `per` values; those
/// past `rows` are zero), one lane each: `out[i][l] = src[(first + l) * per + i]`.
pub fn load_group(src: &[f32], rows: usize, per: usize, first: usize, out: &mut Vec<L>) {
    out.clear();
    out.resize(per, ZERO);
    for l in 0..LANES.min(rows - first) {
        let row = &src[(first + l) * per..(first + l + 1) * per];
        for (o, &x) in out.iter_mut().zip(row) {
            o[l] = x;
        }
    }
}

/// The inverse of [`load_group`]: lane `l` of `vals` to row `first + l` of
/// `dst`, for the rows that exist.
pub fn store_group(vals: &[L], rows: usize, first: usize, dst: &mut [f32]) {
    let per = vals.len();
    for l in 0..LANES.min(rows - first) {
        let row = &mut dst[(first + l) * per..(first + l + 1) * per];
        for (d, v) in row.iter_mut().zip(vals) {
            *d = v[l];
        }
    }
}

/// Rows `first..first + LANES` of `src` as `wide` vectors (see
/// [`load_group`]), through `scratch`.
pub fn load_vectors(
    src: &[f32],
    rows: usize,
    per: usize,
    first: usize,
    scratch: &mut Vec<L>,
    out: &mut Vec<f32x8>,
) {
    load_group(src, rows, per, first, scratch);
    out.clear();
    out.extend(scratch.iter().map(|&x| f32x8::new(x)));
}

/// The inverse of [`load_vectors`] (see [`store_group`]).
pub fn store_vectors(vals: &[f32x8], rows: usize, first: usize, scratch: &mut Vec<L>, dst: &mut [f32]) {
    scratch.clear();
    scratch.extend(vals.iter().map(|x| x.to_array()));
    store_group(scratch, rows, first, dst);
}

/// Vectors as plain lane arrays (the same bytes): the dense kernels run on
/// arrays, which the compiler vectorises eight wide under AVX2, where
/// `wide`'s own vectors run as two halves in a build without `target-cpu`.
#[inline(always)]
pub fn lanes(v: &[f32x8]) -> &[L] {
    bytemuck::cast_slice(v)
}

/// [`lanes`], mutable.
#[inline(always)]
pub fn lanes_mut(v: &mut [f32x8]) -> &mut [L] {
    bytemuck::cast_slice_mut(v)
}

/// Most groups a network keeps for reuse (the groups of 8,192 graphs).
const MAX_SPARES: usize = 1024;

/// A network's groups whose forward pass is done with (walked back, or
/// never wanted), kept for later forward passes to fill again. A
/// minibatch's groups live from its forward pass to its backward, so fresh
/// ones each time took the allocator's slow path and zeroed fresh pages.
/// Clones share the groups (an op's network is a clone of the model's).
#[derive(Debug, Default)]
pub(crate) struct Spares<G>(std::sync::Arc<std::sync::Mutex<Vec<G>>>);

impl<G> Clone for Spares<G> {
    fn clone(&self) -> Self {
        Self(self.0.clone())
    }
}

impl<G: Default> Spares<G> {
    /// Up to `count` kept groups, one lock for all (a minibatch's shares
    /// take theirs at the same time, each from its own thread).
    fn take(&self, count: usize) -> Vec<G> {
        let mut spares = self.0.lock().expect("the spares lock");
        let from = spares.len().saturating_sub(count);
        spares.split_off(from)
    }

    /// Keeps `groups` for reuse, up to [`MAX_SPARES`].
    fn keep(&self, groups: impl IntoIterator<Item = G>) {
        let mut spares = self.0.lock().expect("the spares lock");
        let room = MAX_SPARES.saturating_sub(spares.len());
        spares.extend(groups.into_iter().take(room));
    }
}

/// A network a fused op runs group by group, `LANES` graphs side by side:
/// the batch loops, the cache of the forward pass for the backward, and the
/// sum of the gradient's lanes are [`forward_groups`] and
/// [`backward_groups`], shared by every fused op.
pub(crate) trait GroupedNetwork {
    /// The op's name in candle's errors.
    const NAME: &'static str;
    /// One group's forward pass, kept for its backward.
    type Group: Default;
    /// The backward's working buffers, reused from group to group.
    type Scratch: Default;
    /// Number of parameters the network expects.
    fn param_count(&self) -> usize;
    /// A graph's output width.
    fn out_width(&self) -> usize;
    /// Where the network keeps its used groups, if it reuses them.
    fn spares(&self) -> Option<&Spares<Self::Group>> {
        None
    }
    /// Graphs `first..first + LANES` of the batch (`b` graphs of `n` nodes;
    /// `edges` the batch's `[B, N, N]` edge weights, which a network may
    /// ignore), in `spare`: a used group (its buffers reused), or a new one.
    #[allow(clippy::too_many_arguments)]
    fn group_forward(
        &self,
        spare: Self::Group,
        p: &[f32],
        nodes: &[f32],
        edges: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Self::Group;
    /// A group's output, `[width]` lanes.
    fn group_output<'a>(&self, g: &'a Self::Group) -> &'a [L];
    /// Brings a group's kept forward pass into the caches ([`prefetch`]),
    /// asked for the group after the one whose backward runs: the groups
    /// of a minibatch outgrow the core's own cache between the forward and
    /// the backward.
    fn prefetch_group(&self, _g: &Self::Group) {}
    /// Adds a group's parameter gradients, from its output's `dout`, to `dp`.
    fn group_backward(
        &self,
        p: &[f32],
        g: &Self::Group,
        dout: &[L],
        dp: &mut [f32x8],
        scratch: &mut Self::Scratch,
    );
}

/// The batch's output `[B, width]` and its groups.
pub(crate) fn forward_groups<N: GroupedNetwork>(
    net: &N,
    p: &[f32],
    nodes: &[f32],
    edges: &[f32],
    b: usize,
    n: usize,
) -> (Vec<f32>, Vec<N::Group>) {
    let width = net.out_width();
    let mut out = vec![0.0f32; b * width];
    let mut groups = Vec::with_capacity(b.div_ceil(LANES));
    let mut spares = net.spares().map_or_else(Vec::new, |s| s.take(b.div_ceil(LANES)));
    for first in (0..b).step_by(LANES) {
        let spare = spares.pop().unwrap_or_default();
        let g = net.group_forward(spare, p, nodes, edges, b, n, first);
        for l in 0..LANES.min(b - first) {
            for (k, v) in net.group_output(&g).iter().enumerate() {
                out[(first + l) * width + k] = v[l];
            }
        }
        groups.push(g);
    }
    (out, groups)
}

/// The parameters' gradient from the output's `grad`, through the forward
/// pass's groups where they are at hand (else the forward pass is redone).
pub(crate) fn backward_groups<N: GroupedNetwork>(
    net: &N,
    cached: Option<Vec<N::Group>>,
    params: &Tensor,
    nodes: &Tensor,
    edges: &Tensor,
    grad: &Tensor,
) -> Result<Tensor> {
    let p = params.to_vec1::<f32>()?;
    let (b, n, _) = nodes.dims3()?;
    let gr = grad.flatten_all()?.to_vec1::<f32>()?;
    let width = net.out_width();
    let groups = match cached.filter(|c| c.len() == b.div_ceil(LANES)) {
        Some(groups) => groups,
        None => {
            let nodes_v = nodes.flatten_all()?.to_vec1::<f32>()?;
            let edges_v = edges.flatten_all()?.to_vec1::<f32>()?;
            forward_groups(net, &p, &nodes_v, &edges_v, b, n).1
        }
    };
    let mut dp = vec![f32x8::ZERO; p.len()];
    let (mut dout, mut scratch) = (vec![ZERO; width], N::Scratch::default());
    let mut used = Vec::with_capacity(groups.len());
    let mut groups = groups.into_iter().peekable();
    for first in (0..b).step_by(LANES) {
        let g = groups.next().expect("a group per LANES graphs");
        if let Some(next) = groups.peek() {
            net.prefetch_group(next);
        }
        dout.fill(ZERO);
        for l in 0..LANES.min(b - first) {
            for (k, d) in dout.iter_mut().enumerate() {
                d[l] = gr[(first + l) * width + k];
            }
        }
        net.group_backward(&p, &g, &dout, &mut dp, &mut scratch);
        used.push(g);
    }
    if let Some(spares) = net.spares() {
        spares.keep(used);
    }
    // Lanes past the batch carry a zero gradient, hence zero sums.
    let flat: Vec<f32> = lanes(&dp).iter().map(|x| x.iter().sum()).collect();
    Tensor::from_vec(flat, p.len(), params.device())
}

/// A [`GroupedNetwork`] as a candle op, `(params, nodes [B, N, 6], edge
/// weights [B, N, N]) -> [B, width]`, whose backward gives the parameters'
/// gradient (the nodes and edge weights are data). Each application builds
/// its own op, whose cache keeps the forward pass's groups for the backward
/// of the same application.
pub(crate) struct GroupedOp<N: GroupedNetwork> {
    net: N,
    cache: std::sync::Mutex<Option<Vec<N::Group>>>,
}

impl<N> GroupedOp<N>
where
    N: GroupedNetwork + Send + Sync + 'static,
    N::Group: Send,
{
    /// Applies `net` to a batch.
    pub(crate) fn apply(net: N, params: &Tensor, nodes: &Tensor, edges: &Tensor) -> Result<Tensor> {
        let op = Self {
            net,
            cache: Default::default(),
        };
        params
            .contiguous()?
            .apply_op3(&nodes.contiguous()?, &edges.contiguous()?, op)
    }
}

/// A forward pass no backward took (an actor's, an evaluation's) gives its
/// groups back.
impl<N: GroupedNetwork> Drop for GroupedOp<N> {
    fn drop(&mut self) {
        let cached = self.cache.get_mut().ok().and_then(Option::take);
        if let (Some(groups), Some(spares)) = (cached, self.net.spares()) {
            spares.keep(groups);
        }
    }
}

impl<N> CustomOp3 for GroupedOp<N>
where
    N: GroupedNetwork + Send + Sync,
    N::Group: Send,
{
    fn name(&self) -> &'static str {
        N::NAME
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
        let slice = |s, l| crate::ops::f32_slice(s, l, N::NAME);
        let (p, nodes, edges) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        let (b, n, _) = l2.shape().dims3()?;
        if p.len() != self.net.param_count() || n < 3 || l3.shape().dims3()? != (b, n, n) {
            candle_core::bail!(
                "{}: {} parameters for {}, graphs {:?}, edge weights {:?}",
                N::NAME,
                p.len(),
                self.net.param_count(),
                l2.dims(),
                l3.dims()
            );
        }
        let (out, groups) = forward_groups(&self.net, p, nodes, edges, b, n);
        *self.cache.lock().expect("the cache lock") = Some(groups);
        Ok((CpuStorage::F32(out), Shape::from((b, self.net.out_width()))))
    }

    fn bwd(
        &self,
        params: &Tensor,
        nodes: &Tensor,
        edges: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let cached = self.cache.lock().expect("the cache lock").take();
        let dp = backward_groups(&self.net, cached, params, nodes, edges, grad)?;
        Ok((Some(dp), None, None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_group_loads_and_stores_back_with_the_missing_rows_zero() {
        let src: Vec<f32> = (0..10 * 3).map(|i| i as f32).collect();
        let mut g = Vec::new();
        load_group(&src, 10, 3, 8, &mut g);
        assert_eq!(g.len(), 3);
        assert_eq!(g[1][0], 25.0);
        assert_eq!(g[1][1], 28.0);
        assert_eq!(g[1][2], 0.0);
        let mut back = vec![0.0; 30];
        store_group(&g, 10, 8, &mut back);
        assert_eq!(&back[24..], &src[24..]);
        assert!(back[..24].iter().all(|&x| x == 0.0));
    }

    /// Where the CPU lacks AVX2, `exp_lanes` is `wide`'s own and this test
    /// compares it with itself.
    #[test]
    fn the_lane_exponential_is_wides_bit_for_bit() {
        // Every finite input the softmax can meet, from deep underflow
        // (subnormal and zero results) past overflow, and random bits.
        let mut xs: Vec<f32> = (-120_000..=100_000).map(|i| i as f32 * 1e-3).collect();
        xs.extend([
            0.0,
            -0.0,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            88.72,
            88.73,
            -87.34,
            -103.6,
        ]);
        xs.extend([-103.7, -150.0, -1e30, 1e30, f32::MAX, f32::MIN]);
        let mut state = 0x9e37_79b9_u32;
        for _ in 0..100_000 {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let x = f32::from_bits(state);
            if x.is_finite() {
                xs.push(x);
            }
        }
        for chunk in xs.chunks(LANES) {
            let mut x = ZERO;
            x[..chunk.len()].copy_from_slice(chunk);
            let ours = exp_lanes(x);
            let wide = f32x8::new(x).exp().to_array();
            for l in 0..chunk.len() {
                assert_eq!(ours[l].to_bits(), wide[l].to_bits(), "exp({:e})", x[l]);
            }
        }
    }
}
