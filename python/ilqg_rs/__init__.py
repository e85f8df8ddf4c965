"""ilqg_rs: learn high-precision robot positioning without a geometric model.

Exploration, local regression of dynamics and cost, and KL-constrained iLQG
(Guérin, Gibaru, Nyiri, Thiery 2016; Levine & Abbeel 2014), with a Rust core.

Notation used throughout: state ``x`` (n), action ``u`` (m), ``z = [x; u]``,
horizon ``T``, samples ``N``. Arrays are float64, C-order.
"""

from __future__ import annotations

from ilqg_rs._core import (
    DEFAULT_ALPHA,
    DEFAULT_V,
    EPSILON_MIN,
    ETA_MAX,
    ETA_MIN,
    MAX_FAILED_STEPS,
    EnvelopeViolation,
    EtaSearchError,
    LinearGaussian,
    LocalModel,
    NotPositiveDefinite,
    SafetyEnvelope,
    Update,
    backward,
    distance_cost,
    expected_cost,
    fit,
    kl_divergence,
    solve_eta,
    state_marginals,
)
from ilqg_rs.environment import (
    BatchedRollouts,
    DeclaresActionIsNextState,
    DeclaresActionUnit,
    DeclaresExactMeasurements,
    Environment,
    HasJointLimits,
    ReportsMotionTime,
    ReportsToolPoints,
    RolloutBatch,
)
from ilqg_rs.history import History, Row
from ilqg_rs.learner import Learner, LearnerResult
from ilqg_rs.loop import RunSetup, learn, prepare
from ilqg_rs.trajectories import Trajectories, run_rollouts

__all__ = [
    "DEFAULT_ALPHA",
    "DEFAULT_V",
    "EPSILON_MIN",
    "ETA_MAX",
    "ETA_MIN",
    "MAX_FAILED_STEPS",
    "BatchedRollouts",
    "DeclaresActionIsNextState",
    "DeclaresActionUnit",
    "DeclaresExactMeasurements",
    "EnvelopeViolation",
    "Environment",
    "EtaSearchError",
    "HasJointLimits",
    "History",
    "Learner",
    "LearnerResult",
    "LinearGaussian",
    "LocalModel",
    "NotPositiveDefinite",
    "ReportsMotionTime",
    "ReportsToolPoints",
    "RolloutBatch",
    "Row",
    "RunSetup",
    "SafetyEnvelope",
    "Trajectories",
    "Update",
    "backward",
    "distance_cost",
    "expected_cost",
    "fit",
    "kl_divergence",
    "learn",
    "prepare",
    "run_rollouts",
    "solve_eta",
    "state_marginals",
]


def _register_with_gymnasium() -> None:
    """``gymnasium.make("ilqg_rs/IiwaPositioning-v0")`` after ``import ilqg_rs``, when Gymnasium
    is installed (:mod:`ilqg_rs.envs.gym_env`); nothing without it."""
    from ilqg_rs._gym_registration import register

    register()


_register_with_gymnasium()


def _version() -> str:
    """The installed distribution's version (Cargo.toml's, through maturin): one place."""
    from importlib import metadata

    try:
        return metadata.version("ilqg_rs")
    except metadata.PackageNotFoundError:  # imported from a source tree that is not installed
        return "0+unknown"


__version__ = _version()
