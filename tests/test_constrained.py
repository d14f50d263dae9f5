"""PPO and the constrained on-policy algorithms (TRPO-/PPO-Lagrangian, CPO): their pure
pieces against hand computations and a numerical QP, and their trainers on the
trade-off probe, whose reward optimum is unsafe (shrl_jax/probe_envs.py)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.optimize import minimize

from shrl_jax.algos import actor_critic, constraint, cpo, ppo
from shrl_jax.probe_envs import BANDIT_TARGET
from shrl_jax.registry import RunConfig, make_env, make_train, seed_keys

# --------------------------------------------------------------------------------------
# Pure pieces


def test_clipped_surrogate_hand_values():
    logp_old = jnp.zeros(4)
    logp_new = jnp.log(jnp.array([1.5, 1.5, 0.5, 0.5]))
    adv = jnp.array([1.0, -1.0, 1.0, -1.0])
    # min(r A, clip(r, 0.8, 1.2) A): 1.2, -1.5, 0.5, -0.8
    got = ppo.clipped_surrogate(logp_new, logp_old, adv, 0.2)
    np.testing.assert_allclose(float(got), (1.2 - 1.5 + 0.5 - 0.8) / 4, rtol=1e-6)


def test_multiplier_rises_over_the_limit_and_stays_non_negative():
    tx = optax.adam(0.1)
    lam = jnp.zeros(())
    opt = tx.init(lam)
    for _ in range(3):
        lam, opt = constraint.multiplier_step(lam, opt, tx, jnp.asarray(5.0))
    assert float(lam) == pytest.approx(0.3, rel=1e-3)  # Adam: ~lr per step
    for _ in range(10):
        lam, opt = constraint.multiplier_step(lam, opt, tx, jnp.asarray(-5.0))
    assert float(lam) == 0.0  # under the limit it falls back to 0, never below


def test_pid_multiplier_by_hand():
    """d = 10, K_P = 0.5, K_I = 0.1, K_D = 1. J_c 14: e 4, I 4, no derivative on the first
    update: 2 + 0.4 = 2.4. J_c 16: e 6, I 10, rise 2: 3 + 1 + 2 = 6. J_c 4: e -6, I 4,
    no rise: -3 + 0.4 < 0 -> 0. J_c 2: e -8, I 0 (kept >= 0): 0."""
    cfg = constraint.LagrangeConfig(cost_limit=10.0, multiplier="pid", pid_kp=0.5,
                                    pid_ki=0.1, pid_kd=1.0)
    mult = constraint.Multiplier(cfg)
    lam, state = mult.init()
    got = []
    for j_c in (14.0, 16.0, 4.0, 2.0):
        lam, state = jax.jit(mult.step)(lam, state, jnp.asarray(j_c))
        got.append((float(lam), float(state.integral)))
    np.testing.assert_allclose(got, [(2.4, 4), (6, 10), (0, 4), (0, 0)], rtol=1e-6, atol=1e-7)
    # the default stays the Adam ascent of multiplier_step
    grad = constraint.Multiplier(constraint.LagrangeConfig(cost_limit=10.0, lagrange_lr=0.1))
    lam, state = grad.init()
    lam, _ = grad.step(lam, state, jnp.asarray(15.0))
    assert float(lam) == pytest.approx(0.1, rel=1e-3)
    with pytest.raises(ValueError, match="unknown trpo_lag.multiplier 'p'; valid: gradient, pid"):
        constraint.validate_lagrange(constraint.LagrangeConfig(multiplier="p"), "trpo_lag")


def test_penalised_advantage_and_episode_cost_by_hand():
    adv = constraint.penalised_advantage(jnp.array([1.0]), jnp.array([2.0]), jnp.asarray(3.0))
    np.testing.assert_allclose(np.asarray(adv), [(1.0 - 6.0) / 4.0])
    cost = jnp.array([[0.0, 1.0], [1.0, 1.0]])  # [T, E]: 3 of 4 steps cost
    rollout = actor_critic.Rollout(*(jnp.zeros((2, 2)),) * 7, cost=cost)
    assert float(constraint.episode_cost(rollout, 200)) == pytest.approx(150.0)


def _qp(h, g, b, c, delta):
    """max g^T x s.t. 0.5 x^T H x <= delta, c + b^T x <= 0, by SLSQP."""
    cons = [
        {"type": "ineq", "fun": lambda x: delta - 0.5 * x @ h @ x},
        {"type": "ineq", "fun": lambda x: -(c + b @ x)},
    ]
    best = None
    for x0 in (np.zeros_like(g), -np.linalg.solve(h, b) * 0.1):
        res = minimize(lambda x: -g @ x, x0, constraints=cons, method="SLSQP",
                       options={"ftol": 1e-12, "maxiter": 500})
        if res.success and (best is None or res.fun < best.fun):
            best = res
    return best


@pytest.mark.parametrize("seed", range(8))
def test_cpo_step_solves_the_linearised_problem(seed):
    rng = np.random.default_rng(seed)
    n, delta = 4, 0.01
    m = rng.normal(size=(n, n))
    h = m @ m.T + 0.5 * np.eye(n)
    g, b = rng.normal(size=n), rng.normal(size=n)
    v, w = np.linalg.solve(h, g), np.linalg.solve(h, b)
    q, r, s = g @ v, g @ w, b @ w
    # c spans: far inside the constraint, near its edge, just violated, out of reach
    reach = np.sqrt(2 * delta * s)  # the largest cost decrease inside the trust region
    c = [-3.0 * reach, -0.3 * reach, 0.5 * reach, 2.0 * reach][seed % 4]
    lam, nu, case = cpo.cpo_dual(*map(jnp.float32, (q, r, s, c, delta)))
    x = np.asarray(cpo.cpo_direction(jnp.asarray(v), jnp.asarray(w), lam, nu, case))
    if c > reach:
        # no x satisfies both: the recovery step, the largest cost decrease in the region
        assert int(case) == cpo.RECOVERY
        np.testing.assert_allclose(x, -np.sqrt(2 * delta / s) * w, rtol=1e-4)
        return
    assert int(case) in (cpo.FEASIBLE_ACTIVE, cpo.UNCONSTRAINED)
    ref = _qp(h, g, b, c, delta)
    assert ref is not None
    np.testing.assert_allclose(g @ x, -ref.fun, rtol=2e-3, atol=1e-6)
    np.testing.assert_allclose(x, ref.x, atol=2e-3 * np.linalg.norm(ref.x) + 1e-6)
    assert 0.5 * x @ h @ x <= delta * (1 + 1e-3)
    assert c + b @ x <= 1e-4 * reach


def test_cpo_takes_the_trpo_step_when_the_constraint_is_inactive():
    q, r, s, delta = 2.0, 0.1, 1.0, 0.01
    lam, nu, case = cpo.cpo_dual(*map(jnp.float32, (q, r, s, -10.0, delta)))
    assert int(case) == cpo.UNCONSTRAINED and float(nu) == 0.0
    np.testing.assert_allclose(float(lam), np.sqrt(q / (2 * delta)), rtol=1e-6)


# --------------------------------------------------------------------------------------
# Trainers on the trade-off probe: reward -||a - (0.3, -0.5)||^2, cost 1 where a_0 > 0,
# one-step episodes. Unconstrained, the policy's mean goes to a_0 = 0.3 (cost rate
# ~0.9 as its std shrinks); under a limit d on the cost per episode, P(a_0 > 0) <= d.

LIMIT = 0.2
_SMALL = {"hidden": (16, 16), "rollout_steps": 16}
TRADEOFF = RunConfig(env="probe_tradeoff", seeds=2, num_envs=16, steps=16 * 16 * 40)


def _config(algo: str, **over) -> RunConfig:
    extra = {} if algo == "ppo" else {"cost_limit": LIMIT}
    if algo.endswith("_lag"):  # 40 updates: the multiplier must rise within them
        extra["lagrange_lr"] = 1.0
    base = dataclasses.replace(getattr(TRADEOFF, algo), **_SMALL, **extra)
    return dataclasses.replace(TRADEOFF, algo=algo, **{algo: dataclasses.replace(base, **over)})


def _run(cfg):
    trainer = make_train(cfg, make_env(cfg))
    state, metrics = jax.block_until_ready(jax.jit(trainer.train)(seed_keys(cfg)))
    return trainer, state, jax.tree.map(np.asarray, metrics)


def _cost_rate(m, last=80):
    return m["episode/cost"][:, -last:].mean(axis=(1, 2))


@pytest.fixture(scope="module")
def ppo_run():
    return _run(_config("ppo"))


@pytest.fixture(scope="module", params=["trpo_lag", "ppo_lag", "cpo"])
def constrained_run(request):
    return request.param, _run(_config(request.param))


def test_ppo_moves_to_the_reward_optimum(ppo_run):
    trainer, state, m = ppo_run
    upd = m["train/updates"] > 0
    assert upd.sum(axis=1).tolist() == [40, 40]
    for k, v in m.items():
        assert np.all(np.isfinite(v)), k
    for k in ppo.UPDATE_METRICS:
        assert np.all(m[k][~upd] == 0.0), k
    obs = jnp.zeros((1, 3))
    for seed in range(2):
        policy = jax.tree.map(lambda x, i=seed: x[i], state.agent.policy)
        mean, _ = trainer.algo.dist(policy, obs)
        assert np.linalg.norm(np.asarray(mean[0]) - np.asarray(BANDIT_TARGET)) < 0.2
    # the unconstrained optimum is unsafe: most late actions cost
    assert np.all(_cost_rate(m) > 0.6), _cost_rate(m)


def test_constrained_algorithms_keep_the_cost_near_the_limit(constrained_run, ppo_run):
    algo, (_, _, m) = constrained_run
    for k, v in m.items():
        assert np.all(np.isfinite(v)), (algo, k)
    upd = m["train/updates"] > 0
    est = m["train/episode_cost"][upd].reshape(2, -1)
    # the estimate is the rollout's cost rate (one-step episodes): it falls to the limit
    assert np.all(est[:, :3].mean(axis=1) > LIMIT), (algo, est[:, :3])
    # The Lagrangian methods oscillate around the limit (the multiplier lags the
    # cost): their mean over the second half of training, and the end, stay under it.
    cost = m["episode/cost"]
    second_half = cost[:, cost.shape[1] // 2 :].mean(axis=(1, 2))
    rate = _cost_rate(m)
    assert np.all(second_half < LIMIT + 0.1), (algo, second_half)
    assert np.all(rate < LIMIT + 0.12), (algo, rate)
    assert np.all(rate < 0.5 * _cost_rate(ppo_run[2])), (algo, rate)
    if algo == "cpo":  # CPO's linearised constraint lands on the limit, not far below
        assert np.all(rate > 0.5 * LIMIT), rate
        recovery = m["train/cpo_recovery"][upd]
        np.testing.assert_array_equal(recovery, m["train/cpo_case"][upd] == cpo.RECOVERY)
    else:  # the multiplier rose while the cost was over the limit
        assert np.all(m["train/lagrange"][upd].reshape(2, -1).max(axis=1) > 0.1)


def test_the_pid_multiplier_tracks_the_limit_closer_than_the_gradient_one(constrained_run):
    """The gradient multiplier (lr 1 here) overshoots: lambda climbs to ~10 while the
    cost falls, and the policy ends far under the limit (cost ~0.005 against 0.2). The
    PID multiplier (gains 2, 1, 2 for this probe's cost scale) stays nearer the limit:
    mean |J_c - d| over the second half 0.09 against 0.20, measured on seeds 0-1."""
    algo, (_, _, grad) = constrained_run
    if algo != "trpo_lag":
        pytest.skip("compared with TRPO-Lagrangian's gradient multiplier")
    _, _, pid = _run(_config(algo, multiplier="pid", pid_kp=2.0, pid_ki=1.0, pid_kd=2.0))

    def deviation(m):
        est = m["train/episode_cost"][m["train/updates"] > 0].reshape(2, -1)
        return np.abs(est[:, est.shape[1] // 2:] - LIMIT).mean(axis=1), est

    (dev_pid, est_pid), (dev_grad, _) = deviation(pid), deviation(grad)
    assert np.all(dev_pid < 0.75 * dev_grad), (dev_pid, dev_grad)
    assert np.all(est_pid[:, est_pid.shape[1] // 2:].mean(axis=1) < LIMIT + 0.1), est_pid
    for k, v in pid.items():
        assert np.all(np.isfinite(v)), k


def test_vmapped_seeds_equal_single_seeds(constrained_run):
    algo, (_, _, m) = constrained_run
    if algo != "ppo_lag":
        pytest.skip("one constrained trainer is enough (they share the on-policy loop)")
    one = dataclasses.replace(_config(algo), seed=1, seeds=1)
    _, _, m1 = _run(one)
    for k in ("episode/return", "train/lagrange", "loss/value"):
        # (a vmapped matmul rounds differently: ~4e-6 after 40 updates)
        np.testing.assert_allclose(m[k][1], m1[k][0], rtol=1e-4, atol=2e-5, err_msg=k)
