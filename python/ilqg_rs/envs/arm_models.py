"""Two arms other than the bundled iiwa, as MJCF files shipped with the package, for
:class:`ilqg_rs.envs.IiwaPositioning` (``model_path=``): how the method fares on other
geometries.

* ``"arm6"``: a 6-joint industrial arm with UR-style offsets (shoulder, elbow and wrist
  offsets; joint axes z, y, y, z, y, z); the zero pose puts the flange at (0, 107, 1179.5) mm.
* ``"arm7_offset"``: a 7-joint arm with offsets at the elbow and the wrist (a Panda-like
  geometry; axes z, y, z, -y, z, -y, -z); the zero pose puts the flange at (88, 0, 926) mm,
  pointing down.

Both have hinge joints ``joint1`` ... ``jointN`` with ranges, a site ``"flange"`` (z axis out
of the flange), one torque-limited position servo per joint and gravity compensation, so both
modes work::

    from ilqg_rs.envs import ARM_MAX_JOINT_SPEED, IiwaPositioning, arm_model_path

    env = IiwaPositioning(
        target=(500.0, 200.0, 600.0),
        x0=[0.0, 30.0, 60.0, 0.0, 60.0, 0.0],
        model_path=arm_model_path("arm6"),
        joint_names=[f"joint{i}" for i in range(1, 7)],
        mode="physics",
        max_joint_speed=ARM_MAX_JOINT_SPEED["arm6"],
    )

Each file's header comment gives its link offsets, axes and limits.
"""

from __future__ import annotations

from pathlib import Path
from types import MappingProxyType

import numpy as np

__all__ = ["ARM_MAX_JOINT_SPEED", "ARM_MODELS_DIR", "arm_model_path"]

#: The folder of the shipped arm models (``<name>.xml``).
ARM_MODELS_DIR = Path(__file__).with_name("arms")


def _speeds(*values: float) -> np.ndarray:
    speeds = np.array(values)
    speeds.setflags(write=False)
    return speeds


#: Joint speed limits of each shipped arm, degrees per second (physics mode's command ramp).
ARM_MAX_JOINT_SPEED = MappingProxyType(
    {
        "arm6": _speeds(180.0, 180.0, 180.0, 180.0, 180.0, 180.0),
        "arm7_offset": _speeds(125.0, 125.0, 125.0, 125.0, 150.0, 150.0, 150.0),
    }
)


def arm_model_path(name: str) -> Path:
    """The MJCF file of the shipped arm ``name`` (``"arm6"`` or ``"arm7_offset"``).

    Raises:
        ValueError: ``name`` is not one of the shipped arms.
    """
    if not isinstance(name, str) or name not in ARM_MAX_JOINT_SPEED:
        raise ValueError(f"name: expected one of {sorted(ARM_MAX_JOINT_SPEED)}, got {name!r}")
    return ARM_MODELS_DIR / f"{name}.xml"
