"""Moves of the arm to 1 mm and 0.1 mm: stable-baselines3's SAC on the registered Gymnasium
environment beside ``ilqg_rs.learn``, on the same situation. Not part of the tests.

What is measured, on the bundled iiwa (``--situation``, ``--mode``; no measurement noise):

* SAC (``pip install stable-baselines3``, stable-baselines3's defaults) on
  ``gymnasium.make("ilqg_rs/IiwaPositioning-v0", ...)``: one-step episodes (one move from the
  start pose, the action the 7 joint angles normalised to the joint limits), the reward the
  environment's minus the distance in mm times ``--reward-scale`` (SAC's defaults suit rewards
  of order one), the discount ``--gamma`` 0: an episode is one move, truncated by Gymnasium's
  ``TimeLimit``, and SAC bootstraps a truncated episode from its next state, a return that never
  comes here (with its default 0.99 the policy learns from the values of poses it never starts
  from); the observation divided by 180 (joints, degrees) and 1000 (positions, mm), so that it
  is of order one (in degrees and mm SAC's networks saturate and its actions stay on the joint
  limits). For a budget of ``--steps`` moves per seed, it counts the moves (= episodes
  = rollouts) until the first move that ends within 1 mm and within 0.1 mm of the target (the
  simulation's true distance, ``info["true_distance"]``), the best distance of any move, and at
  the end the distance of the deterministic policy's move (its mean action).
* ``ilqg_rs.learn`` with the task model's defaults (``Learner(env.x0, cost_model="task",
  targets=env.target_points, seed=s)``, horizon 1: a rollout is one move), to 0.1 mm: the
  total rollouts at the first iteration whose kept controller is within 1 mm and 0.1 mm
  (``History`` rows' ``total_rollouts``, every rollout counted: batches and evaluations), and
  the true distance of its final mean command.

Usage: ``python benchmarks/rl_baseline.py [--situation R] [--mode kinematic] [--steps 20000]
[--seeds 2] [--first-seed 0] [--reward-scale 0.01] [--gamma 0]``
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning
from ilqg_rs.envs.gym_env import ENV_ID

TOLERANCES = (1.0, 0.1)


def sac_run(situation: str, mode: str, steps: int, seed: int, reward_scale: float, gamma: float) -> dict:
    """One SAC run of ``steps`` moves; what it reached and when (moves counted from 1)."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    class Tracker(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.moves = 0
            self.best = np.inf
            self.first: dict[float, int | None] = dict.fromkeys(TOLERANCES)

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                self.moves += 1
                distance = float(info["true_distance"])
                self.best = min(self.best, distance)
                for tolerance in TOLERANCES:
                    if self.first[tolerance] is None and distance < tolerance:
                        self.first[tolerance] = self.moves
            return True

    env = gymnasium.make(ENV_ID, situation=situation, mode=mode)
    env = gymnasium.wrappers.TransformReward(env, lambda reward: reward_scale * reward)
    scale = np.concatenate([np.full(7, 180.0), np.full(6, 1000.0)])
    space = env.observation_space
    scaled = gymnasium.spaces.Box(space.low / scale, space.high / scale, dtype=np.float64)
    env = gymnasium.wrappers.TransformObservation(env, lambda observation: observation / scale, scaled)
    model = SAC("MlpPolicy", env, gamma=gamma, seed=seed, verbose=0, device="cpu")
    tracker = Tracker()
    began = time.perf_counter()
    model.learn(total_timesteps=steps, callback=tracker)
    seconds = time.perf_counter() - began
    # The deterministic policy's move (the mean action), on a fresh environment.
    check = gymnasium.make(ENV_ID, situation=situation, mode=mode)
    observation, _ = check.reset(seed=seed)
    action, _ = model.predict(observation / scale, deterministic=True)
    _, _, _, _, info = check.step(action)
    return {
        "moves": tracker.moves,
        "to_1mm": tracker.first[1.0],
        "to_0.1mm": tracker.first[0.1],
        "best": tracker.best,
        "final": float(info["true_distance"]),
        "seconds": seconds,
    }


def ilqg_run(situation: str, mode: str, seed: int) -> dict:
    env = IiwaPositioning.situation(situation, mode=mode)
    learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=seed)
    history = ilqg_rs.learn(env, learner, progress=False)
    first: dict[float, int | None] = dict.fromkeys(TOLERANCES)
    for row in history.rows:
        for tolerance in TOLERANCES:
            if first[tolerance] is None and row["distance"] < tolerance:
                first[tolerance] = row["total_rollouts"]
    final = float(env.distances(learner.result.mean_actions[-1]))
    env.close()
    return {
        "moves": history.rollouts * learner.horizon,
        "to_1mm": first[1.0],
        "to_0.1mm": first[0.1],
        "converged": history.converged,
        "final": final,
    }


def shown(count: int | None) -> str:
    return "not reached" if count is None else str(count)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--situation", choices=("S", "R"), default="R")
    parser.add_argument("--mode", choices=("kinematic", "physics"), default="kinematic")
    parser.add_argument("--steps", type=int, default=20_000, help="SAC's budget of moves per seed")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds first-seed ... first-seed + seeds - 1")
    parser.add_argument("--reward-scale", type=float, default=0.01, help="SAC's reward: -distance (mm) times this")
    parser.add_argument("--gamma", type=float, default=0.0, help="SAC's discount (0: one-move episodes)")
    parser.add_argument("--no-sac", action="store_true", help="only ilqg_rs (without stable-baselines3)")
    args = parser.parse_args()
    if args.steps < 1 or args.seeds < 1 or args.first_seed < 0 or not args.reward_scale > 0 or not 0 <= args.gamma <= 1:
        parser.error("--steps and --seeds must be >= 1, --first-seed >= 0, --reward-scale > 0 and --gamma in [0, 1]")
    print(f"situation {args.situation}, {args.mode}; distances are the simulation's true ones (mm)")
    print("| method | seed | moves used | moves to 1 mm | moves to 0.1 mm | best mm | final mm |")
    print("|---|---|---|---|---|---|---|")
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        r = ilqg_run(args.situation, args.mode, seed)
        print(
            f"| ilqg_rs.learn (task model) | {seed} | {r['moves']} | {shown(r['to_1mm'])} | "
            f"{shown(r['to_0.1mm'])} | | {r['final']:.4g} |",
            flush=True,
        )
    if args.no_sac:
        return
    import torch

    torch.set_num_threads(1)  # the machine's other work keeps its cores
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        r = sac_run(args.situation, args.mode, args.steps, seed, args.reward_scale, args.gamma)
        print(
            f"| SAC (stable-baselines3, reward x {args.reward_scale:g}, gamma {args.gamma:g}) | {seed} | "
            f"{r['moves']} | {shown(r['to_1mm'])} | {shown(r['to_0.1mm'])} | {r['best']:.4g} | {r['final']:.4g} |",
            flush=True,
        )
    print(
        "moves: rollouts of one move each (SAC: episodes; ilqg_rs: History.rollouts, batches and "
        "evaluations); best: the closest of all SAC's moves; final: SAC's deterministic policy's "
        "move after the budget, ilqg_rs's final mean command"
    )


if __name__ == "__main__":
    main()
