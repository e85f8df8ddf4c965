"""The results page's figures, written to ``docs/images/`` as SVG.

* ``distance-vs-rollouts.svg``: the bundled kinematic iiwa, situations S and R, 20 seeds: the
  task model's noise-free distance against every rollout spent (median, and the band over the
  seeds), beside damped Gauss-Newton with finite-difference and with Broyden Jacobians
  (``ilqg_rs.baselines``; deterministic, one run each), to 0.1 mm.
* ``table-i.svg``: the paper's grid (81 settings, 3 seeds, kinematic), the share of seeds that
  reach 0.1 mm per setting, situation R, in the layout of the paper's Table I.

Usage: ``python benchmarks/figures.py [--seeds 20] [--out docs/images]``.
"""

from __future__ import annotations

import os

# The matrices are small: BLAS threads would only spin and steal the other cores.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

import ilqg_rs
from ilqg_rs import baselines, plot, study
from ilqg_rs.envs import IiwaPositioning


def distance_vs_rollouts(seeds: int, out: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, situation in zip(axes, ("S", "R"), strict=True):
        runs: dict[str, list] = {"ilqg_rs, task model": []}
        for seed in range(seeds):
            env = IiwaPositioning.situation(situation)
            learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed)
            runs["ilqg_rs, task model"].append(ilqg_rs.learn(env, learner, progress=False))
        for jacobian in ("finite-difference", "broyden"):
            runs[f"Gauss-Newton, {jacobian}"] = [
                baselines.gauss_newton(IiwaPositioning.situation(situation), jacobian=jacobian, tolerance=0.1)
            ]
        plot.distance_vs_rollouts(runs, ax=ax, max_rollouts=120)
        ax.set_title(f"situation {situation}, kinematic, {seeds} seeds")
    fig.tight_layout()
    fig.savefig(out / "distance-vs-rollouts.svg")
    plt.close(fig)


def table_i(out: Path) -> None:
    frame = study.run(study.PAPER_GRID, seeds=3, situations=("R",), progress=False)
    axes = plot.success_heatmap(frame, situation="R")
    fig = axes[0].figure
    fig.set_size_inches(10, 3.4)
    fig.savefig(out / "table-i.svg", bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "images")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    distance_vs_rollouts(args.seeds, args.out)
    table_i(args.out)
    print(f"figures written to {args.out}")


if __name__ == "__main__":
    main()
