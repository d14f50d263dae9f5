"""The scan-compiled TD3 trainer on probe envs with known values (see shrl_jax/probe_envs.py).

Each trainer program is compiled once per module (fixtures); sizes are tiny so that the
whole module stays well under a minute or two on one core with a cold cache.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shrl_jax import replay
from shrl_jax.algos import td3
from shrl_jax.algos.td3 import TD3Config
from shrl_jax.probe_envs import BANDIT_TARGET
from shrl_jax.registry import RunConfig, make_env, make_train, seed_keys, validate

BANDIT = RunConfig(
    env="probe_bandit",
    seeds=2,
    steps=2400,
    num_envs=4,
    td3=TD3Config(
        hidden=(32, 32),
        batch_size=64,
        warmup_steps=200,
        critic_lr=3e-3,
        actor_lr=3e-3,
        updates_per_step=2,
        expl_noise=0.3,
    ),
)
CONSTANT = RunConfig(
    env="probe_constant",
    seeds=1,
    steps=1600,
    num_envs=4,
    td3=TD3Config(
        hidden=(32, 32),
        batch_size=64,
        warmup_steps=100,
        gamma=0.5,
        tau=0.05,
        critic_lr=3e-3,
        updates_per_step=2,
    ),
)
# Chunks of 10 steps do not divide its 24: its step carries the guard for steps past the
# end (loop.make_loop), which test_chunks_past_the_end_are_no_ops checks with the same
# compiled chunk and step as test_scan_equals_python_loop (the `tiny` fixture).
TINY = RunConfig(
    env="probe_constant",
    seeds=2,
    steps=48,
    num_envs=2,
    chunk_steps=20,
    td3=TD3Config(hidden=(8,), batch_size=8, warmup_steps=8),
)


def _trained(cfg):
    trainer = make_train(cfg, make_env(cfg))
    train = jax.jit(trainer.train)
    state, metrics = jax.block_until_ready(train(seed_keys(cfg)))
    return trainer, train, state, metrics


@pytest.fixture(scope="module")
def bandit():
    return _trained(BANDIT)


@pytest.fixture(scope="module")
def constant():
    return _trained(CONSTANT)


def _seed(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_bandit_critic_learns_the_reward_and_actor_the_optimum(bandit):
    """One-step terminating episodes: Q(s, a) = -||a - a0||^2 exactly, pi* = a0."""
    trainer, _, state, _ = bandit
    obs = jax.random.uniform(jax.random.key(7), (64, 3), minval=-1, maxval=1)
    actions = jax.random.uniform(jax.random.key(8), (64, 2), minval=-0.8, maxval=0.8)
    true_q = -jnp.sum((actions - jnp.asarray(BANDIT_TARGET)) ** 2, axis=-1)
    q_values, policy = jax.jit(trainer.algo.q_values), jax.jit(trainer.algo.policy)
    for i in range(BANDIT.seeds):
        agent = _seed(state.agent, i)
        q1, q2 = q_values(agent.critic, obs, actions)
        for q in (q1, q2):
            # True values span [-2.7, 0]; far-off actions are rarer in the replay data.
            # (0.050 where the CPU's float rounding takes training another way)
            assert float(jnp.mean(jnp.abs(q - true_q))) < 0.06
            assert float(jnp.max(jnp.abs(q - true_q))) < 0.25
        pi = policy(agent.actor, obs)
        err = np.abs(np.asarray(pi) - np.asarray(BANDIT_TARGET))
        assert err.mean() < 0.1 and err.max() < 0.25  # a random policy is ~0.5 off
    # Every stored transition of the bandit is terminal (its env says done).
    filled = int(state.buffer.size[0])
    assert float(state.buffer.data.terminal[:, :filled].min()) == 1.0


def test_truncation_is_bootstrapped(constant):
    """Reward 1 forever, truncated every 4 steps: Q = 1 / (1 - gamma) = 2 at gamma 0.5.

    Treating the time limit as terminal would give about 1.5 on average (1 on last steps).
    """
    trainer, _, state, metrics = constant
    assert float(state.buffer.data.terminal.max()) == 0.0
    obs = jax.random.uniform(jax.random.key(1), (128, 3), minval=-1, maxval=1)
    actions = jax.random.uniform(jax.random.key(2), (128, 2), minval=-1, maxval=1)
    q1, q2 = jax.jit(trainer.algo.q_values)(_seed(state.agent, 0).critic, obs, actions)
    for q in (q1, q2):
        # The mean separates the right answer (2) from the time-limit-as-terminal bug (~1.5);
        # the spread bounds how far the critic strays at uniformly drawn points, some of which
        # lie outside what exploration visited (the worst seen: 0.36 off).
        err = np.abs(np.asarray(q) - 2.0)
        assert abs(float(jnp.mean(q)) - 2.0) < 0.05
        assert np.quantile(err, 0.95) < 0.25 and err.max() < 0.5, err.max()
    # Episodes are recorded on their last step: return 4 over length 4.
    done = np.asarray(metrics["episode/done"]) > 0
    assert done.sum() == CONSTANT.steps // 4
    np.testing.assert_array_equal(np.asarray(metrics["episode/return"])[done], 4.0)
    np.testing.assert_array_equal(np.asarray(metrics["episode/length"])[done], 4.0)


def test_final_obs_is_stored_as_next_obs(constant):
    """At a truncation next_obs is the finished episode's obs, not the restart's."""
    _, _, state, _ = constant
    data = _seed(state.buffer.data, 0)
    # The probe's obs are fresh random draws each step, so next_obs == obs of the following
    # transition of the same env except across restarts.
    n_envs = CONSTANT.num_envs
    nxt = np.asarray(data.next_obs).reshape(-1, n_envs, 3)[:-1]
    following = np.asarray(data.obs).reshape(-1, n_envs, 3)[1:]
    same = np.all(nxt == following, axis=-1)
    steps = np.arange(
        len(same)
    )  # same[t] compares step t's next_obs with step t+1's obs
    # Buffer slots are in time order here (it never wrapped: capacity = all transitions).
    ends = (steps % 4) == 3
    assert same[~ends].all()
    assert not same[ends].any()


def test_mean_actor_loss_by_hand():
    losses = jnp.array([-2.0, 5.0, -4.0])
    assert float(td3.mean_actor_loss(losses, jnp.array([1.0, 0.0, 1.0]))) == -3.0
    assert float(td3.mean_actor_loss(losses, jnp.array([0.0, 1.0, 0.0]))) == 5.0
    assert float(td3.mean_actor_loss(losses, jnp.zeros(3))) == 0.0


# Three updates per step, an actor update every second: steps alternate 2 and 1 actor
# updates. The actor is frozen (lr 0), so every actor loss is -Q1(s, pi(s)) of a critic
# that learns Q = 1 / (1 - gamma) = 2 everywhere (probe_constant).
FROZEN_ACTOR = RunConfig(
    env="probe_constant",
    seeds=1,
    steps=1200,
    num_envs=4,
    td3=TD3Config(
        hidden=(16,),
        batch_size=64,
        warmup_steps=100,
        gamma=0.5,
        tau=0.05,
        critic_lr=3e-3,
        actor_lr=0.0,
        updates_per_step=3,
        policy_delay=2,
    ),
)


def test_actor_loss_is_the_mean_over_the_steps_actor_updates():
    _, _, _, metrics = _trained(FROZEN_ACTOR)
    warm = td3.warmup_iterations(FROZEN_ACTOR.loop, FROZEN_ACTOR.td3)
    made = np.asarray(metrics["train/actor_updates"])[0, warm:]
    np.testing.assert_array_equal(made[:4], [2, 1, 2, 1])
    late = slice(len(made) // 2, None)
    loss = np.asarray(metrics["loss/actor"])[0, warm:][late]
    two, one = loss[made[late] == 2], loss[made[late] == 1]
    # -2 per update on both kinds of step (a sum would read -4 on the two-update ones).
    np.testing.assert_allclose(two.mean(), -2.0, atol=0.1)
    np.testing.assert_allclose(one.mean(), -2.0, atol=0.1)
    np.testing.assert_array_equal(metrics["train/updates"][0, warm:], 1.0)
    np.testing.assert_array_equal(metrics["train/updates"][0, :warm], 0.0)


def test_same_seed_same_metrics_and_seeds_differ(bandit):
    _, train, state, metrics = bandit
    _, metrics2 = train(seed_keys(BANDIT))
    for a, b in zip(jax.tree.leaves(metrics), jax.tree.leaves(metrics2)):
        np.testing.assert_array_equal(a, b)
    ret = np.asarray(metrics["episode/return"])
    assert not np.array_equal(ret[0], ret[1])
    w0 = jax.tree.leaves(_seed(state.agent.actor, 0))
    w1 = jax.tree.leaves(_seed(state.agent.actor, 1))
    assert any(not np.array_equal(a, b) for a, b in zip(w0, w1))


def test_warmup_actions_are_uniform_then_learning_starts(bandit):
    _, _, _, metrics = bandit
    warm = td3.warmup_iterations(BANDIT.loop, BANDIT.td3)
    critic_loss = np.asarray(metrics["loss/critic"])
    assert np.all(critic_loss[:, :warm] == 0.0)
    assert np.all(critic_loss[:, warm:] > 0.0)
    # Actor (and targets) every policy_delay critic updates.
    updates = np.asarray(metrics["train/actor_updates"])[:, warm:]
    expected = BANDIT.td3.updates_per_step / BANDIT.td3.policy_delay
    np.testing.assert_allclose(updates.mean(), expected)


@pytest.fixture(scope="module")
def tiny():
    """TINY's trainer and its jitted init, chunk and step (each compiled once)."""
    trainer = make_train(TINY, make_env(TINY))
    init = jax.jit(jax.vmap(trainer.init))
    return trainer, init, jax.jit(trainer.chunk), jax.jit(trainer.step)


def test_scan_equals_python_loop(tiny):
    trainer, init, chunk, step = tiny
    state0 = init(seed_keys(TINY))
    scanned, m_scan = chunk(state0, jnp.int32(0))
    state, rows = init(seed_keys(TINY)), []
    for t in range(TINY.chunk_iterations):
        state, m = step(state, jnp.int32(t))
        rows.append(m)
    m_loop = jax.tree.map(lambda *xs: jnp.stack(xs, axis=1), *rows)
    for key in m_scan:
        np.testing.assert_allclose(
            m_scan[key], m_loop[key], rtol=1e-5, atol=1e-6, err_msg=key
        )
    for a, b in zip(
        jax.tree.leaves(jax.tree.map(_data, scanned)),
        jax.tree.leaves(jax.tree.map(_data, state)),
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def _data(x):
    return jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x


def test_chunks_past_the_end_are_no_ops(tiny):
    """Where the chunks do not divide the run (24 steps in chunks of 10), the last chunk's
    steps past the end change nothing and report no episodes: it ends where stepping to
    the end ends, and a chunk wholly past the end is a no-op."""
    _, init, chunk, step = tiny
    cfg = TINY
    assert cfg.iterations % cfg.chunk_iterations
    state = init(seed_keys(cfg))
    last = cfg.iterations - cfg.iterations % cfg.chunk_iterations
    for t0 in range(0, last, cfg.chunk_iterations):
        state, _ = chunk(state, jnp.int32(t0))
    stepped = state
    for t in range(last, cfg.iterations):
        stepped, _ = step(stepped, jnp.int32(t))
    state, metrics = chunk(state, jnp.int32(last))
    assert float(np.asarray(metrics["episode/done"])[:, cfg.iterations - last :].sum()) == 0
    after, metrics = chunk(state, jnp.int32(cfg.iterations))
    assert float(np.asarray(metrics["episode/done"]).sum()) == 0.0
    for a, b, c in zip(
        jax.tree.leaves(jax.tree.map(_data, after)),
        jax.tree.leaves(jax.tree.map(_data, state)),
        jax.tree.leaves(jax.tree.map(_data, stepped)),
    ):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(a, c, rtol=1e-6, atol=1e-6)


def test_no_key_reuse(tiny):
    """The trainer (acting, env restarts, replay sampling, updates) never reuses a key."""
    trainer = tiny[0]

    def reuses(key):
        return jax.random.normal(key) + jax.random.normal(key)

    with jax.debug_key_reuse(True):
        with pytest.raises(jax.errors.KeyReuseError):  # the checker is on
            jax.eval_shape(reuses, jax.random.key(0))
        states = jax.eval_shape(jax.vmap(trainer.init), seed_keys(TINY))
        # Tracing checks every branch of every cond (warm-up or not, restart or not).
        jax.eval_shape(trainer.chunk, states, jnp.int32(0))


def test_replay_buffer_wraps_and_samples_filled_slots():
    add, sample = jax.jit(replay.add), jax.jit(replay.sample, static_argnums=2)
    example = {"x": jnp.zeros(())}
    buf = replay.init(example, capacity=5)
    for i in range(3):
        buf = add(buf, {"x": np.arange(3.0) + 3 * i + 1})
    assert int(buf.size) == 5 and int(buf.pos) == 9 % 5
    np.testing.assert_array_equal(buf.data["x"], [6, 7, 8, 9, 5])
    one = add(replay.init(example, 5), {"x": np.array([1.0, 2.0])})
    sample = sample(one, jax.random.key(0), 1000)
    assert set(np.asarray(sample["x"]).tolist()) == {1.0, 2.0}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"seeds": 0}, "seeds must be at least 1"),
        ({"steps": 10, "num_envs": 3}, "multiple of num_envs"),
        ({"td3": TD3Config(gamma=1.5)}, "td3.gamma"),
        ({"td3": TD3Config(hidden=())}, "td3.hidden"),
    ],
)
def test_validate(change, message):
    with pytest.raises(ValueError, match=message):
        validate(dataclasses.replace(TINY, **change))
