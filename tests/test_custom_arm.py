"""``IiwaPositioning`` on an MJCF of your own with other than 7 joints: ``max_joint_speed`` is
needed only where it is used (physics mode's command ramp)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.envs import IiwaPositioning

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
gymnasium_reacher = pytest.importorskip("gymnasium_reacher")  # its MJCF: a 3-link planar arm


@pytest.fixture
def model_path(tmp_path):
    path = tmp_path / "planar.xml"
    path.write_text(gymnasium_reacher._MJCF, encoding="utf-8")
    return path


def planar(model_path, **options):
    return IiwaPositioning(
        target=(250.0, 200.0, 0.0),
        x0=np.degrees([0.3, 0.5, 0.4]),
        model_path=model_path,
        joint_names=("joint1", "joint2", "joint3"),
        site="fingertip",
        **options,
    )


def test_a_kinematic_arm_of_three_joints_needs_no_joint_speeds(model_path):
    env = planar(model_path)
    assert env.state_dim == 3 and np.all(np.isinf(env.max_joint_speed))
    reacher = gymnasium_reacher.PlanarReacher()
    q = np.array([0.1, -0.4, 0.9])
    # The same forward kinematics as MuJoCo's (mm).
    np.testing.assert_allclose(env.tool_points(np.degrees(q))[0], 1000.0 * reacher.fingertip(q), atol=1e-9)
    history = ilqg_rs.learn(env, ilqg_rs.Learner(env.x0, seed=0), progress=False)
    assert history.converged


def test_physics_mode_still_needs_them(model_path):
    with pytest.raises(ValueError, match="max_joint_speed: physics mode needs it for an arm of 3 joints"):
        planar(model_path, mode="physics")
    with pytest.raises(ValueError, match="max_joint_speed: must be positive"):
        planar(model_path, max_joint_speed=np.zeros(3))
