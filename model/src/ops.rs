//! Fused candle ops for the hot spots of the graph network.
//!
//! candle runs a graph layer as many small ops, each allocating, and its
//! built-in `tanh` is scalar libm. These custom ops replace the worst:
//!
//! - [`attention_aggregate`]: the attention-weighted sum of obstacle features
//!   at every destination node, with a backward for the features only (the
//!   attention is an input, never learned); [`weighted_aggregate`], the same
//!   kernel for a weighted adjacency (GCN's propagation);
//! - [`obstacle_pool`]: mean, max and min over the obstacles in one pass, the
//!   max/min gradient going to one arg-extremum (candle's own would give every
//!   tied element gradient 1);
//! - [`fast_tanh`]: a rational approximation with backward `1 - y^2`;
//! - [`add_bias`]: a bias broadcast over rows, whose gradient is a plain
//!   column sum (candle's own backward of `broadcast_add` reduces over the
//!   rows with its strided reduction, a large share of a minibatch step).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

/// The contiguous f32 data of a storage, or an error naming `op`.
pub(crate) fn f32_slice<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let data = match storage {
        CpuStorage::F32(v) => v.as_slice(),
        _ => candle_core::bail!("{op}: only f32 is supported"),
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: the input must be contiguous"),
    }
}

/// `f` of a tensor's contiguous f32 data, read in place: in a backward,
/// where `to_vec1` would copy the whole input first.
pub(crate) fn with_f32<R>(t: &Tensor, op: &str, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(cpu) => f(f32_slice(cpu, layout, op)?),
        _ => candle_core::bail!("{op}: only the CPU is supported"),
    }
}

/// The values of `tensors`, flattened and concatenated in order, as a fresh
/// tensor outside the autograd graph: what a forward pass without a
/// gradient (an actor's) hands a fused op, read from the parameters'
/// storage in one copy each, where `flatten_all` and `cat` cost a few
/// candle ops per tensor.
pub fn concat_values<'a>(tensors: impl IntoIterator<Item = &'a Tensor>) -> Result<Tensor> {
    let mut values = Vec::new();
    for t in tensors {
        with_f32(t, "concat-values", |v| {
            values.extend_from_slice(v);
            Ok(())
        })?;
    }
    let len = values.len();
    Tensor::from_vec(values, len, &candle_core::Device::Cpu)
}

fn dims3(layout: &Layout, op: &str) -> Result<(usize, usize, usize)> {
    match layout.shape().dims() {
        &[a, b, c] => Ok((a, b, c)),
        d => candle_core::bail!("{op}: expected a 3-d input, got {d:?}"),
    }
}

/// `out[b, u, :] = sum_o attention[b, 2 + o, u] * h_obs[b, o, :]` for every
/// node `u`: what the obstacles send to each node, weighted by FAM.
///
/// `attention` is `[B, N, N]` (`[src][dst]`, diagonal zero), `h_obs` is
/// `[B, N - 2, F]`; the result is `[B, N, F]`. Only `h_obs` gets a gradient.
pub fn attention_aggregate(attention: &Tensor, h_obs: &Tensor) -> Result<Tensor> {
    attention.contiguous()?.apply_op2(
        &h_obs.contiguous()?,
        AttentionAggregate {
            transpose: false,
            first: 2,
        },
    )
}

/// `out[b, u, :] = sum_v weights[b, v, u] * h[b, v, :]` over every node `v`:
/// a weighted adjacency `[B, N, N]` (`[src][dst]`) applied to `h` `[B, N, F]`
/// (the GCN's propagation). Only `h` gets a gradient.
pub fn weighted_aggregate(weights: &Tensor, h: &Tensor) -> Result<Tensor> {
    weights.contiguous()?.apply_op2(
        &h.contiguous()?,
        AttentionAggregate {
            transpose: false,
            first: 0,
        },
    )
}

/// Forward: `transpose = false`, the sources (nodes `first..N`) to all
/// nodes. Backward: `transpose = true`, all nodes' gradients back to the sources.
struct AttentionAggregate {
    transpose: bool,
    first: usize,
}

impl CustomOp2 for AttentionAggregate {
    fn name(&self) -> &'static str {
        "attention-aggregate"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let att = f32_slice(s1, l1, self.name())?;
        let x = f32_slice(s2, l2, self.name())?;
        let (b, n, n2) = dims3(l1, self.name())?;
        let (bx, rows, f) = dims3(l2, self.name())?;
        let first = self.first;
        if n != n2 || n < first || bx != b {
            candle_core::bail!(
                "attention-aggregate: attention {:?} and features {:?} disagree",
                l1.dims(),
                l2.dims()
            );
        }
        let n_obs = n - first;
        let mut out;
        if !self.transpose {
            // x: [B, n_obs, F] -> out: [B, N, F]
            if rows != n_obs {
                candle_core::bail!("attention-aggregate: {rows} source rows for {n} nodes");
            }
            out = vec![0.0f32; b * n * f];
            for g in 0..b {
                let a = &att[g * n * n..(g + 1) * n * n];
                let xs = &x[g * n_obs * f..(g + 1) * n_obs * f];
                let o = &mut out[g * n * f..(g + 1) * n * f];
                for src in 0..n_obs {
                    let xrow = &xs[src * f..(src + 1) * f];
                    let arow = &a[(src + first) * n..(src + first + 1) * n];
                    for (u, &w) in arow.iter().enumerate() {
                        if w != 0.0 {
                            for (acc, &v) in o[u * f..(u + 1) * f].iter_mut().zip(xrow) {
                                *acc += w * v;
                            }
                        }
                    }
                }
            }
        } else {
            // x: grad of [B, N, F] -> out: grad of [B, n_obs, F]
            if rows != n {
                candle_core::bail!("attention-aggregate backward: {rows} rows for {n} nodes");
            }
            out = vec![0.0f32; b * n_obs * f];
            for g in 0..b {
                let a = &att[g * n * n..(g + 1) * n * n];
                let gs = &x[g * n * f..(g + 1) * n * f];
                let o = &mut out[g * n_obs * f..(g + 1) * n_obs * f];
                for src in 0..n_obs {
                    let arow = &a[(src + first) * n..(src + first + 1) * n];
                    let orow = &mut o[src * f..(src + 1) * f];
                    for (u, &w) in arow.iter().enumerate() {
                        if w != 0.0 {
                            for (acc, &v) in orow.iter_mut().zip(&gs[u * f..(u + 1) * f]) {
                                *acc += w * v;
                            }
                        }
                    }
                }
            }
        }
        let shape = if self.transpose { (b, n_obs, f) } else { (b, n, f) };
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(
        &self,
        att: &Tensor,
        _x: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad_x = att.apply_op2_no_bwd(
            &grad.contiguous()?,
            &AttentionAggregate {
                transpose: true,
                first: self.first,
            },
        )?;
        Ok((None, Some(grad_x)))
    }
}

/// `[B, n, F] -> [B, 3F]`: the mean, the max and the min over the `n`
/// obstacles, concatenated in that order (the last three parts of Eq. 19).
pub fn obstacle_pool(h_obs: &Tensor) -> Result<Tensor> {
    h_obs.contiguous()?.apply_op1(ObstaclePool)
}

struct ObstaclePool;

/// For each graph and feature: the mean, and the first index of the max and of the min.
fn pool(x: &[f32], b: usize, n: usize, f: usize, mut out: impl FnMut(usize, usize, f32, usize, usize)) {
    for g in 0..b {
        let xs = &x[g * n * f..(g + 1) * n * f];
        for k in 0..f {
            let (mut sum, mut imax, mut imin) = (0.0f32, 0, 0);
            for o in 0..n {
                let v = xs[o * f + k];
                sum += v;
                if v > xs[imax * f + k] {
                    imax = o;
                }
                if v < xs[imin * f + k] {
                    imin = o;
                }
            }
            out(g, k, sum / n as f32, imax, imin);
        }
    }
}

impl CustomOp1 for ObstaclePool {
    fn name(&self) -> &'static str {
        "obstacle-pool"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, self.name())?;
        let (b, n, f) = dims3(layout, self.name())?;
        if n == 0 {
            candle_core::bail!("obstacle-pool: no obstacles to pool");
        }
        let mut out = vec![0.0f32; b * 3 * f];
        pool(x, b, n, f, |g, k, mean, imax, imin| {
            let row = &mut out[g * 3 * f..(g + 1) * 3 * f];
            row[k] = mean;
            row[f + k] = x[(g * n + imax) * f + k];
            row[2 * f + k] = x[(g * n + imin) * f + k];
        });
        Ok((CpuStorage::F32(out), Shape::from((b, 3 * f))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (b, n, f) = arg.dims3()?;
        let x = arg.flatten_all()?.to_vec1::<f32>()?;
        let gr = grad.flatten_all()?.to_vec1::<f32>()?;
        let mut gx = vec![0.0f32; b * n * f];
        pool(&x, b, n, f, |g, k, _, imax, imin| {
            let row = &gr[g * 3 * f..(g + 1) * 3 * f];
            for o in 0..n {
                gx[(g * n + o) * f + k] += row[k] / n as f32;
            }
            gx[(g * n + imax) * f + k] += row[f + k];
            gx[(g * n + imin) * f + k] += row[2 * f + k];
        });
        Ok(Some(Tensor::from_vec(gx, (b, n, f), arg.device())?))
    }
}

/// `x + b` for `x` of shape `[.., F]` and `b` of shape `[F]`, with a
/// backward that sums the gradient's rows in one contiguous pass.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&b.contiguous()?, AddBias)
}

struct AddBias;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let b = f32_slice(s2, l2, self.name())?;
        if l2.dims().len() != 1 || l1.dims().last() != Some(&b.len()) || b.is_empty() {
            candle_core::bail!(
                "add-bias: input {:?} and bias {:?} disagree",
                l1.dims(),
                l2.dims()
            );
        }
        let mut out = x.to_vec();
        add_to_rows(&mut out, b);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let f = b.elem_count();
        let g = grad.flatten_all()?.to_vec1::<f32>()?;
        let mut db = vec![0.0f32; f];
        sum_rows_into(&mut db, &g);
        Ok((Some(grad.clone()), Some(Tensor::from_vec(db, f, b.device())?)))
    }
}

/// `y[r, j] += b[j]` for every row `r` of the row-major `y` (rows of `b.len()`).
#[inline(always)]
pub(crate) fn add_to_rows(y: &mut [f32], b: &[f32]) {
    for row in y.chunks_exact_mut(b.len()) {
        for (v, &bj) in row.iter_mut().zip(b) {
            *v += bj;
        }
    }
}

/// `sums[j] += g[r, j]` over every row `r` of the row-major `g` (rows of
/// `sums.len()`): a bias's gradient.
#[inline(always)]
pub(crate) fn sum_rows_into(sums: &mut [f32], g: &[f32]) {
    for row in g.chunks_exact(sums.len()) {
        for (d, &v) in sums.iter_mut().zip(row) {
            *d += v;
        }
    }
}

/// `tanh`, as a rational approximation (max error about 1e-7 over the reals).
pub fn fast_tanh(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(FastTanh)
}

/// The scalar kernel of [`fast_tanh`]: odd polynomial of degree 13 over an
/// even one of degree 6, on the input clamped where tanh is 1 in f32.
#[inline]
#[allow(clippy::excessive_precision)] // the published coefficients, as printed
pub fn tanh_approx(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_671_5e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525_2e-3;
    const B2: f32 = 2.268_434_6e-3;
    const B4: f32 = 1.185_347_1e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = x * (A1 + x2 * (A3 + x2 * (A5 + x2 * (A7 + x2 * (A9 + x2 * (A11 + x2 * A13))))));
    let q = B0 + x2 * (B2 + x2 * (B4 + x2 * B6));
    p / q
}

struct FastTanh;

impl CustomOp1 for FastTanh {
    fn name(&self) -> &'static str {
        "fast-tanh"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, self.name())?;
        let out: Vec<f32> = x.iter().map(|&v| tanh_approx(v)).collect();
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let y = res.flatten_all()?.to_vec1::<f32>()?;
        let g = grad.flatten_all()?.to_vec1::<f32>()?;
        let gx: Vec<f32> = y.iter().zip(&g).map(|(y, g)| g * (1.0 - y * y)).collect();
        Ok(Some(Tensor::from_vec(gx, res.shape(), res.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn tanh_approx_matches_tanh() {
        let mut worst = 0.0f32;
        for i in -20000..=20000 {
            let x = i as f32 * 1e-3;
            worst = worst.max((tanh_approx(x) - x.tanh()).abs());
        }
        assert!(worst < 1e-6, "max error {worst}");
        assert_eq!(tanh_approx(50.0), 1.0f32.min(tanh_approx(50.0)));
        assert!(tanh_approx(-1e30).abs() <= 1.0);
    }

    /// Numerical gradient of `f(x).sum()` against candle's backward.
    fn check_grad(x0: Vec<f32>, shape: &[usize], f: impl Fn(&Tensor) -> Result<Tensor>) {
        let dev = Device::Cpu;
        let x = Var::from_vec(x0.clone(), shape, &dev).unwrap();
        // A fixed, non-uniform weighting so that every output matters differently.
        let y = f(x.as_tensor()).unwrap();
        let w: Vec<f32> = (0..y.elem_count()).map(|i| 0.5 + (i % 7) as f32 * 0.25).collect();
        let w = Tensor::from_vec(w, y.shape(), &dev).unwrap();
        let loss = (y * &w).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let g = grads
            .get(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let eval = |v: Vec<f32>| -> f64 {
            let t = Tensor::from_vec(v, shape, &dev).unwrap();
            let y = f(&t).unwrap();
            (y * &w).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64
        };
        for i in 0..x0.len() {
            let h = 1e-2f32;
            let mut up = x0.clone();
            up[i] += h;
            let mut down = x0.clone();
            down[i] -= h;
            let numeric = (eval(up) - eval(down)) / (2.0 * h as f64);
            assert!(
                (numeric - g[i] as f64).abs() < 2e-2 * (1.0 + numeric.abs()),
                "d/dx[{i}]: {numeric} vs {}",
                g[i]
            );
        }
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2654435761u32) ^ seed) % 1000) as f32 / 500.0 - 1.0)
            .collect()
    }

    #[test]
    fn aggregate_is_the_weighted_sum_and_its_gradient_checks() {
        let dev = Device::Cpu;
        let (b, n, f) = (2, 5, 3);
        let mut att = values(b * n * n, 3);
        for g in 0..b {
            for i in 0..n {
                att[g * n * n + i * n + i] = 0.0;
            }
        }
        let att_t = Tensor::from_vec(att.clone(), (b, n, n), &dev).unwrap();
        let x = values(b * (n - 2) * f, 9);
        let xt = Tensor::from_vec(x.clone(), (b, n - 2, f), &dev).unwrap();
        let out = attention_aggregate(&att_t, &xt)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for g in 0..b {
            for u in 0..n {
                for k in 0..f {
                    let expected: f32 = (0..n - 2)
                        .map(|o| att[g * n * n + (o + 2) * n + u] * x[(g * (n - 2) + o) * f + k])
                        .sum();
                    assert!((out[(g * n + u) * f + k] - expected).abs() < 1e-6);
                }
            }
        }
        check_grad(x, &[b, n - 2, f], |x| attention_aggregate(&att_t, x));
    }

    #[test]
    fn weighted_aggregate_sums_over_every_source_and_its_gradient_checks() {
        let dev = Device::Cpu;
        let (b, n, f) = (2, 4, 3);
        let w = values(b * n * n, 5);
        let wt = Tensor::from_vec(w.clone(), (b, n, n), &dev).unwrap();
        let x = values(b * n * f, 11);
        let xt = Tensor::from_vec(x.clone(), (b, n, f), &dev).unwrap();
        let out = weighted_aggregate(&wt, &xt)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for g in 0..b {
            for u in 0..n {
                for k in 0..f {
                    let expected: f32 = (0..n)
                        .map(|v| w[g * n * n + v * n + u] * x[(g * n + v) * f + k])
                        .sum();
                    assert!((out[(g * n + u) * f + k] - expected).abs() < 1e-5);
                }
            }
        }
        check_grad(x, &[b, n, f], |x| weighted_aggregate(&wt, x));
    }

    #[test]
    fn pool_gives_mean_max_min_and_its_gradient_checks() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[[1.0f32, -2.0], [3.0, 5.0], [-1.0, 0.5]]], &dev).unwrap();
        let out = obstacle_pool(&x).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(out, vec![vec![1.0, 3.5 / 3.0, 3.0, 5.0, -1.0, -2.0]]);
        // Distinct values 0.05 apart: the finite difference never swaps an extremum.
        let distinct: Vec<f32> = (0..24).map(|i| ((i * 37) % 24) as f32 * 0.05 - 0.6).collect();
        check_grad(distinct, &[2, 4, 3], obstacle_pool);
    }

    #[test]
    fn add_bias_adds_per_column_and_its_gradients_check() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]], &dev).unwrap();
        let b = Tensor::new(&[10.0f32, 20.0, 30.0], &dev).unwrap();
        let out = add_bias(&x, &b).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(out, vec![vec![11.0, 22.0, 33.0], vec![14.0, 25.0, 36.0]]);
        assert!(add_bias(&x, &Tensor::new(&[1.0f32, 2.0], &dev).unwrap()).is_err());
        let bias = values(3, 4);
        check_grad(values(12, 2), &[2, 2, 3], |x| {
            add_bias(x, &Tensor::new(bias.as_slice(), &dev)?)
        });
        let x = Tensor::from_vec(values(12, 2), (4, 3), &dev).unwrap();
        check_grad(bias, &[3], |b| add_bias(&x, b));
    }

    #[test]
    fn tanh_gradient_checks() {
        check_grad(
            values(12, 1).iter().map(|v| v * 3.0).collect(),
            &[3, 4],
            fast_tanh,
        );
    }
}
