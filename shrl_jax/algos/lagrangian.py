"""Lagrangian TRPO and PPO (Ray et al. 2019's TRPO-/PPO-Lagrangian): the constrained
problem max J_r s.t. J_c <= d solved by gradient descent-ascent on its Lagrangian.

Each update of a seed:

1. J_c, the expected summed 0/1 cost of an episode, is estimated from the rollout
   (`constraint.episode_cost`), and the multiplier takes one step (`constraint.Multiplier`:
   by default one Adam step of ascent on lambda (J_c - d), clipped at 0, which grows
   while the policy is over the limit and shrinks back to 0 below it; or a PID
   controller on J_c - d).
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
from shrl_jax.algos.actor_critic import Rollout, make_batch
from shrl_jax.algos.constraint import (
    COST_METRICS,
    CostCritic,
    LagrangeConfig,
    Multiplier,
    penalised_advantage,
    validate_lagrange,
)
from shrl_jax.algos.on_policy import Learner, on_policy_algorithm
from shrl_jax.loop import LoopConfig


@dataclasses.dataclass(frozen=True)
class TRPOLagConfig(trpo.TRPOConfig, LagrangeConfig):
    """TRPO-Lagrangian: TRPO's settings and the multiplier's."""


@dataclasses.dataclass(frozen=True)
class PPOLagConfig(ppo.PPOConfig, LagrangeConfig):
    """PPO-Lagrangian: PPO's settings and the multiplier's."""


@struct.dataclass
class LagrangeState:
    base: Any
    """The base algorithm's state (TRPOState, PPOState)."""
    cost_value: dict
    cost_value_opt: optax.OptState
    lagrange: jax.Array
    """[] the multiplier, >= 0."""
    lagrange_opt: Any
    """The multiplier's state (`constraint.Multiplier`: Adam's, or the PID's memory)."""

    @property
    def policy(self) -> dict:
        return self.base.policy

    def with_policy(self, policy: dict) -> LagrangeState:
        return self.replace(base=self.base.with_policy(policy))


def lagrangian_learner(algo, cfg: LagrangeConfig, episode_length: int,
                       base_metrics: tuple[str, ...]) -> Learner:
    """The learner of the Lagrangian variant of `algo` (a TRPO or PPO whose
    `update(state, batch, key)` is one update reporting `base_metrics`)."""
    critic = CostCritic(algo, episode_length)
    multiplier = Multiplier(cfg)

    def init(key: jax.Array) -> LagrangeState:
        k_base, k_cost = jax.random.split(key)
        cost_value, cost_value_opt = critic.init(k_cost)
        lam, lam_state = multiplier.init()
        return LagrangeState(
            base=algo.init(k_base),
            cost_value=cost_value,
            cost_value_opt=cost_value_opt,
            lagrange=lam,
            lagrange_opt=lam_state,
        )

    def learn(agent: LagrangeState, rollout: Rollout, key: jax.Array):
        k_base, k_cost = jax.random.split(key)
        batch, batch_m = make_batch(algo, agent.base.value, rollout)
        adv_c, ret_c, j_c = critic.targets(agent.cost_value, rollout)
        lam, lam_opt = multiplier.step(agent.lagrange, agent.lagrange_opt, j_c)
        # Standardised like A_r, so lambda weighs the two on one scale (OmniSafe's
        # default): a cost that nearly every step pays still gives a direction.
        adv_c = adv_c / (jnp.std(adv_c) + 1e-8)
        batch = batch._replace(advantage=penalised_advantage(batch.advantage, adv_c, lam))
        base, m = algo.update(agent.base, batch, k_base)
        cost_value, cost_opt, cost_m = critic.fit(
            agent.cost_value, agent.cost_value_opt, batch.obs, ret_c, k_cost
        )
        new = LagrangeState(
            base=base,
            cost_value=cost_value,
            cost_value_opt=cost_opt,
            lagrange=lam,
            lagrange_opt=lam_opt,
        )
        return new, {**m, **batch_m, **cost_m, "train/lagrange": lam,
                     "train/episode_cost": j_c}

    return Learner(algo, init, learn, (*base_metrics, *COST_METRICS, "train/lagrange"))


def _variant(name: str, config: type, base):
    """The Lagrangian variant of the base algorithm module `base` (trpo, ppo)."""
    algo_cls = base.TRPO if base is trpo else base.PPO

    def validate(loop: LoopConfig, cfg) -> None:
        """Raises ValueError (one line) for a run config the variant cannot run."""
        base.validate(loop, cfg, name)
        validate_lagrange(cfg, name)

    def build(cfg, env) -> Learner:
        algo = algo_cls(cfg, env.observation_size, env.action_size)
        return lagrangian_learner(algo, cfg, env.episode_length, base.UPDATE_METRICS)

    return on_policy_algorithm(name, config, validate, build)


TRPO_LAG = _variant("trpo_lag", TRPOLagConfig, trpo)
PPO_LAG = _variant("ppo_lag", PPOLagConfig, ppo)
