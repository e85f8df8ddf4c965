"""Environments for ``ilqg_rs``: the KUKA LBR iiwa 14 positioning task on MuJoCo.

Joint angles in degrees, positions and distances in millimetres (see :mod:`.iiwa`); measurement
models in :mod:`.noise`; any Gymnasium environment through :func:`from_gymnasium`
(:mod:`.gym_adapter`, needs ``gymnasium``).
"""

from .gym_adapter import GymnasiumEnvironment, from_gymnasium
from .iiwa import DEFAULT_MODEL_PATH, IIWA_MAX_JOINT_SPEED, R_TCP_OFFSET, IiwaPositioning, Rollouts
from .noise import MeasurementNoise

__all__ = [
    "DEFAULT_MODEL_PATH",
    "IIWA_MAX_JOINT_SPEED",
    "R_TCP_OFFSET",
    "GymnasiumEnvironment",
    "IiwaPositioning",
    "MeasurementNoise",
    "Rollouts",
    "from_gymnasium",
]
