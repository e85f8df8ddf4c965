"""Learning under real-world measurement noise, judged by the truth.

What is measured: for each noise level ("exact": no measurement model; "arm-like":
``MeasurementNoise.arm_like()``, tool points 0.02 mm per coordinate, encoders 0.001°,
repeatability 0.001° per joint per move, start scatter 0.005°), situation (S, R), mode
(kinematic, physics) and cost model ("task", "state"), ``--seeds`` runs of ``ilqg_rs.learn``
with the recommended ``Learner`` settings and the paper's parameters, at most 16 iterations,
tolerance 0.1 mm. The learner sees only measurements; each run is then judged by the truth:
the **true** final distance is that of the final controller's mean command, rolled out
noise-free on the same environment without its measurement model (the same simulation, exact).

Printed per line: runs truly within the tolerance, runs that reported success, false reports
(success reported, true distance above the tolerance), median and worst rollouts of the runs
that reported success (confirmation rollouts included) and of all runs, the median true final
distance, the median confirmation rollouts per run, and the wall time.

``--confirm`` sets how ``learn`` confirms a success: ``auto`` (the default of ``learn``: from one
measurement when the environment declares exact measurements, else by repeated rollouts),
``always`` (repeated rollouts even on the exact simulation: what an environment that declares
nothing pays), ``never`` (one measurement decides: the rule before confirmation existed).
``--reuse`` sets the learner's sample-reuse strength (0: off; default: the learner's);
``--n-samples`` its batch size (default: the learner's recommendation for the measurements);
``--no-secant`` turns the task model's secant steps off.

Usage: ``python benchmarks/noise.py [--seeds 20] [--levels exact arm-like] [--modes kinematic
physics] [--cost-models task state] [--situations S R] [--confirm auto] [--reuse R] [--n-samples N]
[--no-secant] [--workers 2]``
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import time

import numpy as np

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning, MeasurementNoise

LEVELS = {"exact": None, "arm-like": MeasurementNoise.arm_like()}
TOLERANCE = 0.1


CONFIRM = {"auto": None, "always": True, "never": False}


def run(
    level: str,
    situation: str,
    mode: str,
    cost_model: str,
    seed: int,
    confirm: str,
    reuse: float | None,
    n_samples: int | None = None,
    secant: bool | None = None,
) -> dict:
    """One run; the learner sees the noisy environment, the verdict uses the exact one."""
    noisy = IiwaPositioning.situation(situation, mode=mode, noise=LEVELS[level], noise_seed=1000 + seed, n_threads=1)
    exact = IiwaPositioning.situation(situation, mode=mode, n_threads=1)
    try:
        options = {"targets": noisy.target_points} if cost_model == "task" else {}
        options["reuse"] = reuse
        options["n_samples"] = n_samples
        if cost_model == "task":
            options["secant"] = secant
        learner = ilqg_rs.Learner(noisy.x0, cost_model=cost_model, seed=seed, **options)
        history = ilqg_rs.learn(noisy, learner, tolerance=TOLERANCE, progress=False, confirm=CONFIRM[confirm])
        zeros = np.zeros((1, learner.horizon, learner.action_dim))
        true_distance = float(exact.rollouts(learner.controller, zeros).true_distances[0, -1])
    finally:
        noisy.close()
        exact.close()
    return {
        "reported": history.converged,
        "true": true_distance,
        "rollouts": history.rollouts,
        "confirmations": sum(row["confirmations"] for row in history.rows),
    }


def median_worst(values) -> str:
    return f"{np.median(values):g} ({max(values)})" if values else "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--levels", nargs="+", default=list(LEVELS), choices=list(LEVELS))
    parser.add_argument("--situations", nargs="+", default=["S", "R"])
    parser.add_argument("--modes", nargs="+", default=["kinematic", "physics"])
    parser.add_argument("--cost-models", nargs="+", default=["task", "state"])
    parser.add_argument("--confirm", default="auto", choices=list(CONFIRM))
    parser.add_argument("--reuse", type=float, default=None, help="sample-reuse strength (0: off)")
    parser.add_argument("--n-samples", type=int, default=None, help="batch size (default: the learner's)")
    parser.add_argument("--no-secant", action="store_true", help="no secant steps (task model)")
    parser.add_argument("--workers", type=int, default=2, help="processes running seeds in parallel")
    args = parser.parse_args()
    print(
        f"Tolerance {TOLERANCE} mm, {args.seeds} seeds, at most 16 iterations, confirm={args.confirm}, "
        f"reuse={'default' if args.reuse is None else args.reuse}, "
        f"n_samples={'default' if args.n_samples is None else args.n_samples}"
        f"{', no secant steps' if args.no_secant else ''}; "
        "verdicts on the true distance.\n"
    )
    print(
        "| noise | situation | mode | cost model | truly within | reported | false reports "
        "| rollouts (reported) median (worst) | rollouts (all) median (worst) | true final mm median "
        "| confirmations median | wall s |"
    )
    print("|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    secant = False if args.no_secant else None
    with cf.ProcessPoolExecutor(args.workers) as pool:
        for level in args.levels:
            for cost_model in args.cost_models:
                for mode in args.modes:
                    for situation in args.situations:
                        start = time.perf_counter()
                        jobs = [
                            (level, situation, mode, cost_model, s, args.confirm, args.reuse, args.n_samples, secant)
                            for s in range(args.seeds)
                        ]
                        results = list(pool.map(run, *zip(*jobs, strict=True)))
                        wall = time.perf_counter() - start
                        truly = sum(r["true"] < TOLERANCE for r in results)
                        reported = [r for r in results if r["reported"]]
                        false = sum(r["true"] >= TOLERANCE for r in reported)
                        print(
                            f"| {level} | {situation} | {mode} | {cost_model} | {truly}/{args.seeds} "
                            f"| {len(reported)}/{args.seeds} | {false} "
                            f"| {median_worst([r['rollouts'] for r in reported])} "
                            f"| {median_worst([r['rollouts'] for r in results])} "
                            f"| {np.median([r['true'] for r in results]):.3g} "
                            f"| {np.median([r['confirmations'] for r in results]):g} | {wall:.0f} |",
                            flush=True,
                        )


if __name__ == "__main__":
    main()
