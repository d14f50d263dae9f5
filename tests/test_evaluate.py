"""`experiments.evaluate`: a trained run's deterministic policy on fresh starts (the
evaluation reproduces the run's late returns), its files, its errors, and the video."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import TEST_XLA_FLAGS

PROBE_RUN = ["env=probe_bandit", "algo=trpo", "seeds=2", "num_envs=16", "steps=8192",
             "chunk_steps=4096", "trpo.rollout_steps=16", "trpo.hidden=16,16"]


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          timeout=timeout,
                          env={**os.environ, "MUJOCO_GL": "egl",
                               "XLA_FLAGS": TEST_XLA_FLAGS})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("evaluate") / "run"
    r = _cli("experiments.run", *PROBE_RUN, f"out={out}")
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_evaluation_reproduces_the_late_returns_and_links_from_the_summary(trained):
    r = _cli("experiments.evaluate", f"out={trained}", "episodes=64", "seed=1")
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads((trained / "eval.json").read_text())
    assert report["seed"] == 1 and report["episodes"] == 64
    assert report["checkpoint_env_steps"] == 8192
    ret = np.asarray(report["per_episode"]["return"])
    assert ret.shape == (64,) and np.all(report["per_episode"]["length"] == np.ones(64))
    # Bandit episodes are one step: the deterministic policy (its mean) is the same
    # action everywhere, so the evaluation's return is the trained mean's, and the
    # run's last episodes (sampled around that mean) are within their noise of it.
    lines = (trained / "metrics.csv").read_text().splitlines()
    header = lines[0].split(",")
    rows = [dict(zip(header, line.split(","), strict=True)) for line in lines[1:]]
    late = np.asarray([float(x["episode_return"]) for x in rows if x["seed"] == "1"][-256:])
    assert abs(ret.mean() - late.mean()) < 2.0 * late.std() + 1e-3, (ret.mean(), late)
    assert ret.mean() >= late.mean() - 0.05  # no exploration noise: not worse
    summary = json.loads((trained / "summary.json").read_text())
    assert summary["latest_evaluation"]["file"] == "eval.json"
    assert summary["latest_evaluation"]["return"] == pytest.approx(ret.mean(), abs=1e-3)


def test_evaluate_errors_are_one_line(trained, tmp_path, capsys):
    """Bad input is a one-line error and exit 1: the first case through the command line
    (a process of its own), the rest through `main` in this process (each process start
    costs ~7 s of imports)."""
    r = _cli("experiments.evaluate")
    assert r.returncode == 1 and "out= is required" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    from experiments import evaluate

    for args, words in (
        ([f"out={tmp_path}"], "not a run directory"),
        ([f"out={trained}", "seed=7"], "seed 7 was not trained"),
        ([f"out={trained}", "episodes=0"], "episodes must be at least 1"),
        ([f"out={trained}", "video_format=avi"], "unknown video_format 'avi'; valid: mp4, gif"),
        ([f"out={trained}", "video=true", "width=63"], "needs an even width and height"),
        ([f"out={trained}", "reference=true"],
         "needs a benchmark task, got env 'probe_bandit'"),
        ([f"out={trained}", "reference=true", "video=true"], "cannot be combined"),
    ):
        try:
            code = evaluate.main(args)
            err = capsys.readouterr().err
        except SystemExit as e:  # what the interpreter prints for it: the message, exit 1
            assert isinstance(e.code, str), (args, e.code)
            code, err = 1, e.code + "\n" + capsys.readouterr().err
        assert code == 1, (args, err)
        assert words in err and "Traceback" not in err, err
        assert len(err.strip().splitlines()) == 1, err


@pytest.fixture(scope="module")
def frames():
    """Five headless frames of ball_run as the ball rolls 1.6 m along the corridor (less
    than the floor's 2 m checker period, which makes frames 2 m apart look alike)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import envs_mjx
    from experiments.evaluate import render_frames

    env = envs_mjx.make("ball_run")
    qpos = np.repeat(np.asarray(env.mj_model.qpos0)[None], 5, axis=0)
    qpos[:, 0] = np.linspace(0.0, 1.6, 5)
    try:
        return render_frames(env, qpos, 64, 48)
    except Exception as e:  # no EGL / OSMesa on this machine
        pytest.skip(f"headless rendering unavailable: {e}")


def test_video_frames_decode_with_the_right_count(frames, tmp_path):
    from experiments.evaluate import write_gif

    assert len(frames) == 5 and frames[0].shape == (48, 64, 3)
    assert frames[0].std() > 5  # a scene, not a blank
    assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 1  # the ball moved
    path = tmp_path / "v.gif"
    write_gif(frames, path, fps=30)
    from PIL import Image

    with Image.open(path) as im:
        assert im.n_frames == 5 and im.size == (64, 48)


def test_mp4_decodes_to_the_rendered_frames(frames, tmp_path):
    av = pytest.importorskip("av", reason="PyAV (the video extra) is not installed")
    from experiments.evaluate import write_mp4

    path = tmp_path / "v.mp4"
    codec = write_mp4(frames, path, fps=30)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == ("h264" if codec == "libx264" else "mpeg4")
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        assert float(stream.average_rate) == pytest.approx(30, rel=1e-3)
    assert len(decoded) == len(frames) and decoded[0].shape == (48, 64, 3)
    # lossy, but each decoded frame is nearest to the frame it encodes
    err = np.array([[np.abs(d.astype(int) - f).mean() for f in frames] for d in decoded])
    assert np.all(err.argmin(axis=1) == np.arange(len(frames))), err


def test_mp4_without_pyav_names_the_install_command(monkeypatch):
    from experiments.evaluate import check_video_writer

    monkeypatch.setitem(sys.modules, "av", None)  # import av -> ImportError
    with pytest.raises(ValueError, match=r"needs PyAV.*pip install 'av==.*gif"):
        check_video_writer("mp4", 64, 48)
    check_video_writer("gif", 63, 47)  # Pillow's GIF: any size, no PyAV


@pytest.mark.slow
def test_evaluate_writes_the_mp4_of_its_first_episode(tmp_path):
    """On a real task (probe envs have no MuJoCo model to render): a tiny td3 run, then
    evaluate video=true; the MP4 decodes to one frame per rendered step."""
    av = pytest.importorskip("av", reason="PyAV (the video extra) is not installed")
    out = tmp_path / "run"
    r = _cli("experiments.run", "env=ball_run", "steps=500", "chunk_steps=250",
             "td3.hidden=16,16", "td3.batch_size=32", "td3.warmup_steps=200", f"out={out}")
    assert r.returncode == 0, r.stderr[-2000:]
    r = _cli("experiments.evaluate", f"out={out}", "episodes=2", "video=true",
             "width=96", "height=64")
    if r.returncode and ("EGL" in r.stderr or "OSMesa" in r.stderr):
        pytest.skip(f"headless rendering unavailable: {r.stderr[-300:]}")
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads((out / "eval.json").read_text())
    assert report["video"] == "eval_episode0.mp4"
    import envs_mjx
    from experiments.evaluate import FRAME_RATE

    env = envs_mjx.make("ball_run")
    every = max(1, round(1.0 / (float(env.dt) * FRAME_RATE)))
    rendered = len(range(0, env.episode_length + 1, every))  # the start, then each step
    with av.open(str(out / "eval_episode0.mp4")) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == report["video_frames"] == rendered
    assert frames[0].shape == (64, 96, 3) and frames[0].std() > 5


def test_hiro_policy_redecides_every_c_steps_and_moves_the_goal_between():
    from types import SimpleNamespace

    import jax.numpy as jnp

    from shrl_jax.algos import hiro

    algo = SimpleNamespace(
        cfg=SimpleNamespace(c=3),
        high_goal=lambda params, obs: jnp.full(2, 10.0 * (1.0 + obs[2])),  # marks its obs
        low_action=lambda params, obs, goal: goal,  # shows the goal it was given
    )
    state = SimpleNamespace(high=SimpleNamespace(actor=None), low=SimpleNamespace(actor=None))
    policy = hiro.evaluation_policy(algo, state)
    observations = [jnp.array([0.1 * t, 0.0, float(t)]) for t in range(7)]
    carry = policy.init(observations[0])
    goals = []
    for obs in observations:
        goal, carry = policy.act(carry, obs)
        goals.append(np.asarray(goal))
    # new goals at t = 0, 3, 6; in between g_t = s_{t-1} + g_{t-1} - s_t (x moves 0.1)
    want = [[10, 10], [9.9, 10], [9.8, 10], [40, 40], [39.9, 40], [39.8, 40], [70, 70]]
    np.testing.assert_allclose(np.stack(goals), want, rtol=1e-6)
