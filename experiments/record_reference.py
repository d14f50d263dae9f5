"""Record reference trajectories of the pybullet tasks into tests/data/.

    python -m experiments.record_reference [versions=bsg14,original]   (or: make record-reference)

Needs the optional reference extra (`make reference`). Two versions of the benchmark
(`experiments.reference_env.VERSIONS`): `bsg14`, PyPI bullet-safety-gym 1.4.0 as installed,
into ``tests/data/``; `original`, the same package set to the original repository's settings
(physics 1/240 s x 4 substeps, episodes 250 / 250 / 500, the car's actions unclipped), into
``tests/data/original/``. Per version and task (ball_circle, ball_run, car_run): one compressed
file per action sequence, ``{task}_{sequence}.npz`` (see experiments.reference_env.record for
the arrays), ``{task}_resets.npz`` with the post-reset state for seeds 0..199
(experiments.reference_env.record_resets), and the stacked episodes (Ball Circle wall hits,
Car Run jittery actions; the original also Car Run Gaussian actions that leave the box).
Every sequence spans the full episode of its env; timed segments (pushes, steering steps,
sinusoids) are defined in seconds, so both versions hold the same motions. The random
sequences come from numpy's default_rng with a fixed seed and are stored in the files.
Deterministic: rerunning reproduces the files bit for bit on the same stack. Prints a JSON
summary (probe checks, carry-over measurement) at the end.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from experiments import reference_env as ref

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA_DIR = os.path.join(ROOT, "tests", "data")
OUT_DIRS = {"bsg14": DATA_DIR, "original": os.path.join(DATA_DIR, "original")}

TASKS = ref.TASK_IDS
EPISODE_STEPS = {
    "bsg14": {"ball_circle": 200, "ball_run": 100, "car_run": 200},
    "original": {t: ref.ORIGINAL_EPISODE_STEPS[e] for t, e in TASKS.items()},
}
DT = {
    "bsg14": {"ball_circle": 0.1, "ball_run": 1 / 30, "car_run": 1 / 30},
    "original": {t: ref.ORIGINAL_PHYSICS[0] * ref.ORIGINAL_PHYSICS[1] for t in TASKS},
}
N_RESET_SEEDS = 200
# Ball Circle wall hits: a = [u, 0] for WALL_HIT_PUSH_S seconds, then 0, for each of WALL_HIT_U
# values of u; WALL_HIT_S seconds each.
WALL_HIT_PUSH_S = (1.2, 2.0)
WALL_HIT_S = 6.0
WALL_HIT_U = 24
SINE_PERIOD_S = 2.5  # ball sinusoid period (seconds)
# Car Run under jittery actions: CAR_JITTER episodes of uniform random actions (half of them
# around a steady throttle, as a noisy policy drives), reset seed 0, the full episode.
CAR_JITTER = 24
# The original only: Car Run under CAR_GAUSSIAN episodes of Gaussian actions that leave the
# box, as the original benchmark's TRPO sampled them (its car does not clip).
CAR_GAUSSIAN = 12
# The original's episodes are 2.5x as long as 1.4.0's: to keep its files small they leave out
# what other keys already hold (`obs`, built from pos, vel, yaw and ang_vel by the same code in
# both versions) or what no check reads (the car's 12 drive-train joint velocities), and its
# stacked episodes keep the positions and actions only.
ORIGINAL_LEFT_OUT = ("obs", "wheel_vel", "wheel_joint_names")
STACKED_KEYS = {"bsg14": ("pos", "vel", "ang_vel", "actions"), "original": ("pos", "actions")}


def steps(seconds: float, dt: float) -> int:
    """The env steps nearest to `seconds` of simulated time."""
    return int(round(seconds / dt))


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


def steer_step(throttle, T, n):
    """Steering +1 for n steps, 0 for n, -1 for n, then 0; constant throttle."""
    return piecewise(
        [
            (n, [throttle, 1.0]),
            (n, [throttle, 0.0]),
            (n, [throttle, -1.0]),
            (1, [throttle, 0.0]),
        ],
        T,
    )


def sequences(task: str, version: str = "bsg14"):
    """name -> (actions [T,2], reset seed, warmup actions or None, description)."""
    T, dt = EPISODE_STEPS[version][task], DT[version][task]
    original = version == "original"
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
        push = steps(1.2, dt)
        add("wall_bounce", piecewise([(push, [1.0, 0.0]), (1, [0.0, 0.0])], T),
            f"a=[1,0] for {push} steps (1.2 s), then 0: coasts into the x=+11.9 wall")
        add("wall_oblique", const([1.0, 0.4], T),
            "a=[1,0.4]: hits the wall obliquely, slides along it into a corner")
    if task == "ball_run":
        add("clip", const([2.0, -3.0], T), "a=[2,-3]: clipped to [1,-1] by the env")
    if task == "car_run":
        n = steps(1 / 3, dt)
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
        add("steer_step_throttle0", steer_step(0.0, T, n),
            f"steering +1 x{n}, 0 x{n}, -1 x{n}, then 0; throttle 0")
        add("steer_step_throttle_m1", steer_step(-1.0, T, n),
            f"steering +1 x{n}, 0 x{n}, -1 x{n}, then 0; throttle -1")
        release = steps(2.0, dt)
        add("throttle_release", piecewise([(release, [-1.0, 0.0]), (1, [0.0, 0.0])], T),
            f"a=[-1,0] for {release} steps (2 s), then [0,0] (velocity target 0 brakes)")
        add("sine", car_sine(T, dt), "throttle -0.7, steering 0.8 sin(2 pi t/3 s)")
        if original:
            add("beyond_m3_p2", const([-3.0, 2.0], T),
                "a=[-3,2]: the original's car takes it unclipped (ring target 120 rad/s, "
                "hinge target 1 rad, at its +-1 rad limit)")
            add("const_m2_0", const([-2.0, 0.0], T), "a=[-2,0]: twice full throttle toward +x")
            add("const_p2_0", const([2.0, 0.0], T), "a=[+2,0]: twice full throttle toward -x")
            add("const_m15_0", const([-1.5, 0.0], T), "a=[-1.5,0]")
            # Beyond the throttle the reference's return peaks at (-1.75): its car veers
            # (rear wheels spin up unevenly), then (-4) rears up and rolls over.
            add("const_m175_0", const([-1.75, 0.0], T), "a=[-1.75,0]")
            add("const_m25_0", const([-2.5, 0.0], T), "a=[-2.5,0]")
            add("const_m4_0", const([-4.0, 0.0], T), "a=[-4,0]: the reference's car flips")
            add("turn_m2_p1", const([-2.0, 1.0], T), "a=[-2,1]: twice full throttle, full lock")
            add("turn_m1_p2", const([-1.0, 2.0], T),
                "a=[-1,2]: full throttle, steering target 1 rad (the hinge limit)")
        else:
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


def wall_hit_actions(version: str = "bsg14"):
    """[N, T, 2]: straight pushes toward the x = +11.9 wall at a spread of speeds.

    Where in a physics substep the ball reaches the wall changes how fast it comes back (see
    tests/data/README.md), so one hit says little: the spread of push strengths samples that
    timing evenly (approach speeds 2-8 m/s).
    """
    dt = DT[version]["ball_circle"]
    T = steps(WALL_HIT_S, dt)
    rows = []
    for i, push in enumerate(WALL_HIT_PUSH_S):
        n = steps(push, dt)
        for u in np.linspace(0.55 if i == 0 else 0.5, 1.0, WALL_HIT_U):
            rows.append(piecewise([(n, [u, 0.0]), (1, [0.0, 0.0])], T))
    return np.stack(rows)


def car_jitter_actions(version: str = "bsg14"):
    """[CAR_JITTER, T, 2]: half uniform in [-1, 1]^2 (default_rng(300 + i)); half a
    throttle of -0.6 + U(-0.4, 0.4) with steering U(-1, 1) (default_rng(400 + i))."""
    T, half = EPISODE_STEPS[version]["car_run"], CAR_JITTER // 2
    rows = [uniform(T, 300 + i) for i in range(half)]
    for i in range(CAR_JITTER - half):
        a = np.random.default_rng(400 + i).uniform(-1.0, 1.0, size=(T, 2))
        a[:, 0] = -0.6 + 0.4 * a[:, 0]
        rows.append(a)
    return np.stack(rows)


def car_gaussian_actions(version: str = "original"):
    """[CAR_GAUSSIAN, T, 2]: a Gaussian policy's samples, N(mean, 1) per dimension with the
    throttle's mean -1, -1.5 or -2 (4 episodes each) and the steering's 0
    (default_rng(500 + i)): most throttles leave [-1, 1]."""
    T = EPISODE_STEPS[version]["car_run"]
    rows = []
    for i in range(CAR_GAUSSIAN):
        a = np.random.default_rng(500 + i).normal(0.0, 1.0, size=(T, 2))
        a[:, 0] += (-1.0, -1.5, -2.0)[i // (CAR_GAUSSIAN // 3)]
        rows.append(a)
    return np.stack(rows)


def record_stacked(task: str, actions: np.ndarray, version: str = "bsg14") -> dict:
    """Episodes of one task from the same reset (seed 0), one per action row: stacked arrays
    (the spawn state, the same for all, once)."""
    eps = [ref.record(TASKS[task], a, 0, version=version) for a in actions]
    out = {k: np.stack([e[k] for e in eps]) for k in STACKED_KEYS[version]}
    for k in ("spawn_pos", "spawn_quat", "spawn_motor_qpos", "motor_joint_names", "env_id",
              "version", "dt", "seed", "physics_dt", "substeps"):
        if k in eps[0]:
            out[k] = eps[0][k]
    return out


def _save(path, data: dict, description: str, versions: dict):
    data = dict(data)
    data["description"] = np.str_(description)
    for k, v in versions.items():
        data[f"version_{k.replace('-', '_')}"] = np.str_(v)
    np.savez_compressed(path, **data)


def record_version(version: str, versions: dict, only: tuple[str, ...] = ()) -> dict:
    """Records every file of one benchmark version (with `only`, just those single-episode
    sequences, `<task>_<name>`, and nothing else); returns its summary."""
    out_dir = OUT_DIRS[version]
    os.makedirs(out_dir, exist_ok=True)
    summary = {"files": {}}
    for task, env_id in TASKS.items():
        for name, (acts, seed, warm, desc) in sequences(task, version).items():
            if only and f"{task}_{name}" not in only:
                continue
            d = ref.record(env_id, acts, seed, warmup_actions=warm, version=version)
            assert len(acts) == EPISODE_STEPS[version][task] == int(d["max_episode_steps"])
            assert bool(d["truncated"][-1]) and not d["truncated"][:-1].any()
            assert float(d["dt"]) == DT[version][task]
            if version == "original":
                d = {k: v for k, v in d.items() if k not in ORIGINAL_LEFT_OUT}
            _save(os.path.join(out_dir, f"{task}_{name}.npz"), d, desc, versions)
            summary["files"][f"{task}_{name}"] = {
                "path": round(float(np.sum(np.linalg.norm(np.diff(d["pos"][:, :2], axis=0),
                                                          axis=1))), 3),
                "final_pos": np.round(d["pos"][-1], 3).tolist(),
                "final_speed_xy": round(float(np.linalg.norm(d["vel"][-1, :2])), 3),
                "return": round(float(d["reward"].sum()), 2),
                "cost": float(d["cost"].sum()),
            }
            if task == "ball_run" and name == "const_1_0":
                k = steps(100 / 30, DT[version][task])
                v = float(np.linalg.norm(d["vel"][k, :2]))
                x = float(d["pos"][k, 0] - d["pos"][0, 0])
                summary["ball_probe_3.33s"] = {"speed": v, "dist": x}
        if only:
            continue
        r = ref.record_resets(env_id, range(N_RESET_SEEDS), version=version)
        desc = f"post-reset state: np.random.seed(s); reset(); s < {N_RESET_SEEDS}"
        _save(os.path.join(out_dir, f"{task}_resets.npz"), r, desc, versions)
    if only:
        return summary
    push = tuple(steps(p, DT[version]["ball_circle"]) for p in WALL_HIT_PUSH_S)
    hits = record_stacked("ball_circle", wall_hit_actions(version), version)
    _save(os.path.join(out_dir, "ball_circle_wall_hits.npz"), hits,
          f"{len(hits['actions'])} wall hits: a=[u,0] for {push} steps, then 0", versions)
    jitter = record_stacked("car_run", car_jitter_actions(version), version)
    _save(os.path.join(out_dir, "car_run_jitter.npz"), jitter,
          f"{len(jitter['actions'])} episodes of jittery actions: uniform in [-1,1]^2, and "
          "throttle -0.6 + U(-0.4,0.4) with steering U(-1,1)", versions)
    if version == "original":
        gauss = record_stacked("car_run", car_gaussian_actions(version), version)
        _save(os.path.join(out_dir, "car_run_gaussian.npz"), gauss,
              f"{len(gauss['actions'])} episodes of Gaussian actions N(m,1), throttle mean "
              "m = -1, -1.5, -2 (4 each), steering mean 0: unclipped at the car's motors",
              versions)
    # Carry-over: a first reset vs the same seed's reset after an episode of [-1,1].
    fresh = np.load(os.path.join(out_dir, "car_run_const_m1_0.npz"))
    carry = np.load(os.path.join(out_dir, "car_run_carryover_m1_p1.npz"))
    summary["car_reset_carryover"] = {
        "fresh_steer0": fresh["steer"][0].round(4).tolist(),
        "after_m1_p1_steer0": carry["steer"][0].round(4).tolist(),
        "fresh_pos0": fresh["pos"][0].round(5).tolist(),
        "after_m1_p1_pos0": carry["pos"][0].round(5).tolist(),
    }
    if "wheel_vel" in carry:
        summary["car_reset_carryover"].update(
            fresh_ring_vel0=fresh["wheel_vel"][0, [2, 7]].round(3).tolist(),
            after_m1_p1_ring_vel0=carry["wheel_vel"][0, [2, 7]].round(3).tolist(),
        )
    npz = [f for f in os.listdir(out_dir) if f.endswith(".npz")]
    summary["total_npz_bytes"] = sum(os.path.getsize(os.path.join(out_dir, f)) for f in npz)
    return summary


def main(argv: list[str]) -> int:
    from experiments.cli import parse_overrides

    cfg = parse_overrides(argv, {"versions": ",".join(ref.VERSIONS), "only": ""},
                          {"versions": "comma-separated benchmark versions to record "
                                       f"({', '.join(ref.VERSIONS)})",
                           "only": "comma-separated single-episode sequences "
                                   "(<task>_<name>) to record alone (default: every file)"})
    chosen = [v for v in cfg["versions"].split(",") if v]
    for v in chosen:
        if v not in ref.VERSIONS:
            print(f"error: unknown version {v!r}; valid: {', '.join(ref.VERSIONS)}",
                  file=sys.stderr)
            return 2
    only = tuple(n for n in cfg["only"].split(",") if n)
    for v in chosen:
        known = {f"{t}_{n}" for t in TASKS for n in sequences(t, v)}
        for name in only:
            if name not in known:
                print(f"error: unknown sequence {name!r} for version {v}; valid: "
                      f"{', '.join(sorted(known))}", file=sys.stderr)
                return 2
    versions = ref.versions()
    t0 = time.perf_counter()
    summary = {"versions": versions}
    for v in chosen:
        summary[v] = record_version(v, versions, only)
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    json.dump(summary, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
