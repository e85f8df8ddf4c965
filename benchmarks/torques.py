"""Learning through torques: Gymnasium's Reacher-v5 and the bundled iiwa in torque mode.

What is measured, for each case and each way of stepping (``open loop``: ``learn``'s default
where the action is not the next state, the LQR's commands along the model's mean path;
``feedback``: the LQR's time-varying gains kept): how many seeds reach 1 mm and 0.1 mm at the
end of the horizon (the truth: the learner's controller rolled out afresh, noise-free), the
rollouts of those that reach 0.1 mm (median and worst), and why the others stopped.

* ``Reacher-v5``: 2 torques in [-1, 1], T = 20 steps of 20 ms, the fingertip-to-target
  vector as the tool point; the seed picks the target (``reset(seed=...)``).
* ``iiwa S`` and ``iiwa R``: ``IiwaPositioning.situation(..., mode="torque")``, 7 torques
  within KUKA's maximum torques over the model's gravity compensation, T = 20 steps of 50 ms.

The task cost model with the line search, 16 iterations at most, default settings otherwise.

Usage: ``python benchmarks/torques.py [--seeds 20] [--cases Reacher-v5 "iiwa S" "iiwa R"]
[--workers 2] [--horizon T] [--learner JSON] [--env JSON]`` (Reacher-v5 needs ``pip install "gymnasium[mujoco]"``).
"""

from __future__ import annotations

import os

# The matrices are small: BLAS threads would only spin and steal the other cores.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import concurrent.futures as cf
import json
import time

import numpy as np

HORIZONS = {"Reacher-v5": 20, "iiwa S": 20, "iiwa R": 20}
STEPS = {"open loop": None, "feedback": True}


def make(case: str, seed: int, horizon: int | None = None, learner_options=None, env_options=None):
    """The environment and a fresh task-model learner of ``case`` for ``seed`` (over its
    default horizon unless ``horizon`` is given; more Learner and iiwa options if given)."""
    import ilqg_rs

    horizon = horizon or HORIZONS[case]
    if case == "Reacher-v5":
        from ilqg_rs.envs import reacher_v5

        env = reacher_v5(seed)
        targets = [[0.0, 0.0, 0.0]]
    else:
        from ilqg_rs.envs import IiwaPositioning

        env = IiwaPositioning.situation(case[-1], mode="torque", n_threads=1, **(env_options or {}))
        targets = env.target_points
    learner = ilqg_rs.Learner(
        env.x0,
        u0=np.zeros(env.action_dim),
        horizon=horizon,
        cost_model="task",
        targets=targets,
        seed=seed,
        **(learner_options or {}),
    )
    return env, learner


def run(case: str, step: str, seed: int, horizon=None, learner_options=None, env_options=None) -> dict:
    import ilqg_rs

    env, learner = make(case, seed, horizon, learner_options, env_options)
    if STEPS[step] is not None:
        learner.feedback = STEPS[step]
    start = time.perf_counter()
    try:
        history = ilqg_rs.learn(env, learner, progress=False)
    except Exception as exc:  # counted: every run must end
        return {"distance": float("nan"), "rollouts": 0, "stop": type(exc).__name__, "wall": 0.0}
    # The truth: the learner's controller rolled out afresh, without noise.
    free = np.zeros((1, learner.horizon, env.action_dim))
    truth = float(ilqg_rs.run_rollouts(env, learner.controller, free).distances[0, -1])
    return {
        "distance": truth,
        "rollouts": history.rollouts,
        "stop": history.stop_reason,
        "wall": time.perf_counter() - start,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--cases", nargs="+", default=list(HORIZONS), choices=list(HORIZONS))
    parser.add_argument("--steps", nargs="+", default=list(STEPS), choices=list(STEPS))
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--horizon", type=int, default=None, help="steps (default 20)")
    parser.add_argument(
        "--learner", type=json.loads, default={}, help="more Learner options, JSON: '{\"cov_ini\": 0.01}'"
    )
    parser.add_argument("--env", type=json.loads, default={}, help="more options of the iiwa's torque mode, JSON")
    args = parser.parse_args()
    print(f"Task model, line search, at most 16 iterations, {args.seeds} seeds.\n")
    print("| case | steps | within 1 mm | within 0.1 mm | rollouts median (worst) | others stopped by | wall s |")
    print("|---|---|---:|---:|---:|---|---:|")
    with cf.ProcessPoolExecutor(args.workers) as pool:
        for case in args.cases:
            for step in args.steps:
                every = [args.horizon, args.learner, args.env]
                runs = [case] * args.seeds, [step] * args.seeds, range(args.seeds), *([x] * args.seeds for x in every)
                results = list(pool.map(run, *runs))
                distances = np.array([r["distance"] for r in results])
                reached = [r for r, d in zip(results, distances, strict=True) if d < 0.1]
                rollouts = [r["rollouts"] for r in reached]
                stops: dict[str, int] = {}
                for r, d in zip(results, distances, strict=True):
                    if not d < 0.1:
                        stops[str(r["stop"])] = stops.get(str(r["stop"]), 0) + 1
                spent = f"{np.median(rollouts):g} ({max(rollouts)})" if rollouts else "-"
                others = ", ".join(f"{name} {count}" for name, count in sorted(stops.items())) or "-"
                wall = np.median([r["wall"] for r in results])
                print(
                    f"| {case} | {step} | {int(np.sum(distances < 1.0))}/{args.seeds} | {len(reached)}/{args.seeds} "
                    f"| {spent} | {others} | {wall:.1f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
