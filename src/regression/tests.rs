//! The regressions' tests: exact fits on noise-free data, the ridges, the dropped columns, the
//! weights and the PSD projection.

use super::*;
use nalgebra::SymmetricEigen;
use rand::{rngs::StdRng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

fn gaussian_matrix(rng: &mut StdRng, rows: usize, cols: usize, scale: f64) -> DMatrix<f64> {
    DMatrix::from_fn(rows, cols, |_, _| {
        let z: f64 = StandardNormal.sample(rng);
        scale * z
    })
}

#[test]
fn dynamics_fit_is_exact_on_noise_free_data() {
    let mut rng = StdRng::seed_from_u64(1);
    let (samples, n, m) = (30, 3, 2);
    let z = gaussian_matrix(&mut rng, samples, n + m, 2.0);
    let f_true = gaussian_matrix(&mut rng, n, n + m, 1.0);
    let offset = DVector::from_vec(vec![1.0, -2.0, 0.5]);
    let y = DMatrix::from_fn(samples, n, |i, j| (f_true.row(j) * z.row(i).transpose())[0] + offset[j]);
    let (f_mat, f_vec, cov) = fit_dynamics_step(&z, &y, 0.0, 0, z.nrows(), None).unwrap();
    assert!((&f_mat - &f_true).amax() < 1e-10);
    assert!((&f_vec - &offset).amax() < 1e-10);
    assert!(cov.amax() < 1e-18);
}

#[test]
fn dynamics_ridge_is_relative_to_the_exploration() {
    // At 1e-4 exploration an absolute ridge of 1e-6 would shrink F to a tenth; ours does not.
    let mut rng = StdRng::seed_from_u64(5);
    let z = gaussian_matrix(&mut rng, 8, 2, 1e-4);
    let y = DMatrix::from_fn(8, 1, |i, _| 2.0 * z[(i, 0)] - z[(i, 1)]);
    let (f_mat, _, _) = fit_dynamics_step(&z, &y, 1e-6, 0, z.nrows(), None).unwrap();
    assert!((f_mat[(0, 0)] - 2.0).abs() < 1e-4 && (f_mat[(0, 1)] + 1.0).abs() < 1e-4, "{f_mat}");
}

#[test]
fn a_start_that_cannot_be_determined_gives_way_to_the_actions() {
    // x0 (3 columns, measurement noise only) and u (3 columns), y = 2 u. With 9 samples the
    // 7 parameters of [x0; u; 1] are determined with samples to spare: x0 stays.
    let mut rng = StdRng::seed_from_u64(9);
    let x0 = gaussian_matrix(&mut rng, 9, 3, 1e-3);
    let u = gaussian_matrix(&mut rng, 9, 3, 1.0);
    let z = DMatrix::from_fn(9, 6, |i, j| if j < 3 { x0[(i, j)] } else { u[(i, j - 3)] });
    let y = &u * 2.0;
    let (f_mat, _, _) = fit_dynamics_step(&z, &y, 1e-6, 3, z.nrows(), None).unwrap();
    assert!((f_mat.columns(3, 3) - DMatrix::identity(3, 3) * 2.0).amax() < 1e-4, "{f_mat}");
    // 5 samples: only u and the intercept (4 parameters) can be determined with one to spare.
    let (z5, y5) = (z.rows(0, 5).into_owned(), y.rows(0, 5).into_owned());
    let (f_mat, _, _) = fit_dynamics_step(&z5, &y5, 1e-6, 3, z5.nrows(), None).unwrap();
    assert_eq!(f_mat.columns(0, 3).amax(), 0.0, "{f_mat}");
    assert!((f_mat.columns(3, 3) - DMatrix::identity(3, 3) * 2.0).amax() < 1e-4, "{f_mat}");
    // Without optional columns the same 5 samples give a ridge-shrunk, wrong u part.
    let (f_all, _, _) = fit_dynamics_step(&z5, &y5, 1e-6, 0, z5.nrows(), None).unwrap();
    assert!((f_all.columns(3, 3) - DMatrix::identity(3, 3) * 2.0).amax() > 1e-3, "{f_all}");
}

#[test]
fn quadratic_fit_is_exact_on_noise_free_data_and_drops_constant_columns() {
    let mut rng = StdRng::seed_from_u64(2);
    let (samples, d) = (40, 4);
    let mut x = gaussian_matrix(&mut rng, samples, d, 3.0);
    x.column_mut(3).fill(7.0); // a direction with no variance
    let root = gaussian_matrix(&mut rng, 3, 3, 1.0);
    let h3 = &root * root.transpose() - DMatrix::identity(3, 3) * 0.5; // indefinite
    let g3 = DVector::from_vec(vec![0.3, -1.0, 2.0]);
    let c = DVector::from_fn(samples, |i, _| {
        let xi = x.row(i).columns(0, 3).transpose();
        4.0 + g3.dot(&xi) + 0.5 * (xi.transpose() * &h3 * &xi)[0]
    });
    let fit = fit_quadratic(&x, &c, Ridge::Fixed(0.0), false, None).unwrap();
    assert_eq!(fit.rank, 3);
    assert!(fit.r2 > 1.0 - 1e-12);
    let (h, b) = fit.absolute();
    assert!((h.view((0, 0), (3, 3)) - &h3).amax() < 1e-7, "{h}");
    assert!((b.rows(0, 3) - &g3).amax() < 1e-7);
    assert!(h.row(3).amax() < 1e-12 && h.column(3).amax() < 1e-12);
    // The projected Hessian is PSD and closest in Frobenius norm.
    let projected = fit_quadratic(&x, &c, Ridge::Fixed(0.0), true, None).unwrap().hessian;
    assert!(SymmetricEigen::new(projected).eigenvalues.min() > -1e-10);
}

#[test]
fn gcv_recovers_an_exact_quadratic() {
    let mut rng = StdRng::seed_from_u64(3);
    let (samples, d) = (60, 3);
    let x = gaussian_matrix(&mut rng, samples, d, 1.0);
    let c = DVector::from_fn(samples, |i, _| x[(i, 0)] * x[(i, 1)] + 2.0 * x[(i, 2)] - 1.0);
    let fit = fit_quadratic(&x, &c, Ridge::Gcv, false, None).unwrap();
    assert!(fit.r2 > 1.0 - 1e-6, "r2 {}", fit.r2);
    assert!((fit.hessian[(0, 1)] - 1.0).abs() < 1e-3);
}

#[test]
fn too_few_samples_is_an_error() {
    let mut rng = StdRng::seed_from_u64(4);
    let x = gaussian_matrix(&mut rng, 20, 7, 1.0);
    let c = DVector::from_fn(20, |i, _| x[(i, 0)]);
    assert!(matches!(fit_quadratic(&x, &c, Ridge::Fixed(1e-6), true, None), Err(CoreError::TooFewSamples { .. })));
}

/// Rows of `x` repeated `counts[i]` times: an integer weight is that many copies of a sample.
fn repeated(x: &DMatrix<f64>, counts: &[usize]) -> DMatrix<f64> {
    let rows: Vec<usize> = counts.iter().enumerate().flat_map(|(i, &c)| std::iter::repeat_n(i, c)).collect();
    DMatrix::from_fn(rows.len(), x.ncols(), |r, j| x[(rows[r], j)])
}

#[test]
fn weighted_dynamics_fit_is_the_fit_on_repeated_samples() {
    let mut rng = StdRng::seed_from_u64(11);
    let (samples, n, m) = (12, 3, 2);
    let z = gaussian_matrix(&mut rng, samples, n + m, 1.0);
    // Noisy and nonlinear, so that the weights change the answer.
    let y = DMatrix::from_fn(samples, n, |i, j| z[(i, j)] * z[(i, 4)] + z[(i, 0)].powi(2) - 0.3 * j as f64);
    let counts = [1, 2, 3, 1, 1, 4, 2, 1, 1, 3, 1, 2];
    let weights: Vec<f64> = counts.iter().map(|&c| c as f64).collect();
    for (ridge, optional) in [(0.0, 0), (1e-3, 0), (1e-6, n)] {
        let (f_w, v_w, cov_w) = fit_dynamics_step(&z, &y, ridge, optional, samples, Some(&weights)).unwrap();
        let (f_r, v_r, cov_r) =
            fit_dynamics_step(&repeated(&z, &counts), &repeated(&y, &counts), ridge, optional, samples, None).unwrap();
        assert!((&f_w - &f_r).amax() < 1e-10, "ridge {ridge}");
        assert!((&v_w - &v_r).amax() < 1e-10);
        assert!((&cov_w - &cov_r).amax() < 1e-10);
        let (f_1, _, _) = fit_dynamics_step(&z, &y, ridge, optional, samples, Some(&[1.0; 12])).unwrap();
        let (f_u, _, _) = fit_dynamics_step(&z, &y, ridge, optional, samples, None).unwrap();
        assert!((&f_1 - &f_u).amax() < 1e-12);
    }
    // Scaling every weight changes nothing.
    let scaled: Vec<f64> = weights.iter().map(|w| w * 0.01).collect();
    let (f_s, _, _) = fit_dynamics_step(&z, &y, 1e-6, 0, samples, Some(&scaled)).unwrap();
    let (f_w, _, _) = fit_dynamics_step(&z, &y, 1e-6, 0, samples, Some(&weights)).unwrap();
    assert!((&f_s - &f_w).amax() < 1e-10);
}

#[test]
fn weighted_quadratic_fit_is_the_fit_on_repeated_samples() {
    let mut rng = StdRng::seed_from_u64(12);
    let (samples, d) = (30, 3);
    let x = gaussian_matrix(&mut rng, samples, d, 1.0);
    let c = DVector::from_fn(samples, |i, _| (x[(i, 0)] * x[(i, 1)]).powi(2) + x[(i, 2)].powi(3));
    let counts: Vec<usize> = (0..samples).map(|i| 1 + i % 4).collect();
    let weights: Vec<f64> = counts.iter().map(|&c| c as f64).collect();
    let c_rep =
        DVector::from_column_slice(repeated(&DMatrix::from_column_slice(samples, 1, c.as_slice()), &counts).as_slice());
    // The weights are scaled to mean 1: a fixed ridge on N weighted rows is that ridge times
    // (sum of counts / N) on the repeated rows.
    let rows = counts.iter().sum::<usize>() as f64 / samples as f64;
    for (lambda, psd) in [(0.0, false), (1e-3, true)] {
        let w = fit_quadratic(&x, &c, Ridge::Fixed(lambda), psd, Some(&weights)).unwrap();
        let r = fit_quadratic(&repeated(&x, &counts), &c_rep, Ridge::Fixed(lambda * rows), psd, None).unwrap();
        assert!((&w.hessian - &r.hessian).amax() < 1e-8, "ridge {lambda}");
        assert!((&w.gradient - &r.gradient).amax() < 1e-8);
        assert!((&w.center - &r.center).amax() < 1e-10);
        assert!((w.intercept - r.intercept).abs() < 1e-8);
        assert!((w.r2 - r.r2).abs() < 1e-10 && (w.rmse - r.rmse).abs() < 1e-10);
    }
}
