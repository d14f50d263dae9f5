"""TRPO's pure pieces against hand computations, and the TRPO / safe-TRPO trainers on
probe envs (shrl_jax/probe_envs.py). Each trainer program compiles once per module."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from shrl_jax import probe_envs
from shrl_jax.algos import actor_critic, estimators, trpo
from shrl_jax.algos.actor_critic import Batch
from shrl_jax.algos.trpo import TRPO, TRPOConfig
from shrl_jax.probe_envs import BANDIT_TARGET
from shrl_jax.registry import RunConfig, make_env, make_train, seed_keys
from shrl_jax.safety.shield import Shield

TINY = TRPOConfig(hidden=(4,), max_kl=0.01)


# --------------------------------------------------------------------------------------
# Pure pieces


def test_conjugate_gradient_solves_spd_systems():
    rng = np.random.default_rng(0)
    for n in (1, 3, 6):
        m = rng.normal(size=(n, n))
        a = m @ m.T + 0.5 * np.eye(n)
        b = rng.normal(size=n)
        # CG is exact after n iterations in exact arithmetic; extra ones must stay put.
        x = estimators.conjugate_gradient(jnp.asarray(a).__matmul__, jnp.asarray(b), n + 4)
        np.testing.assert_allclose(
            np.asarray(x), np.linalg.solve(a, b), rtol=1e-4, atol=1e-5
        )
    # a zero right-hand side gives x = 0 (no division by r^T r = 0)
    x = estimators.conjugate_gradient(lambda v: 2.0 * v, jnp.zeros(3), 10)
    np.testing.assert_array_equal(np.asarray(x), 0.0)
    # one iteration on a diagonal system with b an eigenvector is already exact
    x = estimators.conjugate_gradient(
        lambda v: jnp.array([2.0, 5.0]) * v, jnp.array([4.0, 0.0]), 1
    )
    np.testing.assert_allclose(np.asarray(x), [2.0, 0.0])


def test_gaussian_kl_and_log_prob_hand_values():
    # KL(N(0,1) || N(1, e^2)) = 1 + (1 + 1) / (2 e^2) - 1/2 per dim
    kl = estimators.gaussian_kl(jnp.zeros(2), jnp.zeros(2), jnp.ones(2), jnp.ones(2))
    np.testing.assert_allclose(float(kl), 2 * (1 + 1 / np.exp(2) - 0.5), rtol=1e-6)
    lp = estimators.gaussian_log_prob(jnp.zeros(1), jnp.zeros(1), jnp.ones(1))
    np.testing.assert_allclose(float(lp), -0.5 - 0.5 * np.log(2 * np.pi), rtol=1e-6)
    ent = estimators.gaussian_entropy(jnp.full((2,), 0.3))
    np.testing.assert_allclose(float(ent), 2 * (0.3 + 0.5 * np.log(2 * np.pi * np.e)))


def _gae_loop(r, v, nv, term, done, gamma, lam):
    t_len, n = r.shape
    adv = np.zeros_like(r)
    for e in range(n):
        a_next = 0.0
        for t in reversed(range(t_len)):
            bootstrap = 0.0 if term[t, e] else gamma * nv[t, e]
            delta = r[t, e] + bootstrap - v[t, e]
            a_next = delta + (0.0 if done[t, e] else gamma * lam * a_next)
            adv[t, e] = a_next
    return adv


def test_gae_scan_equals_python_loop_with_truncations_and_terminals():
    rng = np.random.default_rng(1)
    t_len, n = 9, 3
    r, v, nv = (rng.normal(size=(t_len, n)).astype(np.float32) for _ in range(3))
    done = np.zeros((t_len, n), np.float32)
    trunc = np.zeros((t_len, n), np.float32)
    done[2, 0] = trunc[2, 0] = 1.0  # time limit: bootstrap, cut the recursion
    done[5, 1] = 1.0  # true termination: no bootstrap
    done[3, 2] = trunc[3, 2] = 1.0
    done[7, 2] = 1.0
    term = done * (1.0 - trunc)
    got = estimators.gae(*map(jnp.asarray, (r, v, nv, term, done)), 0.9, 0.8)
    want = _gae_loop(r, v, nv, term, done, 0.9, 0.8)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
    # hand check of one truncated step: delta = r + gamma V(final_obs) - V(s)
    np.testing.assert_allclose(
        float(got[2, 0]), r[2, 0] + 0.9 * nv[2, 0] - v[2, 0], rtol=1e-6
    )
    np.testing.assert_allclose(float(got[5, 1]), r[5, 1] - v[5, 1], rtol=1e-6)


def _tiny_problem(algo: TRPO, key: jax.Array):
    """(state, batch): 64 samples whose advantages favour a larger first action
    component, so an improving step exists."""
    k_init, k_obs, k_act, k_adv = jax.random.split(key, 4)
    state = algo.init(k_init)
    obs = jax.random.normal(k_obs, (64, 3))
    action, logp = algo.sample(state.policy, obs, k_act)
    adv = jax.random.normal(k_adv, (64,))
    adv = adv + 2.0 * (action[:, 0] - jnp.mean(action[:, 0]))
    return state, Batch(obs, action, logp, (adv - adv.mean()) / adv.std(), adv)


@pytest.fixture(scope="module")
def tiny():
    algo = TRPO(TINY, obs_size=3, action_size=2)
    state, batch = jax.jit(lambda k: _tiny_problem(algo, k))(jax.random.key(1))
    return algo, state, batch


def test_fisher_vector_product_equals_explicit_fisher(tiny):
    algo, state, batch = tiny

    @jax.jit
    def products(policy, obs, v, e_std):
        matvec, theta0, unravel = algo.fisher_vector_product(policy, obs)
        old = jax.lax.stop_gradient(algo.dist(policy, obs))
        kl = lambda th: algo.mean_kl(old, unravel(th), obs)
        fisher = jax.hessian(kl)(theta0) + TINY.damping * jnp.eye(theta0.size)
        return matvec(v), fisher @ v, e_std @ matvec(e_std)

    theta0, _ = ravel_pytree(state.policy)
    v = jax.random.normal(jax.random.key(2), theta0.shape)
    # the log-std block is the Gaussian's known Fisher: 2 per dim (+ damping)
    zeros = jax.tree.map(jnp.zeros_like, state.policy["mean"])
    e_std = ravel_pytree({"log_std": jnp.array([1.0, 0.0]), "mean": zeros})[0]
    fv, fv_explicit, std_block = products(state.policy, batch.obs, v, e_std)
    np.testing.assert_allclose(
        np.asarray(fv), np.asarray(fv_explicit), rtol=1e-4, atol=1e-6
    )
    np.testing.assert_allclose(float(std_block), 2.0 + TINY.damping, rtol=1e-4)


def test_accepted_step_respects_kl_bound_and_improves(tiny):
    algo, state, batch = tiny
    policy, m = jax.jit(algo.policy_step)(state.policy, batch)
    assert float(m["train/step_accepted"]) == 1.0
    old = algo.dist(state.policy, batch.obs)
    kl = float(algo.mean_kl(old, policy, batch.obs))
    assert 0.0 < kl <= TINY.max_kl
    np.testing.assert_allclose(float(m["train/kl"]), kl, rtol=1e-4)
    gain = float(algo.surrogate(policy, batch) - algo.surrogate(state.policy, batch))
    assert gain > 0.0
    np.testing.assert_allclose(float(m["train/surrogate_gain"]), gain, rtol=1e-3)
    # the quadratic model makes the full step land near the bound (not far inside it)
    assert kl > 0.3 * TINY.max_kl


def test_line_search_takes_the_first_accepted_candidate_per_seed():
    """Vmapped over seeds, the early-exit line search gives each seed what it gets
    alone, and its accepted candidate is the first: the one before it (a step
    1 / coef larger) breaks the KL bound or does not improve the surrogate."""
    # A wide trust region: the quadratic KL model overshoots, so some seeds backtrack.
    cfg = TRPOConfig(hidden=(4,), max_kl=2.0, backtrack_coef=0.5)
    algo = TRPO(cfg, obs_size=3, action_size=2)
    n = 12
    states, batches = jax.jit(jax.vmap(lambda k: _tiny_problem(algo, k)))(
        jax.random.split(jax.random.key(3), n)
    )
    policies, m = jax.jit(jax.vmap(algo.policy_step))(states.policy, batches)
    one = jax.jit(algo.policy_step)
    # Compiled once (eager, the per-seed checks below dispatched op by op: ~50 s).
    dist, mean_kl, surrogate = jax.jit(algo.dist), jax.jit(algo.mean_kl), jax.jit(algo.surrogate)
    backtracks = np.asarray(m["train/backtracks"])
    assert (backtracks == 0).any() and ((backtracks > 0) & (backtracks < 10)).any(), backtracks
    for i in range(n):
        pick = lambda tree: jax.tree.map(lambda x: x[i], tree)
        state, batch = pick(states), pick(batches)
        alone, m_alone = one(state.policy, batch)
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(pick(policies))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
        assert float(m_alone["train/backtracks"]) == backtracks[i]
        j = int(backtracks[i])
        if not 0 < j < cfg.backtrack_iters:
            continue
        theta0, unravel = ravel_pytree(state.policy)
        full = (ravel_pytree(alone)[0] - theta0) / cfg.backtrack_coef**j
        larger = unravel(theta0 + cfg.backtrack_coef ** (j - 1) * full)
        old = dist(state.policy, batch.obs)
        kl = float(mean_kl(old, larger, batch.obs))
        gain = float(surrogate(larger, batch) - surrogate(state.policy, batch))
        assert kl > cfg.max_kl or gain <= 0.0, (i, j, kl, gain)


def test_rejected_step_keeps_the_policy(tiny):
    algo, state, batch = tiny
    # zero advantages: no candidate improves the surrogate, so the old policy is kept
    flat_batch = batch._replace(advantage=jnp.zeros_like(batch.advantage))
    policy, m = jax.jit(algo.policy_step)(state.policy, flat_batch)
    assert float(m["train/step_accepted"]) == 0.0
    assert float(m["train/kl"]) == 0.0
    for a, b in zip(jax.tree.leaves(policy), jax.tree.leaves(state.policy)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_non_finite_batch_keeps_the_state_and_is_counted(tiny):
    algo, state, batch = tiny
    bad = batch._replace(
        advantage=batch.advantage.at[3].set(jnp.nan), ret=batch.ret.at[5].set(jnp.inf)
    )
    new, m = jax.jit(algo.update)(state, bad, jax.random.key(3))
    assert float(m["train/step_accepted"]) == 0.0
    assert float(m["train/value_rejected"]) == 1.0
    for k, v in m.items():
        assert np.isfinite(float(v)), k
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# --------------------------------------------------------------------------------------
# The trainers on probe envs (one compiled program per fixture)

BANDIT = RunConfig(
    env="probe_bandit",
    algo="trpo",
    seeds=2,
    num_envs=16,
    steps=16 * 16 * 12,
    trpo=TRPOConfig(hidden=(16, 16), rollout_steps=16),
)
CONSTANT = RunConfig(
    env="probe_constant",
    algo="trpo",
    seeds=1,
    num_envs=8,
    steps=8 * 16 * 30,
    trpo=TRPOConfig(hidden=(16, 16), rollout_steps=16, gamma=0.5, value_lr=1e-2),
)
SAFE_CORNER = np.array([0.1, -0.6], np.float32)
"""The box the test shield allows: x_0 <= 0.1, x_1 <= -0.6 (excludes BANDIT_TARGET)."""


class _BoxCostModel:
    """A stand-in cost model: g = I and an action-independent term b = -SAFE_CORNER, so
    with c = 0 (a bandit state: every step is an episode's first) the projection onto
    c + b + g x <= 0 is the elementwise min(x, SAFE_CORNER)."""

    def apply(self, params, obs):
        del params, obs
        return jnp.eye(2), -jnp.asarray(SAFE_CORNER)


def _run(cfg, shield=None):
    env = make_env(cfg)
    if shield is None:
        trainer = make_train(cfg, env)
    else:
        trainer = trpo.ALGORITHM.make_train(cfg.loop, cfg.trpo, env, shield)
    train = jax.jit(trainer.train)
    state, metrics = jax.block_until_ready(train(seed_keys(cfg)))
    return trainer, train, state, jax.tree.map(np.asarray, metrics)


@pytest.fixture(scope="module")
def bandit():
    return _run(BANDIT)


@pytest.fixture(scope="module")
def safe_bandit():
    shield = Shield(model=_BoxCostModel(), params=None, threshold=0.0, action_size=2)
    return _run(BANDIT, shield)


@pytest.fixture(scope="module")
def constant():
    return _run(CONSTANT)


def _seed(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _update_rows(metrics):
    return metrics["train/updates"] > 0  # [seed, step]


def test_metrics_finite_and_zero_between_updates(bandit):
    _, _, _, m = bandit
    upd = _update_rows(m)
    # one update per complete rollout, on its last step
    assert upd.sum(axis=1).tolist() == [12, 12]
    assert np.all(upd[:, BANDIT.trpo.rollout_steps - 1 :: BANDIT.trpo.rollout_steps])
    for k, v in m.items():
        assert np.all(np.isfinite(v)), k
    for k in trpo.UPDATE_METRICS:
        assert np.all(m[k][~upd] == 0.0), k
    assert np.all(m["train/kl"][upd] <= BANDIT.trpo.max_kl)
    assert np.mean(m["train/step_accepted"][upd]) > 0.9
    # accepted steps improve the surrogate; the entropy is the Gaussian's
    ok = upd & (m["train/step_accepted"] > 0)
    assert np.all(m["train/surrogate_gain"][ok] > 0)


def test_bandit_policy_moves_to_the_optimum(bandit):
    trainer, _, state, m = bandit
    ret = m["episode/return"]  # every step ends 16 one-step episodes
    first, last = ret[:, :16].mean(axis=(1, 2)), ret[:, -16:].mean(axis=(1, 2))
    # at init: mean ~0, std 0.61: E||a - a0||^2 ~ 0.34 + 2 * 0.37 (a bit less, clipped)
    assert np.all(first < -0.6), first
    assert np.all(last > 0.5 * first), (first, last)
    obs = jax.random.uniform(jax.random.key(5), (32, 3), minval=-1.0, maxval=1.0)
    for seed in range(BANDIT.seeds):
        policy = _seed(state.agent.policy, seed)
        mean, log_std = trainer.algo.dist(policy, obs)
        err = np.linalg.norm(np.asarray(mean) - np.asarray(BANDIT_TARGET), axis=-1)
        assert np.all(err < 0.25), err  # from 0.58 at the start
        assert np.all(np.asarray(log_std) < BANDIT.trpo.init_log_std)


def test_same_seed_same_metrics_and_seeds_differ(bandit):
    _, train, _, m = bandit
    _, m2 = train(seed_keys(BANDIT))
    for k, v in m.items():
        np.testing.assert_array_equal(v, np.asarray(m2[k]), err_msg=k)
    assert not np.allclose(m["episode/return"][0], m["episode/return"][1])
    assert not np.allclose(m["loss/value"][0], m["loss/value"][1])


def test_truncation_bootstraps_from_final_obs(constant):
    # reward 1 forever, truncated every 4 steps: with the bootstrap V = 1 / (1 - 0.5)
    # = 2 everywhere; a truncation treated as terminal would give 1.875 ... 1 by
    # position (mean 1.53 for a value that cannot see the position).
    trainer, _, state, m = constant
    obs = jax.random.uniform(jax.random.key(6), (64, 3), minval=-1.0, maxval=1.0)
    value = jax.tree.map(lambda x: x[0], state.agent.value)
    v = np.asarray(trainer.algo.value(value, obs))
    np.testing.assert_allclose(v, 2.0, atol=0.15)
    assert np.all(m["episode/length"][m["episode/done"] > 0] == 4)


def test_safe_trpo_executes_projected_actions_and_learns_from_raw_ones(safe_bandit):
    trainer, _, state, m = safe_bandit
    roll = state.rollout  # the last rollout: [seed, T, env, ...]
    raw = np.asarray(roll.action)
    executed = np.minimum(np.clip(raw, -1.0, 1.0), SAFE_CORNER)
    want = -np.sum((executed - np.asarray(BANDIT_TARGET)) ** 2, axis=-1)
    np.testing.assert_allclose(np.asarray(roll.reward), want, rtol=1e-5, atol=1e-6)
    # the stored action is the raw sample, outside the safe box where it was projected
    assert np.any(raw[..., 0] > SAFE_CORNER[0] + 0.05)
    # every reward was of a safe action: the first component never exceeded 0.1
    assert np.all(m["episode/cost"][m["episode/done"] > 0] == 0.0)
    assert np.all(m["safety/intervened"] > 0.0)
    assert np.all(m["safety/correction"] > 0.0)
    assert np.all(m["safety/infeasible"] == 0.0)
    # the learner still improves under the shield: a_0 up to the box's edge (0.1), where
    # the executed a*_0 is closest to the target's 0.3; any a_1 >= -0.6 executes -0.6
    ret = m["episode/return"]
    assert ret[:, -16:].mean() > ret[:, :16].mean() + 0.05
    obs = jax.random.uniform(jax.random.key(7), (32, 3), minval=-1.0, maxval=1.0)
    for seed in range(BANDIT.seeds):
        policy = _seed(state.agent.policy, seed)
        mean = np.asarray(trainer.algo.dist(policy, obs)[0])
        assert np.all(mean[:, 0] > SAFE_CORNER[0]), mean


class _UnclippedBandit(probe_envs.ProbeEnv):
    """The bandit taking its actions as given, as the original version's car does."""

    def limit_action(self, action):
        return action


def test_an_unclipped_env_executes_the_raw_sample():
    """The trainer executes the action as the env takes it (`limit_action`): where the
    env does not clip, a Gaussian sample outside the box reaches it unchanged."""
    cfg = RunConfig(env="probe_bandit", algo="trpo", seeds=1, num_envs=16, steps=16 * 16,
                    trpo=TRPOConfig(hidden=(4,), rollout_steps=16))
    trainer = make_train(cfg, _UnclippedBandit("bandit"))
    state, _ = jax.jit(trainer.train)(seed_keys(cfg))
    raw = np.asarray(state.rollout.action)
    assert np.any(np.abs(raw) > 1.0)  # the initial std 0.61 leaves the box now and then
    want = -np.sum((raw - np.asarray(BANDIT_TARGET)) ** 2, axis=-1)
    np.testing.assert_allclose(np.asarray(state.rollout.reward), want, rtol=1e-5, atol=1e-6)


def test_no_key_reuse(bandit):
    """Acting, env restarts, the update's value minibatches: no key is used twice."""
    trainer = bandit[0]
    with jax.debug_key_reuse(True):
        states = jax.eval_shape(jax.vmap(trainer.init), seed_keys(BANDIT))
        # tracing checks both branches of the update cond
        jax.eval_shape(trainer.chunk, states, jnp.int32(0))


# --------------------------------------------------------------------------------------
# The "anneal" exploration schedule (the safety benchmark's), shared by every on-policy
# algorithm through on_policy.make_on_policy_train

ANNEAL = RunConfig(
    env="probe_bandit",
    algo="trpo",
    seeds=2,
    num_envs=16,
    steps=16 * (16 * 12 + 8),  # 12 complete rollouts, then half of one never learnt from
    trpo=TRPOConfig(hidden=(16, 16), rollout_steps=16, std_schedule="anneal",
                    init_log_std=float(np.log(0.5)), final_std=0.01),
)


def test_annealed_log_std_hand_values():
    cfg = ANNEAL.trpo
    stds = np.exp(np.asarray(actor_critic.annealed_log_std(cfg, jnp.arange(5), 4)))
    # the line from 0.5 (rollout 0) to 0.01 (after the last of 4 rollouts)
    np.testing.assert_allclose(stds, [0.5, 0.3775, 0.255, 0.1325, 0.01], rtol=1e-5)


@pytest.fixture(scope="module")
def annealed():
    return _run(ANNEAL)


def test_anneal_samples_with_the_scheduled_std_and_updates_from_it(annealed):
    trainer, _, state, m = annealed
    n_roll, k_total = ANNEAL.trpo.rollout_steps, 12
    # after each update the std is the one its rollout was sampled with, moved by one
    # step within the KL bound (|std ratio - 1| < ~0.1), not the previous rollout's
    upd = _update_rows(m)
    for seed in range(ANNEAL.seeds):
        got = m["train/policy_std"][seed][upd[seed]]
        want = 0.01 + 0.49 * (1.0 - np.arange(k_total) / k_total)
        np.testing.assert_allclose(got, want, rtol=0.12)
    # the half rollout after the last update: sampled with final_std by the policy the
    # state still holds (no update since), so its stored log-probs are exactly that
    # policy's with log-std log(0.01)
    log_std = np.asarray(state.agent.policy["log_std"])
    np.testing.assert_allclose(log_std, np.log(0.01), rtol=1e-6)
    roll = state.rollout
    for seed in range(ANNEAL.seeds):
        policy = _seed(state.agent.policy, seed)
        obs, act = roll.obs[seed, : n_roll // 2], roll.action[seed, : n_roll // 2]
        mean, _ = trainer.algo.dist(policy, obs)
        want = estimators.gaussian_log_prob(mean, jnp.log(0.01), act)
        np.testing.assert_allclose(np.asarray(roll.logp[seed, : n_roll // 2]),
                                   np.asarray(want), rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("algo", ["ppo", "trpo_lag", "ppo_lag", "cpo"])
def test_anneal_traces_for_every_on_policy_algorithm(algo):
    """Each algorithm's `with_policy` reaches its policy (tracing only)."""
    from shrl_jax.registry import get_algo

    spec = get_algo(algo)
    sub = spec.config(hidden=(4,), rollout_steps=4, std_schedule="anneal")
    cfg = RunConfig(env="probe_bandit", algo=algo, seeds=1, num_envs=8, steps=8 * 8,
                    **{spec.name: sub})
    trainer = make_train(cfg, make_env(cfg))
    states = jax.eval_shape(jax.vmap(trainer.init), seed_keys(cfg))
    out, _ = jax.eval_shape(trainer.chunk, states, jnp.int32(0))
    assert jax.tree.structure(out) == jax.tree.structure(states)


def test_unknown_std_schedule_is_a_one_line_error():
    cfg = RunConfig(env="probe_bandit", algo="trpo", trpo=TRPOConfig(std_schedule="cosine"))
    with pytest.raises(ValueError, match="trpo.std_schedule must be one of learned, anneal, "
                                         "got 'cosine'"):
        make_train(cfg, make_env(cfg))
