"""CPO (Achiam et al. 2017) as pure JAX, inside the scan trainer.

Each update solves TRPO's trust-region problem with the cost constraint linearised
(CPO paper, eq. 10)::

    max_x  g^T x   s.t.  0.5 x^T H x <= delta,   c + b^T x <= 0

g and b the gradients of the reward and cost surrogates, H the Fisher matrix (CG on
TRPO's Fisher-vector product for H^-1 g and H^-1 b), c = J_c - d in cost per step
(the rollout's 0/1 cost rate minus cost_limit / episode_length). Its dual has a closed
form (`cpo_dual`, the paper's appendix 10.2); where the linearised problem is
infeasible, the recovery step -sqrt(2 delta / b^T H^-1 b) H^-1 b only decreases the
cost. A backtracking line search accepts the first candidate with KL <= delta, a cost
surrogate increase <= max(-c, 0) and, where the policy is feasible (c < 0), a reward
surrogate gain.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from shrl_jax.algos import trpo
from shrl_jax.algos.actor_critic import Batch, Rollout, make_batch
from shrl_jax.algos.constraint import COST_METRICS, CostConfig, CostCritic, validate_cost
from shrl_jax.algos.estimators import conjugate_gradient
from shrl_jax.algos.on_policy import HoldsPolicy, Learner, on_policy_algorithm
from shrl_jax.loop import LoopConfig

EPS = 1e-8

RECOVERY, FEASIBLE_ACTIVE, UNCONSTRAINED = 0, 1, 2
"""`cpo_dual`'s cases: the recovery step (no x satisfies both constraints), a step
on which the cost constraint may be active, and the plain TRPO step (the trust region
lies inside the cost constraint, or b vanishes and the policy is feasible)."""


@dataclasses.dataclass(frozen=True)
class CPOConfig(trpo.TRPOConfig, CostConfig):
    """CPO's settings: TRPO's (trust region, CG, line search, GAE, value fit) and the
    cost limit."""

    max_kl: float = 0.001
    """The trust region, a tenth of TRPO's: the top of the safety benchmark's CPO grid
    (1e-4 to 1e-3). With TRPO's 0.01, a step moves the cost rate further than its
    linearisation predicts and the episode cost settles above the limit (docs/results.md,
    "Safe-RL baselines")."""


def cpo_dual(q, r, s, c, delta):
    """(lam, nu, case) of CPO's dual (paper, appendix 10.2) for q = g^T H^-1 g,
    r = g^T H^-1 b, s = b^T H^-1 b, c = J_c - d and trust region delta: the optimum
    x* = (H^-1 g - nu H^-1 b) / lam, or for the recovery case x* = -nu H^-1 b."""
    # The dual is written for the minimisation of the loss -g^T x: its r is -g^T H^-1 b.
    r = -r
    s_safe = jnp.maximum(s, EPS)
    a = q - r**2 / s_safe
    bb = 2.0 * delta - c**2 / s_safe
    b_vanishes = s <= EPS
    case = jnp.where(
        (b_vanishes & (c < 0)) | ((c < 0) & (bb < 0)),
        UNCONSTRAINED,
        jnp.where(bb >= 0, FEASIBLE_ACTIVE, RECOVERY),
    )
    lam_trpo = jnp.sqrt(q / (2.0 * delta))
    # Case FEASIBLE_ACTIVE: the best of the two branches of the dual, each maximised
    # over its interval of lam (split at r / c).
    rc = r / jnp.where(c == 0, EPS, c)
    lo_a, hi_a = jnp.where(c < 0, 0.0, rc), jnp.where(c < 0, rc, jnp.inf)
    lo_b, hi_b = jnp.where(c < 0, rc, 0.0), jnp.where(c < 0, jnp.inf, rc)
    # max(lo, min(hi, x)): an empty interval (lo > hi) projects to its lower end
    proj = lambda x, lo, hi: jnp.maximum(lo, jnp.minimum(hi, x))
    lam_a = proj(jnp.sqrt(jnp.maximum(a, 0.0) / jnp.maximum(bb, EPS)), lo_a, hi_a)
    lam_b = proj(lam_trpo, lo_b, hi_b)
    f_a = -0.5 * (a / (lam_a + EPS) + bb * lam_a) - r * c / s_safe
    f_b = -0.5 * (q / (lam_b + EPS) + 2.0 * delta * lam_b)
    lam_active = jnp.where(f_a >= f_b, lam_a, lam_b)
    nu_active = jnp.maximum(lam_active * c - r, 0.0) / s_safe
    lam = jnp.where(case == UNCONSTRAINED, lam_trpo, lam_active)
    nu = jnp.where(case == UNCONSTRAINED, 0.0, nu_active)
    nu = jnp.where(case == RECOVERY, jnp.sqrt(2.0 * delta / s_safe), nu)
    lam = jnp.where(case == RECOVERY, 0.0, lam)
    return lam, nu, case


def cpo_direction(v, w, lam, nu, case):
    """The step x* of `cpo_dual`'s solution, v = H^-1 g, w = H^-1 b."""
    return jnp.where(case == RECOVERY, -nu * w, (v - nu * w) / (lam + EPS))


@struct.dataclass
class CPOState(HoldsPolicy):
    policy: dict
    value: dict
    value_opt: optax.OptState
    cost_value: dict
    cost_value_opt: optax.OptState


class CPO(trpo.TRPO):
    """CPO for one agent: TRPO's actor-critic and Fisher product, CPO's step."""

    cfg: CPOConfig

    def __init__(self, cfg: CPOConfig, obs_size: int, action_size: int,
                 episode_length: int):
        super().__init__(cfg, obs_size, action_size)
        self.cost_critic = CostCritic(self, episode_length)

    def init(self, key: jax.Array) -> CPOState:
        k_base, k_cost = jax.random.split(key)
        base = super().init(k_base)
        cost_value, cost_value_opt = self.cost_critic.init(k_cost)
        return CPOState(
            policy=base.policy,
            value=base.value,
            value_opt=base.value_opt,
            cost_value=cost_value,
            cost_value_opt=cost_value_opt,
        )

    def cost_surrogate(self, policy: dict, batch: Batch, adv_c: jax.Array) -> jax.Array:
        ratio = jnp.exp(self.log_prob(policy, batch.obs, batch.action) - batch.logp)
        return jnp.mean(ratio * adv_c)

    def policy_step(self, policy: dict, batch: Batch, adv_c: jax.Array, c: jax.Array):
        """CPO's step with its backtracking line search. Returns (policy, metrics)."""
        cfg = self.cfg
        matvec, theta0, unravel = self.fisher_vector_product(policy, batch.obs)
        old = jax.lax.stop_gradient(self.dist(policy, batch.obs))
        surr = lambda th: self.surrogate(unravel(th), batch)
        cost_surr = lambda th: self.cost_surrogate(unravel(th), batch, adv_c)
        surr0, g = jax.value_and_grad(surr)(theta0)
        cost0, b = jax.value_and_grad(cost_surr)(theta0)
        v = conjugate_gradient(matvec, g, cfg.cg_iters)
        w = conjugate_gradient(matvec, b, cfg.cg_iters)
        q, r, s = jnp.vdot(g, v), jnp.vdot(g, w), jnp.vdot(b, w)
        lam, nu, case = cpo_dual(q, r, s, c, cfg.max_kl)
        step = cpo_direction(v, w, lam, nu, case)
        usable = jnp.all(jnp.isfinite(step)) & (q > 0.0)
        step = jnp.where(usable, step, 0.0)
        cost_room = jnp.maximum(-c, 0.0)

        def accept(th):
            kl, gain = self.mean_kl(old, unravel(th), batch.obs), surr(th) - surr0
            cost_up = cost_surr(th) - cost0
            ok = usable & (kl <= cfg.max_kl) & (cost_up <= cost_room)
            # a reward gain is asked only of a feasible policy (c < 0)
            ok = ok & ((gain > 0.0) | (c >= 0.0))
            ok = ok & jnp.isfinite(kl) & jnp.isfinite(gain) & jnp.isfinite(cost_up)
            return ok, kl, gain

        new_policy, metrics = self.line_search(theta0, step, unravel, accept)
        metrics["train/cpo_case"] = case.astype(jnp.float32)
        # 1 on a recovery step: averaged, the fraction of updates that were recoveries
        # (cpo_case's mean mixes the three codes).
        metrics["train/cpo_recovery"] = (case == RECOVERY).astype(jnp.float32)
        return new_policy, metrics


UPDATE_METRICS = (
    "loss/value",
    "train/kl",
    "train/step_accepted",
    "train/surrogate_gain",
    "train/backtracks",
    "train/cpo_case",
    "train/cpo_recovery",
    "train/entropy",
    "train/policy_std",
    "train/value_mean",
    "train/adv_std",
    "train/value_rejected",
    *COST_METRICS,
)


def validate(loop: LoopConfig, cfg: CPOConfig) -> None:
    """Raises ValueError (one line) for a run config CPO cannot run."""
    trpo.validate(loop, cfg, "cpo")
    validate_cost(cfg, "cpo")


def build(cfg: CPOConfig, env) -> Learner:
    """CPO's learner on `env` (safe-CPO: the same, behind an enabled shield)."""
    algo = CPO(cfg, env.observation_size, env.action_size, env.episode_length)

    def learn(agent: CPOState, rollout: Rollout, key: jax.Array):
        k_v, k_c = jax.random.split(key)
        batch, batch_m = make_batch(algo, agent.value, rollout)
        adv_c, ret_c, j_c = algo.cost_critic.targets(agent.cost_value, rollout)
        c = (j_c - cfg.cost_limit) / env.episode_length
        policy, m = algo.policy_step(agent.policy, batch, adv_c, c)
        value, value_opt, value_m = algo.fit_value(
            agent.value, agent.value_opt, batch.obs, batch.ret, k_v
        )
        cost_value, cost_opt, cost_m = algo.cost_critic.fit(
            agent.cost_value, agent.cost_value_opt, batch.obs, ret_c, k_c
        )
        new = CPOState(
            policy=policy,
            value=value,
            value_opt=value_opt,
            cost_value=cost_value,
            cost_value_opt=cost_opt,
        )
        return new, {**m, **value_m, **batch_m, **cost_m, "train/episode_cost": j_c}

    return Learner(algo, algo.init, learn, UPDATE_METRICS)


ALGORITHM = on_policy_algorithm("cpo", CPOConfig, validate, build)
