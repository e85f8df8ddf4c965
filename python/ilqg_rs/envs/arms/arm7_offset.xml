<!--
  arm7_offset: a 7-joint arm with offsets at the elbow and the wrist (a
  Panda-like geometry, unlike the iiwa's in-line joints), written for ilqg_rs
  (primitive geoms, approximate link inertias; not a model of any one product).

  Kinematics (metres, every body frame parallel to the base frame, zero pose
  with the upper arm and forearm straight up; joint axes z, y, z, -y, z, -y, -z):
    joint1 (z)   at (0, 0, 0.333) from the base
    joint2 (y)   at (0, 0, 0) from joint1
    joint3 (z)   at (0, 0, 0.316) from joint2: the upper arm
    joint4 (-y)  at (0.0825, 0, 0) from joint3: the elbow offset out
    joint5 (z)   at (-0.0825, 0, 0.384) from joint4: back in, the forearm
    joint6 (-y)  at (0, 0, 0) from joint5
    joint7 (-z)  at (0.088, 0, 0) from joint6: the wrist offset
    site "flange" at (0, 0, -0.107) from joint7, turned 180 degrees about x so
                  that its z axis (out of the flange) points down
  so the zero pose puts the flange at (88, 0, 926) mm, z axis down.

  Joint ranges are this model's own: joint4 in [-170, 10] and joint6 in
  [-10, 210] degrees (the elbow and the wrist bend one way), the rest
  symmetric.  Control: one position servo per joint (ctrl = joint angle,
  radians at run time; ctrlrange inherited from the joint range), torque-
  limited by forcerange (87 N.m at joints 1-4, 12 N.m at 5-7).  Gravity is
  compensated on every moving body (gravcomp, routed through the actuators by
  actuatorgravcomp).  Geoms do not collide.  Joint speeds (for physics mode's
  command ramp): 125 degrees per second at joints 1-4, 150 at 5-7
  (ilqg_rs.envs.ARM_MAX_JOINT_SPEED).
-->
<mujoco model="arm7_offset">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <default>
    <default class="arm7">
      <joint type="hinge" actuatorgravcomp="true" damping="0.5"/>
      <geom contype="0" conaffinity="0" rgba="0.92 0.92 0.9 1"/>
      <position inheritrange="1"/>
      <default class="big">
        <joint armature="0.2" actuatorfrcrange="-87 87"/>
      </default>
      <default class="wrist">
        <joint armature="0.05" damping="0.1" actuatorfrcrange="-12 12"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light pos="0 -2 3" dir="0 0.6 -1"/>
    <body name="base" childclass="arm7">
      <inertial pos="-0.04 0 0.05" mass="4" diaginertia="0.02 0.02 0.02"/>
      <geom type="cylinder" size="0.09 0.05" pos="0 0 0.05" rgba="0.3 0.3 0.32 1"/>

      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <joint name="joint1" class="big" axis="0 0 1" range="-166 166"/>
        <inertial pos="0 -0.02 -0.1" mass="4.9" diaginertia="0.07 0.07 0.01"/>
        <geom type="capsule" size="0.06" fromto="0 0 -0.23 0 0 -0.06"/>
        <geom type="cylinder" size="0.06 0.06" euler="90 0 0"/>

        <body name="link2" pos="0 0 0" gravcomp="1">
          <joint name="joint2" class="big" axis="0 1 0" range="-101 101"/>
          <inertial pos="0 0 0.06" mass="0.65" diaginertia="0.003 0.003 0.001"/>
          <geom type="capsule" size="0.06" fromto="0 0 0.06 0 0 0.2"/>

          <body name="link3" pos="0 0 0.316" gravcomp="1">
            <joint name="joint3" class="big" axis="0 0 1" range="-166 166"/>
            <inertial pos="0.04 0 -0.03" mass="3.2" diaginertia="0.04 0.04 0.01"/>
            <geom type="capsule" size="0.055" fromto="0 0 -0.1 0 0 -0.02"/>
            <geom type="capsule" size="0.055" fromto="0.0825 -0.05 0 0.0825 0.05 0"/>

            <body name="link4" pos="0.0825 0 0" gravcomp="1">
              <joint name="joint4" class="big" axis="0 -1 0" range="-170 10"/>
              <inertial pos="-0.05 0 0.1" mass="3.6" diaginertia="0.04 0.04 0.01"/>
              <geom type="capsule" size="0.055" fromto="-0.0825 0 0.06 -0.0825 0 0.22"/>

              <body name="link5" pos="-0.0825 0 0.384" gravcomp="1">
                <joint name="joint5" class="wrist" axis="0 0 1" range="-166 166"/>
                <inertial pos="0 0.03 -0.1" mass="1.2" diaginertia="0.015 0.015 0.002"/>
                <geom type="capsule" size="0.05" fromto="0 0 -0.14 0 0 -0.02"/>

                <body name="link6" pos="0 0 0" gravcomp="1">
                  <joint name="joint6" class="wrist" axis="0 -1 0" range="-10 210"/>
                  <inertial pos="0.05 0 0" mass="1.7" diaginertia="0.004 0.004 0.004"/>
                  <geom type="capsule" size="0.05" fromto="0 -0.05 0 0 0.05 0"/>
                  <geom type="capsule" size="0.045" fromto="0.02 0 0 0.07 0 0"/>

                  <body name="link7" pos="0.088 0 0" gravcomp="1">
                    <joint name="joint7" class="wrist" axis="0 0 -1" range="-166 166"/>
                    <inertial pos="0 0 -0.08" mass="0.7" diaginertia="0.001 0.001 0.001"/>
                    <geom type="cylinder" size="0.045 0.04" pos="0 0 -0.04"/>
                    <geom type="cylinder" size="0.035 0.01" pos="0 0 -0.097" rgba="0.3 0.3 0.32 1"/>
                    <site name="flange" pos="0 0 -0.107" quat="0 1 0 0" size="0.01" rgba="0 0.6 1 1"/>
                  </body>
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
    <position class="arm7" name="servo1" joint="joint1" kp="2500" kv="150" forcerange="-87 87"/>
    <position class="arm7" name="servo2" joint="joint2" kp="2500" kv="150" forcerange="-87 87"/>
    <position class="arm7" name="servo3" joint="joint3" kp="2000" kv="100" forcerange="-87 87"/>
    <position class="arm7" name="servo4" joint="joint4" kp="2000" kv="100" forcerange="-87 87"/>
    <position class="arm7" name="servo5" joint="joint5" kp="300" kv="8" forcerange="-12 12"/>
    <position class="arm7" name="servo6" joint="joint6" kp="300" kv="8" forcerange="-12 12"/>
    <position class="arm7" name="servo7" joint="joint7" kp="200" kv="5" forcerange="-12 12"/>
  </actuator>
</mujoco>
