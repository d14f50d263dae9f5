"""Three Bullet-Safety-Gym tasks in MuJoCo, jit-compiled and batched: ball_circle, ball_run,
car_run, and any task registered beside them (`envs_mjx.registry`: one `TaskSpec` per task).
The physics runs as MJX or, on a CPU by default, as MuJoCo C (`physics.py`).

    env = envs_mjx.make("ball_run")                  # preset "original" (the paper's version)
    env = envs_mjx.make("car_run", preset="bsg14")   # PyPI 1.4.0 timing
    env = envs_mjx.make("car_run", backend="mjx")    # MJX on any device
    state = env.reset(jax.random.key(0)); state = env.step(state, action)

`ENV_NAMES` and `PRESET_NAMES` are read from the registry whenever they are read
(`envs_mjx.ENV_NAMES`; a `from envs_mjx import ENV_NAMES` holds the tasks of that moment).
"""

from __future__ import annotations

import dataclasses

# First: linear algebra that cannot wedge XLA's CPU thread pool (docs/hangs.md), then
# mujoco.mjx before brax or anything else imports it and prints the warp noise.
from envs_mjx import _runtime  # noqa: F401  isort: skip
from envs_mjx._mjx import mjx  # noqa: F401  isort: skip
from envs_mjx.env import EnvConfig, SafetyEnv
from envs_mjx.physics import BACKENDS, resolve_backend
from envs_mjx.registry import (
    PRESETS,
    SafeBand,
    TaskSpec,
    get_task,
    preset_names,
    register_task,
    task_names,
    unregister_task,
)

_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig))


def __getattr__(name: str):
    # ENV_NAMES and PRESET_NAMES follow the registry (a task registered after this
    # package was imported is in them).
    if name == "ENV_NAMES":
        return task_names()
    if name == "PRESET_NAMES":
        return preset_names()
    raise AttributeError(f"module 'envs_mjx' has no attribute {name!r}")


def make(name: str, preset: str = "original", backend: str = "auto", **overrides) -> SafetyEnv:
    """Builds a task. `backend`: the physics (`BACKENDS`: auto = MuJoCo C on a CPU, MJX
    elsewhere). `overrides` replace fields of its EnvConfig (dt, episode_length, n_substeps)."""
    spec = get_task(name)
    if preset not in spec.presets:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(spec.presets)}")
    unknown = sorted(set(overrides) - set(_CONFIG_FIELDS))
    if unknown:
        raise ValueError(
            f"unknown env option {unknown[0]!r}; valid: {', '.join(_CONFIG_FIELDS)}"
        )
    config = dataclasses.replace(spec.presets[preset], **overrides)
    if not config.dt > 0:
        raise ValueError(f"dt must be > 0, got {config.dt}")
    if config.episode_length < 1:
        raise ValueError(f"episode_length must be >= 1, got {config.episode_length}")
    return SafetyEnv(name, config, resolve_backend(backend))


__all__ = ["BACKENDS", "ENV_NAMES", "PRESETS", "PRESET_NAMES", "EnvConfig", "SafeBand",
           "SafetyEnv", "TaskSpec", "get_task", "make", "preset_names", "register_task",
           "task_names", "unregister_task"]
