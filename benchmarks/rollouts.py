"""Rollouts per second of the iiwa environment, kinematic and physics mode.

Prints a Markdown table: one rollout at a time through ``reset``/``step`` versus the batched
``rollouts`` path, on one thread and on all cores (physics mode; the kinematic mode is
NumPy on one thread either way).

    python benchmarks/rollouts.py [--samples 40] [--horizon 3] [--seconds 2]
"""

import argparse
import functools
import os
import time

import numpy as np

from ilqg_rs import LinearGaussian
from ilqg_rs.envs import IiwaPositioning


def initial_controller(x0, horizon):
    """The learner's first controller: no feedback, mean ``x0`` ("no move"), 1 degree noise."""
    n = len(x0)
    return LinearGaussian(np.zeros((horizon, n, n)), np.tile(x0, (horizon, 1)), np.tile(np.eye(n), (horizon, 1, 1)))


def rate(run, n_rollouts, seconds):
    """Rollouts per second of ``run()`` (which performs ``n_rollouts``), timed for ``seconds``."""
    run()  # warm up
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        run()
        count += n_rollouts
    return count / (time.perf_counter() - start)


def one_at_a_time(env, controller, noise):
    """The rollouts of ``env.rollouts(controller, noise)`` one by one, measuring each state."""
    for eps in noise:
        x = env.reset()
        env.distance(x)
        for t in range(len(eps)):
            x = env.step(controller.act(t, x[None], eps[t][None])[0])
            env.distance(x)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=40, help="rollouts per batch (N)")
    parser.add_argument("--horizon", type=int, default=3, help="moves per rollout (T)")
    parser.add_argument("--seconds", type=float, default=2.0, help="timing per row")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    noise = np.random.default_rng(0).standard_normal((args.samples, args.horizon, 7))

    rows = []
    for mode, threads_list in (("kinematic", (1,)), ("physics", sorted({1, cores}))):
        for threads in threads_list:
            with IiwaPositioning.situation("R", mode=mode, n_threads=threads) as env:
                controller = initial_controller(env.x0, args.horizon)
                if threads == 1:
                    rows.append(
                        (
                            mode,
                            "reset/step",
                            1,
                            rate(functools.partial(one_at_a_time, env, controller, noise), args.samples, args.seconds),
                        )
                    )
                rows.append(
                    (
                        mode,
                        "rollouts (batched)",
                        threads,
                        rate(functools.partial(env.rollouts, controller, noise), args.samples, args.seconds),
                    )
                )

    settle = IiwaPositioning.situation("R").settle_time
    print(
        f"N = {args.samples}, T = {args.horizon}, situation R, {cores} cores, "
        f"physics: {settle} s settle per move at 2 ms steps\n"
    )
    print("| mode | path | threads | rollouts/s | moves/s |")
    print("|---|---|---:|---:|---:|")
    for mode, path, threads, per_second in rows:
        print(f"| {mode} | {path} | {threads} | {per_second:,.0f} | {per_second * args.horizon:,.0f} |")


if __name__ == "__main__":
    main()
