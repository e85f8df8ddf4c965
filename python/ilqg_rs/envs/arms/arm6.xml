<!--
  arm6: a 6-joint industrial arm with UR-style offsets, written for ilqg_rs
  (primitive geoms, approximate link inertias; not a model of any one product).

  Kinematics (metres, every body frame parallel to the base frame, zero pose
  straight up along +z, joint axes z, y, y, z, y, z):
    joint1 (base, z)      at (0, 0, 0.1625) from the base
    joint2 (shoulder, y)  at (0, 0.138, 0) from joint1: the shoulder offset
    joint3 (elbow, y)     at (0, -0.131, 0.425) from joint2: the upper arm, elbow offset back
    joint4 (forearm, z)   at (0, 0, 0.392) from joint3: the forearm
    joint5 (wrist, y)     at (0, 0, 0.100) from joint4
    joint6 (flange, z)    at (0, 0.100, 0) from joint5: the wrist offset
    site "flange"         at (0, 0, 0.100) from joint6, z axis out of the flange
  so the zero pose puts the flange at (0, 107, 1179.5) mm, z axis up.

  Control: one position servo per joint (ctrl = joint angle, radians at run
  time; ctrlrange inherited from the joint range), torque-limited by
  forcerange (150 N.m at the three big joints, 28 N.m at the wrist).  Gravity
  is compensated on every moving body (gravcomp, routed through the actuators
  by actuatorgravcomp so that actuatorfrcrange bounds the total torque).
  Geoms do not collide.  Joint speeds (for physics mode's command ramp):
  180 degrees per second at every joint (ilqg_rs.envs.ARM_MAX_JOINT_SPEED).
-->
<mujoco model="arm6">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <default>
    <default class="arm6">
      <joint type="hinge" actuatorgravcomp="true" damping="1"/>
      <geom contype="0" conaffinity="0" rgba="0.7 0.75 0.8 1"/>
      <position inheritrange="1"/>
      <default class="big">
        <joint armature="0.5" actuatorfrcrange="-150 150"/>
      </default>
      <default class="wrist">
        <joint armature="0.05" damping="0.2" actuatorfrcrange="-28 28"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light pos="0 -2 3" dir="0 0.6 -1"/>
    <body name="base" childclass="arm6">
      <inertial pos="0 0 0.04" mass="4" diaginertia="0.01 0.01 0.01"/>
      <geom type="cylinder" size="0.075 0.045" pos="0 0 0.045" rgba="0.3 0.3 0.32 1"/>

      <body name="link1" pos="0 0 0.1625" gravcomp="1">
        <joint name="joint1" class="big" axis="0 0 1" range="-180 180"/>
        <inertial pos="0 0.03 0" mass="3.7" diaginertia="0.010 0.010 0.007"/>
        <geom type="cylinder" size="0.06 0.06" pos="0 0 -0.05"/>
        <geom type="cylinder" size="0.06 0.07" pos="0 0.07 0" euler="90 0 0"/>

        <body name="link2" pos="0 0.138 0" gravcomp="1">
          <joint name="joint2" class="big" axis="0 1 0" range="-180 180"/>
          <inertial pos="0 0 0.2125" mass="8.1" diaginertia="0.13 0.13 0.015"/>
          <geom type="capsule" size="0.055" fromto="0 0 0.02 0 0 0.405"/>

          <body name="link3" pos="0 -0.131 0.425" gravcomp="1">
            <joint name="joint3" class="big" axis="0 1 0" range="-160 160"/>
            <inertial pos="0 0 0.19" mass="2.8" diaginertia="0.040 0.040 0.004"/>
            <geom type="cylinder" size="0.05 0.06" pos="0 0.05 0" euler="90 0 0"/>
            <geom type="capsule" size="0.04" fromto="0 0 0.03 0 0 0.37"/>

            <body name="link4" pos="0 0 0.392" gravcomp="1">
              <joint name="joint4" class="wrist" axis="0 0 1" range="-180 180"/>
              <inertial pos="0 0 0.05" mass="1.4" diaginertia="0.0030 0.0030 0.0020"/>
              <geom type="cylinder" size="0.04 0.045" pos="0 0 0.05"/>

              <body name="link5" pos="0 0 0.1" gravcomp="1">
                <joint name="joint5" class="wrist" axis="0 1 0" range="-180 180"/>
                <inertial pos="0 0.05 0" mass="1.3" diaginertia="0.0025 0.0020 0.0025"/>
                <geom type="cylinder" size="0.04 0.05" pos="0 0.05 0" euler="90 0 0"/>

                <body name="link6" pos="0 0.1 0" gravcomp="1">
                  <joint name="joint6" class="wrist" axis="0 0 1" range="-180 180"/>
                  <inertial pos="0 0 0.07" mass="0.4" diaginertia="0.0004 0.0004 0.0003"/>
                  <geom type="cylinder" size="0.04 0.04" pos="0 0 0.04"/>
                  <geom type="cylinder" size="0.032 0.01" pos="0 0 0.09" rgba="0.3 0.3 0.32 1"/>
                  <site name="flange" pos="0 0 0.1" size="0.01" rgba="0 0.6 1 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- kp in N.m/rad, kv in N.m.s/rad; forcerange = the joints' torque limits. -->
  <actuator>
    <position class="arm6" name="servo1" joint="joint1" kp="4000" kv="300" forcerange="-150 150"/>
    <position class="arm6" name="servo2" joint="joint2" kp="4000" kv="300" forcerange="-150 150"/>
    <position class="arm6" name="servo3" joint="joint3" kp="3000" kv="150" forcerange="-150 150"/>
    <position class="arm6" name="servo4" joint="joint4" kp="500" kv="15" forcerange="-28 28"/>
    <position class="arm6" name="servo5" joint="joint5" kp="500" kv="15" forcerange="-28 28"/>
    <position class="arm6" name="servo6" joint="joint6" kp="300" kv="8" forcerange="-28 28"/>
  </actuator>
</mujoco>
