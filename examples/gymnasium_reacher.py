"""A Gymnasium environment learned by ilqg_rs: a 3-link planar MuJoCo arm reaching a point.

``PlanarReacher`` is a plain ``gymnasium.Env`` (it passes ``gymnasium.utils.env_checker``):
actions are the three joint targets in **radians**, the arm goes there (kinematics, like the
iiwa's kinematic mode), the observation is the three joint angles in radians, and the reward is
minus the fingertip's distance to the target in **metres**. ``reset`` reports that distance in
``info["distance"]``.

``ilqg_rs.envs.from_gymnasium`` turns it into an environment for ``ilqg_rs.learn``, converting
radians to degrees (the scale the learner's default exploration is made for) and metres to
millimetres. Run ``python examples/gymnasium_reacher.py`` (needs ``pip install "gymnasium[mujoco]"``).
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

LINKS = (0.2, 0.15, 0.1)  # metres
JOINT_RANGE = np.radians(150.0)

_MJCF = f"""
<mujoco model="planar reacher">
  <worldbody>
    <body name="link1">
      <joint name="joint1" type="hinge" axis="0 0 1" limited="true" range="-150 150"/>
      <geom type="capsule" fromto="0 0 0 {LINKS[0]} 0 0" size="0.01"/>
      <body name="link2" pos="{LINKS[0]} 0 0">
        <joint name="joint2" type="hinge" axis="0 0 1" limited="true" range="-150 150"/>
        <geom type="capsule" fromto="0 0 0 {LINKS[1]} 0 0" size="0.01"/>
        <body name="link3" pos="{LINKS[1]} 0 0">
          <joint name="joint3" type="hinge" axis="0 0 1" limited="true" range="-150 150"/>
          <geom type="capsule" fromto="0 0 0 {LINKS[2]} 0 0" size="0.01"/>
          <site name="fingertip" pos="{LINKS[2]} 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


class PlanarReacher(gymnasium.Env):
    """Three hinge joints in a plane; put the fingertip on ``target`` (metres)."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, target=(0.25, 0.2), start=(0.3, 0.5, 0.4)):
        self.model = mujoco.MjModel.from_xml_string(_MJCF)
        self.data = mujoco.MjData(self.model)
        self._kinematics = mujoco.MjData(self.model)  # for fingertip(): leaves the state alone
        self.target = np.array([*target, 0.0])
        self.start = np.array(start, dtype=np.float64)
        bound = np.full(3, JOINT_RANGE)
        self.action_space = spaces.Box(-bound, bound, dtype=np.float64)
        self.observation_space = spaces.Box(-bound, bound, dtype=np.float64)
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "fingertip")

    def fingertip(self, q) -> np.ndarray:
        """The fingertip (metres, 3D) at joint angles ``q`` (radians)."""
        self._kinematics.qpos[:] = q
        mujoco.mj_kinematics(self.model, self._kinematics)
        return self._kinematics.site_xpos[self._site].copy()

    def _distance(self) -> float:
        return float(np.linalg.norm(self.fingertip(self.data.qpos) - self.target))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.data.qpos[:] = self.start
        return self.data.qpos.copy(), {"distance": self._distance()}

    def step(self, action):
        self.data.qpos[:] = np.clip(action, -JOINT_RANGE, JOINT_RANGE)
        distance = self._distance()
        return self.data.qpos.copy(), -distance, False, False, {"distance": distance}


def main() -> None:
    import ilqg_rs
    from ilqg_rs.envs import from_gymnasium

    degrees = 180.0 / np.pi
    env = from_gymnasium(
        PlanarReacher(), reward_scale=1000.0, action_scale=degrees, observation_scale=degrees, exact_measurements=True
    )
    learner = ilqg_rs.Learner(env.x0, seed=0)
    history = ilqg_rs.learn(env, learner, progress=False)
    print(history)
    print(learner.result)


if __name__ == "__main__":
    main()
