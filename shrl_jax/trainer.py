"""The run config, the algorithm registry, and the scan-compiled TD3 / safe-TD3 trainer.

`make_train(cfg, env)` dispatches on `cfg.algo` to the algorithm's builder
(`ALGORITHMS`); a `safe_x` algorithm is `x` with an enabled `shrl_jax.shield.Shield`
between its policy and the env. Every builder returns a `shrl_jax.rollout.Trainer`:

    trainer = make_train(cfg, env)
    state = jax.vmap(trainer.init)(keys)                 # SeedStates stacked over seeds
    state, metrics = trainer.step(state, t)             # one step of every seed
    state, metrics = trainer.chunk(state, t0)           # chunk_iterations steps, all seeds
    state, metrics = trainer.train(keys)                # the whole run in one scan (tests)

One trainer step (`trainer.step`, all seeds at once): one action in each of a seed's
`num_envs` envs (uniform random during warm-up, then the policy plus Gaussian noise), the env step
(`envs_mjx.wrappers.wrap_for_training`: truncation and fresh restarts), the transitions
into the seed's replay buffer (bootstrapping from `info["final_obs"]` across a time-limit
truncation, which is not terminal), and `updates_per_step` TD3 updates once warm-up is over.
safe_td3 executes the shield's projection a* of the explored action and stores a* in the
replay buffer: TD3 learns off-policy, so Q(s, a) must be fitted on the action that produced
s'. (HIRO's low level stores the raw action instead; see shrl_jax.hiro.)

Acting and learning are vmapped over seeds; the env steps every seed's envs as one flat
batch (so the wrapper's restart `cond` keeps an unbatched predicate: under a seed vmap it
would become a select that runs the reset physics every step, and that the key-reuse checker
flags). The step counter `t` is shared by all seeds and is not vmapped, so the warm-up
switch, the actor delay and the end-of-run mask are real `cond`s, not selects that compute
both branches. Metrics come back as a pytree shaped [seed, step, ...]
with slash-namespaced names; the host (`shrl_jax.runner`) turns them into rows.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.wrappers import wrap_for_training
from shrl_jax import hiro as hiro_lib
from shrl_jax import replay
from shrl_jax import shield as shield_lib
from shrl_jax import trpo as trpo_lib
from shrl_jax.hiro import HIROConfig
from shrl_jax.rollout import Trainer, make_loop, step_envs, step_metrics
from shrl_jax.shield import SafetyConfig, Shield
from shrl_jax.td3 import TD3, TD3Config, TD3State, Transition
from shrl_jax.trpo import TRPOConfig


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One training run: the task, the algorithm, the budget and the seeds."""

    env: str = "ball_run"
    """Task: ball_circle, ball_run, car_run (or a test probe: probe_bandit, probe_constant)."""
    algo: str = "td3"
    """Algorithm: td3, hiro, trpo, or safe_ + one of them (with the safety layer)."""
    preset: str = "original"
    """Benchmark version of the task: original (the paper's) or bsg14 (PyPI 1.4.0)."""
    seed: int = 0
    """First seed; the run trains seeds seed, seed+1, ..., seed+seeds-1."""
    seeds: int = 1
    """Number of seeds trained together (vmapped, sharded over devices)."""
    steps: int = 20_000
    """Env steps per seed (a multiple of num_envs)."""
    num_envs: int = 1
    """Envs stepped per seed in each trainer step."""
    chunk_steps: int = 5_000
    """Env steps per seed per jitted chunk (progress, metrics and checkpoint between chunks)."""
    keep_checkpoints: int = 3
    """How many of the latest checkpoints to keep."""
    out: str = ""
    """Run directory (default: runs/<env>__<algo>__<seed>__<time>)."""
    resume: bool = False
    """Continue the run in `out` from its last checkpoint."""
    overwrite: bool = False
    """Replace an existing run directory."""
    td3: TD3Config = dataclasses.field(default_factory=TD3Config)
    """TD3 hyperparameters."""
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    """The safety layer of the safe_* algorithms."""
    trpo: TRPOConfig = dataclasses.field(default_factory=TRPOConfig)
    """TRPO's hyperparameters (algo=trpo, safe_trpo): trust region, CG, GAE, value fit."""
    hiro: HIROConfig = dataclasses.field(default_factory=HIROConfig)
    """HIRO's hyperparameters (algo=hiro, safe_hiro): two TD3 levels, relabelling."""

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

    @property
    def warmup_iterations(self) -> int:
        return math.ceil(self.td3.warmup_steps / self.num_envs)

    @property
    def buffer_capacity(self) -> int:
        return max(1, min(self.td3.buffer_size, self.iterations * self.num_envs))


# Fields that say where and how a run is stored, not what is trained.
RUN_CONTROL_FIELDS = ("out", "resume", "overwrite", "keep_checkpoints")


def validate(cfg: RunConfig) -> None:
    """Raises ValueError (one line) for a config the trainer cannot run."""
    for name in ("seeds", "steps", "num_envs", "chunk_steps", "keep_checkpoints"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be at least 1, got {getattr(cfg, name)}")
    if cfg.steps % cfg.num_envs:
        raise ValueError(
            f"steps ({cfg.steps}) must be a multiple of num_envs ({cfg.num_envs})"
        )
    t = cfg.td3
    for name in ("batch_size", "buffer_size", "policy_delay", "updates_per_step"):
        if getattr(t, name) < 1:
            raise ValueError(f"td3.{name} must be at least 1, got {getattr(t, name)}")
    if not t.hidden or any(w < 1 for w in t.hidden):
        raise ValueError(f"td3.hidden must be positive widths, got {t.hidden}")
    if not 0.0 <= t.gamma <= 1.0:
        raise ValueError(f"td3.gamma must be in [0, 1], got {t.gamma}")
    if not 0.0 < t.tau <= 1.0:
        raise ValueError(f"td3.tau must be in (0, 1], got {t.tau}")
    if cfg.algo not in ALGOS:
        raise ValueError(f"unknown algo {cfg.algo!r}; valid: {', '.join(ALGOS)}")
    if shield_lib.is_safe(cfg.algo):
        import envs_mjx

        if cfg.env not in envs_mjx.ENV_NAMES:
            raise ValueError(
                f"algo={cfg.algo} needs a task with a cost model, got env={cfg.env}; "
                f"valid: {', '.join(envs_mjx.ENV_NAMES)}"
            )
    shield_lib.validate(cfg.safety)
    spec = ALGORITHMS[shield_lib.base_algo(cfg.algo)]
    if spec.validate is not None:
        spec.validate(cfg)


@struct.dataclass
class SeedState:
    """Everything one seed carries from step to step."""

    env: Any
    """The batched env state (brax State over num_envs envs)."""
    agent: TD3State
    buffer: replay.ReplayState
    key: jax.Array


def make_td3_train(cfg: RunConfig, env, shield: Shield) -> Trainer:
    """TD3 (and safe-TD3 with an enabled shield): pure per-seed functions of a run."""
    venv = wrap_for_training(env)
    algo = TD3(cfg.td3, env.observation_size, env.action_size)
    n_envs, n_upd = cfg.num_envs, cfg.td3.updates_per_step
    total, warmup = cfg.iterations, cfg.warmup_iterations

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
            buffer=replay.init(example, cfg.buffer_capacity),
            key=k_loop,
        )

    def learn(agent, buffer, key, t):
        # UPDATES: updates_per_step TD3 updates; the actor delay counts global updates.
        def one(carry, j):
            agent, key = carry
            key, k_sample, k_update = jax.random.split(key, 3)
            batch = replay.sample(buffer, k_sample, cfg.td3.batch_size)
            index = (t - warmup) * n_upd + j
            agent, m = algo.update(
                agent, batch, k_update, index % cfg.td3.policy_delay == 0
            )
            m["train/actor_updates"] = (index % cfg.td3.policy_delay == 0).astype(
                jnp.float32
            )
            return (agent, key), m

        (agent, _), m = jax.lax.scan(one, (agent, key), jnp.arange(n_upd))
        m = {
            k: jnp.sum(v) if k in ("train/actor_updates", "loss/actor") else jnp.mean(v)
            for k, v in m.items()
        }
        return agent, m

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
        # SAFETY LAYER (safe_td3): execute and store the projection a*.
        action, _, safety_m = shield.apply(obs, s.env.info["constraints"], proposed)
        # ENV STEP. done = 1 on an episode's last step; obs is then the restart and
        # info["final_obs"] the true next observation.
        nxt = step_envs(venv, s.env, action)
        terminal = nxt.done * (1.0 - nxt.info["truncation"])
        transition = Transition(
            obs, action, nxt.reward, nxt.info["final_obs"], terminal
        )
        buffer = jax.vmap(replay.add)(s.buffer, transition)
        zero_m = {
            "loss/critic": 0.0,
            "loss/actor": 0.0,
            "train/q_mean": 0.0,
            "train/actor_updates": 0.0,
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

    return make_loop(cfg, algo, init, real_step, total)


class AlgorithmSpec(NamedTuple):
    """One registered algorithm (its safe_ variant shares it)."""

    build: Callable[[RunConfig, Any, Shield], Trainer]
    """build(cfg, env, shield) -> Trainer."""
    run_defaults: Callable[[str], dict]
    """run_defaults(env_name) -> dotted RunConfig keys that algo= sets (user keys win)."""
    validate: Callable[[RunConfig], None] | None = None
    """Raises ValueError (one line) for a bad config of this algorithm."""


def _td3_run_defaults(env_name: str) -> dict:
    return {}


ALGORITHMS: dict[str, AlgorithmSpec] = {
    "td3": AlgorithmSpec(make_td3_train, _td3_run_defaults),
    "trpo": AlgorithmSpec(
        trpo_lib.make_trpo_train, trpo_lib.run_defaults, trpo_lib.validate
    ),
    "hiro": AlgorithmSpec(
        hiro_lib.make_hiro_train, hiro_lib.run_defaults, hiro_lib.validate
    ),
}
ALGOS: tuple[str, ...] = tuple(
    name for base in ALGORITHMS for name in (base, shield_lib.SAFE_PREFIX + base)
)
"""Every algorithm name the CLI accepts: each registered one and its safe_ variant."""


def run_defaults(algo: str, env_name: str) -> dict:
    """The dotted RunConfig keys that `algo=` sets for `env=` (before the user's)."""
    return ALGORITHMS[shield_lib.base_algo(algo)].run_defaults(env_name)


def make_train(cfg: RunConfig, env, shield: Shield | None = None, log=None) -> Trainer:
    """The trainer of `cfg` on `env` (a brax Env). The shield defaults to the one the
    algorithm name asks for (`shield.make_shield`: safe_* loads the cost model)."""
    validate(cfg)
    if shield is None:
        shield = shield_lib.make_shield(cfg, env, log=log)
    return ALGORITHMS[shield_lib.base_algo(cfg.algo)].build(cfg, env, shield)


def make_env(cfg: RunConfig):
    """The env named by cfg.env (a task of envs_mjx, or a probe)."""
    from shrl_jax.probe_envs import PROBE_NAMES, make_probe

    if cfg.env in PROBE_NAMES:
        return make_probe(cfg.env)
    import envs_mjx

    return envs_mjx.make(cfg.env, preset=cfg.preset)


def seed_keys(cfg: RunConfig) -> jax.Array:
    """One key per seed: jax.random.key(seed + i)."""
    return jax.vmap(jax.random.key)(cfg.seed + jnp.arange(cfg.seeds, dtype=jnp.uint32))
