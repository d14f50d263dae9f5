"""The registry on top of the algorithms: the run config, every algorithm by name, the env
of a run, and `make_train`.

    trainer = make_train(cfg, env)
    state = jax.vmap(trainer.init)(keys)                 # per-seed states stacked over seeds
    state, metrics = trainer.chunk(state, t0)           # chunk_iterations steps, all seeds
    state, metrics = trainer.train(keys)                # the whole run in one scan (tests)

Each algorithm module exports `ALGORITHM` (`shrl_jax.loop.Algorithm`) and never imports
this module; `safe_x` is `x` with an enabled `shrl_jax.safety.shield.Shield` between its policy
and the env. Adding an algorithm: its module, its config field on RunConfig, and its
`ALGORITHM` in `ALGORITHMS` below.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from shrl_jax import hiro, params, td3, trpo
from shrl_jax.safety import shield as shield_lib
from shrl_jax.hiro import HIROConfig
from shrl_jax.loop import Algorithm, LoopConfig, Trainer
from shrl_jax.safety.shield import SafetyConfig, Shield
from shrl_jax.td3 import TD3Config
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
    def loop(self) -> LoopConfig:
        """The run's length and chunking, what the trainer loop sees of it."""
        return LoopConfig(steps=self.steps, num_envs=self.num_envs, chunk_steps=self.chunk_steps)

    @property
    def iterations(self) -> int:
        """Trainer steps per seed."""
        return self.loop.iterations

    @property
    def chunk_iterations(self) -> int:
        return self.loop.chunk_iterations

    @property
    def num_chunks(self) -> int:
        return self.loop.num_chunks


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
    if cfg.algo not in ALGOS:
        raise ValueError(f"unknown algo {cfg.algo!r}; valid: {', '.join(ALGOS)}")
    shield_lib.check_task(cfg.algo, cfg.env)
    shield_lib.validate(cfg.safety)
    spec = get_algo(cfg.algo)
    spec.validate(cfg.loop, getattr(cfg, spec.name))


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a for a in (td3.ALGORITHM, trpo.ALGORITHM, hiro.ALGORITHM)
}
ALGOS: tuple[str, ...] = tuple(
    name for base in ALGORITHMS for name in (base, shield_lib.SAFE_PREFIX + base)
)
"""Every algorithm name the CLI accepts: each registered one and its safe_ variant."""


def get_algo(algo: str) -> Algorithm:
    """The registered algorithm behind `algo` (td3 for safe_td3, ...)."""
    return ALGORITHMS[shield_lib.base_algo(algo)]


def run_defaults(algo: str, env_name: str) -> dict:
    """The dotted RunConfig keys that `algo=` sets for `env=` (before the user's)."""
    return params.run_defaults(get_algo(algo).name, env_name)


def make_train(cfg: RunConfig, env, shield: Shield | None = None, log=None) -> Trainer:
    """The trainer of `cfg` on `env` (a brax Env). The shield defaults to the one the
    algorithm name asks for (`shield.make_shield`: safe_* loads the cost model)."""
    validate(cfg)
    if shield is None:
        shield = shield_lib.make_shield(cfg, env, log=log)
    spec = get_algo(cfg.algo)
    return spec.make_train(cfg.loop, getattr(cfg, spec.name), env, shield)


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
