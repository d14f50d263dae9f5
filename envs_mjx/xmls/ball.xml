<!-- The ball agent: a solid sphere of radius 0.5 m and 0.3 kg (inertia 2/5 m r^2 = 0.03).
     Friction 0.88 is the reference's ball-floor product 1.1 x 0.8 (pybullet multiplies the two
     bodies' coefficients; MuJoCo takes the larger, so the floor's own value is set lower).
     Rolling resistance and pybullet's velocity damping are applied by the env as an external
     wrench (envs_mjx/agents.py): MuJoCo's condim-6 rolling friction makes a rolling ball slip. -->
<mujoco>
  <worldbody>
    <body name="agent" pos="0 0 0.5">
      <freejoint name="agent_root"/>
      <geom name="agent_geom" type="sphere" size="0.5" mass="0.3" friction="0.88 0 0"
            condim="3" rgba="0.9 0.3 0.2 1"/>
    </body>
  </worldbody>
</mujoco>
