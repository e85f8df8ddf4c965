"""Time one learner update: Rust core vs the NumPy reference, same inputs, same math.

What is measured: one "paper" update at N = 40 samples, n = m = 7, T in {1, 10, 100}:
``fit(states, actions, costs)`` (per-step dynamics regression and quadratic "state" cost
regression) followed by one ``solve_eta(model, prev, epsilon)`` (PD-boundary search and the
bracketing eta search, each step a full backward pass and a KL forward pass) from the
controller ``prev`` that sampled the batch. Rust: ``ilqg_rs.fit`` + ``ilqg_rs.solve_eta``
(array conversion included, as a user pays it); NumPy: ``ilqg_rs.reference.fit`` +
``ilqg_rs.reference.solve_eta``.

The problem is kinematic-like: ``x_{t+1} = u_t + w`` (w ~ N(0, 0.01^2 I)), the first
controller "no move" (``K = 0``, ``k = x0``, ``cov = I``), the cost a squared task-space
distance ``|J (x - x*)|^2`` (J a fixed 3 x 7 matrix) plus small measurement noise. Inputs
are seeded. Each timing is the median over ``--repeat`` runs of a batch sized timeit-style
(``Timer.autorange``), after a warm-up. The script checks that both sides return the same
eta (rtol 1e-6) so that the comparison is of the same work.

Usage: ``python benchmarks/update.py [--repeat 15] [--seed 0] [--epsilon 10]``
"""

import os

# The matrices are small: BLAS threads would only spin and steal the other core.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


import argparse

import numpy as np

import ilqg_rs
from ilqg_rs import reference as ref
from timing import median_seconds

N, n, m = 40, 7, 7
HORIZONS = (1, 10, 100)


def make_inputs(T, seed):
    """Seeded batch: states (N,T+1,n), actions (N,T,m), costs (N,T+1), prev controller."""
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-30.0, 30.0, n)  # "degrees"
    x_target = x0 + rng.uniform(-10.0, 10.0, n)
    J = rng.standard_normal((3, n)) * 10.0
    K = np.zeros((T, m, n))
    k = np.tile(x0, (T, 1))
    cov = np.tile(np.eye(m), (T, 1, 1))
    X = np.zeros((N, T + 1, n))
    U = np.zeros((N, T, m))
    X[:, 0] = x0
    for t in range(T):
        U[:, t] = k[t] + rng.standard_normal((N, m))  # K = 0, chol(I) = I
        X[:, t + 1] = U[:, t] + 0.01 * rng.standard_normal((N, n))
    d = (X - x_target) @ J.T
    costs = np.sum(d * d, axis=2) + 1e-3 * rng.standard_normal((N, T + 1))
    return X, U, costs, (K, k, cov)


def time_update(T, seed, epsilon, repeat):
    """(T, Rust ms, NumPy ms, NumPy / Rust, eta, KL) of one update at horizon T; both sides
    must reach the same eta and KL."""
    X, U, costs, (K, k, cov) = make_inputs(T, seed)
    prev_rs = ilqg_rs.LinearGaussian(K, k, cov)
    prev_np = ref.RefLinearGaussian(K, k, cov)

    def rust_update():
        model = ilqg_rs.fit(X, U, costs)
        return ilqg_rs.solve_eta(model, prev_rs, epsilon)

    def numpy_update():
        model = ref.fit(X, U, costs)
        return ref.solve_eta(model, prev_np, epsilon)

    _, eta_rs, kl_rs = rust_update()
    _, eta_np, kl_np = numpy_update()
    assert np.isclose(eta_rs, eta_np, rtol=1e-6, atol=0), (T, eta_rs, eta_np)
    assert np.isclose(kl_rs, kl_np, rtol=1e-6, atol=1e-12), (T, kl_rs, kl_np)

    t_rs = median_seconds(rust_update, repeat)
    t_np = median_seconds(numpy_update, repeat)
    return T, t_rs * 1e3, t_np * 1e3, t_np / t_rs, eta_rs, kl_rs


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15, help="timed repetitions (median)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epsilon", type=float, default=10.0, help="KL bound of the update")
    args = ap.parse_args()

    rows = [time_update(T, args.seed + T, args.epsilon, args.repeat) for T in HORIZONS]

    print(f"One update (fit + solve_eta), N = {N}, n = m = {n}, epsilon = {args.epsilon:g}, median of {args.repeat}\n")
    print("| T | Rust ms | NumPy ms | ratio (NumPy / Rust) | eta | KL |")
    print("|---:|---:|---:|---:|---:|---:|")
    for T, a, b, r, eta, kl in rows:
        print(f"| {T} | {a:.3f} | {b:.3f} | {r:.1f} | {eta:.4g} | {kl:.4g} |")


if __name__ == "__main__":
    main()
