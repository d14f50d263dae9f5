"""The one scan-compiled trainer loop every algorithm shares: its config (`LoopConfig`), the
contract of an algorithm module (`Algorithm`), the `Trainer` it builds, env stepping, episode
metrics and the scan around an algorithm's step.

An algorithm supplies two pure functions and gets a `Trainer` from `make_loop`:

    init(key) -> one seed's state                     (the runner vmaps it over seed keys)
    real_step(states, t) -> (states, metrics)         (all seeds at once, t unbatched)

`t` is the trainer-step counter (one trainer step = one action in each of a seed's
`loop.num_envs` envs). It is shared by all seeds and never vmapped, so an algorithm's
`cond`s on it (warm-up, update schedules) stay real branches under the seed vmap instead of
selects that compute both sides.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.extend.core as jax_core
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """How long a run is and how it is cut into jitted chunks (per seed)."""

    steps: int = 20_000
    """Env steps per seed (a multiple of num_envs)."""
    num_envs: int = 1
    """Envs stepped per seed in each trainer step."""
    chunk_steps: int = 5_000
    """Env steps per seed per jitted chunk."""

    @property
    def iterations(self) -> int:
        """Trainer steps per seed."""
        return self.steps // self.num_envs

    @property
    def chunk_iterations(self) -> int:
        return max(1, min(self.iterations, math.ceil(self.chunk_steps / self.num_envs)))

    @property
    def num_chunks(self) -> int:
        return math.ceil(self.iterations / self.chunk_iterations)


class Policy(NamedTuple):
    """A trained agent's deterministic policy for evaluation, for one env:
    `init(obs) -> carry`, then `act(carry, obs) -> (raw action, carry)` each step (the
    carry: what a policy remembers between steps, e.g. HIRO's goal)."""

    init: Callable[[jax.Array], Any]
    act: Callable[[Any, jax.Array], tuple[jax.Array, Any]]


def stateless(action_of: Callable[[jax.Array], jax.Array]) -> Policy:
    """The Policy of a memoryless action_of(obs)."""
    return Policy(init=lambda obs: (), act=lambda carry, obs: (action_of(obs), carry))


def _no_warmup(config) -> int:
    return 0


def _no_periods(config) -> tuple[int, ...]:
    return ()


class Algorithm(NamedTuple):
    """What an algorithm module exports (as `ALGORITHM`) for the registry; its safe_
    variant is the same algorithm with an enabled shield."""

    name: str
    """The `algo=` name; the run config holds the algorithm's config under it."""
    config: type
    """Its config dataclass (the run config's `<name>.` keys)."""
    make_train: Callable[..., Any]
    """make_train(loop, config, env, shield) -> Trainer."""
    validate: Callable[[LoopConfig, Any], None]
    """validate(loop, config): raises ValueError (one line) for a config it cannot run."""
    warmup: Callable[[Any], int] = _no_warmup
    """warmup(config): env steps per seed before its first update (random actions)."""
    periods: Callable[[Any], tuple[int, ...]] = _no_periods
    """periods(config): its update periods in trainer steps (a whole number of each
    makes a chunk that any other chunk of the run costs the same as)."""
    policy: Callable[[Any, Any], Policy] | None = None
    """policy(trainer.algo, one seed's state) -> its deterministic `Policy`."""


class Trainer(NamedTuple):
    cfg: LoopConfig
    """The loop config."""
    algo: Any
    """The algorithm object (e.g. `shrl_jax.algos.td3.TD3`), for tests and benchmarks."""
    init: Callable[[jax.Array], Any]
    """init(key) -> one seed's state (vmap it over seed keys)."""
    step: Callable[[Any, jax.Array], tuple[Any, dict]]
    """step(states, t) -> (states, metrics [seed, ...]) for all seeds (states batched)."""
    chunk: Callable[[Any, jax.Array], tuple[Any, dict]]
    """chunk(states, t0) -> loop.chunk_iterations steps; metrics [seed, step, ...]."""
    train: Callable[..., tuple[Any, dict]]
    """train(keys, states=None, t0=0) -> the rest of the run in one scan (tests, small runs)."""


def step_envs(venv, env_state, action: jax.Array):
    """Steps every seed's envs as one flat batch: env_state [seed, env, ...], action
    [seed, env, A] -> the next env state [seed, env, ...].

    Flat, so that the training wrapper's restart `cond` keeps an unbatched predicate:
    under a seed vmap it would become a select that runs the reset physics every step.
    """
    n_seeds, n_envs = action.shape[:2]
    flat = jax.tree.map(lambda x: x.reshape((n_seeds * n_envs,) + x.shape[2:]), env_state)
    nxt = venv.step(flat, action.reshape((n_seeds * n_envs,) + action.shape[2:]))
    return jax.tree.map(lambda x: x.reshape((n_seeds, n_envs) + x.shape[1:]), nxt)


def episode_metrics(nxt) -> dict:
    """The per-episode metrics the runner writes to metrics.csv, each [seed, env].

    Valid where `episode/done` is 1 (the step that ended an episode); brax's
    EpisodeWrapper sums every env metric over the episode (the 0/1 cost, the per-step
    maximum of the continuous constraints and the steps past a wall).
    """
    ep = nxt.info["episode_metrics"]
    return {
        "episode/done": nxt.done,
        "episode/return": ep["sum_reward"],
        "episode/cost": ep["cost"],
        "episode/cost_continuous": ep["cost_continuous"],
        "episode/violation_steps": ep["violation"],
        "episode/length": ep["length"],
    }


ENV_STEP_METRICS = ("train/reward", "train/invalid_action", "train/physics_diverged")
"""The per-step metrics of `step_metrics` that describe the env step itself."""


def is_env_step_metric(key: str) -> bool:
    """True for the metrics `step_metrics` computes from every env step (episode,
    reward, env health, the shield's): never update-time, even where zero by chance."""
    return key in ENV_STEP_METRICS or key.startswith(("episode/", "safety/"))


UPDATES = "train/updates"
"""The update count an algorithm may report each step (1 on steps with an update, 0
elsewhere); `train/updates_<level>` is one level's (e.g. HIRO's `_low`, `_high`)."""


def update_count_key(key: str, keys) -> str | None:
    """The update count `key` is averaged over in a chunk's diagnostics, or None.

    A metric whose name ends in `_<level>` goes with `train/updates_<level>` where the
    algorithm reports that count (HIRO's `train/q_high` updates every c steps); any
    other with `train/updates` where reported; never an env-step metric or a count.
    """
    if key == UPDATES or key.startswith(UPDATES + "_") or is_env_step_metric(key):
        return None
    name = key.rsplit("/", 1)[-1]
    if "_" in name:
        level_count = f"{UPDATES}_{name.rsplit('_', 1)[1]}"
        if level_count in keys:
            return level_count
    return UPDATES if UPDATES in keys else None


def step_metrics(nxt, safety_metrics: dict, *algo_metrics: dict) -> dict:
    """The metrics every algorithm's step reports, each [seed, ...]: the episode metrics
    (`episode_metrics`), the mean reward, the env's health, the shield's per-action
    metrics averaged over each seed's envs, and the algorithm's own (already per seed).

    Health: the fraction of this step's actions that were non-finite (the env replaced
    them by zero) and of physics steps that diverged (the env kept the old state).
    Jitted code cannot raise; these make such failures visible.
    """
    metrics = {
        **episode_metrics(nxt),
        ENV_STEP_METRICS[0]: jnp.mean(nxt.reward, axis=1),
        ENV_STEP_METRICS[1]: jnp.mean(nxt.metrics["invalid_action"], axis=1),
        ENV_STEP_METRICS[2]: jnp.mean(nxt.metrics["physics_diverged"], axis=1),
        **{k: jnp.mean(v, axis=1) for k, v in safety_metrics.items()},
    }
    for extra in algo_metrics:
        metrics.update(extra)
    return metrics


def make_loop(
    loop: LoopConfig,
    algo,
    init: Callable[[jax.Array], Any],
    real_step: Callable[[Any, jax.Array], tuple[Any, dict]],
    total_iterations: int,
) -> Trainer:
    """The `Trainer` around an algorithm's `init` and `real_step` (see the module doc).

    Where the chunks do not divide the run (`total_iterations` is not a multiple of
    `loop.chunk_iterations`), `step` is a no-op once t >= total_iterations, so the last
    chunk keeps the shape of the others; its metrics are then zeros (episode/done 0: no
    rows are written). Where they divide it, no chunk reaches past the run and the step
    is real_step itself: that guard's cond, whose no-op branch passes the whole state
    through, made XLA copy every parameter and optimiser array on every step.
    """

    def guarded_step(states, t: jax.Array):
        # The no-op branch needs the metrics' shapes. Tracing real_step once to a jaxpr
        # and replaying that jaxpr in the taken branch costs one Python trace instead
        # of two (eval_shape + cond each traced the whole step: ~half of a chunk's
        # trace-and-lower time for HIRO, which a persistent-cache hit still pays).
        closed, out_shapes = jax.make_jaxpr(real_step, return_shape=True)(states, t)
        out_tree = jax.tree.structure(out_shapes)
        replay = jax_core.jaxpr_as_fun(closed)

        def run(states, t):
            return jax.tree.unflatten(out_tree, replay(*jax.tree.leaves((states, t))))

        def skip(states, t):
            zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), out_shapes[1])
            return states, zeros

        return jax.lax.cond(t < total_iterations, run, skip, states, t)

    step = guarded_step if total_iterations % loop.chunk_iterations else real_step

    def chunk(states, t0: jax.Array):
        ts = t0 + jnp.arange(loop.chunk_iterations, dtype=jnp.int32)
        states, metrics = jax.lax.scan(step, states, ts)
        return states, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), metrics)

    def train(keys: jax.Array, states=None, t0: int = 0):
        if states is None:
            states = jax.vmap(init)(keys)
        ts = jnp.arange(t0, total_iterations, dtype=jnp.int32)
        states, metrics = jax.lax.scan(step, states, ts)
        return states, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), metrics)

    return Trainer(cfg=loop, algo=algo, init=init, step=step, chunk=chunk, train=train)
