"""Rollouts to the tolerance of model-free baselines: Gauss-Newton on the measured tool point.

What is measured: on the bundled kinematic iiwa, situations S and R, damped Gauss-Newton on
the *measured* tool position, ``dq = J'(J J' + lambda I)^-1 (target - p)`` capped at
``--max-step`` degrees per joint, with the Jacobian ``J`` found two ways:

* **finite differences**: each iteration measures the position at the current joints and at 7
  joints displaced by ``h`` degrees one at a time (8 rollouts an iteration); deterministic, one
  run per situation;
* **Broyden**: the first Jacobian by finite differences along 7 random orthonormal directions
  (8 rollouts, seeded), then one rollout per step, each updating the Jacobian by Broyden's rank-one
  rule ``J += (dp - J dq) dq' / (dq' dq)``; ``--seeds`` runs per situation.

Every measurement is one rollout (a move and a reading), counted until the measured distance is
below the tolerance; ``--max-rollouts`` bounds a run. Compare with ``convergence.py`` (the same
counting for the learner).

Usage: ``python benchmarks/baselines.py [--seeds 20] [--h 0.01] [--damping 1e-3] [--max-step 30]``
"""

from __future__ import annotations

import argparse

import numpy as np

from ilqg_rs.envs import IiwaPositioning

TOLERANCES = (0.1, 0.01)


class Measured:
    """The tool position measured after moving to some joints; counts the rollouts."""

    def __init__(self, env: IiwaPositioning):
        self.env = env
        self.rollouts = 0

    def __call__(self, joints: np.ndarray) -> np.ndarray:
        self.rollouts += 1
        return self.env.tool_points(self.env.step(joints))[0]


def _step(jacobian, residual, damping, max_step):
    step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + damping * np.eye(len(residual)), residual)
    return step * min(1.0, max_step / np.max(np.abs(step)))


def gauss_newton(env, h, damping, max_step, broyden=False, seed=0, max_rollouts=2000):
    """Rollouts used to first reach each tolerance (mm), or None."""
    measure = Measured(env)
    target = env.target_points[0]
    low, high = env.joint_limits[:, 0] + 1.0, env.joint_limits[:, 1] - 1.0
    reached: dict[float, int | None] = dict.fromkeys(TOLERANCES)
    q = env.reset().copy()
    p = measure(q)
    n = len(q)
    directions = np.eye(n)
    if broyden:
        directions = np.linalg.qr(np.random.default_rng(seed).standard_normal((n, n)))[0]
    jacobian = None
    while measure.rollouts < max_rollouts:
        distance = float(np.linalg.norm(p - target))
        for tol in TOLERANCES:
            if reached[tol] is None and distance < tol:
                reached[tol] = measure.rollouts
        if all(v is not None for v in reached.values()):
            break
        if jacobian is None or not broyden:
            # J D = dP for the probe directions D (columns): J = dP D' (D orthonormal).
            probes = np.column_stack([(measure(q + h * d) - p) / h for d in directions.T])
            jacobian = probes @ directions.T
        q_next = np.clip(q + _step(jacobian, target - p, damping, max_step), low, high)
        p_next = measure(q_next)
        if broyden:
            dq, dp = q_next - q, p_next - p
            jacobian = jacobian + np.outer(dp - jacobian @ dq, dq) / max(dq @ dq, 1e-300)
        q, p = q_next, p_next
    return reached


def median_worst(counts) -> str:
    done = [c for c in counts if c is not None]
    return f"{len(done)}/{len(counts)}, {np.median(done):g} ({max(done)})" if done else f"0/{len(counts)}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="Broyden runs per situation")
    parser.add_argument("--h", type=float, default=0.01, help="finite-difference step, degrees")
    parser.add_argument("--damping", type=float, default=1e-3, help="Levenberg-Marquardt damping, mm^2")
    parser.add_argument("--max-step", type=float, default=30.0, help="degrees per joint per iteration")
    args = parser.parse_args()
    options = (args.h, args.damping, args.max_step)
    print("| situation | method | runs | to 0.1 mm: reached, median (worst) rollouts | to 0.01 mm |")
    print("|---|---|---:|---:|---:|")
    for situation in ("S", "R"):
        reached = gauss_newton(IiwaPositioning.situation(situation), *options)
        cells = " | ".join(median_worst([reached[t]]) for t in TOLERANCES)
        print(f"| {situation} | finite-difference Gauss-Newton (h = {args.h:g} deg) | 1 | {cells} |")
        runs = [
            gauss_newton(IiwaPositioning.situation(situation), *options, broyden=True, seed=s)
            for s in range(args.seeds)
        ]
        cells = " | ".join(median_worst([r[t] for r in runs]) for t in TOLERANCES)
        print(f"| {situation} | Broyden Gauss-Newton | {args.seeds} | {cells} |")


if __name__ == "__main__":
    main()
