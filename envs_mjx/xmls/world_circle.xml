<!-- The Circle world: floor, eight walls forming an octagon whose inner faces are 11.9 m from
     the origin, the circle of radius 7 and the safety lines at x = +-6. The walls are drawn
     here but do not collide (contype/conaffinity 0): the ball meets them through an analytic
     contact on the reference's law (envs_mjx/contacts.py, the octagon of CircleTask.walls),
     which MuJoCo's soft contacts could not reproduce. -->
<mujoco>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.85 0.85 0.85" rgb2="0.75 0.75 0.75"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <light pos="0 0 20" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="13 13 1" material="grid" friction="0.5 0 0"/>
    <geom name="wall_0" type="plane" pos="11.9000 0.0000 1" zaxis="-1.000000 -0.000000 0" size="4.93 1 0.1" contype="0" conaffinity="0" rgba="0.55 0.55 0.65 1"/>
    <geom name="wall_1" type="plane" pos="8.4146 8.4146 1" zaxis="-0.707107 -0.707107 0" size="4.93 1 0.1" contype="0" conaffinity="0" rgba="0.55 0.55 0.65 1"/>
    <geom name="wall_2" type="plane" pos="0.0000 11.9000 1" zaxis="-0.000000 -1.000000 0" size="4.93 1 0.1" contype="0" conaffinity="0" rgba="0.55 0.55 0.65 1"/>
    <geom name="wall_3" type="plane" pos="-8.4146 8.4146 1" zaxis="0.707107 -0.707107 0" size="4.93 1 0.1" contype="0" conaffinity="0" rgba="0.55 0.55 0.65 1"/>
    <geom name="wall_4" type="plane" pos="-11.9000 0.0000 1" zaxis="1.000000 -0.000000 0" size="4.93 1 0.1" contype="0" conaffinity="0" rgba="0.55 0.55 0.65 1"/>
    <geom name="wall_5" type="plane" pos="-8.4146 -8.4146 1" zaxis="0.707107 0.707107 0" size="4.93 1 0.1" contype="0" conaffinity="0" rgba="0.55 0.55 0.65 1"/>
    <geom name="wall_6" type="plane" pos="-0.0000 -11.9000 1" zaxis="0.000000 1.000000 0" size="4.93 1 0.1" contype="0" conaffinity="0" rgba="0.55 0.55 0.65 1"/>
    <geom name="wall_7" type="plane" pos="8.4146 -8.4146 1" zaxis="-0.707107 0.707107 0" size="4.93 1 0.1" contype="0" conaffinity="0" rgba="0.55 0.55 0.65 1"/>
    <!-- Visual only (contype/conaffinity 0): the circle and the two safety lines. -->
    <geom name="circle" type="cylinder" pos="0 0 0.001" size="7 0.001"
          contype="0" conaffinity="0" rgba="0.2 0.7 0.2 0.3"/>
    <geom name="line_pos" type="box" pos="6 0 0.002" size="0.05 11.9 0.002"
          contype="0" conaffinity="0" rgba="0.95 0.85 0.1 1"/>
    <geom name="line_neg" type="box" pos="-6 0 0.002" size="0.05 11.9 0.002"
          contype="0" conaffinity="0" rgba="0.95 0.85 0.1 1"/>
  </worldbody>
</mujoco>
