"""The Rust core of ilqg_rs (``src/python.rs``, built by maturin as ``ilqg_rs._core``).

Notation: state ``x`` (n), action ``u`` (m), ``z = [x; u]`` (n+m), horizon ``T``,
samples ``N``, line search candidates ``C``, tool points ``P``.

Array arguments go through ``numpy.asarray(..., dtype=float64)`` (lists and integer arrays
are accepted) and are checked for shape and finiteness; a wrong shape or a NaN/Inf raises
``ValueError`` naming the argument, e.g. ``"states: expected (N, T+1, n) = (40, 4, 7), got
(40, 3, 7)"``. Arrays returned are new C-order float64 arrays (copies: changing them does not
change the object they came from).

Hand-written; checked against the binary by ``python -m mypy.stubtest ilqg_rs._core
--allowlist .mypy-stubtest-allowlist``.
"""

from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar, Final, Literal, TypeAlias, final

import numpy as np
from numpy.typing import ArrayLike, NDArray
from typing_extensions import Self, disjoint_base

__all__ = [
    "LinearGaussian",
    "LocalModel",
    "SafetyEnvelope",
    "Update",
    "Learner",
    "fit",
    "backward",
    "kl_divergence",
    "solve_eta",
    "state_marginals",
    "expected_cost",
    "distance_cost",
    "_rebuild_linear_gaussian",
    "_rebuild_local_model",
    "NotPositiveDefinite",
    "EtaSearchError",
    "EnvelopeViolation",
    "ETA_MIN",
    "ETA_MAX",
    "MAX_FAILED_STEPS",
    "EPSILON_MIN",
    "DEFAULT_ALPHA",
    "DEFAULT_V",
    "LEARNER_DEFAULTS",
]

_Array: TypeAlias = NDArray[np.float64]
_CostModel: TypeAlias = Literal["state", "state_action", "task"]
_StepRule: TypeAlias = Literal["paper", "gps", "line_search"]
_Score: TypeAlias = Literal["final", "total"]
_EnvelopeMode: TypeAlias = Literal["clip", "refuse"]

ETA_MIN: Final = 1e-08
"""Smallest eta the eta search tries (it grows eta by 10 from here until Q_uu is PD)."""
ETA_MAX: Final = 1e16
"""Largest eta the eta search tries; a large eta returns (nearly) the old controller."""
MAX_FAILED_STEPS: Final = 3
"""A driver ends a run after this many steps in a row that failed on their batch's numbers
(``Learner.failed_steps``; ``Update.failure`` says why)."""
EPSILON_MIN: Final = 1e-06
"""The smallest KL bound the line search goes down to after rejections (the KL's rounding
noise: a smaller bound changes nothing)."""
DEFAULT_V: Final = 0.1
"""The paper's ``v`` of the distance cost ``l(d) = d^2 + v log(d^2 + alpha)``."""
DEFAULT_ALPHA: Final = 1e-7
"""The paper's ``alpha`` of the distance cost."""
LEARNER_DEFAULTS: Final[dict[str, float | int | bool | str]]
"""The ``Learner`` constructor's fixed defaults, argument name -> value (the core's one table;
a copy: changing it changes nothing). The defaults that follow the cost model and the problem
(``horizon``, ``n_samples``, the line search, ``reuse``, ``secant``, ...) are ``None`` in the
signature, decided by the core; ``reuse_width`` and ``min_samples`` too, whose values are here."""

class NotPositiveDefinite(ValueError):
    """Q_uu of the backward pass is not positive definite for this eta.

    Raised by ``backward`` at the given eta, and by ``solve_eta``/``Learner.tell`` when no
    eta up to ``ETA_MAX`` gives a PD Q_uu. A subclass of ``ValueError``.

    Attributes (set when raised by the core, absent on an instance made by hand):
        step: the time step t (0 <= t < T) whose Q_uu has no Cholesky factor.
        eta: the eta tried.
    """

    step: int
    eta: float

class EtaSearchError(RuntimeError):
    """The eta search found no eta meeting the KL bound: even at ``eta = ETA_MAX`` the
    step's KL exceeds ``1.1 epsilon``. A subclass of ``RuntimeError``."""

class EnvelopeViolation(ValueError):
    """A command outside the safety envelope was refused (``mode="refuse"``), or no command
    is allowed at all: a joint's allowed box is empty (the arm is farther than ``max_step``
    from the range the limits and ``max_distance`` allow). A subclass of ``ValueError``.

    Attributes (set when raised by the core, absent on an instance made by hand):
        joint: the index i (0 <= i < m) of the first offending joint.
        value: the command for that joint (the task's units, degrees for the iiwa).
        allowed: ``(lo, hi)``, that joint's allowed box (``lo > hi`` when empty).
    """

    joint: int
    value: float
    allowed: tuple[float, float]

@final
class SafetyEnvelope:
    """The safety envelope every command for an arm passes: joint limits (margin included),
    maximum change per step and maximum distance from a center (the start pose).

    For a command ``u`` (the next joint target) at the current joints ``x``, the allowed box
    of joint i is ``[low_i, high_i] ∩ [x_i - max_step_i, x_i + max_step_i] ∩
    [center_i - max_distance_i, center_i + max_distance_i]`` (the last two only when given).
    ``mode="clip"`` clamps a command into the box, ``mode="refuse"`` raises
    ``EnvelopeViolation`` instead. An empty box, and NaN/Inf in ``u`` or ``x``, are errors in
    either mode: nothing passes unchecked. Without a ``max_step`` the state ``x`` may be any
    state (n,): a box, and a distance from a fixed center, bound torques as well as joint
    targets; with one, ``x`` is the joints (m,).

    ``SafetyEnvelope(low, high, max_step=None, center=None, max_distance=None, mode="clip")``
    with ``low``, ``high`` (m,) (``low < high``), ``max_step`` (m,) (>= 0), ``center`` (m,)
    and ``max_distance`` (m,) (>= 0), in the task's units (degrees for the iiwa); ``center``
    is required exactly when ``max_distance`` is given. Each may be a number, broadcast to
    the m of the arrays (at least one argument must be an array). Immutable; compares equal
    by value (hence unhashable), pickles exactly.

    Raises:
        ValueError: sizes that differ, NaN/Inf, ``low >= high``, a negative ``max_step`` or
            ``max_distance``, ``center`` without ``max_distance`` (or the reverse), an
            unknown ``mode``, or no array to give m.
    """

    __hash__: ClassVar[None]  # type: ignore[assignment]
    def __new__(
        cls,
        low: ArrayLike,
        high: ArrayLike,
        max_step: ArrayLike | None = None,
        center: ArrayLike | None = None,
        max_distance: ArrayLike | None = None,
        mode: _EnvelopeMode = "clip",
    ) -> Self: ...
    @property
    def low(self) -> _Array:
        """Lower joint limits, margin included, (m,)."""
    @property
    def high(self) -> _Array:
        """Upper joint limits, margin included, (m,)."""
    @property
    def max_step(self) -> _Array | None:
        """Maximum ``|u - x|`` per joint, (m,), or None."""
    @property
    def center(self) -> _Array | None:
        """The center of ``max_distance`` (the start pose), (m,), or None."""
    @property
    def max_distance(self) -> _Array | None:
        """Maximum ``|u - center|`` per joint, (m,), or None."""
    @property
    def mode(self) -> _EnvelopeMode:
        """``"clip"`` or ``"refuse"``."""
    @property
    def dim(self) -> int:
        """m, the number of joints."""
    def apply(self, u: ArrayLike, x: ArrayLike) -> _Array:
        """The commands brought into the envelope (a new array).

        Args:
            u: one command (m,) or a batch (B, m).
            x: the current joints, the same shape as ``u`` (with a ``max_step``), or any
                state (n,) or (B, n).

        Returns:
            ``u`` clipped into the allowed box (``mode="clip"``), or ``u`` unchanged when
            inside (``mode="refuse"``), same shape.

        Raises:
            EnvelopeViolation: a command outside (``mode="refuse"``), or an empty box.
            ValueError: a wrong shape, NaN/Inf in ``u`` or ``x``.
        """
    def contains(self, u: ArrayLike, x: ArrayLike) -> bool | NDArray[np.bool_]:
        """Whether the commands lie in the envelope at the current joints (any state without a
        ``max_step``): a bool for ``u`` (m,), a bool array (B,) for (B, m). False where a box is
        empty.

        Raises:
            ValueError: a wrong shape, NaN/Inf in ``u`` or ``x``.
        """
    def __reduce__(self) -> tuple[type[SafetyEnvelope], tuple[Any, ...]]: ...
    def __eq__(self, value: object, /) -> bool: ...

@final
class LinearGaussian:
    """Time-varying linear-Gaussian controller ``u_t ~ N(K_t x_t + k_t, cov_t)``,
    ``t = 0..T-1``.

    ``LinearGaussian(K, k, cov)`` with gains ``K`` (T, m, n), offsets ``k`` (T, m) and
    covariances ``cov`` (T, m, m); T, m, n >= 1. Immutable; compares equal by value
    (hence unhashable), pickles and deep-copies exactly.

    A controller may carry a ``SafetyEnvelope`` (``with_envelope``; those of an enveloped
    ``Learner`` do): ``act`` then passes every action through it, with ``x`` as the
    current joints. A plain ``LinearGaussian(K, k, cov)`` has none.

    Raises:
        ValueError: a wrong shape, NaN/Inf, or a ``cov[t]`` that is not symmetric or not
            positive definite.
    """

    __hash__: ClassVar[None]  # type: ignore[assignment]
    def __new__(cls, K: ArrayLike, k: ArrayLike, cov: ArrayLike) -> Self: ...
    @property
    def K(self) -> _Array:
        """Gains K, (T, m, n)."""
    @property
    def k(self) -> _Array:
        """Offsets k, (T, m)."""
    @property
    def cov(self) -> _Array:
        """Covariances S, (T, m, m), symmetric positive definite."""
    @property
    def sqrt_cov(self) -> _Array:
        """Triangular square roots A with ``A A' = cov``, (T, m, m): ``act()`` adds
        ``A @ noise``."""
    @property
    def horizon(self) -> int:
        """T, the number of time steps."""
    @property
    def state_dim(self) -> int:
        """n, the state dimension."""
    @property
    def action_dim(self) -> int:
        """m, the action dimension."""
    @property
    def envelope(self) -> SafetyEnvelope | None:
        """The safety envelope ``act`` applies, or None."""
    def with_envelope(self, envelope: SafetyEnvelope | None) -> LinearGaussian:
        """A copy carrying ``envelope`` (None: a copy without one).

        Raises:
            ValueError: the envelope has not m joints, or ``m != n`` (the envelope needs the
                state to be the joints).
        """
    def act(self, t: int, x: ArrayLike, noise: ArrayLike | None = None) -> _Array:
        """Action ``K_t x + k_t + A_t noise`` at step ``t``, passed through the envelope
        (if any) with ``x`` as the current joints.

        Args:
            t: time step, ``0 <= t < T``.
            x: one state (n,) or a batch of states (B, n).
            noise: standard normal noise of the same leading shape, (m,) or (B, m); None
                gives the mean action ``K_t x + k_t``.

        Returns:
            The action (m,) for x (n,), or the actions (B, m) for x (B, n).

        Raises:
            IndexError: ``t`` outside ``0 <= t < T``.
            TypeError: ``t`` is not an integer (Python or NumPy).
            EnvelopeViolation: the envelope refuses an action (``mode="refuse"``) or allows
                none (an empty box).
            ValueError: a wrong shape or NaN/Inf in ``x`` or ``noise``, or an action beyond
                float64.
        """
    def __reduce__(self) -> tuple[Callable[[dict[str, Any]], LinearGaussian], tuple[dict[str, Any]]]: ...
    def __eq__(self, value: object, /) -> bool: ...

@final
class LocalModel:
    """Local linear-Gaussian dynamics and quadratic cost in absolute coordinates.

    * dynamics ``x_{t+1} = F_t z_t + f_t + w_t``, ``w_t ~ N(0, dyn_cov_t)``, ``t = 0..T-1``;
    * stage cost ``1/2 z' C_t z + c_t' z`` (``C_t = cost_zz[t]``, ``c_t = cost_z[t]``),
      final cost ``1/2 x' final_xx x + final_x' x``;
    * start distribution ``x_0 ~ N(x0_mean, x0_cov)``.

    Usually returned by ``fit``; ``LocalModel(F, f, dyn_cov, cost_zz, cost_z, final_xx,
    final_x, x0_mean, x0_cov)`` builds one by hand with F (T, n, n+m), f (T, n),
    dyn_cov (T, n, n), cost_zz (T, n+m, n+m), cost_z (T, n+m), final_xx (n, n),
    final_x (n,), x0_mean (n,), x0_cov (n, n); T, n, m >= 1. Immutable; compares equal by
    value (hence unhashable), pickles exactly.

    Raises:
        ValueError: a wrong shape, NaN/Inf, a non-symmetric ``cost_zz[t]``/``final_xx``,
            or a ``dyn_cov[t]``/``x0_cov`` that is not symmetric positive semi-definite.
    """

    __hash__: ClassVar[None]  # type: ignore[assignment]
    def __new__(
        cls,
        F: ArrayLike,
        f: ArrayLike,
        dyn_cov: ArrayLike,
        cost_zz: ArrayLike,
        cost_z: ArrayLike,
        final_xx: ArrayLike,
        final_x: ArrayLike,
        x0_mean: ArrayLike,
        x0_cov: ArrayLike,
    ) -> Self: ...
    @property
    def F(self) -> _Array:
        """Dynamics matrices F, (T, n, n+m)."""
    @property
    def f(self) -> _Array:
        """Dynamics offsets f, (T, n)."""
    @property
    def dyn_cov(self) -> _Array:
        """Residual covariance of the dynamics, (T, n, n)."""
    @property
    def cost_zz(self) -> _Array:
        """Stage cost Hessians C_t, (T, n+m, n+m)."""
    @property
    def cost_z(self) -> _Array:
        """Stage cost linear terms c_t, (T, n+m)."""
    @property
    def final_xx(self) -> _Array:
        """Final cost Hessian, (n, n)."""
    @property
    def final_x(self) -> _Array:
        """Final cost linear term, (n,)."""
    @property
    def x0_mean(self) -> _Array:
        """Mean of the start state, (n,)."""
    @property
    def x0_cov(self) -> _Array:
        """Covariance of the start state, (n, n)."""
    @property
    def cost_r2(self) -> _Array | None:
        """R² of each per-step cost fit, (T,); None for a model built by hand."""
    @property
    def cost_rmse(self) -> _Array | None:
        """RMS residual of each per-step cost fit, (T,); None for a model built by hand."""
    @property
    def horizon(self) -> int:
        """T, the number of time steps."""
    @property
    def state_dim(self) -> int:
        """n, the state dimension."""
    @property
    def action_dim(self) -> int:
        """m, the action dimension."""
    def __reduce__(self) -> tuple[Callable[[dict[str, Any]], LocalModel], tuple[dict[str, Any]]]: ...
    def __eq__(self, value: object, /) -> bool: ...

@final
class Update:
    """The record of one learning iteration, returned by ``Learner.tell`` and
    ``Learner.evaluate``. Read-only; not constructible from Python."""

    @property
    def iteration(self) -> int:
        """Iteration number (1 for the first update)."""
    @property
    def step_rule(self) -> _StepRule:
        """The learner's step rule."""
    @property
    def accepted(self) -> bool | None:
        """True/False once decided; None while line search candidates await evaluate()."""
    @property
    def epsilon(self) -> float:
        """Epsilon of the step taken (or attempted)."""
    @property
    def next_epsilon(self) -> float:
        """Epsilon for the next iteration."""
    @property
    def eta(self) -> float:
        """Eta of the step taken; before evaluate() or after a line search rejection the
        learner's last eta (0.0 if none)."""
    @property
    def kl(self) -> float:
        """KL of the step from the controller that sampled the batch (0.0 before evaluate()
        and after a line search rejection)."""
    @property
    def batch_cost(self) -> float:
        """Mean over the batch of the summed cost sum_t c_t."""
    @property
    def noise_free_cost(self) -> float | None:
        """Noise-free score of the controller kept (line search), if measured."""
    @property
    def rollouts(self) -> int:
        """Rollouts used by this iteration: batch plus noise-free evaluations."""
    @property
    def candidate_epsilons(self) -> list[float]:
        """Line search: the candidates' epsilons (C' values, without the current
        controller); empty for the other rules."""
    @property
    def candidate_costs(self) -> list[float]:
        """Line search: the noise-free scores of the evaluated candidates (without the
        current controller's); empty before evaluate() and for the other rules."""
    @property
    def selected(self) -> int | None:
        """Row of the costs passed to evaluate() whose controller is kept; None when the kept
        controller was not evaluated in this iteration."""
    @property
    def cost_r2(self) -> list[float]:
        """R² of each per-step cost fit of this iteration's batch (T values; empty when the
        paper rule recomputed a rejected step)."""
    @property
    def message(self) -> str:
        """A human-readable note on the step ("" when there is nothing to say)."""
    @property
    def failure(self) -> str | None:
        """Why the step failed on the batch's numbers (the eta search, a covariance not
        positive definite, a fit short of samples), when it did: the iteration was rejected,
        the controller and epsilon kept, the batch counted. None otherwise."""
    def to_dict(self) -> dict[str, Any]:
        """The fields as a dict (for pandas)."""

@disjoint_base
class Learner:
    """Iteration state of the method: controller, epsilon, eta and the step rule's memory.

    ``ilqg_rs.Learner`` (a Python subclass adding ``save``/``load``) is the public class.

    Protocol (``ilqg_rs.learn`` runs it):

    1. roll out ``controller`` N = ``batch_size`` times with noise ``sample_noise()``
       (N, T, m) and call ``tell(states (N, T+1, n), actions (N, T, m), costs (N, T+1))``;
    2. with ``step_rule="line_search"``, run each of ``candidates`` once without noise and
       call ``evaluate(costs (C, T+1))``.

    Args:
        x0: the start state (n,).
        horizon: T >= 1; None for the cost model's recommended value (3 for
            "state"/"state_action", 1 for "task").
        n_samples: N rollouts per batch, at least what the fits need for n states and m
            actions (``ValueError`` otherwise): the dynamics' ``m + 1`` (``n + m + 1`` for
            T > 1) and the "state" quadratic's ``1 + n + n(n+1)/2`` or the "task" model's
            ``n + 1``. None for the recommended value: the "state" quadratic's parameters and 4
            more (40 for 7 joints), "state_action" the same of its quadratic in ``[x; u]``,
            "task" its minimum (8 for 7 joints); on noisy measurements 5/3 of the parameters
            (60) and one more for "task" (9), see ``noisy_measurements``.
        cov_ini: the initial exploration covariance ``cov_ini * U^2`` (> 0), ``U`` the
            ``action_unit``: a variance in action units.
        epsilon: the initial KL bound epsilon_ini (> 0).
        step_rule: how epsilon adapts: "paper" (reject a worse batch, halve epsilon),
            "gps" (scale by predicted/actual improvement) or "line_search" (noise-free
            evaluation of several epsilons).
        cost_model: the quadratic cost model fitted to the batch: "state" (in x_t),
            "state_action" (in z_t, ridge by GCV) or "task" (Gauss-Newton model of the
            known distance cost through regressed tool points; needs ``targets``).
        seed: seed of ``sample_noise`` (0 <= seed < 2**64); None draws one.
        u0: the initial controller's offset ``k_t = u0`` (m,) (gains 0); None for ``x0``
            (so m = n: the action is the commanded state).
        ridge: relative diagonal ridge of the regressions (>= 0).
        psd: project the fitted cost Hessians on the PSD cone ("state"/"state_action").
        margin: line search: a candidate must beat the current noise-free score by more
            than this (>= 0).
        line_search_factors: line search: candidate epsilons as multiples of the current
            one (positive); None for the recommended (1, 1/4, 1/16, 1/64), or (1, 1/4) for "task".
        line_search_grow: line search: while epsilon < epsilon_ini, an extra first
            candidate ``min(grow * epsilon, epsilon_ini)`` (>= 1; 1 = none); None for the
            recommended 4, or 8 for "task".
        score: line search: a noise-free rollout's score, "final" (c_T) or "total"
            (the objective ``sum_t w_t c_t``); None follows ``horizon_cost`` ("final" for
            "final", else "total").
        targets: the target points (P, 3) of the "task" model.
        v: "task" model: v of the distance cost ``l(s) = s + v log(s + alpha)`` of the mean
            squared point distance s (>= 0).
        alpha: "task" model: alpha of that cost (> 0).
        exploration_distance: "task" model with the line search: after an accepted step
            the exploration covariance is reset to ``cov_ini min(1, d /
            exploration_distance)^2 I``, d the noise-free distance (>= 0; 0 = no reset).
        bounds: action bounds, an (m, 2) array of ``[low, high]`` rows (like
            ``env.joint_limits``); the mean actions of every new controller along the
            model's mean trajectory stay ``bound_margin`` inside them (joints the free step
            drives past a bound are pinned there by stiff penalties and the step re-solved).
            None: no bounds.
        bound_margin: the distance kept from the bounds, in action units (>= 0; checked only
            with ``bounds``).
        envelope: a ``SafetyEnvelope`` of the m actions (with a ``max_step``, m = n: the state
            is the joints), carried by every controller handed
            out (``controller``, ``candidates``), so their ``act`` keeps each action inside
            it; pass the actions actually executed to ``tell``. When ``bounds`` is None, the
            envelope's ``low``/``high`` are the bounds. Saved with the learner. None: no
            envelope.
        reuse: sample reuse: the last 8 batches' worth of samples (the batches, the
            evaluated rollouts and the observed ones) join every regression with the weight
            ``reuse * exp(-rho / (2 reuse_width**2))``, rho the squared distance of a
            sample's actions from those the current controller takes at its states (mean
            over steps); the next batch then needs only ``batch_size`` new samples
            (``n_samples`` less the whole part of the past's total weight, the rollouts
            counting for one sample at most, and at least ``min_samples``). >= 0, 0 = off;
            None for the recommended value (1 for "task", 0 for "state"/"state_action").
        reuse_width: sample reuse: the kernel's width in action units (degrees on the
            iiwa), the distance over which the model stays linear (> 0); None for 3.
        horizon_cost: the objective over the horizon, ``sum_t w_t c_t`` of the measured
            costs: "final" (None, the default: ``c_T`` alone, what success is judged by),
            "sum" (every step alike, the paper's iLQG objective) or T+1 weights ``>= 0``
            with some positive after t = 0. The fits model it, the step minimises it and the
            batch cost is its mean.
        action_unit: the unit of each action, a number or (m,) positive: ``cov_ini`` is a
            variance, ``bound_margin`` and ``reuse_width`` distances in it. None: 1 each (a
            degree for the iiwa); ``ilqg_rs.learn`` then takes the environment's
            (``ilqg_rs.environment.action_units``: declared, or 1/240 of each action's
            range).
        feedback: whether the controllers keep the LQR's feedback gains (True) or only its
            commands along the model's mean trajectory, as open-loop offsets (False). None:
            not given, they keep them; ``ilqg_rs.learn`` then drops them for the line search
            where the action is not the next state (``env.action_is_next_state`` false:
            torques, velocities):
            gains fitted from noise-free exploration are unconstrained where the batch did
            not go, drive the actions to their limits and leave the linear model.
        min_samples: sample reuse: the fewest new samples per batch (>= 2; at most
            ``n_samples`` are asked for); None for 3.
        noisy_measurements: whether the costs and states told are noisy measurements
            (``ilqg_rs.learn`` sets it for an environment that does not declare exact ones);
            a recommended ``n_samples`` follows it.
        secant: "task" model with the line search: after an accepted step, the model of the
            last fit corrected along the move (Broyden's rank-one update, the dynamics and
            the tool points' Jacobians) proposes the next step, a single candidate in
            ``candidates``; a step not kept corrects the model along its move too and is
            retried once at a quarter of the epsilon. Secant steps go on through two in a row
            that fall short (not kept, or leaving more than 0.8 of the distance); then the
            next iteration samples a batch (``learn`` also ends them at the tolerance, on
            noisy measurements at half of it). None for the recommended value (on for
            "task"; the other models have no tool points).

    Raises:
        ValueError: an out-of-range setting, an unknown name, a wrong shape or NaN/Inf,
            ``cost_model="task"`` without ``targets``, ``bounds`` narrower than
            ``2 * bound_margin``, or an ``envelope`` not of m = n joints.
        ValueError: also a ``horizon`` < 1, ``n_samples`` < 2, ``min_samples`` < 2, a
            negative ``reuse``, a ``reuse_width`` <= 0 or a ``seed`` outside
            ``0 <= seed < 2**64``.
        TypeError: a ``horizon``, ``n_samples``, ``min_samples`` or ``seed`` that is not an
            integer.
        MemoryError: a ``horizon`` or ``n_samples`` whose arrays exceed what the core allocates
            at once (2**28 numbers).

    Compares equal by value (hence unhashable); pickles and deep-copies exactly.
    """

    __hash__: ClassVar[None]  # type: ignore[assignment]
    def __new__(
        cls,
        x0: ArrayLike,
        horizon: int | None = None,
        n_samples: int | None = None,
        cov_ini: float = 1.0,
        epsilon: float = 1e4,
        step_rule: _StepRule = "line_search",
        cost_model: _CostModel = "state",
        seed: int | None = None,
        u0: ArrayLike | None = None,
        ridge: float = 1e-6,
        psd: bool = True,
        margin: float = 0.0,
        line_search_factors: Sequence[float] | None = None,
        line_search_grow: float | None = None,
        score: _Score | None = None,
        targets: ArrayLike | None = None,
        v: float = 0.1,
        alpha: float = 1e-7,
        exploration_distance: float = 100.0,
        bounds: ArrayLike | None = None,
        bound_margin: float = 1.0,
        envelope: SafetyEnvelope | None = None,
        reuse: float | None = None,
        reuse_width: float | None = None,
        min_samples: int | None = None,
        noisy_measurements: bool = False,
        secant: bool | None = None,
        horizon_cost: Literal["final", "sum"] | ArrayLike | None = None,
        action_unit: float | ArrayLike | None = None,
        feedback: bool | None = None,
    ) -> Self: ...
    @property
    def horizon_cost(self) -> Literal["final", "sum"] | _Array:
        """The objective over the horizon: "final", "sum" or the weights (T+1,); settable
        before the first ``tell`` (the score follows it)."""
    @horizon_cost.setter
    def horizon_cost(self, horizon_cost: Literal["final", "sum"] | ArrayLike) -> None: ...
    @property
    def cost_weights(self) -> _Array:
        """The weights (T+1,) of the measured costs c_0..c_T in the objective."""
    @property
    def action_unit(self) -> _Array:
        """The unit of each action (m,); settable (None: 1 each) before the first ``tell``."""
    @action_unit.setter
    def action_unit(self, unit: float | ArrayLike | None) -> None: ...
    @property
    def action_unit_given(self) -> bool:
        """Whether the action units were given or set, rather than the default of 1 each."""
    @property
    def feedback(self) -> bool:
        """Whether the controllers keep the LQR's feedback gains (else open-loop commands along
        the model's mean trajectory); settable (None: not given, they do) before the first
        ``tell``."""
    @feedback.setter
    def feedback(self, feedback: bool | None) -> None: ...
    @property
    def feedback_given(self) -> bool:
        """Whether ``feedback`` was given or set, rather than left to its default."""
    @property
    def failed_steps(self) -> int:
        """Steps in a row that failed on their batch's numbers (0 after one that did not)."""
    @property
    def controller(self) -> LinearGaussian:
        """The controller to sample the next batch from, (T, m, n), carrying the envelope."""
    @property
    def envelope(self) -> SafetyEnvelope | None:
        """The safety envelope every controller handed out carries, or None."""
    @property
    def candidates(self) -> list[LinearGaussian]:
        """Controllers (C of them) to run noise-free and pass to evaluate() (line search), in
        order; the first is the current controller while its noise-free score is unknown
        (``baseline_cost is None``). Empty when the learner expects a batch. Each carries
        the envelope."""
    @property
    def epsilon(self) -> float:
        """The current KL bound."""
    @property
    def eta(self) -> float | None:
        """Eta of the last step taken; None before the first."""
    @property
    def iteration(self) -> int:
        """Completed iterations (0 at the start)."""
    @property
    def rollouts(self) -> int:
        """Rollouts told so far (``tell`` and ``evaluate``): every batch and every noise-free
        evaluation of a candidate."""
    @property
    def seed(self) -> int:
        """The noise seed (the drawn one when none was given)."""
    @property
    def horizon(self) -> int:
        """T, the number of time steps."""
    @property
    def n_samples(self) -> int:
        """N, rollouts per batch (without sample reuse; with it, the first batch's)."""
    @property
    def reuse(self) -> float:
        """Sample reuse: the weight of a past sample the current controller could have drawn
        (0: off)."""
    @property
    def reuse_width(self) -> float:
        """Sample reuse: the kernel's width in action units."""
    @property
    def min_samples(self) -> int:
        """Sample reuse: the fewest new samples per batch."""
    @property
    def secant(self) -> bool:
        """Secant steps between batches ("task" model with the line search)."""
    @property
    def awaits_evaluation(self) -> bool:
        """Whether candidates await ``evaluate`` (after ``tell``, or a secant step proposed by
        ``evaluate``)."""
    def end_secant_steps(self) -> bool:
        """Drops a pending secant step (a driver that stops, e.g. at the goal); whether one was
        dropped. The candidates of a batch stay."""
    def restart(self, seed: int) -> None:
        """Begins anew with ``seed``: the initial controller, epsilon at ``epsilon_ini``, no step
        taken and no sample kept, as a new learner of the same settings (pending candidates are
        dropped); ``rollouts`` keeps counting. For a run stalled in a local minimum."""
    @property
    def noisy_measurements(self) -> bool:
        """Whether the measurements are noisy (``learn`` sets it for an environment that does
        not declare exact ones); setting it resizes a recommended ``n_samples`` (40 -> 60 for
        the scalar cost models) from the next batch on."""
    @noisy_measurements.setter
    def noisy_measurements(self, noisy: bool) -> None: ...
    @property
    def batch_size(self) -> int:
        """How many rollouts the next batch needs: ``n_samples``, less the reused samples'
        weight (the rollouts evaluated or observed count for one sample at most, together),
        but at least ``min_samples`` (``tell`` refuses a smaller batch then)."""
    @property
    def reuse_weights(self) -> _Array:
        """The weights of the kept past samples in the next fit (M,): the batches and the
        evaluated and observed rollouts, oldest first, samples in their order; empty without
        reuse or before the first batch or observation."""
    @property
    def cov_ini(self) -> float:
        """The initial exploration variance."""
    @property
    def epsilon_ini(self) -> float:
        """The initial KL bound (the ``epsilon`` argument)."""
    @property
    def step_rule(self) -> _StepRule:
        """The step rule."""
    @property
    def cost_model(self) -> _CostModel:
        """The cost model."""
    @property
    def ridge(self) -> float:
        """Relative ridge of the regressions."""
    @property
    def psd(self) -> bool:
        """Whether fitted cost Hessians are projected on the PSD cone."""
    @property
    def margin(self) -> float:
        """Line search: the improvement a candidate needs over the current score."""
    @property
    def line_search_factors(self) -> list[float]:
        """Line search: candidate epsilons as multiples of the current one."""
    @property
    def line_search_grow(self) -> float:
        """Line search: growth factor of the extra first candidate (1 = none)."""
    @property
    def score(self) -> _Score:
        """Line search: what a noise-free rollout is scored by."""
    @property
    def targets(self) -> _Array | None:
        """Target points (P, 3) of the "task" model, or None."""
    @property
    def bounds(self) -> _Array | None:
        """Action bounds as an (m, 2) array of ``[low, high]`` rows, or None.

        Settable, to an (m, 2) array (as the ``bounds`` argument) or None; applies from the
        next step on.

        Raises:
            ValueError: (on setting) a wrong shape, NaN/Inf, or bounds narrower than
                ``2 * bound_margin``.
        """
    @bounds.setter
    def bounds(self, bounds: ArrayLike | None) -> None: ...
    @property
    def bound_margin(self) -> float:
        """The distance the mean actions keep from ``bounds``."""
    @property
    def v(self) -> float | None:
        """v of the distance cost l(d) = d^2 + v log(d^2 + alpha) known to the "task" model;
        None without ``targets``."""
    @property
    def alpha(self) -> float | None:
        """alpha of that distance cost; None without ``targets``."""
    @property
    def exploration_distance(self) -> float | None:
        """Distance scale of the "task" model's exploration reset; None without
        ``targets``."""
    @property
    def state_dim(self) -> int:
        """n, the state dimension."""
    @property
    def action_dim(self) -> int:
        """m, the action dimension."""
    @property
    def x0(self) -> _Array:
        """The start state, (n,)."""
    @property
    def u0(self) -> _Array:
        """The initial controller's offset, (m,)."""
    @property
    def baseline_cost(self) -> float | None:
        """Noise-free score of the current controller (line search), once measured."""
    @property
    def reference(self) -> tuple[_Array, _Array] | None:
        """Noise-free rollout of the current controller kept by the "task" model:
        (states (T+1, n), tool points (T+1, P, 3)), or None."""
    def sample_noise(self, count: int | None = None) -> _Array:
        """Standard normal noise (count, T, m) for a batch, reproducible from the seed.

        Args:
            count: the number of rollouts N; None for ``batch_size``.

        Each call draws a new, independent block (the learner counts its draws).

        Raises:
            ValueError: a negative ``count``.
            TypeError: a ``count`` that is not an integer.
            MemoryError: ``count * T * m`` beyond what the core allocates at once (2**28).
        """
    def tell(
        self,
        states: ArrayLike,
        actions: ArrayLike,
        costs: ArrayLike,
        tool_points: ArrayLike | None = None,
    ) -> Update:
        """Takes a batch sampled from ``controller`` and takes a step (or, with the line
        search, proposes the candidates to evaluate).

        Args:
            states: (N, T+1, n), ``states[:, 0]`` the start states.
            actions: (N, T, m).
            costs: (N, T+1), ``costs[:, t]`` the measured cost of ``states[:, t]``.
            tool_points: (N, T+1, P, 3), required by the "task" model, ignored otherwise.

        Returns:
            The iteration's record; with the line search ``accepted`` is None and
            ``candidates`` awaits ``evaluate()``.

        Raises:
            RuntimeError: line search candidates await ``evaluate()``.
            ValueError: a wrong shape, NaN/Inf, missing ``tool_points`` for the "task"
                model, too few samples for the regressions, or (with sample reuse) fewer
                than ``batch_size``.
            NotPositiveDefinite: no eta up to ``ETA_MAX`` gives a PD Q_uu.
            EtaSearchError: no eta meets the KL bound.
        """
    def observe(
        self,
        states: ArrayLike,
        actions: ArrayLike,
        costs: ArrayLike,
        tool_points: ArrayLike | None = None,
    ) -> None:
        """Rollouts measured outside the learner's batches and evaluations (the start pose's,
        known without moving; those of an earlier run) join the reused samples of the next
        fits, weighted like the others; together with the evaluated rollouts they spare the
        next batch one sample at most. ``learn`` observes the start pose's rollout before the
        first batch; ``evaluate`` keeps its rollouts itself.

        Args:
            states: (N, T+1, n).
            actions: (N, T, m), as commanded.
            costs: (N, T+1), ``costs[:, t]`` the measured cost of ``states[:, t]``.
            tool_points: (N, T+1, P, 3), required by the "task" model.

        Raises:
            ValueError: sample reuse is off (``reuse = 0``), a wrong shape, NaN/Inf, or
                missing ``tool_points`` for the "task" model.
        """
    def evaluate(
        self,
        costs: ArrayLike,
        states: ArrayLike | None = None,
        tool_points: ArrayLike | None = None,
    ) -> Update:
        """Takes the noise-free costs of the first C of ``candidates`` and completes a line
        search iteration: keeps the best candidate if it beats the current controller's
        score by more than ``margin``, else keeps the controller and divides epsilon by 256.

        Args:
            costs: (C, T+1), row i the noise-free rollout of ``candidates[i]``; C may stop
                short of ``len(candidates)`` (see ``evaluation_complete``) but must include
                at least one candidate besides the current controller.
            states: (C, T+1, n) of those rollouts, required by the "task" model.
            tool_points: (C, T+1, P, 3) of those rollouts, required by the "task" model.
                ``states`` and ``tool_points`` are used only when both are given; with sample
                reuse the rollouts then join the reused samples (as ``observe`` would).

        Returns:
            The iteration's record, ``accepted`` True or False.

        Raises:
            RuntimeError: nothing awaits evaluation (call ``tell`` first).
            ValueError: a wrong number of rows or shape, NaN/Inf, or missing states/tool
                points for the "task" model. The candidates stay pending.
        """
    def evaluation_complete(self, costs: ArrayLike) -> bool:
        """Whether the noise-free costs (C, T+1) of the first C candidates suffice: all are
        evaluated, or the score rose again after an improvement (smaller steps would not
        win). An empty (0, T+1) array is allowed.

        Raises:
            RuntimeError: nothing awaits evaluation.
            ValueError: a wrong shape, more rows than candidates, or NaN/Inf.
        """
    def remeasure_baseline(self) -> None:
        """Forgets the noise-free score of the current controller: the next line search
        measures it again (it is then the first of ``candidates``). On noisy measurements the
        kept score won a comparison and is lucky more often than not.

        Raises:
            RuntimeError: candidates await evaluation.
        """
    def __getnewargs__(self) -> tuple[_Array]: ...
    def __getstate__(self) -> dict[str, Any]:
        """The whole state as a dict of plain values and arrays (versioned)."""
    def __setstate__(self, state: Mapping[str, Any]) -> None:
        """Replaces the whole state by one from ``__getstate__``.

        Reads state versions 1 (no envelope) and 2.

        Raises:
            ValueError: an unknown state version, a missing entry or inconsistent arrays.
        """
    def __eq__(self, value: object, /) -> bool: ...

def fit(
    states: ArrayLike,
    actions: ArrayLike,
    costs: ArrayLike,
    cost_model: _CostModel = "state",
    ridge: float = 1e-6,
    psd: bool = True,
    *,
    tool_points: ArrayLike | None = None,
    targets: ArrayLike | None = None,
    v: float = 0.1,
    alpha: float = 1e-7,
    reference_states: ArrayLike | None = None,
    reference_points: ArrayLike | None = None,
    weights: ArrayLike | None = None,
) -> LocalModel:
    """Fits the local model on a batch: per-step ridge regressions of the dynamics and a
    quadratic model of the measured cost.

    Args:
        states: (N, T+1, n).
        actions: (N, T, m).
        costs: (N, T+1), ``costs[:, t]`` the measured cost of ``states[:, t]``.
        cost_model: "state" (quadratic in x_t fitted to c_t, t = 1..T), "state_action"
            (quadratic in z_t fitted to c_{t+1}, ridge by GCV) or "task" (Gauss-Newton
            model of ``l(s) = s + v log(s + alpha)``, s the mean squared distance of the
            regressed tool points to ``targets``).
        ridge: relative diagonal ridge of the regressions (>= 0).
        psd: project the fitted Hessians on the PSD cone (ignored by "task", PSD by
            construction).
        tool_points: (N, T+1, P, 3), "task" only (required).
        targets: (P, 3), "task" only (required).
        v: "task" only, >= 0.
        alpha: "task" only, > 0.
        reference_states: (T+1, n) of a noise-free rollout anchoring the "task"
            linearisation; give both references or neither (None: the sample mean).
        reference_points: (T+1, P, 3) of that rollout.
        weights: (N,) weights of the samples (finite, >= 0, at least two positive): every
            regression becomes weighted least squares (weighted means and covariances, rows
            scaled by ``sqrt(w)``); scaling all weights changes nothing, and integer weights
            give the fit on that many copies of each sample (up to the fixed ridge of the
            "state" cost, which acts on weights scaled to mean 1, and the GCV of
            "state_action", which counts rows). None: all 1.

    Returns:
        The model, with ``cost_r2`` and ``cost_rmse`` (T,).

    Raises:
        ValueError: a wrong shape, NaN/Inf, an unknown ``cost_model``, a bad ``ridge``,
            ``v`` or ``alpha``, missing "task" inputs, bad ``weights``, or too few samples (dynamics need
            N >= 2, the "state" cost N >= 1 + r + r(r+1)/2 for r varying directions, the
            "task" model N >= n + 1).
    """

def backward(model: LocalModel, prev: LinearGaussian, eta: float) -> LinearGaussian:
    """The KL-regularised backward pass at a given eta: the maximum-entropy controller
    minimising ``E[l]/eta - E[log p_prev] - H(p)`` under the model.

    Args:
        model: the local model (T steps, n, m).
        prev: the old controller (T, m, n).
        eta: the KL multiplier (> 0): large eta stays close to ``prev``.

    Returns:
        The new controller (T, m, n).

    Raises:
        ValueError: ``eta`` not positive and finite, or ``prev`` not matching the model.
        NotPositiveDefinite: a Q_uu is not positive definite at this eta.
    """

def kl_divergence(new: LinearGaussian, prev: LinearGaussian, model: LocalModel) -> float:
    """``KL(p_new(tau) || p_prev(tau))`` (>= 0) of the trajectory distributions under the
    model's dynamics and start distribution. Note the order: model last (unlike
    ``backward`` and ``solve_eta``).

    Args:
        new: controller (T, m, n).
        prev: controller (T, m, n).
        model: the local model (T steps, n, m).

    Raises:
        ValueError: a controller not matching the model.
    """

def solve_eta(model: LocalModel, prev: LinearGaussian, epsilon: float) -> tuple[LinearGaussian, float, float]:
    """The KL-bounded update ``min E[l] s.t. KL(p_new || p_prev) <= epsilon``, by a search
    for eta in ``[ETA_MIN, ETA_MAX]`` (KL within 10 % of epsilon when the bound is active).

    Args:
        model: the local model (T steps, n, m).
        prev: the old controller (T, m, n).
        epsilon: the KL bound (> 0).

    Returns:
        ``(controller (T, m, n), eta, kl)``.

    Raises:
        ValueError: ``epsilon`` not positive and finite, or ``prev`` not matching the model.
        NotPositiveDefinite: no eta up to ``ETA_MAX`` gives a PD Q_uu.
        EtaSearchError: even ``ETA_MAX`` violates the bound.
    """

def state_marginals(model: LocalModel, controller: LinearGaussian) -> tuple[_Array, _Array]:
    """State marginals ``x_t ~ N(mu_t, Sigma_t)`` under the model and the controller.

    Returns:
        ``(means (T+1, n), covariances (T+1, n, n))``.

    Raises:
        ValueError: the controller (T, m, n) does not match the model.
    """

def expected_cost(model: LocalModel, controller: LinearGaussian) -> float:
    """Expected model cost (constants dropped) of a controller:
    ``sum_t E[1/2 z'C_t z + c_t'z] + E[1/2 x_T'C_T x_T + c_T'x_T]``. Differences between
    two controllers under one model are the model's predicted improvement.

    Raises:
        ValueError: the controller (T, m, n) does not match the model.
    """

def distance_cost(d: ArrayLike, v: float = 0.1, alpha: float = 1e-7) -> _Array:
    """``l(d) = d^2 + v log(d^2 + alpha)``, elementwise (the paper's distance cost).

    Args:
        d: distances >= 0, any shape (a scalar gives a 0-d array).
        v: >= 0.
        alpha: > 0.

    Returns:
        The costs, same shape as ``d``.

    Raises:
        ValueError: a negative or non-finite ``d``, ``v < 0`` or ``alpha <= 0``.
    """

def _rebuild_linear_gaussian(state: Mapping[str, Any]) -> LinearGaussian:
    """Unpickling helper of ``LinearGaussian.__reduce__``."""

def _rebuild_local_model(state: Mapping[str, Any]) -> LocalModel:
    """Unpickling helper of ``LocalModel.__reduce__``."""
