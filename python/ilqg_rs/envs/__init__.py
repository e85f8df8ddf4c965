"""Environments for ``ilqg_rs``: the KUKA LBR iiwa 14 positioning task on MuJoCo.

Joint angles in degrees, positions and distances in millimetres (see :mod:`.iiwa`); measurement
models in :mod:`.noise`.
"""

from .iiwa import DEFAULT_MODEL_PATH, IIWA_MAX_JOINT_SPEED, R_TCP_OFFSET, IiwaPositioning, Rollouts
from .noise import MeasurementNoise

__all__ = [
    "DEFAULT_MODEL_PATH",
    "IIWA_MAX_JOINT_SPEED",
    "R_TCP_OFFSET",
    "IiwaPositioning",
    "MeasurementNoise",
    "Rollouts",
]
