"""The learning loop: drive a ``Learner`` against an environment until the tolerance.

Its rooms: :mod:`~ilqg_rs.loop.prepare` (the checks and defaults before the first rollout),
:mod:`~ilqg_rs.loop.learning` (``learn``: the iterations, the stop), :mod:`~ilqg_rs.loop.iteration`
(one iteration: batch, step, noise-free rollouts, confirmation, its row),
:mod:`~ilqg_rs.loop.recorder` (the rollouts, run or read back from the run log) and
:mod:`~ilqg_rs.loop.stall` (a stalled run and its restart).
"""

from ilqg_rs.loop.iteration import NOISY_SECANT_END, before_first_batch
from ilqg_rs.loop.learning import learn, run_prepared
from ilqg_rs.loop.prepare import (
    START_TOLERANCE,
    ConfirmationRule,
    RunSetup,
    bounds_from_environment,
    cost_settings,
    defaults_from_environment,
    prepare,
    run_settings,
)
from ilqg_rs.loop.recorder import Recorder
from ilqg_rs.loop.stall import STALL_FLOOR, STALL_ITERATIONS, STALL_SHRINK, stalled

__all__ = [
    "NOISY_SECANT_END",
    "STALL_FLOOR",
    "STALL_ITERATIONS",
    "STALL_SHRINK",
    "START_TOLERANCE",
    "ConfirmationRule",
    "Recorder",
    "RunSetup",
    "before_first_batch",
    "bounds_from_environment",
    "cost_settings",
    "defaults_from_environment",
    "learn",
    "prepare",
    "run_prepared",
    "run_settings",
    "stalled",
]
