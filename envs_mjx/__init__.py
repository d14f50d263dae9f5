"""Three Bullet-Safety-Gym tasks in MuJoCo, jit-compiled and batched: ball_circle, ball_run,
car_run. The physics runs as MJX or, on a CPU by default, as MuJoCo C (`physics.py`).

    env = envs_mjx.make("ball_run")                  # preset "original" (the paper's version)
    env = envs_mjx.make("car_run", preset="bsg14")   # PyPI 1.4.0 timing
    env = envs_mjx.make("car_run", backend="mjx")    # MJX on any device
    state = env.reset(jax.random.key(0)); state = env.step(state, action)
"""

from __future__ import annotations

import dataclasses

# First: linear algebra that cannot wedge XLA's CPU thread pool (docs/hangs.md), then
# mujoco.mjx before brax or anything else imports it and prints the warp noise.
from envs_mjx import _runtime  # noqa: F401  isort: skip
from envs_mjx._mjx import mjx  # noqa: F401  isort: skip
from envs_mjx.env import PRESETS, TASKS, EnvConfig, SafetyEnv
from envs_mjx.physics import BACKENDS, resolve_backend

ENV_NAMES = tuple(TASKS)
PRESET_NAMES = tuple(PRESETS)
_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig))


def make(name: str, preset: str = "original", backend: str = "auto", **overrides) -> SafetyEnv:
    """Builds a task. `backend`: the physics (`BACKENDS`: auto = MuJoCo C on a CPU, MJX
    elsewhere). `overrides` replace fields of its EnvConfig (dt, episode_length, n_substeps)."""
    if name not in TASKS:
        raise ValueError(f"unknown env {name!r}; valid: {', '.join(ENV_NAMES)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(PRESET_NAMES)}")
    unknown = sorted(set(overrides) - set(_CONFIG_FIELDS))
    if unknown:
        raise ValueError(
            f"unknown env option {unknown[0]!r}; valid: {', '.join(_CONFIG_FIELDS)}"
        )
    config = dataclasses.replace(PRESETS[preset][name], **overrides)
    if not config.dt > 0:
        raise ValueError(f"dt must be > 0, got {config.dt}")
    if config.episode_length < 1:
        raise ValueError(f"episode_length must be >= 1, got {config.episode_length}")
    return SafetyEnv(name, config, resolve_backend(backend))


__all__ = ["BACKENDS", "ENV_NAMES", "PRESET_NAMES", "EnvConfig", "SafetyEnv", "make"]
