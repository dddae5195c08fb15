//! Eight graphs side by side: the lane type of the fused ops, whose every
//! multiply-add is then one vector operation over a group of the batch.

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
