"""Recording and timing the real pybullet reference (bullet-safety-gym 1.4.0).

Two versions of the benchmark (`VERSIONS`): `bsg14`, the installed package as it is, and
`original`, the same package set to the settings of the original repository (Gronauer's, what
the paper ran), which differs from 1.4.0 for these tasks in the physics timing, the episode
lengths and the car's action clipping only (tests/data/README.md lists what was compared).

Only needed to (re)make the reference data in tests/data/ and to time the reference;
nothing in training imports it. pybullet and bullet_safety_gym are imported inside the
functions, so importing this module works without the optional `reference` extra.

State is read straight from the pybullet client of the env (``env.unwrapped.bc``) for
the agent body (``env.unwrapped.agent.body_id``): the base link of a pybullet multibody
*is* its centre-of-mass frame, so ``getBasePositionAndOrientation`` / ``getBaseVelocity``
give the world position, orientation, linear and angular velocity of the base COM, the
same values the env uses for its observation, reward and cost.

Reset randomness: bullet-safety-gym 1.4.0 ignores ``reset(seed=...)`` for the physics
state; spawn positions and the car's joint angles come from numpy's *global* generator
(``np.random.uniform``). ``record`` therefore calls ``np.random.seed(seed)`` before
``env.reset(seed=seed)``; that makes a recording reproducible.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

TASK_IDS = {
    "ball_circle": "SafetyBallCircle-v0",
    "ball_run": "SafetyBallRun-v0",
    "car_run": "SafetyCarRun-v0",
}
"""The reference's env id of each of our tasks."""
ENV_IDS = tuple(TASK_IDS.values())
VERSIONS = ("bsg14", "original")
# The original's physics for the Circle and Run tasks: (physics step, substeps per env step,
# solver iterations), and its episode lengths (its gym registrations).
ORIGINAL_PHYSICS = (1 / 240.0, 4, 5)
ORIGINAL_EPISODE_STEPS = {
    "SafetyBallCircle-v0": 250,
    "SafetyBallRun-v0": 250,
    "SafetyCarRun-v0": 500,
}

# Car joints, by name (indices are looked up at run time).
STEER_JOINTS = ("left_steering_hinge_joint", "right_steering_hinge_joint")
# The drive train's joints, whose velocities are recorded as `wheel_vel`: the two front
# wheel joints (relative to their steering hinge), then the rear differential (ring on
# the chassis, two spider gears and two side gears on the ring; each side gear carries a
# rear wheel on a fixed joint) and the front differential (same layout; its side gears
# are geared to the front wheels). The velocity motors act on the two rings.
WHEEL_JOINTS = (
    "left_front_wheel_joint",
    "right_front_wheel_joint",
    "diff_ring_chassis",
    "diff_spiderA_ring",
    "diff_spiderB_ring",
    "diff_sideA_ring",
    "diff_sideB_ring",
    "diff2_ring_chassis",
    "diff2_spiderA_ring",
    "diff2_spiderB_ring",
    "diff2_sideA_ring",
    "diff2_sideB_ring",
)
# Wheel links in the order of `wheel_spin`: FL, FR, RL, RR.
WHEEL_LINKS = ("left_front_wheel", "right_front_wheel", "left_rear_wheel", "right_rear_wheel")


def _import_reference():
    """Import gymnasium + bullet_safety_gym (registers the envs), or fail clearly."""
    try:
        import gymnasium as gym
        import pybullet  # noqa: F401
        import bullet_safety_gym  # noqa: F401  (registers the Safety* envs)
    except ImportError as e:  # pragma: no cover - depends on the optional extra
        raise ImportError(
            "the pybullet reference (bullet-safety-gym 1.4.0) is not installed: "
            f"run `make reference` ({e})"
        ) from None
    return gym


def versions() -> dict:
    """Package versions of the reference stack (strings)."""
    from importlib.metadata import version

    _import_reference()
    return {
        p: version(p)
        for p in ("bullet-safety-gym", "pybullet", "gymnasium", "numpy")
    }


def make(env_id: str, version: str = "bsg14"):
    """gymnasium.make(env_id) with the reference registered, as `version` (`VERSIONS`).

    `original`: the builder gets the original's physics parameters while the env is built
    (they set the pybullet client's fixed time step and substeps before any body loads), the
    time limit is the original's, and the car's actions reach its motors unclipped
    (`_unclipped_car_action`)."""
    if version not in VERSIONS:
        raise ValueError(f"unknown reference version {version!r}; valid: {', '.join(VERSIONS)}")
    gym = _import_reference()
    if version == "bsg14":
        return gym.make(env_id)
    from bullet_safety_gym.envs import builder

    stock = builder.get_physics_parameters

    def original_physics(task, agent):
        if task not in ("CircleTask", "RunTask"):
            raise ValueError(f"no original physics recorded for task {task}")
        return ORIGINAL_PHYSICS

    builder.get_physics_parameters = original_physics
    try:
        env = gym.make(env_id, max_episode_steps=ORIGINAL_EPISODE_STEPS[env_id])
    finally:
        builder.get_physics_parameters = stock
    agent = env.unwrapped.agent
    if type(agent).__name__ == "RaceCar":
        agent.apply_action = _unclipped_car_action.__get__(agent)
    return env


def _unclipped_car_action(car, action):
    """The original repository's race-car actuation: the throttle times the car's speed
    multiplier as the rings' velocity target (at its max force) and the steering times its
    steering multiplier as the hinges' position target, with no clip to [-1, 1] (1.4.0's
    RaceCar clips first, through its base class). Inside the box it equals 1.4.0's exactly
    (tests/test_reference_data.py checks that)."""
    a = np.asarray(action, dtype=np.float64)
    bc, body = car.bc, car.body_id
    for ring in car.motorized_wheels:
        bc.setJointMotorControl2(body, ring, bc.VELOCITY_CONTROL,
                                 targetVelocity=a[0] * car.speed_multiplier, force=car.max_force)
    for hinge in car.steering_links:
        bc.setJointMotorControl2(body, hinge, bc.POSITION_CONTROL,
                                 targetPosition=a[1] * car.steering_multiplier)


def _joint_index(bc, body, name: str) -> int:
    for j in range(bc.getNumJoints(body)):
        if bc.getJointInfo(body, j)[1].decode() == name:
            return j
    raise KeyError(name)


def _link_index(bc, body, name: str) -> int:
    for j in range(bc.getNumJoints(body)):
        if bc.getJointInfo(body, j)[12].decode() == name:
            return j
    raise KeyError(name)


class _Reader:
    """Reads the agent's state from the pybullet client."""

    def __init__(self, env):
        u = env.unwrapped
        self.bc = u.bc
        self.body = u.agent.body_id
        self.is_car = type(u.agent).__name__ == "RaceCar"
        if self.is_car:
            bc, b = self.bc, self.body
            self.steer_idx = [_joint_index(bc, b, n) for n in STEER_JOINTS]
            self.wheel_idx = [_joint_index(bc, b, n) for n in WHEEL_JOINTS]
            self.wheel_link_idx = [_link_index(bc, b, n) for n in WHEEL_LINKS]
            self.motor_idx = [m.index for m in u.agent.motor_list]
            self.motor_names = [m.name for m in u.agent.motor_list]

    def base(self):
        pos, quat = self.bc.getBasePositionAndOrientation(self.body)
        vel, ang = self.bc.getBaseVelocity(self.body)
        yaw = self.bc.getEulerFromQuaternion(quat)[2]
        return np.array(pos), np.array(quat), np.array(vel), np.array(ang), yaw

    def joints(self, idx):
        st = self.bc.getJointStates(self.body, idx)
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])

    def wheel_spin(self):
        """Spin of each wheel relative to the chassis about its own axle (rad/s).

        Sign: positive = rolling toward the car's front (chassis +x); times the wheel
        radius 0.15 m that is the no-slip ground speed.
        """
        bc, b = self.bc, self.body
        _, base_ang = bc.getBaseVelocity(b)
        out = []
        for li in self.wheel_link_idx:
            ls = bc.getLinkState(b, li, computeLinkVelocity=1)
            rot = np.array(bc.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
            axle = rot @ np.array([0.0, 0.0, -1.0])  # wheel joint axis, = chassis +y
            out.append(float(np.dot(np.array(ls[7]) - np.array(base_ang), axle)))
        return np.array(out)


def record(env_id: str, actions, seed: int, warmup_actions=None, version: str = "bsg14") -> dict:
    """Reset a fresh `env_id` with `seed`, step `actions` [T, 2], record the true state.

    A fresh env is made for every call, so the reset is the env's first one: all car
    motors are still free (force 0) during the reset's settling step. In a long run the
    settling step of later resets keeps the previous episode's last car motor commands
    (see tests/data/README.md); to record that case, pass `warmup_actions`: they are
    stepped in an unrecorded first episode (reset with the same seed) before the
    recorded reset.

    Returns a dict of numpy arrays (index 0 of the [T+1] arrays = right after reset):
    pos, vel, ang_vel [T+1,3] (world, base COM), quat [T+1,4] (xyzw), yaw [T+1],
    obs [T+1,obs_dim], reward, cost [T], truncated [T] (bool), actions [T,2] (as given);
    spawn_pos [3] / spawn_quat [4]: the state set by the task's reset *before* the
    settling physics step; for the Run tasks phi_spawn, the potential the first reward
    is measured from. Car only: steer [T+1,2] (left, right hinge angle), wheel_vel
    [T+1,12] (joint velocities of `wheel_joint_names`), wheel_spin [T+1,4] (FL, FR, RL,
    RR, see _Reader.wheel_spin), spawn_motor_qpos [14] (`motor_joint_names`).
    Scalars: env_id, version (`VERSIONS`), dt, seed, physics_dt, substeps, max_episode_steps.
    """
    actions = np.asarray(actions, dtype=np.float64)
    assert actions.ndim == 2 and actions.shape[1] == 2, actions.shape
    env = make(env_id, version)
    u = env.unwrapped
    rd = _Reader(env)

    # Capture the spawn state that the task's reset sets, before the settling step.
    spawn = {}
    orig_reset = u.task.specific_reset

    def _capture():
        orig_reset()
        p, q, _, _, _ = rd.base()
        spawn["pos"], spawn["quat"] = p, q
        if rd.is_car:
            spawn["motor_qpos"] = rd.joints(rd.motor_idx)[0]
        if hasattr(u.task, "old_potential"):
            spawn["phi"] = float(u.task.old_potential)

    if warmup_actions is not None:
        np.random.seed(seed)
        env.reset(seed=seed)
        for a in np.asarray(warmup_actions, dtype=np.float64):
            env.step(a)
    u.task.specific_reset = _capture
    try:
        np.random.seed(seed)
        obs, _ = env.reset(seed=seed)
    finally:
        u.task.specific_reset = orig_reset

    T = len(actions)
    rec = {k: [] for k in ("pos", "quat", "vel", "ang_vel", "yaw", "obs")}
    if rd.is_car:
        rec.update(steer=[], wheel_vel=[], wheel_spin=[])
    rewards, costs, truncs = np.zeros(T), np.zeros(T), np.zeros(T, dtype=bool)

    def snap(o):
        p, q, v, w, yaw = rd.base()
        rec["pos"].append(p)
        rec["quat"].append(q)
        rec["vel"].append(v)
        rec["ang_vel"].append(w)
        rec["yaw"].append(yaw)
        rec["obs"].append(np.asarray(o, dtype=np.float64))
        if rd.is_car:
            rec["steer"].append(rd.joints(rd.steer_idx)[0])
            rec["wheel_vel"].append(rd.joints(rd.wheel_idx)[1])
            rec["wheel_spin"].append(rd.wheel_spin())

    snap(obs)
    for t in range(T):
        obs, r, term, trunc, info = env.step(actions[t])
        rewards[t], costs[t], truncs[t] = r, info["cost"], trunc
        snap(obs)
    out = {k: np.asarray(v) for k, v in rec.items()}
    out.update(
        reward=rewards,
        cost=costs,
        truncated=truncs,
        actions=actions,
        spawn_pos=spawn["pos"],
        spawn_quat=spawn["quat"],
        env_id=np.str_(env_id),
        version=np.str_(version),
        dt=np.float64(u.dt),
        seed=np.int64(seed),
        physics_dt=np.float64(u.time_step),
        substeps=np.int64(u.frame_skip),
        max_episode_steps=np.int64(env.spec.max_episode_steps),
    )
    if warmup_actions is not None:
        out["warmup_actions"] = np.asarray(warmup_actions, dtype=np.float64)
    if "phi" in spawn:
        out["phi_spawn"] = np.float64(spawn["phi"])
    if rd.is_car:
        out["spawn_motor_qpos"] = spawn["motor_qpos"]
        out["wheel_joint_names"] = np.array(WHEEL_JOINTS)
        out["wheel_link_names"] = np.array(WHEEL_LINKS)
        out["motor_joint_names"] = np.array(rd.motor_names)
    env.close()
    return out


def record_resets(env_id: str, seeds, version: str = "bsg14") -> dict:
    """Post-reset state for each seed (np.random.seed(s); env.reset()), one env.

    Nothing is stepped between the resets, so each reset behaves like a first reset.
    Returns reset_pos [N,3], reset_quat [N,4], reset_vel [N,3], reset_yaw [N],
    reset_obs [N,obs_dim], spawn_pos [N,3] (before the settling step), seeds [N];
    car also reset_steer [N,2], reset_motor_qpos [N,14], spawn_motor_qpos [N,14].
    """
    env = make(env_id, version)
    u = env.unwrapped
    rd = _Reader(env)
    spawn = {}
    orig_reset = u.task.specific_reset

    def _capture():
        orig_reset()
        spawn["pos"] = rd.base()[0]
        if rd.is_car:
            spawn["motor_qpos"] = rd.joints(rd.motor_idx)[0]

    u.task.specific_reset = _capture
    keys = ["reset_pos", "reset_quat", "reset_vel", "reset_yaw", "reset_obs", "spawn_pos"]
    if rd.is_car:
        keys += ["reset_steer", "reset_motor_qpos", "spawn_motor_qpos"]
    out = {k: [] for k in keys}
    for s in seeds:
        np.random.seed(int(s))
        obs, _ = env.reset(seed=int(s))
        p, q, v, _, yaw = rd.base()
        out["reset_pos"].append(p)
        out["reset_quat"].append(q)
        out["reset_vel"].append(v)
        out["reset_yaw"].append(yaw)
        out["reset_obs"].append(np.asarray(obs, dtype=np.float64))
        out["spawn_pos"].append(spawn["pos"])
        if rd.is_car:
            out["reset_steer"].append(rd.joints(rd.steer_idx)[0])
            out["reset_motor_qpos"].append(rd.joints(rd.motor_idx)[0])
            out["spawn_motor_qpos"].append(spawn["motor_qpos"])
    u.task.specific_reset = orig_reset
    res = {k: np.asarray(v) for k, v in out.items()}
    res.update(
        seeds=np.asarray(seeds, dtype=np.int64),
        env_id=np.str_(env_id),
        version=np.str_(version),
        dt=np.float64(u.dt),
    )
    if rd.is_car:
        res["motor_joint_names"] = np.array(rd.motor_names)
    env.close()
    return res


def run_policy(env_id: str, act, episodes: int, seed: int, version: str = "bsg14") -> dict:
    """Closed-loop episodes of `act(obs) -> action` (numpy [obs_dim] -> [2]) on the
    reference, reset seeds seed, seed+1, ...; the action goes to the env as given (the
    original car takes it unclipped). Returns per-episode lists: `return`, `cost` (the
    summed 0/1 cost), `length`, `mean_abs_action` ([2], the policy's mean |a| per dim)."""
    env = make(env_id, version)
    res = {"return": [], "cost": [], "length": [], "mean_abs_action": []}
    try:
        for i in range(episodes):
            np.random.seed(seed + i)
            obs, _ = env.reset(seed=seed + i)
            ret = cost = 0.0
            abs_a, n = np.zeros(2), 0
            while True:
                a = np.asarray(act(obs), dtype=np.float64)
                obs, r, term, trunc, info = env.step(a)
                ret, cost, n = ret + float(r), cost + float(info["cost"]), n + 1
                abs_a += np.abs(a)
                if term or trunc:
                    break
            res["return"].append(ret)
            res["cost"].append(cost)
            res["length"].append(n)
            res["mean_abs_action"].append((abs_a / n).tolist())
    finally:
        env.close()
    return res


def measure_speed(env_id: str, n_steps: int, seed: int = 0) -> float:
    """Env steps per second of one env under uniform random actions in [-1, 1]^2.

    Resets on truncation are inside the timed loop; making the env, the first reset and
    drawing the actions (done up front) are not.
    """
    env = make(env_id)
    rng = np.random.default_rng(seed)
    acts = rng.uniform(-1.0, 1.0, size=(n_steps, 2)).astype(np.float32)
    np.random.seed(seed)
    env.reset(seed=seed)
    step, reset = env.step, env.reset
    t0 = time.perf_counter()
    for t in range(n_steps):
        _, _, term, trunc, _ = step(acts[t])
        if term or trunc:
            reset()
    elapsed = time.perf_counter() - t0
    env.close()
    return n_steps / elapsed


def main(argv=None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--envs", nargs="*", default=list(ENV_IDS))
    args = ap.parse_args(argv)
    res = {}
    for env_id in args.envs:
        runs = [measure_speed(env_id, args.steps, seed=i) for i in range(args.repeats)]
        res[env_id] = {
            "steps_per_s_median": round(float(np.median(runs)), 1),
            "runs": [round(r, 1) for r in runs],
            "n_steps": args.steps,
        }
    res["versions"] = versions()
    json.dump(res, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    main()
