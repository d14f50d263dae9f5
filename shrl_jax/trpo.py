"""TRPO (Schulman et al. 2015) and safe-TRPO as pure JAX, inside the scan trainer.

One update maximises the importance-sampled surrogate (TRPO paper, eq. 14)::

    L(theta) = E[ pi_theta(a|s) / pi_old(a|s) * A(s, a) ]
    s.t.       KL_mean(pi_old || pi_theta) <= delta

by the natural-gradient step of its linear/quadratic model (TRPO paper, appendix C):
g = grad L, x = F^-1 g by `cg_iters` conjugate-gradient iterations on Fisher-vector
products (F v = J^T H J v: the policy net's jvp and its transpose around the mean KL's
Hessian in the net's outputs, plus `damping` * v), the full
step sqrt(2 delta / x^T F x) x, and a backtracking line search over 0.8^j of it,
j < 10, that accepts the first step whose exact mean KL is <= delta and whose exact
surrogate improves; if none does, the policy is kept (`train/step_accepted` = 0).

Advantages are GAE (Schulman et al. 2016, eq. 16) with lambda 0.97 (Spinning Up's TRPO
default; the reference range is 0.95-0.97), standardised per batch. An episode that
ends by its time limit is truncated, not terminated: its last TD error bootstraps
from V(final_obs) (`info["final_obs"]`), and only the GAE recursion is cut there.

The policy is a Gaussian with a state-independent log-std over 64-64 tanh layers; the
value function is a 64-64 tanh MLP fitted to the GAE returns with Adam 1e-3.

safe-TRPO puts the safety layer (`shrl_jax.safety.shield`) between policy and env: it samples
a ~ pi, executes a* = shield.apply(obs, constraints, a) and stores, and learns from, the
raw a (log-probs, ratios and KL on a; log pi(a*) would bias the ratios).

In the trainer (`make_train`) one trainer step is one action in each of a seed's
`num_envs` envs; the rollout lives in fixed arrays [rollout_steps, num_envs, ...] of the
scan carry, and the update runs under a `lax.cond` on the unbatched step counter once
a rollout is complete.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from envs_mjx.env import ACTION_BOUND
from envs_mjx.wrappers import wrap_for_training
from shrl_jax.loop import (
    Algorithm,
    LoopConfig,
    Trainer,
    make_loop,
    step_envs,
    step_metrics,
)

_LOG_2PI_E = math.log(2.0 * math.pi * math.e)
_LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class TRPOConfig:
    """TRPO's hyperparameters (the reference's, except where a field's doc says why)."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the policy and the value network (tanh)."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.97
    """GAE lambda (Spinning Up's TRPO default; reference range 0.95-0.97)."""
    max_kl: float = 0.01
    """Trust region: the largest mean KL(pi_old || pi_new) an accepted step may have."""
    damping: float = 0.1
    """Added to the Fisher-vector product (F + damping I) v, for a well-posed CG."""
    cg_iters: int = 10
    """Conjugate-gradient iterations for x = F^-1 g."""
    backtrack_iters: int = 10
    """Line-search candidates: coef^j times the full step, j = 0..backtrack_iters-1."""
    backtrack_coef: float = 0.8
    """Shrink factor of the backtracking line search."""
    value_lr: float = 1e-3
    """Adam learning rate of the value function."""
    value_epochs: int = 10
    """Shuffled passes over the batch per value fit (10 x 8 = the reference 80)."""
    value_minibatches: int = 8
    """Minibatches per value epoch (each epoch shuffles the batch)."""
    init_log_std: float = -0.5
    """Initial log-std of the Gaussian policy (std 0.61, as Spinning Up)."""
    rollout_steps: int = 128
    """Trainer steps per rollout; a seed's batch is rollout_steps * num_envs samples."""


def validate_config(t: TRPOConfig) -> None:
    """Raises ValueError (one line) for TRPO settings the trainer cannot run."""
    for name in (
        "cg_iters",
        "backtrack_iters",
        "value_epochs",
        "value_minibatches",
        "rollout_steps",
    ):
        if getattr(t, name) < 1:
            raise ValueError(f"trpo.{name} must be at least 1, got {getattr(t, name)}")
    if not t.hidden or any(w < 1 for w in t.hidden):
        raise ValueError(f"trpo.hidden must be positive widths, got {t.hidden}")
    for name in ("gamma", "gae_lambda"):
        if not 0.0 <= getattr(t, name) <= 1.0:
            raise ValueError(f"trpo.{name} must be in [0, 1], got {getattr(t, name)}")
    if not 0.0 < t.backtrack_coef < 1.0:
        raise ValueError(
            f"trpo.backtrack_coef must be in (0, 1), got {t.backtrack_coef}"
        )
    for name in ("max_kl", "value_lr"):
        if getattr(t, name) <= 0.0:
            raise ValueError(f"trpo.{name} must be positive, got {getattr(t, name)}")
    if t.damping < 0.0:
        raise ValueError(f"trpo.damping must be >= 0, got {t.damping}")


# --------------------------------------------------------------------------------------
# Diagonal Gaussian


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
# Networks and the update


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


@struct.dataclass
class TRPOState:
    policy: dict
    """{"mean": flax params of the mean network, "log_std": [A]}."""
    value: dict
    value_opt: optax.OptState


class TRPO:
    """TRPO for one agent: a Gaussian policy over raw (unclipped) actions, a value net.

    The env clips actions to its bounds; the policy's density is over the raw sample,
    which is what is stored and learnt from.
    """

    def __init__(self, cfg: TRPOConfig, obs_size: int, action_size: int):
        self.cfg = cfg
        self.obs_size = obs_size
        self.action_size = action_size
        self.mean_net = MLP(tuple(cfg.hidden), action_size, out_scale=0.01)
        self.value_net = MLP(tuple(cfg.hidden), 1)
        self.value_tx = optax.adam(cfg.value_lr)

    def init(self, key: jax.Array) -> TRPOState:
        k_pi, k_v = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_size))
        policy = {
            "mean": self.mean_net.init(k_pi, obs),
            "log_std": jnp.full((self.action_size,), self.cfg.init_log_std),
        }
        value = self.value_net.init(k_v, obs)
        return TRPOState(
            policy=policy, value=value, value_opt=self.value_tx.init(value)
        )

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

    def surrogate(self, policy: dict, batch: Batch) -> jax.Array:
        """L(theta) = mean(exp(log pi_theta(a|s) - log pi_old(a|s)) A) (TRPO eq. 14)."""
        ratio = jnp.exp(self.log_prob(policy, batch.obs, batch.action) - batch.logp)
        return jnp.mean(ratio * batch.advantage)

    def mean_kl(self, old: tuple[jax.Array, jax.Array], policy: dict, obs) -> jax.Array:
        """Mean over obs of KL(pi_old(.|s) || pi_theta(.|s)); old = (mean, log_std)."""
        return jnp.mean(gaussian_kl(*old, *self.dist(policy, obs)))

    def fisher_vector_product(self, policy: dict, obs: jax.Array):
        """v -> (F + damping I) v on flat parameter vectors, F = the Hessian of the mean
        KL at theta_old (= the Fisher information of the policy, TRPO paper sec. 6).

        Computed as J^T H J v (Gauss-Newton form), J the Jacobian of the policy's
        outputs (mean, log_std) [N, A] each, H the KL's Hessian in those outputs at
        pi_old: diag(exp(-2 log_std)) / N for the means, 2 / N for the log-stds, no
        cross terms. This is F exactly, not an approximation: the KL's gradient in
        the outputs is zero at pi_old, so the term with the outputs' second
        derivatives vanishes. One jvp and one transposed jvp of the network per
        product, about half the cost of differentiating the KL's gradient.
        Returns (matvec, theta_old flat, unravel)."""
        flat, unravel = ravel_pytree(policy)
        # linearize once: CG's iterations reuse the linearised network.
        (_, log_std0), jvp = jax.linearize(lambda th: self.dist(unravel(th), obs), flat)
        vjp = jax.linear_transpose(jvp, flat)
        n = obs.shape[0]
        h_mean = jax.lax.stop_gradient(jnp.exp(-2.0 * log_std0)) / n

        def matvec(v):
            d_mean, d_log_std = jvp(v)
            (fv,) = vjp((h_mean * d_mean, (2.0 / n) * d_log_std))
            return fv + self.cfg.damping * v

        return matvec, flat, unravel

    def policy_step(self, policy: dict, batch: Batch) -> tuple[dict, dict]:
        """The natural-gradient step with backtracking line search (TRPO appendix C)."""
        cfg = self.cfg
        matvec, theta0, unravel = self.fisher_vector_product(policy, batch.obs)
        old = jax.lax.stop_gradient(self.dist(policy, batch.obs))
        surr = lambda th: self.surrogate(unravel(th), batch)
        surr0, g = jax.value_and_grad(surr)(theta0)
        x = conjugate_gradient(matvec, g, cfg.cg_iters)
        xhx = jnp.vdot(x, matvec(x))
        usable = jnp.isfinite(xhx) & (xhx > 0.0) & jnp.all(jnp.isfinite(x))
        scale = jnp.sqrt(2.0 * cfg.max_kl / jnp.where(usable, xhx, 1.0))
        full_step = jnp.where(usable, scale, 0.0) * jnp.where(usable, x, 0.0)

        def candidate(carry):
            """Tries coef^j of the full step; stops at the first that is accepted."""
            j, _, _, _, _ = carry
            th = theta0 + cfg.backtrack_coef ** j.astype(jnp.float32) * full_step
            kl, gain = self.mean_kl(old, unravel(th), batch.obs), surr(th) - surr0
            ok = usable & (kl <= cfg.max_kl) & (gain > 0.0)
            ok = ok & jnp.isfinite(kl) & jnp.isfinite(gain)
            return j + 1, ok, kl, gain, th

        # A while loop, not all candidates at once: most steps are accepted at j = 0
        # (mean backtracks 0.03-0.44 in the figure-3 sweeps), and under the seed vmap
        # the loop runs only until every seed has accepted (or run out of candidates).
        zero = jnp.zeros((), jnp.float32)
        tries, accepted, kl, gain, tried = jax.lax.while_loop(
            lambda c: ~c[1] & (c[0] < cfg.backtrack_iters),
            candidate,
            (jnp.zeros((), jnp.int32), jnp.zeros((), bool), zero, zero, theta0),
        )
        j = tries - 1  # the accepted candidate, when one was
        theta = jnp.where(accepted, tried, theta0)
        new_policy = unravel(theta)
        metrics = {
            "train/kl": jnp.where(accepted, kl, zero),
            "train/step_accepted": accepted.astype(jnp.float32),
            "train/surrogate_gain": jnp.where(accepted, gain, zero),
            "train/backtracks": jnp.where(accepted, j, cfg.backtrack_iters).astype(
                jnp.float32
            ),
            "train/entropy": jnp.mean(gaussian_entropy(new_policy["log_std"])),
            "train/policy_std": jnp.mean(jnp.exp(new_policy["log_std"])),
        }
        return new_policy, metrics

    def value_step(
        self, value: dict, opt: optax.OptState, obs, ret, key
    ) -> tuple[dict, optax.OptState, jax.Array]:
        """`value_epochs` shuffled passes of `value_minibatches` Adam steps on the MSE
        between V(s) and the returns. Returns (params, opt state, mean loss)."""
        cfg = self.cfg
        n = obs.shape[0]
        mb = n // cfg.value_minibatches

        def loss_fn(params, o, r):
            return jnp.mean((self.value(params, o) - r) ** 2)

        def minibatch(carry, idx):
            params, opt = carry
            loss, grads = jax.value_and_grad(loss_fn)(params, obs[idx], ret[idx])
            updates, opt = self.value_tx.update(grads, opt, params)
            return (optax.apply_updates(params, updates), opt), loss

        def epoch(carry, _):
            params, opt, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, n)[: mb * cfg.value_minibatches]
            (params, opt), losses = jax.lax.scan(
                minibatch, (params, opt), perm.reshape(cfg.value_minibatches, mb)
            )
            return (params, opt, key), losses

        # The key rides in the carry: jax 0.10.2's key-reuse checker wrongly flags a
        # vmapped scan over an array of keys (its xs) as reusing them.
        (value, opt, _), losses = jax.lax.scan(
            epoch, (value, opt, key), None, cfg.value_epochs
        )
        return value, opt, jnp.mean(losses)

    def update(self, state: TRPOState, batch: Batch, key: jax.Array):
        """One TRPO update of one seed: policy step, then the value function."""
        policy, metrics = self.policy_step(state.policy, batch)
        value, value_opt, v_loss = self.value_step(
            state.value, state.value_opt, batch.obs, batch.ret, key
        )
        # A non-finite batch (it cannot raise in jitted code) must not poison the value
        # net for the rest of the run: keep the old one and count it.
        finite = jnp.all(
            jnp.array([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(value)])
        ) & jnp.isfinite(v_loss)
        keep = lambda new, old: jnp.where(finite, new, old)
        value = jax.tree.map(keep, value, state.value)
        value_opt = jax.tree.map(keep, value_opt, state.value_opt)
        metrics["loss/value"] = jnp.where(finite, v_loss, 0.0)
        metrics["train/value_rejected"] = 1.0 - finite.astype(jnp.float32)
        return TRPOState(policy=policy, value=value, value_opt=value_opt), metrics


def make_batch(algo: TRPO, value_params: dict, rollout: Rollout) -> tuple[Batch, dict]:
    """GAE over a complete [T, E] rollout of one seed, flattened to a Batch."""
    cfg = algo.cfg
    values = algo.value(value_params, rollout.obs)
    next_values = algo.value(value_params, rollout.final_obs)
    terminals = rollout.done * (1.0 - rollout.truncation)
    adv = gae(
        rollout.reward,
        values,
        next_values,
        terminals,
        rollout.done,
        cfg.gamma,
        cfg.gae_lambda,
    )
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


@struct.dataclass
class SeedState:
    """Everything one TRPO seed carries from step to step."""

    env: Any
    """The batched env state (brax State over num_envs envs)."""
    agent: TRPOState
    rollout: Rollout
    key: jax.Array


def validate(loop: LoopConfig, t: TRPOConfig) -> None:
    """Raises ValueError (one line) for a run config TRPO cannot run."""
    validate_config(t)
    if loop.iterations < t.rollout_steps:
        raise ValueError(
            f"steps ({loop.steps}) must hold at least one rollout of num_envs * "
            f"trpo.rollout_steps = {loop.num_envs * t.rollout_steps} env steps"
        )
    if loop.num_envs * t.rollout_steps < t.value_minibatches:
        raise ValueError(
            f"a rollout of {loop.num_envs * t.rollout_steps} transitions cannot be "
            f"split into trpo.value_minibatches = {t.value_minibatches} minibatches"
        )


_UPDATE_METRICS = (
    "loss/value",
    "train/kl",
    "train/step_accepted",
    "train/surrogate_gain",
    "train/backtracks",
    "train/entropy",
    "train/policy_std",
    "train/value_mean",
    "train/adv_std",
    "train/value_rejected",
    "train/updates",
)


def make_train(loop: LoopConfig, cfg: TRPOConfig, env, shield) -> Trainer:
    """TRPO (and safe-TRPO with an enabled shield) as a `shrl_jax.loop.Trainer`.

    A trainer step samples a ~ pi in each of a seed's num_envs envs, executes
    shield.apply(obs, constraints, clip(a)) (the plain clip(a) with a disabled shield),
    and writes (obs, a, log pi(a), r, done, truncation, final_obs) into row
    t % rollout_steps of the seed's rollout arrays; on the last row the TRPO update
    runs (a `cond` on the unbatched t, so other steps skip it). Steps after the last
    complete rollout of the run are collected but never learnt from.
    """
    validate(loop, cfg)
    venv = wrap_for_training(env)
    algo = TRPO(cfg, env.observation_size, env.action_size)
    n_envs, n_roll = loop.num_envs, cfg.rollout_steps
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
        )
        return SeedState(
            env=venv.reset(jax.random.split(k_env, n_envs)),
            agent=algo.init(k_agent),
            rollout=rollout,
            key=k_loop,
        )

    def learn(agent: TRPOState, rollout: Rollout, key: jax.Array):
        batch, batch_m = make_batch(algo, agent.value, rollout)
        agent, m = algo.update(agent, batch, key)
        return agent, {**m, **batch_m, "train/updates": jnp.ones((), jnp.float32)}

    def real_step(s: SeedState, t: jax.Array) -> tuple[SeedState, dict]:
        n_seeds = s.key.shape[0]
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(s.key)
        key, k_act, k_learn = keys[:, 0], keys[:, 1], keys[:, 2]
        obs = s.env.obs  # [seed, env, obs]
        # ACT: a ~ pi(.|s), the raw sample; its log-prob is what the ratios use.
        action, logp = jax.vmap(algo.sample)(s.agent.policy, obs, k_act)
        # SAFETY LAYER (safe_trpo): execute a* = shield(clip(a)). Clipping first (the
        # env clips anyway) makes the correction the shield's change, not the clip's.
        executed, _, safety_m = shield.apply(
            obs, s.env.info["constraints"], jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)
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
        )
        pos = t % n_roll
        rollout = jax.tree.map(
            lambda buf, x: buf.at[:, pos].set(x.astype(buf.dtype)), s.rollout, row
        )
        # UPDATE once the rollout is complete.
        zero_m = {k: jnp.zeros((n_seeds,), jnp.float32) for k in _UPDATE_METRICS}
        agent, learn_m = jax.lax.cond(
            pos == n_roll - 1,
            lambda a, r, k: jax.vmap(learn)(a, r, k),
            lambda a, r, k: (a, zero_m),
            s.agent,
            rollout,
            k_learn,
        )
        metrics = step_metrics(nxt, safety_m, learn_m)
        return SeedState(env=nxt, agent=agent, rollout=rollout, key=key), metrics

    return make_loop(loop, algo, init, real_step, loop.iterations)


ALGORITHM = Algorithm("trpo", make_train, validate)
