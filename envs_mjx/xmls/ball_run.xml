<!-- ball_run: the ball agent in the run world. The timestep is set by the env from its preset
     (env dt / substeps); the solver options are fixed here. Newton with 2 iterations: with fewer,
     MJX's solution still passes the probes but random actions launch the ball or flip the car
     (measured while probing). Elliptic friction cones: the reference's friction is isotropic. -->
<mujoco model="ball_run">
  <compiler angle="radian"/>
  <option timestep="0.0166667" integrator="Euler" solver="Newton" iterations="2" ls_iterations="4"
          cone="elliptic"/>
  <include file="world_run.xml"/>
  <include file="ball.xml"/>
</mujoco>
