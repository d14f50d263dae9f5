"""What the on-policy algorithms share: the diagonal Gaussian, conjugate gradient, GAE,
the tanh networks, a Gaussian actor-critic with its value fit, the rollout arrays and their
batch, the cost side of the constrained ones (limit, J_c, cost advantages), and
`make_on_policy_train`, the trainer that collects a rollout into fixed arrays of
the scan carry and runs the algorithm's update once it is complete.

An episode that ends by its time limit is truncated, not terminated: its last TD error
bootstraps from V(final_obs) (`info["final_obs"]`), and only the GAE recursion is cut there.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs_mjx.wrappers import wrap_for_training
from shrl_jax.loop import (
    LoopConfig,
    Policy,
    Trainer,
    make_loop,
    stateless,
    step_envs,
    step_metrics,
)

_LOG_2PI_E = math.log(2.0 * math.pi * math.e)
_LOG_2PI = math.log(2.0 * math.pi)


STD_SCHEDULES = ("learned", "anneal")
"""`OnPolicyConfig.std_schedule`'s choices."""


@dataclasses.dataclass(frozen=True)
class OnPolicyConfig:
    """The settings every on-policy algorithm has: networks, GAE, value fit, rollout."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the policy and the value network (tanh)."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.97
    """GAE lambda (Spinning Up's TRPO default; reference range 0.95-0.97)."""
    value_lr: float = 1e-3
    """Adam learning rate of the value function."""
    value_epochs: int = 10
    """Shuffled passes over the batch per value fit (10 x 8 = the reference 80)."""
    value_minibatches: int = 8
    """Minibatches per value epoch (each epoch shuffles the batch)."""
    init_log_std: float = -0.5
    """Initial log-std of the Gaussian policy (std 0.61, as Spinning Up)."""
    std_schedule: str = "learned"
    """The policy's exploration std: "learned" (a log-std trained with the policy, as
    Spinning Up), or "anneal" (the safety benchmark's: before each rollout the std is set
    to a line from exp(init_log_std) at the first rollout to final_std after the last,
    `annealed_log_std`; an update still moves it, the next rollout resets it). The
    benchmark's own start is init_log_std=-0.69 (std 0.5)."""
    final_std: float = 0.01
    """The std the "anneal" schedule ends at (the benchmark's 0.01)."""
    rollout_steps: int = 128
    """Trainer steps per rollout; a seed's batch is rollout_steps * num_envs samples."""


def validate_on_policy(c: OnPolicyConfig, prefix: str) -> None:
    """Raises ValueError (one line, keys as `prefix.field`) for shared settings the
    trainer cannot run."""
    for name in ("value_epochs", "value_minibatches", "rollout_steps"):
        if getattr(c, name) < 1:
            raise ValueError(f"{prefix}.{name} must be at least 1, got {getattr(c, name)}")
    if not c.hidden or any(w < 1 for w in c.hidden):
        raise ValueError(f"{prefix}.hidden must be positive widths, got {c.hidden}")
    for name in ("gamma", "gae_lambda"):
        if not 0.0 <= getattr(c, name) <= 1.0:
            raise ValueError(f"{prefix}.{name} must be in [0, 1], got {getattr(c, name)}")
    if c.value_lr <= 0.0:
        raise ValueError(f"{prefix}.value_lr must be positive, got {c.value_lr}")
    if c.std_schedule not in STD_SCHEDULES:
        raise ValueError(f"{prefix}.std_schedule must be one of {', '.join(STD_SCHEDULES)}, "
                         f"got {c.std_schedule!r}")
    if not c.final_std > 0.0:
        raise ValueError(f"{prefix}.final_std must be positive, got {c.final_std}")


def validate_loop(loop: LoopConfig, c: OnPolicyConfig, prefix: str) -> None:
    """Raises ValueError (one line) for a run too short for one rollout or a rollout
    too small for the value minibatches."""
    if loop.iterations < c.rollout_steps:
        raise ValueError(
            f"steps ({loop.steps}) must hold at least one rollout of num_envs * "
            f"{prefix}.rollout_steps = {loop.num_envs * c.rollout_steps} env steps"
        )
    if loop.num_envs * c.rollout_steps < c.value_minibatches:
        raise ValueError(
            f"a rollout of {loop.num_envs * c.rollout_steps} transitions cannot be "
            f"split into {prefix}.value_minibatches = {c.value_minibatches} minibatches"
        )


def annealed_log_std(cfg: OnPolicyConfig, rollout: jax.Array, rollouts: int) -> jax.Array:
    """log of the "anneal" schedule's std for rollout k of K (0-based; k = K, the steps
    after the last complete rollout, gets final_std): the line from exp(init_log_std)
    at k = 0 to final_std at k = K."""
    frac = 1.0 - rollout.astype(jnp.float32) / rollouts
    std0 = math.exp(cfg.init_log_std)
    return jnp.log(cfg.final_std + (std0 - cfg.final_std) * frac)


# --------------------------------------------------------------------------------------
# Diagonal Gaussian, conjugate gradient and GAE


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, x: jax.Array) -> jax.Array:
    """log N(x; mean, diag(exp(log_std)^2)), summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_kl(mean0, log_std0, mean1, log_std1) -> jax.Array:
    """KL(N0 || N1) of diagonal Gaussians, summed over the last axis."""
    var0, var1 = jnp.exp(2.0 * log_std0), jnp.exp(2.0 * log_std1)
    return jnp.sum(
        log_std1 - log_std0 + (var0 + (mean0 - mean1) ** 2) / (2.0 * var1) - 0.5,
        axis=-1,
    )


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Differential entropy of a diagonal Gaussian, summed over the last axis."""
    return jnp.sum(log_std + 0.5 * _LOG_2PI_E, axis=-1)


# --------------------------------------------------------------------------------------
# Conjugate gradient and GAE


def conjugate_gradient(matvec, b: jax.Array, iters: int, tol: float = 1e-10):
    """Approximately solves A x = b for symmetric positive definite A, from x = 0.

    `iters` iterations of textbook CG (a fixed count, so it compiles to a scan); once
    the residual's squared norm falls below `tol` the iterate is frozen, so a system
    solved early never divides by a vanishing r^T r.
    """

    def body(carry, _):
        x, r, p, rr = carry
        active = rr > tol
        ap = matvec(p)
        pap = jnp.vdot(p, ap)
        alpha = jnp.where(active, rr / jnp.where(active, pap, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = jnp.vdot(r, r)
        beta = jnp.where(active, rr_new / jnp.where(active, rr, 1.0), 0.0)
        p = jnp.where(active, r + beta * p, p)
        rr = jnp.where(active, rr_new, rr)
        return (x, r, p, rr), None

    x0 = jnp.zeros_like(b)
    (x, _, _, _), _ = jax.lax.scan(body, (x0, b, b, jnp.vdot(b, b)), None, iters)
    return x


def gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminals: jax.Array,
    dones: jax.Array,
    gamma: float,
    lam: float,
) -> jax.Array:
    """Generalised advantage estimates (GAE paper, eq. 16) over a [T, ...] rollout.

    delta_t = r_t + gamma (1 - terminal_t) V(s'_t) - V(s_t), with s'_t the true next
    observation (`final_obs`: across a time-limit truncation it is the last state of
    the finished episode, not the restart), and
    A_t = delta_t + gamma lam (1 - done_t) A_{t+1}, A_T = 0: the recursion stops at
    every episode end (done = terminated or truncated), the bootstrap only at a true
    termination. Returns A [T, ...].
    """

    def back(adv_next, xs):
        r, v, nv, term, done = xs
        delta = r + gamma * (1.0 - term) * nv - v
        adv = delta + gamma * lam * (1.0 - done) * adv_next
        return adv, adv

    _, adv = jax.lax.scan(
        back,
        jnp.zeros_like(rewards[0]),
        (rewards, values, next_values, terminals, dones),
        reverse=True,
    )
    return adv


# --------------------------------------------------------------------------------------
# Networks, the actor-critic, the rollout and the trainer


class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = jnp.tanh(nn.Dense(width)(x))
        # A small output layer makes the initial policy mean ~0 for every state (as in
        # Spinning Up / OpenAI baselines), so early actions are the Gaussian's noise.
        init = nn.initializers.variance_scaling(self.out_scale, "fan_in", "normal")
        return nn.Dense(self.out, kernel_init=init)(x)


class Batch(NamedTuple):
    """One seed's flattened on-policy batch."""

    obs: jax.Array
    """[N, O] observations the actions were taken in."""
    action: jax.Array
    """[N, A] raw sampled actions (never the shield's a*)."""
    logp: jax.Array
    """[N] log pi_old(action | obs) at sampling time."""
    advantage: jax.Array
    """[N] standardised GAE advantages."""
    ret: jax.Array
    """[N] value targets: raw GAE advantage + V_old(obs)."""


def all_finite(tree) -> jax.Array:
    """[] bool: every element of every leaf of `tree` is finite."""
    return jnp.all(jnp.array([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def minibatch_epochs(loss_fn, tx, params, opt, data, key, epochs: int, minibatches: int):
    """`epochs` shuffled passes of `minibatches` optimiser steps of `tx` on
    loss_fn(params, minibatch of `data`) (a pytree with a leading sample axis; a
    remainder that does not fill a minibatch is left out of that epoch).
    Returns (params, opt state, losses [epochs, minibatches])."""
    n = jax.tree.leaves(data)[0].shape[0]
    mb = n // minibatches

    def minibatch(carry, idx):
        params, opt = carry
        loss, grads = jax.value_and_grad(loss_fn)(
            params, jax.tree.map(lambda x: x[idx], data)
        )
        updates, opt = tx.update(grads, opt, params)
        return (optax.apply_updates(params, updates), opt), loss

    def epoch(carry, _):
        params, opt, key = carry
        key, k_perm = jax.random.split(key)
        perm = jax.random.permutation(k_perm, n)[: mb * minibatches]
        (params, opt), losses = jax.lax.scan(
            minibatch, (params, opt), perm.reshape(minibatches, mb)
        )
        return (params, opt, key), losses

    # The key rides in the carry: jax 0.10.2's key-reuse checker wrongly flags a
    # vmapped scan over an array of keys (its xs) as reusing them.
    (params, opt, _), losses = jax.lax.scan(epoch, (params, opt, key), None, epochs)
    return params, opt, losses


class GaussianActorCritic:
    """A Gaussian policy with a state-independent log-std over raw (unclipped) actions,
    and a value net fitted by Adam. The env takes the sample as it does any action
    (`limit_action`: clipped to the box, raw for the original car); the policy's density
    is over the raw sample, which is what is stored and learnt from."""

    def __init__(self, cfg: OnPolicyConfig, obs_size: int, action_size: int):
        self.cfg = cfg
        self.obs_size = obs_size
        self.action_size = action_size
        self.mean_net = MLP(tuple(cfg.hidden), action_size, out_scale=0.01)
        self.value_net = MLP(tuple(cfg.hidden), 1)
        self.value_tx = optax.adam(cfg.value_lr)

    def init_nets(self, key: jax.Array) -> tuple[dict, dict]:
        """(policy {"mean": params, "log_std": [A]}, value params)."""
        k_pi, k_v = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_size))
        policy = {
            "mean": self.mean_net.init(k_pi, obs),
            "log_std": jnp.full((self.action_size,), self.cfg.init_log_std),
        }
        return policy, self.value_net.init(k_v, obs)

    def dist(self, policy: dict, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(mean [..., A], log_std broadcast to [..., A]) of pi(.|obs)."""
        mean = self.mean_net.apply(policy["mean"], obs)
        return mean, jnp.broadcast_to(policy["log_std"], mean.shape)

    def sample(self, policy: dict, obs: jax.Array, key: jax.Array):
        """(a ~ pi(.|obs), log pi(a|obs)) for obs [..., O]."""
        mean, log_std = self.dist(policy, obs)
        action = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return action, gaussian_log_prob(mean, log_std, action)

    def log_prob(self, policy: dict, obs: jax.Array, action: jax.Array) -> jax.Array:
        return gaussian_log_prob(*self.dist(policy, obs), action)

    def value(self, params: dict, obs: jax.Array) -> jax.Array:
        return self.value_net.apply(params, obs)[..., 0]

    def value_step(
        self, value: dict, opt: optax.OptState, obs, ret, key
    ) -> tuple[dict, optax.OptState, jax.Array]:
        """`value_epochs` shuffled passes of `value_minibatches` Adam steps on the MSE
        between V(s) and the returns. Returns (params, opt state, mean loss)."""
        cfg = self.cfg

        def loss_fn(params, data):
            o, r = data
            return jnp.mean((self.value(params, o) - r) ** 2)

        value, opt, losses = minibatch_epochs(
            loss_fn, self.value_tx, value, opt, (obs, ret), key,
            cfg.value_epochs, cfg.value_minibatches,
        )
        return value, opt, jnp.mean(losses)

    def fit_value(self, value: dict, opt: optax.OptState, obs, ret, key,
                  name: str = "value"):
        """`value_step`, except that a non-finite result (a bad batch cannot raise in
        jitted code) keeps the old net, so it cannot poison the rest of the run.
        Returns (params, opt state, metrics `loss/<name>`, `train/<name>_rejected`)."""
        new, new_opt, loss = self.value_step(value, opt, obs, ret, key)
        finite = all_finite(new) & jnp.isfinite(loss)
        keep = lambda n, o: jnp.where(finite, n, o)
        metrics = {
            f"loss/{name}": jnp.where(finite, loss, 0.0),
            f"train/{name}_rejected": 1.0 - finite.astype(jnp.float32),
        }
        return jax.tree.map(keep, new, value), jax.tree.map(keep, new_opt, opt), metrics


class Rollout(NamedTuple):
    """A seed's rollout arrays [rollout_steps, num_envs, ...] in the scan carry."""

    obs: jax.Array
    action: jax.Array
    """The raw sampled action a (safe-TRPO executes a*, but learns from a)."""
    logp: jax.Array
    reward: jax.Array
    done: jax.Array
    """1 on an episode's last step (terminated or truncated)."""
    truncation: jax.Array
    """1 where the episode ended by its time limit (bootstrap from final_obs)."""
    final_obs: jax.Array
    """The true next observation (`info["final_obs"]`, not the restart)."""
    cost: jax.Array
    """The env's 0/1 cost of the step (what the constrained algorithms limit)."""


def _advantages(ac: GaussianActorCritic, value_params: dict, rollout: Rollout, rewards):
    """(GAE advantages [T, E], values [T, E]) of `rewards` under a critic."""
    cfg = ac.cfg
    values = ac.value(value_params, rollout.obs)
    next_values = ac.value(value_params, rollout.final_obs)
    terminals = rollout.done * (1.0 - rollout.truncation)
    adv = gae(
        rewards, values, next_values, terminals, rollout.done, cfg.gamma, cfg.gae_lambda
    )
    return adv, values


def mean_policy(ac: GaussianActorCritic, policy_params: dict) -> Policy:
    """The deterministic policy of a trained Gaussian: its mean."""
    return stateless(lambda obs: ac.dist(policy_params, obs)[0])


def make_batch(
    ac: GaussianActorCritic, value_params: dict, rollout: Rollout
) -> tuple[Batch, dict]:
    """GAE over a complete [T, E] rollout of one seed, flattened to a Batch."""
    adv, values = _advantages(ac, value_params, rollout, rollout.reward)
    ret = adv + values
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    adv = flat(adv)
    std_adv = (adv - jnp.mean(adv)) / (jnp.std(adv) + 1e-8)
    batch = Batch(
        obs=flat(rollout.obs),
        action=flat(rollout.action),
        logp=flat(rollout.logp),
        advantage=std_adv,
        ret=flat(ret),
    )
    return batch, {"train/value_mean": jnp.mean(values), "train/adv_std": jnp.std(adv)}


# --------------------------------------------------------------------------------------
# The cost side of the constrained algorithms


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """What a constrained on-policy algorithm adds: the limit on an episode's cost."""

    cost_limit: float = 25.0
    """Limit d on the expected summed 0/1 cost of an episode (the benchmark's 25)."""


def validate_cost(c: CostConfig, prefix: str) -> None:
    if not c.cost_limit >= 0.0:
        raise ValueError(f"{prefix}.cost_limit must be >= 0, got {c.cost_limit}")


def episode_cost(rollout: Rollout, episode_length: int) -> jax.Array:
    """J_c, the expected summed 0/1 cost of an episode, as the rollout's cost per step
    times the episode length: every step counts, not only those of episodes that end
    inside the rollout (exact for episodes that run to their time limit)."""
    return jnp.mean(rollout.cost) * episode_length


def cost_targets(
    ac: GaussianActorCritic, cost_value_params: dict, rollout: Rollout
) -> tuple[jax.Array, jax.Array]:
    """(A_c [N] centred, value targets [N]) of the 0/1 cost: GAE on a cost critic with
    the reward's gamma and lambda. Centred, not scaled: the constraint's units stay
    those of the cost."""
    adv, values = _advantages(ac, cost_value_params, rollout, rollout.cost)
    flat = lambda x: x.reshape(-1)
    return flat(adv) - jnp.mean(adv), flat(adv + values)


@struct.dataclass
class SeedState:
    """Everything one on-policy seed carries from step to step."""

    env: Any
    """The batched env state (brax State over num_envs envs)."""
    agent: Any
    """The algorithm's state (networks, optimisers, multipliers)."""
    rollout: Rollout
    key: jax.Array


def make_on_policy_train(
    loop: LoopConfig,
    env,
    shield,
    ac: GaussianActorCritic,
    init_agent: Callable[[jax.Array], Any],
    policy_of: Callable[[Any], dict],
    with_policy: Callable[[Any, dict], Any],
    learn: Callable[[Any, Rollout, jax.Array], tuple[Any, dict]],
    update_metrics: tuple[str, ...],
) -> Trainer:
    """The trainer of an on-policy algorithm (with an enabled shield, its safe_ variant).

    A trainer step samples a ~ pi (`policy_of(agent)`; with the "anneal" std schedule
    its log-std first set to `annealed_log_std` of the step's rollout, through
    `with_policy(agent, policy)`, so that the update starts from the policy that
    sampled) in each of a seed's num_envs envs,
    executes shield.apply(obs, constraints, env.limit_action(a)) (that alone with a
    disabled shield), and writes (obs, a, log pi(a), r, done, truncation, final_obs) into row
    t % rollout_steps of the seed's rollout arrays; on the last row `learn(agent,
    rollout, key)` runs for every seed (a `cond` on the unbatched t, so other steps skip
    it) and reports `update_metrics` (zeros on other steps). The raw a is stored and
    learnt from: log pi(a*) would bias the ratios. Steps after the last complete rollout
    of the run are collected but never learnt from.
    """
    venv = wrap_for_training(env)
    n_envs, n_roll = loop.num_envs, ac.cfg.rollout_steps
    n_rollouts = loop.iterations // n_roll  # complete ones; >= 1 (validate_loop)
    obs_size, act_size = env.observation_size, env.action_size

    def init(key: jax.Array) -> SeedState:
        k_env, k_agent, k_loop = jax.random.split(key, 3)
        zeros = lambda *shape: jnp.zeros((n_roll, n_envs) + shape, jnp.float32)
        rollout = Rollout(
            obs=zeros(obs_size),
            action=zeros(act_size),
            logp=zeros(),
            reward=zeros(),
            done=zeros(),
            truncation=zeros(),
            final_obs=zeros(obs_size),
            cost=zeros(),
        )
        return SeedState(
            env=venv.reset(jax.random.split(k_env, n_envs)),
            agent=init_agent(k_agent),
            rollout=rollout,
            key=k_loop,
        )

    def real_step(s: SeedState, t: jax.Array) -> tuple[SeedState, dict]:
        n_seeds = s.key.shape[0]
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(s.key)
        key, k_act, k_learn = keys[:, 0], keys[:, 1], keys[:, 2]
        obs = s.env.obs  # [seed, env, obs]
        agent = s.agent
        if ac.cfg.std_schedule == "anneal":
            log_std = annealed_log_std(ac.cfg, t // n_roll, n_rollouts)
            agent = jax.vmap(lambda a: with_policy(a, {
                **policy_of(a), "log_std": jnp.full((act_size,), log_std)}))(agent)
        # ACT: a ~ pi(.|s), the raw sample; its log-prob is what the ratios use.
        action, logp = jax.vmap(ac.sample)(jax.vmap(policy_of)(agent), obs, k_act)
        # SAFETY LAYER (safe_*): execute a* = shield(limit(a)), the action as the env
        # takes it (clipped to the box, or raw for the original car): the correction is
        # then the shield's change, not the clip's.
        executed, _, safety_m = shield.apply(
            obs, s.env.info["constraints"], env.limit_action(action)
        )
        nxt = step_envs(venv, s.env, executed)
        # ROLLOUT: row t % rollout_steps of every seed's arrays (t unbatched).
        row = Rollout(
            obs=obs,
            action=action,
            logp=logp,
            reward=nxt.reward,
            done=nxt.done,
            truncation=nxt.info["truncation"],
            final_obs=nxt.info["final_obs"],
            cost=nxt.metrics["cost"],
        )
        pos = t % n_roll
        rollout = jax.tree.map(
            lambda buf, x: buf.at[:, pos].set(x.astype(buf.dtype)), s.rollout, row
        )
        # UPDATE once the rollout is complete.
        zero_m = {k: jnp.zeros((n_seeds,), jnp.float32) for k in update_metrics}
        agent, learn_m = jax.lax.cond(
            pos == n_roll - 1,
            lambda a, r, k: jax.vmap(learn)(a, r, k),
            lambda a, r, k: (a, zero_m),
            agent,
            rollout,
            k_learn,
        )
        metrics = step_metrics(nxt, safety_m, learn_m)
        return SeedState(env=nxt, agent=agent, rollout=rollout, key=key), metrics

    return make_loop(loop, ac, init, real_step, loop.iterations)
