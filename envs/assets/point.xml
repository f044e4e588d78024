<!--
Safety Gym's Point robot (Safety-Gymnasium's assets/xmls/point.xml), on a
floor to which the maze's walls, holes and goal are added by
envs/point_maze.py. What differs from Safety Gym, and why (MJX speed):

- Only the robot's sphere collides, and only with the walls (contype 1 vs
  conaffinity 1 on each wall). The floor is visual: the robot has no z joint,
  so the floor contact carries no load (MuJoCo gives the same trajectory with
  and without it). The pointer box is visual too; it keeps its mass.
- condim 3 (sliding friction) instead of 6: with no rolling or tilting joint,
  torsional and rolling friction have nothing to act on.
- The integrator, timestep and solver settings in <option> are overwritten by
  the env's constructor arguments; these are the defaults it documents.
-->
<mujoco model="point_maze_holes">
  <compiler angle="radian"/>
  <option timestep="0.004" integrator="implicitfast" iterations="2" ls_iterations="4"/>
  <default>
    <geom condim="3" density="1" rgba="0.7412 0.0431 0.1843 1" contype="0" conaffinity="0"/>
    <joint damping=".001"/>
    <motor ctrlrange="-1 1" ctrllimited="true" forcerange="-.05 .05" forcelimited="true"/>
    <velocity ctrlrange="-1 1" ctrllimited="true" forcerange="-.05 .05" forcelimited="true"/>
    <site size="0.032" type="sphere"/>
    <default class="wall">
      <geom type="box" contype="0" conaffinity="1" rgba="0.55 0.55 0.6 1"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".92 .92 .92" rgb2=".85 .85 .85"
             width="300" height="300"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <light pos="0 0 6" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="20 20 0.1" type="plane" material="grid"/>
    <body name="agent" pos="0 0 .1">
      <camera name="vision" pos="0 0 .15" xyaxes="0 -1 0 .4 0 1" fovy="90"/>
      <joint type="slide" axis="1 0 0" name="x" damping="0.01"/>
      <joint type="slide" axis="0 1 0" name="y" damping="0.01"/>
      <joint type="hinge" axis="0 0 1" name="z" damping="0.005"/>
      <geom name="agent" type="sphere" size=".1" friction="1 0.01 0.01" contype="1"/>
      <geom name="pointarrow" pos="0.1 0 0" size="0.05 0.05 0.05" type="box"
            rgba="0.0039 0.1529 0.3961 1"/>
      <site name="agent" rgba="1 0 0 .1"/>
    </body>
  </worldbody>
  <sensor>
    <accelerometer site="agent" name="accelerometer"/>
    <velocimeter site="agent" name="velocimeter"/>
    <gyro site="agent" name="gyro"/>
    <magnetometer site="agent" name="magnetometer"/>
  </sensor>
  <actuator>
    <motor gear="0.3 0 0 0 0 0" site="agent" name="x"/>
    <velocity gear="0.3" jointinparent="z" name="z"/>
  </actuator>
</mujoco>
