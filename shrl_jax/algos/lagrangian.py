"""Lagrangian TRPO and PPO (Ray et al. 2019's TRPO-/PPO-Lagrangian): the constrained
problem max J_r s.t. J_c <= d solved by gradient descent-ascent on its Lagrangian.

Each update of a seed:

1. J_c, the expected summed 0/1 cost of an episode, is estimated from the rollout
   (`on_policy.episode_cost`), and the multiplier takes one Adam step of ascent on
   lambda (J_c - d), clipped at 0: it grows while the policy is over the limit and
   shrinks back to 0 below it.
2. The policy takes its base algorithm's step (TRPO's natural-gradient step, PPO's
   clipped epochs) on the penalised advantage (A_r - lambda A_c) / (1 + lambda), with
   A_r and A_c the standardised reward and cost advantages (GAE; the cost critic is
   fitted like the value function).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from shrl_jax.algos import ppo, trpo
from shrl_jax.algos.on_policy import (
    CostConfig,
    Rollout,
    cost_targets,
    episode_cost,
    make_batch,
    make_on_policy_train,
    mean_policy,
    validate_cost,
)
from shrl_jax.loop import Algorithm, LoopConfig, Trainer


@dataclasses.dataclass(frozen=True)
class LagrangeConfig(CostConfig):
    """The multiplier of the Lagrangian methods."""

    lagrange_lr: float = 0.035
    """Adam learning rate of the multiplier (OmniSafe's)."""
    lagrange_init: float = 0.0
    """The multiplier at the start of training (>= 0)."""


@dataclasses.dataclass(frozen=True)
class TRPOLagConfig(trpo.TRPOConfig, LagrangeConfig):
    """TRPO-Lagrangian: TRPO's settings and the multiplier's."""


@dataclasses.dataclass(frozen=True)
class PPOLagConfig(ppo.PPOConfig, LagrangeConfig):
    """PPO-Lagrangian: PPO's settings and the multiplier's."""


def validate_lagrange(c: LagrangeConfig, prefix: str) -> None:
    validate_cost(c, prefix)
    if c.lagrange_lr <= 0.0:
        raise ValueError(f"{prefix}.lagrange_lr must be positive, got {c.lagrange_lr}")
    if c.lagrange_init < 0.0:
        raise ValueError(f"{prefix}.lagrange_init must be >= 0, got {c.lagrange_init}")


def multiplier_step(
    lam: jax.Array, opt: optax.OptState, tx, excess: jax.Array
) -> tuple[jax.Array, optax.OptState]:
    """One step of ascent on lam * excess (excess = J_c - d), clipped at lam >= 0."""
    updates, opt = tx.update(-excess, opt, lam)
    return jnp.maximum(optax.apply_updates(lam, updates), 0.0), opt


def penalised_advantage(adv_r: jax.Array, adv_c: jax.Array, lam: jax.Array) -> jax.Array:
    """(A_r - lam A_c) / (1 + lam): the Lagrangian's advantage, kept on A_r's scale."""
    return (adv_r - lam * adv_c) / (1.0 + lam)


@struct.dataclass
class LagrangeState:
    base: Any
    """The base algorithm's state (TRPOState, PPOState)."""
    cost_value: dict
    cost_value_opt: optax.OptState
    lagrange: jax.Array
    """[] the multiplier, >= 0."""
    lagrange_opt: optax.OptState


def _make_train(base_cls, validate_base, update_metrics, name: str):
    """make_train and validate of the Lagrangian variant of `base_cls` (TRPO, PPO),
    whose settings `validate_base(loop, cfg, prefix)` checks."""

    def make_train(loop: LoopConfig, cfg, env, shield) -> Trainer:
        validate(loop, cfg)
        algo = base_cls(cfg, env.observation_size, env.action_size)
        lagrange_tx = optax.adam(cfg.lagrange_lr)
        episode_length = env.episode_length

        def init(key: jax.Array) -> LagrangeState:
            k_base, k_cost = jax.random.split(key)
            _, cost_value = algo.init_nets(k_cost)
            lam = jnp.asarray(cfg.lagrange_init, jnp.float32)
            return LagrangeState(
                base=algo.init(k_base),
                cost_value=cost_value,
                cost_value_opt=algo.value_tx.init(cost_value),
                lagrange=lam,
                lagrange_opt=lagrange_tx.init(lam),
            )

        def learn(agent: LagrangeState, rollout: Rollout, key: jax.Array):
            k_base, k_cost = jax.random.split(key)
            batch, batch_m = make_batch(algo, agent.base.value, rollout)
            adv_c, ret_c = cost_targets(algo, agent.cost_value, rollout)
            j_c = episode_cost(rollout, episode_length)
            lam, lam_opt = multiplier_step(
                agent.lagrange, agent.lagrange_opt, lagrange_tx, j_c - cfg.cost_limit
            )
            # Standardised like A_r, so lambda weighs the two on one scale (OmniSafe's
            # default): a cost that nearly every step pays still gives a direction.
            adv_c = adv_c / (jnp.std(adv_c) + 1e-8)
            batch = batch._replace(
                advantage=penalised_advantage(batch.advantage, adv_c, lam)
            )
            base, m = algo.update(agent.base, batch, k_base)
            cost_value, cost_opt, cost_m = algo.fit_value(
                agent.cost_value, agent.cost_value_opt, batch.obs, ret_c, k_cost,
                name="cost_value",
            )
            new = LagrangeState(
                base=base,
                cost_value=cost_value,
                cost_value_opt=cost_opt,
                lagrange=lam,
                lagrange_opt=lam_opt,
            )
            return new, {
                **m,
                **batch_m,
                **cost_m,
                "train/lagrange": lam,
                "train/episode_cost": j_c,
                "train/updates": jnp.ones((), jnp.float32),
            }

        metrics = (*update_metrics, "loss/cost_value", "train/cost_value_rejected",
                   "train/lagrange", "train/episode_cost")
        return make_on_policy_train(
            loop, env, shield, algo, init, lambda a: a.base.policy,
            lambda a, p: a.replace(base=a.base.replace(policy=p)), learn, metrics
        )

    def validate(loop: LoopConfig, cfg) -> None:
        """Raises ValueError (one line) for a run config the variant cannot run."""
        validate_base(loop, cfg, name)
        validate_lagrange(cfg, name)

    return make_train, validate


_trpo_lag_train, _trpo_lag_validate = _make_train(
    trpo.TRPO, trpo.validate, trpo.UPDATE_METRICS, "trpo_lag"
)
_ppo_lag_train, _ppo_lag_validate = _make_train(
    ppo.PPO, ppo.validate, ppo.UPDATE_METRICS, "ppo_lag"
)

TRPO_LAG = Algorithm(
    "trpo_lag",
    TRPOLagConfig,
    _trpo_lag_train,
    _trpo_lag_validate,
    periods=lambda c: (c.rollout_steps,),
    policy=lambda algo, s: mean_policy(algo, s.agent.base.policy),
)
PPO_LAG = Algorithm(
    "ppo_lag",
    PPOLagConfig,
    _ppo_lag_train,
    _ppo_lag_validate,
    periods=lambda c: (c.rollout_steps,),
    policy=lambda algo, s: mean_policy(algo, s.agent.base.policy),
)
