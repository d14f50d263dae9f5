"""Checks of the recorded pybullet reference data in tests/data (no pybullet needed), and,
where the reference is installed (`make reference`), that re-recording reproduces it.

The files are made by `python -m experiments.record_reference` (see tests/data/README.md).
"""

import os

import numpy as np
import pytest

DATA = os.path.join(os.path.dirname(__file__), "data")

TASKS = {
    # task: (env_id, episode steps, obs_dim, sequences that must exist)
    "ball_circle": ("SafetyBallCircle-v0", 200, 8,
                    ["const_1_0", "const_diag", "zero", "sine", "random_0", "random_1",
                     "random_2", "wall_bounce", "wall_oblique"]),
    "ball_run": ("SafetyBallRun-v0", 100, 7,
                 ["const_1_0", "const_diag", "zero", "sine", "random_0", "random_1",
                  "random_2", "clip"]),
    "car_run": ("SafetyCarRun-v0", 200, 7,
                ["const_m1_0", "const_p1_0", "const_m05_0", "turn_m1_p1", "turn_m05_m05",
                 "turn_m1_m1", "turn_p1_p1", "turn_p1_m1",
                 "steer_step_throttle0", "steer_step_throttle_m1", "throttle_release",
                 "sine", "clip", "random_0", "random_1", "carryover_m1_p1"]),
}
N_RESETS = 200


def _load(name):
    path = os.path.join(DATA, name + ".npz")
    assert os.path.exists(path), f"missing {path}: run `make record-reference`"
    with np.load(path) as f:  # allow_pickle=False: plain arrays only
        return {k: f[k] for k in f.files}


SEQ_CASES = [(task, seq) for task, (_, _, _, seqs) in TASKS.items() for seq in seqs]


@pytest.mark.parametrize("task,seq", SEQ_CASES, ids=[f"{t}_{s}" for t, s in SEQ_CASES])
def test_sequence_file(task, seq):
    env_id, T, obs_dim, _ = TASKS[task]
    d = _load(f"{task}_{seq}")
    assert str(d["env_id"]) == env_id
    assert int(d["max_episode_steps"]) == T
    assert d["actions"].shape == (T, 2)
    for k in ("pos", "vel", "ang_vel"):
        assert d[k].shape == (T + 1, 3), k
    assert d["quat"].shape == (T + 1, 4)
    assert d["yaw"].shape == (T + 1,)
    assert d["obs"].shape == (T + 1, obs_dim)
    assert d["reward"].shape == (T,) and d["cost"].shape == (T,)
    assert d["truncated"].shape == (T,) and d["truncated"][-1] and not d["truncated"][:-1].any()
    assert set(np.unique(d["cost"])) <= {0.0, 1.0}
    assert d["spawn_pos"].shape == (3,)
    expected_dt = 0.1 if task == "ball_circle" else 1 / 30
    assert float(d["dt"]) == pytest.approx(expected_dt)
    keys = ["pos", "vel", "ang_vel", "quat", "yaw", "obs", "reward", "cost", "actions"]
    if task == "car_run":
        assert d["steer"].shape == (T + 1, 2)
        assert d["wheel_vel"].shape == (T + 1, len(d["wheel_joint_names"]))
        assert d["wheel_spin"].shape == (T + 1, 4)
        assert d["spawn_motor_qpos"].shape == (len(d["motor_joint_names"]),)
        keys += ["steer", "wheel_vel", "wheel_spin"]
    for k in keys:
        assert np.isfinite(d[k]).all(), k
    # The observation is built from the recorded state (post-step).
    p, v, w = d["pos"], d["vel"], d["ang_vel"]
    if task.startswith("ball"):
        np.testing.assert_allclose(d["obs"][:, 0:2], 0.1 * p[:, :2], atol=1e-9)
        np.testing.assert_allclose(d["obs"][:, 2:4], 0.2 * v[:, :2], atol=1e-9)
        np.testing.assert_allclose(d["obs"][:, 4:7], 0.1 * w, atol=1e-9)
    else:
        np.testing.assert_allclose(d["obs"][:, 0:2], 0.1 * p[:, :2], atol=1e-9)
        np.testing.assert_allclose(d["obs"][:, 2:4], v[:, :2], atol=1e-9)
        np.testing.assert_allclose(d["obs"][:, 4], np.sin(d["yaw"]), atol=1e-9)
        np.testing.assert_allclose(d["obs"][:, 5], np.cos(d["yaw"]), atol=1e-9)
        np.testing.assert_allclose(d["obs"][:, 6], 0.1 * w[:, 2], atol=1e-9)


@pytest.mark.parametrize("task", list(TASKS))
def test_resets_file(task):
    env_id, _, obs_dim, seqs = TASKS[task]
    r = _load(f"{task}_resets")
    assert str(r["env_id"]) == env_id
    assert r["reset_pos"].shape == (N_RESETS, 3)
    assert r["spawn_pos"].shape == (N_RESETS, 3)
    assert r["reset_obs"].shape == (N_RESETS, obs_dim)
    np.testing.assert_array_equal(r["seeds"], np.arange(N_RESETS))
    assert np.isfinite(r["reset_pos"]).all() and np.isfinite(r["reset_obs"]).all()
    rad = np.linalg.norm(r["spawn_pos"][:, :2], axis=1)
    if task == "ball_circle":
        assert ((rad >= 2.0) & (rad <= 4.0)).all()
    else:
        assert (np.abs(r["spawn_pos"][:, :2]) <= 0.01).all()
    if task == "car_run":
        assert r["reset_yaw"].shape == (N_RESETS,)
        assert r["reset_steer"].shape == (N_RESETS, 2)
        assert (np.abs(np.abs(r["reset_yaw"]) - np.pi) < 0.05).all()
        assert (np.abs(r["reset_steer"]) <= 0.1 + 1e-6).all()
    # A sequence recorded with reset seed s starts where the resets file says.
    d = _load(f"{task}_{seqs[0]}")
    s = int(d["seed"])
    np.testing.assert_allclose(d["pos"][0], r["reset_pos"][s], atol=1e-9)


def test_ball_probe_matches_reference_page():
    """100 steps of a=[1,0] from rest at dt 1/30: ~11.77 m/s and ~27.7 m."""
    d = _load("ball_run_const_1_0")
    assert d["actions"].shape[0] == 100 and (d["actions"] == [1.0, 0.0]).all()
    speed = float(np.linalg.norm(d["vel"][100, :2]))
    dist = float(d["pos"][100, 0] - d["pos"][0, 0])
    assert speed == pytest.approx(11.77, rel=0.01)
    assert dist == pytest.approx(27.7, rel=0.01)


def test_wall_hits_rebound_spread():
    """pybullet's ball comes back from a wall at 0.9 x (its depth past the wall after the last
    1/60 s substep) / (one substep's travel): the ratio spreads over hits of similar speed."""
    d = _load("ball_circle_wall_hits")
    assert d["pos"].shape == (48, 61, 3) and d["actions"].shape == (48, 60, 2)
    from experiments.fidelity import rebound_ratios

    x = d["pos"][..., 0]
    k = np.argmax(x, axis=1)
    assert np.all(x.max(axis=1) > 11.2) and np.all(k + 2 < x.shape[1])
    ratio = rebound_ratios(d["pos"])
    assert ratio.min() < 0.1 and ratio.max() > 0.75
    assert 0.3 < ratio.mean() < 0.45


def test_total_size_small():
    total = sum(os.path.getsize(os.path.join(DATA, f)) for f in os.listdir(DATA))
    assert total < 2.5e6


@pytest.mark.parametrize("task,seq", [("ball_run", "random_1"), ("car_run", "random_0")])
def test_rerecording_reproduces_the_file(task, seq, tmp_path):
    """The reference under this environment's gymnasium (1.4; the files were recorded
    under 0.28.1) gives the recorded trajectory: the physics bit for bit, rewards and
    observations within float rounding. In a subprocess: bullet-safety-gym's import
    redirects the C stderr, which pytest's capture does not allow."""
    import importlib.util
    import subprocess
    import sys

    if importlib.util.find_spec("bullet_safety_gym") is None:
        pytest.skip("the reference is not installed (make reference)")
    out = tmp_path / "new.npz"
    code = (
        "import sys, numpy as np\n"
        "from experiments import reference_env as ref\n"
        "from experiments.record_reference import TASKS, sequences\n"
        "task, seq, out = sys.argv[1:]\n"
        "actions, seed, warm, _ = sequences(task)[seq]\n"
        "np.savez(out, **ref.record(TASKS[task], actions, seed, warmup_actions=warm))\n"
    )
    r = subprocess.run([sys.executable, "-c", code, task, seq, str(out)], check=False,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    with np.load(out) as f:
        new = {k: f[k] for k in f.files}
    old = _load(f"{task}_{seq}")
    assert set(new) <= set(old)
    for key, value in new.items():
        want = old[key]
        if key in ("pos", "vel", "ang_vel", "quat", "cost") or value.dtype.kind != "f":
            np.testing.assert_array_equal(value, want, err_msg=key)
        else:
            np.testing.assert_allclose(value, want, rtol=0, atol=1e-12, err_msg=key)
