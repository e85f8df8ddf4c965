"""Rollouts to the tolerance: the learner against model-free baselines, measured here.

What is measured, on the bundled kinematic iiwa, situations S and R (``ilqg_rs.baselines``):

* ``ilqg_rs`` with the task model (``Learner`` defaults), one run per seed, every rollout
  counted (batches and noise-free evaluations);
* finite-difference Gauss-Newton on the measured tool position (8 rollouts per iteration) and
  Broyden Gauss-Newton (one rollout per iteration after a first finite-difference Jacobian),
  both capped at ``--max-step`` degrees per joint; deterministic, one run each;
* CMA-ES (the ``cma`` package, ``pip install cma``) on the measured distance as a
  function of the joints, from the start pose with ``--sigma0`` degrees, one run per seed, at
  its default population and at population 40.

Prints a Markdown table (median and worst rollouts to 0.1 and 0.01 mm, and how many runs got
there within the budget) and draws the distance against rollouts (median over seeds, the band
from best to worst) to ``--figure``.

Usage: ``python benchmarks/baselines.py [--seeds 20] [--figure baselines.png] [--no-cma]``
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

import ilqg_rs
from ilqg_rs import baselines
from ilqg_rs.envs import IiwaPositioning
from ilqg_rs.plot import distance_vs_rollouts

TOLERANCES = (0.1, 0.01)


def learner_runs(situation: str, seeds: int) -> list[baselines.Curve]:
    curves = []
    for seed in range(seeds):
        env = IiwaPositioning.situation(situation)
        learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed)
        history = ilqg_rs.learn(env, learner, tolerance=min(TOLERANCES), progress=False)
        curves.append(baselines.curve_of_history(history, "ilqg_rs, task model"))
    return curves


def cell(curves: list[baselines.Curve], tolerance: float) -> str:
    reached = [c.rollouts_to(tolerance) for c in curves]
    counts = [r for r in reached if r is not None]
    if not counts:
        return f"0/{len(curves)}"
    if len(curves) == 1:
        return str(counts[0])
    return f"{np.median(counts):g} ({max(counts)}), {len(counts)}/{len(curves)}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="runs of the learner and of CMA-ES per situation")
    parser.add_argument("--h", type=float, default=0.01, help="finite-difference step, degrees")
    parser.add_argument("--damping", type=float, default=1e-3, help="Levenberg-Marquardt damping, mm^2")
    parser.add_argument("--max-step", type=float, default=30.0, help="degrees per joint per Gauss-Newton step")
    parser.add_argument("--sigma0", type=float, default=10.0, help="CMA-ES initial step size, degrees")
    parser.add_argument("--max-rollouts", type=int, default=5000, help="budget of each baseline run")
    parser.add_argument("--figure", default="baselines.png", help="PNG of distance against rollouts")
    parser.add_argument("--no-cma", action="store_true", help="leave CMA-ES out")
    args = parser.parse_args()
    gauss_newton = dict(h=args.h, damping=args.damping, max_step=args.max_step, max_rollouts=args.max_rollouts)
    print("| situation | method | runs | rollouts to 0.1 mm | rollouts to 0.01 mm |")
    print("|---|---|---:|---:|---:|")
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), constrained_layout=True)
    for ax, situation in zip(axes, ("S", "R"), strict=True):
        env = IiwaPositioning.situation(situation)
        methods = {
            "ilqg_rs, task model": learner_runs(situation, args.seeds),
            "finite-difference Gauss-Newton": [baselines.gauss_newton(env, **gauss_newton)],
            "Broyden Gauss-Newton": [baselines.gauss_newton(env, jacobian="broyden", **gauss_newton)],
        }
        if not args.no_cma:
            for popsize in (None, 40):
                runs = [
                    baselines.cma_es(
                        env, seed=seed, sigma0=args.sigma0, popsize=popsize, max_rollouts=args.max_rollouts
                    )
                    for seed in range(args.seeds)
                ]
                methods[runs[0].label] = runs
        for name, curves in methods.items():
            cells = " | ".join(cell(curves, tol) for tol in TOLERANCES)
            print(f"| {situation} | {name} | {len(curves)} | {cells} |", flush=True)
        distance_vs_rollouts(methods, ax=ax, tolerance=0.1)
        ax.set_xscale("symlog", linthresh=100)
        ax.set_title(f"situation {situation}, kinematic")
    fig.savefig(args.figure, dpi=120)
    print(f"figure written to {args.figure}")


if __name__ == "__main__":
    main()
