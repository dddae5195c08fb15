//! A tanh MLP (the policy and value heads) as one candle custom op with a
//! hand-written backward.
//!
//! Op by op, a head is a matmul, a broadcast bias, a tanh, a second matmul
//! and bias, and candle's autograd allocates and copies around each of them
//! (their backward took twice the forward). Here every layer is one `gemm`
//! call into a buffer the op owns, with the bias and the tanh applied in the
//! same pass; the backward is three `gemm` calls per layer. The arithmetic
//! is the one of [`crate::fam_hgnn::Dense`] and [`crate::ops::fast_tanh`]
//! (the same `gemm` kernel, the bias added after the product), so the
//! forward pass gives the same numbers as the op-by-op network; the tests
//! check value and gradient against it.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use crate::lanes::Avx2;
use crate::ops::{add_to_rows, f32_slice, sum_rows_into, tanh_approx, with_f32};

/// `input -> hidden (tanh) -> ... -> output (linear)`, its parameters as one
/// flat vector `[W_0, b_0, W_1, b_1, ...]`, each `W_l` `[out_l, in_l]` row-major.
#[derive(Debug, Clone)]
pub struct FusedMlp {
    /// Layer widths, the input first: `[in, hidden..., out]`.
    sizes: Vec<usize>,
    /// The forward pass's layer outputs, kept for the backward of the same
    /// call (each application gets its own op, hence its own cache).
    cache: Arc<Mutex<Option<Vec<Vec<f32>>>>>,
}

impl FusedMlp {
    /// The op for layers of widths `sizes` (input first, at least two).
    pub fn new(sizes: Vec<usize>) -> Self {
        assert!(
            sizes.len() >= 2 && sizes.iter().all(|&s| s > 0),
            "MLP widths {sizes:?}"
        );
        Self {
            sizes,
            cache: Default::default(),
        }
    }

    /// Number of parameters the op expects.
    pub fn param_count(&self) -> usize {
        self.sizes.windows(2).map(|w| w[1] * w[0] + w[1]).sum()
    }

    /// `x` `[B, in]` through the network: `[B, out]`.
    pub fn apply(&self, x: &Tensor, params: &Tensor) -> Result<Tensor> {
        let op = Self {
            cache: Default::default(),
            ..self.clone()
        };
        x.contiguous()?.apply_op2(&params.contiguous()?, op)
    }

    fn layers(&self) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        let mut offset = 0;
        self.sizes.windows(2).map(move |w| {
            let at = offset;
            offset += w[1] * w[0] + w[1];
            (w[0], w[1], at)
        })
    }

    /// Every layer's output for `rows` inputs `x`, the last one linear.
    fn forward(&self, x: &[f32], p: &[f32], rows: usize) -> Vec<Vec<f32>> {
        let last = self.sizes.len() - 2;
        let mut outputs: Vec<Vec<f32>> = Vec::with_capacity(last + 1);
        for (l, (inp, out, at)) in self.layers().enumerate() {
            let input = outputs.last().map_or(x, Vec::as_slice);
            let (w, b) = (&p[at..at + out * inp], &p[at + out * inp..at + out * inp + out]);
            // y = x W^T: W^T is W read column-major.
            let mut y = matmul_new(Mat::row_major(input, rows, inp), Mat::col_major(w, inp, out));
            add_bias_then_tanh(&mut y, b, l < last);
            outputs.push(y);
        }
        outputs
    }
}

/// `y[r, j] += b[j]`, then `tanh` where asked: compiled for AVX2 where the
/// CPU has it (eight lanes instead of four, the same arithmetic).
fn add_bias_then_tanh(y: &mut [f32], b: &[f32], tanh: bool) {
    #[cfg(target_arch = "x86_64")]
    if Avx2::detect().is_some() {
        // SAFETY: an `Avx2` exists only where the CPU runs AVX2.
        return unsafe { add_bias_then_tanh_avx2(y, b, tanh) };
    }
    add_bias_then_tanh_any(y, b, tanh)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn add_bias_then_tanh_avx2(y: &mut [f32], b: &[f32], tanh: bool) {
    add_bias_then_tanh_any(y, b, tanh)
}

#[inline(always)]
fn add_bias_then_tanh_any(y: &mut [f32], b: &[f32], tanh: bool) {
    add_to_rows(y, b);
    if tanh {
        y.iter_mut().for_each(|v| *v = tanh_approx(*v));
    }
}

/// A read-only matrix view for [`matmul`]: data and its strides.
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Mat<'a> {
    fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The `[rows, cols]` matrix stored column by column (the transpose of a
    /// row-major `[cols, rows]` one).
    fn col_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            row_stride: 1,
            col_stride: rows,
        }
    }
}

/// `a b` as a new row-major matrix, written by gemm into fresh memory: a
/// zeroed buffer would be one more pass over it (gemm overwrites, never
/// reads, the destination).
fn matmul_new(a: Mat, b: Mat) -> Vec<f32> {
    let len = a.rows * b.cols;
    let mut dst = Vec::with_capacity(len);
    // SAFETY: `matmul_into` writes all `len` values (or fills them where the
    // inner size is zero) and reads none, so they are initialised when the
    // length covers them.
    unsafe {
        matmul_into(dst.as_mut_ptr(), len, a, b);
        dst.set_len(len);
    }
    dst
}

/// `dst = a b` for a row-major `dst`, one thread (the caller's).
fn matmul(dst: &mut [f32], a: Mat, b: Mat) {
    // SAFETY: `dst` is valid for writes of its length.
    unsafe { matmul_into(dst.as_mut_ptr(), dst.len(), a, b) }
}

/// `dst = a b`, `dst` row-major with room for `len` values.
///
/// # Safety
/// `dst` must be valid for writes of `len` values; it is written, not read.
unsafe fn matmul_into(dst: *mut f32, len: usize, a: Mat, b: Mat) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(b.rows, k, "matmul: inner sizes differ");
    assert_eq!(len, m * n, "matmul: destination size");
    for v in [a, b] {
        if v.rows > 0 && v.cols > 0 {
            let last = (v.rows - 1) * v.row_stride + (v.cols - 1) * v.col_stride;
            assert!(last < v.data.len(), "matmul: a view runs past its data");
        }
    }
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // SAFETY: the caller's `len` values are writable.
        unsafe { std::slice::from_raw_parts_mut(dst.cast::<std::mem::MaybeUninit<f32>>(), len) }
            .fill(std::mem::MaybeUninit::new(0.0));
        return;
    }
    // SAFETY: every index gemm reads, `r * row_stride + c * col_stride` for
    // `r < rows, c < cols`, lies in its slice (checked above), and the
    // destination holds exactly `m * n` values with strides (n, 1), which
    // gemm writes without reading them (`read_dst` false).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            n as isize,
            false,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

impl CustomOp2 for FusedMlp {
    fn name(&self) -> &'static str {
        "fused-mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, p) = (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?);
        let (rows, inp) = l1.shape().dims2()?;
        if inp != self.sizes[0] || p.len() != self.param_count() {
            candle_core::bail!(
                "fused-mlp: input {:?} and {} parameters for widths {:?} ({} parameters)",
                l1.dims(),
                p.len(),
                self.sizes,
                self.param_count()
            );
        }
        let mut outputs = self.forward(x, p, rows);
        // The last output is the op's result: the backward needs only the hidden ones.
        let out = outputs.pop().expect("a layer");
        *self.cache.lock().expect("the cache lock") = Some(outputs);
        let width = *self.sizes.last().expect("a width");
        Ok((CpuStorage::F32(out), Shape::from((rows, width))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (rows, _) = x.dims2()?;
        let name = self.name();
        with_f32(x, name, |xv| {
            with_f32(params, name, |p| self.backward(xv, p, rows, grad))
        })
    }
}

impl FusedMlp {
    /// The gradients of the input `xv` and of the parameters `p` from the
    /// output's `grad`.
    fn backward(
        &self,
        xv: &[f32],
        p: &[f32],
        rows: usize,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let hidden = match self.cache.lock().expect("the cache lock").take() {
            Some(h) if h.len() + 2 == self.sizes.len() => h,
            _ => {
                let mut all = self.forward(xv, p, rows);
                all.pop();
                all
            }
        };
        let layers: Vec<_> = self.layers().collect();
        let mut dp = vec![0.0f32; p.len()];
        // The gradient at the current layer's pre-activation, `[rows, out]`.
        let mut dy = grad.flatten_all()?.to_vec1::<f32>()?;
        let mut dx = Vec::new();
        for (l, &(inp, out, at)) in layers.iter().enumerate().rev() {
            let input = if l == 0 { xv } else { &hidden[l - 1] };
            let w = &p[at..at + out * inp];
            let (dw, rest) = dp[at..].split_at_mut(out * inp);
            // dW = dy^T x; db = the column sums of dy; dx = dy W.
            matmul(
                dw,
                Mat::col_major(&dy, out, rows),
                Mat::row_major(input, rows, inp),
            );
            sum_rows_into(&mut rest[..out], &dy);
            dx = matmul_new(Mat::row_major(&dy, rows, out), Mat::row_major(w, out, inp));
            if l > 0 {
                // Through the tanh of the layer below: 1 - y^2.
                for (d, &y) in dx.iter_mut().zip(&hidden[l - 1]) {
                    *d *= 1.0 - y * y;
                }
                dy = std::mem::take(&mut dx);
            }
        }
        let dev = grad.device();
        Ok((
            Some(Tensor::from_vec(dx, (rows, self.sizes[0]), dev)?),
            Some(Tensor::from_vec(dp, p.len(), dev)?),
        ))
    }
}
