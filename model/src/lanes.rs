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

/// A network a fused op runs group by group, `LANES` graphs side by side:
/// the batch loops, the cache of the forward pass for the backward, and the
/// sum of the gradient's lanes are [`forward_groups`] and
/// [`backward_groups`], shared by every fused op.
pub(crate) trait GroupedNetwork {
    /// The op's name in candle's errors.
    const NAME: &'static str;
    /// One group's forward pass, kept for its backward.
    type Group;
    /// The backward's working buffers, reused from group to group.
    type Scratch: Default;
    /// Number of parameters the network expects.
    fn param_count(&self) -> usize;
    /// A graph's output width.
    fn out_width(&self) -> usize;
    /// Graphs `first..first + LANES` of the batch (`b` graphs of `n` nodes;
    /// `edges` the batch's `[B, N, N]` edge weights, which a network may ignore).
    fn group_forward(
        &self,
        p: &[f32],
        nodes: &[f32],
        edges: &[f32],
        b: usize,
        n: usize,
        first: usize,
    ) -> Self::Group;
    /// A group's output, `[width]` lanes.
    fn group_output<'a>(&self, g: &'a Self::Group) -> &'a [L];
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
    for first in (0..b).step_by(LANES) {
        let g = net.group_forward(p, nodes, edges, b, n, first);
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
    for (g, first) in groups.into_iter().zip((0..b).step_by(LANES)) {
        dout.fill(ZERO);
        for l in 0..LANES.min(b - first) {
            for (k, d) in dout.iter_mut().enumerate() {
                d[l] = gr[(first + l) * width + k];
            }
        }
        net.group_backward(&p, &g, &dout, &mut dp, &mut scratch);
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
}
