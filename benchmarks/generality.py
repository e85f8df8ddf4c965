"""Arms and tasks the bundled iiwa does not cover, with the adapter's and the Learner's defaults.

Each case is learned from its start over several seeds; a row gives how many runs reached
0.1 mm (the environment's own distance of the final controller, measured afresh without noise:
the truth, not the learner's record), the median (worst) rollouts of the runs that did, how the
others stopped, and whether any run raised. Cases:

* the 6-joint and the 7-joint arm shipped in ``ilqg_rs/envs/arms`` (written here, not the
  iiwa's geometry), position-commanded in kinematic and physics mode, 5 targets each
  150-250 mm from the start, the task model;
* the 3-link planar reacher of ``examples/gymnasium_reacher.py`` in radians through
  ``from_gymnasium`` without any unit conversion, the state model;
* a point mass commanded by accelerations (n = 4, m = 2, limits ±1), the task model over
  T = 3: an action that is not the next state;
* Gymnasium's MuJoCo ``Reacher-v5`` (torques, observation with velocities; needs
  ``gymnasium[mujoco]``), the task model over T = 20 (0.4 s), the fingertip-to-target vector as the
  tool point.

Run ``python benchmarks/generality.py`` (``--seeds``, ``--cases``); it prints a Markdown table.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import ilqg_rs
from ilqg_rs.envs import ARM_MAX_JOINT_SPEED, IiwaPositioning, arm_model_path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))

ARMS = {
    "arm6": np.array([0.0, 30.0, 60.0, 0.0, 60.0, 0.0]),
    "arm7_offset": np.array([0.0, 20.0, 0.0, -90.0, 0.0, 110.0, 0.0]),
}


def _arm_targets(name: str, count: int) -> list[np.ndarray]:
    """``count`` targets reached from the arm's start by joint moves of 10-20°: reachable and
    150-250 mm away (seeded, the same for every run)."""
    x0 = ARMS[name]
    env = IiwaPositioning((0.0, 0.0, 0.0), x0=x0, model_path=arm_model_path(name), joint_names=_joints(name))
    start = env.tool_points(x0)[0]
    rng = np.random.default_rng(7)
    targets: list[np.ndarray] = []
    while len(targets) < count:
        move = rng.uniform(-20.0, 20.0, size=len(x0))
        point = env.tool_points(x0 + move)[0]
        if 150.0 <= np.linalg.norm(point - start) <= 250.0:
            targets.append(point)
    return targets


def _joints(name: str) -> list[str]:
    return [f"joint{i}" for i in range(1, len(ARMS[name]) + 1)]


def arm_case(name: str, mode: str):
    def runs(seeds: int):
        for k, target in enumerate(_arm_targets(name, 5)):
            for seed in range(seeds):
                env = IiwaPositioning(
                    target,
                    x0=ARMS[name],
                    mode=mode,
                    model_path=arm_model_path(name),
                    joint_names=_joints(name),
                    max_joint_speed=ARM_MAX_JOINT_SPEED[name],
                    n_threads=1,
                )
                learner = ilqg_rs.Learner(env.x0, cost_model="task", targets=env.target_points, seed=100 * k + seed)
                yield env, learner, lambda env=env, learner=learner: env.distance(_final_state(env, learner))

    return runs


def _final_state(env, learner) -> np.ndarray:
    """The state a noise-free rollout of the learner's controller ends in, afresh."""
    x = np.asarray(env.reset(), dtype=float)
    for t in range(learner.horizon):
        x = np.asarray(env.step(learner.controller.act(t, x)), dtype=float)
    return x


def planar_case(seeds: int):
    from gymnasium_reacher import PlanarReacher

    from ilqg_rs.envs import from_gymnasium

    for seed in range(seeds):
        env = from_gymnasium(PlanarReacher(), reward_scale=1000.0, exact_measurements=True)
        learner = ilqg_rs.Learner(env.x0, seed=seed)
        reacher = env.env

        def truth(env=env, learner=learner, reacher=reacher):
            _final_state(env, learner)
            return 1000.0 * float(np.linalg.norm(reacher.fingertip(reacher.data.qpos) - reacher.target))

        yield env, learner, truth


class PointMass:
    """Accelerations (mm per step², limits ±1) move a point in a plane: n = 4, m = 2."""

    state_dim, action_dim = 4, 2
    exact_measurements = True
    joint_limits = np.array([[-1.0, 1.0], [-1.0, 1.0]])

    def __init__(self, goal):
        self.goal = np.asarray(goal, dtype=float)
        self.A = np.array([[1.0, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1]])
        self.B = np.array([[0.5, 0], [0, 0.5], [1, 0], [0, 1]])

    def reset(self):
        self.x = np.zeros(4)
        return self.x.copy()

    def step(self, u):
        self.x = self.A @ self.x + self.B @ np.clip(u, -1.0, 1.0)
        return self.x.copy()

    def distance(self, x):
        return float(np.linalg.norm(x[:2] - self.goal))

    def tool_points(self, x):
        return np.array([[x[0], x[1], 0.0]])


def point_mass_case(seeds: int):
    rng = np.random.default_rng(3)
    for seed in range(seeds):
        env = PointMass(rng.uniform(-3.0, 3.0, size=2))
        learner = ilqg_rs.Learner(
            env.reset(), u0=np.zeros(2), horizon=3, cost_model="task", targets=[[*env.goal, 0.0]], seed=seed
        )
        yield env, learner, lambda env=env, learner=learner: env.distance(_final_state(env, learner))


def reacher_case(seeds: int):
    from ilqg_rs.envs import reacher_v5

    for seed in range(seeds):
        env = reacher_v5(seed)
        learner = ilqg_rs.Learner(
            env.x0, u0=np.zeros(env.action_dim), horizon=20, cost_model="task", targets=[[0.0, 0.0, 0.0]], seed=seed
        )
        yield env, learner, lambda env=env, learner=learner: env.distance(_final_state(env, learner))


CASES = {
    "arm6 kinematic": ("6-joint arm, joint targets, kinematic", arm_case("arm6", "kinematic")),
    "arm6 physics": ("6-joint arm, joint targets, physics", arm_case("arm6", "physics")),
    "arm7 kinematic": ("7-joint arm (offset elbow), joint targets, kinematic", arm_case("arm7_offset", "kinematic")),
    "arm7 physics": ("7-joint arm (offset elbow), joint targets, physics", arm_case("arm7_offset", "physics")),
    "planar radians": ("planar reacher, joint targets in radians (Gymnasium)", planar_case),
    "point mass": ("point mass, accelerations (n = 4, m = 2), T = 3", point_mass_case),
    "Reacher-v5": ("Gymnasium Reacher-v5, torques, T = 20", reacher_case),
}


def measure(runs) -> dict:
    reached, rollouts, stops, errors = 0, [], {}, 0
    total = 0
    for env, learner, truth in runs:
        total += 1
        try:
            history = ilqg_rs.learn(env, learner, progress=False)
        except Exception as exc:  # the benchmark counts them: every case must run to its end
            errors += 1
            stops[type(exc).__name__] = stops.get(type(exc).__name__, 0) + 1
            continue
        if history.converged and truth() < 0.1:
            reached += 1
            rollouts.append(history.rollouts)
        else:
            stops[history.stop_reason] = stops.get(history.stop_reason, 0) + 1
    return {"runs": total, "reached": reached, "rollouts": rollouts, "stops": stops, "errors": errors}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4, help="seeds per target (arms) or per case (others)")
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = parser.parse_args()
    print("| case | reached 0.1 mm | rollouts median (worst) | others stopped by | exceptions | wall s |")
    print("|---|---:|---:|---|---:|---:|")
    for name in args.cases:
        label, runs = CASES[name]
        start = time.perf_counter()
        result = measure(runs(args.seeds))
        wall = time.perf_counter() - start
        used = result["rollouts"]
        figure = f"{statistics.median(used):g} ({max(used)})" if used else "-"
        stops = ", ".join(f"{k} {v}" for k, v in sorted(result["stops"].items())) or "-"
        reached = f"{result['reached']}/{result['runs']}"
        print(f"| {label} | {reached} | {figure} | {stops} | {result['errors']} | {wall:.0f} |", flush=True)


if __name__ == "__main__":
    main()
