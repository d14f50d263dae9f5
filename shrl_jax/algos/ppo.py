"""PPO (Schulman et al. 2017) and safe-PPO as pure JAX, inside the scan trainer.

One update takes `policy_epochs` shuffled passes of `policy_minibatches` Adam steps on
the clipped surrogate (PPO paper, eq. 7)::

    L(theta) = E[ min(r A, clip(r, 1 - eps, 1 + eps) A) ],   r = pi_theta(a|s) / pi_old(a|s)

with the global gradient norm clipped to `max_grad_norm`, then fits the value function as
TRPO does. GAE, the Gaussian policy and the value fit are `actor_critic`'s.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from shrl_jax.algos.actor_critic import (
    Batch,
    GaussianActorCritic,
    OnPolicyConfig,
    validate_on_policy,
)
from shrl_jax.algos.estimators import (
    all_finite,
    gaussian_entropy,
    gaussian_kl,
    minibatch_epochs,
)
from shrl_jax.algos.on_policy import (
    HoldsPolicy,
    Learner,
    on_policy_algorithm,
    plain_learner,
    validate_loop,
)
from shrl_jax.loop import LoopConfig


@dataclasses.dataclass(frozen=True)
class PPOConfig(OnPolicyConfig):
    """PPO's hyperparameters (the PPO paper's MuJoCo settings where it gives them)."""

    clip: float = 0.2
    """The ratio clip epsilon."""
    policy_lr: float = 3e-4
    """Adam learning rate of the policy (mean network and log-std)."""
    policy_epochs: int = 10
    """Shuffled passes over the batch per policy update."""
    policy_minibatches: int = 32
    """Minibatches per policy epoch (2,048 samples: 64 each)."""
    max_grad_norm: float = 0.5
    """Global norm the policy gradient is clipped to."""


def validate_config(p: PPOConfig, prefix: str = "ppo") -> None:
    """Raises ValueError (one line) for PPO settings the trainer cannot run."""
    validate_on_policy(p, prefix)
    for name in ("policy_epochs", "policy_minibatches"):
        if getattr(p, name) < 1:
            raise ValueError(f"{prefix}.{name} must be at least 1, got {getattr(p, name)}")
    for name in ("clip", "policy_lr", "max_grad_norm"):
        if getattr(p, name) <= 0.0:
            raise ValueError(f"{prefix}.{name} must be positive, got {getattr(p, name)}")


def validate_loop_ppo(loop: LoopConfig, p: PPOConfig, prefix: str) -> None:
    """The rollout must hold the policy's minibatches too."""
    validate_loop(loop, p, prefix)
    if loop.num_envs * p.rollout_steps < p.policy_minibatches:
        raise ValueError(
            f"a rollout of {loop.num_envs * p.rollout_steps} transitions cannot be "
            f"split into {prefix}.policy_minibatches = {p.policy_minibatches} minibatches"
        )


def clipped_surrogate(logp_new, logp_old, advantage, clip: float) -> jax.Array:
    """mean(min(r A, clip(r, 1 - clip, 1 + clip) A)), r = exp(logp_new - logp_old)."""
    ratio = jnp.exp(logp_new - logp_old)
    clipped = jnp.clip(ratio, 1.0 - clip, 1.0 + clip)
    return jnp.mean(jnp.minimum(ratio * advantage, clipped * advantage))


@struct.dataclass
class PPOState(HoldsPolicy):
    policy: dict
    """{"mean": flax params of the mean network, "log_std": [A]}."""
    policy_opt: optax.OptState
    value: dict
    value_opt: optax.OptState


class PPO(GaussianActorCritic):
    """PPO for one agent: the actor-critic of `on_policy` and the clipped update."""

    cfg: PPOConfig

    def __init__(self, cfg: PPOConfig, obs_size: int, action_size: int):
        super().__init__(cfg, obs_size, action_size)
        self.policy_tx = optax.chain(
            optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.policy_lr)
        )

    def init(self, key: jax.Array) -> PPOState:
        policy, value = self.init_nets(key)
        return PPOState(
            policy=policy,
            policy_opt=self.policy_tx.init(policy),
            value=value,
            value_opt=self.value_tx.init(value),
        )

    def policy_step(self, policy: dict, opt: optax.OptState, batch: Batch, key):
        """`policy_epochs` shuffled passes of Adam steps on the negated clipped surrogate.
        Returns (policy, opt state, metrics)."""
        cfg = self.cfg

        def loss_fn(params, b: Batch):
            logp = self.log_prob(params, b.obs, b.action)
            return -clipped_surrogate(logp, b.logp, b.advantage, cfg.clip)

        old = jax.lax.stop_gradient(self.dist(policy, batch.obs))
        new, new_opt, losses = minibatch_epochs(
            loss_fn, self.policy_tx, policy, opt, batch, key,
            cfg.policy_epochs, cfg.policy_minibatches,
        )
        ratio = jnp.exp(self.log_prob(new, batch.obs, batch.action) - batch.logp)
        finite = all_finite(new)
        keep = lambda a, b: jnp.where(finite, a, b)
        new = jax.tree.map(keep, new, policy)
        new_opt = jax.tree.map(keep, new_opt, opt)
        metrics = {
            "loss/policy": jnp.where(finite, jnp.mean(losses), 0.0),
            "train/kl": jnp.where(
                finite, jnp.mean(gaussian_kl(*old, *self.dist(new, batch.obs))), 0.0
            ),
            "train/clip_fraction": jnp.mean(
                (jnp.abs(ratio - 1.0) > cfg.clip).astype(jnp.float32)
            ),
            "train/policy_rejected": 1.0 - finite.astype(jnp.float32),
            "train/entropy": jnp.mean(gaussian_entropy(new["log_std"])),
            "train/policy_std": jnp.mean(jnp.exp(new["log_std"])),
        }
        return new, new_opt, metrics

    def update(self, state: PPOState, batch: Batch, key: jax.Array):
        """One PPO update of one seed: the clipped policy epochs, then the value fit."""
        k_pi, k_v = jax.random.split(key)
        policy, policy_opt, metrics = self.policy_step(
            state.policy, state.policy_opt, batch, k_pi
        )
        value, value_opt, value_m = self.fit_value(
            state.value, state.value_opt, batch.obs, batch.ret, k_v
        )
        metrics.update(value_m)
        new = PPOState(
            policy=policy, policy_opt=policy_opt, value=value, value_opt=value_opt
        )
        return new, metrics


UPDATE_METRICS = (
    "loss/policy",
    "loss/value",
    "train/kl",
    "train/clip_fraction",
    "train/policy_rejected",
    "train/entropy",
    "train/policy_std",
    "train/value_mean",
    "train/adv_std",
    "train/value_rejected",
)


def validate(loop: LoopConfig, p: PPOConfig, prefix: str = "ppo") -> None:
    """Raises ValueError (one line, keys as `prefix.field`) for a run config PPO
    cannot run."""
    validate_config(p, prefix)
    validate_loop_ppo(loop, p, prefix)


def build(cfg: PPOConfig, env) -> Learner:
    """PPO's learner on `env` (safe-PPO: the same, behind an enabled shield)."""
    return plain_learner(PPO(cfg, env.observation_size, env.action_size), UPDATE_METRICS)


ALGORITHM = on_policy_algorithm("ppo", PPOConfig, validate, build)
