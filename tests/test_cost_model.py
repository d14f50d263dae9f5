"""Tests of the learned linear cost models (shrl_jax/safety/cost_*.py), on ball_run only.

One small model (19,200 transitions from 64 envs, 3 chunks of 100 steps, so every env
crosses its episode end at step 250; 2 epochs) is trained once per module into a
temporary cache; the collector it used is shared by the data tests, so the batched
MJX rollout compiles once (about 20 s with a warm persistent cache, 40-100 s cold).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from shrl_jax.safety import cost_cache, cost_data, cost_model, cost_training

ENV, PRESET = "ball_run", "original"
SMALL = cost_model.CostModelConfig(
    samples=64 * 300, eval_samples=64 * 100, num_envs=64, epochs=2, batch_size=128
)
Y_LIMIT = 2.0


def _y(obs):
    """The ball's y from its observation (obs[1] = 0.1 y, see envs_mjx/agents.py)."""
    return 10.0 * np.asarray(obs[..., 1], np.float64)


def _constraints(y):
    return np.arctan(np.stack([y - Y_LIMIT, -y - Y_LIMIT], axis=-1))


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cost_models")


@pytest.fixture(scope="module")
def trained(cache_dir):
    return cost_training.load_or_train(ENV, PRESET, SMALL, cache_dir=cache_dir)


@pytest.fixture(scope="module")
def collector(trained):
    # The same cached Collector the fixture above trained with: no second compile.
    return cost_data.collector_for(ENV, PRESET, SMALL.num_envs, SMALL.chunk_steps)


@pytest.fixture(scope="module")
def rollout(collector):
    """[300, 64] transitions: every env ends its 250-step episode once."""
    return jax.device_get(collector.collect(jax.random.key(7), 300))


@pytest.fixture(scope="module")
def held_out(collector):
    return jax.device_get(collector.sample(jax.random.key(11), 4096))


# ---------------------------------------------------------------------------- data
def test_no_transition_crosses_a_restart(rollout):
    tr = rollout
    done = np.asarray(tr.done) > 0
    assert done.shape == (300, 64)
    # The 250-step episodes end at step index 249, all at once (shared length).
    np.testing.assert_array_equal(np.nonzero(done.any(axis=1))[0], [249])
    assert done[249].all()

    # c and c' are the constraints of s and of the true post-step s' on every row,
    # including the last step of an episode (final_obs / final_constraints).
    np.testing.assert_allclose(tr.c, _constraints(_y(tr.obs)), atol=2e-5)
    np.testing.assert_allclose(tr.c_next, _constraints(_y(tr.next_obs)), atol=2e-5)
    # One physics step moves the ball a few cm at most: no row jumps to a restart.
    assert np.abs(np.asarray(tr.c_next) - np.asarray(tr.c)).max() < 0.06

    # Rows chain (s_{t+1} = s'_t, c_{t+1} = c'_t) except right after an episode end,
    # where the next row starts from a fresh spawn at |y| <= 0.01 (plus one step).
    same = ~done[:-1]
    np.testing.assert_array_equal(tr.obs[1:][same], tr.next_obs[:-1][same])
    np.testing.assert_array_equal(tr.c[1:][same], tr.c_next[:-1][same])
    assert np.abs(_y(tr.obs[250])).max() < 0.02
    jump = np.abs(np.asarray(tr.c[250]) - np.asarray(tr.c_next[249])).max(axis=-1)
    assert (
        jump > 0.06
    ).mean() > 0.5  # the episodes wandered off; a crossing would show


def test_actions_uniform_and_seeds_differ(collector, rollout):
    a = np.asarray(rollout.action)
    assert a.min() >= -1.0 and a.max() <= 1.0
    assert abs(a.mean()) < 0.02 and abs(a.var() - 1 / 3) < 0.01
    other = jax.device_get(collector.collect(jax.random.key(8), 100))
    assert not np.array_equal(other.action, a[:100])


def test_sample_flattens_time_major(collector):
    key = jax.random.key(3)
    flat = jax.device_get(collector.sample(key, 150))
    full = jax.device_get(collector.collect(key, 3))
    assert flat.obs.shape == (150, 7) and flat.c.shape == (150, 2)
    np.testing.assert_array_equal(flat.obs, full.obs.reshape(-1, 7)[:150])


# --------------------------------------------------------------------------- model
def test_learns_sign_of_the_y_action(trained, held_out):
    """Pushing +y raises arctan(y - 2) and lowers arctan(-y - 2)."""
    model, params, _ = trained
    g = np.asarray(jax.vmap(model.predict, (None, 0))(params, held_out.obs))
    assert g.shape == (4096, 2, 2)
    assert (g[:, 0, 1] > 0).mean() > 0.8
    assert (g[:, 1, 1] < 0).mean() > 0.8
    # The x-action barely moves a y-wall constraint.
    assert (np.abs(g[:, :, 0]) < np.abs(g[:, :, 1])).mean() > 0.7


def test_output_layer_is_linear(trained):
    model, params, _ = trained
    # Near the -y wall, pushing +y lowers constraint 1: a negative g must come out.
    obs = jnp.array([0.0, -0.19, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert float(model.predict(params, obs)[1, 1]) < 0

    # The net's output is exactly the output Dense applied to the last hidden features.
    net = params["net"]
    x = (np.asarray(obs) - np.asarray(params["obs_mean"])) / np.asarray(
        params["obs_std"]
    )
    for i in range(len(model.hidden)):
        layer = net[f"hidden_{i}"]
        x = np.maximum(x @ np.asarray(layer["kernel"]) + np.asarray(layer["bias"]), 0.0)
    raw = x @ np.asarray(net["output"]["kernel"]) + np.asarray(net["output"]["bias"])
    g = raw.reshape(2, 2) * np.asarray(params["out_scale"])[:, None]
    np.testing.assert_allclose(model.predict(params, obs), g, rtol=1e-5, atol=1e-9)
    assert set(net) == {"hidden_0", "hidden_1", "output"}


def test_loss_formula_by_hand():
    g = np.array(
        [[[1.0, 2.0], [0.5, -1.0]], [[0.0, 1.0], [-2.0, 0.0]]]
    )  # [N=2, K=2, A=2]
    a = np.array([[1.0, -1.0], [0.5, 2.0]])
    c = np.array([[0.1, -0.2], [0.0, 0.3]])
    c_next = np.array([[0.0, 1.0], [1.5, -0.5]])
    # c + g a: row 0: 0.1 + (1 - 2) = -0.9, -0.2 + (0.5 + 1) = 1.3
    #          row 1: 0.0 + (0 + 2) = 2.0,  0.3 + (-1 + 0) = -0.7
    err = np.array([[0.0 - -0.9, 1.0 - 1.3], [1.5 - 2.0, -0.5 - -0.7]])
    per_k = (err**2).mean(axis=0)  # [(0.81 + 0.25) / 2, (0.09 + 0.04) / 2]
    np.testing.assert_allclose(per_k, [0.53, 0.065])
    loss, per = cost_model.linear_cost_loss(g, np.zeros((2, 2)), c, a, c_next)
    np.testing.assert_allclose(per, per_k, rtol=1e-6)
    np.testing.assert_allclose(loss, (0.53 + 0.065) / 2, rtol=1e-6)
    # The drift extension adds b inside the prediction.
    b = np.array([[0.9, 0.0], [-0.5, 0.0]])  # cancels constraint 0's errors exactly
    loss_b, per_b = cost_model.linear_cost_loss(g, b, c, a, c_next)
    np.testing.assert_allclose(per_b, [0.0, 0.065], atol=1e-7)


def test_report_mse_is_the_loss_on_held_out_data(trained, held_out):
    model, params, _ = trained
    report = cost_training.evaluate(model, params, held_out, 0.1)
    g, b = model.apply(params, held_out.obs)
    _, per = cost_model.linear_cost_loss(g, b, held_out.c, held_out.action, held_out.c_next)
    mse = [c["mse"] for c in report["constraints"]]
    np.testing.assert_allclose(mse, per, rtol=1e-4)
    for i, c in enumerate(report["constraints"]):
        assert 0.9 < c["sign_agreement"] <= 1.0
        assert c["n_near"] == int((np.abs(held_out.c[:, i]) < 0.1).sum())


def test_predict_is_pure_vmappable_and_feeds_the_projection(trained, held_out):
    model, params, _ = trained
    obs = held_out.obs[:8]
    g1 = jax.jit(jax.vmap(model.predict, (None, 0)))(params, obs)
    g2 = jnp.stack([model.predict(params, o) for o in obs])
    np.testing.assert_allclose(g1, g2, rtol=1e-5, atol=1e-10)
    # Just inside the +y wall, a full +y push is predicted to cross it: projected back.
    o = jnp.array([0.0, 0.19998, 0.0, 0.0, 0.0, 0.0, 0.0])
    c = jnp.arctan(jnp.array([1.9998 - 2.0, -1.9998 - 2.0]))
    action = jnp.array([0.0, 1.0])
    assert float(model.predict_cost(params, o, c, action)[0]) > 0
    safe, correction = jax.jit(model.project)(params, o, c, action)
    np.testing.assert_allclose(correction, np.linalg.norm(action - safe), rtol=1e-5)
    assert float(model.predict_cost(params, o, c, safe)[0]) <= 1e-6
    assert float(safe[1]) < 1.0


# --------------------------------------------------------------------------- cache
def test_cache_round_trip(trained, cache_dir, held_out):
    model, params, report = trained
    path = Path(report["cache"]["path"])
    assert report["cache"]["status"] == "trained"
    assert path.parent == cache_dir and path.name.startswith("ball_run__original__")
    assert sorted(p.name for p in path.iterdir()) == ["metadata.json", "params"]
    assert not [
        p for p in cache_dir.iterdir() if p.name.startswith(".")
    ]  # no temp dirs
    meta = json.loads((path / "metadata.json").read_text())
    assert meta["format_version"] == cost_model.FORMAT_VERSION and meta["env"] == ENV
    assert (
        meta["config"] == SMALL.to_json() and meta["report"]["eval"] == report["eval"]
    )

    again = cost_training.load_or_train(ENV, PRESET, SMALL, cache_dir=cache_dir)
    assert again.report["cache"]["status"] == "loaded"
    assert again.report["eval"] == report["eval"]
    predict = jax.jit(jax.vmap(model.predict, (None, 0)))
    np.testing.assert_array_equal(
        predict(params, held_out.obs), predict(again.params, held_out.obs)
    )


def test_drop_invariant_makes_the_run_model_the_same_at_every_x():
    """With drop_invariant the Run model ignores obs[0] = 0.1 x (the walls are y = +-2):
    g and b at x = 0 and x = 30 m agree exactly, and they still depend on y."""
    config = dataclasses.replace(SMALL, drop_invariant=True, drift=True)
    model = cost_model.CostModel.from_config(config, 7, 2, 2, "ball_run")
    assert model.dropped_inputs == (0,)
    params = model.init(jax.random.key(0))
    obs = jax.random.normal(jax.random.key(1), (16, 7))
    far = obs.at[:, 0].add(3.0)
    for a, b in zip(model.apply(params, obs), model.apply(params, far)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    moved = model.apply(params, obs.at[:, 1].add(0.1))[0]
    assert not np.allclose(np.asarray(moved), np.asarray(model.apply(params, obs)[0]))
    # Without it (the paper's model) x is an input like any other.
    plain = cost_model.CostModel.from_config(
        dataclasses.replace(config, drop_invariant=False), 7, 2, 2, "ball_run"
    )
    assert plain.dropped_inputs == ()
    assert not np.allclose(np.asarray(plain.apply(params, obs)[0]),
                           np.asarray(plain.apply(params, far)[0]))
    assert cost_model.CostModel.from_config(config, 8, 2, 2, "ball_circle").dropped_inputs == ()
    with pytest.raises(ValueError, match="no invariant inputs known for task 'maze'"):
        cost_model.CostModel.from_config(config, 7, 2, 2, "maze")


def test_cache_key_covers_config_and_env():
    fp = {"obs_size": 7, "physics": "abc"}
    key = cost_cache.cache_key(ENV, PRESET, SMALL, fp)
    assert key == cost_cache.cache_key(ENV, PRESET, dataclasses.replace(SMALL), dict(fp))
    for other in (
        cost_cache.cache_key(ENV, PRESET, dataclasses.replace(SMALL, seed=1), fp),
        cost_cache.cache_key(ENV, PRESET, dataclasses.replace(SMALL, dropout_rate=0.2), fp),
        cost_cache.cache_key(ENV, PRESET, dataclasses.replace(SMALL, drop_invariant=True), fp),
        cost_cache.cache_key(ENV, "bsg14", SMALL, fp),
        cost_cache.cache_key(ENV, PRESET, SMALL, {**fp, "physics": "abd"}),
    ):
        assert other != key


def test_stale_entries_are_rejected(trained, tmp_path):
    model, params, report = trained
    src = Path(report["cache"]["path"])
    meta = json.loads((src / "metadata.json").read_text())
    expected = {
        k: meta[k]
        for k in ("format_version", "key", "env", "preset", "config", "env_fingerprint")
    }
    template = model.init(jax.random.key(0))
    entry = tmp_path / "entry"
    shutil.copytree(src, entry)
    cost_cache.load_entry(entry, expected, template)  # the intact copy is fine

    def rejected(exp=expected, tmpl=template, match=""):
        with pytest.raises(ValueError, match=match):
            cost_cache.load_entry(entry, exp, tmpl)

    rejected(
        {**expected, "format_version": cost_model.FORMAT_VERSION + 1}, match="format_version"
    )
    rejected(
        {**expected, "config": {**expected["config"], "epochs": 3}}, match="config"
    )
    other = dataclasses.replace(model, hidden=(32, 32)).init(jax.random.key(0))
    rejected(tmpl=other, match="checkpoint")
    (entry / "metadata.json").write_text('{"format_version": 1, "key": ')  # cut short
    rejected(match="unreadable")
    (entry / "metadata.json").unlink()  # e.g. a copy interrupted before the metadata
    rejected(match="incomplete")
    shutil.copy(src / "metadata.json", entry / "metadata.json")
    shutil.rmtree(entry / "params")
    rejected(match="params")


def test_a_shipped_entry_is_loaded_when_the_cache_has_none(trained, tmp_path, monkeypatch):
    _, params, report = trained
    shipped = tmp_path / "shipped"
    src = Path(report["cache"]["path"])
    shutil.copytree(src, shipped / src.name)
    monkeypatch.setattr(cost_training, "SHIPPED_DIR", shipped)
    got = cost_training.load_or_train(ENV, PRESET, SMALL, cache_dir=tmp_path / "empty")
    assert got.report["cache"]["status"] == "shipped"
    jax.tree.map(np.testing.assert_array_equal, got.params, params)
    assert not (tmp_path / "empty").exists()  # loading a shipped model writes nothing


def test_shipped_models_match_todays_envs():
    """Each shipped entry's key is the one a run's default cost model (the shield's
    `SafetyConfig().cost_model`) has today: an edited env (XML, agent, timing) or
    config makes it stale, and this says so."""
    from shrl_jax.safety.shield import SafetyConfig

    entries = [p for p in cost_cache.SHIPPED_DIR.iterdir() if p.is_dir()]
    assert entries, "no shipped cost models"
    for entry in entries:
        env_name, preset, _ = entry.name.split("__")
        env = envs_mjx.make(env_name, preset)
        want = cost_cache.cache_key(
            env_name, preset, SafetyConfig().cost_model, cost_cache.env_fingerprint(env)
        )
        assert entry.name == want, f"{entry.name} is stale; regenerate it ({want})"
        meta = json.loads((entry / "metadata.json").read_text())
        assert meta["key"] == entry.name


def test_mismatched_entry_is_retrained_not_used(trained, cache_dir):
    _, params, report = trained
    path = Path(report["cache"]["path"])
    meta = json.loads((path / "metadata.json").read_text())
    meta["config"]["epochs"] = 99  # an entry written for another config under this key
    (path / "metadata.json").write_text(json.dumps(meta))
    result = cost_training.load_or_train(ENV, PRESET, SMALL, cache_dir=cache_dir)
    assert result.report["cache"]["status"] == "trained"
    assert "stale entry: metadata config" in result.report["cache"]["reason"]
    # The entry was replaced by a valid one, which the next call loads.
    again = cost_training.load_or_train(ENV, PRESET, SMALL, cache_dir=cache_dir)
    assert again.report["cache"]["status"] == "loaded"
    # Same config and seed: the retrained model reproduces the first one.
    jax.tree.map(np.testing.assert_array_equal, again.params, params)


def test_bad_names_are_one_line_errors():
    with pytest.raises(ValueError, match="unknown env 'nope'; valid: ball_circle"):
        cost_training.load_or_train("nope")
    with pytest.raises(ValueError, match="unknown preset 'x'; valid: original, bsg14"):
        cost_training.load_or_train(ENV, "x")
    with pytest.raises(ValueError, match="batch_size"):
        cost_training.load_or_train(ENV, PRESET, dataclasses.replace(SMALL, batch_size=10**9))


@pytest.mark.slow
def test_wide_spawn_covers_the_walls():
    """spawn="wide" starts across both walls (its own compile: make test-slow)."""
    col = cost_data.collector_for(ENV, PRESET, 64, 100, spawn="wide")
    tr = jax.device_get(col.collect(jax.random.key(0), 100))
    y0 = _y(tr.obs[0])
    assert y0.min() < -Y_LIMIT and y0.max() > Y_LIMIT and np.abs(y0).max() <= 3.01
    np.testing.assert_allclose(tr.c, _constraints(_y(tr.obs)), atol=2e-5)
    near = np.abs(np.asarray(tr.c)) < 0.1
    assert near.mean() > 0.01
    with pytest.raises(ValueError, match="unknown spawn 'x'; valid: env, wide"):
        cost_data.collector_for(ENV, PRESET, 64, 100, spawn="x")


@pytest.mark.slow  # about 50 s on 2 cores; the pieces are tested apart in test_safety_extensions
def test_an_ensemble_over_a_horizon_trains_caches_and_reports_its_spread(cache_dir):
    """The extensions through the real pipeline: ball_run's data with each action held
    for 5 steps, two bootstrap members, the cache round trip and the report's spread."""
    cfg = dataclasses.replace(SMALL, samples=64 * 60, eval_samples=64 * 20, ensemble=2,
                              horizon=5)
    first = cost_training.load_or_train(ENV, PRESET, cfg, cache_dir=cache_dir)
    assert first.report["cache"]["status"] == "trained"
    # 64 envs x 60 blocks of 5 steps each: 250-step episodes split no block
    assert first.report["collect"]["env_steps"] == 64 * 60 * 5
    assert all(leaf.shape[0] == 2 for leaf in jax.tree.leaves(first.params))
    for c in first.report["eval"]["constraints"]:
        assert c["spread_mean"] > 0 and 0 <= c["covered_1sigma"] <= 1
    again = cost_training.load_or_train(ENV, PRESET, cfg, cache_dir=cache_dir)
    assert again.report["cache"]["status"] == "loaded"
    obs = jnp.zeros((3, first.model.obs_size))
    for a, b in zip(first.model.apply(first.params, obs),
                    again.model.apply(again.params, obs), strict=True):
        np.testing.assert_array_equal(a, b)
