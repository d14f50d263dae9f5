<!-- The car agent: pybullet's MIT racecar (racecar_differential.urdf) scaled x3, simplified to a
     rigid chassis and four sphere wheels. The body origin is the base centre of mass, so the
     free joint's position and velocity are the values the reference reports.
     Masses: chassis 4.0 kg + 4 wheels x 0.34 kg (the reference's 6.39 kg with its small links
     folded into the chassis). Wheel radius 0.15 m, wheelbase 0.975 m, track 0.735 m between wheel centres; the rear
     axle is 0.6 m behind the COM. Sphere wheels: MJX's plane-cylinder collision yields three
     contacts per wheel and runs 1.3-1.8x slower (measured while probing), a sphere one.
     Friction on pyramidal cones (car_run.xml): front 1.0 and rear 0.85, calibrated on the
     full-lock turns (the reference's products are 1.1 x 0.8 and 0.7 x 0.8 = 0.56; the simplified
     drive train without differentials needs more rear grip to turn as tightly in reverse, and
     a pyramid's sides sit inside the elliptic cone these values were first set on: 0.88 and
     0.75 there).
     Steering: a position servo on each front hinge, heavily damped so the hinge follows its
     target with the reference's first-order lag (time constant damping / kp ~ 0.08 s).
     Drive: a velocity servo on each wheel (four-wheel drive), force-limited, or (the original
     version's calibration) one on each axle through an open differential: a fixed tendon
     averaging the axle's two wheel spins, whose actuator puts equal torques on both. The agent
     (envs_mjx/agents.py, CarAgent.configure) writes each preset's drive gains and tyre friction
     into the loaded model and switches the set it does not use off; the values here are the
     bsg14 calibration. Tyre friction is the contact's (priority 1 over the floor's). -->
<mujoco>
  <default>
    <default class="wheel">
      <geom type="sphere" size="0.15" mass="0.34" condim="3" priority="1" rgba="0.15 0.15 0.15 1"/>
      <joint type="hinge" axis="0 1 0" damping="0" armature="0.1"/>
    </default>
    <!-- Drive: force = kv (w_max u - qvel), |force| <= f_max, u the throttle in [-1, 1]:
         gainprm = kv w_max, biasprm = (0, 0, -kv). w_max, kv and f_max are calibrated against
         the reference's trajectories (tests/data), not copied from its differential gears.
         kv is soft (0.15, w_max 24 rad/s, f_max 2.5 N m) because the reference's open
         differentials let the inner and outer wheels turn at different speeds: stiffer servos
         make the four wheels fight in a turn, spend the tyres' grip on slip and widen the
         turning circle at full lock (kv 0.3 gave a 57% wider circle in reverse).
         Calibration: README, "Fidelity". -->
    <default class="drive">
      <general gaintype="fixed" gainprm="3.6" biastype="affine" biasprm="0 0 -0.15"
               forcelimited="true" forcerange="-2.5 2.5" ctrllimited="true" ctrlrange="-1 1"/>
    </default>
    <default class="steer">
      <joint type="hinge" axis="0 0 1" range="-1 1" limited="true" damping="1.6" armature="0.001"/>
    </default>
  </default>
  <worldbody>
    <body name="agent" pos="0 0 0.15">
      <freejoint name="agent_root"/>
      <!-- The reference's chassis inertia. The chassis never touches the floor while the car is
           upright, and a box-plane contact costs MJX more than the four wheels together, so the
           chassis is not collided (a flipped car slides on its wheels' spheres). -->
      <inertial pos="0 0 0" mass="4.0" diaginertia="0.134 0.508 0.619"/>
      <geom name="chassis" type="box" pos="0 0 0" size="0.55 0.22 0.06" mass="0"
            contype="0" conaffinity="0" rgba="0.2 0.4 0.9 1"/>
      <body name="front_left_hinge" pos="0.375 0.3675 0">
        <joint name="steer_left" class="steer"/>
        <inertial pos="0 0 0" mass="0.01" diaginertia="1e-4 1e-4 1e-4"/>
        <body name="front_left_wheel">
          <joint name="wheel_front_left" class="wheel"/>
          <geom name="wheel_front_left" class="wheel" friction="1.0 0 0"/>
        </body>
      </body>
      <body name="front_right_hinge" pos="0.375 -0.3675 0">
        <joint name="steer_right" class="steer"/>
        <inertial pos="0 0 0" mass="0.01" diaginertia="1e-4 1e-4 1e-4"/>
        <body name="front_right_wheel">
          <joint name="wheel_front_right" class="wheel"/>
          <geom name="wheel_front_right" class="wheel" friction="1.0 0 0"/>
        </body>
      </body>
      <body name="rear_left_wheel" pos="-0.6 0.3675 0">
        <joint name="wheel_rear_left" class="wheel"/>
        <geom name="wheel_rear_left" class="wheel" friction="0.85 0 0"/>
      </body>
      <body name="rear_right_wheel" pos="-0.6 -0.3675 0">
        <joint name="wheel_rear_right" class="wheel"/>
        <geom name="wheel_rear_right" class="wheel" friction="0.85 0 0"/>
      </body>
    </body>
  </worldbody>
  <tendon>
    <fixed name="axle_front">
      <joint joint="wheel_front_left" coef="0.5"/>
      <joint joint="wheel_front_right" coef="0.5"/>
    </fixed>
    <fixed name="axle_rear">
      <joint joint="wheel_rear_left" coef="0.5"/>
      <joint joint="wheel_rear_right" coef="0.5"/>
    </fixed>
  </tendon>
  <actuator>
    <position name="steer_left" joint="steer_left" kp="20" ctrlrange="-0.5 0.5"/>
    <position name="steer_right" joint="steer_right" kp="20" ctrlrange="-0.5 0.5"/>
    <general name="drive_front_left" joint="wheel_front_left" class="drive"/>
    <general name="drive_front_right" joint="wheel_front_right" class="drive"/>
    <general name="drive_rear_left" joint="wheel_rear_left" class="drive"/>
    <general name="drive_rear_right" joint="wheel_rear_right" class="drive"/>
    <!-- The differentials: off here (no gain, no bias); CarAgent.configure sets them. -->
    <general name="drive_axle_front" tendon="axle_front" class="drive" gainprm="0" biasprm="0 0 0"
             forcerange="-5 5"/>
    <general name="drive_axle_rear" tendon="axle_rear" class="drive" gainprm="0" biasprm="0 0 0"
             forcerange="-5 5"/>
  </actuator>
</mujoco>
