"""The Gaussian actor-critic every on-policy algorithm builds on: its settings
(`OnPolicyConfig`), the tanh networks, the policy's density over raw (unclipped) samples,
the value fit, the rollout arrays, and the batch GAE makes of a complete rollout."""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from shrl_jax.algos.estimators import all_finite, gae, gaussian_log_prob, minibatch_epochs
from shrl_jax.loop import Policy, stateless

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


def annealed_log_std(cfg: OnPolicyConfig, rollout: jax.Array, rollouts: int) -> jax.Array:
    """log of the "anneal" schedule's std for rollout k of K (0-based; k = K, the steps
    after the last complete rollout, gets final_std): the line from exp(init_log_std)
    at k = 0 to final_std at k = K."""
    frac = 1.0 - rollout.astype(jnp.float32) / rollouts
    std0 = math.exp(cfg.init_log_std)
    return jnp.log(cfg.final_std + (std0 - cfg.final_std) * frac)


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


def advantages(ac: GaussianActorCritic, value_params: dict, rollout: Rollout, rewards):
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
    adv, values = advantages(ac, value_params, rollout, rollout.reward)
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
