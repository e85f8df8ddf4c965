"""Gymnasium's Reacher-v5 learned through its torques: the fingertip on the target at the end
of the horizon.

Reacher-v5 is a two-joint planar arm driven by two torques in [-1, 1]; its observation holds
cos q, sin q, the target, the joints' velocities and the fingertip-to-target vector (x, y in
metres). ``ilqg_rs.envs.reacher_v5`` turns it into an environment for ``ilqg_rs.learn`` with
that vector (in mm) as the tool point, whose target is then the origin; the seed of ``reset``
picks the target. ``learn`` sees that the action is not the next state and steps open loop (the LQR's
commands along the model's mean path, ``Learner.feedback`` False).

Run ``python examples/reacher_torques.py [--seeds 5] [--horizon 20]`` (needs
``pip install "gymnasium[mujoco]"``).
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    import ilqg_rs
    from ilqg_rs.envs import reacher_v5

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--horizon", type=int, default=20, help="steps of 20 ms (default 20)")
    args = parser.parse_args()
    print("seed  start mm  final mm  rollouts  iterations")
    for seed in range(args.seeds):
        env = reacher_v5(seed)
        learner = ilqg_rs.Learner(
            env.x0, u0=np.zeros(2), horizon=args.horizon, cost_model="task", targets=[[0.0, 0.0, 0.0]], seed=seed
        )
        history = ilqg_rs.learn(env, learner, progress=False)
        # The truth: the learned torques rolled out afresh.
        final = ilqg_rs.run_rollouts(env, learner.controller, np.zeros((1, args.horizon, 2))).distances[0, -1]
        start, spent = history.initial_distance, history.rollouts
        print(f"{seed:>4}  {start:>8.1f}  {final:>8.4f}  {spent:>8}  {history.iterations:>10}")


if __name__ == "__main__":
    main()
