"""Environments for ``ilqg_rs``: the KUKA LBR iiwa 14 positioning task on MuJoCo.

Joint angles in degrees, positions and distances in millimetres (see :mod:`.iiwa`); measurement
models in :mod:`.noise`; the same arm driven by joint torques in :mod:`.torque`; any Gymnasium
environment through :func:`from_gymnasium`
(:mod:`.gym_adapter`, needs ``gymnasium``); the bundled task as a registered Gymnasium environment
in :mod:`.gym_env` (needs ``gymnasium``); two other arms' MJCF files in :mod:`.arm_models`.
"""

from .arm_models import ARM_MAX_JOINT_SPEED, ARM_MODELS_DIR, arm_model_path
from .gym_adapter import GymnasiumEnvironment, from_gymnasium, reacher_v5
from .iiwa import DEFAULT_MODEL_PATH, IIWA_MAX_JOINT_SPEED, R_TCP_OFFSET, IiwaPositioning, Rollouts
from .noise import MeasurementNoise
from .torque import IIWA_MAX_TORQUE, IiwaTorque

__all__ = [
    "ARM_MAX_JOINT_SPEED",
    "ARM_MODELS_DIR",
    "DEFAULT_MODEL_PATH",
    "IIWA_MAX_JOINT_SPEED",
    "IIWA_MAX_TORQUE",
    "R_TCP_OFFSET",
    "GymnasiumEnvironment",
    "IiwaPositioning",
    "IiwaTorque",
    "MeasurementNoise",
    "Rollouts",
    "arm_model_path",
    "from_gymnasium",
    "reacher_v5",
]
