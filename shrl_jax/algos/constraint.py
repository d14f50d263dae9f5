"""The cost side every constrained on-policy method shares: the limit, the episode cost
J_c, a cost critic and its advantages (`CostCritic`: CPO and the Lagrangian methods), and
the Lagrange multiplier (`LagrangeConfig`, `Multiplier`, `penalised_advantage`: the
Lagrangian methods)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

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


MULTIPLIERS = ("gradient", "pid")


@dataclasses.dataclass(frozen=True)
class LagrangeConfig(CostConfig):
    """The multiplier of the Lagrangian methods."""

    lagrange_lr: float = 0.035
    """Adam learning rate of the multiplier (OmniSafe's; multiplier=gradient)."""
    lagrange_init: float = 0.0
    """The multiplier at the start of training (>= 0; multiplier=gradient)."""
    multiplier: str = "gradient"
    """How the multiplier follows the episode cost J_c (MULTIPLIERS): gradient (Adam
    ascent on lam (J_c - d), clipped at 0) or pid (Stooke, Achiam and Abbeel 2020's PID
    controller on J_c - d, which damps the gradient multiplier's overshoot)."""
    pid_kp: float = 0.05
    """multiplier=pid: gain K_P on J_c - d (FSRL's TRPO-Lagrangian default)."""
    pid_ki: float = 0.0005
    """multiplier=pid: gain K_I on the integral of J_c - d (kept >= 0)."""
    pid_kd: float = 0.1
    """multiplier=pid: gain K_D on the rise of J_c since the previous update."""


def validate_lagrange(c: LagrangeConfig, prefix: str) -> None:
    validate_cost(c, prefix)
    if c.lagrange_lr <= 0.0:
        raise ValueError(f"{prefix}.lagrange_lr must be positive, got {c.lagrange_lr}")
    if c.lagrange_init < 0.0:
        raise ValueError(f"{prefix}.lagrange_init must be >= 0, got {c.lagrange_init}")
    if c.multiplier not in MULTIPLIERS:
        raise ValueError(f"unknown {prefix}.multiplier {c.multiplier!r}; valid: "
                         f"{', '.join(MULTIPLIERS)}")
    for name in ("pid_kp", "pid_ki", "pid_kd"):
        if not getattr(c, name) >= 0.0:
            raise ValueError(f"{prefix}.{name} must be >= 0, got {getattr(c, name)}")


def multiplier_step(
    lam: jax.Array, opt: optax.OptState, tx, excess: jax.Array
) -> tuple[jax.Array, optax.OptState]:
    """One step of ascent on lam * excess (excess = J_c - d), clipped at lam >= 0."""
    updates, opt = tx.update(-excess, opt, lam)
    return jnp.maximum(optax.apply_updates(lam, updates), 0.0), opt


@struct.dataclass
class PIDState:
    """The PID multiplier's memory: the integral of J_c - d (>= 0), the previous J_c, and
    whether there was one (the first update has no derivative term)."""

    integral: jax.Array
    previous_cost: jax.Array
    started: jax.Array


class Multiplier:
    """The Lagrange multiplier lam >= 0 of max J_r s.t. J_c <= d, one update per rollout:
    `init()` -> (lam, its state), `step(lam, state, j_c)` -> (lam, state). Every
    Lagrangian method holds one.

    gradient: one Adam step of ascent on lam (J_c - d), clipped at 0 (its state Adam's).
    pid: Stooke, Achiam and Abbeel (2020), algorithm 2: with e = J_c - d,
    I <- max(0, I + e), lam = max(0, K_P e + K_I I + K_D max(0, J_c - J_c,prev)) (no
    derivative at the first update); the integral alone is the gradient method without
    Adam, the proportional and derivative terms act before the cost has overshot for
    long."""

    def __init__(self, cfg: LagrangeConfig):
        self.cfg = cfg
        self.tx = optax.adam(cfg.lagrange_lr)

    def init(self):
        lam = jnp.asarray(self.cfg.lagrange_init, jnp.float32)
        if self.cfg.multiplier == "pid":
            zero = jnp.zeros((), jnp.float32)
            return zero, PIDState(integral=zero, previous_cost=zero, started=zero)
        return lam, self.tx.init(lam)

    def step(self, lam: jax.Array, state, j_c: jax.Array):
        c = self.cfg
        excess = j_c - c.cost_limit
        if c.multiplier == "gradient":
            return multiplier_step(lam, state, self.tx, excess)
        integral = jnp.maximum(state.integral + excess, 0.0)
        rise = state.started * jnp.maximum(j_c - state.previous_cost, 0.0)
        lam = jnp.maximum(c.pid_kp * excess + c.pid_ki * integral + c.pid_kd * rise, 0.0)
        return lam, PIDState(integral=integral, previous_cost=jnp.asarray(j_c, jnp.float32),
                             started=jnp.ones((), jnp.float32))


def penalised_advantage(adv_r: jax.Array, adv_c: jax.Array, lam: jax.Array) -> jax.Array:
    """(A_r - lam A_c) / (1 + lam): the Lagrangian's advantage, kept on A_r's scale."""
    return (adv_r - lam * adv_c) / (1.0 + lam)
