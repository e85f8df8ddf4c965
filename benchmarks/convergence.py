"""Rollouts and iterations to the tolerance on the bundled iiwa, over many seeds.

What is measured: for each situation (the paper's S and R), mode (kinematic, physics) and cost
model ("state": the paper's scalar-cost fit, "task": the task-space model), ``--seeds`` runs of
``ilqg_rs.learn`` with the recommended ``Learner`` settings and the paper's parameters
(cov_ini = 1, v = 0.1, alpha = 1e-7, epsilon = 1e4; N and T as recommended per cost model),
at most 16 iterations. Every rollout counts: the batches and each noise-free evaluation.
Prints a Markdown table: successes, median and worst iterations and rollouts among the
successful runs, the median final distance, and the wall time.

Usage: ``python benchmarks/convergence.py [--seeds 20] [--modes kinematic physics]
[--cost-models state task] [--tolerance 0.1]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning


def run(situation: str, mode: str, cost_model: str, seed: int, tolerance: float, **options):
    env = IiwaPositioning.situation(situation, mode=mode)
    if cost_model == "task":
        options["targets"] = env.target_points
    learner = ilqg_rs.Learner(env.x0, cost_model=cost_model, seed=seed, **options)
    return ilqg_rs.learn(env, learner, tolerance=tolerance, progress=False)


def median_worst(values) -> str:
    """``median (worst)`` of a list of counts, ``-`` when empty."""
    return f"{np.median(values):g} ({max(values)})" if values else "-"


def table(situations, modes, cost_models, seeds, tolerance, **options) -> str:
    lines = [
        f"Tolerance {tolerance} mm, {seeds} seeds, at most 16 iterations.",
        "",
        "| situation | mode | cost model | reached | iterations median (worst) | rollouts median (worst) "
        "| final distance median mm | wall s |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for cost_model in cost_models:
        for mode in modes:
            for situation in situations:
                start = time.perf_counter()
                histories = [run(situation, mode, cost_model, s, tolerance, **options) for s in range(seeds)]
                wall = time.perf_counter() - start
                ok = [h for h in histories if h.converged]
                its = [h.iterations for h in ok]
                ros = [h.rollouts for h in ok]
                final = np.median([h.final_distance for h in histories])
                lines.append(
                    f"| {situation} | {mode} | {cost_model} | {len(ok)}/{seeds} | {median_worst(its)} "
                    f"| {median_worst(ros)} | {final:.3g} | {wall:.1f} |"
                )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--situations", nargs="+", default=["S", "R"])
    parser.add_argument("--modes", nargs="+", default=["kinematic", "physics"])
    parser.add_argument("--cost-models", nargs="+", default=["state", "task"])
    parser.add_argument("--tolerance", type=float, default=0.1)
    parser.add_argument("--step-rule", default="line_search")
    args = parser.parse_args()
    print(table(args.situations, args.modes, args.cost_models, args.seeds, args.tolerance, step_rule=args.step_rule))


if __name__ == "__main__":
    main()
