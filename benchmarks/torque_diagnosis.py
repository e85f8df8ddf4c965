"""Why torque-driven reaching stalled: the measurements behind the torques guide.

For a case (Gymnasium's ``Reacher-v5`` with the target of ``--seed``, or the iiwa's torque
mode in situation S or R) and a way of stepping (``feedback``: the LQR's gains kept; ``open``:
open loop), the task model learns ``--iterations`` iterations; then, at the controller it
holds:

* its largest feedback gain;
* the spread of a batch's final tool points (the sum of the coordinates' standard deviations);
* the sensitivity of the final tool point to each step's mean action as the fitted model has
  it (a fresh batch of 60, the closed loop of the controller's gains through the fitted
  dynamics), against central differences of the simulation: the relative error of the whole
  Jacobian, and the angle between the two gradients of the distance;
* the distance after one Gauss-Newton step with the simulation's own Jacobian.

``--lm`` instead runs Levenberg-Marquardt on the open-loop actions with the simulation's own
Jacobian from zero actions (a local method with exact gradients, to tell the learner's
stalls from the task's local minima).

Usage: ``python benchmarks/torque_diagnosis.py [--case Reacher-v5|iiwa S|iiwa R] [--seed 0]
[--horizon 20] [--steps feedback|open] [--iterations 2] [--lm]``.
"""

from __future__ import annotations

import argparse

import numpy as np

import ilqg_rs


def make(case: str, seed: int):
    if case == "Reacher-v5":
        from ilqg_rs.envs import reacher_v5

        return reacher_v5(seed)
    from ilqg_rs.envs import IiwaPositioning

    return IiwaPositioning.situation(case[-1], mode="torque", n_threads=1)


def final_points(env, controllers) -> np.ndarray:
    """The noise-free final tool point (3,) of each controller, (C, 3)."""
    horizon, m = controllers[0].horizon, env.action_dim
    return np.array(
        [ilqg_rs.run_rollouts(env, c, np.zeros((1, horizon, m))).tool_points[0, -1, 0] for c in controllers]
    )


def true_jacobian(env, controller, h: float) -> np.ndarray:
    """Central differences of the final tool point w.r.t. each step's offsets, (3, T m)."""
    shifted = []
    for i in range(controller.k.size):
        for sign in (1.0, -1.0):
            k = controller.k.copy()
            k.flat[i] += sign * h
            shifted.append(ilqg_rs.LinearGaussian(controller.K, k, controller.cov))
    points = final_points(env, shifted)
    return ((points[0::2] - points[1::2]) / (2 * h)).T


def model_jacobian(env, learner) -> tuple[np.ndarray, float]:
    """The fitted model's sensitivity of the final tool point (3, T m), and the spread of the
    batch it was fitted on (mm)."""
    controller, n = learner.controller, env.state_dim
    batch = ilqg_rs.run_rollouts(env, controller, learner.sample_noise(60))
    model = ilqg_rs.fit(
        batch.states,
        batch.actions,
        np.zeros(batch.distances.shape),
        cost_model="task",
        tool_points=batch.tool_points,
        targets=learner.targets,
    )
    A, B = model.F[:, :, :n], model.F[:, :, n:]
    horizon, m = controller.horizon, env.action_dim
    to_final = np.zeros((n, horizon * m))
    for t in range(horizon):
        sensitivity = B[t]
        for s in range(t + 1, horizon):
            sensitivity = (A[s] + B[s] @ controller.K[s]) @ sensitivity
        to_final[:, t * m : (t + 1) * m] = sensitivity
    # The tool point's Jacobian in the state at the end, by central differences.
    end = ilqg_rs.run_rollouts(env, controller, np.zeros((1, horizon, m))).states[0, -1]
    point = np.zeros((3, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1e-4 * max(1.0, abs(end[j]))
        point[:, j] = (env.tool_points(end + e)[0] - env.tool_points(end - e)[0]) / (2 * e[j])
    spread = float(batch.tool_points[:, -1, 0].std(axis=0).sum())
    return point @ to_final, spread


def diagnose(args) -> None:
    env = make(args.case, args.seed)
    learner = ilqg_rs.Learner(
        env.x0,
        u0=np.zeros(env.action_dim),
        horizon=args.horizon,
        cost_model="task",
        targets=getattr(env, "target_points", [[0.0, 0.0, 0.0]]),
        seed=args.seed,
        feedback=args.steps == "feedback",
    )
    history = ilqg_rs.learn(env, learner, progress=False, max_iterations=args.iterations, restarts=0)
    controller = learner.controller
    target = np.asarray(learner.targets)[0]
    residual = final_points(env, [controller])[0] - target
    truth = true_jacobian(env, controller, args.h)
    fitted, spread = model_jacobian(env, learner)
    error = np.linalg.norm(fitted - truth) / np.linalg.norm(truth)
    g_true, g_fit = truth.T @ residual, fitted.T @ residual
    angle = np.degrees(np.arccos(np.clip(g_true @ g_fit / np.linalg.norm(g_true) / np.linalg.norm(g_fit), -1, 1)))
    step = -np.linalg.lstsq(truth, residual, rcond=None)[0]
    after = ilqg_rs.LinearGaussian(controller.K, controller.k + step.reshape(controller.k.shape), controller.cov)
    stepped = float(np.linalg.norm(final_points(env, [after])[0] - target))
    print(f"{args.case} seed {args.seed}, T = {args.horizon}, {args.steps}, after {history.iterations} iterations:")
    print(f"  distance {np.linalg.norm(residual):.4g} mm; largest gain {np.abs(controller.K).max():.4g}")
    print(f"  batch's final tool points spread over {spread:.4g} mm")
    print(f"  fitted sensitivity off by {100 * error:.3g} % of the simulation's; gradients {angle:.3g} degrees apart")
    print(f"  one Gauss-Newton step with the simulation's Jacobian: {stepped:.4g} mm")


def levenberg_marquardt(args) -> None:
    env = make(args.case, args.seed)
    m, horizon = env.action_dim, args.horizon
    low, high = (np.tile(0.99 * bound, horizon) for bound in np.asarray(env.joint_limits, dtype=float).T)
    cov = np.tile(np.eye(m), (horizon, 1, 1))

    def final(u: np.ndarray) -> np.ndarray:
        k = u.reshape(horizon, m)
        return final_points(env, [ilqg_rs.LinearGaussian(np.zeros((horizon, m, env.state_dim)), k, cov)])[0]

    target = np.zeros(3) if args.case == "Reacher-v5" else np.asarray(env.target_points)[0]
    u, damping = np.zeros(horizon * m), 1e-2
    r = final(u) - target
    for _ in range(200):
        k = ilqg_rs.LinearGaussian(np.zeros((horizon, m, env.state_dim)), u.reshape(horizon, m), cov)
        J = true_jacobian(env, k, args.h)
        trial = np.clip(u - J.T @ np.linalg.solve(J @ J.T + damping * np.eye(3), r), low, high)
        r_trial = final(trial) - target
        if np.linalg.norm(r_trial) < np.linalg.norm(r):
            u, r, damping = trial, r_trial, damping / 3
        else:
            damping *= 5
        if np.linalg.norm(r) < 1e-3 or damping > 1e8:
            break
    left = np.linalg.norm(r)
    print(f"{args.case} seed {args.seed}, T = {horizon}: Levenberg-Marquardt from zero actions ends {left:.4g} mm away")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="Reacher-v5", choices=["Reacher-v5", "iiwa S", "iiwa R"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--steps", default="feedback", choices=["feedback", "open"])
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--h", type=float, default=1e-4, help="the central differences' step in action units")
    parser.add_argument("--lm", action="store_true", help="Levenberg-Marquardt with the exact Jacobian instead")
    args = parser.parse_args()
    levenberg_marquardt(args) if args.lm else diagnose(args)


if __name__ == "__main__":
    main()
