<!-- car_run: the car agent in the run world. The timestep is set by the env from its preset
     (env dt / substeps); the solver options are fixed here. Newton with up to 10 iterations and 20 line-search steps:
     enough that MuJoCo C and MJX both converge, so the two backends take the same steps (fewer
     left both unconverged, each differently, and let random actions bounce the car). MuJoCo C
     stops early at its tolerance. Pyramidal friction cones: the elliptic cone's Newton solve
     cost a quarter of the car's step, and with the wheels' friction recalibrated (car.xml) the
     turns, straight runs and jittery actions match the reference as closely (README,
     Fidelity). -->
<mujoco model="car_run">
  <compiler angle="radian"/>
  <option timestep="0.0166667" integrator="implicitfast" solver="Newton" iterations="10" ls_iterations="20"
          cone="pyramidal"/>
  <include file="world_run.xml"/>
  <include file="car.xml"/>
</mujoco>
