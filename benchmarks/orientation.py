"""The full pose: three tool points brought to their targets (position and orientation).

What is measured: the kinematic (or physics) iiwa of situations S and R with three tool points
in the flange frame: the TCP and the TCP moved 100 mm along the flange's x and y axes. Their
targets are the same points at a reference pose: for R the paper's learned command
(144.266, 25.351, 2.328, -56.812, 5.385, 24.984, 4.754) degrees; for S a pose that puts the bare
flange on the S target (found by the position task). The task model (recommended ``Learner``
settings, ``targets`` the three target points) learns from the situation's start, at most
``--max-iterations``; the distance is the mean over the three points, tolerance 0.1 mm.

Printed: runs within the tolerance, median (worst) iterations and rollouts of those runs, and the
median final distance of all runs.

``--no-secant`` turns the task model's secant steps off.

Usage: ``python benchmarks/orientation.py [--seeds 20] [--mode kinematic] [--reuse R]
[--no-secant] [--n-samples N] [--max-iterations 16]``
"""

from __future__ import annotations

import argparse

import numpy as np

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning

TOLERANCE = 0.1
#: Degrees: the paper's command for R; for S, the position task's answer to the S target.
REFERENCE_POSES = {
    "R": np.array([144.266, 25.351, 2.328, -56.812, 5.385, 24.984, 4.754]),
    "S": np.array([16.661, 72.511, 100.388, -63.899, 65.038, -97.891, 37.724]),
}


def environment(situation: str, mode: str) -> IiwaPositioning:
    plain = IiwaPositioning.situation(situation, mode=mode, n_threads=1)
    tcp = plain.tcp_offset
    points = tcp + np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 100.0, 0.0]])
    aligned = IiwaPositioning.situation(situation, mode=mode, tool_points=points, target_points=np.zeros((3, 3)))
    goals = aligned.tool_points(REFERENCE_POSES[situation])
    plain.close()
    aligned.close()
    return IiwaPositioning.situation(situation, mode=mode, n_threads=1, tool_points=points, target_points=goals)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--mode", default="kinematic", choices=["kinematic", "physics"])
    parser.add_argument("--reuse", type=float, default=None, help="sample-reuse strength (0: off)")
    parser.add_argument("--no-secant", action="store_true", help="no secant steps")
    parser.add_argument("--n-samples", type=int, default=None, help="batch size (default: the learner's)")
    parser.add_argument("--max-iterations", type=int, default=16)
    args = parser.parse_args()
    print(f"{args.mode}, tolerance {TOLERANCE} mm (mean of 3 points), at most {args.max_iterations} iterations\n")
    print("| situation | reached | iterations | rollouts | final distance median mm |")
    print("|---|---:|---:|---:|---:|")
    for situation in ("S", "R"):
        env = environment(situation, args.mode)
        histories = []
        for seed in range(args.seeds):
            learner = ilqg_rs.Learner(
                env.x0,
                cost_model="task",
                targets=env.target_points,
                seed=seed,
                reuse=args.reuse,
                secant=False if args.no_secant else None,
                n_samples=args.n_samples,
            )
            histories.append(
                ilqg_rs.learn(env, learner, tolerance=TOLERANCE, max_iterations=args.max_iterations, progress=False)
            )
        env.close()
        ok = [h for h in histories if h.converged]
        its = [h.iterations for h in ok]
        ros = [h.rollouts for h in ok]
        cells = f"{np.median(its):g} ({max(its)}) | {np.median(ros):g} ({max(ros)})" if ok else "- | -"
        final = np.median([h.final_distance for h in histories])
        print(f"| {situation} | {len(ok)}/{args.seeds} | {cells} | {final:.3g} |", flush=True)


if __name__ == "__main__":
    main()
