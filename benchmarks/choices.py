"""What each design choice is worth: the recommended settings against one change at a time.

What is measured: kinematic iiwa, situations S and R, ``--seeds`` seeds each, the paper's
parameters (cov_ini = 1, v = 0.1, alpha = 1e-7, epsilon = 1e4), tolerance 0.1 mm, at most 16
iterations. For the scalar-cost model ("state") and the task-space model ("task"), the
recommended Learner, then variants that change one setting. Prints a Markdown table:
successes, median (worst) iterations and rollouts of the successful runs.

A run stopped by an error of the step (``EtaSearchError``, ``NotPositiveDefinite``) counts as not
reached.

Usage: ``python benchmarks/choices.py [--seeds 20] [--cost-models state task] [--only NAME]``
"""

from __future__ import annotations

import argparse

import numpy as np

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning

STATE_VARIANTS = {
    "recommended (T = 3, line search scored by c_T, eps x 1, 1/4, 1/16, 1/64, PSD)": {},
    "T = 1": {"horizon": 1},
    "T = 2": {"horizon": 2},
    "score = sum of c_t": {"score": "total"},
    "eps x 1, 1/4, 1/16 (no eps/64)": {"line_search_factors": [1, 0.25, 0.0625]},
    "no PSD projection": {"psd": False},
    "step rule 'paper'": {"step_rule": "paper"},
    "step rule 'gps'": {"step_rule": "gps"},
    "cost model 'state_action'": {"cost_model": "state_action"},
    "sample reuse (strength 1, width 3°)": {"reuse": 1.0},
}
TASK_VARIANTS = {
    "recommended (T = 1, N = 8, eps x 1, 1/4, growth 8, reset at 100 mm, limits, reuse 1 at 3°, secant steps)": {},
    "no secant steps": {"secant": False},
    "no secant steps, no sample reuse": {"secant": False, "reuse": 0.0},
    "no sample reuse": {"reuse": 0.0},
    "sample reuse, width 1°": {"reuse_width": 1.0},
    "sample reuse, width 10°": {"reuse_width": 10.0},
    "sample reuse, strength 2": {"reuse": 2.0},
    "N = 9": {"n_samples": 9},
    "N = 10": {"n_samples": 10},
    "N = 20": {"n_samples": 20},
    "eps x 1, 1/4, 1/16": {"line_search_factors": [1, 0.25, 0.0625]},
    "growth 4": {"line_search_grow": 4.0},
    "exploration reset at 10 mm": {"exploration_distance": 10.0},
    "no exploration reset": {"exploration_distance": 0.0},
    "no joint limits": {"bounds_from_env": False},
    "T = 2": {"horizon": 2},
}


def measure(cost_model: str, options: dict, seeds: int) -> list[str]:
    options = dict(options)
    bounds_from_env = options.pop("bounds_from_env", True)
    cost_model = options.pop("cost_model", cost_model)
    cells = []
    for situation in ("S", "R"):
        env = IiwaPositioning.situation(situation)
        if cost_model == "task":
            options["targets"] = env.target_points
        results = []
        errors = 0
        for seed in range(seeds):
            learner = ilqg_rs.Learner(env.x0, cost_model=cost_model, seed=seed, **options)
            try:
                results.append(ilqg_rs.learn(env, learner, progress=False, bounds_from_env=bounds_from_env))
            except (ilqg_rs.EtaSearchError, ilqg_rs.NotPositiveDefinite):
                errors += 1  # the step could not be solved: a failed run
        ok = [h for h in results if h.converged]
        failed = f" ({errors} stopped by an error)" if errors else ""
        its = [h.iterations for h in ok]
        ros = [h.rollouts for h in ok]
        if ok:
            cells.append(
                f"{len(ok)}/{seeds}{failed} | {np.median(its):g} ({max(its)}) | {np.median(ros):g} ({max(ros)})"
            )
        else:
            cells.append(f"0/{seeds}{failed} | - | -")
    return cells


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--cost-models", nargs="+", default=["state", "task"], choices=["state", "task"])
    parser.add_argument("--only", default="", help="only the variants whose name contains this")
    args = parser.parse_args()
    print("| model | variant | S reached | S iterations | S rollouts | R reached | R iterations | R rollouts |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for cost_model, variants in (("state", STATE_VARIANTS), ("task", TASK_VARIANTS)):
        if cost_model not in args.cost_models:
            continue
        for name, options in variants.items():
            if args.only not in name:
                continue
            s_cell, r_cell = measure(cost_model, options, args.seeds)
            print(f"| {cost_model} | {name} | {s_cell} | {r_cell} |", flush=True)


if __name__ == "__main__":
    main()
