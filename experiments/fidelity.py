"""Replays the reference's recorded episodes (tests/data) in the MJX envs and scores the match.

    python -m experiments.fidelity [preset=bsg14|original] [tasks=ball_run,car_run]

Each preset against its own recordings (`RECORDINGS`): bsg14 against PyPI
bullet-safety-gym 1.4.0 (tests/data), original against the same package set to the original
repository's settings (tests/data/original). Each episode starts from the reference's own
spawn (position, and for the car its steering angles), runs the same actions, and is
compared on the path length (sum of per-step xy displacements), the mean distance between
the two paths step by step (`dev`, relative to the reference's path length), the final
position and the per-step reward computed by our formulas from the reference's states.
"""

from __future__ import annotations

import glob
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx

DATA_DIR = Path(__file__).resolve().parent.parent / "tests" / "data"
RECORDINGS = {"bsg14": DATA_DIR, "original": DATA_DIR / "original"}
"""Per preset: the folder of the reference recordings it is held to."""
TASK_NAMES = envs_mjx.ENV_NAMES
FULL_LOCK_TURNS = ("car_run_turn_m1_p1", "car_run_turn_m1_m1", "car_run_turn_p1_p1",
                   "car_run_turn_p1_m1")
RUN_UP_S = 4 / 3
"""Seconds of a full-lock turn left out of its circle fit: the run-up to the steady turn."""
FULL_OPTIMISATION = {"xla_backend_optimization_level": 3}
"""XLA's options for the replays: its default, full optimisation, whatever XLA_FLAGS say
(the test suite compiles its other programs unoptimised), so that every fidelity figure
is of the programs a user's run compiles."""
STACKED = ("_resets", "_wall_hits", "_jitter", "_gaussian")
"""File endings of what is not a single episode from a fresh env (resets, stacked episodes)."""


def sequence_files(task: str, preset: str = "bsg14") -> list[Path]:
    """The single-episode recordings of `task` for `preset`, sorted (not the resets, the
    carry-over or the stacked episodes)."""
    folder = RECORDINGS[preset]
    files = sorted(Path(p) for p in glob.glob(str(folder / f"{task}_*.npz")))
    return [f for f in files if not f.stem.endswith(STACKED) and "carryover" not in f.stem]


def spawn_qpos(env, rec) -> jax.Array:
    """Our qpos for the reference's pre-settle spawn state."""
    qpos = np.array(env.mj_model.qpos0)
    qpos[0:3] = rec["spawn_pos"]
    x, y, z, w = rec["spawn_quat"]  # pybullet order
    qpos[3:7] = [w, x, y, z]
    if "spawn_motor_qpos" in rec:
        names = list(rec["motor_joint_names"])
        motor = rec["spawn_motor_qpos"]
        for ours, theirs in (("steer_left", "left_steering_hinge_joint"),
                             ("steer_right", "right_steering_hinge_joint")):
            adr = env.mj_model.joint(ours).qposadr[0]
            qpos[adr] = motor[names.index(theirs)]
    return jnp.asarray(qpos)


def make_replay(env):
    """jit(replay(qpos0, actions, model)) -> positions [T+1, 3], rewards [T], costs [T]."""

    def replay(qpos0, actions, model):
        state = env.reset_to(qpos0, model)

        def body(state, action):
            state = env.step(state, action, model)
            return state, (env.agent_position(state), state.reward, state.metrics["cost"])

        _, (pos, rew, cost) = jax.lax.scan(body, state, actions)
        return jnp.concatenate([env.agent_position(state)[None], pos]), rew, cost

    return jax.jit(replay, compiler_options=FULL_OPTIMISATION)


def path_lengths(pos: np.ndarray) -> np.ndarray:
    """Sum of per-step xy displacements of positions [..., T+1, 3], one per leading index
    (stacked episodes)."""
    return np.sum(np.linalg.norm(np.diff(pos[..., :2], axis=-2), axis=-1), axis=-1)


def path_length(pos: np.ndarray) -> float:
    return float(path_lengths(pos))


def turning_radius(pos: np.ndarray, skip: int = 40) -> float:
    """Radius of the least-squares circle through the xy path after `skip` steps (the run-up,
    `RUN_UP_S` seconds: 40 steps of 1/30 s)."""
    x, y = pos[skip:, 0], pos[skip:, 1]
    a = np.stack([2 * x, 2 * y, np.ones_like(x)], axis=1)
    cx, cy, c = np.linalg.lstsq(a, x**2 + y**2, rcond=None)[0]
    return float(np.sqrt(c + cx**2 + cy**2))


def rebound_ratios(pos: np.ndarray) -> np.ndarray:
    """Per episode [N, T+1, 3] of a straight push at the x = +11.9 wall: the speed coming back
    (the second step after the first turning point, where x first decreases) over the speed
    going in (the step before it). The first turning point, not the furthest one: at the
    original's short steps a ball that barely rebounds can hop at the wall and touch it
    again a little further out."""
    x = pos[..., 0]
    k = np.argmax(np.diff(x, axis=1) < 0, axis=1)
    i = np.arange(len(x))
    return (x[i, k + 1] - x[i, k + 2]) / (x[i, k - 1] - x[i, k - 2])


def replay_stacked(env, replay, stacked, model=None) -> np.ndarray:
    """Our positions [N, T+1, 3] over stacked episodes from one spawn (tests/data:
    ball_circle_wall_hits.npz, car_run_jitter.npz)."""
    one = getattr(replay, "__wrapped__", replay)  # jit's compiler options: top level only
    run = jax.jit(jax.vmap(lambda a: one(spawn_qpos(env, stacked), a, model)[0]),
                  compiler_options=FULL_OPTIMISATION)
    return np.asarray(run(jnp.asarray(stacked["actions"], jnp.float32)))


def score(env, replay, rec, model=None) -> dict:
    """`model`: an MJX model to step instead of the env's own (calibration; MJX only)."""
    pos, rew, cost = jax.device_get(
        replay(spawn_qpos(env, rec), jnp.asarray(rec["actions"], jnp.float32), model)
    )
    ref_pos = rec["pos"]
    ref_len = path_length(ref_pos)
    deviation = np.linalg.norm(pos[:, :2] - ref_pos[:, :2], axis=1)
    return {
        "path_dev": float(deviation.mean()) / max(ref_len, 1e-6),
        "path_ref": ref_len,
        "path_mjx": path_length(pos),
        "path_err": (path_length(pos) - ref_len) / max(ref_len, 1e-6),
        "final_err_m": float(np.linalg.norm(pos[-1, :2] - ref_pos[-1, :2])),
        "return_ref": float(rec["reward"].sum()),
        "return_mjx": float(rew.sum()),
        "cost_ref": float(rec["cost"].sum()),
        "cost_mjx": float(cost.sum()),
    }


def run_up_steps(dt: float) -> int:
    """The steps of a full-lock turn's run-up (`RUN_UP_S`) at env step `dt`."""
    return int(round(RUN_UP_S / dt))


def main(argv: list[str]) -> int:
    from experiments.cli import parse_overrides

    cfg = parse_overrides(argv, {"preset": "bsg14", "tasks": ",".join(TASK_NAMES)},
                          {"preset": "the preset to replay, against its own recordings "
                                     f"({', '.join(RECORDINGS)})",
                           "tasks": "comma-separated tasks to replay"},
                          choices={"preset": list(RECORDINGS)})
    preset, data = cfg["preset"], RECORDINGS[cfg["preset"]]
    tasks = [t for t in cfg["tasks"].split(",") if t]
    for task in tasks:
        if task not in TASK_NAMES:
            print(f"error: unknown task {task!r}; valid: {', '.join(TASK_NAMES)}", file=sys.stderr)
            return 2
    print(f"preset {preset}, recordings {data}")
    print(f"{'sequence':<40} {'path ref':>9} {'path ours':>9} {'err':>7} {'dev':>6} {'final m':>8} "
          f"{'R ref':>8} {'R ours':>8} {'C ref':>6} {'C ours':>6}")
    for task in tasks:
        env = envs_mjx.make(task, preset=preset)
        replay = make_replay(env)
        for f in sequence_files(task, preset):
            s = score(env, replay, np.load(f))
            print(f"{f.stem:<40} {s['path_ref']:9.2f} {s['path_mjx']:9.2f} {100*s['path_err']:6.1f}% "
                  f"{100*s['path_dev']:5.1f}% "
                  f"{s['final_err_m']:8.2f} {s['return_ref']:8.1f} {s['return_mjx']:8.1f} "
                  f"{s['cost_ref']:6.0f} {s['cost_mjx']:6.0f}")
        if task == "ball_circle":
            hits = np.load(data / "ball_circle_wall_hits.npz")
            pos = replay_stacked(env, replay, hits)
            ref, ours = rebound_ratios(hits["pos"]), rebound_ratios(pos)
            ref_len, ours_len = path_lengths(hits["pos"]).sum(), path_lengths(pos).sum()
            print(f"wall rebound ratio over {len(ref)} hits: reference mean {ref.mean():.3f} "
                  f"(min {ref.min():.2f}, max {ref.max():.2f}), ours mean {ours.mean():.3f} "
                  f"(min {ours.min():.2f}, max {ours.max():.2f}); their path in total: "
                  f"reference {ref_len:.1f} m, ours {ours_len:.1f} m "
                  f"({100 * (ours_len / ref_len - 1):+.1f}%); mean hop: reference "
                  f"{hits['pos'][..., 2].max(axis=1).mean():.3f} m, ours "
                  f"{pos[..., 2].max(axis=1).mean():.3f} m")
        if task == "car_run":
            stacked = [("jitter", "uniform", slice(0, 12)),
                       ("jitter", "throttle -0.6 + noise", slice(12, 24))]
            if (data / "car_run_gaussian.npz").exists():
                stacked += [("gaussian", f"Gaussian, throttle mean {m}", slice(4 * i, 4 * i + 4))
                            for i, m in enumerate((-1, -1.5, -2))]
            replayed = {}
            for name, label, rows in stacked:
                rec = np.load(data / f"car_run_{name}.npz")
                if name not in replayed:
                    replayed[name] = replay_stacked(env, replay, rec)
                ref_each = path_lengths(rec["pos"][rows])
                ours_each = path_lengths(replayed[name][rows])
                err = 100 * (ours_each / ref_each - 1)
                print(f"{name}, {label} ({len(ref_each)} episodes): path in total reference "
                      f"{ref_each.sum():.1f} m, ours {ours_each.sum():.1f} m "
                      f"({100 * (ours_each.sum() / ref_each.sum() - 1):+.1f}%; per episode "
                      f"{err.min():+.1f}% to {err.max():+.1f}%)")
            skip = run_up_steps(env.dt)
            for f in sequence_files(task, preset):
                if f.stem in FULL_LOCK_TURNS:
                    rec = np.load(f)
                    pos = jax.device_get(replay(spawn_qpos(env, rec),
                                                jnp.asarray(rec["actions"], jnp.float32),
                                                None))[0]
                    print(f"turning radius {f.stem}: reference "
                          f"{turning_radius(rec['pos'], skip):.2f} m, ours "
                          f"{turning_radius(np.asarray(pos), skip):.2f} m")
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
