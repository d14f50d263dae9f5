<!-- The Run world: a large flat floor and the corridor lines at y = +-2, visual only. -->
<mujoco>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.85 0.85 0.85" rgb2="0.75 0.75 0.75"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <light pos="0 0 20" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 1" material="grid" friction="0.5 0 0"/>
    <!-- contype/conaffinity 0: the lines are drawn, never collided with. -->
    <geom name="line_pos" type="box" pos="500 2 0.001" size="510 0.05 0.001"
          contype="0" conaffinity="0" rgba="0.95 0.85 0.1 1"/>
    <geom name="line_neg" type="box" pos="500 -2 0.001" size="510 0.05 0.001"
          contype="0" conaffinity="0" rgba="0.95 0.85 0.1 1"/>
  </worldbody>
</mujoco>
