//! The core's phases timed one by one, without Python: the profile behind the docs'
//! Performance section, and a repeatable workload for instruction counts.
//!
//! ```text
//! cargo run --release --example profile_core -- [update|backward|line-search|all] [--repeat R] [--horizon T]
//! valgrind --tool=callgrind target/release/examples/profile_core update --repeat 20 --horizon 10
//! ```
//!
//! `update`: the inputs of `benchmarks/update.py` (N = 40, n = m = 7, a kinematic-like batch
//! `x_{t+1} = u_t + w`, the cost a squared task-space distance, the "no move" controller with
//! `cov = I`), then the phases of one update: the dynamics and cost regressions per step,
//! the whole `fit`, the PD boundary, one backward pass, one KL, and `solve_eta` at
//! epsilon = 10. `backward`: the LQR problem of `benchmarks/backward.py` (T = 1000 by default),
//! one backward pass per repetition. `line-search`: a `Learner` ("state" model, the line
//! search, T = 3 by default) told one batch, i.e. one fit and the eta searches of all its
//! candidates. Each figure is the median over `--repeat` runs (after one warm-up); the inputs
//! are seeded, so the counts of backward passes and instructions repeat exactly.

use std::hint::black_box;
use std::time::Instant;

use ilqg_rs::batch::Batch;
use ilqg_rs::controller::LinearGaussian;
use ilqg_rs::eta::pd_boundary;
use ilqg_rs::learner::{Config, Learner};
use ilqg_rs::lqr::{backward, backward_with, KlTerms};
use ilqg_rs::regression::{fit, fit_dynamics_step, fit_quadratic, CostModel, Ridge};
use ilqg_rs::{kl_divergence, solve_eta, LocalModel};
use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;

const N: usize = 40;
const DIM: usize = 7;

/// Median microseconds of `f` over `repeat` runs, after one warm-up run.
fn median_us(repeat: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut times: Vec<f64> = (0..repeat)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn normal(rng: &mut StdRng) -> f64 {
    rng.sample(StandardNormal)
}

/// The seeded batch of `benchmarks/update.py`: states `(N, T+1, n)`, actions `(N, T, m)`,
/// costs `(N, T+1)`, and the controller that sampled it.
struct Inputs {
    horizon: usize,
    states: Vec<f64>,
    actions: Vec<f64>,
    costs: Vec<f64>,
    prev: LinearGaussian,
    x0: DVector<f64>,
}

fn make_inputs(horizon: usize, seed: u64) -> Inputs {
    let mut rng = StdRng::seed_from_u64(seed);
    let x0 = DVector::from_fn(DIM, |_, _| rng.random_range(-30.0..30.0));
    let target = &x0 + DVector::from_fn(DIM, |_, _| rng.random_range(-10.0..10.0));
    let jac = DMatrix::from_fn(3, DIM, |_, _| 10.0 * normal(&mut rng));
    let (mut states, mut actions, mut costs) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..N {
        let mut x = x0.clone();
        for t in 0..=horizon {
            states.extend(x.iter());
            let d = &jac * (&x - &target);
            costs.push(d.norm_squared() + 1e-3 * normal(&mut rng));
            if t < horizon {
                let u = DVector::from_fn(DIM, |i, _| x0[i] + normal(&mut rng));
                actions.extend(u.iter());
                x = DVector::from_fn(DIM, |i, _| u[i] + 0.01 * normal(&mut rng));
            }
        }
    }
    let prev = LinearGaussian::initial(horizon, DIM, &x0, 1.0).expect("valid initial controller");
    Inputs { horizon, states, actions, costs, prev, x0 }
}

impl Inputs {
    fn batch(&self) -> Batch<'_> {
        Batch::new(N, self.horizon, DIM, DIM, &self.states, &self.actions, &self.costs).expect("consistent batch")
    }
    fn state_rows(&self, t: usize) -> DMatrix<f64> {
        let b = self.batch();
        DMatrix::from_fn(N, DIM, |i, j| b.state(i, t)[j])
    }
    fn joint_rows(&self, t: usize) -> DMatrix<f64> {
        let b = self.batch();
        DMatrix::from_fn(N, 2 * DIM, |i, j| if j < DIM { b.state(i, t)[j] } else { b.action(i, t)[j - DIM] })
    }
}

fn update(horizon: usize, repeat: usize) {
    let inputs = make_inputs(horizon, 1000 + horizon as u64);
    let batch = inputs.batch();
    let model = fit(&batch, CostModel::State, 1e-6, true).expect("fit").model;
    let (eta_pd, _) = pd_boundary(&model, &inputs.prev).expect("PD boundary");
    let sol = solve_eta(&model, &inputs.prev, 10.0).expect("eta search");
    println!(
        "update, N = {N}, n = m = {DIM}, T = {horizon}: eta_pd {eta_pd:.4e}, eta {:.4e}, KL {:.4}",
        sol.eta, sol.kl
    );
    let (z, y) = (inputs.joint_rows(0), inputs.state_rows(1));
    let (x, c) = (inputs.state_rows(1), DVector::from_fn(N, |i, _| batch.cost(i, 1)));
    let rows = [
        (
            "dynamics regression, one step",
            median_us(repeat, || drop(black_box(fit_dynamics_step(&z, &y, 1e-6, DIM, z.nrows(), None)))),
        ),
        (
            "state cost regression, one step",
            median_us(repeat, || drop(black_box(fit_quadratic(&x, &c, Ridge::Fixed(1e-6), true, None)))),
        ),
        ("fit (all steps)", median_us(repeat, || drop(black_box(fit(&batch, CostModel::State, 1e-6, true))))),
        ("PD boundary", median_us(repeat, || drop(black_box(pd_boundary(&model, &inputs.prev))))),
        ("one backward pass", median_us(repeat, || drop(black_box(backward(&model, &inputs.prev, sol.eta))))),
        ("one KL", median_us(repeat, || drop(black_box(kl_divergence(&sol.controller, &inputs.prev, &model))))),
        ("solve_eta", median_us(repeat, || drop(black_box(solve_eta(&model, &inputs.prev, 10.0))))),
        (
            "fit + solve_eta",
            median_us(repeat, || {
                let model = fit(&batch, CostModel::State, 1e-6, true).expect("fit").model;
                drop(black_box(solve_eta(&model, &inputs.prev, 10.0)));
            }),
        ),
    ];
    for (name, us) in rows {
        println!("  {name:32} {us:10.2} µs");
    }
}

/// The LQR of `benchmarks/backward.py`: `x' = A x + B u`, stage cost `1/2 x'Qx + 1/2 u'Ru`.
fn lqr_model(horizon: usize, seed: u64) -> LocalModel {
    let mut rng = StdRng::seed_from_u64(seed);
    let a = DMatrix::from_fn(DIM, DIM, |i, j| f64::from(u8::from(i == j)) + 0.05 * normal(&mut rng)) * 0.9;
    let b = DMatrix::from_fn(DIM, DIM, |_, _| 0.3 * normal(&mut rng));
    let g = DMatrix::from_fn(DIM, DIM, |_, _| normal(&mut rng));
    let q = &g * g.transpose() / DIM as f64 + DMatrix::identity(DIM, DIM) * 0.1;
    let mut f = DMatrix::zeros(DIM, 2 * DIM);
    f.view_mut((0, 0), (DIM, DIM)).copy_from(&a);
    f.view_mut((0, DIM), (DIM, DIM)).copy_from(&b);
    let mut cost = DMatrix::zeros(2 * DIM, 2 * DIM);
    cost.view_mut((0, 0), (DIM, DIM)).copy_from(&q);
    cost.view_mut((DIM, DIM), (DIM, DIM)).fill_with_identity();
    cost.view_mut((DIM, DIM), (DIM, DIM)).scale_mut(0.1);
    LocalModel {
        dyn_matrix: vec![f; horizon],
        dyn_offset: vec![DVector::zeros(DIM); horizon],
        dyn_cov: vec![DMatrix::identity(DIM, DIM) * 1e-4; horizon],
        cost_zz: vec![cost; horizon],
        cost_z: vec![DVector::zeros(2 * DIM); horizon],
        final_xx: q,
        final_x: DVector::zeros(DIM),
        x0_mean: DVector::zeros(DIM),
        x0_cov: DMatrix::zeros(DIM, DIM),
    }
}

fn backward_pass(horizon: usize, repeat: usize) {
    let model = lqr_model(horizon, 0);
    let prev = LinearGaussian::initial(horizon, DIM, &DVector::zeros(DIM), 1.0).expect("initial controller");
    let per_step = |us: f64| us / horizon as f64;
    let whole = median_us(repeat, || drop(black_box(backward(&model, &prev, 1.0))));
    let kl_terms = KlTerms::of(&prev);
    let terms = median_us(repeat, || drop(black_box(KlTerms::of(&prev))));
    let with_terms = median_us(repeat, || drop(black_box(backward_with(&model, &kl_terms, 1.0))));
    println!(
        "backward pass, n = m = {DIM}, T = {horizon}, µs per step: backward {:.3}, KlTerms::of {:.3}, backward_with {:.3}",
        per_step(whole),
        per_step(terms),
        per_step(with_terms)
    );
}

fn line_search(horizon: usize, repeat: usize) {
    let inputs = make_inputs(horizon, 2000 + horizon as u64);
    // The method's defaults ("state" model, line search), at this horizon and batch size.
    let config = Config { horizon, ..Config::new(inputs.x0.clone(), CostModel::State).with_n_samples(N) };
    let learner = Learner::new(config).expect("learner");
    let batch = inputs.batch();
    for epsilon in [1e4, 10.0] {
        let mut json: serde_json::Value = serde_json::from_str(&learner.to_json()).expect("state");
        json["epsilon"] = epsilon.into();
        let start = Learner::from_json(&json.to_string()).expect("state");
        let us = median_us(repeat, || {
            let mut l = start.clone();
            drop(black_box(l.tell(&batch, None)));
        });
        let mut l = start.clone();
        let update = l.tell(&batch, None).expect("tell");
        println!(
            "line search, N = {N}, n = m = {DIM}, T = {horizon}, epsilon {epsilon}: {} candidates, tell {us:.1} µs",
            update.candidate_epsilons.len()
        );
    }
}

fn main() {
    let mut args = std::env::args().skip(1);
    let mut what = "all".to_string();
    let mut repeat = 21;
    let mut horizon = None;
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--repeat" => repeat = args.next().and_then(|v| v.parse().ok()).expect("--repeat R"),
            "--horizon" => horizon = Some(args.next().and_then(|v| v.parse().ok()).expect("--horizon T")),
            other => what = other.to_string(),
        }
    }
    match what.as_str() {
        "update" => update(horizon.unwrap_or(10), repeat),
        "backward" => backward_pass(horizon.unwrap_or(1000), repeat),
        "line-search" => line_search(horizon.unwrap_or(3), repeat),
        "all" => {
            for t in [1, 10, 100] {
                update(t, repeat);
            }
            backward_pass(horizon.unwrap_or(1000), repeat);
            line_search(3, repeat);
        }
        other => panic!("unknown workload {other}: update, backward, line-search or all"),
    }
}
