<!-- ball_circle: the ball agent in the circle world. The timestep is set by the env from its preset
     (env dt / substeps); the solver options are fixed here. Newton with up to 10 iterations:
     enough that MuJoCo C and MJX both converge, so the two backends take the same steps (fewer
     left both unconverged, each differently, and let random actions bounce the car). MuJoCo C
     stops early at its tolerance. The ball's one contact is frictionless (ball.xml), so the
     cone type does not matter; pyramidal, because MJX has no frictionless elliptic contact. -->
<mujoco model="ball_circle">
  <compiler angle="radian"/>
  <option timestep="0.0166667" integrator="Euler" solver="Newton" iterations="10" ls_iterations="4"
          cone="pyramidal"/>
  <include file="world_circle.xml"/>
  <include file="ball.xml"/>
</mujoco>
