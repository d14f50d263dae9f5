"""The safety layer beyond the paper: an ensemble cost model whose spread moves the walls in
(`safety.kappa`), and a model of the largest cost over H steps with the action held
(`cost_model.horizon`). On the wall probe (`shrl_jax.probe_envs.WallProbe`), whose
dynamics are known, so the data, the fit and the closed loop can be checked by hand
(`experiments.safety_probe` fits and drives them); the margin's projection against
SLSQP. Each model is fitted once per module (seconds)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from experiments.safety_probe import PROBE, STARTS, closed_loop, fit
from shrl_jax.safety import cost_cache
from shrl_jax.safety import shield as shield_lib
from shrl_jax.safety.cost_data import Collector, held_blocks
from shrl_jax.safety.cost_model import CostModelConfig, Transition
from shrl_jax.safety.shield import SafetyConfig, Shield

HORIZON = 15
CHUNK = PROBE.episode_length


@pytest.fixture(scope="module")
def one_step():
    return fit(1)


@pytest.fixture(scope="module")
def horizon():
    return fit(HORIZON)


@pytest.fixture(scope="module")
def ensemble():
    """Five members fitted where |y| < 0.5 only: the walls lie outside their data."""
    return fit(1, members=5, keep=lambda d: np.abs(d.obs[:, 0]) < 0.5)


def _held_max(obs, action, steps):
    """max_{j=1..steps} c(s_{t+j}) with action[0] held, by the probe's dynamics (numpy)."""
    y, v = np.asarray(obs, np.float64).T
    a = np.clip(np.asarray(action, np.float64)[:, 0], -1, 1)
    worst = np.full((y.shape[0], 2), -np.inf)
    for _ in range(steps):
        v = v + PROBE.accel * a * PROBE.dt
        y = y + v * PROBE.dt
        worst = np.maximum(worst, np.stack([y - 1, -y - 1], axis=-1))
    return worst


# ----------------------------------------------------------------------------- data
def test_held_blocks_by_hand():
    """Blocks of 3 over 7 rows of 2 envs: the 7th row is past the last block; env 1's
    episode ends inside block 0 (dropped) and at block 1's last row (kept)."""
    t, b = 7, 2
    obs = np.arange(t * b, dtype=np.float32).reshape(t, b, 1)
    c_next = np.zeros((t, b, 2), np.float32)
    c_next[1, 0] = [5.0, -1.0]
    c_next[2, 0] = [1.0, 3.0]
    done = np.zeros((t, b), np.float32)
    done[1, 1] = 1.0
    done[5, 1] = 1.0
    tr = Transition(obs, obs, obs[..., [0, 0]], c_next, obs + 100, done)
    out = held_blocks(tr, 3)
    # kept, time-major: (block 0, env 0), (block 1, env 0), (block 1, env 1)
    np.testing.assert_array_equal(out.obs[:, 0], [0, 6, 7])
    np.testing.assert_array_equal(out.c_next[0], [5.0, 3.0])
    np.testing.assert_array_equal(out.next_obs[:, 0], [104, 110, 111])
    np.testing.assert_array_equal(out.done, [0, 0, 1])


def test_horizon_data_hold_the_action_and_record_the_blocks_worst_cost():
    collector = Collector(PROBE, 8, CHUNK, hold=HORIZON)
    roll = jax.device_get(collector.collect(jax.random.key(3), 2 * CHUNK))
    a = np.asarray(roll.action).reshape(-1, HORIZON, 8, 2)
    np.testing.assert_array_equal(a, np.broadcast_to(a[:, :1], a.shape))
    assert np.all(a[1:, 0] != a[:-1, 0])  # a new action every block
    samples = held_blocks(roll, HORIZON)
    # Episodes of 60 steps are whole blocks: none is dropped.
    assert samples.obs.shape[0] == 2 * CHUNK // HORIZON * 8
    np.testing.assert_allclose(
        samples.c_next, _held_max(samples.obs, samples.action, HORIZON), atol=1e-5
    )


def test_horizon_samples_are_the_rollouts_first_blocks_collected_no_further_than_needed():
    """Blocks of 25 steps across 60-step episodes (some dropped): sample() equals one long
    rollout cut into blocks, and stops at the first chunk (of whole blocks) that holds n."""
    hold, envs, n = 25, 4, 50
    collector = Collector(PROBE, envs, CHUNK, hold=hold)
    assert collector.chunk_steps == 75
    key = jax.random.key(5)
    got = jax.device_get(collector.sample(key, n))
    steps_taken = collector.env_steps
    cut = lambda chunks: held_blocks(jax.device_get(collector.collect(key, chunks * 75)), hold)
    for a, b in zip(got, cut(20)):
        np.testing.assert_array_equal(a, b[:n])
    chunks = next(k for k in range(1, 20) if cut(k).obs.shape[0] >= n)
    assert steps_taken == chunks * 75 * envs


# --------------------------------------------------------------------- closed loop
def test_the_one_step_model_is_right_about_the_next_step(one_step):
    """On this probe c' = c + (v + accel a dt) dt exactly: g = accel dt^2 on a_0."""
    model, params, _ = one_step
    obs = jnp.stack([jnp.linspace(-0.9, 0.9, 7), jnp.linspace(-0.8, 0.8, 7)], axis=-1)
    g, b = jax.jit(model.apply)(params, obs)
    dt = PROBE.dt
    np.testing.assert_allclose(g[:, 0, 0], PROBE.accel * dt**2, rtol=0.25)
    np.testing.assert_allclose(g[:, :, 1], 0.0, atol=3e-3)
    np.testing.assert_allclose(b[:, 0], obs[:, 1] * dt, atol=5e-3)


# The second start mirrors the first (the other wall): it runs with `make test-slow`.
@pytest.mark.parametrize("start,push", [STARTS[0], pytest.param(*STARTS[1], marks=pytest.mark.slow)])
def test_the_horizon_layer_brakes_in_time_where_the_one_step_layer_cannot(
    one_step, horizon, start, push
):
    worst = {}
    for name, (model, params, _) in (("one_step", one_step), ("horizon", horizon)):
        c = closed_loop(Shield(model=model, params=params), start, push)
        worst[name] = float(c.max())
    # One step of braking sheds 0.1 m/s: the next-step layer arrives too fast and is
    # carried tens of centimetres through the wall.
    assert worst["one_step"] > 0.3, worst
    # Over 15 steps (1.5 s, enough to shed the 1.2 m/s it reaches) the same layer sees
    # the wall while braking still stops the point.
    assert worst["horizon"] <= 0.02, worst


# ------------------------------------------------------------------------ ensemble
def test_ensemble_members_differ_and_their_mean_is_the_model(ensemble):
    model, params, _ = ensemble
    assert all(leaf.shape[0] == 5 for leaf in jax.tree.leaves(params))
    obs = jnp.asarray([[0.2, 0.3], [0.95, 0.5]])
    g_m, b_m = jax.jit(model.apply_members)(params, obs)
    assert g_m.shape == (5, 2, 2, 2)
    g, b = jax.jit(model.apply)(params, obs)
    np.testing.assert_allclose(g, g_m.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(b, b_m.mean(axis=0), rtol=1e-6, atol=1e-8)
    assert float(jnp.std(b_m, axis=0).min()) > 0.0
    a = jnp.asarray([[0.5, -1.0], [1.0, 0.2]])
    by_hand = np.std(np.asarray(b_m) + np.einsum("mnka,na->mnk", g_m, a), axis=0)
    spread = jax.jit(model.spread)(params, obs, a)
    np.testing.assert_allclose(spread, by_hand, rtol=1e-4)
    g1, b1, sigma = jax.jit(model.apply_with_spread)(params, obs, a)
    np.testing.assert_allclose(b1, b, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(sigma, by_hand, rtol=1e-4)
    np.testing.assert_allclose(g1, g, rtol=1e-6)


def test_the_spread_grows_where_the_members_had_no_data(ensemble):
    model, params, _ = ensemble
    a = jnp.asarray([1.0, 0.0])
    spread = jax.jit(model.spread)
    inside = spread(params, jnp.asarray([0.0, 0.5]), a)
    at_wall = spread(params, jnp.asarray([0.97, 0.5]), a)
    assert float(at_wall[0]) > 2 * float(inside[0]), (inside, at_wall)


def _slsqp_box(a, c, g, h):
    a, c, g, h = (np.asarray(v, np.float64) for v in (a, c, g, h))
    res = minimize(lambda x: 0.5 * np.sum((x - a) ** 2), np.clip(a, -1, 1),
                   jac=lambda x: x - a, bounds=[(-1, 1)] * a.shape[0],
                   constraints=[{"type": "ineq", "fun": lambda x: h - c - g @ x,
                                 "jac": lambda x: -g}],
                   method="SLSQP", options={"ftol": 1e-12, "maxiter": 500})
    assert res.success, res.message
    return res.x


def test_the_margin_shifts_each_wall_by_kappa_spreads(ensemble):
    """kappa = 2: the executed action is the projection of clip(a) onto
    c + b + g x <= -2 sigma(s, clip(a)) within the box (SLSQP), and kappa = 0 is the
    mean model's plain projection."""
    model, params, _ = ensemble
    rng = np.random.default_rng(4)
    n = 64
    obs = jnp.asarray(np.stack([rng.uniform(0.6, 1.0, n), rng.uniform(0.0, 1.0, n)], -1),
                      jnp.float32)
    c = PROBE.constraints(obs)
    a = jnp.asarray(rng.uniform(-1.5, 1.5, (n, 2)), jnp.float32)
    wide = Shield(model=model, params=params, kappa=2.0)
    executed, _, m = jax.jit(wide.apply)(obs, c, a)
    g, b, sigma = jax.jit(model.apply_with_spread)(params, obs, jnp.clip(a, -1, 1))
    np.testing.assert_allclose(m["safety/margin"], 2 * sigma.max(axis=-1), rtol=1e-5)
    checked = 0
    for i in range(n):
        h = -2 * np.asarray(sigma[i], np.float64)
        c_i = np.asarray(c[i] + b[i], np.float64)
        if float(m["safety/box_infeasible"][i]):
            continue
        ref = _slsqp_box(np.clip(a[i], -1, 1), c_i, g[i], h)
        np.testing.assert_allclose(executed[i], ref, atol=2e-4)
        checked += 1
    assert checked >= n // 4
    plain = Shield(model=model, params=params)
    executed0, _, m0 = jax.jit(plain.apply)(obs, c, a)
    np.testing.assert_array_equal(m0["safety/margin"], 0.0)
    # The wider margin intervenes at least as often, and moves some action further.
    assert np.all(np.asarray(m["safety/intervened"]) >= np.asarray(m0["safety/intervened"]))
    assert np.any(np.abs(np.asarray(executed) - np.asarray(executed0)) > 1e-3)


# ----------------------------------------------------------------------- the configs
def test_configs_without_the_extensions_keep_their_cache_keys():
    """The shipped models' keys hash CostModelConfig.to_json(): the extensions enter it
    only when set, so every model trained before them stays valid."""
    base = CostModelConfig()
    assert "ensemble" not in base.to_json() and "horizon" not in base.to_json()
    fp = {"physics": "x"}
    keys = {cost_cache.cache_key("ball_run", "original", cfg, fp)
            for cfg in (base, dataclasses.replace(base, ensemble=3),
                        dataclasses.replace(base, horizon=5))}
    assert len(keys) == 3


@pytest.mark.parametrize("cfg,match", [
    (SafetyConfig(kappa=1.0), "safety.kappa=1.0 needs safety.cost_model.ensemble >= 2"),
    (SafetyConfig(kappa=-1.0), "safety.kappa must be >= 0"),
    (SafetyConfig(cost_model=CostModelConfig(ensemble=0)), "ensemble must be >= 1"),
    (SafetyConfig(cost_model=CostModelConfig(horizon=0)), "horizon must be >= 1"),
])
def test_bad_extension_settings_are_one_line_errors(cfg, match):
    with pytest.raises(ValueError, match=match) as e:
        shield_lib.validate(cfg)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("argv,word", [(["horizons=ten"], "horizons=ten"),
                                       (["horizons=0"], "horizons=0"),
                                       (["samples=3"], "samples=3")])
def test_the_probe_scripts_bad_input_is_one_line(argv, word):
    from experiments import safety_probe

    with pytest.raises(SystemExit) as e:
        safety_probe.main(argv)
    assert word in str(e.value) and "\n" not in str(e.value)
