"""The robot's time of a learning run, returning to the start between rollouts or not.

What is measured: ``--seeds`` runs of ``ilqg_rs.learn`` with the recommended ``Learner``
settings per cost model on the bundled iiwa whose moves take the time a KUKA LBR iiwa 14 needs at
``--relative-velocity`` (``jRelVel``) of its data-sheet joint speeds, plus ``--settle`` seconds
of settling per move (``IiwaPositioning(relative_velocity=..., settle_time=...)``; in
kinematic mode the time is this estimate, in physics mode the ramp is simulated at that speed).
Two ways to run the rollouts:

* ``return``: every rollout starts with a move back to ``x0`` (the default);
* ``stay``: the next rollout starts where the last one ended (``between_rollouts="stay"``, and
  ``learn(start_tolerance=math.inf)``: the starts then lie anywhere).

Printed per situation, cost model and way: runs truly within 0.1 mm, median (worst) rollouts and
seconds of motion. Truth: the final controller's mean command from ``x0`` on the exact simulation.

``--over-kst``: the same runs through the KUKA Sunrise Toolbox client (``KstArm``) against the
fake KST server (``FakeKstServer``, physics mode, moves at the data-sheet speeds x jRelVel plus
its settling, ``--time-scale`` times real time): the seconds are the client's measurement (from
each move's acknowledgement to its end, scaled back), link latency included.

Usage: ``python benchmarks/motion.py [--seeds 20] [--situations S R] [--cost-models task state]
[--mode kinematic] [--relative-velocity 0.1] [--settle 0.3]``
"""

from __future__ import annotations

import argparse
import math

import numpy as np

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning

TOLERANCE = 0.1


def run(situation, cost_model, seed, stay, mode, relative_velocity, settle):
    env = IiwaPositioning.situation(
        situation,
        mode=mode,
        relative_velocity=relative_velocity,
        settle_time=settle,
        between_rollouts="stay" if stay else "return",
    )
    exact = IiwaPositioning.situation(situation, mode=mode)
    options = {"targets": env.target_points} if cost_model == "task" else {}
    learner = ilqg_rs.Learner(env.x0, cost_model=cost_model, seed=seed, **options)
    history = ilqg_rs.learn(env, learner, progress=False, start_tolerance=math.inf if stay else 0.1)
    zeros = np.zeros((1, learner.horizon, learner.action_dim))
    true = float(exact.rollouts(learner.controller, zeros).true_distances[0, -1])
    env.close()
    exact.close()
    return true, history.rollouts, history.motion_time


def run_over_kst(situation, cost_model, seed, stay, relative_velocity, settle, time_scale):
    from ilqg_rs.arm import FakeKstServer, KstArm

    sim = IiwaPositioning.situation(situation, mode="physics", n_threads=1)
    exact = IiwaPositioning.situation(situation, mode="physics", n_threads=1)
    with (
        FakeKstServer(sim, time_scale=time_scale, settle_time=settle) as server,
        KstArm(
            "127.0.0.1",
            server.port,
            target=sim.target,
            x0=sim.x0,
            tcp_offset=sim.tcp_offset,
            relative_velocity=relative_velocity,
            time_scale=time_scale,
            between_rollouts="stay" if stay else "return",
        ) as arm,
    ):
        options = {"targets": arm.target_points} if cost_model == "task" else {}
        learner = ilqg_rs.Learner(sim.x0, cost_model=cost_model, seed=seed, envelope=arm.envelope, **options)
        history = ilqg_rs.learn(arm, learner, progress=False, start_tolerance=math.inf if stay else 0.1)
    zeros = np.zeros((1, learner.horizon, learner.action_dim))
    true = float(exact.rollouts(learner.controller.with_envelope(None), zeros).true_distances[0, -1])
    sim.close()
    exact.close()
    return true, history.rollouts, history.motion_time


def median_worst(values, digits=4) -> str:
    return f"{float(np.median(values)):.{digits}g} ({max(values):.{digits}g})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--situations", nargs="+", default=["S", "R"])
    parser.add_argument("--cost-models", nargs="+", default=["task", "state"])
    parser.add_argument("--mode", default="kinematic", choices=["kinematic", "physics"])
    parser.add_argument("--relative-velocity", type=float, default=0.1)
    parser.add_argument("--settle", type=float, default=0.3, help="seconds of settling per move")
    parser.add_argument("--over-kst", action="store_true", help="through KstArm and the fake KST server")
    parser.add_argument("--time-scale", type=float, default=0.05, help="the fake server's time (--over-kst)")
    args = parser.parse_args()
    where = f"over KST (fake server at {args.time_scale:g} x real time)" if args.over_kst else f"{args.mode} mode"
    print(f"{where}, jRelVel {args.relative_velocity:g}, {args.settle:g} s of settling per move\n")
    print("| situation | cost model | rollouts start | truly within 0.1 mm | rollouts | seconds of motion |")
    print("|---|---|---|---:|---:|---:|")
    for situation in args.situations:
        for cost_model in args.cost_models:
            for stay in (False, True):
                runs = [
                    run_over_kst(situation, cost_model, s, stay, args.relative_velocity, args.settle, args.time_scale)
                    if args.over_kst
                    else run(situation, cost_model, s, stay, args.mode, args.relative_velocity, args.settle)
                    for s in range(args.seeds)
                ]
                truly = sum(r[0] < TOLERANCE for r in runs)
                print(
                    f"| {situation} | {cost_model} | {'where the last ended' if stay else 'at x0'} "
                    f"| {truly}/{args.seeds} | {median_worst([r[1] for r in runs])} "
                    f"| {median_worst([r[2] for r in runs], 3)} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
