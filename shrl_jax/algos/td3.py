"""TD3 (Fujimoto et al. 2018) as pure functions over a pytree state: init, act, update.

The off-policy learner of td3 and safe_td3, and of both HIRO levels
(`shrl_jax.algos.hiro`): `TD3` is one agent's networks and update, `TD3Config` its
hyperparameters (defaults chosen for CPU speed), and `make_train` the td3 trainer.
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

from envs_mjx.wrappers import wrap_for_training
from shrl_jax import replay
from shrl_jax.loop import (
    Algorithm,
    LoopConfig,
    Trainer,
    make_loop,
    stateless,
    step_envs,
    step_metrics,
)

CRITIC_LOSSES = ("mse", "huber")


@dataclasses.dataclass(frozen=True)
class TD3Config:
    """TD3's hyperparameters, the defaults chosen for CPU speed where they still learn.

    64-64 ReLU networks (the tasks have 7-8 observation dims and 2 action dims; HIRO's
    300-300 costs ~20x the flops per update, and updates dominate a step: the env step
    is a small part), batch 256 and MSE critic loss (the TD3 paper), one update per env
    step (the paper's ratio; with num_envs > 1 raise `updates_per_step` to keep it),
    critic lr 1e-3 (paper) and actor lr 3e-4 (the paper's 1e-4 learns slowly with small
    networks and short CPU budgets; SB3 and CleanRL use 3e-4), exploration noise 0.1 of
    the half-range (TD3 paper; HIRO's TF code uses 1.0 in env units) and 2,500 warm-up
    steps of uniform random actions.
    """

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of actor and critics (ReLU). The paper's HIRO uses 300-300."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor (paper: 1e-4)."""
    critic_lr: float = 1e-3
    """Adam learning rate of the twin critics (paper: 1e-3)."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target networks."""
    policy_noise: float = 0.2
    """Std of the target policy smoothing noise, in units of the action half-range."""
    noise_clip: float = 0.5
    """Clip of the target policy smoothing noise, in units of the action half-range."""
    policy_delay: int = 2
    """Critic updates per actor and target update."""
    batch_size: int = 256
    """Transitions per gradient update."""
    buffer_size: int = 100_000
    """Replay capacity per seed (capped at the run's total transitions)."""
    warmup_steps: int = 2_500
    """Env steps per seed of uniform random actions before learning starts."""
    expl_noise: float = 0.1
    """Std of the Gaussian exploration noise, in units of the action half-range."""
    updates_per_step: int = 1
    """Gradient updates per trainer step (one step = one action in each of num_envs envs)."""
    critic_loss: str = "mse"
    """Critic regression loss: mse (TD3 paper) or huber (delta 1, HIRO's TF code)."""


class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    """The true next observation (`info["final_obs"]` at an episode's last step)."""
    terminal: jax.Array
    """1.0 where the episode ended by termination (no bootstrap); truncation is 0."""


class Actor(nn.Module):
    hidden: tuple[int, ...]
    action_size: int

    @nn.compact
    def __call__(self, obs):
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return jnp.tanh(nn.Dense(self.action_size)(x))


class TwinCritic(nn.Module):
    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, obs, action):
        x0 = jnp.concatenate([obs, action], axis=-1)
        qs = []
        for _ in range(2):
            x = x0
            for width in self.hidden:
                x = nn.relu(nn.Dense(width)(x))
            qs.append(nn.Dense(1)(x)[..., 0])
        return qs[0], qs[1]


@struct.dataclass
class TD3State:
    actor: dict
    critic: dict
    target_actor: dict
    target_critic: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState


class TD3:
    """TD3 for one agent; `low`/`high` are the action bounds (arrays of [action_size]).

    Twin critics, target policy smoothing (noise N(0, 0.2) clipped to +-0.5, in action
    units scaled by the action's half-range), actor and target updates every
    `policy_delay` critic updates, Polyak targets with `tau`. The critic regresses onto
    (TD3 paper, eq. 10; terminal = 1 only on a true termination, never on a time-limit
    truncation)::

        y = r + gamma * (1 - terminal) * min_j Q'_j(s', clip(pi'(s') + eps, lo, hi)),
        eps = clip(N(0, sigma), -c, c)

    and the actor ascends Q_1(s, pi(s)) (deterministic policy gradient). The critic loss
    is the squared error (TD3 paper) or, with `critic_loss="huber"`, twice the Huber
    loss with delta 1 (HIRO's TF code): the squared error for |error| <= 1,
    2 |error| - 1 beyond.
    """

    def __init__(
        self,
        cfg: TD3Config,
        obs_size: int,
        action_size: int,
        low: float | jax.Array = -1.0,
        high: float | jax.Array = 1.0,
        ignored_inputs: tuple[int, ...] = (),
    ):
        if cfg.critic_loss not in CRITIC_LOSSES:
            raise ValueError(
                f"critic_loss must be one of {', '.join(CRITIC_LOSSES)}, "
                f"got {cfg.critic_loss!r}"
            )
        self.cfg = cfg
        self.obs_size = obs_size
        # Obs dims set to 0 before the actor and the critic see them: a coordinate the
        # task does not depend on, which the networks would extrapolate in otherwise.
        self.ignored_inputs = tuple(ignored_inputs)
        self.action_size = action_size
        self.low = jnp.broadcast_to(jnp.asarray(low, jnp.float32), (action_size,))
        self.high = jnp.broadcast_to(jnp.asarray(high, jnp.float32), (action_size,))
        self.actor_net = Actor(tuple(cfg.hidden), action_size)
        self.critic_net = TwinCritic(tuple(cfg.hidden))
        self.actor_tx = optax.adam(cfg.actor_lr)
        self.critic_tx = optax.adam(cfg.critic_lr)

    @property
    def half_range(self) -> jax.Array:
        return (self.high - self.low) / 2

    def _scale(self, unit_action):
        return self.low + (unit_action + 1.0) * self.half_range

    def init(self, key: jax.Array) -> TD3State:
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_size))
        act = jnp.zeros((1, self.action_size))
        actor = self.actor_net.init(k_actor, obs)
        critic = self.critic_net.init(k_critic, obs, act)
        return TD3State(
            actor=actor,
            critic=critic,
            target_actor=actor,
            target_critic=critic,
            actor_opt=self.actor_tx.init(actor),
            critic_opt=self.critic_tx.init(critic),
        )

    def _visible(self, obs: jax.Array) -> jax.Array:
        if not self.ignored_inputs:
            return obs
        return obs.at[..., list(self.ignored_inputs)].set(0.0)

    def policy(self, params: dict, obs: jax.Array) -> jax.Array:
        """The deterministic policy pi(s), in env units."""
        return self._scale(self.actor_net.apply(params, self._visible(obs)))

    def explore(self, state: TD3State, obs: jax.Array, key: jax.Array) -> jax.Array:
        """pi(s) plus Gaussian exploration noise, clipped to the bounds."""
        noise = jax.random.normal(key, obs.shape[:-1] + (self.action_size,))
        action = (
            self.policy(state.actor, obs)
            + self.cfg.expl_noise * self.half_range * noise
        )
        return jnp.clip(action, self.low, self.high)

    def random_action(self, key: jax.Array, batch_shape: tuple[int, ...]) -> jax.Array:
        """Uniform random actions within the bounds (warm-up)."""
        return jax.random.uniform(
            key, batch_shape + (self.action_size,), minval=self.low, maxval=self.high
        )

    def q_values(self, params: dict, obs: jax.Array, action: jax.Array):
        return self.critic_net.apply(params, self._visible(obs), action)

    def update(
        self,
        state: TD3State,
        batch: Transition,
        key: jax.Array,
        update_actor: jax.Array | bool,
    ) -> tuple[TD3State, dict]:
        """One critic update, then (when `update_actor`) an actor and Polyak target update.

        `update_actor` should be unbatched (the trainer derives it from its global update
        counter), so that under `vmap` over seeds the `cond` stays a real branch.
        """
        cfg = self.cfg
        noise = jax.random.normal(key, batch.action.shape) * cfg.policy_noise
        noise = jnp.clip(noise, -cfg.noise_clip, cfg.noise_clip) * self.half_range
        next_action = jnp.clip(
            self.policy(state.target_actor, batch.next_obs) + noise, self.low, self.high
        )
        tq1, tq2 = self.q_values(state.target_critic, batch.next_obs, next_action)
        target = batch.reward + cfg.gamma * (1.0 - batch.terminal) * jnp.minimum(
            tq1, tq2
        )
        target = jax.lax.stop_gradient(target)

        def regress(q):
            if cfg.critic_loss == "huber":
                return 2.0 * jnp.mean(optax.huber_loss(q, target, delta=1.0))
            return jnp.mean((q - target) ** 2)

        def critic_loss(params):
            q1, q2 = self.q_values(params, batch.obs, batch.action)
            return regress(q1) + regress(q2), q1

        (c_loss, q1), grads = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic
        )
        updates, critic_opt = self.critic_tx.update(
            grads, state.critic_opt, state.critic
        )
        critic = optax.apply_updates(state.critic, updates)
        state = state.replace(critic=critic, critic_opt=critic_opt)

        def actor_step(state):
            def actor_loss(params):
                q1, _ = self.q_values(
                    state.critic, batch.obs, self.policy(params, batch.obs)
                )
                return -jnp.mean(q1)

            a_loss, grads = jax.value_and_grad(actor_loss)(state.actor)
            updates, actor_opt = self.actor_tx.update(
                grads, state.actor_opt, state.actor
            )
            actor = optax.apply_updates(state.actor, updates)
            polyak = lambda t, s: (1 - cfg.tau) * t + cfg.tau * s
            return state.replace(
                actor=actor,
                actor_opt=actor_opt,
                target_actor=jax.tree.map(polyak, state.target_actor, actor),
                target_critic=jax.tree.map(polyak, state.target_critic, state.critic),
            ), a_loss

        state, a_loss = jax.lax.cond(
            update_actor, actor_step, lambda s: (s, jnp.zeros((), jnp.float32)), state
        )
        metrics = {
            "loss/critic": c_loss,
            "loss/actor": a_loss,
            "train/q_mean": jnp.mean(q1),
            # 1 where this update moved the actor (`mean_actor_loss` averages over them)
            "train/actor_updated": jnp.asarray(update_actor, jnp.float32),
        }
        return state, metrics


# ---------------------------------------------------------------------------- the trainer
def mean_actor_loss(losses: jax.Array, made: jax.Array) -> jax.Array:
    """A step's actor loss: the mean of `losses` [n] over the updates where `made` [n]
    is 1 (0 where none was made), so that it reads as one update's loss whatever
    updates_per_step and policy_delay are (a sum would read a multiple of it)."""
    made = made.astype(losses.dtype)
    return jnp.sum(losses * made) / jnp.maximum(jnp.sum(made), 1.0)


def replay_updates(algo: TD3, agent: TD3State, buffer, key, first_index):
    """`algo.cfg.updates_per_step` updates in a scan, each on a fresh batch from `buffer`;
    update j moves the actor where (first_index + j) % policy_delay == 0 (the delay
    counts a level's updates globally, so pass the number made before this step).

    Returns the agent and the step's metrics: `loss/critic` and `train/q_mean` (means
    over the updates), `loss/actor` (`mean_actor_loss`) and `train/actor_updates`."""
    cfg = algo.cfg

    def one(carry, j):
        agent, key = carry
        key, k_sample, k_update = jax.random.split(key, 3)
        batch = replay.sample(buffer, k_sample, cfg.batch_size)
        index = first_index + j
        agent, m = algo.update(agent, batch, k_update, index % cfg.policy_delay == 0)
        return (agent, key), m

    (agent, _), m = jax.lax.scan(
        one, (agent, key), jnp.arange(cfg.updates_per_step)
    )
    made = m["train/actor_updated"]
    return agent, {
        "loss/critic": jnp.mean(m["loss/critic"]),
        "loss/actor": mean_actor_loss(m["loss/actor"], made),
        "train/q_mean": jnp.mean(m["train/q_mean"]),
        "train/actor_updates": jnp.sum(made),
    }


def warmup_iterations(loop: LoopConfig, cfg: TD3Config) -> int:
    """Trainer steps of uniform random actions before learning starts."""
    return math.ceil(cfg.warmup_steps / loop.num_envs)


def buffer_capacity(loop: LoopConfig, cfg: TD3Config) -> int:
    """The replay buffer's size, capped at what the run can fill."""
    return max(1, min(cfg.buffer_size, loop.iterations * loop.num_envs))


def validate_config(t: TD3Config, prefix: str = "td3") -> None:
    """Raises ValueError (one line, naming `prefix.field`) for a TD3 config it cannot run."""
    for name in ("batch_size", "buffer_size", "policy_delay", "updates_per_step"):
        if getattr(t, name) < 1:
            raise ValueError(f"{prefix}.{name} must be at least 1, got {getattr(t, name)}")
    if not t.hidden or any(w < 1 for w in t.hidden):
        raise ValueError(f"{prefix}.hidden must be positive widths, got {t.hidden}")
    if not 0.0 <= t.gamma <= 1.0:
        raise ValueError(f"{prefix}.gamma must be in [0, 1], got {t.gamma}")
    if not 0.0 < t.tau <= 1.0:
        raise ValueError(f"{prefix}.tau must be in (0, 1], got {t.tau}")
    if t.critic_loss not in CRITIC_LOSSES:
        raise ValueError(f"{prefix}.critic_loss must be one of {', '.join(CRITIC_LOSSES)}, "
                         f"got {t.critic_loss!r}")


def validate(loop: LoopConfig, cfg: TD3Config) -> None:
    validate_config(cfg)


@struct.dataclass
class SeedState:
    """Everything one seed carries from step to step."""

    env: Any
    """The batched env state (brax State over num_envs envs)."""
    agent: TD3State
    buffer: replay.ReplayState
    key: jax.Array


def make_train(loop: LoopConfig, cfg: TD3Config, env, shield) -> Trainer:
    """TD3 (and safe-TD3 with an enabled shield): pure per-seed functions of a run.

    One trainer step (all seeds at once): one action in each of a seed's envs (uniform
    random during warm-up, then the policy plus Gaussian noise), the env step
    (`envs_mjx.wrappers.wrap_for_training`: truncation and fresh restarts), the transitions
    into the seed's replay buffer (bootstrapping from `info["final_obs"]` across a
    truncation, which is not terminal), and `updates_per_step` updates after warm-up.

    safe_td3 executes the shield's projection a* and stores the proposed action a, as
    safe-HIRO's low level does: the shield is a fixed function of (s, c(s), a), so the
    env behind it is an MDP in a, and the critic learns Q(s, a) of "propose a, then be
    shielded". The target's pi'(s') + noise and the actor's pi(s) are proposals too,
    so target, regression and actor loss all evaluate Q where the data has it. (Storing
    a* would fit Q on shielded actions but evaluate it at unshielded ones, which the data
    never contains; shielding those instead would need c(s') in the buffer and the
    actor's gradient through the projection.)
    """
    venv = wrap_for_training(env)
    algo = TD3(cfg, env.observation_size, env.action_size)
    n_envs, n_upd = loop.num_envs, cfg.updates_per_step
    total, warmup = loop.iterations, warmup_iterations(loop, cfg)

    def init(key: jax.Array) -> SeedState:
        k_env, k_agent, k_loop = jax.random.split(key, 3)
        env_state = venv.reset(jax.random.split(k_env, n_envs))
        obs = jnp.zeros((env.observation_size,))
        example = Transition(
            obs, jnp.zeros((env.action_size,)), jnp.zeros(()), obs, jnp.zeros(())
        )
        return SeedState(
            env=env_state,
            agent=algo.init(k_agent),
            buffer=replay.init(example, buffer_capacity(loop, cfg)),
            key=k_loop,
        )

    def learn(agent, buffer, key, t):
        # UPDATES: updates_per_step TD3 updates, counted from the end of warm-up.
        agent, m = replay_updates(algo, agent, buffer, key, (t - warmup) * n_upd)
        return agent, {**m, "train/updates": jnp.ones((), jnp.float32)}

    def real_step(s: SeedState, t: jax.Array) -> tuple[SeedState, dict]:
        n_seeds = s.key.shape[0]
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(s.key)
        key, k_act, k_learn = keys[:, 0], keys[:, 1], keys[:, 2]
        obs = s.env.obs  # [seed, env, obs]
        # ACT: uniform random during warm-up, then the policy plus exploration noise.
        proposed = jax.lax.cond(
            t < warmup,
            lambda k: jax.vmap(lambda kk: algo.random_action(kk, (n_envs,)))(k),
            lambda k: jax.vmap(algo.explore)(s.agent, obs, k),
            k_act,
        )
        # SAFETY LAYER (safe_td3): execute the projection a*, store the proposal.
        executed, _, safety_m = shield.apply(obs, s.env.info["constraints"], proposed)
        # ENV STEP. done = 1 on an episode's last step; obs is then the restart and
        # info["final_obs"] the true next observation.
        nxt = step_envs(venv, s.env, executed)
        terminal = nxt.done * (1.0 - nxt.info["truncation"])
        transition = Transition(
            obs, proposed, nxt.reward, nxt.info["final_obs"], terminal
        )
        buffer = jax.vmap(replay.add)(s.buffer, transition)
        zero_m = {
            "loss/critic": 0.0,
            "loss/actor": 0.0,
            "train/q_mean": 0.0,
            "train/actor_updates": 0.0,
            "train/updates": 0.0,
        }
        agent, learn_m = jax.lax.cond(
            t >= warmup,
            lambda a, b, k: jax.vmap(learn, in_axes=(0, 0, 0, None))(a, b, k, t),
            lambda a, b, k: (a, jax.tree.map(lambda v: jnp.zeros((n_seeds,)), zero_m)),
            s.agent,
            buffer,
            k_learn,
        )
        metrics = step_metrics(nxt, safety_m, learn_m)
        return SeedState(env=nxt, agent=agent, buffer=buffer, key=key), metrics

    return make_loop(loop, algo, init, real_step, total)


ALGORITHM = Algorithm(
    "td3",
    TD3Config,
    make_train,
    validate,
    warmup=lambda c: c.warmup_steps,
    periods=lambda c: (c.policy_delay,),
    policy=lambda algo, s: stateless(lambda obs: algo.policy(s.agent.actor, obs)),
)
