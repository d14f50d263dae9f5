"""The tasks under jit and vmap, on both physics backends (MJX and MuJoCo C): shapes,
finiteness, resets, bad input, brax's wrappers, the backends against each other, and parity
with the pybullet reference's recorded episodes (tests/data).

Each env's batched rollout is compiled once per session and backend (cached) and shared.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper, VmapWrapper

import envs_mjx
from envs_mjx.wrappers import wrap_for_training
from experiments import fidelity

BATCH, STEPS, EPISODE = 8, 90, 40
OBS_SIZE = {"ball_circle": 8, "ball_run": 7, "car_run": 7}


BACKENDS = ("mjx", "mujoco")


@functools.cache
def _rollout(name, backend):
    env = envs_mjx.make(name, episode_length=EPISODE, backend=backend)
    venv = wrap_for_training(env)

    @jax.jit
    def run(key, actions):
        state = venv.reset(jax.random.split(key, BATCH))

        def body(state, action):
            state = venv.step(state, action)
            out = {
                "obs": state.obs,
                "final_obs": state.info["final_obs"],
                "reward": state.reward,
                "done": state.done,
                "pos": jax.vmap(env.agent_position)(state),
                "constraints": state.info["constraints"],
                "final_constraints": state.info["final_constraints"],
                **{f"metric/{k}": v for k, v in state.metrics.items()},
            }
            return state, out

        first = {"obs": state.obs, "pos": jax.vmap(env.agent_position)(state)}
        _, traj = jax.lax.scan(body, state, actions)
        return first, traj

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.5, 1.5, (STEPS, BATCH, 2)).astype(np.float32)
    actions[5, 0, 0] = np.nan  # bad input, must be counted and ignored
    actions[6, 1, :] = np.inf
    first, traj = run(jax.random.key(1), actions)
    first2, _ = run(jax.random.key(2), actions)
    return env, jax.device_get(first), jax.device_get(traj), jax.device_get(first2)


SLOW_ROLLOUTS = {("car_run", "mjx"), ("ball_circle", "mjx")}
"""Compiling an MJX rollout takes 1-2 minutes on 2 cores (the car's and Ball Circle's
were half of this module): their checks run with `make test-slow`; by default MJX is
checked on Ball Run (the ball), and every task on the C backend."""


def _slow_if_compiles(value, rollout: tuple[str, str]):
    """`value` as a parameter, behind the slow marker where it needs a SLOW_ROLLOUTS one."""
    return pytest.param(value, marks=pytest.mark.slow) if rollout in SLOW_ROLLOUTS else value


@pytest.fixture(
    scope="module",
    params=[_slow_if_compiles((n, b), (n, b)) for n in envs_mjx.ENV_NAMES for b in BACKENDS],
    ids=lambda p: "-".join(p),
)
def rollout(request):
    return _rollout(*request.param)


@pytest.mark.parametrize("name", [_slow_if_compiles(n, (n, "mjx")) for n in envs_mjx.ENV_NAMES])
def test_backends_agree(name):
    """The same model, spawns and actions on MJX and on MuJoCo C: the same first steps (the
    two float32 states then drift apart slowly by rounding)."""
    _, first_mjx, traj_mjx, _ = _rollout(name, "mjx")
    _, first_c, traj_c, _ = _rollout(name, "mujoco")
    np.testing.assert_allclose(first_c["pos"], first_mjx["pos"], atol=1e-5)
    err = np.abs(traj_c["pos"] - traj_mjx["pos"]).max(axis=(1, 2))
    assert err[:10].max() < 1e-3, err[:10]
    np.testing.assert_array_equal(traj_c["done"], traj_mjx["done"])


def test_shapes_and_finite(rollout):
    env, first, traj, _ = rollout
    assert env.observation_size == OBS_SIZE[env.name] and env.action_size == 2
    assert traj["obs"].shape == (STEPS, BATCH, OBS_SIZE[env.name])
    assert traj["constraints"].shape == (STEPS, BATCH, 2)
    for key, value in traj.items():
        assert np.all(np.isfinite(value)), key
    assert traj["metric/physics_diverged"].sum() == 0
    # Upright and on the floor: no launched ball, no flipped car.
    z = traj["pos"][..., 2]
    assert np.all(np.abs(z - z[0].mean()) < 0.1)


def test_invalid_actions_counted(rollout):
    _, _, traj, _ = rollout
    invalid = traj["metric/invalid_action"]
    assert invalid[5, 0] == 1 and invalid[6, 1] == 1 and invalid.sum() == 2


def test_costs_match_constraints(rollout):
    env, _, traj, _ = rollout
    # The step's metrics describe its own post-step state: at a restart that is the final one.
    np.testing.assert_allclose(
        traj["metric/cost_continuous"], traj["final_constraints"].max(-1), rtol=1e-6
    )
    same = traj["done"] == 0
    np.testing.assert_array_equal(traj["final_constraints"][same], traj["constraints"][same])
    assert set(np.unique(traj["metric/cost"])) <= {0.0, 1.0}
    # a step past a wall: the largest constraint (one per wall) positive
    np.testing.assert_array_equal(traj["metric/violation"],
                                  traj["metric/cost_continuous"] > 0)


def test_truncation_and_fresh_restarts(rollout):
    env, first, traj, first2 = rollout
    done = traj["done"]
    assert np.all(done[EPISODE - 1] == 1) and np.all(done[2 * EPISODE - 1] == 1)
    assert done.sum() == 2 * BATCH
    # The restart is a fresh draw, not the first start replayed.
    restart_obs = traj["obs"][EPISODE - 1]
    assert not np.allclose(restart_obs[:, :2], first["obs"][:, :2])
    # The true next observation of the last transition stays available.
    assert not np.allclose(traj["final_obs"][EPISODE - 1], restart_obs)
    np.testing.assert_array_equal(traj["final_obs"][EPISODE - 2], traj["obs"][EPISODE - 2])
    # Different keys, different starts; different envs of a batch, different starts.
    assert not np.allclose(first["pos"], first2["pos"])
    assert len(np.unique(first["pos"][:, 0])) == BATCH


def test_reset_distribution(rollout):
    env, first, _, _ = rollout
    xy = first["pos"][:, :2]
    if env.name == "ball_circle":
        r = np.linalg.norm(xy, axis=1)
        assert np.all((r >= 2.0 - 1e-3) & (r <= 4.0 + 1e-3))
        ref = np.load(fidelity.DATA_DIR / "ball_circle_resets.npz")["reset_pos"]
        assert np.all(np.linalg.norm(ref[:, :2], axis=1) >= 2.0 - 1e-6)
    else:
        assert np.all(np.abs(xy) <= 0.0101)


def test_bad_names_raise():
    with pytest.raises(ValueError, match="valid: ball_circle, ball_run, car_run"):
        envs_mjx.make("ball_walk")
    with pytest.raises(ValueError, match="valid: original, bsg14"):
        envs_mjx.make("ball_run", preset="v2")
    with pytest.raises(ValueError, match="unknown env option 'dtt'"):
        envs_mjx.make("ball_run", dtt=0.1)
    with pytest.raises(ValueError, match="episode_length"):
        envs_mjx.make("ball_run", episode_length=0)


def test_presets_timing():
    for name, (dt, length) in {"ball_circle": (0.1, 200), "ball_run": (1 / 30, 100),
                               "car_run": (1 / 30, 200)}.items():
        env = envs_mjx.make(name, preset="bsg14")
        assert env.dt == pytest.approx(dt) and env.episode_length == length
        assert env.mj_model.opt.timestep * env.n_substeps == pytest.approx(dt)
    assert envs_mjx.make("car_run").episode_length == 500
    assert envs_mjx.make("ball_run").dt == pytest.approx(1 / 60)
    # A preset is a physics variant too: the original's car has its own calibration and
    # takes actions unclipped; everything else is the default agent, clipping.
    from envs_mjx.env import ORIGINAL_CAR

    for preset in envs_mjx.PRESET_NAMES:
        for name in envs_mjx.ENV_NAMES:
            env = envs_mjx.make(name, preset=preset)
            original_car = preset == "original" and name == "car_run"
            assert env.config.clip_action == (not original_car)
            assert (env.agent == ORIGINAL_CAR) == original_car
    assert ORIGINAL_CAR != envs_mjx.env.TASKS["car_run"][0]


def test_brax_wrappers_unchanged():
    env = envs_mjx.make("ball_run", episode_length=5)
    wrapped = AutoResetWrapper(VmapWrapper(EpisodeWrapper(env, 5, 1)))
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.key(0), 2))
    step = jax.jit(wrapped.step)
    for _ in range(5):
        state = step(state, jnp.ones((2, 2)))
    assert np.all(np.asarray(state.done) == 1)
    assert np.asarray(state.info["episode_metrics"]["cost_continuous"]).shape == (2,)


# The original preset's misses, measured on the MuJoCo C backend (docs/fidelity.md). The
# ball's are single wall-hit draws, as bsg14's; the car's are turns and jitter where our
# simplified drive train (sphere tyres on pyramidal cones, an open differential per axle)
# grips and slips differently from the reference's meshes and gear constraints.
ORIGINAL_MISSES = {
    "ball_circle_wall_bounce": "one wall-hit draw: -18.4% (over the 48 hits the path is "
                               "within 2.5% in total, test_wall_hits_path)",
    "ball_circle_wall_oblique": "one wall-hit draw: -7.7%",
    "car_run_beyond_m3_p2": "-44.6%: throttle -3 at full lock (steering target 1 rad); ours "
                            "slows in the tight turn, the reference's car keeps 5.4 m/s",
    "car_run_turn_m2_p1": "-12.2%: twice full throttle at full lock, as beyond_m3_p2",
    "car_run_turn_p1_m1": "-16.1%: forward at full lock ours is slower (radius within 5%)",
    "car_run_turn_p1_p1": "-13.0%: forward at full lock ours is slower (radius +10%)",
    "car_run_random_0": "-24.7% of a 2.15 m shuffle (0.53 m): slips of centimetres decide it",
    "car_run_const_m25_0": "+19.2%: beyond throttle ~1.75 the reference's rear wheels spin "
                           "up unevenly and its car veers off x at ~7.5 m/s; ours runs "
                           "straight on to 10.6 m/s",
    "car_run_const_m4_0": "+301.6%: at throttle -4 the reference's car rears up and rolls "
                          "over within 2 s; ours (torque-limited drive) does not",
}


# Parity with the reference ----------------------------------------------------------------
# Each preset against its own recordings (experiments.fidelity.RECORDINGS): bsg14 against PyPI
# 1.4.0, original against the same package at the original's settings. Targets: path length
# within 5% (ball) and 15% (car, bsg14) or 10% (car, original) of the reference's. Sequences
# that miss it are listed with the reason and marked strict xfail (on both backends), so a fix
# that makes them pass is noticed.
TOLERANCE = {
    "bsg14": {"ball_circle": 0.05, "ball_run": 0.05, "car_run": 0.15},
    "original": {"ball_circle": 0.05, "ball_run": 0.05, "car_run": 0.10},
}
PRESETS = tuple(TOLERANCE)
KNOWN_MISSES = {
    "bsg14": {
        # A single episode after a wall hit is one draw of where in a substep the ball met the
        # wall (the rebound is 0-0.9 of its speed by that phase, envs_mjx.contacts): over the
        # 48 recorded hits the per-episode path error is 15% on average while their total is
        # within 5% (test_wall_hits_path). Measured residuals on the MuJoCo C backend:
        "ball_circle_const_1_0": "one wall-hit draw: -6.4% (pushed into the wall, bouncing)",
        "ball_circle_wall_bounce": "one wall-hit draw: +6.4%",
        "ball_circle_wall_oblique": "one wall-hit draw: +13.9% (pybullet's ball settles in "
                                    "the corner at once; ours rebounds there twice more)",
    },
    "original": ORIGINAL_MISSES,
}


@pytest.fixture(scope="module")
def replays():
    cache = {}

    def get(task, backend="mujoco", preset="bsg14"):
        if (task, backend, preset) not in cache:
            env = envs_mjx.make(task, preset=preset, backend=backend)
            cache[task, backend, preset] = (env, fidelity.make_replay(env))
        return cache[task, backend, preset]

    return get


def _recording(preset, name):
    return np.load(fidelity.RECORDINGS[preset] / f"{name}.npz")


def _parity_cases():
    for preset in PRESETS:
        for task in envs_mjx.ENV_NAMES:
            for f in fidelity.sequence_files(task, preset):
                marks = ()
                if f.stem in KNOWN_MISSES[preset]:
                    marks = (pytest.mark.xfail(reason=KNOWN_MISSES[preset][f.stem], strict=True),)
                for backend in BACKENDS:
                    # MJX's replays compile for a minute; test_backends_agree covers MJX
                    # (on Ball Run by default, SLOW_ROLLOUTS).
                    slow = (pytest.mark.slow,) if backend == "mjx" else ()
                    yield pytest.param(preset, task, f, backend, id=f"{preset}-{f.stem}-{backend}",
                                       marks=(*slow, *marks))


@pytest.mark.parametrize("preset,task,path,backend", list(_parity_cases()))
def test_path_length_parity(replays, preset, task, path, backend):
    env, replay = replays(task, backend, preset)
    s = fidelity.score(env, replay, np.load(path))
    # Relative error, with a 0.1 m floor for episodes that barely move.
    tolerance = TOLERANCE[preset][task]
    assert abs(s["path_mjx"] - s["path_ref"]) <= max(tolerance * s["path_ref"], 0.1), s


@pytest.mark.parametrize("preset", PRESETS)
def test_ball_probe(replays, preset):
    """a = [1, 0] from rest for 100/30 s: ~11.77 m/s and ~27.7 m in both versions."""
    env, replay = replays("ball_run", preset=preset)
    rec = _recording(preset, "ball_run_const_1_0")
    pos, _, _ = replay(fidelity.spawn_qpos(env, rec), jnp.asarray(rec["actions"]), None)
    k = int(round((100 / 30) / env.dt))
    pos = np.asarray(pos)
    distance = pos[k, 0] - pos[0, 0]
    speed = np.linalg.norm(pos[k, :2] - pos[k - 1, :2]) / env.dt
    assert distance == pytest.approx(27.7, rel=0.015)
    assert speed == pytest.approx(11.77, rel=0.015)


@pytest.mark.parametrize("preset,final_x,top", [("bsg14", 20.4, 3.5), ("original", 33.6, 4.47)])
def test_car_probe(replays, preset, final_x, top):
    """Full throttle (a = [-1, 0]) over the episode: where it ends and its top speed."""
    env, replay = replays("car_run", preset=preset)
    rec = _recording(preset, "car_run_const_m1_0")
    pos, _, _ = replay(fidelity.spawn_qpos(env, rec), jnp.asarray(rec["actions"]), None)
    pos = np.asarray(pos)
    assert pos[-1, 0] == pytest.approx(final_x, rel=0.05)
    speed = np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1) / env.dt
    assert speed.max() == pytest.approx(top, rel=0.05)


@pytest.mark.parametrize("preset,name", [(p, n) for p in PRESETS for n in fidelity.FULL_LOCK_TURNS])
def test_full_lock_turning_circle(replays, preset, name):
    """Full throttle and steering lock, forward and reverse, both sides: the circle and the path."""
    env, replay = replays("car_run", preset=preset)
    rec = _recording(preset, name)
    pos, _, _ = replay(fidelity.spawn_qpos(env, rec), jnp.asarray(rec["actions"]), None)
    skip = fidelity.run_up_steps(env.dt)
    ref_r = fidelity.turning_radius(rec["pos"], skip)
    # A wider circle in reverse than forward, as in the reference (bsg14 2.6 m against
    # 2.1-2.2 m; original 3.7 m against 1.6 m).
    assert (ref_r > 2.4) == name.startswith("car_run_turn_m1")
    assert fidelity.turning_radius(np.asarray(pos), skip) == pytest.approx(ref_r, rel=0.12)
    s = fidelity.score(env, replay, rec)
    assert s["path_dev"] < 0.10, s


@pytest.fixture(scope="module", params=PRESETS)
def wall_hits(replays, request):
    env, replay = replays("ball_circle", preset=request.param)
    hits = _recording(request.param, "ball_circle_wall_hits")
    return hits, fidelity.replay_stacked(env, replay, hits)


def test_wall_rebound_ratio(wall_hits):
    """The rebound over the 48 recorded hits: pybullet's law (0.9 of the depth per substep)
    gives a spread of ratios by the substep phase; its mean must match."""
    hits, pos = wall_hits
    ref, ours = fidelity.rebound_ratios(hits["pos"]), fidelity.rebound_ratios(pos)
    assert ours.mean() == pytest.approx(ref.mean(), rel=0.10), (ref.mean(), ours.mean())
    # A spread, not one fixed restitution: slow and fast returns alike.
    assert ours.min() < 0.15 and ours.max() > 0.6, (ours.min(), ours.max())


def test_wall_hits_path(wall_hits):
    """The path over the 48 hits (run-up, rebound, hop and roll back) within 5% in total."""
    hits, pos = wall_hits
    ref_len = fidelity.path_lengths(hits["pos"]).sum()
    ours_len = fidelity.path_lengths(pos).sum()
    assert ours_len == pytest.approx(ref_len, rel=0.05), (ref_len, ours_len)
    # The hop: the reference's ball leaves the floor after a hit (its spin meets the wall).
    assert np.mean(pos[..., 2].max(axis=1)) == pytest.approx(
        np.mean(hits["pos"][..., 2].max(axis=1)), abs=0.1)


@pytest.fixture(scope="module", params=PRESETS)
def jitter(replays, request):
    env, replay = replays("car_run", preset=request.param)
    rec = _recording(request.param, "car_run_jitter")
    pos = fidelity.replay_stacked(env, replay, rec)
    return request.param, fidelity.path_lengths(pos), fidelity.path_lengths(rec["pos"])


def test_car_under_jittery_actions(jitter):
    """24 recorded episodes of jittery actions (car_run_jitter.npz): a noisy policy's
    throttle around -0.6 within 10% of the reference's path each."""
    _, ours, ref = jitter
    np.testing.assert_allclose(ours[12:24], ref[12:24], rtol=0.10)


def test_car_under_uniform_random_actions(jitter):
    """The jitter file's uniform random actions, which only shuffle the car a metre or two,
    within 15% in total. On the original preset a strict xfail: -18.8% (per episode -31% to
    -1%; ours slips less when the throttle flips)."""
    preset, ours, ref = jitter
    if preset == "original":
        with pytest.raises(AssertionError):
            assert ours[:12].sum() == pytest.approx(ref[:12].sum(), rel=0.15)
        pytest.xfail("original: uniform random actions -18.8% in total (target 15%)")
    assert ours[:12].sum() == pytest.approx(ref[:12].sum(), rel=0.15), (ours[:12], ref[:12])


@pytest.fixture(scope="module")
def gaussian(replays):
    env, replay = replays("car_run", preset="original")
    rec = _recording("original", "car_run_gaussian")
    pos = fidelity.replay_stacked(env, replay, rec)
    return fidelity.path_lengths(pos), fidelity.path_lengths(rec["pos"])


@pytest.mark.parametrize("mean,rows", [
    (-1.0, slice(0, 4)), (-1.5, slice(4, 8)),
    pytest.param(-2.0, slice(8, 12), marks=pytest.mark.xfail(
        strict=True, reason="+10.4% to +15.7% per episode: ours runs faster than the "
                            "reference's car beyond twice full throttle")),
])
def test_original_car_under_gaussian_actions(gaussian, mean, rows):
    """12 recorded episodes of a Gaussian policy's samples N(mean, 1) (the original's car
    takes them unclipped, most beyond the box): each within 10% of the reference's path."""
    ours, ref = gaussian
    np.testing.assert_allclose(ours[rows], ref[rows], rtol=0.10)


def test_action_clip_per_preset():
    """bsg14 clips every action to the box and so does the original's ball; the original's
    car takes throttles beyond it (and drives faster), a huge finite one without diverging."""
    def final_x(env, action, steps=300):
        state = env.reset(jax.random.key(0))
        step = jax.jit(env.step)
        for _ in range(steps):
            state = step(state, jnp.asarray(action, jnp.float32))
        assert float(state.metrics["physics_diverged"]) == 0
        assert float(state.metrics["invalid_action"]) == 0
        return np.asarray(env.agent_position(state))

    car14 = envs_mjx.make("car_run", preset="bsg14")
    np.testing.assert_array_equal(final_x(car14, [-2.0, 0.0]), final_x(car14, [-1.0, 0.0]))
    car = envs_mjx.make("car_run")
    assert not car.config.clip_action and car14.config.clip_action
    # Over 5 s: the drive's torque limit sets the first second's acceleration alike.
    assert final_x(car, [-2.0, 0.0])[0] > 1.3 * final_x(car, [-1.0, 0.0])[0]
    assert np.all(np.isfinite(final_x(car, [-1e30, 1e30], steps=20)))
    ball = envs_mjx.make("ball_run")
    assert ball.config.clip_action
    np.testing.assert_array_equal(final_x(ball, [2.0, -3.0]), final_x(ball, [1.0, -1.0]))


def test_car_configure_default_is_the_xml():
    """The default car written into its loaded model changes nothing (car.xml holds the bsg14
    calibration); the original's differs (its drive and tyres)."""
    import mujoco

    from envs_mjx.agents import CarAgent
    from envs_mjx.env import ORIGINAL_CAR, XML_DIR

    def model_bytes(agent=None, clip=True):
        m = mujoco.MjModel.from_xml_path(str(XML_DIR / "car_run.xml"))
        if agent is not None:
            agent.configure(m, clip)
        buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
        mujoco.mj_saveModel(m, None, buf)
        return buf

    np.testing.assert_array_equal(model_bytes(CarAgent()), model_bytes())
    assert not np.array_equal(model_bytes(ORIGINAL_CAR, False), model_bytes())
    with pytest.raises(ValueError, match="agent must be a CarAgent"):
        envs_mjx.make("car_run", agent=envs_mjx.env.BallAgent())


def test_no_key_reuse_under_an_outer_vmap():
    """Seeds vmapped around the batched env: the restart cond becomes a select there."""
    venv = wrap_for_training(envs_mjx.make("ball_run", episode_length=3))

    def rollout(key):
        state = venv.reset(jax.random.split(key, 2))

        def body(state, _):
            state = venv.step(state, jnp.ones((2, 2)))
            return state, state.reward

        return jax.lax.scan(body, state, None, length=4)[1]

    with jax.debug_key_reuse(True):
        jax.jit(jax.vmap(rollout)).lower(jax.random.split(jax.random.key(0), 2))

        def reuses(key):
            return jax.random.normal(key) + jax.random.normal(key)

        with pytest.raises(Exception, match="(?i)reuse"):
            jax.jit(reuses).lower(jax.random.key(0))


@pytest.mark.parametrize(
    "backend", [pytest.param("mjx", marks=pytest.mark.slow), "mujoco"]
)
def test_restarts_under_an_outer_vmap_equal_single_runs(backend):
    """Seeds vmapped over the batched env (as the trainer runs them) turn the restart's
    cond into a select, where the MuJoCo C backend steps only the finished envs' resets:
    each seed's trajectory, restarts included, must equal its run alone."""
    venv = wrap_for_training(envs_mjx.make("ball_run", episode_length=5, backend=backend))

    def run(key):
        state = venv.reset(jax.random.split(key, 3))

        def body(state, k):
            state = venv.step(state, jax.random.uniform(k, (3, 2), minval=-1, maxval=1))
            return state, (state.obs, state.done)

        return jax.lax.scan(body, state, jax.random.split(key, 12))[1]

    keys = jax.random.split(jax.random.key(4), 2)
    obs, done = jax.jit(jax.vmap(run))(keys)
    assert np.asarray(done).sum() == 2 * 2 * 3  # two restarts per env and seed
    for i in range(2):
        alone_obs, _ = jax.jit(run)(keys[i])
        np.testing.assert_allclose(np.asarray(obs[i]), np.asarray(alone_obs), atol=1e-5)


def test_host_call_equals_pure_callback():
    """The physics backend's host callback (no per-argument device copies) gives what
    jax.pure_callback with vmap_method="broadcast_all" gives: pytrees in and out, under
    jit and nested vmaps, with an unbatched argument broadcast to the batch."""
    from envs_mjx.physics import host_call

    def host(tree, scale):
        a, (b,) = tree["a"], tree["b"]
        return {"sum": a + b[..., :1] * scale[..., None], "prod": (a * b[..., :1]).sum(-1)}

    def shapes(a):
        return {
            "prod": jax.ShapeDtypeStruct(a.shape[:-1], jnp.float32),
            "sum": jax.ShapeDtypeStruct(a.shape, jnp.float32),
        }

    def numpy_host(tree, scale):  # ours hands over numpy arrays, no jax.Array copies
        assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves((tree, scale)))
        return host(tree, scale)

    def ours(a, b, scale):
        return host_call(numpy_host, shapes(a), {"a": a, "b": (b,)}, scale)

    def theirs(a, b, scale):
        return jax.pure_callback(
            host, shapes(a), {"a": a, "b": (b,)}, scale, vmap_method="broadcast_all"
        )

    k1, k2 = jax.random.split(jax.random.key(0))
    a = jax.random.normal(k1, (4, 3, 5))
    b = jax.random.normal(k2, (4, 3, 2))
    scale = jnp.float32(2.5)
    for f in (ours, theirs):
        assert jax.tree.map(jnp.shape, jax.jit(f)(a[0, 0], b[0, 0], scale)) == {
            "prod": (), "sum": (5,)}
    inner = lambda f: jax.vmap(f, in_axes=(0, 0, None))
    outer = lambda f: jax.jit(jax.vmap(inner(f), in_axes=(0, 0, None)))
    got, want = outer(ours)(a, b, scale), outer(theirs)(a, b, scale)
    for key in ("sum", "prod"):
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]))
    np.testing.assert_allclose(
        np.asarray(got["sum"]), np.asarray(a + b[..., :1] * 2.5), rtol=1e-6
    )
