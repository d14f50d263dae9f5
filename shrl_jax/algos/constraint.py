"""The cost side every constrained on-policy method shares: the limit, the episode cost
J_c, a cost critic and its advantages (`CostCritic`: CPO and the Lagrangian methods), and
the Lagrange multiplier (`LagrangeConfig`, `multiplier_step`, `penalised_advantage`: the
Lagrangian methods)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax

from shrl_jax.algos.actor_critic import GaussianActorCritic, Rollout, advantages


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
    adv, values = advantages(ac, cost_value_params, rollout, rollout.cost)
    flat = lambda x: x.reshape(-1)
    return flat(adv) - jnp.mean(adv), flat(adv + values)


COST_METRICS = ("loss/cost_value", "train/cost_value_rejected", "train/episode_cost")
"""The metrics `CostCritic` adds to an update's."""


class CostCritic:
    """A cost critic beside the actor-critic's value net (same architecture, optimiser
    and fit), with the episode cost J_c of a rollout. Its state is the pair (params,
    optimiser state), held by the algorithm's state as `cost_value`, `cost_value_opt`."""

    def __init__(self, ac: GaussianActorCritic, episode_length: int):
        self.ac = ac
        self.episode_length = episode_length

    def init(self, key: jax.Array) -> tuple[dict, optax.OptState]:
        _, params = self.ac.init_nets(key)
        return params, self.ac.value_tx.init(params)

    def targets(self, params: dict, rollout: Rollout):
        """(A_c [N] centred, the cost critic's targets [N], J_c []) of a rollout."""
        adv_c, ret_c = cost_targets(self.ac, params, rollout)
        return adv_c, ret_c, episode_cost(rollout, self.episode_length)

    def fit(self, params: dict, opt: optax.OptState, obs, ret_c, key):
        """The value fit on the cost targets (a non-finite result keeps the old net).
        Returns (params, opt state, metrics `loss/cost_value`,
        `train/cost_value_rejected`)."""
        return self.ac.fit_value(params, opt, obs, ret_c, key, name="cost_value")


@dataclasses.dataclass(frozen=True)
class LagrangeConfig(CostConfig):
    """The multiplier of the Lagrangian methods."""

    lagrange_lr: float = 0.035
    """Adam learning rate of the multiplier (OmniSafe's)."""
    lagrange_init: float = 0.0
    """The multiplier at the start of training (>= 0)."""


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
