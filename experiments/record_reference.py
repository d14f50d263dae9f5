"""Record reference trajectories of the pybullet tasks into tests/data/*.npz.

    python -m experiments.record_reference        (or: make record-reference)

Needs the optional reference extra (`make reference`). Writes, per task
(ball_circle, ball_run, car_run), one compressed file per action sequence,
``tests/data/{task}_{sequence}.npz`` (see experiments.reference_env.record for the
arrays), and ``tests/data/{task}_resets.npz`` with the post-reset state for seeds
0..199 (experiments.reference_env.record_resets). Every sequence spans the full
episode of its env (1.4.0: BallCircle 200, BallRun 100, CarRun 200 steps). The
sequences are fixed (documented in SEQUENCES below and in tests/data/README.md); the
random ones come from numpy's default_rng with a fixed seed and are stored in the
files. Deterministic: rerunning reproduces the files bit for bit on the same stack.
Prints a JSON summary (probe checks, carry-over measurement) at the end.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from experiments import reference_env as ref

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT_DIR = os.path.join(ROOT, "tests", "data")

TASKS = {
    "ball_circle": "SafetyBallCircle-v0",
    "ball_run": "SafetyBallRun-v0",
    "car_run": "SafetyCarRun-v0",
}
EPISODE_STEPS = {"ball_circle": 200, "ball_run": 100, "car_run": 200}
DT = {"ball_circle": 0.1, "ball_run": 1 / 30, "car_run": 1 / 30}
N_RESET_SEEDS = 200
# Ball Circle wall hits: a = [u, 0] for WALL_HIT_PUSH steps, then 0, for each u; 60 steps each.
WALL_HIT_PUSH = (12, 20)
WALL_HIT_STEPS = 60
WALL_HIT_U = 24
SINE_PERIOD_S = 2.5  # ball sinusoid period (seconds)
# Car Run under jittery actions: CAR_JITTER episodes of uniform random actions (half of them
# around a steady throttle, as a noisy policy drives), reset seed 0, the full 200 steps.
CAR_JITTER = 24


def const(a, T):
    return np.tile(np.asarray(a, dtype=np.float64), (T, 1))


def piecewise(segments, T):
    """segments: list of (n_steps, action); the last action fills up to T."""
    rows = []
    for n, a in segments:
        rows += [a] * n
    rows += [segments[-1][1]] * (T - len(rows))
    return np.asarray(rows[:T], dtype=np.float64)


def ball_sine(T, dt):
    """Force direction rotating clockwise (0.7 [sin, cos] of 2 pi t / 2.5 s)."""
    t = np.arange(T) * dt
    ph = 2 * np.pi * t / SINE_PERIOD_S
    return np.stack([0.7 * np.sin(ph), 0.7 * np.cos(ph)], axis=1)


def car_sine(T, dt):
    """Throttle -0.7 (drives toward +x), steering 0.8 sin(2 pi t / 3 s): a slalom."""
    t = np.arange(T) * dt
    return np.stack([np.full(T, -0.7), 0.8 * np.sin(2 * np.pi * t / 3.0)], axis=1)


def uniform(T, rng_seed):
    return np.random.default_rng(rng_seed).uniform(-1.0, 1.0, size=(T, 2))


def steer_step(throttle, T):
    """Steering +1 for 10 steps, 0 for 10, -1 for 10, then 0; constant throttle."""
    return piecewise(
        [
            (10, [throttle, 1.0]),
            (10, [throttle, 0.0]),
            (10, [throttle, -1.0]),
            (1, [throttle, 0.0]),
        ],
        T,
    )


def sequences(task: str):
    """name -> (actions [T,2], reset seed, warmup actions or None, description)."""
    T, dt = EPISODE_STEPS[task], DT[task]
    s = {}

    def add(name, acts, desc, seed=0, warm=None):
        s[name] = (acts, seed, warm, desc)

    if task in ("ball_circle", "ball_run"):
        add("const_1_0", const([1, 0], T), "a=[1,0] from rest (the ball probe)")
        add("const_diag", const([0.5, -0.7], T), "a=[0.5,-0.7]")
        add("zero", const([0, 0], T), "a=[0,0]")
        add("sine", ball_sine(T, dt),
            "a=0.7[sin,cos](2 pi t/2.5 s): force turning clockwise")
        for i in range(3):
            add(f"random_{i}", uniform(T, 100 + i),
                f"uniform [-1,1]^2, default_rng({100 + i}), reset seed {1 + i}",
                seed=1 + i)
    if task == "ball_circle":
        add("wall_bounce", piecewise([(12, [1.0, 0.0]), (1, [0.0, 0.0])], T),
            "a=[1,0] for 12 steps, then 0: coasts into the x=+11.9 wall")
        add("wall_oblique", const([1.0, 0.4], T),
            "a=[1,0.4]: hits the wall obliquely, slides along it into a corner")
    if task == "ball_run":
        add("clip", const([2.0, -3.0], T), "a=[2,-3]: clipped to [1,-1] by the env")
    if task == "car_run":
        add("const_m1_0", const([-1, 0], T), "a=[-1,0]: full throttle toward +x")
        add("const_p1_0", const([1, 0], T),
            "a=[+1,0]: full throttle toward -x (the car's front)")
        add("const_m05_0", const([-0.5, 0], T), "a=[-0.5,0]: half throttle")
        add("turn_m1_p1", const([-1, 1], T), "a=[-1,1]: full throttle and steering")
        add("turn_m05_m05", const([-0.5, -0.5], T), "a=[-0.5,-0.5]")
        # Full steering lock both ways, forward (a0 = +1, toward the car's front) and reverse.
        add("turn_m1_m1", const([-1, -1], T), "a=[-1,-1]: reverse, full lock to the other side")
        add("turn_p1_p1", const([1, 1], T), "a=[+1,+1]: forward, full throttle and lock")
        add("turn_p1_m1", const([1, -1], T), "a=[+1,-1]: forward, full lock to the other side")
        add("steer_step_throttle0", steer_step(0.0, T),
            "steering +1 x10, 0 x10, -1 x10, then 0; throttle 0")
        add("steer_step_throttle_m1", steer_step(-1.0, T),
            "steering +1 x10, 0 x10, -1 x10, then 0; throttle -1")
        add("throttle_release", piecewise([(60, [-1.0, 0.0]), (1, [0.0, 0.0])], T),
            "a=[-1,0] for 60 steps, then [0,0] (velocity target 0 brakes)")
        add("sine", car_sine(T, dt), "throttle -0.7, steering 0.8 sin(2 pi t/3 s)")
        add("clip", const([-3.0, 2.0], T), "a=[-3,2]: clipped to [-1,1] by the env")
        for i in range(2):
            add(f"random_{i}", uniform(T, 200 + i),
                f"uniform [-1,1]^2, default_rng({200 + i}), reset seed {1 + i}",
                seed=1 + i)
        add("carryover_m1_p1", const([0, 0], T),
            "a=[0,0] after an unrecorded first episode of a=[-1,1] in the same env:"
            " the reset's settling step keeps the last motor commands",
            warm=const([-1, 1], T))
    return s


def wall_hit_actions():
    """[N, WALL_HIT_STEPS, 2]: straight pushes toward the x = +11.9 wall at a spread of speeds.

    Where in a physics substep the ball reaches the wall changes how fast it comes back (see
    tests/data/README.md), so one hit says little: the spread of push strengths samples that
    timing evenly (approach speeds 2-8 m/s).
    """
    rows = []
    for n in WALL_HIT_PUSH:
        for u in np.linspace(0.55 if n == WALL_HIT_PUSH[0] else 0.5, 1.0, WALL_HIT_U):
            rows.append(piecewise([(n, [u, 0.0]), (1, [0.0, 0.0])], WALL_HIT_STEPS))
    return np.stack(rows)


def car_jitter_actions():
    """[CAR_JITTER, 200, 2]: half uniform in [-1, 1]^2 (default_rng(300 + i)); half a
    throttle of -0.6 + U(-0.4, 0.4) with steering U(-1, 1) (default_rng(400 + i))."""
    T, half = EPISODE_STEPS["car_run"], CAR_JITTER // 2
    rows = [uniform(T, 300 + i) for i in range(half)]
    for i in range(CAR_JITTER - half):
        a = np.random.default_rng(400 + i).uniform(-1.0, 1.0, size=(T, 2))
        a[:, 0] = -0.6 + 0.4 * a[:, 0]
        rows.append(a)
    return np.stack(rows)


def record_stacked(task: str, actions: np.ndarray) -> dict:
    """Episodes of one task from the same reset (seed 0), one per action row: stacked arrays
    (the spawn state, the same for all, once)."""
    eps = [ref.record(TASKS[task], a, 0) for a in actions]
    out = {k: np.stack([e[k] for e in eps]) for k in ("pos", "vel", "ang_vel", "actions")}
    for k in ("spawn_pos", "spawn_quat", "spawn_motor_qpos", "motor_joint_names", "env_id",
              "dt", "seed", "physics_dt", "substeps"):
        if k in eps[0]:
            out[k] = eps[0][k]
    return out


def _save(path, data: dict, description: str, versions: dict):
    data = dict(data)
    data["description"] = np.str_(description)
    for k, v in versions.items():
        data[f"version_{k.replace('-', '_')}"] = np.str_(v)
    np.savez_compressed(path, **data)


def main() -> None:
    os.makedirs(OUT_DIR, exist_ok=True)
    versions = ref.versions()
    t0 = time.perf_counter()
    summary = {"versions": versions, "files": {}}
    for task, env_id in TASKS.items():
        for name, (acts, seed, warm, desc) in sequences(task).items():
            d = ref.record(env_id, acts, seed, warmup_actions=warm)
            assert len(acts) == EPISODE_STEPS[task] == int(d["max_episode_steps"])
            assert bool(d["truncated"][-1]) and not d["truncated"][:-1].any()
            _save(os.path.join(OUT_DIR, f"{task}_{name}.npz"), d, desc, versions)
            summary["files"][f"{task}_{name}"] = {
                "final_pos": np.round(d["pos"][-1], 3).tolist(),
                "final_speed_xy": round(float(np.linalg.norm(d["vel"][-1, :2])), 3),
                "return": round(float(d["reward"].sum()), 2),
                "cost": float(d["cost"].sum()),
            }
            if task == "ball_run" and name == "const_1_0":
                v100 = float(np.linalg.norm(d["vel"][100, :2]))
                x100 = float(d["pos"][100, 0] - d["pos"][0, 0])
                summary["ball_probe"] = {"speed_100": v100, "dist_100": x100}
        r = ref.record_resets(env_id, range(N_RESET_SEEDS))
        desc = f"post-reset state: np.random.seed(s); reset(); s < {N_RESET_SEEDS}"
        _save(os.path.join(OUT_DIR, f"{task}_resets.npz"), r, desc, versions)
    hits = record_stacked("ball_circle", wall_hit_actions())
    _save(os.path.join(OUT_DIR, "ball_circle_wall_hits.npz"), hits,
          f"{len(hits['actions'])} wall hits: a=[u,0] for {WALL_HIT_PUSH} steps, then 0",
          versions)
    jitter = record_stacked("car_run", car_jitter_actions())
    _save(os.path.join(OUT_DIR, "car_run_jitter.npz"), jitter,
          f"{len(jitter['actions'])} episodes of jittery actions: uniform in [-1,1]^2, and "
          "throttle -0.6 + U(-0.4,0.4) with steering U(-1,1)", versions)
    # Carry-over: a first reset vs the same seed's reset after an episode of [-1,1].
    fresh = np.load(os.path.join(OUT_DIR, "car_run_const_m1_0.npz"))
    carry = np.load(os.path.join(OUT_DIR, "car_run_carryover_m1_p1.npz"))
    summary["car_reset_carryover"] = {
        "fresh_steer0": fresh["steer"][0].round(4).tolist(),
        "after_m1_p1_steer0": carry["steer"][0].round(4).tolist(),
        "fresh_ring_vel0": fresh["wheel_vel"][0, [2, 7]].round(3).tolist(),
        "after_m1_p1_ring_vel0": carry["wheel_vel"][0, [2, 7]].round(3).tolist(),
        "fresh_pos0": fresh["pos"][0].round(5).tolist(),
        "after_m1_p1_pos0": carry["pos"][0].round(5).tolist(),
    }
    npz = [f for f in os.listdir(OUT_DIR) if f.endswith(".npz")]
    total = sum(os.path.getsize(os.path.join(OUT_DIR, f)) for f in npz)
    summary["total_npz_bytes"] = total
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    json.dump(summary, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
