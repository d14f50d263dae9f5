"""The on-policy trainer: it collects a rollout into fixed arrays of the scan carry and
runs the algorithm's update once the rollout is complete, and `on_policy_algorithm`, the
registration every on-policy method shares (TRPO, PPO, their Lagrangians, CPO). What the
methods are built from lives below it: `estimators` (pure math), `actor_critic` (the
Gaussian actor-critic and its batch), `constraint` (the cost critic and the multiplier).

An episode that ends by its time limit is truncated, not terminated: its last TD error
bootstraps from V(final_obs) (`info["final_obs"]`), and only the GAE recursion is cut there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.wrappers import wrap_for_training
from shrl_jax.algos.actor_critic import (
    GaussianActorCritic,
    OnPolicyConfig,
    Rollout,
    annealed_log_std,
    make_batch,
    mean_policy,
)
from shrl_jax.loop import Algorithm, LoopConfig, Trainer, make_loop, step_envs, step_metrics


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


class HoldsPolicy:
    """An on-policy agent state's access to the Gaussian's parameters: `policy` (a field
    here, a property where a state wraps another's) and `with_policy`, a copy with new
    ones (the "anneal" std schedule sets the log-std before each rollout)."""

    def with_policy(self, policy: dict):
        return self.replace(policy=policy)


class Learner(NamedTuple):
    """What an on-policy algorithm gives the trainer."""

    ac: GaussianActorCritic
    """Its actor-critic (sampling, densities, the value fit)."""
    init: Callable[[jax.Array], Any]
    """key -> the agent state of one seed (a `HoldsPolicy`)."""
    learn: Callable[[Any, Rollout, jax.Array], tuple[Any, dict]]
    """(agent, the complete rollout, key) -> (agent, metrics) of one seed's update."""
    metrics: tuple[str, ...]
    """The keys `learn` reports (the trainer adds `train/updates`)."""


def plain_learner(ac: GaussianActorCritic, metrics: tuple[str, ...]) -> Learner:
    """The learner of an unconstrained method whose `ac.init(key)` is its state and
    `ac.update(state, batch, key)` one update reporting `metrics`: GAE on the reward's
    critic, then the update (TRPO, PPO)."""

    def learn(agent, rollout: Rollout, key: jax.Array):
        batch, batch_m = make_batch(ac, agent.value, rollout)
        agent, m = ac.update(agent, batch, key)
        return agent, {**m, **batch_m}

    return Learner(ac, ac.init, learn, metrics)


@struct.dataclass
class SeedState:
    """Everything one on-policy seed carries from step to step."""

    env: Any
    """The batched env state (brax State over num_envs envs)."""
    agent: Any
    """The algorithm's state (networks, optimisers, multipliers)."""
    rollout: Rollout
    key: jax.Array


def make_on_policy_train(loop: LoopConfig, env, shield, learner: Learner) -> Trainer:
    """The trainer of an on-policy algorithm (with an enabled shield, its safe_ variant).

    A trainer step samples a ~ pi (`agent.policy`; with the "anneal" std schedule its
    log-std first set to `annealed_log_std` of the step's rollout, through
    `agent.with_policy`, so that the update starts from the policy that sampled) in each
    of a seed's num_envs envs, executes shield.apply(obs, constraints,
    env.limit_action(a)) (that alone with a disabled shield), and writes (obs, a,
    log pi(a), r, done, truncation, final_obs) into row t % rollout_steps of the seed's
    rollout arrays; on the last row `learner.learn(agent, rollout, key)` runs for every
    seed (a `cond` on the unbatched t, so other steps skip it) and reports
    `learner.metrics` and `train/updates` = 1 (zeros on other steps). The raw a is
    stored and learnt from: log pi(a*) would bias the ratios. Steps after the last complete rollout
    of the run are collected but never learnt from.
    """
    ac = learner.ac
    update_metrics = (*learner.metrics, "train/updates")
    venv = wrap_for_training(env)

    def learn(agent, rollout: Rollout, key: jax.Array):
        agent, metrics = learner.learn(agent, rollout, key)
        return agent, {**metrics, "train/updates": jnp.ones((), jnp.float32)}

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
            agent=learner.init(k_agent),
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
            agent = jax.vmap(lambda a: a.with_policy({
                **a.policy, "log_std": jnp.full((act_size,), log_std)}))(agent)
        # ACT: a ~ pi(.|s), the raw sample; its log-prob is what the ratios use.
        action, logp = jax.vmap(ac.sample)(agent.policy, obs, k_act)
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


def on_policy_algorithm(
    name: str,
    config: type,
    validate: Callable[[LoopConfig, Any], None],
    build: Callable[[Any, Any], Learner],
) -> Algorithm:
    """The `Algorithm` of an on-policy method: `validate(loop, cfg)` raises its one-line
    errors, `build(cfg, env)` makes its `Learner`; the trainer (a safe_ variant with an
    enabled shield), the learning period (a rollout) and the evaluation policy (the
    Gaussian's mean) are the same for every method."""

    def make_train(loop: LoopConfig, cfg, env, shield) -> Trainer:
        validate(loop, cfg)
        return make_on_policy_train(loop, env, shield, build(cfg, env))

    return Algorithm(
        name,
        config,
        make_train,
        validate,
        periods=lambda c: (c.rollout_steps,),
        policy=lambda ac, s: mean_policy(ac, s.agent.policy),
    )
