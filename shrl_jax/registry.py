"""The registry on top of the algorithms: every algorithm and env by name, the run config
built from them, and `make_train`.

    trainer = make_train(cfg, env)
    state = jax.vmap(trainer.init)(keys)                 # per-seed states stacked over seeds
    state, metrics = trainer.chunk(state, t0)           # chunk_iterations steps, all seeds
    state, metrics = trainer.train(keys)                # the whole run in one scan (tests)

Each algorithm module exports `ALGORITHM` (`shrl_jax.loop.Algorithm`) and never imports
this module; `safe_x` is `x` with an enabled `shrl_jax.safety.shield.Shield` between its
policy and the env. Adding an algorithm is its module and its `ALGORITHM` in `ALGORITHMS`
below: the run config gets its `<name>.` keys from it.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp

import envs_mjx
from shrl_jax import params, probe_envs
from shrl_jax.algos import cpo, hiro, lagrangian, ppo, td3, trpo
from shrl_jax.loop import Algorithm, LoopConfig, Trainer
from shrl_jax.safety import shield as shield_lib
from shrl_jax.safety.shield import SafetyConfig, Shield

ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        td3.ALGORITHM,
        trpo.ALGORITHM,
        hiro.ALGORITHM,
        ppo.ALGORITHM,
        lagrangian.TRPO_LAG,
        lagrangian.PPO_LAG,
        cpo.ALGORITHM,
    )
}
"""Every algorithm by its `algo=` name (without the safe_ prefix)."""
ALGOS: tuple[str, ...] = tuple(
    name for base in ALGORITHMS for name in (base, shield_lib.SAFE_PREFIX + base)
)
"""Every algorithm name the CLI accepts: each registered one and its safe_ variant."""

# ----------------------------------------------------------------------------- envs
_ENVS: dict[str, Callable[[str], object]] = {}
_TEST_ENVS: dict[str, Callable[[str], object]] = {}
TEST_ENVS_VAR = "SHRL_TEST_ENVS"
"""Set to 1 (the test suite does) to make the test envs valid `env=` values."""


def register_env(name: str, make: Callable[[str, str], object], test_only: bool = False):
    """Makes `make(preset, physics) -> brax Env` the env `name`; a test-only env (a probe
    with known values) is a valid `env=` only where SHRL_TEST_ENVS=1. The tasks
    (`envs_mjx.register_task`) need no line here: every registered task is an env."""
    (_TEST_ENVS if test_only else _ENVS)[name] = make


def env_names() -> tuple[str, ...]:
    """The valid `env=` values: the registered tasks (`envs_mjx.task_names`, read now),
    the envs registered here, and the test envs where they are enabled."""
    tests = tuple(_TEST_ENVS) if os.environ.get(TEST_ENVS_VAR) == "1" else ()
    return (*envs_mjx.task_names(), *_ENVS, *tests)


for _probe in probe_envs.PROBE_NAMES:
    register_env(_probe, lambda preset, physics, name=_probe: probe_envs.make_probe(name), True)


# ---------------------------------------------------------------------- run config
@dataclasses.dataclass(frozen=True)
class RunSettings(LoopConfig):
    """What every run has besides its algorithm's config: the task, the seeds, the
    loop (`LoopConfig`'s fields), the safety layer, and where it is stored."""

    env: str = "ball_run"
    """Task: ball_circle, ball_run, car_run (or any task registered with envs_mjx)."""
    algo: str = "td3"
    """Algorithm: td3, hiro, trpo, ppo, trpo_lag, ppo_lag, cpo, or safe_ + one of them."""
    preset: str = "original"
    """Benchmark version of the task: original (the paper's) or bsg14 (PyPI 1.4.0)."""
    physics: str = "auto"
    """Physics backend: auto (MuJoCo C on a CPU, MJX elsewhere), mujoco or mjx."""
    seed: int = 0
    """First seed; the run trains seeds seed, seed+1, ..., seed+seeds-1."""
    seeds: int = 1
    """Number of seeds trained together (vmapped, sharded over devices)."""
    keep_checkpoints: int = 3
    """How many of the latest checkpoints to keep."""
    checkpoint_s: float = 300.0
    """Least seconds between checkpoints (0: after every chunk); the last chunk is always
    saved (saving a full replay buffer is slow beside a chunk)."""
    out: str = ""
    """Run directory (default: runs/<env>__<algo>__<seed>__<time>)."""
    resume: bool = False
    """Continue the run in `out` from its last checkpoint."""
    overwrite: bool = False
    """Replace an existing run directory."""
    wandb: bool = False
    """Also log to Weights & Biases, one wandb run per seed (the wandb extra)."""
    wandb_project: str = "shrl-jax"
    """The wandb project of wandb=true."""
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    """The safety layer of the safe_* algorithms."""

    @property
    def loop(self) -> LoopConfig:
        """The run's length and chunking, what the trainer loop sees of it."""
        return LoopConfig(steps=self.steps, num_envs=self.num_envs, chunk_steps=self.chunk_steps)


RunConfig = dataclasses.make_dataclass(
    "RunConfig",
    [(a.name, a.config, dataclasses.field(default_factory=a.config)) for a in ALGORITHMS.values()],
    bases=(RunSettings,),
    frozen=True,
)
RunConfig.__module__ = __name__
RunConfig.__doc__ = (
    "One training run: `RunSettings` and, under each algorithm's name, its config."
)


OPTIONAL_SECTIONS: tuple[str, ...] = (*ALGORITHMS, "safety")
"""The RunConfig sections that only some algorithms read: each algorithm's own config,
and the safety layer's (the safe_ algorithms')."""


def sections_of(algo: str) -> tuple[str, ...]:
    """The optional sections `algo` reads: its algorithm's config, and for a safe_
    algorithm the safety layer's. The run's help, config.json and the CLI hold only
    these (besides `RunSettings`' own fields)."""
    name = get_algo(algo).name
    return (name, "safety") if shield_lib.is_safe(algo) else (name,)


def foreign_key(key: str, algo: str) -> str | None:
    """Why the dotted `key` is not an option of `algo` (one line), or None if it is."""
    section = key.partition(".")[0]
    if "." not in key or section not in OPTIONAL_SECTIONS or section in sections_of(algo):
        return None
    if section == "safety":
        return (f"{key} sets the safety layer, which algo={algo} does not have "
                f"(its safe_ variant does: algo={shield_lib.SAFE_PREFIX}{algo})")
    return (f"{key} is an option of {section}, not of algo={algo} (its options are "
            f"{get_algo(algo).name}.*)")


def config_dict(cfg) -> dict:
    """`cfg` as config.json holds it: `configs.to_dict` without the sections its
    algorithm does not read (`sections_of`); `configs.from_dict` fills them with their
    defaults, so a config.json that holds every section (written before) reads the same."""
    from shrl_jax import configs

    own = sections_of(cfg.algo)
    return {k: v for k, v in configs.to_dict(cfg).items()
            if k not in OPTIONAL_SECTIONS or k in own}


# Fields that say where and how a run is stored, not what is trained.
RUN_CONTROL_FIELDS = ("out", "resume", "overwrite", "keep_checkpoints", "checkpoint_s",
                      "wandb", "wandb_project")


def validate(cfg: RunConfig) -> None:
    """Raises ValueError (one line) for a config the trainer cannot run."""
    for name in ("seeds", "steps", "num_envs", "chunk_steps", "keep_checkpoints"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be at least 1, got {getattr(cfg, name)}")
    if not cfg.checkpoint_s >= 0:
        raise ValueError(f"checkpoint_s must be at least 0, got {cfg.checkpoint_s}")
    if cfg.steps % cfg.num_envs:
        raise ValueError(
            f"steps ({cfg.steps}) must be a multiple of num_envs ({cfg.num_envs})"
        )
    if cfg.algo not in ALGOS:
        raise ValueError(f"unknown algo {cfg.algo!r}; valid: {', '.join(ALGOS)}")
    if cfg.env not in env_names():
        raise ValueError(f"unknown env {cfg.env!r}; valid: {', '.join(env_names())}")
    if cfg.physics not in envs_mjx.BACKENDS:
        raise ValueError(
            f"unknown physics {cfg.physics!r}; valid: {', '.join(envs_mjx.BACKENDS)}"
        )
    shield_lib.check_task(cfg.algo, cfg.env)
    shield_lib.validate(cfg.safety)
    spec = get_algo(cfg.algo)
    spec.validate(cfg.loop, getattr(cfg, spec.name))


def get_algo(algo: str) -> Algorithm:
    """The registered algorithm behind `algo` (td3 for safe_td3, ...)."""
    return ALGORITHMS[shield_lib.base_algo(algo)]


def run_defaults(algo: str, env_name: str, preset: str = "original") -> dict:
    """The dotted RunConfig keys that `algo=` sets for `env=` and `preset=` (before
    the user's)."""
    return params.run_defaults(get_algo(algo).name, env_name, preset)


def make_train(cfg: RunConfig, env, shield: Shield | None = None, log=None) -> Trainer:
    """The trainer of `cfg` on `env` (a brax Env). The shield defaults to the one the
    algorithm name asks for (`shield.make_shield`: safe_* loads the cost model)."""
    validate(cfg)
    if shield is None:
        shield = shield_lib.make_shield(cfg, env, log=log)
    spec = get_algo(cfg.algo)
    return spec.make_train(cfg.loop, getattr(cfg, spec.name), env, shield)


def make_env(cfg: RunConfig):
    """The env named by cfg.env (a brax Env)."""
    names = env_names()
    if cfg.env not in names:
        raise ValueError(f"unknown env {cfg.env!r}; valid: {', '.join(names)}")
    if cfg.env in envs_mjx.task_names():
        return envs_mjx.make(cfg.env, cfg.preset, backend=cfg.physics)
    return {**_ENVS, **_TEST_ENVS}[cfg.env](cfg.preset, cfg.physics)


def seed_keys(cfg: RunConfig) -> jax.Array:
    """One key per seed: jax.random.key(seed + i)."""
    return jax.vmap(jax.random.key)(cfg.seed + jnp.arange(cfg.seeds, dtype=jnp.uint32))
