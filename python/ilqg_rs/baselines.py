"""Model-free baselines for the positioning task, counted in rollouts like :func:`ilqg_rs.learn`.

Each baseline moves the arm to joint positions and measures there (one rollout: a move and a
reading) and returns a :class:`Curve`, the distance of its current solution against the
rollouts used, which :func:`ilqg_rs.plot.distance_vs_rollouts` draws beside the learner's:

* :func:`gauss_newton`: damped Gauss-Newton on the measured tool points, with a
  forward-difference Jacobian (``n + 1`` rollouts per iteration: the current joints and each
  joint displaced by ``h``) or with Broyden's rank-one update of it after every step (one
  rollout per iteration; a step that does not get closer is undone and the Jacobian measured
  anew);
* :func:`cma_es`: CMA-ES (Hansen's ``cma`` package, ``pip install cma``) on the
  measured distance as a function of the joint positions, one rollout per candidate.

The environment is the learner's (``reset``, ``step(u) -> x``, ``distance(x)``, and for the
Gauss-Newton methods ``tool_points(x)`` and ``target_points``); its actions are joint targets,
as for the bundled iiwa.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

__all__ = ["Curve", "cma_es", "curve_of_history", "gauss_newton"]


@dataclasses.dataclass(frozen=True)
class Curve:
    """The distance of a method's current solution against the rollouts it has used.

    Attributes:
        label: what made it (a method's name).
        rollouts: ``(K,)`` non-decreasing rollout counts, starting at 0 (the start).
        distances: ``(K,)`` mm: at each count, the distance of the solution the method would
            deliver then (the learner: the noise-free distance of the controller kept;
            Gauss-Newton: the latest iterate; CMA-ES: the best candidate measured).
    """

    label: str
    rollouts: np.ndarray
    distances: np.ndarray

    def rollouts_to(self, tolerance: float) -> int | None:
        """The rollouts used when the distance first fell below ``tolerance`` (mm), or None."""
        below = np.nonzero(self.distances < tolerance)[0]
        return int(self.rollouts[below[0]]) if below.size else None

    def at(self, rollouts: np.ndarray) -> np.ndarray:
        """The distance after each of ``rollouts`` (a step function: the last value measured at
        or before each count; the start's before the first)."""
        index = np.searchsorted(self.rollouts, np.asarray(rollouts), side="right") - 1
        return self.distances[np.clip(index, 0, None)]


def curve_of_history(history: Any, label: str = "ilqg_rs") -> Curve:
    """A :class:`ilqg_rs.History` as a :class:`Curve`: the start, then each iteration's
    noise-free distance at its total rollouts (confirmation rollouts included)."""
    rollouts = [0] + [int(row["total_rollouts"]) for row in history.rows]
    return Curve(label, np.array(rollouts), np.asarray(history.distances, dtype=np.float64))


class _Counter:
    """Rollouts on an environment: command joints, measure, count; the curve as it goes."""

    def __init__(self, env: Any, max_rollouts: int):
        if isinstance(max_rollouts, bool) or not isinstance(max_rollouts, int) or max_rollouts < 1:
            raise ValueError(f"max_rollouts: expected a positive integer, got {max_rollouts!r}")
        self.env = env
        self.max_rollouts = max_rollouts
        self.count = 0
        self.rollouts = [0]
        self.distances = [float(env.distance(np.asarray(env.reset(), dtype=np.float64)))]
        limits = getattr(env, "joint_limits", None)
        self.limits = None if limits is None else np.asarray(limits, dtype=np.float64)

    @property
    def exhausted(self) -> bool:
        return self.count >= self.max_rollouts

    def measure(self, q: np.ndarray) -> np.ndarray:
        """One rollout: reset, move to ``q``; returns the state reached."""
        self.env.reset()
        self.count += 1
        return np.asarray(self.env.step(q), dtype=np.float64)

    def record(self, distance: float) -> None:
        self.rollouts.append(self.count)
        self.distances.append(float(distance))

    def clip(self, q: np.ndarray, margin: float = 1.0) -> np.ndarray:
        if self.limits is None:
            return q
        return np.clip(q, self.limits[:, 0] + margin, self.limits[:, 1] - margin)

    def curve(self, label: str) -> Curve:
        return Curve(label, np.array(self.rollouts), np.array(self.distances))


def _check_positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


_JACOBIANS = ("finite-difference", "broyden")


def gauss_newton(
    env: Any,
    *,
    jacobian: str = "finite-difference",
    tolerance: float = 0.01,
    h: float = 0.01,
    damping: float = 1e-3,
    max_step: float = 30.0,
    max_rollouts: int = 2000,
) -> Curve:
    """Damped Gauss-Newton on the measured tool points: steps ``dq = J'(J J' + damping I)^-1 r``
    on the residual ``r`` to the targets, capped at ``max_step`` per joint.

    With ``jacobian="finite-difference"`` the Jacobian is measured by forward differences at
    every iterate (``n + 1`` rollouts per iteration). With ``"broyden"`` it is measured so once
    and then corrected after every step by Broyden's rank-one update
    ``J += (dp - J dq) dq' / |dq|²`` (one rollout per iteration); a step that does not reduce
    the distance is undone (its rollout still counts) and the Jacobian is measured anew.

    Args:
        env: an environment with ``tool_points`` and ``target_points`` (the bundled iiwa).
        jacobian: ``"finite-difference"`` or ``"broyden"``.
        tolerance: stop once the latest iterate is closer (mm).
        h: the finite-difference step (the joints' units: degrees).
        damping: Levenberg-Marquardt damping (mm²).
        max_step: the largest change of a joint per iteration (degrees).
        max_rollouts: the budget.

    Returns:
        the :class:`Curve` of the latest iterate's distance, labelled by the method.

    Raises:
        ValueError: an unknown ``jacobian``, a setting that is not a positive number.
    """
    if jacobian not in _JACOBIANS:
        raise ValueError(f"jacobian: expected one of {_JACOBIANS}, got {jacobian!r}")
    broyden = jacobian == "broyden"
    label = "Broyden Gauss-Newton" if broyden else "finite-difference Gauss-Newton"
    for name, value in (("tolerance", tolerance), ("h", h), ("damping", damping), ("max_step", max_step)):
        _check_positive(name, value)
    run = _Counter(env, max_rollouts)
    target = np.asarray(env.target_points, dtype=np.float64).reshape(-1)

    def points(q: np.ndarray) -> tuple[np.ndarray, float]:
        """One rollout to ``q``: the tool points measured there (flat) and the distance."""
        x = run.measure(q)
        return np.asarray(env.tool_points(x), dtype=np.float64).reshape(-1), float(env.distance(x))

    q = np.asarray(env.reset(), dtype=np.float64).copy()
    p, distance = points(q)
    run.record(distance)
    model = None
    while not run.exhausted and run.distances[-1] >= tolerance:
        if model is None or not broyden:
            if run.count + len(q) > run.max_rollouts:
                break
            model = np.column_stack([(points(q + h * e)[0] - p) / h for e in np.eye(len(q))])
        residual = target - p
        step = model.T @ np.linalg.solve(model @ model.T + damping * np.eye(len(p)), residual)
        largest = np.max(np.abs(step))
        if largest > max_step:
            step *= max_step / largest
        q_new = run.clip(q + step)
        p_new, distance = points(q_new)
        if broyden:
            if distance >= run.distances[-1]:
                # The secant model misled the step: keep the iterate, measure the Jacobian anew.
                model = None
                run.record(run.distances[-1])
                continue
            moved = q_new - q
            model = model + np.outer(p_new - p - model @ moved, moved) / max(moved @ moved, 1e-300)
        q, p = q_new, p_new
        run.record(distance)
    return run.curve(label)


def cma_es(
    env: Any,
    *,
    seed: int = 0,
    sigma0: float = 10.0,
    popsize: int | None = None,
    tolerance: float = 0.01,
    max_rollouts: int = 5000,
) -> Curve:
    """CMA-ES (the ``cma`` package) on the measured distance as a function of the joints.

    Starts at the environment's start pose with step size ``sigma0`` (degrees) inside its joint
    limits; every candidate is one rollout.

    Args:
        env: an environment whose actions are joint targets.
        seed: CMA-ES's seed (``seed + 1`` is given to ``cma``, for which 0 means "random").
        sigma0: the initial step size (degrees).
        popsize: candidates per generation (None: ``cma``'s default, ``4 + 3 ln n``).
        tolerance: stop once the best candidate is closer (mm).
        max_rollouts: the budget.

    Returns:
        the :class:`Curve` of the best candidate's distance.

    Raises:
        ImportError: ``cma`` is not installed.
    """
    try:
        import cma
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise ImportError("cma_es needs the cma package: pip install cma") from exc
    _check_positive("sigma0", sigma0)
    _check_positive("tolerance", tolerance)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    run = _Counter(env, max_rollouts)
    x0 = np.asarray(env.reset(), dtype=np.float64)
    options: dict[str, Any] = {"seed": seed + 1, "verbose": -9, "tolfun": 0.0, "tolx": 0.0, "tolfunhist": 0.0}
    if popsize is not None:
        options["popsize"] = popsize
    if run.limits is not None and np.all(np.isfinite(run.limits)):
        options["bounds"] = [list(run.limits[:, 0] + 1.0), list(run.limits[:, 1] - 1.0)]
    strategy = cma.CMAEvolutionStrategy(x0, sigma0, options)
    best = run.distances[0]
    while not run.exhausted and best >= tolerance:
        candidates = strategy.ask()
        values = []
        for candidate in candidates:
            if run.exhausted:
                break
            distance = float(env.distance(run.measure(np.asarray(candidate))))
            values.append(distance)
            if distance < best:
                best = distance
                run.record(best)
        if len(values) < len(candidates):
            break
        strategy.tell(candidates, values)
    if run.rollouts[-1] != run.count:
        run.record(best)
    return run.curve(f"CMA-ES (population {strategy.popsize})")
