"""Time the LQR backward pass per time step: ilqg_rs vs crocoddyl's DDP vs the NumPy reference.

What is measured: one backward (Riccati) sweep over T = 1000 steps at n = m = 7, reported as
microseconds per step, on the same time-invariant LQR problem
``x' = A x + B u``, stage cost ``1/2 x'Q x + 1/2 u'R u``, final cost ``1/2 x'Q x``:

* ``ilqg_rs.backward(model, prev, eta)`` -- the Rust core, one Python call (array
  conversion included); its surrogate adds the old controller's ``-log p_old(u | x)``
  (here ``K_old = 0``, ``k_old = 0``, ``cov_old = I``) and returns K, k and cov = Q_uu^-1;
* ``crocoddyl.SolverDDP.backwardPass()`` on a ``ShootingProblem`` of T
  ``crocoddyl.ActionModelLQR(A, B, Q, R + I, N=0, f=0, q=0, r=0)`` nodes (``R + I`` is the
  surrogate's action curvature ``R / eta + cov_old^-1`` at eta = 1, so both solve the same
  LQR and the script checks that their gains agree), after one ``calcDiff``: only the
  backward pass is timed (crocoddyl adds its own regularisation and gap terms);
* ``ilqg_rs.reference.backward`` -- the NumPy reference, one call.

Each timing is the median over ``--repeat`` runs (timeit-style batches, warm-up first).
Inputs are seeded. crocoddyl is optional (``pip install crocoddyl``); without it its row
says so.

Usage: ``python benchmarks/backward.py [--repeat 15] [--seed 0] [--horizon 1000]``
"""

import os

# The matrices are small: BLAS threads would only spin and steal the other core.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


import argparse

import numpy as np

import ilqg_rs
from ilqg_rs import reference as ref
from timing import median_seconds

n, m = 7, 7


def make_lqr(seed):
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.05 * rng.standard_normal((n, n))
    A *= 0.99 / np.max(np.abs(np.linalg.eigvals(A)))  # stable: the rollout stays bounded
    B = 0.3 * rng.standard_normal((n, m))
    G = rng.standard_normal((n, n))
    Q = G @ G.T / n + 0.1 * np.eye(n)
    R = 0.1 * np.eye(m)
    return A, B, Q, R


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15, help="timed repetitions (median)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--horizon", type=int, default=1000)
    args = ap.parse_args()
    T = args.horizon

    A, B, Q, R = make_lqr(args.seed)
    d = n + m
    cost_zz = np.zeros((d, d))
    cost_zz[:n, :n] = Q
    cost_zz[n:, n:] = R
    arrays = dict(
        F=np.tile(np.hstack([A, B]), (T, 1, 1)),
        f=np.zeros((T, n)),
        dyn_cov=np.tile(1e-4 * np.eye(n), (T, 1, 1)),
        cost_zz=np.tile(cost_zz, (T, 1, 1)),
        cost_z=np.zeros((T, d)),
        final_xx=Q.copy(),
        final_x=np.zeros(n),
        x0_mean=np.zeros(n),
        x0_cov=np.zeros((n, n)),
    )
    order = ["F", "f", "dyn_cov", "cost_zz", "cost_z", "final_xx", "final_x", "x0_mean", "x0_cov"]
    prev_arrays = (np.zeros((T, m, n)), np.zeros((T, m)), np.tile(np.eye(m), (T, 1, 1)))
    eta = 1.0

    model_rs = ilqg_rs.LocalModel(*(arrays[k] for k in order))
    prev_rs = ilqg_rs.LinearGaussian(*prev_arrays)
    model_np = ref.RefLocalModel(**arrays)
    prev_np = ref.RefLinearGaussian(*prev_arrays)

    # same work: the two implementations of the same surrogate agree
    out_rs = ilqg_rs.backward(model_rs, prev_rs, eta)
    out_np = ref.backward(model_np, prev_np, eta)
    scale = np.max(np.abs(out_np.K))
    assert np.allclose(out_rs.K, out_np.K, rtol=1e-8, atol=1e-8 * scale)

    rows = []
    t = median_seconds(lambda: ilqg_rs.backward(model_rs, prev_rs, eta), args.repeat)
    rows.append(("ilqg_rs.backward (Rust)", t / T * 1e6, "K, k, cov = Q_uu^-1; KL-surrogate terms"))

    try:
        import crocoddyl
    except ImportError:
        rows.append(("crocoddyl SolverDDP.backwardPass", float("nan"), "crocoddyl not installed"))
    else:
        # the surrogate is an LQR with action curvature R / eta + cov_old^-1 = R + I
        lqr = (A, B, Q / eta, R / eta + np.eye(m), np.zeros((n, m)), np.zeros(n), np.zeros(n), np.zeros(m))
        running = [crocoddyl.ActionModelLQR(*lqr) for _ in range(T)]
        terminal = crocoddyl.ActionModelLQR(*lqr)
        x0 = np.random.default_rng(args.seed + 1).standard_normal(n)
        problem = crocoddyl.ShootingProblem(x0, running, terminal)
        solver = crocoddyl.SolverDDP(problem)
        us = [np.zeros(m) for _ in range(T)]
        xs = problem.rollout(us)
        solver.setCandidate(xs, us, True)
        solver.calcDiff()
        solver.backwardPass()
        # same problem, same gains (crocoddyl's feedback is u = us - k - K (x - xs))
        K_croc = -np.array(solver.K)
        assert np.allclose(K_croc, out_rs.K, rtol=1e-6, atol=1e-8 * scale), np.max(np.abs(K_croc - out_rs.K))
        t = median_seconds(solver.backwardPass, args.repeat)
        rows.append(
            (
                f"crocoddyl {crocoddyl.__version__} SolverDDP.backwardPass",
                t / T * 1e6,
                "K, k, Vxx, Vx; Quu by LLT, regularised",
            )
        )

    t = median_seconds(lambda: ref.backward(model_np, prev_np, eta), args.repeat)
    rows.append(("ilqg_rs.reference.backward (NumPy)", t / T * 1e6, "same math as the Rust core"))

    print(f"Backward pass, n = m = {n}, T = {T}, median of {args.repeat}\n")
    print("| implementation | µs per step | computes |")
    print("|---|---:|---|")
    for name, us_per_step, note in rows:
        print(f"| {name} | {us_per_step:.2f} | {note} |")


if __name__ == "__main__":
    main()
