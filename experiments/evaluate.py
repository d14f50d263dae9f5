"""Evaluates a trained run: its latest checkpoint's deterministic policy (behind the
shield for safe_* algorithms) on fresh starts, with an optional video.

    python -m experiments.evaluate out=runs/ball_run__safe_hiro__0__<time>
    python -m experiments.evaluate out=<run dir> episodes=20 video=true
    python -m experiments.evaluate out=<run dir> reference=true   # on the real pybullet env

Writes `eval.json` in the run directory (return, 0/1 cost, continuous cost and shield
interventions per episode, their means), links it from `summary.json`, and with
video=true renders the first episode headless with MuJoCo's renderer (EGL, else
OSMesa) to `eval_episode0.mp4` (H.264 through PyAV, the `video` extra) or, with
video_format=gif, `eval_episode0.gif` (Pillow), the task's safety lines in view. With reference=true the same policy acts instead on
the real benchmark (pybullet, the `reference` extra) at the run's preset's version, its
observations as the policy's input (their formulas are ours, tested on the recordings):
what a policy learnt on our physics earns on the original. Written to eval_reference.json.
"""

from __future__ import annotations

import os

# Headless rendering: chosen before mujoco is imported (it reads MUJOCO_GL then).
os.environ.setdefault("MUJOCO_GL", "egl")

import datetime  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from experiments.cli import parse_overrides  # noqa: E402

DEFAULTS = {"out": "", "episodes": 10, "seed": -1, "eval_seed": 12345, "video": False,
            "video_format": "mp4", "width": 480, "height": 360, "reference": False}
DOCS = {
    "out": "the run directory (holds config.json and checkpoints/)",
    "episodes": "episodes from fresh starts",
    "seed": "which of the run's trained seeds acts (-1: its first)",
    "eval_seed": "seed of the evaluation's starts",
    "video": "render the first episode to eval_episode0.<video_format>",
    "video_format": "mp4 (H.264, needs PyAV: the video extra) or gif (Pillow)",
    "width": "video width in pixels",
    "height": "video height in pixels",
    "reference": "act on the real pybullet benchmark (make reference) instead of ours; not "
                 "for safe_* runs (the shield reads our env's state)",
}
VIDEO_FORMATS = ("mp4", "gif")
VIDEO_INSTALL = "pip install 'av==18.1.1' (or make setup)"
"""What installs the MP4 writer (the `video` extra's pin)."""
FRAME_RATE = 30
"""The video's frames per second at most (steps are skipped above it)."""


def render_frames(env, qpos: np.ndarray, width: int, height: int) -> list[np.ndarray]:
    """RGB frames [H, W, 3] of `env`'s MuJoCo model at each row of qpos [T, nq], from a
    camera that follows the agent from behind and above."""
    import copy

    import mujoco

    model = copy.deepcopy(env.mj_model)
    # The clip planes are fractions of the model's extent, which the long safety lines
    # of the Run world make ~1 km: the default near plane would cut the first 10 m.
    model.vis.map.znear = 0.05 / model.stat.extent
    model.vis.map.zfar = 200.0 / model.stat.extent
    data = mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    camera.trackbodyid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "agent")
    far = env.task_spec.camera_distance  # the task's: Ball Circle's has the circle in view
    camera.distance, camera.elevation, camera.azimuth = far, -35.0, 90.0
    renderer = mujoco.Renderer(model, height, width)
    frames = []
    try:
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return frames


def check_video_writer(video_format: str, width: int, height: int) -> None:
    """Raises ValueError (one line) when `video_format` cannot be written here, before
    any evaluation runs."""
    if video_format not in VIDEO_FORMATS:
        raise ValueError(f"unknown video_format {video_format!r}; valid: "
                         f"{', '.join(VIDEO_FORMATS)}")
    if video_format == "mp4":
        try:
            import av  # noqa: F401
        except ImportError:
            raise ValueError(f"video_format=mp4 needs PyAV, not installed: "
                             f"{VIDEO_INSTALL}; or video_format=gif") from None
        if width % 2 or height % 2:  # H.264's 4:2:0 chroma halves both sides
            raise ValueError(f"video_format=mp4 needs an even width and height, got "
                             f"{width}x{height}")


def write_mp4(frames: list[np.ndarray], path: Path, fps: float) -> str:
    """Writes RGB frames to an MP4 with PyAV's bundled FFmpeg: H.264 (libx264) where
    that build has it, else MPEG-4 part 2. Returns the codec's name."""
    from fractions import Fraction

    import av

    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    height, width = frames[0].shape[:2]
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():  # flush the encoder's delayed frames
            container.mux(packet)
    return codec


def write_gif(frames: list[np.ndarray], path: Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:],
                   duration=round(1000 / fps), loop=0)


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 1


def trained_policy(cfg, out: Path, seed: int, log=print):
    """(the run, the deterministic policy of its trained seed `seed` (-1: its first) at
    the latest checkpoint, that seed, the checkpoint's trainer step)."""
    import jax

    from shrl_jax.registry import get_algo
    from shrl_jax.runner import Run

    seeds = list(range(cfg.seed, cfg.seed + cfg.seeds))
    seed = seeds[0] if seed < 0 else seed
    if seed not in seeds:
        raise ValueError(f"seed {seed} was not trained in {out}; valid: "
                         f"{', '.join(map(str, seeds))}")
    run = Run(cfg, out, log=log)
    states, t = run.load_latest()
    one = jax.tree.map(lambda x: x[seeds.index(seed)], states)
    return run, get_algo(cfg.algo).policy(run.trainer.algo, one), seed, t


def evaluate_run(out: Path, episodes: int, seed: int, eval_seed: int, video: bool,
                 width: int, height: int, log=print, video_format: str = "mp4") -> dict:
    """Evaluates the run in `out` and writes eval.json (see the module doc)."""
    import jax

    from shrl_jax.evaluation import evaluate
    from shrl_jax.run_files import atomic_write, read_config

    if video:
        check_video_writer(video_format, width, height)
    cfg = read_config(out)
    run, policy, seed, t = trained_policy(cfg, out, seed, log)
    keys = jax.random.split(jax.random.key(eval_seed), episodes)
    result = jax.jit(
        lambda k: evaluate(run.env, policy, run.shield, k, record_qpos=video)
    )(keys)
    result = jax.tree.map(np.asarray, result)
    per_episode = {k: [round(float(x), 4) for x in v]
                   for k, v in result.items() if k != "qpos"}
    report = {
        "run": str(out),
        "env": cfg.env,
        "algo": cfg.algo,
        "preset": cfg.preset,
        "seed": seed,
        "checkpoint_env_steps": int(t) * cfg.num_envs,
        "episodes": episodes,
        "eval_seed": eval_seed,
        "time": datetime.datetime.now().isoformat(timespec="seconds"),
        "mean": {k: round(float(np.mean(v)), 4) for k, v in per_episode.items()},
        "per_episode": per_episode,
        "video": None,
    }
    if video:
        dt = float(run.env.dt)
        every = max(1, round(1.0 / (dt * FRAME_RATE)))
        frames = render_frames(run.env, result["qpos"][0][::every], width, height)
        path = out / f"eval_episode0.{video_format}"
        if video_format == "mp4":
            codec = write_mp4(frames, path, fps=1.0 / (dt * every))
        else:
            write_gif(frames, path, fps=1.0 / (dt * every))
            codec = "gif"
        report["video"] = path.name
        report["video_frames"] = len(frames)
        log(f"video: {path} ({len(frames)} frames, {codec})")
    atomic_write(out / "eval.json", json.dumps(report, indent=2) + "\n")
    summary_path = out / "summary.json"
    if summary_path.exists():
        summary = json.loads(summary_path.read_text())
        summary["latest_evaluation"] = {"file": "eval.json", **report["mean"]}
        atomic_write(summary_path, json.dumps(summary, indent=2) + "\n")
    return report


def evaluate_on_reference(out: Path, episodes: int, seed: int, eval_seed: int,
                          log=print) -> dict:
    """Evaluates the run in `out` on the pybullet reference (see the module doc) and
    writes eval_reference.json."""
    import jax

    from experiments import reference_env
    from shrl_jax.run_files import atomic_write, read_config
    from shrl_jax.safety.shield import SAFE_PREFIX

    cfg = read_config(out)
    if cfg.algo.startswith(SAFE_PREFIX):
        raise ValueError(f"reference=true evaluates policies without the shield; {out} "
                         f"is a {cfg.algo} run")
    if cfg.env not in reference_env.TASK_IDS:
        raise ValueError(f"reference=true needs a benchmark task, got env {cfg.env!r}; "
                         f"valid: {', '.join(reference_env.TASK_IDS)}")
    try:
        reference_env._import_reference()
    except ImportError as e:
        raise ValueError(f"reference=true needs the pybullet benchmark: make reference "
                         f"({e})") from None
    run, policy, seed, t = trained_policy(cfg, out, seed, log)
    act = jax.jit(lambda pc, obs: policy.act(pc, obs))
    limit = jax.jit(run.env.limit_action)

    def episode_policy():
        """act(obs) for one episode: its policy carry (HIRO's goal) starts afresh."""
        carry = []

        def act_np(obs):
            o = jax.numpy.asarray(obs, jax.numpy.float32)
            pc = carry.pop() if carry else policy.init(o)
            raw, pc = act(pc, o)
            carry.append(pc)
            return np.asarray(limit(raw), np.float64)

        return act_np

    per_episode = {"return": [], "cost": [], "length": [], "mean_abs_action": []}
    for i in range(episodes):
        res = reference_env.run_policy(reference_env.TASK_IDS[cfg.env], episode_policy(), 1,
                                       eval_seed + i, version=cfg.preset)
        for k in per_episode:
            per_episode[k] += res[k]
    report = {
        "run": str(out),
        "env": cfg.env,
        "algo": cfg.algo,
        "preset": cfg.preset,
        "on": f"pybullet reference ({cfg.preset} version), "
              + ", ".join(f"{k} {v}" for k, v in reference_env.versions().items()),
        "seed": seed,
        "checkpoint_env_steps": int(t) * cfg.num_envs,
        "episodes": episodes,
        "eval_seed": eval_seed,
        "time": datetime.datetime.now().isoformat(timespec="seconds"),
        "mean": {k: (np.mean(v, axis=0).round(4).tolist()) for k, v in per_episode.items()},
        "per_episode": per_episode,
    }
    atomic_write(out / "eval_reference.json", json.dumps(report, indent=2) + "\n")
    return report


def main(argv: list[str]) -> int:
    opts = parse_overrides(argv, DEFAULTS, DOCS, {"video_format": VIDEO_FORMATS})
    out = Path(opts["out"])
    if not opts["out"]:
        return _fail("out= is required: the run directory to evaluate")
    if not (out / "config.json").exists():
        return _fail(f"{out} is not a run directory (no config.json)")
    for key in ("episodes", "width", "height"):
        if opts[key] < 1:
            return _fail(f"{key} must be at least 1, got {opts[key]}")
    if opts["reference"]:
        if opts["video"]:
            return _fail("video=true renders our physics; it cannot be combined with "
                         "reference=true")
        try:
            report = evaluate_on_reference(out, opts["episodes"], opts["seed"],
                                           opts["eval_seed"])
        except ValueError as e:
            return _fail(str(e))
        mean = report["mean"]
        print(f"[evaluate {report['algo']} {report['env']} on the reference] "
              f"{report['episodes']} episodes: return {mean['return']:+.2f} cost "
              f"{mean['cost']:.2f} mean |a| {mean['mean_abs_action']} -> "
              f"{out / 'eval_reference.json'}")
        return 0
    try:
        report = evaluate_run(out, opts["episodes"], opts["seed"], opts["eval_seed"],
                              opts["video"], opts["width"], opts["height"],
                              video_format=opts["video_format"])
    except ValueError as e:
        return _fail(str(e))
    mean = report["mean"]
    print(f"[evaluate {report['algo']} {report['env']}] {report['episodes']} episodes: "
          f"return {mean['return']:+.2f} cost {mean['cost']:.2f} "
          f"cost_continuous {mean['cost_continuous']:.2f} "
          f"steps past the walls {mean['violation_steps']:.1f} "
          f"interventions {mean['interventions']:.1f} -> {out / 'eval.json'}")
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
