//! Small dense kernels on column-major slices, into preallocated outputs.
//!
//! The matrices of this method are small (n, m about 7, n + m about 14, the cost fit's 35
//! features), where nalgebra's general dynamic routines spend most of their time on
//! allocation, views and loop control. These kernels take their sizes as arguments and are
//! `#[inline(always)]`: in code monomorphised for fixed sizes ([`Dims`], [`with_dims!`]) their
//! loops have constant bounds, which the compiler unrolls and schedules without loop control;
//! with runtime sizes they are the same loops. They write into slices the caller keeps, so
//! that the per-step loops of the core allocate nothing.
//!
//! Every kernel fixes its order of floating-point operations (documented where it matters):
//! the results do not depend on the sizes being fixed or not, and the kernels that replace a
//! nalgebra routine (the Cholesky factorisation and its solve, [`dot8`]) reproduce its order, so the numbers
//! are the same as with nalgebra, bit for bit.

use nalgebra::DMatrix;

/// The dimensions of a problem, state `n` and action `m`: fixed at compile time ([`Fixed`]) or
/// known at run time ([`Sizes`]).
pub(crate) trait Dims: Copy {
    fn n(self) -> usize;
    fn m(self) -> usize;
    #[inline(always)]
    fn nm(self) -> usize {
        self.n() + self.m()
    }
}

/// Compile-time dimensions.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Fixed<const N: usize, const M: usize>;

impl<const N: usize, const M: usize> Dims for Fixed<N, M> {
    #[inline(always)]
    fn n(self) -> usize {
        N
    }
    #[inline(always)]
    fn m(self) -> usize {
        M
    }
}

/// Run-time dimensions.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sizes {
    pub n: usize,
    pub m: usize,
}

impl Dims for Sizes {
    #[inline(always)]
    fn n(self) -> usize {
        self.n
    }
    #[inline(always)]
    fn m(self) -> usize {
        self.m
    }
}

/// `f(dims, args...)` with [`Fixed`] dimensions when `n = m <= 8` (a robot's joints: the state
/// is the joint positions, the action the next joint targets), with [`Sizes`] otherwise.
macro_rules! with_dims {
    ($n:expr, $m:expr, $f:ident($($arg:expr),* $(,)?)) => {{
        use $crate::dense::{Fixed, Sizes};
        match ($n, $m) {
            (1, 1) => $f(Fixed::<1, 1>, $($arg),*),
            (2, 2) => $f(Fixed::<2, 2>, $($arg),*),
            (3, 3) => $f(Fixed::<3, 3>, $($arg),*),
            (4, 4) => $f(Fixed::<4, 4>, $($arg),*),
            (5, 5) => $f(Fixed::<5, 5>, $($arg),*),
            (6, 6) => $f(Fixed::<6, 6>, $($arg),*),
            (7, 7) => $f(Fixed::<7, 7>, $($arg),*),
            (8, 8) => $f(Fixed::<8, 8>, $($arg),*),
            (n, m) => $f(Sizes { n, m }, $($arg),*),
        }
    }};
}
pub(crate) use with_dims;

/// Rows of an output column accumulated in registers at a time (a local array, which nothing
/// aliases: the compiler keeps it in registers and vectorises across it).
const BLOCK: usize = 16;

/// `out = a b`: `a (rows, inner)`, `b (inner, cols)`, `out (rows, cols)`. Each entry is summed
/// in the order of `inner`, starting from 0.
#[inline(always)]
pub(crate) fn gemm(rows: usize, inner: usize, cols: usize, a: &[f64], b: &[f64], out: &mut [f64]) {
    let b = &b[..inner * cols];
    product(rows, inner, cols, a, |k, j| b[k + j * inner], out);
}

/// `out = a b'`: `a (rows, inner)`, `b (cols, inner)`, `out (rows, cols)`; summed as [`gemm`].
#[inline(always)]
pub(crate) fn gemm_nt(rows: usize, inner: usize, cols: usize, a: &[f64], b: &[f64], out: &mut [f64]) {
    let b = &b[..cols * inner];
    product(rows, inner, cols, a, |k, j| b[j + k * cols], out);
}

/// `out[i, j] = sum_k a[i, k] factor(k, j)`, summed in the order of `k` from 0, each output
/// column accumulated in registers [`BLOCK`] rows at a time.
#[inline(always)]
fn product(rows: usize, inner: usize, cols: usize, a: &[f64], factor: impl Fn(usize, usize) -> f64, out: &mut [f64]) {
    let (a, out) = (&a[..rows * inner], &mut out[..rows * cols]);
    for start in (0..rows).step_by(BLOCK) {
        let height = BLOCK.min(rows - start);
        for j in 0..cols {
            let mut acc = [0.0f64; BLOCK];
            for k in 0..inner {
                let factor = factor(k, j);
                let a_col = &a[k * rows + start..k * rows + start + height];
                for (s, v) in acc[..height].iter_mut().zip(a_col) {
                    *s += v * factor;
                }
            }
            out[j * rows + start..j * rows + start + height].copy_from_slice(&acc[..height]);
        }
    }
}

/// `out = a x`: `a (rows, cols)`; summed as [`gemm`].
#[inline(always)]
pub(crate) fn gemv(rows: usize, cols: usize, a: &[f64], x: &[f64], out: &mut [f64]) {
    gemm(rows, cols, 1, a, x, out);
}

/// `out = a' x`: `a (rows, cols)`, each entry a [`dot`] of a column of `a` with `x`.
#[inline(always)]
pub(crate) fn gemv_t(rows: usize, cols: usize, a: &[f64], x: &[f64], out: &mut [f64]) {
    let (a, x) = (&a[..rows * cols], &x[..rows]);
    for (i, o) in out[..cols].iter_mut().enumerate() {
        *o = dot(&a[i * rows..(i + 1) * rows], x);
    }
}

/// `a . b` with four partial sums, so the loop pipelines (a float sum is otherwise sequential):
/// `(s0 + s1) + (s2 + s3) + tail`, `s_l` the sum of the products `4c + l`, the tail (the last
/// `len mod 4` products) summed in order.
#[inline(always)]
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let len = a.len().min(b.len());
    let (a, b) = (&a[..len], &b[..len]);
    let (a_chunks, b_chunks) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = a_chunks.remainder().iter().zip(b_chunks.remainder()).map(|(x, y)| x * y).sum();
    let mut acc = [0.0f64; 4];
    for (x, y) in a_chunks.zip(b_chunks) {
        let x: &[f64; 4] = x.try_into().expect("chunks of 4");
        let y: &[f64; 4] = y.try_into().expect("chunks of 4");
        for l in 0..4 {
            acc[l] += x[l] * y[l];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// `out[i] = a_i . x` for `i < count`, `a_i` row `i` of `a` (`a[i + l * stride]`, `l < len`):
/// each summed exactly as [`dot`] sums `a_i . x`, but the sums of up to 16 rows advance
/// together, so the loop vectorises across rows (a [`dot`] of a column is one horizontal sum).
#[inline(always)]
pub(crate) fn row_dots(len: usize, count: usize, a: &[f64], stride: usize, x: &[f64], out: &mut [f64]) {
    const ROWS: usize = 16;
    let (x, out) = (&x[..len], &mut out[..count]);
    let chunks = len / 4;
    let mut start = 0;
    while start < count {
        let width = ROWS.min(count - start);
        let row = |k: usize| &a[start + k * stride..start + k * stride + width];
        let mut acc = [[0.0f64; ROWS]; 4];
        for c in 0..chunks {
            for (l, acc) in acc.iter_mut().enumerate() {
                let k = 4 * c + l;
                for (s, v) in acc[..width].iter_mut().zip(row(k)) {
                    *s += v * x[k];
                }
            }
        }
        // The tail in order, as `Iterator::sum` adds it (from -0.0, which changes no sum).
        let mut tail = [-0.0f64; ROWS];
        for (k, xk) in (4 * chunks..len).zip(&x[4 * chunks..]) {
            for (s, v) in tail[..width].iter_mut().zip(row(k)) {
                *s += v * xk;
            }
        }
        for (b, o) in out[start..start + width].iter_mut().enumerate() {
            *o = (acc[0][b] + acc[1][b]) + (acc[2][b] + acc[3][b]) + tail[b];
        }
        start += ROWS;
    }
}

/// `a . b` in nalgebra's order (its `dot` on dynamic vectors): eight partial sums over the
/// blocks of 8, added pairwise into the result, then the tail in order.
#[inline(always)]
pub(crate) fn dot8(a: &[f64], b: &[f64]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let len = a.len().min(b.len());
    let (a, b) = (&a[..len], &b[..len]);
    let (a_chunks, b_chunks) = (a.chunks_exact(8), b.chunks_exact(8));
    let (a_tail, b_tail) = (a_chunks.remainder(), b_chunks.remainder());
    let mut acc = [0.0f64; 8];
    for (x, y) in a_chunks.zip(b_chunks) {
        let x: &[f64; 8] = x.try_into().expect("chunks of 8");
        let y: &[f64; 8] = y.try_into().expect("chunks of 8");
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut res = 0.0;
    for l in 0..4 {
        res += acc[l] + acc[l + 4];
    }
    for (x, y) in a_tail.iter().zip(b_tail) {
        res += x * y;
    }
    res
}

/// The `R x C` block of dots `a_r . b_c`, each summed exactly as [`dot`] does: one pass over
/// the columns for the whole block, so each loaded value serves `R` or `C` products.
#[inline(always)]
fn dot_block<const R: usize, const C: usize>(a: [&[f64]; R], b: [&[f64]; C]) -> [[f64; C]; R] {
    let len = a[0].len();
    let chunks = len / 4;
    let mut acc = [[[0.0f64; 4]; C]; R];
    for c in 0..chunks {
        let x: [&[f64; 4]; R] = a.map(|col| col[4 * c..4 * c + 4].try_into().expect("chunk of 4"));
        let y: [&[f64; 4]; C] = b.map(|col| col[4 * c..4 * c + 4].try_into().expect("chunk of 4"));
        for r in 0..R {
            for s in 0..C {
                for l in 0..4 {
                    acc[r][s][l] += x[r][l] * y[s][l];
                }
            }
        }
    }
    let mut out = [[0.0f64; C]; R];
    for r in 0..R {
        for s in 0..C {
            let tail: f64 = a[r][4 * chunks..len].iter().zip(&b[s][4 * chunks..len]).map(|(x, y)| x * y).sum();
            let acc = &acc[r][s];
            out[r][s] = (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail;
        }
    }
    out
}

/// `out = a' a` `(cols, cols)` for `a (rows, cols)`: each entry the [`dot`] of two columns
/// (the lower triangle computed in 2 x 2 blocks, mirrored).
pub(crate) fn gram_into(rows: usize, cols: usize, a: &[f64], out: &mut [f64]) {
    let (a, out) = (&a[..rows * cols], &mut out[..cols * cols]);
    let col = |i: usize| &a[i * rows..(i + 1) * rows];
    let mut put = |i: usize, j: usize, value: f64| {
        out[i + j * cols] = value;
        out[j + i * cols] = value;
    };
    let mut j = 0;
    while j + 2 <= cols {
        let mut i = j;
        while i + 2 <= cols {
            let block = dot_block([col(i), col(i + 1)], [col(j), col(j + 1)]);
            put(i, j, block[0][0]);
            put(i + 1, j, block[1][0]);
            put(i, j + 1, block[0][1]);
            put(i + 1, j + 1, block[1][1]);
            i += 2;
        }
        if i < cols {
            let block = dot_block([col(i)], [col(j), col(j + 1)]);
            put(i, j, block[0][0]);
            put(i, j + 1, block[0][1]);
        }
        j += 2;
    }
    if j < cols {
        put(j, j, dot(col(j), col(j)));
    }
}

/// `out = a' b` `(acols, bcols)` for `a (rows, acols)`, `b (rows, bcols)`: each entry a
/// [`dot8`] (nalgebra's `tr_mul`).
pub(crate) fn tr_mul8_into(rows: usize, acols: usize, bcols: usize, a: &[f64], b: &[f64], out: &mut [f64]) {
    let (a, b, out) = (&a[..rows * acols], &b[..rows * bcols], &mut out[..acols * bcols]);
    for j in 0..bcols {
        let b_col = &b[j * rows..(j + 1) * rows];
        for i in 0..acols {
            out[i + j * acols] = dot8(&a[i * rows..(i + 1) * rows], b_col);
        }
    }
}

/// Cholesky factorisation in place of a symmetric `a (m, m)` (lower triangle read): its lower
/// triangle becomes `L` with `L L' = A`, the upper triangle is left as it was. `false` when a
/// pivot is not positive (or not a number): not positive definite.
///
/// nalgebra's order of operations (left-looking: column `j` less `L_jk` times column `k` for
/// `k < j` in order, then divided by its pivot's square root).
#[inline(always)]
pub(crate) fn cholesky_in_place(m: usize, a: &mut [f64]) -> bool {
    let a = &mut a[..m * m];
    for j in 0..m {
        for k in 0..j {
            let factor = a[j + k * m];
            let (left, right) = a.split_at_mut(j * m);
            let col_k = &left[k * m + j..(k + 1) * m];
            for (y, x) in right[j..m].iter_mut().zip(col_k) {
                *y -= factor * x;
            }
        }
        let diag = a[j + j * m];
        if diag.is_nan() || diag <= 0.0 {
            return false;
        }
        let denom = diag.sqrt();
        a[j + j * m] = denom;
        for v in &mut a[j * m + j + 1..(j + 1) * m] {
            *v /= denom;
        }
    }
    true
}

/// Solves `L y = b` in place for a lower-triangular `l (m, m)` (upper part ignored), column by
/// column (`x_j /= L_jj`, then the rest of the column less `L_ij x_j`).
#[inline(always)]
fn forward_substitute(m: usize, l: &[f64], x: &mut [f64]) {
    for j in 0..m {
        x[j] /= l[j + j * m];
        let xj = x[j];
        for i in (j + 1)..m {
            x[i] -= l[i + j * m] * xj;
        }
    }
}

/// Solves `L L' X = B` in place for a lower-triangular `l (m, m)` (upper part ignored) and
/// `b (m, cols)`; the back substitution sums with [`dot`].
#[inline(always)]
pub(crate) fn cholesky_solve(m: usize, l: &[f64], b: &mut [f64], cols: usize) {
    substitute(m, l, b, cols, dot);
}

/// [`cholesky_solve`] with the back substitution summed by [`dot8`]: nalgebra's
/// `Cholesky::solve`, bit for bit.
pub(crate) fn cholesky_solve8(m: usize, l: &[f64], b: &mut [f64], cols: usize) {
    substitute(m, l, b, cols, dot8);
}

/// `L y = b`, then `L' x = y` (row `i` of `L'` is column `i` of `L`) summed by `dot`, for each
/// column of `b (m, cols)`.
#[inline(always)]
fn substitute(m: usize, l: &[f64], b: &mut [f64], cols: usize, dot: impl Fn(&[f64], &[f64]) -> f64) {
    let l = &l[..m * m];
    for x in b[..m * cols].chunks_exact_mut(m.max(1)) {
        forward_substitute(m, l, x);
        for i in (0..m).rev() {
            let s = dot(&l[i * m + i + 1..(i + 1) * m], &x[i + 1..m]);
            x[i] = (x[i] - s) / l[i + i * m];
        }
    }
}

/// [`cholesky_solve`] of `cols` right-hand sides given as the rows of `bt (cols, m)` (that is,
/// `B'`), in place: each one solved in the same order of operations, all of them together, so
/// the loops run across right-hand sides.
#[inline(always)]
pub(crate) fn cholesky_solve_rows(m: usize, l: &[f64], bt: &mut [f64], cols: usize) {
    let l = &l[..m * m];
    let bt = &mut bt[..cols * m];
    for start in (0..cols).step_by(BLOCK) {
        let width = BLOCK.min(cols - start);
        let row = |k: usize| start + k * cols..start + k * cols + width;
        for j in 0..m {
            let (head, rest) = bt.split_at_mut((j + 1) * cols);
            let xj = &mut head[row(j)];
            let pivot = l[j + j * m];
            for v in xj.iter_mut() {
                *v /= pivot;
            }
            for i in (j + 1)..m {
                let factor = l[i + j * m];
                for (xi, xj) in rest[row(i - j - 1)].iter_mut().zip(xj.iter()) {
                    *xi -= factor * xj;
                }
            }
        }
        let mut s = [0.0f64; BLOCK];
        for i in (0..m).rev() {
            let len = m - i - 1;
            row_dots(len, width, &bt[(i + 1) * cols + start..], cols, &l[i * m + i + 1..(i + 1) * m], &mut s);
            let pivot = l[i + i * m];
            for (x, s) in bt[row(i)].iter_mut().zip(&s) {
                *x = (*x - s) / pivot;
            }
        }
    }
}

/// `out = L^-1` for a lower-triangular `l (m, m)` (upper part ignored): lower-triangular,
/// zero above the diagonal.
#[inline(always)]
pub(crate) fn lower_inverse_into(m: usize, l: &[f64], out: &mut [f64]) {
    let (l, out) = (&l[..m * m], &mut out[..m * m]);
    out.fill(0.0);
    for c in 0..m {
        let x = &mut out[c * m..(c + 1) * m];
        x[c] = 1.0;
        for j in c..m {
            x[j] /= l[j + j * m];
            let xj = x[j];
            for i in (j + 1)..m {
                x[i] -= l[i + j * m] * xj;
            }
        }
    }
}

/// `out = a'` for `a (rows, cols)`.
#[inline(always)]
pub(crate) fn transpose_into(rows: usize, cols: usize, a: &[f64], out: &mut [f64]) {
    let (a, out) = (&a[..rows * cols], &mut out[..rows * cols]);
    for j in 0..cols {
        for i in 0..rows {
            out[j + i * cols] = a[i + j * rows];
        }
    }
}

/// `A = (A + A') / 2` in place for `a (n, n)`.
#[inline(always)]
pub(crate) fn symmetrize_in_place(n: usize, a: &mut [f64]) {
    let a = &mut a[..n * n];
    for i in 0..n {
        for j in (i + 1)..n {
            let mean = 0.5 * (a[i + j * n] + a[j + i * n]);
            a[i + j * n] = mean;
            a[j + i * n] = mean;
        }
    }
}

/// `out = a b`.
pub(crate) fn mul_into(a: &DMatrix<f64>, b: &DMatrix<f64>, out: &mut DMatrix<f64>) {
    let (rows, inner) = a.shape();
    debug_assert_eq!(b.nrows(), inner);
    debug_assert_eq!(out.shape(), (rows, b.ncols()));
    gemm(rows, inner, b.ncols(), a.as_slice(), b.as_slice(), out.as_mut_slice());
}

/// `a' a` (symmetric: the lower triangle's dots, mirrored).
pub(crate) fn gram(a: &DMatrix<f64>) -> DMatrix<f64> {
    let (rows, cols) = a.shape();
    let mut out = DMatrix::zeros(cols, cols);
    gram_into(rows, cols, a.as_slice(), out.as_mut_slice());
    out
}

/// `a' b`, new matrix, each entry a [`dot`].
pub(crate) fn tr_mul(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let (inner, rows) = a.shape();
    let cols = b.ncols();
    debug_assert_eq!(b.nrows(), inner);
    let mut out = DMatrix::zeros(rows, cols);
    let (a, b, o) = (a.as_slice(), b.as_slice(), out.as_mut_slice());
    for j in 0..cols {
        gemv_t(inner, rows, a, &b[j * inner..(j + 1) * inner], &mut o[j * rows..(j + 1) * rows]);
    }
    out
}

/// `a b`, new matrix.
pub(crate) fn mul(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(a.nrows(), b.ncols());
    mul_into(a, b, &mut out);
    out
}

/// `out = a x`.
pub(crate) fn mul_vec_into(a: &DMatrix<f64>, x: &[f64], out: &mut [f64]) {
    debug_assert_eq!(x.len(), a.ncols());
    gemv(a.nrows(), a.ncols(), a.as_slice(), x, out);
}

/// `(A + A') / 2`.
pub(crate) fn symmetrize(mut a: DMatrix<f64>) -> DMatrix<f64> {
    let n = a.nrows();
    symmetrize_in_place(n, a.as_mut_slice());
    a
}

#[cfg(test)]
mod tests {
    use nalgebra::DVector;

    use super::*;

    fn sample(rows: usize, cols: usize, seed: f64) -> DMatrix<f64> {
        DMatrix::from_fn(rows, cols, |i, j| ((i * 7 + j * 13) as f64 * 0.37 + seed).sin())
    }

    #[test]
    fn triangular_kernels_match_nalgebra() {
        for m in [1, 4, 7, 9, 35] {
            let root = sample(m + 2, m, 0.3);
            let a = root.tr_mul(&root) + DMatrix::identity(m, m) * 0.1;
            let chol = a.clone().cholesky().unwrap();
            let mut factor = a.clone();
            assert!(cholesky_in_place(m, factor.as_mut_slice()));
            // nalgebra's order of operations: the same factor bit for bit.
            assert_eq!(factor.lower_triangle(), chol.l());
            let mut b = sample(m, 2, 2.0);
            let expected = chol.solve(&b);
            let mut b8 = sample(m, 3, 1.1);
            let expected8 = chol.solve(&b8);
            cholesky_solve8(m, factor.as_slice(), b8.as_mut_slice(), 3);
            assert_eq!(b8, expected8);
            let mut bt = b.transpose();
            cholesky_solve(m, factor.as_slice(), b.as_mut_slice(), 2);
            assert!((&b - &expected).amax() < 1e-12 * expected.amax());
            cholesky_solve_rows(m, factor.as_slice(), bt.as_mut_slice(), 2);
            assert_eq!(bt.transpose(), b);
            let mut inv = DMatrix::zeros(m, m);
            lower_inverse_into(m, factor.as_slice(), inv.as_mut_slice());
            assert!((&inv * chol.l() - DMatrix::identity(m, m)).amax() < 1e-12);
            assert_eq!(inv.upper_triangle() - DMatrix::from_diagonal(&inv.diagonal()), DMatrix::zeros(m, m));
        }
        let mut indefinite = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert!(!cholesky_in_place(2, indefinite.as_mut_slice()));
        let mut nan = DMatrix::from_row_slice(1, 1, &[f64::NAN]);
        assert!(!cholesky_in_place(1, nan.as_mut_slice()));
    }

    #[test]
    fn row_dots_sum_as_dot() {
        for (len, count) in [(0, 3), (3, 5), (4, 4), (7, 14), (9, 2), (40, 35)] {
            let stride = count + 2;
            let a: Vec<f64> = (0..stride * len).map(|i| (i as f64 * 0.91).sin() * 1e2).collect();
            let x: Vec<f64> = (0..len).map(|i| (i as f64 * 0.37).cos()).collect();
            let mut out = vec![0.0; count];
            row_dots(len, count, &a, stride, &x, &mut out);
            for (i, o) in out.iter().enumerate() {
                let row: Vec<f64> = (0..len).map(|l| a[i + l * stride]).collect();
                assert_eq!(*o, dot(&row, &x), "len {len}, row {i}");
            }
        }
    }

    #[test]
    fn dots_match_their_definitions() {
        for len in [0, 1, 3, 4, 7, 8, 9, 17, 40] {
            let a: Vec<f64> = (0..len).map(|i| (i as f64 * 0.7).cos() * 1e3).collect();
            let b: Vec<f64> = (0..len).map(|i| (i as f64 * 1.3).sin()).collect();
            // nalgebra's own dot, bit for bit.
            assert_eq!(dot8(&a, &b), DVector::from_vec(a.clone()).dot(&DVector::from_vec(b.clone())));
            let exact: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!((dot(&a, &b) - exact).abs() <= 1e-12 * (1.0 + exact.abs()));
        }
    }

    #[test]
    fn products_match_nalgebra() {
        for (rows, cols) in [(40, 35), (40, 14), (3, 1), (5, 2), (1, 3)] {
            let a = sample(rows, cols, 0.5);
            let g = gram(&a);
            // Blocked, yet each entry is the dot of its two columns.
            for i in 0..cols {
                for j in 0..cols {
                    assert_eq!(g[(i, j)], dot(a.column(i).as_slice(), a.column(j).as_slice()));
                }
            }
            assert!((&g - a.tr_mul(&a)).amax() < 1e-12 * g.amax());
            let b = sample(rows, 3, 0.9);
            let mut out = DMatrix::zeros(cols, 3);
            tr_mul8_into(rows, cols, 3, a.as_slice(), b.as_slice(), out.as_mut_slice());
            assert_eq!(out, a.tr_mul(&b));
            assert!((tr_mul(&a, &b) - a.tr_mul(&b)).amax() < 1e-12 * out.amax());
        }
        let a = sample(3, 4, 0.1);
        let b = sample(4, 2, 0.2);
        let c = sample(3, 2, 0.3);
        assert!((mul(&a, &b) - &a * &b).amax() < 1e-14);
        let mut out = DMatrix::zeros(3, 4);
        gemm_nt(3, 2, 4, c.as_slice(), b.as_slice(), out.as_mut_slice());
        assert!((&out - &c * b.transpose()).amax() < 1e-14);
        let x = DVector::from_vec(vec![1.0, -2.0, 0.5, 3.0]);
        let mut y = vec![0.0; 3];
        mul_vec_into(&a, x.as_slice(), &mut y);
        assert!((DVector::from_vec(y) - &a * &x).amax() < 1e-14);
        let z = DVector::from_vec(vec![1.0, 2.0, -1.0]);
        let mut w = vec![0.0; 4];
        gemv_t(3, 4, a.as_slice(), z.as_slice(), &mut w);
        assert!((DVector::from_vec(w) - a.transpose() * &z).amax() < 1e-14);
        let mut t = vec![0.0; 12];
        transpose_into(3, 4, a.as_slice(), &mut t);
        assert_eq!(DMatrix::from_column_slice(4, 3, &t), a.transpose());
        let s = symmetrize(sample(4, 4, 0.4));
        assert_eq!(s, s.transpose());
    }
}
