<!--
  memgps arm: a 7-DOF arm with PR2-like kinematics, shared by the MuJoCo tasks
  (peg_sort, cubby). A task adds its scene (objects, fixtures, cameras) with
  memgps.tasks.arm.build_mjcf, which also mounts the held object on a body of
  this arm (the gripper). On its own this file compiles to the bare arm.

  World frame: z up, the robot faces +x, the shoulder-pan axis passes through
  the origin. Zero gravity (as in the reference peg model), RK4, 0.01 s per
  physics step; the tasks take 5 physics steps per control step (dt = 0.05 s).

  Joints (all hinges, in chain order): shoulder_pan (z), shoulder_lift (y),
  upper_arm_roll (x), elbow_flex (y), forearm_roll (x), wrist_flex (y),
  wrist_roll (x). Upper arm 0.4 m (shoulder lift to elbow), forearm 0.321 m
  (elbow to wrist), tool point 0.16 m beyond the wrist. Positive flex angles
  pitch the next link down (a right-handed rotation about +y). The gripper's
  local x is the tool axis (the wrist-roll axis): with every angle zero the
  gripper is level and points along +x.

  Torque motors, gear 1 (torques in N m). The torque limits are the
  reference's +-100 N m scaled per joint by PR2_GAINS / PR2_GAINS[0]
  (PR2_GAINS = 3.09 1.08 0.393 0.674 0.111 0.152 0.098), but at least
  +-10 N m (the PR2's wrist limit): 100 35 12.7 21.8 10 10 10. With +-100 N m
  on every joint the light roll links spin fast enough for RK4 to diverge. Link
  masses are PR2-like, so that the joint-space inertia at the tasks' initial
  poses is of the order of PR2_GAINS; the tasks scale their action cost by
  those gains.

  Collisions: arm links have contype = conaffinity = 0 and never collide. The
  default class "collider" (contype 0, conaffinity 1) is for a scene's solid
  fixtures; a held object that should touch them sets contype 1, conaffinity 0.

  The element order below (materials, world geoms, the chain) is the order of
  ids in every model built on this file; scenes are appended after it.
-->
<mujoco model="memgps_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="RK4" gravity="0 0 0" iterations="20"/>

  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".2 .3 .4" rgb2=".1 .15 .2" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="4 4" reflectance="0.1"/>
    <material name="arm" rgba="0.75 0.75 0.78 1"/>
    <material name="joint" rgba="0.25 0.25 0.3 1"/>
  </asset>

  <default>
    <joint type="hinge" armature="0.04" damping="1"/>
    <geom contype="0" conaffinity="0" condim="3" friction="0.5 0.005 0.0001"/>
    <motor gear="1"/>
    <default class="arm">
      <geom material="arm" density="0"/>
    </default>
    <default class="collider">
      <geom contype="0" conaffinity="1"/>
    </default>
    <site size="0.012" rgba="1 1 0 1"/>
  </default>

  <worldbody>
    <light name="key" pos="0.6 -0.6 1.6" dir="-0.3 0.3 -1" diffuse="0.8 0.8 0.8" castshadow="true"/>
    <light name="fill" pos="-0.5 0.8 1.2" dir="0.4 -0.5 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -1.1" material="floor"/>
    <!-- robot pedestal (visual only) -->
    <geom name="pedestal" type="cylinder" size="0.12 0.5" pos="0 0 -0.6" material="joint"/>

    <body name="shoulder_pan_link" pos="0 0 0">
      <inertial pos="0 0 -0.05" mass="8.0" diaginertia="0.25 0.25 0.12"/>
      <joint name="shoulder_pan" axis="0 0 1" range="-1.6 1.6" damping="10"/>
      <geom class="arm" type="cylinder" size="0.09 0.12" pos="0 0 -0.05" material="joint"/>
      <body name="shoulder_lift_link" pos="0.1 0 0">
        <inertial pos="0.02 0 0" mass="2.5" diaginertia="0.015 0.015 0.015"/>
        <joint name="shoulder_lift" axis="0 1 0" range="-0.52 1.4" damping="10"/>
        <geom class="arm" type="cylinder" size="0.075 0.08" zaxis="0 1 0" material="joint"/>
        <body name="upper_arm_link" pos="0 0 0">
          <inertial pos="0.2 0 0" mass="6.0" diaginertia="0.02 0.09 0.09"/>
          <joint name="upper_arm_roll" axis="1 0 0" range="-1.6 1.6" damping="0.1"/>
          <geom class="arm" type="capsule" fromto="0.05 0 0 0.36 0 0" size="0.06"/>
          <body name="elbow_flex_link" pos="0.4 0 0">
            <inertial pos="0 0 0" mass="1.9" diaginertia="0.006 0.006 0.006"/>
            <joint name="elbow_flex" axis="0 1 0" range="-2.32 0" damping="1"/>
            <geom class="arm" type="cylinder" size="0.055 0.065" zaxis="0 1 0" material="joint"/>
            <body name="forearm_link" pos="0 0 0">
              <inertial pos="0.15 0 0" mass="2.7" diaginertia="0.008 0.03 0.03"/>
              <joint name="forearm_roll" axis="1 0 0" damping="0.1"/>
              <geom class="arm" type="capsule" fromto="0.05 0 0 0.28 0 0" size="0.045"/>
              <body name="wrist_flex_link" pos="0.321 0 0">
                <inertial pos="0 0 0" mass="0.6" diaginertia="0.0015 0.0015 0.0015"/>
                <joint name="wrist_flex" axis="0 1 0" range="-2.0 1.2" damping="0.1"/>
                <geom class="arm" type="cylinder" size="0.035 0.04" zaxis="0 1 0" material="joint"/>
                <!-- held objects are mounted here, in this body's frame -->
                <body name="gripper_link" pos="0 0 0">
                  <inertial pos="0.08 0 0" mass="0.6" diaginertia="0.001 0.002 0.002"/>
                  <joint name="wrist_roll" axis="1 0 0" damping="0.1"/>
                  <geom class="arm" type="box" size="0.05 0.04 0.025" pos="0.07 0 0"/>
                  <geom class="arm" type="box" size="0.035 0.006 0.02" pos="0.145 0.032 0"/>
                  <geom class="arm" type="box" size="0.035 0.006 0.02" pos="0.145 -0.032 0"/>
                  <site name="tool" pos="0.16 0 0" size="0.008"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan" ctrlrange="-100 100"/>
    <motor name="shoulder_lift" joint="shoulder_lift" ctrlrange="-35 35"/>
    <motor name="upper_arm_roll" joint="upper_arm_roll" ctrlrange="-12.7 12.7"/>
    <motor name="elbow_flex" joint="elbow_flex" ctrlrange="-21.8 21.8"/>
    <motor name="forearm_roll" joint="forearm_roll" ctrlrange="-10 10"/>
    <motor name="wrist_flex" joint="wrist_flex" ctrlrange="-10 10"/>
    <motor name="wrist_roll" joint="wrist_roll" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
