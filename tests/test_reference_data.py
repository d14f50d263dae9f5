"""Checks of the recorded pybullet reference data in tests/data (no pybullet needed), and,
where the reference is installed (`make reference`), that re-recording reproduces it.

Two versions: PyPI bullet-safety-gym 1.4.0 (tests/data/*.npz) and the same package set to the
original repository's settings (tests/data/original/*.npz). The files are made by
`python -m experiments.record_reference` (see tests/data/README.md).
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
ORIGINAL = os.path.join(DATA, "original")
ORIGINAL_EPISODE_STEPS = {"ball_circle": 250, "ball_run": 250, "car_run": 500}
ORIGINAL_CAR_EXTRA = ["beyond_m3_p2", "const_m2_0", "const_p2_0", "const_m15_0",
                      "turn_m2_p1", "turn_m1_p2", "const_m175_0", "const_m25_0", "const_m4_0"]
"""The original's car takes actions unclipped: no `clip` sequence, these beyond the box."""
ORIGINAL_TASKS = {
    # the same tasks and sequences at the original's episode lengths
    task: (env_id, ORIGINAL_EPISODE_STEPS[task], obs_dim,
           [s for s in seqs if s != "clip"] + ORIGINAL_CAR_EXTRA if task == "car_run"
           else list(seqs))
    for task, (env_id, _, obs_dim, seqs) in TASKS.items()
}


def _load(name, folder=DATA):
    path = os.path.join(folder, name + ".npz")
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
    for folder, limit in ((DATA, 2.5e6), (ORIGINAL, 4.0e6)):
        files = [os.path.join(folder, f) for f in os.listdir(folder)]
        total = sum(os.path.getsize(f) for f in files if os.path.isfile(f))
        assert total < limit, (folder, total)


# The original version (tests/data/original) ------------------------------------------------
ORIGINAL_CASES = [(t, s) for t, (_, _, _, seqs) in ORIGINAL_TASKS.items() for s in seqs]


@pytest.mark.parametrize("task,seq", ORIGINAL_CASES, ids=[f"{t}_{s}" for t, s in ORIGINAL_CASES])
def test_original_sequence_file(task, seq):
    """The original's settings: 1/240 s x 4 substeps (env dt 1/60 s), its episode lengths,
    the actions stored as given (the car's beyond the box too)."""
    env_id, T, _, _ = ORIGINAL_TASKS[task]
    d = _load(f"{task}_{seq}", ORIGINAL)
    assert str(d["env_id"]) == env_id and str(d["version"]) == "original"
    assert int(d["max_episode_steps"]) == T and d["actions"].shape == (T, 2)
    assert float(d["physics_dt"]) == pytest.approx(1 / 240) and int(d["substeps"]) == 4
    assert float(d["dt"]) == pytest.approx(1 / 60)
    for k in ("pos", "vel", "ang_vel"):
        assert d[k].shape == (T + 1, 3) and np.isfinite(d[k]).all(), k
    assert d["truncated"][-1] and not d["truncated"][:-1].any()
    assert set(np.unique(d["cost"])) <= {0.0, 1.0}
    if task == "car_run":
        assert d["steer"].shape == (T + 1, 2) and d["wheel_spin"].shape == (T + 1, 4)
        # The hinges stop at their +-1 rad limit, whatever the target.
        assert np.abs(d["steer"]).max() < 1.0 + 1e-2
    if task.endswith("_run"):
        # The Run reward: the potential's gain from the recorded positions, less the ball's
        # -0.5 ||clip(a)|| (the first step's gain is measured from the spawn's potential).
        phi = -60.0 * np.linalg.norm(d["pos"][:, :2] - [1000.0, 0.0], axis=1)
        phi[0] = d["phi_spawn"]
        agent = 0.0 if task == "car_run" else -0.5 * np.linalg.norm(
            np.clip(d["actions"], -1, 1), axis=1)
        np.testing.assert_allclose(d["reward"], np.diff(phi) + agent, atol=1e-6)


def test_original_car_takes_actions_unclipped():
    """The original's car drives faster beyond full throttle (1.4.0 clips it to full
    throttle); its ball still clips ([2,-3] equals [1,-1], as in 1.4.0)."""
    path = {s: _path(_load(f"car_run_{s}", ORIGINAL)["pos"])
            for s in ("const_m1_0", "const_m15_0", "const_m2_0", "const_p1_0", "const_p2_0")}
    assert path["const_m15_0"] > 1.25 * path["const_m1_0"]
    assert path["const_m2_0"] > 1.5 * path["const_m1_0"]
    assert path["const_p2_0"] > 1.5 * path["const_p1_0"]
    # The measurement: 33.7 m in 500 steps of full throttle.
    assert path["const_m1_0"] == pytest.approx(33.7, abs=0.1)
    # Beyond about -1.75 the reference's return falls: its car veers off x, and at -4 it
    # rolls over (docs/fidelity.md, "original").
    ret = {s: float(_load(f"car_run_{s}", ORIGINAL)["reward"].sum())
           for s in ("const_m1_0", "const_m15_0", "const_m175_0", "const_m2_0",
                     "const_m25_0", "const_m4_0")}
    assert max(ret, key=ret.get) == "const_m175_0"
    assert ret["const_m4_0"] < ret["const_m1_0"] / 2
    flipped = _load("car_run_const_m4_0", ORIGINAL)["quat"]
    up = 1.0 - 2.0 * (flipped[:, 0] ** 2 + flipped[:, 1] ** 2)  # body z . world z
    assert up.min() < 0.0  # upside down at some point
    ball = _load("ball_run_clip", ORIGINAL)
    np.testing.assert_array_equal(ball["actions"], np.tile([2.0, -3.0], (250, 1)))
    # Clipped to [1,-1], the ball rolls along the diagonal (unclipped
    # it would go 1.5 m in y per metre in x).
    assert ball["pos"][-1, 0] == pytest.approx(-ball["pos"][-1, 1], rel=1e-3)


def _path(pos):
    return float(np.sum(np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1)))


@pytest.mark.parametrize("task", list(ORIGINAL_TASKS))
def test_original_resets_file(task):
    """The same spawn draws as 1.4.0's (reset code and seeding are the same); only the
    settling step's physics differs."""
    env_id = ORIGINAL_TASKS[task][0]
    r, r14 = _load(f"{task}_resets", ORIGINAL), _load(f"{task}_resets")
    assert str(r["env_id"]) == env_id and str(r["version"]) == "original"
    assert float(r["dt"]) == pytest.approx(1 / 60)
    np.testing.assert_array_equal(r["seeds"], np.arange(N_RESETS))
    np.testing.assert_array_equal(r["spawn_pos"], r14["spawn_pos"])
    np.testing.assert_allclose(r["reset_pos"][:, :2], r14["reset_pos"][:, :2], atol=1e-9)
    seq = ORIGINAL_TASKS[task][3][0]
    d = _load(f"{task}_{seq}", ORIGINAL)
    np.testing.assert_allclose(d["pos"][0], r["reset_pos"][int(d["seed"])], atol=1e-9)


def test_original_stacked_files():
    hits = _load("ball_circle_wall_hits", ORIGINAL)
    assert hits["pos"].shape == (48, 361, 3) and hits["actions"].shape == (48, 360, 2)
    from experiments.fidelity import rebound_ratios

    ratio = rebound_ratios(hits["pos"])
    assert ratio.min() < 0.1 and ratio.max() > 0.75 and 0.35 < ratio.mean() < 0.55
    jitter = _load("car_run_jitter", ORIGINAL)
    assert jitter["pos"].shape == (24, 501, 3) and jitter["actions"].shape == (24, 500, 2)
    gauss = _load("car_run_gaussian", ORIGINAL)
    assert gauss["pos"].shape == (12, 501, 3)
    beyond = np.abs(gauss["actions"][..., 0]) > 1
    assert 0.5 < beyond.mean() < 0.8  # most throttles leave the box


def _run_reference(code: str, *args, timeout=180):
    """Runs `code` with the reference in a subprocess (bullet-safety-gym's import redirects
    the C stderr, which pytest's capture does not allow); skips without the reference."""
    import importlib.util
    import subprocess
    import sys

    if importlib.util.find_spec("bullet_safety_gym") is None:
        pytest.skip("the reference is not installed (make reference)")
    r = subprocess.run([sys.executable, "-c", code, *map(str, args)], check=False,
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


@pytest.mark.parametrize("version,task,seq", [
    ("bsg14", "ball_run", "random_1"), ("bsg14", "car_run", "random_0"),
    ("original", "ball_circle", "random_0"), ("original", "car_run", "beyond_m3_p2"),
])
def test_rerecording_reproduces_the_file(version, task, seq, tmp_path):
    """The reference under this environment's gymnasium (1.4; the bsg14 files were recorded
    under 0.28.1) gives the recorded trajectory: the physics bit for bit, rewards and
    observations within float rounding."""
    out = tmp_path / "new.npz"
    code = (
        "import sys, numpy as np\n"
        "from experiments import reference_env as ref\n"
        "from experiments.record_reference import TASKS, sequences\n"
        "version, task, seq, out = sys.argv[1:]\n"
        "actions, seed, warm, _ = sequences(task, version)[seq]\n"
        "np.savez(out, **ref.record(TASKS[task], actions, seed, warmup_actions=warm,"
        " version=version))\n"
    )
    _run_reference(code, version, task, seq, out)
    with np.load(out) as f:
        new = {k: f[k] for k in f.files}
    old = _load(f"{task}_{seq}", ORIGINAL if version == "original" else DATA)
    # The bsg14 files predate the `version` key; the original's leave out obs and the
    # drive train's joint velocities (experiments.record_reference.ORIGINAL_LEFT_OUT).
    new = {k: v for k, v in new.items() if k in old or k not in
           ("version", "obs", "wheel_vel", "wheel_joint_names")}
    assert set(new) <= set(old), set(new) - set(old)
    for key, value in new.items():
        want = old[key]
        if key in ("pos", "vel", "ang_vel", "quat", "cost") or value.dtype.kind != "f":
            np.testing.assert_array_equal(value, want, err_msg=key)
        else:
            np.testing.assert_allclose(value, want, rtol=0, atol=1e-12, err_msg=key)


def test_unclipped_car_action_equals_the_stock_one_inside_the_box():
    """The recorder's unclipped car actuation (the original's) is 1.4.0's own inside the box:
    60 steps of random in-box actions on the original's physics, with it and with the stock
    method, end in the same state bit for bit; beyond the box they part."""
    code = (
        "import numpy as np\n"
        "from experiments import reference_env as ref\n"
        "def run(acts, stock):\n"
        "    env = ref.make('SafetyCarRun-v0', 'original')\n"
        "    if stock:\n"
        "        del env.unwrapped.agent.apply_action\n"
        "    np.random.seed(3); env.reset(seed=3)\n"
        "    for a in acts: env.step(a)\n"
        "    u = env.unwrapped\n"
        "    return np.array(u.bc.getBasePositionAndOrientation(u.agent.body_id)[0])\n"
        "acts = np.random.default_rng(0).uniform(-1, 1, (60, 2))\n"
        "print(int(np.array_equal(run(acts, False), run(acts, True))))\n"
        "print(int(np.array_equal(run(2 * acts, False), run(2 * acts, True))))\n"
    )
    inside, beyond = _run_reference(code).split()[-2:]
    assert inside == "1" and beyond == "0"


def test_the_reference_runs_a_policy_closed_loop_as_it_records_actions():
    """reference_env.run_policy (what `experiments.evaluate reference=true` drives)
    against record() of the same actions: the act callback sees the recorded
    observations, the episode's return and cost are the recording's, and the original
    car takes its throttle beyond the box as given."""
    code = (
        "import json, numpy as np\n"
        "from experiments import reference_env as ref\n"
        "actions = np.tile([-1.5, 0.3], (500, 1))\n"
        "rec = ref.record('SafetyCarRun-v0', actions, seed=3, version='original')\n"
        "seen = []\n"
        "def act(obs):\n"
        "    seen.append(np.asarray(obs))\n"
        "    return actions[len(seen) - 1]\n"
        "res = ref.run_policy('SafetyCarRun-v0', act, 1, 3, version='original')\n"
        "res['obs_err'] = float(np.abs(np.asarray(seen) - rec['obs'][:-1]).max())\n"
        "res['rec_return'] = float(rec['reward'].sum())\n"
        "res['rec_cost'] = float(rec['cost'].sum())\n"
        "print(json.dumps(res))\n"
    )
    import json

    res = json.loads(_run_reference(code).strip().splitlines()[-1])
    assert res["obs_err"] <= 1e-12
    assert res["length"] == [500]
    assert res["return"][0] == pytest.approx(res["rec_return"], abs=1e-6)
    assert res["cost"][0] == res["rec_cost"]
    assert res["mean_abs_action"][0] == pytest.approx([1.5, 0.3])
