<!--
  memgps peg_sort scene: a peg held by the arm of arm.xml above a table with
  two holes (left, +y, and right, -y). memgps.tasks.arm.build_mjcf appends this
  scene to the arm and mounts the body "peg" on the arm's gripper_link: its pos
  is in the gripper's frame (0.16 m along the tool axis is the tool point).
  The arm, the physics options and the shared defaults (class "collider") are
  those of arm.xml.

  The peg is a capsule of radius 0.025 whose tips are 0.30 m apart; the sites
  peg_bottom / peg_top sit at the tips, -0.15 / +0.15 along the peg's local z.
  The gripper holds it 0.05 m above its middle, hanging straight down when the
  gripper is level.

  Each hole is a socket body whose origin is the centre of the hole's bottom:
  a floor plate under z = 0 and four wall boxes from z = 0 to z = depth
  (0.12) around a square opening of half-width 0.055. The walls reach out to
  a half-width of 0.14 (> depth), so every point outside a hole is farther
  than the depth from its bottom: "distance < depth" means "inside the hole".
  The task moves the socket bodies (and the table under them) to the hole
  positions it is given; the positions here are the defaults.

  Collisions: only the peg (contype 1, conaffinity 0) against the table and
  the sockets (class collider: contype 0, conaffinity 1).
-->
<mujoco model="memgps_peg_sort">
  <asset>
    <material name="table" rgba="0.55 0.4 0.25 1"/>
    <material name="socket_left" rgba="0.2 0.55 0.25 1"/>
    <material name="socket_right" rgba="0.25 0.35 0.65 1"/>
    <material name="peg" rgba="0.85 0.3 0.15 1"/>
  </asset>

  <worldbody>
    <camera name="overview" pos="2.0 -0.8 0.6" xyaxes="0.471 0.882 -0.000 -0.454 0.242 0.857" fovy="45"/>

    <!-- the peg, welded to the gripper (mounted on gripper_link); its local z is the peg axis -->
    <body name="peg" pos="0.16 0 -0.05">
      <geom name="peg" type="capsule" size="0.025 0.125" material="peg"
            contype="1" conaffinity="0" density="2000"/>
      <site name="peg_bottom" pos="0 0 -0.15"/>
      <site name="peg_top" pos="0 0 0.15"/>
    </body>

    <!-- the table: top surface at the body origin; the task puts it under the sockets -->
    <body name="table" pos="0.75 0 -0.54">
      <geom name="table_top" class="collider" type="box" size="0.4 0.65 0.02" pos="0 0 -0.02" material="table"/>
      <geom name="table_leg_1" type="box" size="0.025 0.025 0.26" pos="0.35 0.6 -0.3" material="table"/>
      <geom name="table_leg_2" type="box" size="0.025 0.025 0.26" pos="0.35 -0.6 -0.3" material="table"/>
      <geom name="table_leg_3" type="box" size="0.025 0.025 0.26" pos="-0.35 0.6 -0.3" material="table"/>
      <geom name="table_leg_4" type="box" size="0.025 0.025 0.26" pos="-0.35 -0.6 -0.3" material="table"/>
    </body>

    <!-- sockets: origin = centre of the hole bottom; opening half-width 0.055, depth 0.12 -->
    <body name="hole_left" pos="0.75 0.25 -0.52">
      <geom name="hole_left_floor" class="collider" type="box" size="0.14 0.14 0.01" pos="0 0 -0.01" material="socket_left"/>
      <geom name="hole_left_wall_px" class="collider" type="box" size="0.0425 0.14 0.06" pos="0.0975 0 0.06" material="socket_left"/>
      <geom name="hole_left_wall_nx" class="collider" type="box" size="0.0425 0.14 0.06" pos="-0.0975 0 0.06" material="socket_left"/>
      <geom name="hole_left_wall_py" class="collider" type="box" size="0.055 0.0425 0.06" pos="0 0.0975 0.06" material="socket_left"/>
      <geom name="hole_left_wall_ny" class="collider" type="box" size="0.055 0.0425 0.06" pos="0 -0.0975 0.06" material="socket_left"/>
      <site name="hole_left_bottom" pos="0 0 0" rgba="0 1 0 1"/>
    </body>
    <body name="hole_right" pos="0.75 -0.25 -0.52">
      <geom name="hole_right_floor" class="collider" type="box" size="0.14 0.14 0.01" pos="0 0 -0.01" material="socket_right"/>
      <geom name="hole_right_wall_px" class="collider" type="box" size="0.0425 0.14 0.06" pos="0.0975 0 0.06" material="socket_right"/>
      <geom name="hole_right_wall_nx" class="collider" type="box" size="0.0425 0.14 0.06" pos="-0.0975 0 0.06" material="socket_right"/>
      <geom name="hole_right_wall_py" class="collider" type="box" size="0.055 0.0425 0.06" pos="0 0.0975 0.06" material="socket_right"/>
      <geom name="hole_right_wall_ny" class="collider" type="box" size="0.055 0.0425 0.06" pos="0 -0.0975 0.06" material="socket_right"/>
      <site name="hole_right_bottom" pos="0 0 0" rgba="0 0 1 1"/>
    </body>
  </worldbody>
</mujoco>
