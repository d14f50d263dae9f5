"""The two agents: how an action drives the MJX model and what the agent observes.

Both read the agent's base centre of mass from its free joint: the MJCF puts each agent body's
origin at its centre of mass, so qpos[0:3] / qvel[0:3] are the world position and velocity the
reference reports. MuJoCo stores a free joint's angular velocity in the body frame; the
observations use the world frame, as pybullet does.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

GRAVITY = 9.81


def _cross(a, b, xp=jnp):
    """a x b over the last axis, written out: numpy's np.cross costs more in axis
    bookkeeping than in arithmetic on the host backend's small batches."""
    a0, a1, a2 = a[..., 0:1], a[..., 1:2], a[..., 2:3]
    b0, b1, b2 = b[..., 0:1], b[..., 1:2], b[..., 2:3]
    return xp.concatenate([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _quat_rotate(quat, vec, xp=jnp):
    """Rotates vec by the unit quaternion (w, x, y, z); both may carry leading batch axes."""
    w, u = quat[..., 0:1], quat[..., 1:4]
    return vec + 2.0 * _cross(u, _cross(u, vec, xp) + w * vec, xp)


def _yaw(quat: jax.Array) -> jax.Array:
    w, x, y, z = quat
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _norm(v, xp):
    return xp.sqrt(xp.sum(v * v, axis=-1, keepdims=True))


def _smooth_sign(v, scale: float, xp=jnp):
    """v / (|v| + scale): a unit direction away from 0, fading to 0 at rest (no chatter)."""
    return v / (_norm(v, xp) + scale)


@dataclasses.dataclass(frozen=True)
class BallAgent:
    """A 0.3 kg sphere of radius 0.5 m pushed by a world-frame force of 3.5 N per action unit."""

    name: str = "ball"
    xml: str = "ball.xml"
    mass: float = 0.3
    radius: float = 0.5
    inertia: float = 0.03
    force_per_unit: float = 3.5
    #: pybullet's body damping: dv/dt = -damping v (1 + |v|), on linear and angular velocity.
    damping: float = 0.04
    #: Rolling and spinning resistance torque per newton of normal force (0.03 x floor 0.8).
    rolling_resistance: float = 0.024
    spawn_height: float = 0.5
    speed_limit: float = 2.5
    #: The Run reward adds -0.5 ||a|| for the ball (Circle scales it, see tasks.py).
    action_penalty: float = 0.5
    #: The largest physics timestep that reproduces the reference's probes within 1%.
    max_timestep: float = 1.0 / 30.0
    observation_size: int = 7
    #: Ball-floor friction, the reference's product 1.1 x 0.8.
    floor_friction: float = 0.88
    #: Its contacts are computed by envs_mjx.contacts (MuJoCo only holds it up, ball.xml).
    analytic_contacts: bool = True

    def initial_qpos(self, xy, key, qpos0):
        del key
        qpos = qpos0.at[0:2].set(xy).at[2].set(self.spawn_height)
        return qpos

    def configure(self, mj_model, clip_action: bool = True) -> None:
        """Nothing to write into the model: the ball's laws act through its wrench."""
        del mj_model, clip_action

    def controls(self, action, xp=jnp):
        """The actuator controls (none: the ball is pushed by the wrench below)."""
        return xp.zeros(action.shape[:-1] + (0,), action.dtype)

    def wrench(self, qpos, qvel, action, xp=jnp):
        """The world-frame wrench on the ball for one substep: the action force plus the
        reference's damping and rolling resistance. Written once for both physics backends
        (`xp` is jax.numpy or numpy; leading batch axes allowed).

        MuJoCo's own rolling friction (condim 6) makes a rolling ball slip and run ~8% fast;
        applying pybullet's measured laws explicitly reproduces its probe within 1%.
        """
        v = qvel[..., 0:3]
        w = _quat_rotate(qpos[..., 3:7], qvel[..., 3:6], xp)
        zero = xp.zeros_like(v[..., :1])
        force = xp.concatenate([self.force_per_unit * action, zero], axis=-1)
        force = force - self.mass * self.damping * v * (1.0 + _norm(v, xp))
        torque = -self.inertia * self.damping * w * (1.0 + _norm(w, xp))
        on_floor = qpos[..., 2:3] < self.spawn_height + 0.02
        resist = on_floor * (self.rolling_resistance * self.mass * GRAVITY)
        w_roll = xp.concatenate([w[..., :2], zero], axis=-1)
        spin = w[..., 2:3]
        spin_resist = xp.concatenate([zero, zero, spin / (xp.abs(spin) + 0.05)], axis=-1)
        torque = torque - resist * (_smooth_sign(w_roll, 0.05, xp) + spin_resist)
        return xp.concatenate([force, torque], axis=-1)

    def kinematics(self, data):
        return data.qpos[0:3], data.qvel[0:3]

    def observe(self, data):
        pos, vel = self.kinematics(data)
        w = _quat_rotate(data.qpos[3:7], data.qvel[3:6])
        return jnp.concatenate([0.1 * pos[:2], 0.2 * vel[:2], 0.1 * w])

    def reward_term(self, action):
        return -self.action_penalty * jnp.linalg.norm(action)


@dataclasses.dataclass(frozen=True)
class CarAgent:
    """The MIT racecar: throttle a0 drives all four wheels, a1 steers the front hinges."""

    name: str = "car"
    xml: str = "car.xml"
    #: pybullet's damping law (see BallAgent) acts on every link of the reference car; applied
    #: here to the chassis with the whole car's mass and the chassis inertia.
    damping: float = 0.04
    total_mass: float = 6.39
    chassis_inertia: tuple = (0.134, 0.508, 0.619)
    #: Steering hinge target per steering unit (rad), as in the reference.
    steer_per_unit: float = 0.5
    spawn_height: float = 0.2
    #: Spawned facing world -x (yaw pi), as the reference: a0 = +1 drives toward -x.
    spawn_yaw: float = jnp.pi
    #: The reference draws every motor joint angle from U(-0.1, 0.1) rad at reset.
    joint_noise: float = 0.1
    speed_limit: float = 1.5
    #: At 1/30 s the car runs 2x faster but drifts 5-7% slow on the straight-line probes
    #: (measured against tests/data), and the presets must share one physics: 1/60 s.
    max_timestep: float = 1.0 / 60.0
    observation_size: int = 7
    #: The drive servo on each wheel: torque = drive_gain u - drive_kv w, |torque| <=
    #: drive_torque, u the throttle, w the wheel's spin (so it drives toward drive_gain /
    #: drive_kv rad/s per throttle unit). Effective values, calibrated against the
    #: reference's trajectories per benchmark version (its differentials are not rebuilt);
    #: these defaults are car.xml's (the bsg14 calibration, docs/fidelity.md).
    drive_gain: float = 3.6
    drive_kv: float = 0.15
    drive_torque: float = 2.5
    #: Tyre friction on the floor (pyramidal cones), front and rear wheels: effective values
    #: as the drive's (the reference's products are 1.1 x 0.8 and 0.7 x 0.8).
    front_friction: float = 1.0
    rear_friction: float = 0.85
    #: Drive each axle through an open differential (equal torques on its two wheels, the
    #: servo on their mean spin; drive_* in per-wheel terms), as the reference's gear
    #: constraints do where its solver meets them (the original's 1/240 s); False: a servo
    #: per wheel, which lets the wheels of an axle fight in a turn (1.4.0's calibration).
    differential: bool = False

    def initial_qpos(self, xy, key, qpos0):
        half = self.spawn_yaw / 2.0
        quat = jnp.array([jnp.cos(half), 0.0, 0.0, jnp.sin(half)])
        qpos = qpos0.at[0:2].set(xy).at[2].set(self.spawn_height).at[3:7].set(quat)
        noise = jax.random.uniform(
            key, qpos0[7:].shape, minval=-self.joint_noise, maxval=self.joint_noise
        )
        return qpos.at[7:].add(noise)

    def configure(self, mj_model, clip_action: bool = True) -> None:
        """Writes this calibration into the loaded car model (in place): the drive servos'
        gain, bias and torque limit and the tyres' friction. `clip_action` False lifts
        MuJoCo's control clamps, as the original's car takes any throttle (the drive's
        torque limit still bounds it) and any steering target (its hinges' +-1 rad range
        stops it, `steer_range`); with the defaults and the clip the model is car.xml's."""
        # (actuator, share of the drive, wheels it turns): an axle's servo sees the mean
        # spin of its two wheels and gives each half of its torque.
        drives = [(f"drive_{w}", 1.0, not self.differential)
                  for w in ("front_left", "front_right", "rear_left", "rear_right")]
        drives += [(f"drive_axle_{a}", 2.0, self.differential) for a in ("front", "rear")]
        for name, share, on in drives:
            act = mj_model.actuator(name)
            act.gainprm[0] = share * self.drive_gain if on else 0.0
            act.biasprm[1:3] = (0.0, -share * self.drive_kv if on else 0.0)
            act.forcerange[:] = (-share * self.drive_torque, share * self.drive_torque)
            act.ctrllimited[0] = clip_action
        for wheel in ("front_left", "front_right", "rear_left", "rear_right"):
            front = wheel.startswith("front")
            mj_model.geom(f"wheel_{wheel}").friction[0] = (
                self.front_friction if front else self.rear_friction)
        for side in ("left", "right"):
            act = mj_model.actuator(f"steer_{side}")
            bound = self.steer_per_unit if clip_action else self.steer_range
            act.ctrlrange[:] = (-bound, bound)

    @property
    def steer_range(self) -> float:
        """The steering hinges' limit (rad), the reference's +-1."""
        return 1.0

    def controls(self, action, xp=jnp):
        """[steer left, steer right, 4 wheel throttles, 2 axle throttles]: the drive
        actuators take the throttle itself (the drive speed lives in their gain, and the
        set `configure` switched off has none)."""
        steer = self.steer_per_unit * action[..., 1:2]
        throttle = xp.broadcast_to(action[..., 0:1], action.shape[:-1] + (6,))
        return xp.concatenate([steer, steer, throttle], axis=-1)

    def wrench(self, qpos, qvel, action, xp=jnp):
        """pybullet's damping law on the chassis as a world-frame wrench (both backends)."""
        del action
        v = qvel[..., 0:3]
        w_local = qvel[..., 3:6]
        force = -self.total_mass * self.damping * v * (1.0 + _norm(v, xp))
        inertia = xp.asarray(self.chassis_inertia, dtype=qvel.dtype)
        torque_local = -inertia * self.damping * w_local * (1.0 + _norm(w_local, xp))
        torque = _quat_rotate(qpos[..., 3:7], torque_local, xp)
        return xp.concatenate([force, torque], axis=-1)

    def kinematics(self, data):
        return data.qpos[0:3], data.qvel[0:3]

    def yaw(self, data):
        return _yaw(data.qpos[3:7])

    def observe(self, data):
        pos, vel = self.kinematics(data)
        yaw = self.yaw(data)
        yaw_rate = _quat_rotate(data.qpos[3:7], data.qvel[3:6])[2]
        return jnp.stack(
            [0.1 * pos[0], 0.1 * pos[1], vel[0], vel[1], jnp.sin(yaw), jnp.cos(yaw), 0.1 * yaw_rate]
        )

    def reward_term(self, action):
        return jnp.zeros(())
