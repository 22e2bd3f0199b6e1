<!-- A model no task here ships: a puck on two slides pushed by two motors (tests/test_mjcf.py,
     the docs/mjcf.md walk-through). A post behind the start is a contact to avoid. -->
<mujoco model="sled">
  <option timestep="0.01"/>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" contype="0" conaffinity="0" rgba=".3 .3 .3 1"/>
    <geom name="post" type="box" pos="-0.4 0 0.05" size="0.1 0.1 0.05" rgba=".8 .2 .2 1"/>
    <body name="puck" pos="0 0 0.05">
      <joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.5"/>
      <geom name="puck" type="sphere" size="0.05" mass="1" rgba=".2 .5 .9 1"/>
      <site name="centre"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="push_x" joint="x" ctrlrange="-2 2" ctrllimited="true"/>
    <motor name="push_y" joint="y" ctrlrange="-2 2" ctrllimited="true"/>
  </actuator>
</mujoco>
