"""HIRO (Nachum et al. 2018) and safe-HIRO (paper sec. 4) in the scan trainer.

The paper's method: a high TD3 level that picks a goal every `c` env steps and a low
TD3 level rewarded for reaching it; safe-HIRO puts the shield between the low level and
the env and charges the high level for its corrections. How a step goes: `make_train`;
the goal sets and relabelling: `hiro_goals`; the defaults: docs/results.md ("HIRO's
defaults").
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.wrappers import wrap_for_training
from shrl_jax import replay
from shrl_jax.algos.hiro_goals import (
    GOAL_DIMS,
    GOAL_SHAPES,
    HighTransition,
    action_from_goal,
    goal_from_action,
    goal_transition,
    intrinsic_reward,
    low_observation,
    relabel,
)
from shrl_jax.algos.td3 import (
    TD3,
    TD3Config,
    TD3State,
    Transition,
    mean_actor_loss,
    replay_updates,
    validate_config,
)
from shrl_jax.loop import (
    Algorithm,
    LoopConfig,
    Policy,
    Trainer,
    make_loop,
    step_envs,
    step_metrics,
)

if TYPE_CHECKING:
    from shrl_jax.safety.shield import Shield

def _level_defaults(batch_size: int) -> TD3Config:
    """One HIRO level's TD3: the paper's actor lr, HIRO's Huber critic loss, noise and
    buffer (the levels differ only in batch size)."""
    return TD3Config(
        hidden=(64, 64),
        actor_lr=1e-4,
        batch_size=batch_size,
        buffer_size=200_000,
        expl_noise=0.2,
        critic_loss="huber",
    )


@dataclasses.dataclass(frozen=True)
class HIROConfig:
    """HIRO's hyperparameters (two TD3 levels; paper sec. 5: lr, noise, tau, gamma)."""

    c: int = 10
    """Env steps per high-level decision (the paper's k, HIRO's c)."""
    goal_range: float = 0.3
    """Goal half-range per dim (box) or radius (disc), in obs units (obs[0:2] = 0.1 x
    metres: 0.3 = 3 m)."""
    goal_shape: str = "box"
    """The goal set: "box" (|g_i| <= goal_range, the high level's tanh actions scaled),
    "disc" or "polar" (||g|| <= goal_range, from a unit-box action stretched radially
    or read as radius and angle: `hiro_goals.goal_from_action`); docs/results.md, "HIRO's
    defaults"."""
    high_reward_scale: float = 0.1
    """Scale of the high level's window reward sum (HIRO's code: 0.1)."""
    low_reward_scale: float = 1.0
    """Scale of the low level's intrinsic reward -||s + g - s'|| (obs units)."""
    eta: float = 0.1
    """safe-HIRO: weight of the safety layer's correction ||a - a*|| (paper eq. 4)."""
    relabel: bool = True
    """Off-policy goal relabelling of every sampled high-level batch."""
    relabel_candidates: int = 10
    """Candidate goals: the stored one, s_{t+c} - s_t, and the rest Gaussian draws."""
    relabel_std: float = 0.5
    """Std of the Gaussian candidates, in units of goal_range."""
    low_sees_xy: bool = True
    """Whether the low level observes the absolute xy (obs[0:2]); see `make_train`."""
    high_sees_invariant: bool = True
    """Whether the high level's actor and critic see the task's invariant observation
    dims (`TaskSpec.invariant_obs`: Run's 0.1 x along the corridor, none on
    Circle). False zeroes them there: its critic then cannot grow a slope in a
    coordinate the return does not depend on, which bootstrapping at the truncation of
    the farthest episodes would extrapolate (docs/results.md, "HIRO's defaults")."""
    high_bootstraps_truncation: bool = True
    """Whether a window that an episode's time limit cuts bootstraps from the state after
    it (the right target for a time limit, and HIRO's). False treats it as terminal: a
    diagnostic of how much the critic's value at the truncation states feeds its
    overestimation."""
    low: TD3Config = dataclasses.field(default_factory=lambda: _level_defaults(128))
    """Low-level TD3 (acts in the env; random actions for its warmup_steps)."""
    high: TD3Config = dataclasses.field(default_factory=lambda: _level_defaults(100))
    """High-level TD3 (action: the goal); updates_per_step counts per c steps."""


def validate(loop: LoopConfig, h: HIROConfig) -> None:
    """Raises ValueError (one line) for a HIRO config the trainer cannot run."""
    if h.c < 1:
        raise ValueError(f"hiro.c must be at least 1, got {h.c}")
    if not h.goal_range > 0:
        raise ValueError(f"hiro.goal_range must be positive, got {h.goal_range}")
    if h.goal_shape not in GOAL_SHAPES:
        raise ValueError(
            f"hiro.goal_shape must be one of {', '.join(GOAL_SHAPES)}, "
            f"got {h.goal_shape!r}"
        )
    if h.relabel_candidates < 2:
        raise ValueError(
            f"hiro.relabel_candidates must be at least 2, got {h.relabel_candidates}"
        )
    for name in ("eta", "relabel_std"):
        if getattr(h, name) < 0:
            raise ValueError(
                f"hiro.{name} must be non-negative, got {getattr(h, name)}"
            )
    for level in ("low", "high"):
        validate_config(getattr(h, level), f"hiro.{level}")


def _cosine(u: jax.Array, v: jax.Array) -> jax.Array:
    dot = jnp.sum(u * v, axis=-1)
    return dot / (jnp.linalg.norm(u, axis=-1) * jnp.linalg.norm(v, axis=-1) + 1e-8)


@struct.dataclass
class Window:
    """The high-level window each env is in (per env: leading axis num_envs)."""

    obs: jax.Array
    """[n, O] s_t at the window's start."""
    goal: jax.Array
    """[n, k] the goal chosen there."""
    reward: jax.Array
    """[n] sum so far of (env reward - eta * correction), unscaled."""
    states: jax.Array
    """[n, c, O] the states of the window so far."""
    actions: jax.Array
    """[n, c, A] the raw low-level actions so far."""
    count: jax.Array
    """[n] int32: steps taken in the window (0: a goal was just chosen)."""


@struct.dataclass
class HIROState:
    """Everything one seed carries from step to step."""

    env: Any
    """The batched env state (brax State over num_envs envs)."""
    low: TD3State
    high: TD3State
    low_buffer: replay.ReplayState
    high_buffer: replay.ReplayState
    goal: jax.Array
    """[n, k] the low level's current goal for env.obs."""
    window: Window
    key: jax.Array


class HIRO(NamedTuple):
    """The two levels (for tests and benchmarks: `Trainer.algo`)."""

    low: TD3
    high: TD3
    cfg: HIROConfig

    def low_action(self, params: dict, obs: jax.Array, goal: jax.Array) -> jax.Array:
        """mu_lo(s, g), the deterministic low-level policy."""
        return self.low.policy(params, low_observation(obs, goal, self.cfg.low_sees_xy))

    def high_goal(self, params: dict, obs: jax.Array) -> jax.Array:
        """mu_hi(s), the deterministic high-level policy (a goal)."""
        return self.goal(self.high.policy(params, obs))

    def goal(self, action: jax.Array) -> jax.Array:
        """The goal of a high-level action (the identity for box goals)."""
        return goal_from_action(action, self.cfg.goal_shape, self.cfg.goal_range)


def evaluation_policy(algo: HIRO, s: HIROState, decide=None) -> Policy:
    """HIRO acting deterministically in one env: a goal mu_hi(s) at the first step and
    every c steps after, moved by the goal transition in between, and mu_lo(s, g).
    `decide(obs) -> goal` replaces mu_hi (probes: fixed goals, goals turned straight)."""
    c = algo.cfg.c
    if decide is None:
        decide = lambda obs: algo.high_goal(s.high.actor, obs)

    def init(obs):
        return jnp.zeros(GOAL_DIMS), obs, jnp.zeros((), jnp.int32)

    def act(carry, obs):
        goal, prev_obs, t = carry
        goal = jnp.where(t % c == 0, decide(obs), goal_transition(prev_obs, goal, obs))
        return algo.low_action(s.low.actor, obs, goal), (goal, obs, t + 1)

    return Policy(init, act)


def low_capacity(loop: LoopConfig, h: HIROConfig) -> int:
    """Low-level replay slots per seed: hiro.low.buffer_size, capped at the run's."""
    run = loop.iterations * loop.num_envs
    return max(loop.num_envs, min(h.low.buffer_size, run))


def high_capacity(loop: LoopConfig, h: HIROConfig, episode_length: int) -> int:
    """High-level replay slots (windows) per seed, capped at the windows the run makes
    (a window ends every c steps and at every episode end)."""
    t = loop.iterations
    per_env = math.ceil(t / h.c) + math.ceil(t / episode_length) + 1
    full = per_env * loop.num_envs
    return max(loop.num_envs, min(h.high.buffer_size, full))


class _Run(NamedTuple):
    """What every step of one HIRO run shares: the levels, the training env, the
    shield and the sizes and warm-up lengths (in trainer steps)."""

    algo: HIRO
    venv: Any
    shield: Any
    n_envs: int
    obs_size: int
    act_size: int
    low_obs_size: int
    warm_low: int
    warm_high: int
    low_slots: int
    high_slots: int


def make_train(loop: LoopConfig, h: HIROConfig, env, shield: Shield) -> Trainer:
    """HIRO (and safe-HIRO with an enabled shield): pure per-seed functions of a run.

    Two TD3 levels (`shrl_jax.algos.td3.TD3`), vmapped over seeds like every
    algorithm:

    * The high level acts every `c` env steps and at every episode start. Its action
      is a goal: a relative target on the goal dims obs[0:2] (0.1 * the agent's xy in
      metres), in the goal set `goal_shape`: +-`goal_range` per dim (box), or within
      `goal_range` of the agent (disc, polar: its TD3 acts in the unit box,
      `hiro_goals.goal_from_action`). Between decisions the goal moves with the agent
      (HIRO eq. 3): g_{t+1} = s_t + g_t - s_{t+1} on the goal dims.
    * The low level observes (s, g), acts in the env and is rewarded
      r_t = -sqrt(||s_t + g_t - s_{t+1}||^2 + 1e-10) (times low_reward_scale). Its
      next goal always follows the goal transition, also where the high level
      re-decides (as HIRO's code stores it: the re-decision is the high level's
      business). s_{t+1} is `info["final_obs"]`, the true next obs, at an episode's
      last step.
    * The high level stores one window of up to c steps (an episode end cuts it
      short): (s_t, g_t, R, s_{t+c}, terminal, the states and raw low actions of the
      window), with R = high_reward_scale * sum_i (R_{t+i} - eta * ||a_{t+i} -
      a*_{t+i}||), the paper's shaped reward (eq. 4); plain HIRO has a* = a.
    * Off-policy correction (`relabel`): every sampled high batch is relabelled with
      the current low policy: of the stored g, s_{t+c} - s_t and Gaussian draws around
      it, the goal under which mu_lo best reproduces the window's actions replaces g.
    * safe-HIRO: the shield (`shrl_jax.safety.shield`) projects the low level's raw
      action a; the env executes a*, both buffers keep the raw a (what relabelling
      compares with mu_lo), and the high reward pays eta * ||a - a*||.

    Updates: `hiro.low.updates_per_step` low updates every trainer step and
    `hiro.high.updates_per_step` high updates every c steps, each level after its own
    `warmup_steps` of uniform random actions or goals. Each level reports its update
    count (`train/updates_low`, `train/updates_high`: 1 on steps it updated), over
    whose steps the diagnostics average its `*_low` / `*_high` metrics
    (`loop.update_count_key`).
    Replay buffers are capped at what the run can fill (`low_capacity`,
    `high_capacity`). The goal ranges and the defaults' measurements: docs/results.md
    ("HIRO's defaults").
    """
    obs_size, act_size = env.observation_size, env.action_size
    if obs_size < GOAL_DIMS:
        raise ValueError(f"HIRO needs obs with at least {GOAL_DIMS} dims, got {obs_size}")
    low_obs_size = obs_size + (GOAL_DIMS if h.low_sees_xy else 0)
    # Box goals: the high level acts within +-goal_range. Disc and polar goals: within
    # the unit box, which `algo.goal` maps onto the disc (its critic sees that action).
    bound = h.goal_range if h.goal_shape == "box" else 1.0
    ignored = ()
    if not h.high_sees_invariant:
        if not hasattr(env, "invariant_obs"):
            raise ValueError("hiro.high_sees_invariant=false needs a task that names its "
                             "invariant observation dims (envs_mjx tasks)")
        ignored = tuple(env.invariant_obs)
    algo = HIRO(
        low=TD3(h.low, low_obs_size, act_size),
        high=TD3(h.high, obs_size, GOAL_DIMS, low=-bound, high=bound, ignored_inputs=ignored),
        cfg=h,
    )
    run = _Run(
        algo=algo,
        venv=wrap_for_training(env),
        shield=shield,
        n_envs=loop.num_envs,
        obs_size=obs_size,
        act_size=act_size,
        low_obs_size=low_obs_size,
        warm_low=math.ceil(h.low.warmup_steps / loop.num_envs),
        warm_high=math.ceil(h.high.warmup_steps / loop.num_envs),
        low_slots=low_capacity(loop, h),
        high_slots=high_capacity(loop, h, env.episode_length),
    )
    return make_loop(
        loop,
        algo,
        functools.partial(_init, run),
        functools.partial(_real_step, run),
        loop.iterations,
    )


def _init(run: _Run, key: jax.Array) -> HIROState:
    """One seed's start: reset envs, fresh levels, empty buffers, a random first goal."""
    algo, h, n = run.algo, run.algo.cfg, run.n_envs
    k_env, k_low, k_high, k_goal, k_loop = jax.random.split(key, 5)
    env_state = run.venv.reset(jax.random.split(k_env, n))
    obs = jnp.zeros((run.obs_size,))
    lo = jnp.zeros((run.low_obs_size,))
    zero = jnp.zeros(())
    low_example = Transition(lo, jnp.zeros((run.act_size,)), zero, lo, zero)
    high_example = HighTransition(
        obs=obs,
        goal=jnp.zeros((GOAL_DIMS,)),
        reward=jnp.zeros(()),
        next_obs=obs,
        terminal=jnp.zeros(()),
        states=jnp.zeros((h.c, run.obs_size)),
        actions=jnp.zeros((h.c, run.act_size)),
        length=jnp.zeros((), jnp.int32),
    )
    # The first goal of every env is drawn at reset (uniform: warm-up).
    goal = algo.goal(algo.high.random_action(k_goal, (n,)))
    window = Window(
        obs=env_state.obs,
        goal=goal,
        reward=jnp.zeros((n,)),
        states=jnp.zeros((n, h.c, run.obs_size)),
        actions=jnp.zeros((n, h.c, run.act_size)),
        count=jnp.zeros((n,), jnp.int32),
    )
    return HIROState(
        env=env_state,
        low=algo.low.init(k_low),
        high=algo.high.init(k_high),
        low_buffer=replay.init(low_example, run.low_slots),
        high_buffer=replay.init(high_example, run.high_slots),
        goal=goal,
        window=window,
        key=k_loop,
    )


_LOW_METRICS = ("loss/critic_low", "loss/actor_low", "train/q_low", "train/updates_low")
_HIGH_METRICS = (
    "loss/critic_high",
    "loss/actor_high",
    "train/q_high",
    "train/updates_high",
    "hiro/relabel_original_high",
    "hiro/relabel_diff_high",
)


def _learn_low(run: _Run, agent: TD3State, buffer, key, t):
    """One seed's low-level updates of a trainer step (the actor delay counts global
    updates)."""
    h = run.algo.cfg
    agent, m = replay_updates(run.algo.low, agent, buffer, key, t * h.low.updates_per_step)
    return agent, {
        "loss/critic_low": m["loss/critic"],
        "loss/actor_low": m["loss/actor"],
        "train/q_low": m["train/q_mean"],
        "train/updates_low": jnp.ones((), jnp.float32),
    }


def _learn_high(run: _Run, agent: TD3State, low_params, buffer, key, t):
    """One seed's high-level updates (every c trainer steps), each on a freshly
    relabelled batch."""
    algo, h = run.algo, run.algo.cfg
    n_upd = h.high.updates_per_step

    def one(carry, j):
        agent, key = carry
        key, k_sample, k_relabel, k_update = jax.random.split(key, 4)
        batch = replay.sample(buffer, k_sample, h.high.batch_size)
        if h.relabel:
            goal, best = relabel(
                lambda s, g: algo.low_action(low_params, s, g),
                batch,
                k_relabel,
                h.goal_range,
                h.relabel_candidates,
                h.relabel_std,
                h.goal_shape,
            )
        else:
            goal, best = batch.goal, jnp.zeros(batch.goal.shape[:1], jnp.int32)
        action = action_from_goal(goal, h.goal_shape, h.goal_range)
        tr = Transition(batch.obs, action, batch.reward, batch.next_obs, batch.terminal)
        index = (t // h.c) * n_upd + j
        delayed = index % h.high.policy_delay == 0
        agent, m = algo.high.update(agent, tr, k_update, delayed)
        m["relabel_original"] = jnp.mean(best == 0)
        m["relabel_diff"] = jnp.mean(best == 1)
        return (agent, key), m

    (agent, _), m = jax.lax.scan(one, (agent, key), jnp.arange(n_upd))
    return agent, {
        "loss/critic_high": jnp.mean(m["loss/critic"]),
        "loss/actor_high": mean_actor_loss(m["loss/actor"], m["train/actor_updated"]),
        "train/q_high": jnp.mean(m["train/q_mean"]),
        "train/updates_high": jnp.ones((), jnp.float32),
        "hiro/relabel_original_high": jnp.mean(m["relabel_original"]),
        "hiro/relabel_diff_high": jnp.mean(m["relabel_diff"]),
    }


def _store_low(h: HIROConfig, buffer, obs, goal, raw, true_next, terminal):
    """One seed's low transitions: the raw action, the intrinsic reward and the next
    goal by the goal transition. Returns the buffer, that next goal and the reward."""
    next_goal = goal_transition(obs, goal, true_next)
    r_low = h.low_reward_scale * intrinsic_reward(obs, goal, true_next)
    buffer = replay.add(
        buffer,
        Transition(
            low_observation(obs, goal, h.low_sees_xy),
            raw,
            r_low,
            low_observation(true_next, next_goal, h.low_sees_xy),
            terminal,
        ),
    )
    return buffer, next_goal, r_low


def _advance_windows(h: HIROConfig, buffer, w: Window, obs, raw, step_r, nxt, true_next,
                     terminal, new_goal):
    """One seed's windows after a step: append it; a window that ends (after c steps
    or with its episode) goes to the high buffer and restarts from nxt.obs (the
    restart's obs at an episode end) with the fresh goal. Returns the buffer, the
    windows and which ended."""
    slot = (jnp.arange(h.c) == w.count[:, None])[..., None]  # [n, c, 1]
    states = jnp.where(slot, obs[:, None], w.states)
    actions = jnp.where(slot, raw[:, None], w.actions)
    reward = w.reward + step_r
    count = w.count + 1
    ended = (count >= h.c) | (nxt.done > 0)
    buffer = replay.add_masked(
        buffer,
        HighTransition(
            obs=w.obs,
            goal=w.goal,
            reward=h.high_reward_scale * reward,
            next_obs=true_next,
            terminal=terminal,
            states=states,
            actions=actions,
            length=count,
        ),
        ended,
    )
    e = ended[:, None]
    window = Window(
        obs=jnp.where(e, nxt.obs, w.obs),
        goal=jnp.where(e, new_goal, w.goal),
        reward=jnp.where(ended, 0.0, reward),
        states=states,
        actions=actions,
        count=jnp.where(ended, 0, count),
    )
    return buffer, window, ended


def _goal_metrics(h: HIROConfig, obs, goal, true_next, new_goal, ended, r_low, step_r):
    """One seed's diagnostics of the goals and how the low level follows them."""
    at_bound = (jnp.abs(new_goal) >= 0.99 * h.goal_range).astype(jnp.float32)
    on_edge = (  # on the goal set's boundary: a box face, the disc's circle
        jnp.max(at_bound, axis=-1)
        if h.goal_shape == "box"
        else jnp.linalg.norm(new_goal, axis=-1) >= 0.99 * h.goal_range
    )
    return {
        "hiro/goal_distance": -jnp.mean(r_low) / h.low_reward_scale,
        # The window reward at this step's rate: its mean over steps is the mean
        # reward of a full window (a per-window value would read 0 on most steps).
        "hiro/high_reward": h.high_reward_scale * h.c * jnp.mean(step_r),
        "hiro/windows": jnp.sum(ended).astype(jnp.float32),
        "hiro/goal_norm": jnp.mean(jnp.linalg.norm(goal, axis=-1)),
        # Per goal dim (x: along Run's corridor, y: across it), and the fresh goals
        # with |g_i| within 1% of goal_range and on the goal set's boundary (summed
        # over this step's windows: divide by hiro/windows for the fraction).
        "hiro/goal_x": jnp.mean(goal[:, 0]),
        "hiro/goal_y_abs": jnp.mean(jnp.abs(goal[:, 1])),
        "hiro/new_goal_x_at_bound": jnp.sum(ended * at_bound[:, 0]),
        "hiro/new_goal_y_at_bound": jnp.sum(ended * at_bound[:, 1]),
        "hiro/new_goal_on_edge": jnp.sum(ended * on_edge),
        # How well the low level follows: cos(goal, this step's xy displacement).
        "hiro/goal_alignment": jnp.mean(
            _cosine(goal, true_next[:, :GOAL_DIMS] - obs[:, :GOAL_DIMS])
        ),
    }


def _record(h: HIROConfig, s: HIROState, raw, correction, nxt, new_goal):
    """One seed's bookkeeping of a step: the low transitions, the windows and the
    goals (the fresh one where a window ended, else the goal transition)."""
    obs, goal = s.env.obs, s.goal
    true_next = nxt.info["final_obs"]
    terminal = nxt.done * (1.0 - nxt.info["truncation"])
    low_buffer, next_goal, r_low = _store_low(
        h, s.low_buffer, obs, goal, raw, true_next, terminal
    )
    step_r = nxt.reward - h.eta * correction
    high_terminal = terminal if h.high_bootstraps_truncation else nxt.done
    high_buffer, window, ended = _advance_windows(
        h, s.high_buffer, s.window, obs, raw, step_r, nxt, true_next, high_terminal, new_goal
    )
    goal_next = jnp.where(ended[:, None], new_goal, next_goal)
    metrics = _goal_metrics(h, obs, goal, true_next, new_goal, ended, r_low, step_r)
    return low_buffer, high_buffer, goal_next, window, metrics


def _explore_low(run: _Run, s: HIROState, t, keys):
    """Every seed's raw low actions: uniform during warm-up, then mu_lo(s, g) + noise."""
    low, h = run.algo.low, run.algo.cfg
    return jax.lax.cond(
        t < run.warm_low,
        lambda kk: jax.vmap(lambda q: low.random_action(q, (run.n_envs,)))(kk),
        lambda kk: jax.vmap(
            lambda a, o, g, q: low.explore(a, low_observation(o, g, h.low_sees_xy), q)
        )(s.low, s.env.obs, s.goal, kk),
        keys,
    )


def _explore_goals(run: _Run, s: HIROState, obs, t, keys):
    """Every seed's next goals (used where a window ends, at a restart too): uniform
    during the high level's warm-up, then mu_hi(s) + noise."""
    high = run.algo.high
    return run.algo.goal(
        jax.lax.cond(
            t < run.warm_high,
            lambda kk: jax.vmap(lambda q: high.random_action(q, (run.n_envs,)))(kk),
            lambda kk: jax.vmap(high.explore)(s.high, obs, kk),
            keys,
        )
    )


def _update_levels(run: _Run, s: HIROState, low_buffer, high_buffer, t, k_low, k_high):
    """Every seed's level updates of a step: the low level after its warm-up, the
    high level on the last step of every c after its own (on the updated low actor)."""
    n_seeds = k_low.shape[0]
    c = run.algo.cfg.c
    zeros = lambda names: {n: jnp.zeros((n_seeds,)) for n in names}
    agent_low, low_m = jax.lax.cond(
        t >= run.warm_low,
        lambda a, b, kk: jax.vmap(
            functools.partial(_learn_low, run), in_axes=(0, 0, 0, None)
        )(a, b, kk, t),
        lambda a, b, kk: (a, zeros(_LOW_METRICS)),
        s.low,
        low_buffer,
        k_low,
    )
    agent_high, high_m = jax.lax.cond(
        (t >= run.warm_high) & (t % c == c - 1),
        lambda a, lp, b, kk: jax.vmap(
            functools.partial(_learn_high, run), in_axes=(0, 0, 0, 0, None)
        )(a, lp, b, kk, t),
        lambda a, lp, b, kk: (a, zeros(_HIGH_METRICS)),
        s.high,
        agent_low.actor,
        high_buffer,
        k_high,
    )
    return agent_low, agent_high, low_m, high_m


def _real_step(run: _Run, s: HIROState, t: jax.Array) -> tuple[HIROState, dict]:
    """One trainer step of every seed: act, shield, step the envs, record, learn."""
    keys = jax.vmap(lambda key: jax.random.split(key, 5))(s.key)
    key, k_act, k_goal, k_low, k_high = (keys[:, i] for i in range(5))
    raw = _explore_low(run, s, t, k_act)
    # SAFETY LAYER (safe-HIRO): execute a*, keep the raw a for learning.
    executed, correction, safety_m = run.shield.apply(
        s.env.obs, s.env.info["constraints"], raw
    )
    # ENV STEP. done = 1 on an episode's last step; obs is then the restart and
    # info["final_obs"] the true next observation.
    nxt = step_envs(run.venv, s.env, executed)
    new_goal = _explore_goals(run, s, nxt.obs, t, k_goal)
    low_buffer, high_buffer, goal, window, hiro_m = jax.vmap(
        functools.partial(_record, run.algo.cfg)
    )(s, raw, correction, nxt, new_goal)
    agent_low, agent_high, low_m, high_m = _update_levels(
        run, s, low_buffer, high_buffer, t, k_low, k_high
    )
    state = HIROState(
        env=nxt,
        low=agent_low,
        high=agent_high,
        low_buffer=low_buffer,
        high_buffer=high_buffer,
        goal=goal,
        window=window,
        key=key,
    )
    return state, step_metrics(nxt, safety_m, low_m, high_m, hiro_m)


ALGORITHM = Algorithm(
    "hiro",
    HIROConfig,
    make_train,
    validate,
    warmup=lambda h: max(h.low.warmup_steps, h.high.warmup_steps),
    # the high level updates every c steps, its actor every policy_delay of those
    periods=lambda h: (h.c, h.low.policy_delay, h.c * h.high.policy_delay),
    policy=evaluation_policy,
)
