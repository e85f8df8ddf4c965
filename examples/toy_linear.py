"""Drive a Learner by hand on a toy linear system: x_{t+1} = A x_t + B u_t, cost |x - goal|^2."""

import numpy as np

import ilqg_rs

rng = np.random.default_rng(0)
n = m = 3
A, B = np.eye(n) + 0.05 * rng.standard_normal((n, n)), np.eye(m)
goal = np.array([2.0, -1.0, 0.5])
learner = ilqg_rs.Learner(np.zeros(n), horizon=2, n_samples=30, epsilon=10.0, seed=0)


def rollout(controller, noise):  # noise (N, T, m) standard normal; zeros = noise-free
    N, T, _ = noise.shape
    x = np.zeros((N, T + 1, n))
    u = np.zeros((N, T, m))
    for t in range(T):
        u[:, t] = controller.act(t, x[:, t], noise[:, t])
        x[:, t + 1] = x[:, t] @ A.T + u[:, t] @ B.T
    return x, u, np.sum((x - goal) ** 2, axis=2)


for _ in range(10):
    x, u, c = rollout(learner.controller, learner.sample_noise())
    learner.tell(x, u, c)  # fit dynamics and cost, propose candidates
    costs = [rollout(cand, np.zeros((1, 2, m)))[2][0] for cand in learner.candidates]
    update = learner.evaluate(np.array(costs))  # keep the best noise-free candidate
    print(f"{update.iteration:2d}  eps {update.epsilon:8.3g}  final cost {update.noise_free_cost:.3e}")
