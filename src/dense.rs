//! Small dense kernels into preallocated outputs.
//!
//! The matrices of this method are small (n, m about 7), where nalgebra's general dynamic
//! products spend most of their time on allocation and dispatch. These loops work on the
//! column-major storage directly, so the inner loops run over contiguous columns.

use nalgebra::DMatrix;

/// `out = a b` on column-major slices: `a (rows, inner)`, `b (inner, cols)`, `out (rows, cols)`.
pub(crate) fn gemm(rows: usize, inner: usize, cols: usize, a: &[f64], b: &[f64], out: &mut [f64]) {
    debug_assert!(a.len() >= rows * inner && b.len() >= inner * cols && out.len() >= rows * cols);
    for j in 0..cols {
        let out_col = &mut out[j * rows..(j + 1) * rows];
        out_col.fill(0.0);
        for k in 0..inner {
            let factor = b[k + j * inner];
            let a_col = &a[k * rows..(k + 1) * rows];
            for (o, a) in out_col.iter_mut().zip(a_col) {
                *o += a * factor;
            }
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

/// `out = a' b`.
pub(crate) fn tr_mul_into(a: &DMatrix<f64>, b: &DMatrix<f64>, out: &mut DMatrix<f64>) {
    let (inner, rows) = a.shape();
    let cols = b.ncols();
    debug_assert_eq!(b.nrows(), inner);
    debug_assert_eq!(out.shape(), (rows, cols));
    let (a, b, o) = (a.as_slice(), b.as_slice(), out.as_mut_slice());
    for j in 0..cols {
        let b_col = &b[j * inner..(j + 1) * inner];
        for i in 0..rows {
            o[i + j * rows] = dot(&a[i * inner..(i + 1) * inner], b_col);
        }
    }
}

/// `a' a` (symmetric: the lower triangle's dots, mirrored).
pub(crate) fn gram(a: &DMatrix<f64>) -> DMatrix<f64> {
    let (rows, cols) = a.shape();
    let s = a.as_slice();
    let mut out = DMatrix::zeros(cols, cols);
    let o = out.as_mut_slice();
    for j in 0..cols {
        for i in j..cols {
            let value = dot(&s[i * rows..(i + 1) * rows], &s[j * rows..(j + 1) * rows]);
            o[i + j * cols] = value;
            o[j + i * cols] = value;
        }
    }
    out
}

/// `a' b`, new matrix.
pub(crate) fn tr_mul(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(a.ncols(), b.ncols());
    tr_mul_into(a, b, &mut out);
    out
}

/// `a b`, new matrix.
pub(crate) fn mul(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(a.nrows(), b.ncols());
    mul_into(a, b, &mut out);
    out
}

/// `out = a b'`.
pub(crate) fn mul_tr_into(a: &DMatrix<f64>, b: &DMatrix<f64>, out: &mut DMatrix<f64>) {
    let (rows, inner) = a.shape();
    let cols = b.nrows();
    debug_assert_eq!(b.ncols(), inner);
    debug_assert_eq!(out.shape(), (rows, cols));
    let (a, b, o) = (a.as_slice(), b.as_slice(), out.as_mut_slice());
    for j in 0..cols {
        let out_col = &mut o[j * rows..(j + 1) * rows];
        out_col.fill(0.0);
        for k in 0..inner {
            let factor = b[j + k * cols];
            let a_col = &a[k * rows..(k + 1) * rows];
            for (o, a) in out_col.iter_mut().zip(a_col) {
                *o += a * factor;
            }
        }
    }
}

/// `out = a x`.
pub(crate) fn mul_vec_into(a: &DMatrix<f64>, x: &[f64], out: &mut [f64]) {
    let rows = a.nrows();
    debug_assert_eq!(x.len(), a.ncols());
    let a = a.as_slice();
    out.fill(0.0);
    for (k, xk) in x.iter().enumerate() {
        for (o, a) in out.iter_mut().zip(&a[k * rows..(k + 1) * rows]) {
            *o += a * xk;
        }
    }
}

/// `out = a' x`.
pub(crate) fn tr_mul_vec_into(a: &DMatrix<f64>, x: &[f64], out: &mut [f64]) {
    let inner = a.nrows();
    debug_assert_eq!(x.len(), inner);
    let a = a.as_slice();
    for (i, o) in out.iter_mut().enumerate() {
        *o = dot(&a[i * inner..(i + 1) * inner], x);
    }
}

/// Solves `L L' X = B` in place for a lower-triangular `l (m, m)` (upper part ignored) and
/// `b (m, cols)`, column-major.
pub(crate) fn cholesky_solve(m: usize, l: &[f64], b: &mut [f64], cols: usize) {
    for c in 0..cols {
        let x = &mut b[c * m..(c + 1) * m];
        // L y = b: forward substitution, column-oriented (contiguous columns of L).
        for j in 0..m {
            x[j] /= l[j + j * m];
            let xj = x[j];
            for i in (j + 1)..m {
                x[i] -= l[i + j * m] * xj;
            }
        }
        // L' x = y: back substitution, row i of L' is column i of L.
        for i in (0..m).rev() {
            let s = dot(&l[i * m + i + 1..(i + 1) * m], &x[i + 1..m]);
            x[i] = (x[i] - s) / l[i + i * m];
        }
    }
}

/// `L^-1` of a lower-triangular `l (m, m)` (upper part ignored), column-major, lower-triangular.
pub(crate) fn lower_inverse(m: usize, l: &[f64]) -> Vec<f64> {
    let mut inv = vec![0.0; m * m];
    for c in 0..m {
        let x = &mut inv[c * m..(c + 1) * m];
        x[c] = 1.0;
        for j in c..m {
            x[j] /= l[j + j * m];
            let xj = x[j];
            for i in (j + 1)..m {
                x[i] -= l[i + j * m] * xj;
            }
        }
    }
    inv
}

/// `sum_ij a_ij b_ij` (= `tr(a' b)`).
pub(crate) fn frobenius_dot(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    dot(a.as_slice(), b.as_slice())
}

/// `a . b` with four partial sums, so the loop pipelines (a float sum is otherwise sequential).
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

/// `(A + A') / 2`.
pub(crate) fn symmetrize(mut a: DMatrix<f64>) -> DMatrix<f64> {
    let n = a.nrows();
    for i in 0..n {
        for j in (i + 1)..n {
            let mean = 0.5 * (a[(i, j)] + a[(j, i)]);
            a[(i, j)] = mean;
            a[(j, i)] = mean;
        }
    }
    a
}

#[cfg(test)]
mod tests {
    use nalgebra::DVector;

    use super::*;

    #[test]
    fn triangular_solves_match_nalgebra() {
        let a = DMatrix::from_fn(4, 4, |i, j| if i == j { 5.0 } else { 1.0 / (1.0 + i as f64 + j as f64) });
        let chol = a.clone().cholesky().unwrap();
        let l = chol.l();
        let mut b = DMatrix::from_fn(4, 2, |i, j| i as f64 - j as f64);
        let expected = chol.solve(&b);
        cholesky_solve(4, l.as_slice(), b.as_mut_slice(), 2);
        assert!((&b - &expected).amax() < 1e-14);
        let inv = DMatrix::from_column_slice(4, 4, &lower_inverse(4, l.as_slice()));
        assert!((&inv * &l - DMatrix::identity(4, 4)).amax() < 1e-14);
    }

    #[test]
    fn kernels_match_nalgebra() {
        let a = DMatrix::from_fn(3, 4, |i, j| (i as f64 + 1.0) * 0.7 - j as f64 * 0.3);
        let b = DMatrix::from_fn(4, 2, |i, j| (i * j) as f64 - 0.5 * i as f64);
        let c = DMatrix::from_fn(3, 2, |i, j| i as f64 - 2.0 * j as f64);
        let mut out = DMatrix::zeros(3, 2);
        mul_into(&a, &b, &mut out);
        assert!((&out - &a * &b).amax() < 1e-14);
        let mut out = DMatrix::zeros(4, 2);
        tr_mul_into(&a, &c, &mut out);
        assert!((&out - a.transpose() * &c).amax() < 1e-14);
        let mut out = DMatrix::zeros(3, 4);
        mul_tr_into(&c, &b, &mut out);
        assert!((&out - &c * b.transpose()).amax() < 1e-14);
        let x = DVector::from_vec(vec![1.0, -2.0, 0.5, 3.0]);
        let mut y = vec![0.0; 3];
        mul_vec_into(&a, x.as_slice(), &mut y);
        assert!((DVector::from_vec(y) - &a * &x).amax() < 1e-14);
        let z = DVector::from_vec(vec![1.0, 2.0, -1.0]);
        let mut w = vec![0.0; 4];
        tr_mul_vec_into(&a, z.as_slice(), &mut w);
        assert!((DVector::from_vec(w) - a.transpose() * &z).amax() < 1e-14);
    }
}
