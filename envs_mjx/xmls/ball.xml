<!-- The ball agent: a solid sphere of radius 0.5 m and 0.3 kg (inertia 2/5 m r^2 = 0.03).
     MuJoCo only holds it up: its floor contact is frictionless (condim 1; priority 1 makes
     the ball's condim the contact's). Friction (the reference's product 1.1 x 0.8 = 0.88),
     the walls, rolling resistance and pybullet's velocity damping are applied by the env as
     an external wrench on every substep (envs_mjx/agents.py, envs_mjx/contacts.py): MuJoCo's
     soft friction stops a sliding ball in one substep and throws it up doing so, and its
     condim-6 rolling friction makes a rolling ball slip. -->
<mujoco>
  <worldbody>
    <body name="agent" pos="0 0 0.5">
      <freejoint name="agent_root"/>
      <geom name="agent_geom" type="sphere" size="0.5" mass="0.3"
            condim="1" priority="1" rgba="0.9 0.3 0.2 1"/>
    </body>
  </worldbody>
</mujoco>
