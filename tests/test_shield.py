"""The shield (safety layer between policy and env) and safe-TD3 through the trainer.

A fixed linear model stands in for a learned one where the test needs known gradients;
one test uses a real (small) cost model trained on ball_run.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shrl_jax.safety import projection as safety_layer
from shrl_jax.safety.cost_model import CostModelConfig
from shrl_jax.registry import (
    ALGOS,
    RunConfig,
    make_env,
    make_train,
    seed_keys,
    validate,
)
from shrl_jax.safety.shield import SafetyConfig, Shield, base_algo, is_safe, make_shield
from shrl_jax.algos.td3 import TD3Config

# c'_i ~ c_i + g_i . a with g = [[1, 0.5], [-1, 0]]: a push along +x is limited by row 0.
G = np.array([[1.0, 0.5], [-1.0, 0.0]], np.float32)
H = 0.2


class FixedModel:
    """A cost model with constant gradients G and no drift (duck-types CostModel)."""

    def apply(self, params, obs):
        g = jnp.broadcast_to(jnp.asarray(G), obs.shape[:-1] + G.shape)
        return g, jnp.zeros(obs.shape[:-1] + (G.shape[0],))


FIXED = Shield(model=FixedModel(), params=None, threshold=H, action_size=2)
CLIPPED = FIXED._replace(bounds="clip")  # the paper's projection, then the env's clip

# Compiled once per module (eager, the projection runs op by op: seconds a call).
fixed_apply = jax.jit(FIXED.apply)
clipped_apply = jax.jit(CLIPPED.apply)
project = jax.jit(safety_layer.project)
project_into_box = jax.jit(safety_layer.project_into_box)


def apply_each(apply, obs, c, a):
    """A jitted shield's apply on one row at a time (batch [1]), stacked: the tests'
    actions go through the one program compiled for a batch of one, whatever their
    count."""
    rows = [apply(obs[i : i + 1], c[i : i + 1], a[i : i + 1]) for i in range(len(a))]
    return jax.tree.map(lambda *x: np.concatenate(x), *rows)


def test_names():
    assert {"td3", "safe_td3"} <= set(ALGOS)
    assert is_safe("safe_td3") and not is_safe("td3")
    assert base_algo("safe_hiro") == "hiro" and base_algo("td3") == "td3"


def test_clip_bounds_match_projection_then_clip():
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(3, 5, 4)), jnp.float32)
    c = jnp.asarray(rng.uniform(-0.5, 0.5, size=(3, 5, 2)), jnp.float32)
    a = jnp.asarray(rng.uniform(-1, 1, size=(3, 5, 2)), jnp.float32)
    executed, correction, m = clipped_apply(obs, c, a)
    assert executed.shape == a.shape and correction.shape == (3, 5)
    for i in range(3):
        for j in range(5):
            x, _ = project(a[i, j], c[i, j], jnp.asarray(G), H)
            want = np.clip(np.asarray(x), -1, 1)
            np.testing.assert_allclose(executed[i, j], want, atol=1e-6)
            np.testing.assert_allclose(
                correction[i, j], np.linalg.norm(np.asarray(a[i, j]) - want), atol=1e-6
            )
    changed = np.linalg.norm(np.asarray(a - executed), axis=-1) > 0
    np.testing.assert_array_equal(np.asarray(m["safety/intervened"]) > 0, changed)
    assert 0 < changed.mean() < 1  # the draw has both safe and unsafe actions
    # Where feasible and nothing was clipped, the linearised constraint holds.
    pred = np.asarray(c) + np.einsum("ka,ija->ijk", G, np.asarray(executed))
    ok = np.asarray(m["safety/infeasible"] == 0) & np.asarray(
        m["safety/box_infeasible"] == 0
    )
    assert np.all(pred[ok] <= H + 1e-5)


def test_box_bounds_match_the_box_projection():
    rng = np.random.default_rng(1)
    obs = jnp.zeros((4, 6, 4))
    c = jnp.asarray(rng.uniform(-0.5, 1.5, size=(4, 6, 2)), jnp.float32)
    a = jnp.asarray(rng.uniform(-1.3, 1.3, size=(4, 6, 2)), jnp.float32)
    executed, correction, m = fixed_apply(obs, c, a)
    assert np.all(np.abs(np.asarray(executed)) <= 1.0)
    for i in range(4):
        for j in range(6):
            info = project_into_box(a[i, j], c[i, j], jnp.asarray(G), H)
            np.testing.assert_allclose(executed[i, j], info.safe_action, atol=1e-6)
            np.testing.assert_allclose(correction[i, j], info.correction, atol=1e-6)
            assert float(m["safety/box_infeasible"][i, j]) == float(
                ~info.in_box_feasible
            )
    box_inf = np.asarray(m["safety/box_infeasible"])
    assert 0 < box_inf.mean() < 1  # both kinds were drawn
    pred = np.asarray(c) + np.einsum("ka,ija->ijk", G, np.asarray(executed))
    assert np.all(pred[box_inf == 0] <= H + 1e-5)


def test_safe_action_unchanged_and_disabled_passes_through():
    obs = jnp.zeros((2, 4))
    c = jnp.asarray([[-1.0, -1.0], [-0.5, -0.9]])
    a = jnp.asarray([[0.3, 0.1], [-0.2, 0.4]])
    executed, correction, m = apply_each(fixed_apply, obs, c, a)
    np.testing.assert_array_equal(executed, a)
    np.testing.assert_array_equal(correction, 0.0)
    off = Shield.disabled(2)
    c_unsafe = jnp.full((2, 2), 5.0)
    executed, correction, m = off.apply(obs, c_unsafe, a)
    np.testing.assert_array_equal(executed, a)
    assert float(jnp.sum(correction)) == 0.0
    assert set(m) == {
        "safety/correction",
        "safety/intervened",
        "safety/infeasible",
        "safety/box_infeasible",
        "safety/margin",
    }


def test_box_finds_the_safe_action_that_clipping_misses():
    # Row 0 needs x0 + 0.5 x1 <= 0.2 - 1.5 = -1.3 from a = (0, 0): the projection
    # lands at x0 = -1.04, x1 = -0.52, outside the box; clipping breaks row 0. In the
    # box the nearest safe action is x0 = -1, x1 = -0.6.
    obs, c, a = jnp.zeros((1, 4)), jnp.asarray([[1.5, -3.0]]), jnp.zeros((1, 2))
    executed, _, m = clipped_apply(obs, c, a)
    assert float(executed[0, 0]) == -1.0
    assert float(m["safety/box_infeasible"][0]) == 1.0
    executed, correction, m = fixed_apply(obs, c, a)
    np.testing.assert_allclose(executed[0], [-1.0, -0.6], atol=1e-6)
    np.testing.assert_allclose(correction[0], np.hypot(1.0, 0.6), atol=1e-6)
    assert float(m["safety/box_infeasible"][0]) == 0.0


def test_bad_bounds_is_a_clear_error():
    with pytest.raises(ValueError, match="safety.bounds must be one of box, clip"):
        validate(RunConfig(env="ball_run", algo="safe_td3", safety=SafetyConfig(bounds="wrap")))


SAFE_BANDIT = RunConfig(
    env="probe_bandit",
    algo="safe_td3",
    seeds=2,
    steps=64,
    num_envs=4,
    td3=TD3Config(hidden=(8,), batch_size=8, warmup_steps=16),
)


def test_safe_algo_needs_a_task():
    with pytest.raises(ValueError, match="needs a task"):
        validate(SAFE_BANDIT)


def test_safe_td3_executes_the_projection_and_stores_the_proposed_action():
    cfg = dataclasses.replace(SAFE_BANDIT, algo="td3")  # validate() passes
    env = make_env(cfg)
    trainer = make_train(cfg, env, shield=FIXED)
    states, metrics = jax.jit(trainer.train)(seed_keys(cfg))
    # The buffer holds the proposals (uniform warm-up draws, then pi + noise), not a*:
    # many break G a <= H, which every executed action keeps (each bandit step starts
    # a fresh episode, whose constraints c are 0).
    stored = np.asarray(states.buffer.data.action)  # [seed, step * env, 2]
    assert stored.shape[1] == cfg.steps
    pred = np.einsum("ka,sna->snk", G, stored)
    assert np.mean(np.any(pred > H + 1e-5, axis=-1)) > 0.2
    # What the env executed is the shield's projection of exactly those proposals:
    # the step's correction ||a - a*|| (mean over envs) recomputed from the buffer.
    flat = lambda x: x.reshape(-1, x.shape[-1])  # a row per proposal
    obs, proposals = flat(np.asarray(states.buffer.data.obs)), flat(stored)
    zeros = np.zeros(proposals.shape)  # c = 0: each bandit step starts an episode
    executed, corr, _ = apply_each(fixed_apply, obs, zeros, proposals)
    executed, corr = executed.reshape(stored.shape), corr.reshape(stored.shape[:-1])
    assert np.all(np.einsum("ka,sna->snk", G, np.asarray(executed)) <= H + 1e-5)
    per_step = np.asarray(corr).reshape(cfg.seeds, cfg.iterations, cfg.num_envs)
    np.testing.assert_allclose(
        per_step.mean(-1), metrics["safety/correction"], rtol=1e-5, atol=1e-6
    )
    inter = np.asarray(metrics["safety/intervened"])
    assert inter.shape == (2, cfg.iterations) and inter.mean() > 0


@pytest.mark.timeout(600)
def test_real_cost_model_shield_on_ball_run(tmp_path):
    small = CostModelConfig(samples=20_000, eval_samples=5_000, num_envs=200, epochs=2)
    cfg = RunConfig(
        env="ball_run",
        algo="safe_td3",
        safety=SafetyConfig(cost_model=small, cache_dir=str(tmp_path)),
    )
    env = make_env(cfg)
    shield = make_shield(cfg, env)
    assert shield.enabled
    again = make_shield(cfg, env)  # from the cache, same parameters
    leaves = zip(jax.tree.leaves(shield.params), jax.tree.leaves(again.params))
    assert all(np.array_equal(a, b) for a, b in leaves)
    # Push every state toward +y (the wall at y = +2): near the wall the shield
    # must change the push, and every executed action keeps the model's prediction
    # under the threshold where some action in the box could.
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 64))
    obs, c = state.obs, state.info["constraints"]
    c = c.at[:, 0].set(jnp.linspace(-0.3, 0.05, 64))
    a = jnp.tile(jnp.asarray([[0.0, 1.0]]), (64, 1))
    executed, correction, m = jax.jit(shield.apply)(obs, c, a)
    g, b = jax.vmap(lambda o: shield.model.apply(shield.params, o))(obs)
    pred = np.asarray(c + b + jnp.einsum("nka,na->nk", g, executed))
    ok = np.asarray((m["safety/infeasible"] == 0) & (m["safety/box_infeasible"] == 0))
    assert ok.mean() > 0.5
    assert np.all(pred[ok] <= 1e-5)
    assert float(jnp.max(correction)) > 0
