"""The Gymnasium front end (envs_mjx.gym): registration, Gymnasium's own checker, the vector
env's arrays, next-step autoreset, seeding, costs, and equality with Gymnasium's SyncVectorEnv
of single envs. ball_run only: the module's envs share one task's compiled programs, whatever
their episode length (short episodes here reach autoreset quickly)."""

import dataclasses
import warnings

import numpy as np
import pytest

# `make reference` / `make peers` replace gymnasium 1.x by the 0.28/0.29 their pins need
gym = pytest.importorskip("gymnasium", minversion="1.0")

import envs_mjx
import envs_mjx.gym as egym

ENV_ID = "shrl/SafetyBallRun-v0"
NUM_ENVS, EPISODE = 3, 6


@pytest.fixture(scope="module")
def single():
    return gym.make(ENV_ID, episode_length=EPISODE)


@pytest.fixture(scope="module")
def vector():
    return gym.make_vec(ENV_ID, num_envs=NUM_ENVS, vectorization_mode="vector_entry_point",
                        episode_length=EPISODE)


def _actions(steps, shape, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (steps, *shape)).astype(np.float32)


def _rollout(venv, seed, actions):
    obs, info = venv.reset(seed=seed)
    out = [(obs, info)]
    for a in actions:
        out.append(venv.step(a))
    return out


def test_registration_presets_and_spaces():
    for env_id, name in egym.GYM_IDS.items():
        spec = gym.spec(env_id)
        assert spec.kwargs == {"name": name} and spec.vector_entry_point
    car = gym.make("shrl/SafetyCarRun-v0", preset="bsg14")  # no reset: nothing compiles
    assert car.unwrapped.task.dt == pytest.approx(1 / 30) and car.unwrapped.episode_length == 200
    env = gym.make(f"envs_mjx.gym:{ENV_ID}")  # the module-prefixed id imports the module
    assert env.observation_space == gym.spaces.Box(-1000.0, 1000.0, (7,), np.float32)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    circle = gym.make_vec("shrl/SafetyBallCircle-v0", num_envs=4)  # vector entry point by default
    assert isinstance(circle.unwrapped, egym.SafetyGymVectorEnv)
    assert circle.observation_space.shape == (4, 8) and circle.action_space.shape == (4, 2)
    assert circle.single_observation_space.dtype == np.float32
    assert circle.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    # max_episode_steps can only shorten episodes, as the TimeLimit gymnasium.make adds.
    assert gym.make_vec(ENV_ID, num_envs=2, max_episode_steps=4).unwrapped.episode_length == 4
    assert gym.make_vec(ENV_ID, num_envs=2, max_episode_steps=10**4).unwrapped.episode_length == 250


@pytest.mark.parametrize("make, valid", [
    (lambda: gym.make(ENV_ID, name="ball_jump"), "valid: ball_circle, ball_run, car_run"),
    (lambda: gym.make(ENV_ID, preset="bsg15"), "valid: original, bsg14"),
    (lambda: gym.make(ENV_ID, episode_len=5), "valid: name, preset, backend, render_mode"),
    (lambda: gym.make_vec(ENV_ID, num_envs=2, episode_len=5), "valid: name, preset, num_envs"),
    (lambda: gym.make(ENV_ID, backend="bullet"), "'bullet'; valid: auto, mjx, mujoco"),
    (lambda: gym.make_vec(ENV_ID, num_envs=2, backend="c"), "'c'; valid: auto, mjx, mujoco"),
    (lambda: gym.make(ENV_ID, episode_length=0), "episode_length must be >= 1"),
    (lambda: gym.make_vec(ENV_ID, num_envs=0), "num_envs must be an integer >= 1"),
    (lambda: egym.SafetyGymEnv(render_mode="human"), "valid: None"),
    (lambda: egym.SafetyGymnasiumWrapper(egym.SafetyGymEnv(), cost="c"),
     "valid: cost, cost_continuous, violation"),
])
def test_bad_arguments_are_one_line_value_errors(make, valid):
    with pytest.raises(ValueError, match=valid) as err:
        make()
    assert "\n" not in str(err.value)


def test_gymnasium_check_env(single):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(single.unwrapped)
    assert not [str(w.message) for w in caught if "gymnasium" in w.filename], caught


def test_single_env_truncates_and_reports_costs(single):
    obs, info = single.reset(seed=0)
    assert obs.dtype == np.float32 and set(info) == set(egym.STEP_INFO)  # a step's keys
    assert info["cost"] == info["cost_continuous"] == 0.0 and info["constraints"].max() < 0
    assert info["invalid_action"] is info["physics_diverged"] is False
    for t, a in enumerate(_actions(EPISODE, (2,))):
        obs, reward, terminated, truncated, info = single.step(a)
        assert obs.shape == (7,) and obs.dtype == np.float32 and isinstance(reward, float)
        assert terminated is False and truncated is (t == EPISODE - 1)
        assert set(info) == set(egym.STEP_INFO) and info["cost"] in (0.0, 1.0)
        assert info["cost_continuous"] == pytest.approx(info["constraints"].max())
    # A longer episode of the same env (the same compiled programs): push toward the wall at
    # y = +2. The cost is Bullet-Safety-Gym's: 1 when |y| > 2 or the speed exceeds 2.5 m/s.
    env = gym.make(ENV_ID, episode_length=150)
    env.reset(seed=1)
    rows = []
    for _ in range(150):
        obs, _, _, truncated, info = env.step(np.array([0.0, 1.0], np.float32))
        y, speed = obs[1] / 0.1, np.linalg.norm(obs[2:4]) / 0.2
        rows.append((y, speed, info["cost"], info["constraints"][0]))
    assert truncated
    y, speed, cost, c_wall = np.array(rows).T
    clear = (np.abs(np.abs(y) - 2) > 1e-3) & (np.abs(speed - 2.5) > 1e-3)
    np.testing.assert_array_equal(cost[clear], ((np.abs(y) > 2) | (speed > 2.5))[clear])
    assert (c_wall > 0).any() and np.all(cost[c_wall > 0] == 1)
    np.testing.assert_array_equal(c_wall > 0, y > 2)


def test_vector_arrays(vector):
    obs, info = vector.reset(seed=0)
    assert obs.shape == (NUM_ENVS, 7) and obs.dtype == np.float32
    assert info["constraints"].shape == (NUM_ENVS, 2) and info["_constraints"].all()
    obs, reward, terminated, truncated, info = vector.step(_actions(1, (NUM_ENVS, 2))[0])
    assert obs.shape == (NUM_ENVS, 7) and obs.dtype == np.float32 and obs.flags.writeable
    assert reward.shape == (NUM_ENVS,) and reward.dtype == np.float64
    assert terminated.dtype == truncated.dtype == np.bool_ and not (terminated | truncated).any()
    assert info["cost"].dtype == np.float64 and info["_cost"].all()
    assert info["invalid_action"].dtype == np.bool_
    assert obs in vector.observation_space
    with pytest.raises(ValueError, match=r"shape \(3, 2\)"):
        vector.step(np.zeros((NUM_ENVS + 1, 2)))


def test_vector_next_step_autoreset(vector):
    steps = _rollout(vector, 3, _actions(2 * EPISODE + 2, (NUM_ENVS, 2)))
    truncs = np.array([s[3] for s in steps[1:]])
    ends = np.flatnonzero(truncs.all(axis=1))
    # Truncated on step EPISODE of each episode, never terminated; the next step restarts.
    np.testing.assert_array_equal(ends, [EPISODE - 1, 2 * EPISODE])
    assert truncs.sum() == 2 * NUM_ENVS and not any(s[2].any() for s in steps[1:])
    obs, reward, _, truncated, info = steps[EPISODE + 1]
    assert not reward.any() and not truncated.any()
    np.testing.assert_allclose(obs[:, 2:], 0.0, atol=1e-3)  # a fresh start: at rest
    assert np.abs(obs[:, :2] - steps[EPISODE][0][:, :2]).max() > 1e-3
    assert steps[EPISODE + 2][4]["_cost"].all()


def test_vector_seeding_is_reproducible(vector):
    actions = _actions(EPISODE + 3, (NUM_ENVS, 2))
    first, again = _rollout(vector, 7, actions), _rollout(vector, 7, actions)
    other = _rollout(vector, 8, actions)
    for a, b in zip(first, again):
        for x, y in zip(a, b):
            np.testing.assert_equal(x, y)
    assert not np.array_equal(first[0][0], other[0][0])
    assert len({tuple(o) for o in first[0][0]}) == NUM_ENVS  # every env its own start
    vector.reset(seed=7)
    unseeded = vector.reset()[0]
    vector.reset(seed=7)
    np.testing.assert_array_equal(unseeded, vector.reset()[0])
    assert not np.array_equal(unseeded, first[0][0])


def test_vector_equals_sync_vector_of_single_envs(vector):
    """Lane i is a single env seeded with seed + i, autoreset included, infos and masks too."""
    sync = gym.make_vec(ENV_ID, num_envs=NUM_ENVS, vectorization_mode="sync",
                        episode_length=EPISODE)
    actions = _actions(2 * EPISODE + 3, (NUM_ENVS, 2), seed=1)
    ours, theirs = _rollout(vector, 11, actions), _rollout(sync, 11, actions)
    for t, (a, b) in enumerate(zip(ours, theirs)):
        for x, y in zip(a[:-1], b[:-1]):  # obs, reward, terminated, truncated
            assert x.dtype == y.dtype
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6, err_msg=f"step {t}")
        assert a[-1].keys() == b[-1].keys()
        for key, value in b[-1].items():
            assert a[-1][key].dtype == value.dtype, key
            np.testing.assert_allclose(a[-1][key], value, rtol=1e-5, atol=1e-6, err_msg=key)


def test_safety_gymnasium_wrappers(single, vector):
    env = egym.SafetyGymnasiumWrapper(single)
    env.reset(seed=0)
    out = env.step(np.zeros(2, np.float32))
    assert len(out) == 6 and isinstance(out[2], float) and out[2] == out[5]["cost"]
    venv = egym.SafetyGymnasiumVectorWrapper(vector, cost="cost_continuous")
    venv.reset(seed=0)
    *_, cost, _, _, info = venv.step(np.zeros((NUM_ENVS, 2)))
    assert cost.shape == (NUM_ENVS,)
    np.testing.assert_array_equal(cost, info["cost_continuous"])


def test_every_info_has_a_steps_keys_and_the_autoreset_step_costs_nothing(vector, single):
    """The step that restarts the envs (all at once here) carries a step's keys, every mask
    set, so `info["cost"]` never raises; its costs are 0 and its flags False. Every other
    step's costs are those of a single env seeded alike, autoreset by Gymnasium's wrapper."""
    actions = _actions(EPISODE + 2, (NUM_ENVS, 2), seed=2)
    steps = _rollout(vector, 5, actions)
    infos = [steps[0][1]] + [s[4] for s in steps[1:]]
    keys = {*egym.STEP_INFO, *(f"_{k}" for k in egym.STEP_INFO)}
    for t, info in enumerate(infos):
        assert set(info) == keys, t
        assert all(info[f"_{k}"].all() for k in egym.STEP_INFO), t
    restarted = infos[EPISODE + 1]
    assert not restarted["cost"].any() and not restarted["cost_continuous"].any()
    assert not restarted["invalid_action"].any() and not restarted["physics_diverged"].any()
    lane0 = gym.wrappers.Autoreset(single)
    _, info = lane0.reset(seed=5)
    ours = [(i["cost"][0], i["cost_continuous"][0]) for i in infos]
    theirs = [(info["cost"], info["cost_continuous"])]
    for a in actions[:, 0]:
        info = lane0.step(a)[4]
        theirs.append((info["cost"], info["cost_continuous"]))
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6)
    assert all(c < 0 for _, c in theirs[1:EPISODE + 1])  # inside the walls, not 0


@pytest.mark.parametrize("cost", egym.COST_METRICS)
def test_safety_gymnasium_wrappers_cost_nothing_on_the_autoreset_step(single, vector, cost):
    """Both wrappers' cost is 0 on the step that only resets: the single env's under
    Gymnasium's Autoreset wrapper (its reset's info), the vector env's own autoreset."""
    env = egym.SafetyGymnasiumWrapper(gym.wrappers.Autoreset(single), cost=cost)
    env.reset(seed=0)
    costs = [env.step(np.zeros(2, np.float32))[2] for _ in range(EPISODE + 2)]
    assert costs[EPISODE] == 0.0
    venv = egym.SafetyGymnasiumVectorWrapper(vector, cost=cost)
    venv.reset(seed=0)
    vcosts = [venv.step(np.zeros((NUM_ENVS, 2)))[2] for _ in range(EPISODE + 2)]
    np.testing.assert_array_equal(vcosts[EPISODE], 0.0)
    if cost == "cost_continuous":  # elsewhere the largest constraint, < 0 inside the walls
        assert all(c < 0 for c in costs[:EPISODE]) and np.all(np.array(vcosts[:EPISODE]) < 0)


def test_make_passes_every_envs_mjx_make_keyword(monkeypatch):
    """`backend` and the EnvConfig fields reach `envs_mjx.make` and the compiled programs
    (fetched on the first reset: stopped there, as MJX compiles for minutes on a CPU)."""
    env = gym.make(ENV_ID, backend="mjx", episode_length=2)
    assert env.unwrapped.task.backend == "mjx" and env.unwrapped.episode_length == 2
    built = []

    class Fetched(Exception):
        pass

    def programs(*args):
        built.append(args)
        raise Fetched

    monkeypatch.setattr(egym, "_programs", programs)
    with pytest.raises(Fetched):
        env.reset(seed=0)
    name, physics, backend = built[0]
    assert (name, backend) == ("ball_run", "mjx")
    assert physics == dataclasses.replace(envs_mjx.PRESETS["original"]["ball_run"],
                                          episode_length=1)
    venv = gym.make_vec(ENV_ID, num_envs=2, backend="mujoco", preset="bsg14", n_substeps=3)
    with pytest.raises(Fetched):
        venv.reset(seed=0)
    assert built[1][0] == "ball_run" and built[1][2] == "mujoco"
    assert (built[1][1].dt, built[1][1].n_substeps) == (pytest.approx(1 / 30), 3)
    assert venv.unwrapped.task.backend == "mujoco" and venv.unwrapped.episode_length == 100
    # the whole variant, not only its timing: the original's car is unclipped and has a
    # calibration of its own, which the programs must be built with
    car = gym.make("shrl/SafetyCarRun-v0", preset="original")
    with pytest.raises(Fetched):
        car.reset(seed=0)
    original = envs_mjx.PRESETS["original"]["car_run"]
    assert built[2][1] == dataclasses.replace(original, episode_length=1)
    assert built[2][1].clip_action is False and built[2][1].agent is not None


@pytest.mark.slow
def test_make_with_the_mjx_backend_steps():
    """One reset and one step of `gymnasium.make(..., backend="mjx")` (minutes on a CPU)."""
    env = gym.make(ENV_ID, backend="mjx", episode_length=2)
    _, info = env.reset(seed=0)
    obs, _, _, truncated, step_info = env.step(np.zeros(2, np.float32))
    assert env.unwrapped.task.backend == "mjx" and info.keys() == step_info.keys()
    assert np.isfinite(obs).all() and not truncated and set(info) == set(egym.STEP_INFO)


@pytest.mark.slow
def test_stable_baselines3_learns_on_the_env():
    from importlib.metadata import requires

    sb3 = pytest.importorskip("stable_baselines3")
    Requirement = pytest.importorskip("packaging.requirements").Requirement
    wanted = [Requirement(r) for r in requires("stable-baselines3") or ()]
    wanted = next((r for r in wanted if r.name == "gymnasium"), None)
    if wanted is not None and gym.__version__ not in wanted.specifier:
        pytest.skip(f"stable-baselines3 {sb3.__version__} requires {wanted}")
    from stable_baselines3.common.env_checker import check_env

    env = gym.make(ENV_ID, episode_length=50)
    check_env(env.unwrapped)
    model = sb3.PPO("MlpPolicy", env, n_steps=100, batch_size=50, n_epochs=1, seed=0)
    model.learn(total_timesteps=200)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))
