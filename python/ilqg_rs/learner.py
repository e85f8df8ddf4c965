"""The Python face of the learner: the Rust state machine plus saving and loading.

The iteration itself lives in Rust (``ilqg_rs._core.Learner``); this subclass adds what
belongs to Python: files. A saved learner is a JSON document of plain numbers (exact: Python
writes floats with round-trip precision), versioned, safe to load, readable by eye. Saving
replaces the file at once (a crash while writing leaves the previous one); loading checks
every field and refuses anything else with a ``ValueError`` naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import numpy as np

from ilqg_rs import _core
from ilqg_rs._json import from_json, to_json

_FORMAT = "ilqg_rs.Learner"


@dataclasses.dataclass(frozen=True)
class LearnerResult:
    """What a learner has found so far (:attr:`Learner.result`), in the spirit of pycma's
    ``CMAEvolutionStrategy.result``.

    Attributes:
        controller: the controller kept (with the line search: the best one measured
            noise-free; it carries the learner's envelope, if any).
        mean_actions: its noise-free commands ``(T, m)`` from the start ``x0``: along the
            kept controller's noise-free rollout where the learner has it (the "task" model),
            else taking each action as the next state (``mean_actions[-1]`` is then the pose
            it ends at). Where neither holds (``m != n`` with a scalar-cost model) only the
            first command is known: ``(1, m)``.
        cost: its noise-free score (``c_T``, or ``sum_t w_t c_t`` with ``score="total"``) as
            last measured; None before the line search measured one.
        distance: its final distance (mm) where the learner knows it: the "task" model, from
            the noise-free tool points it kept (the mean distance of the tool points to
            ``targets``); None for the scalar-cost models (``ilqg_rs.learn``'s ``History``
            has the distances).
        iterations: completed iterations.
        rollouts: rollouts the learner was told about: every batch and every noise-free
            evaluation (``ilqg_rs.learn``'s confirmation rollouts are counted in its
            ``History.rollouts`` only).
        epsilon: the current KL bound.
    """

    controller: _core.LinearGaussian
    mean_actions: np.ndarray
    cost: float | None
    distance: float | None
    iterations: int
    rollouts: int
    epsilon: float

    def __repr__(self) -> str:
        cost = "None" if self.cost is None else f"{self.cost:.6g}"
        distance = "None" if self.distance is None else f"{self.distance:.6g} mm"
        return (
            f"LearnerResult(distance={distance}, cost={cost}, iterations={self.iterations}, "
            f"rollouts={self.rollouts}, epsilon={self.epsilon:.3g})"
        )


class Learner(_core.Learner):
    """KL-constrained iLQG on locally fitted models, driven by batches of rollouts.

    ``Learner(x0, horizon=None, n_samples=None, cov_ini=1.0, epsilon=1e4,
    step_rule="line_search", cost_model="state", seed=None, u0=None, ridge=1e-6, psd=True,
    margin=0.0, line_search_factors=None, line_search_grow=None, score=None, targets=None,
    v=0.1, alpha=1e-7, exploration_distance=100.0, bounds=None, bound_margin=1.0,
    envelope=None, reuse=None, reuse_width=None, min_samples=None, noisy_measurements=False,
    secant=None, horizon_cost=None, action_unit=None)``

    Args:
        x0: the start state ``(n,)`` (degrees for the iiwa).
        horizon, n_samples: ``T`` and ``N``; None takes the recommended values of the cost model
            (``"state"``/``"state_action"``: T = 3, ``"task"``: T = 1) and of the problem's
            sizes n and m (for the iiwa's 7 joints N = 40, or 60 on noisy measurements, and
            8 or 9 for ``"task"``). A batch too small for the fits is refused here.
        cov_ini: the initial exploration variance ``S_t = cov_ini U^2``, ``U`` the action units
            (degrees² on the iiwa).
        epsilon: the initial KL bound.
        step_rule: ``"line_search"`` (default, measured best), ``"paper"`` or ``"gps"``.
        cost_model: ``"state"`` (the paper's quadratic fit of the measured cost in ``x``),
            ``"state_action"`` (in ``[x; u]``, ridge by GCV) or ``"task"`` (Gauss-Newton model
            of the known distance cost through regressed tool points; needs ``targets``).
        seed: the noise stream (``sample_noise``); None draws one, kept in ``seed``.
        u0: the initial mean command ``(m,)``; None means ``x0`` ("no move").
        ridge: the relative ridge of the regressions; psd: project fitted Hessians on the PSD cone.
        margin: the line search keeps a candidate only if it beats the current noise-free score
            by more than this (on a real arm: the measurement noise).
        line_search_factors, line_search_grow: candidate epsilons ``eps * factors`` and, while
            ``eps < epsilon``, ``min(grow * eps, epsilon)`` first; None takes the cost model's
            recommended values.
        score: ``"final"`` (the final cost ``c_T``) or ``"total"`` (the objective
            ``sum_t w_t c_t``); None follows ``horizon_cost``.
        targets: ``(P, 3)`` target points of the task model (mm); v, alpha: its distance cost.
        exploration_distance: the task model resets ``S = cov_ini min(1, d / this)^2 I`` after
            each accepted step (0 disables it).
        bounds: ``(m, 2)`` rows ``[low, high]`` of the commands (joint limits); the mean commands
            of every new controller stay ``bound_margin`` inside them. ``ilqg_rs.learn`` sets
            them from ``env.joint_limits`` when they are None.
        envelope: an ``ilqg_rs.SafetyEnvelope``: every controller the learner hands out
            (``controller``, ``candidates``) applies it in ``act``, and the mean commands stay
            inside its box (``max_step`` and ``max_distance`` too) at each step.
        reuse, reuse_width, min_samples: sample reuse: the last 8 batches' worth of samples (the
            batches, the evaluated rollouts and those ``observe`` is given) join every fit, a
            past sample weighing ``reuse * exp(-rho / (2 reuse_width^2))`` (rho: the squared
            distance of its actions from the current controller's, in action units), and the
            next batch needs only ``batch_size`` samples (at least ``min_samples``). None takes
            the recommended values (``reuse`` 1 for ``"task"``, 0 = off otherwise; width 3;
            3 samples).
        noisy_measurements: the costs and states told are noisy measurements (``ilqg_rs.learn``
            sets it for an environment that does not declare exact ones): a recommended
            ``n_samples`` is then the one for noisy measurements. A settable property too.
        secant: the "task" model's secant steps: after an accepted step, steps on the last
            fit's model corrected along the move, one noise-free rollout each (a single
            candidate in ``candidates``), before the next batch. None: on for "task".
        horizon_cost: the objective ``sum_t w_t c_t`` over the horizon: ``"final"`` (None,
            default: the cost at its end, what success is judged by), ``"sum"`` (every step
            alike) or ``T+1`` weights. Settable before the first ``tell``.
        action_unit: the unit of each action (a number, or ``(m,)``) in which ``cov_ini``,
            ``bound_margin`` and ``reuse_width`` are measured; None: 1 each, and
            ``ilqg_rs.learn`` takes the environment's (declared, or from the action range).
            Settable before the first ``tell``.

    Protocol (``ilqg_rs.learn`` runs it for you):

    0. with sample reuse, a rollout known without a batch, such as the start pose's when
       commanding it keeps the arm there, may be given to ``learner.observe(states, actions,
       costs, tool_points)``: it joins the next fit, and the batch needs one sample less;
    1. roll out ``learner.controller`` ``N = learner.batch_size`` times with noise
       ``learner.sample_noise()`` ``(N, T, m)`` and call ``learner.tell(states (N, T+1, n),
       actions (N, T, m), costs (N, T+1))`` (the task model also takes ``tool_points
       (N, T+1, P, 3)``);
    2. with ``step_rule="line_search"``, run ``learner.candidates`` once each without noise,
       in order, until ``learner.evaluation_complete(costs)`` says enough, and call
       ``learner.evaluate(costs (C, T+1))`` (the task model also takes their ``states`` and
       ``tool_points``);
    3. the task model with secant steps: while ``learner.awaits_evaluation``, run its single
       candidate without noise and ``evaluate`` it the same way (or drop it with
       ``learner.end_secant_steps()``, e.g. at the goal); then the next batch.

    Pickling and ``copy.deepcopy`` round-trip exactly; ``save``/``load`` write JSON.
    """

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the whole learner state to ``path`` (JSON).

        The document goes to a temporary file next to ``path`` that then replaces it: an
        interrupted save leaves the previous file (or none), never a torn one.
        """
        text = json.dumps({"format": _FORMAT, "state": to_json(self.__getstate__())}, allow_nan=False)
        temporary = f"{os.fspath(path)}.{os.getpid()}.tmp"
        try:
            with open(temporary, "w", encoding="utf-8") as handle:
                handle.write(text)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temporary, path)
        except BaseException:
            if os.path.exists(temporary):
                os.unlink(temporary)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Learner:
        """Reads a learner written by ``save``; every field is checked.

        Raises:
            OSError: the file cannot be read (``FileNotFoundError``, ...).
            ValueError: the file is not a saved learner (not UTF-8, not JSON, another
                format, missing or unknown entries) or its state is not a valid one (an
                unknown version, a bad field, parts that disagree): the message names the
                file and what is wrong.
        """
        state = _read_state(path)
        learner = cls.__new__(cls, [0.0])  # every field, x0 included, comes from the state
        try:
            learner.__setstate__(state)
        except ValueError as error:
            raise ValueError(f"path: {os.fspath(path)!r} holds no valid learner: {error}") from None
        return learner

    # ---------------------------------------------------------------- pycma's conveniences

    @property
    def result(self) -> LearnerResult:
        """The controller kept, its noise-free score and (task model) distance, and the
        iterations and rollouts used: a :class:`LearnerResult`."""
        controller = self.controller
        x = np.asarray(self.x0, dtype=np.float64)
        reference = self.reference
        states = None if reference is None else np.asarray(reference[0], dtype=np.float64)
        actions = []
        for t in range(self.horizon):
            if states is not None:
                x = states[t]  # the kept controller's noise-free rollout
            elif t > 0 and self.action_dim != self.state_dim:
                break  # the states after the first step are the environment's, not known here
            u = np.asarray(controller.act(t, x), dtype=np.float64)
            actions.append(u)
            if states is None:
                x = u  # the action is the next state (the iiwa's convention)
        return LearnerResult(
            controller=controller,
            mean_actions=np.array(actions),
            cost=self.baseline_cost,
            distance=self._known_distance(),
            iterations=self.iteration,
            rollouts=self.rollouts,
            epsilon=self.epsilon,
        )

    def stop(
        self,
        *,
        tolerance: float | None = None,
        max_iterations: int | None = None,
        max_rollouts: int | None = None,
        max_cost: float | None = None,
    ) -> dict[str, Any]:
        """Why learning should stop now, as pycma's ``stop()``: a dict of the criteria met
        (empty, so false, while learning should go on).

        Always checked: ``"epsilon_floor"``, the KL bound has reached its floor after repeated
        rejections (``ilqg_rs.EPSILON_MIN``: smaller steps change nothing), and
        ``"failed_steps"``, the last ``ilqg_rs.MAX_FAILED_STEPS`` steps failed on their
        batch's numbers (a fit or the eta search; ``Update.failure`` says why). The others only
        when given:

        Args:
            tolerance: mm; met when the learner knows its distance (:attr:`result`) and it is
                below. On noisy measurements ``ilqg_rs.learn`` confirms a success by repeated
                rollouts first: prefer its ``History.converged``.
            max_iterations: met once this many iterations are done.
            max_rollouts: met once this many rollouts were told.
            max_cost: met when the noise-free score kept is below (the scalar-cost models'
                counterpart of ``tolerance``: with the distance cost, ``distance_cost(tol)``).

        Returns:
            criterion -> the value that met it, e.g. ``{"tolerance": 0.1}``. Nothing is
            reported while line search candidates await ``evaluate``.

        Raises:
            ValueError: a criterion that is not a positive number.
        """
        for name, value in (("tolerance", tolerance), ("max_cost", max_cost)):
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
            ):
                raise ValueError(f"{name}: expected a finite number or None, got {value!r}")
        if tolerance is not None and tolerance <= 0:
            raise ValueError(f"tolerance: expected a distance > 0 (mm), got {tolerance!r}")
        for name, count in (("max_iterations", max_iterations), ("max_rollouts", max_rollouts)):
            if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
                raise ValueError(f"{name}: expected a positive integer or None, got {count!r}")
        met: dict[str, Any] = {}
        if self.candidates:
            return met  # an iteration is half done: evaluate() first
        if self.epsilon <= _core.EPSILON_MIN:
            met["epsilon_floor"] = _core.EPSILON_MIN
        if self.failed_steps >= _core.MAX_FAILED_STEPS:
            met["failed_steps"] = self.failed_steps
        if tolerance is not None:
            distance = self._known_distance()
            if distance is not None and distance < tolerance:
                met["tolerance"] = tolerance
        if max_iterations is not None and self.iteration >= max_iterations:
            met["max_iterations"] = max_iterations
        if max_rollouts is not None and self.rollouts >= max_rollouts:
            met["max_rollouts"] = max_rollouts
        if max_cost is not None and self.baseline_cost is not None and self.baseline_cost < max_cost:
            met["max_cost"] = max_cost
        return met

    def _known_distance(self) -> float | None:
        """The kept controller's final distance from the task model's reference rollout."""
        reference = self.reference
        targets = self.targets
        if reference is None or targets is None:
            return None
        points = np.asarray(reference[1], dtype=np.float64)[-1]
        return float(np.mean(np.linalg.norm(points - np.asarray(targets), axis=1)))


def _read_state(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``state`` of a saved learner's document, or a ``ValueError`` naming the file."""
    name = os.fspath(path)

    def refuse(reason: str) -> ValueError:
        return ValueError(f"path: {name!r} is not a saved ilqg_rs.Learner: {reason}")

    with open(path, "rb") as handle:
        data = handle.read()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise refuse(f"not UTF-8 text (byte {error.start})") from None
    try:
        document = json.loads(text)
    except json.JSONDecodeError as error:
        raise refuse(f"not JSON ({error.msg} at line {error.lineno}, column {error.colno})") from None
    except RecursionError:
        raise refuse("nested too deeply") from None
    if not isinstance(document, dict):
        raise refuse(f"expected a JSON object, got {type(document).__name__}")
    if document.get("format") != _FORMAT:
        raise refuse(f"'format' is {document.get('format')!r}, expected {_FORMAT!r}")
    if set(document) != {"format", "state"}:
        missing, unknown = {"format", "state"} - set(document), set(document) - {"format", "state"}
        raise refuse(f"missing {sorted(missing)}" if missing else f"unknown entries {sorted(unknown)}")
    try:
        state = from_json(document["state"])
    except ValueError as error:
        raise refuse(str(error)) from None
    except RecursionError:
        raise refuse("nested too deeply") from None
    if not isinstance(state, dict):
        raise refuse(f"'state' is {type(state).__name__}, expected a JSON object")
    return state
