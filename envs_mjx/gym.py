"""The MJX tasks as Gymnasium 1.x environments, for learners in NumPy or PyTorch.

`SafetyGymVectorEnv` steps N envs in one jitted, vmapped call with Gymnasium's next-step
autoreset and returns NumPy arrays; `SafetyGymEnv` is one env on the same compiled programs;
`SafetyGymnasiumWrapper` gives Safety-Gymnasium's six-item step. All wrap
`envs_mjx.make(name, preset, backend, **overrides)` and take its keywords; importing this
module registers every task's `TaskSpec.gym_id` with Gymnasium (`shrl/SafetyBallCircle-v0`,
`shrl/SafetyBallRun-v0`, `shrl/SafetyCarRun-v0`, and those of tasks registered later).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, ClassVar

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

import envs_mjx
from envs_mjx import registry
from envs_mjx.env import ACTION_BOUND, COST_METRICS, HEALTH_METRICS, EnvConfig, SafetyEnv

GYM_IDS = registry.View(lambda: {s.gym_id: s.name for s in registry.specs() if s.gym_id})
"""Gymnasium id -> envs_mjx task name, read from the registered tasks (`TaskSpec.gym_id`)."""
STEP_INFO = (*COST_METRICS, "constraints", *HEALTH_METRICS)
"""What every info holds, a reset's and an autoreset step's too: the 0/1 cost, the paper's
continuous cost (the largest constraint), the constraint vector (arctan of the distance past
each wall), and flags for a non-finite action (treated as zero) and a diverged physics solve
(state kept). A reset took no step, so, as its reward, both its costs are 0 (envs_mjx's reset
metrics; not the start's largest constraint, which would add to an episode's summed cost) and
its flags False; its constraints are the start's, which a safety layer needs before the first
action. Same keys every step: `info["cost"]` never raises."""
OBS_BOUND = 1000.0
"""Bullet-Safety-Gym's observation box is +-1000 in every coordinate (a position of 10 km,
a speed of 5 km/s: never reached); Gymnasium's checker warns on an unbounded one."""
_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig))
_OPTIONS = ("name", "preset", "backend", "render_mode", "max_episode_steps", *_CONFIG_FIELDS)


def _make_task(name, preset, backend, render_mode, max_episode_steps, overrides,
               extra=()) -> SafetyEnv:
    """The validated task, from every `envs_mjx.make` keyword (name, preset, backend and the
    EnvConfig fields); every bad argument is a one-line ValueError naming the choices."""
    unknown = sorted(set(overrides) - set(_CONFIG_FIELDS))
    if unknown:
        valid = ", ".join((*_OPTIONS[:2], *extra, *_OPTIONS[2:]))
        raise ValueError(f"unknown option {unknown[0]!r}; valid: {valid}")
    if render_mode is not None:
        raise ValueError(f"render_mode {render_mode!r} is not supported; valid: None")
    task = envs_mjx.make(name, preset, backend, **overrides)
    # As Gymnasium's TimeLimit, which `gymnasium.make(..., max_episode_steps=n)` puts on a
    # single env, n can only end episodes earlier (`episode_length=` sets their length).
    if max_episode_steps is not None and max_episode_steps < task.episode_length:
        overrides = {**overrides, "episode_length": max_episode_steps}
        task = envs_mjx.make(name, preset, backend, **overrides)
    return task


class _Packing:
    """A fixed pytree of arrays as one flat vector per dtype, and back.

    A jitted call pays per argument and per result: the task's state is 93 arrays, which cost
    about 1 ms a step to pass in and out, 20 times the ball's physics. Packed, it is three
    (float32, int32, bool). Leading batch dimensions are kept, so the same packing serves
    one lane under vmap and the batch on the host.
    """

    def __init__(self, example):
        leaves, self.treedef = jax.tree.flatten(example)
        self.specs = [(tuple(x.shape), np.dtype(x.dtype)) for x in leaves]
        self.dtypes = sorted({d for _, d in self.specs}, key=str)

    def pack(self, tree) -> dict:
        leaves = self.treedef.flatten_up_to(tree)
        return {
            d: jnp.concatenate([
                jnp.reshape(x, (-1,)) for x, (_, dx) in zip(leaves, self.specs) if dx == d
            ])
            for d in self.dtypes
        }

    def unpack(self, flat: dict, copy=lambda x: x):
        offset = dict.fromkeys(self.dtypes, 0)
        leaves = []
        for shape, d in self.specs:
            size, start = math.prod(shape), offset[d]
            buf = flat[d]
            leaves.append(copy(buf[..., start:start + size]).reshape(buf.shape[:-1] + shape))
            offset[d] = start + size
        return self.treedef.unflatten(leaves)


@functools.cache
def _programs(name: str, config: EnvConfig, backend: str):
    """The jitted batched reset, step and lane select of one task's physics, on packed state.

    `config` is the task's whole variant (timing, action clipping, the agent's calibration:
    the original preset's car differs from bsg14's in all three) with episode_length 1.
    Shared by every env object with the same physics (task, variant and backend), whatever its
    batch size or episode length (steps are counted on the host): a second env, or
    Gymnasium's SyncVectorEnv of single envs, compiles nothing again. Reset takes one uint32
    seed per lane; outputs come back packed too (one float32 array), with the packings that
    unpack them. A reset's outputs are a step's less the reward (see STEP_INFO).
    """
    env = SafetyEnv(name, config, backend)

    def reset_outputs(seed):
        state = env.reset(jax.random.key(seed))
        out = {"obs": state.obs, "constraints": state.info["constraints"]}
        return state, {**out, **state.metrics}

    def step_outputs(state, action):
        state = env.step(state, action)
        out = {"obs": state.obs, "reward": state.reward, "constraints": state.info["constraints"]}
        return state, {**out, **state.metrics}

    seed = jax.ShapeDtypeStruct((), jnp.uint32)
    action = jax.ShapeDtypeStruct((env.action_size,), jnp.float32)
    state0, reset_out = jax.eval_shape(reset_outputs, seed)
    state_p, reset_p = _Packing(state0), _Packing(reset_out)
    step_p = _Packing(jax.eval_shape(step_outputs, state0, action)[1])

    def reset(seed):
        state, out = reset_outputs(seed)
        return state_p.pack(state), reset_p.pack(out)

    def step(packed, action):
        state, out = step_outputs(state_p.unpack(packed), action)
        return state_p.pack(state), step_p.pack(out)

    def select(mask, new, old):
        return jax.tree.map(lambda n, o: jnp.where(mask[:, None], n, o), new, old)

    programs = jax.jit(jax.vmap(reset)), jax.jit(jax.vmap(step)), jax.jit(select)
    return programs, reset_p, step_p


def _host(out: dict, packing: _Packing) -> dict:
    """Packed device outputs as fresh, writable NumPy arrays (callers may keep them)."""
    return packing.unpack(jax.device_get(out), copy=np.array)


class _Lanes:
    """N envs of one task on the device: their batched state and the host's step counters.
    The programs are fetched on the first reset (tracing them takes seconds), so making an
    env only to read its spaces is cheap."""

    def __init__(self, task: SafetyEnv, num_envs: int):
        self.task, self.num_envs = task, num_envs
        self.state = None
        self.elapsed = np.zeros(num_envs, dtype=np.int64)

    def reset(self, seeds: np.ndarray) -> dict:
        if self.state is None:
            physics = dataclasses.replace(self.task.config, episode_length=1)
            programs, self._reset_p, self._step_p = _programs(
                self.task.name, physics, self.task.backend
            )
            self._reset, self._step, self._select = programs
        self.state, out = self._reset(seeds)
        self.elapsed[:] = 0
        return _host(out, self._reset_p)

    def step(self, actions: np.ndarray) -> dict:
        if self.state is None:
            raise RuntimeError("step() before reset(): call reset() first")
        self.state, out = self._step(self.state, actions)
        self.elapsed += 1
        return _host(out, self._step_p)

    def restart(self, mask: np.ndarray, seeds: np.ndarray) -> dict:
        """Replaces the lanes in `mask` by fresh starts; returns the reset outputs."""
        fresh, out = self._reset(seeds)
        self.state = self._select(mask, fresh, self.state)
        self.elapsed[mask] = 0
        return _host(out, self._reset_p)

    @property
    def truncated(self) -> np.ndarray:
        return self.elapsed >= self.task.episode_length


def _spaces(task: SafetyEnv) -> tuple[spaces.Box, spaces.Box]:
    """Observation and action spaces of one env: the reference's bounds (observations in
    +-OBS_BOUND, actions in the task's box), as float32, the dtype of the observations."""
    obs = spaces.Box(-OBS_BOUND, OBS_BOUND, (task.observation_size,), np.float32)
    act = spaces.Box(-ACTION_BOUND, ACTION_BOUND, (task.action_size,), np.float32)
    return obs, act


def _actions(actions, shape: tuple) -> np.ndarray:
    a = np.asarray(actions, dtype=np.float32)
    if a.shape != shape:
        raise ValueError(f"actions must have shape {shape}, got {a.shape}")
    return a


def _episode_seed(rng: np.random.Generator) -> np.uint32:
    """The JAX seed of one episode's start, drawn from that env's NumPy generator."""
    return rng.integers(0, 2**32, dtype=np.uint32)


class SafetyGymEnv(gymnasium.Env):
    """One task as a `gymnasium.Env` (`gymnasium.make("shrl/SafetyBallRun-v0")`).

    `name` is an envs_mjx task, `preset` its timing ("original" or "bsg14"), `backend` its
    physics ("auto", "mujoco" or "mjx"); other keywords replace EnvConfig fields
    (`episode_length`, `dt`, `n_substeps`). `reset(seed=s)` seeds the env's generator, which
    draws every later episode's start: the same seed gives the same episodes. `terminated` is
    always False; `truncated` is True on step `episode_length`. A reset's info has a step's
    keys (STEP_INFO), so an autoreset's (Gymnasium's Autoreset wrapper) does too.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, name: str = "ball_run", preset: str = "original", backend: str = "auto",
                 render_mode: str | None = None, max_episode_steps: int | None = None,
                 **overrides):
        self.task = _make_task(name, preset, backend, render_mode, max_episode_steps, overrides)
        self.render_mode = None
        self.observation_space, self.action_space = _spaces(self.task)
        self.episode_length = self.task.episode_length
        self._lanes = _Lanes(self.task, 1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; valid: none")
        out = self._lanes.reset(np.array([_episode_seed(self.np_random)]))
        return out["obs"][0], _info(out, 0)

    def step(self, action):
        out = self._lanes.step(_actions(action, self.action_space.shape)[None])
        truncated = bool(self._lanes.truncated[0])
        return out["obs"][0], float(out["reward"][0]), False, truncated, _info(out, 0)


def _info(out: dict, lane: int) -> dict:
    """One env's info: floats for the costs, bools for the flags, the constraint array."""
    info = {}
    for k in STEP_INFO:
        v = out[k][lane]
        info[k] = bool(v > 0) if k in HEALTH_METRICS else (v.copy() if v.ndim else float(v))
    return info


class SafetyGymVectorEnv(gymnasium.vector.VectorEnv):
    """`num_envs` copies of one task stepped together (`gymnasium.make_vec(..., num_envs=N)`).

    One jitted, vmapped step per call. Autoreset is Gymnasium's default, next-step
    (`metadata["autoreset_mode"]`): the step after an env's episode ends returns that env's
    fresh start (reward 0, its action ignored, the reset's info: costs 0, flags False). Env i
    is a `SafetyGymEnv` reset with seed + i, as Gymnasium's SyncVectorEnv seeds its envs (the
    same starts; the batched physics agrees to float32 rounding). Infos are arrays over the
    envs, every STEP_INFO key on every step with its `_key` mask, all True (every env's info
    holds every key), as SyncVectorEnv builds them.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []
    }

    def __init__(self, num_envs: int = 1, name: str = "ball_run", preset: str = "original",
                 backend: str = "auto", render_mode: str | None = None,
                 max_episode_steps: int | None = None, **overrides):
        integer = isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, bool)
        if not integer or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.task = _make_task(name, preset, backend, render_mode, max_episode_steps,
                               overrides, extra=("num_envs",))
        self.num_envs = int(num_envs)
        self.render_mode = None
        self.single_observation_space, self.single_action_space = _spaces(self.task)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.episode_length = self.task.episode_length
        self._lanes = _Lanes(self.task, self.num_envs)
        self._rngs = None
        self._autoreset = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        super().reset(seed=seed if isinstance(seed, (int, np.integer)) else None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; valid: none")
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        elif isinstance(seed, (list, tuple, np.ndarray)) and len(seed) == self.num_envs:
            seeds = list(seed)
        else:
            raise ValueError(f"seed must be an int or {self.num_envs} ints, got {seed!r}")
        if seed is not None or self._rngs is None:
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
        out = self._lanes.reset(np.array([_episode_seed(r) for r in self._rngs]))
        self._autoreset[:] = False
        return out["obs"], _batch_info(out)

    def step(self, actions):
        out = self._lanes.step(_actions(actions, self.action_space.shape))
        restart = self._autoreset.copy()
        if restart.any():
            seeds = np.zeros(self.num_envs, dtype=np.uint32)
            for i in np.flatnonzero(restart):
                seeds[i] = _episode_seed(self._rngs[i])
            # A restarted env's outputs are its reset's: costs 0, flags False (STEP_INFO).
            for k, v in self._lanes.restart(restart, seeds).items():
                out[k] = np.where(restart.reshape((-1,) + (1,) * (v.ndim - 1)), v, out[k])
            out["reward"][restart] = 0
        truncated = self._lanes.truncated  # a restarted env has just begun its episode
        terminated = np.zeros(self.num_envs, dtype=bool)
        self._autoreset = terminated | truncated
        info = _batch_info(out)
        return out["obs"], out["reward"].astype(np.float64), terminated, truncated, info


def _batch_info(out: dict) -> dict:
    """Info arrays as SyncVectorEnv batches single envs' infos: every STEP_INFO key with its
    `_key` mask, all True (every env's info, a reset's too, holds every key), floats as
    float64, flags as bool, the constraints as float32 rows."""
    info = {}
    for k in STEP_INFO:
        v = out[k]
        info[k] = v > 0 if k in HEALTH_METRICS else v.astype(np.float64) if v.ndim == 1 else v
        info[f"_{k}"] = np.ones(len(v), dtype=bool)
    return info


def _check_cost(cost: str) -> str:
    if cost not in COST_METRICS:
        raise ValueError(f"unknown cost {cost!r}; valid: {', '.join(COST_METRICS)}")
    return cost


class SafetyGymnasiumWrapper(gymnasium.Wrapper):
    """Safety-Gymnasium's interface: `step` returns (obs, reward, cost, terminated,
    truncated, info). `cost="cost"` is the 0/1 cost, "cost_continuous" the paper's,
    "violation" 1 past a wall; each is 0 on a step that only resets (Gymnasium's Autoreset
    wrapper returns the reset's info)."""

    def __init__(self, env: gymnasium.Env, cost: str = "cost"):
        super().__init__(env)
        self.cost_key = _check_cost(cost)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, float(info[self.cost_key]), terminated, truncated, info


class SafetyGymnasiumVectorWrapper(gymnasium.vector.VectorWrapper):
    """The vector twin of `SafetyGymnasiumWrapper`: costs are a float64 array over the envs
    (0 for an env that was reset in this step, as its info says)."""

    def __init__(self, env: gymnasium.vector.VectorEnv, cost: str = "cost"):
        super().__init__(env)
        self.cost_key = _check_cost(cost)

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        cost = np.asarray(info[self.cost_key], dtype=np.float64)
        return obs, reward, cost, terminated, truncated, info


def register() -> None:
    """Registers GYM_IDS with Gymnasium (done on import; repeated calls do nothing). A task
    registered later gets its id then, and an unregistered task's id goes with it."""
    for env_id, name in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="envs_mjx.gym:SafetyGymEnv",
                vector_entry_point="envs_mjx.gym:SafetyGymVectorEnv",
                kwargs={"name": name},
            )


def _unregister(spec) -> None:
    if spec.gym_id and spec.gym_id in gymnasium.registry:
        del gymnasium.registry[spec.gym_id]
    _programs.cache_clear()  # a task registered again under the name is another task


registry.watch(lambda spec: register(), _unregister)

__all__ = [
    "GYM_IDS",
    "SafetyGymEnv",
    "SafetyGymVectorEnv",
    "SafetyGymnasiumVectorWrapper",
    "SafetyGymnasiumWrapper",
    "register",
]
