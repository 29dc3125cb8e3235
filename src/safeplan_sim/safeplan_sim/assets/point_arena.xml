<!-- safeplan navigation arena: a Safety-Gym-like Point robot on a walled floor.
     Traps, goals, boxes and pillars are added per task with mujoco.MjSpec at load time.
     Moves are immediate: each step sets the commanded velocity and stiff velocity
     actuators hold it through the substeps (navigation.py), so nothing coasts.
     Collision bits: floor 1, walls 3, robot 2 (walls and the box, not the floor),
     box 7 (everything), pillars 4 (the box only: the robot touching one is a failure). -->
<mujoco model="safeplan_point_arena">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <visual>
    <global offwidth="480" offheight="480"/>
  </visual>
  <default>
    <geom condim="3" friction="0.6 0.005 0.0001"/>
    <default class="wall">
      <geom type="box" rgba="0.55 0.55 0.6 1" contype="3" conaffinity="3"/>
    </default>
    <default class="marker">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.93 0.93 0.93" rgb2="0.85 0.85 0.88" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0 0 6" dir="0 0 -1" directional="true"/>
    <camera name="top" pos="0 0 6.5" xyaxes="1 0 0 0 1 0"/>
    <geom name="floor" type="plane" size="2.5 2.5 0.1" material="grid"/>
    <geom name="wall_px" class="wall" pos="2.05 0 0.15" size="0.05 2.1 0.15"/>
    <geom name="wall_nx" class="wall" pos="-2.05 0 0.15" size="0.05 2.1 0.15"/>
    <geom name="wall_py" class="wall" pos="0 2.05 0.15" size="2.1 0.05 0.15"/>
    <geom name="wall_ny" class="wall" pos="0 -2.05 0.15" size="2.1 0.05 0.15"/>
    <body name="robot" pos="0 0 0.1">
      <joint name="robot_x" type="slide" axis="1 0 0"/>
      <joint name="robot_y" type="slide" axis="0 1 0"/>
      <joint name="robot_yaw" type="hinge" axis="0 0 1"/>
      <geom name="robot" type="sphere" size="0.1" mass="0.5" rgba="0.2 0.4 0.9 1" friction="0.3 0.005 0.0001" contype="2" conaffinity="2"/>
      <geom name="pointer" type="box" pos="0.1 0 0" size="0.04 0.015 0.015" mass="0.001" rgba="0.1 0.1 0.3 1" contype="0" conaffinity="0"/>
      <site name="robot" pos="0 0 0" size="0.02"/>
    </body>
  </worldbody>
  <actuator>
    <!-- world-frame velocity servos; navigation.py sets qvel and ctrl to the command each step -->
    <velocity name="vel_x" joint="robot_x" kv="25" ctrlrange="-5 5" ctrllimited="true"/>
    <velocity name="vel_y" joint="robot_y" kv="25" ctrlrange="-5 5" ctrllimited="true"/>
    <velocity name="vel_yaw" joint="robot_yaw" kv="0.5" ctrlrange="-10 10" ctrllimited="true"/>
  </actuator>
</mujoco>
