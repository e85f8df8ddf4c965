"""Rollouts to the tolerance of a model-free baseline: finite-difference Gauss-Newton.

What is measured: on the bundled kinematic iiwa, situations S and R, damped Gauss-Newton on
the *measured* tool position: each iteration measures the position at the current joints and at
7 joints displaced by ``h`` degrees one at a time (8 rollouts: the Jacobian by forward
differences), then steps ``dq = J'(J J' + lambda I)^-1 (target - p)``, capped at ``--max-step``
degrees per joint. Every measurement is one rollout (a move and a reading), counted until the
measured distance is below the tolerance. It needs no exploration noise model, no regression and
no KL bound, and it is deterministic: one run per situation. Compare with ``convergence.py``.

Usage: ``python benchmarks/baselines.py [--h 0.01] [--damping 1e-3] [--max-step 30]``
"""

from __future__ import annotations

import argparse

import numpy as np

from ilqg_rs.envs import IiwaPositioning


def gauss_newton(env, tolerances, h, damping, max_step, max_rollouts=2000):
    """Rollouts used to first reach each tolerance (mm), or None."""
    q = env.reset().copy()
    target = env.target_points[0]
    rollouts = 0
    reached: dict[float, int | None] = dict.fromkeys(tolerances)

    def measure(joints):
        nonlocal rollouts
        rollouts += 1
        return env.tool_points(env.step(joints))[0]

    p = measure(q)
    while rollouts < max_rollouts:
        distance = float(np.linalg.norm(p - target))
        for tol in tolerances:
            if reached[tol] is None and distance < tol:
                reached[tol] = rollouts
        if all(v is not None for v in reached.values()):
            break
        jacobian = np.column_stack([(measure(q + h * e) - p) / h for e in np.eye(len(q))])
        residual = target - p
        step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + damping * np.eye(3), residual)
        step *= min(1.0, max_step / np.max(np.abs(step)))
        q = np.clip(q + step, env.joint_limits[:, 0] + 1.0, env.joint_limits[:, 1] - 1.0)
        p = measure(q)
    return reached


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--h", type=float, default=0.01, help="finite-difference step, degrees")
    parser.add_argument("--damping", type=float, default=1e-3, help="Levenberg-Marquardt damping, mm^2")
    parser.add_argument("--max-step", type=float, default=30.0, help="degrees per joint per iteration")
    args = parser.parse_args()
    tolerances = (0.1, 0.01)
    print("| situation | method | rollouts to 0.1 mm | rollouts to 0.01 mm |")
    print("|---|---|---:|---:|")
    for situation in ("S", "R"):
        reached = gauss_newton(IiwaPositioning.situation(situation), tolerances, args.h, args.damping, args.max_step)
        cells = " | ".join("-" if reached[t] is None else str(reached[t]) for t in tolerances)
        print(f"| {situation} | finite-difference Gauss-Newton (h = {args.h:g} deg) | {cells} |")


if __name__ == "__main__":
    main()
