"""TRPO (Schulman et al. 2015) and safe-TRPO as pure JAX, inside the scan trainer.

One update maximises the importance-sampled surrogate (TRPO paper, eq. 14)::

    L(theta) = E[ pi_theta(a|s) / pi_old(a|s) * A(s, a) ]
    s.t.       KL_mean(pi_old || pi_theta) <= delta

by the natural-gradient step of its linear/quadratic model (TRPO paper, appendix C):
g = grad L, x = F^-1 g by `cg_iters` conjugate-gradient iterations on Fisher-vector
products, the full step sqrt(2 delta / x^T F x) x, and a backtracking line search over
0.8^j of it, j < 10, that accepts the first step whose exact mean KL is <= delta and
whose exact surrogate improves; if none does, the policy is kept
(`train/step_accepted` = 0). Advantages are GAE, standardised per batch; the policy
is a Gaussian over 64-64 tanh layers, the value a 64-64 tanh MLP fitted with Adam
(`shrl_jax.algos.actor_critic`; the trainer is `shrl_jax.algos.on_policy`'s).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from shrl_jax.algos.actor_critic import (
    Batch,
    GaussianActorCritic,
    OnPolicyConfig,
    validate_on_policy,
)
from shrl_jax.algos.estimators import conjugate_gradient, gaussian_entropy, gaussian_kl
from shrl_jax.algos.on_policy import (
    HoldsPolicy,
    Learner,
    on_policy_algorithm,
    plain_learner,
    validate_loop,
)
from shrl_jax.loop import LoopConfig


@dataclasses.dataclass(frozen=True)
class TRPOConfig(OnPolicyConfig):
    """TRPO's hyperparameters (the reference's, except where a field's doc says why)."""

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


def validate_config(t: TRPOConfig, prefix: str = "trpo") -> None:
    """Raises ValueError (one line) for TRPO settings the trainer cannot run."""
    validate_on_policy(t, prefix)
    for name in ("cg_iters", "backtrack_iters"):
        if getattr(t, name) < 1:
            raise ValueError(f"{prefix}.{name} must be at least 1, got {getattr(t, name)}")
    if not 0.0 < t.backtrack_coef < 1.0:
        raise ValueError(
            f"{prefix}.backtrack_coef must be in (0, 1), got {t.backtrack_coef}"
        )
    if t.max_kl <= 0.0:
        raise ValueError(f"{prefix}.max_kl must be positive, got {t.max_kl}")
    if t.damping < 0.0:
        raise ValueError(f"{prefix}.damping must be >= 0, got {t.damping}")


@struct.dataclass
class TRPOState(HoldsPolicy):
    policy: dict
    """{"mean": flax params of the mean network, "log_std": [A]}."""
    value: dict
    value_opt: optax.OptState


class TRPO(GaussianActorCritic):
    """TRPO for one agent: the actor-critic of `on_policy` and the natural-gradient step."""

    cfg: TRPOConfig

    def init(self, key: jax.Array) -> TRPOState:
        policy, value = self.init_nets(key)
        return TRPOState(
            policy=policy, value=value, value_opt=self.value_tx.init(value)
        )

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

        def accept(th):
            kl, gain = self.mean_kl(old, unravel(th), batch.obs), surr(th) - surr0
            ok = usable & (kl <= cfg.max_kl) & (gain > 0.0)
            ok = ok & jnp.isfinite(kl) & jnp.isfinite(gain)
            return ok, kl, gain

        return self.line_search(theta0, full_step, unravel, accept)

    def line_search(self, theta0, step, unravel, accept) -> tuple[dict, dict]:
        """Backtracking along `step` from theta0: coef^j of it for j = 0, 1, ... up to
        backtrack_iters tries, the first that `accept(theta) -> (ok, kl, gain)` takes,
        else theta0 (TRPO's and CPO's search, each with its own acceptance).
        Returns (the policy, its step's metrics)."""
        cfg = self.cfg

        def candidate(carry):
            j, _, _, _, _ = carry
            th = theta0 + cfg.backtrack_coef ** j.astype(jnp.float32) * step
            ok, kl, gain = accept(th)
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

    def update(self, state: TRPOState, batch: Batch, key: jax.Array):
        """One TRPO update of one seed: policy step, then the value function."""
        policy, metrics = self.policy_step(state.policy, batch)
        value, value_opt, value_m = self.fit_value(
            state.value, state.value_opt, batch.obs, batch.ret, key
        )
        metrics.update(value_m)
        return TRPOState(policy=policy, value=value, value_opt=value_opt), metrics


def validate(loop: LoopConfig, t: TRPOConfig, prefix: str = "trpo") -> None:
    """Raises ValueError (one line, keys as `prefix.field`) for a run config TRPO
    cannot run."""
    validate_config(t, prefix)
    validate_loop(loop, t, prefix)


UPDATE_METRICS = (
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
)


def build(cfg: TRPOConfig, env) -> Learner:
    """TRPO's learner on `env` (safe-TRPO: the same, behind an enabled shield)."""
    return plain_learner(TRPO(cfg, env.observation_size, env.action_size), UPDATE_METRICS)


ALGORITHM = on_policy_algorithm("trpo", TRPOConfig, validate, build)
