"""The cost models' training data: uniform-random-action transitions of a batched env,
collected in jitted chunks, from the task's starts or from starts across the walls; for
a model over a horizon of H steps, each random action is held for H steps and a sample
is a block's start with the largest constraint value over the block."""

from __future__ import annotations

import math
import time

# envs_mjx first: it imports mujoco.mjx quietly, before brax would print warp noise.
import envs_mjx  # isort: skip
import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State, Wrapper

from envs_mjx.wrappers import wrap_for_training
from shrl_jax.safety.cost_model import SPAWNS, Transition


class Collector:
    """Uniform-random-action transitions from a batched env, in jitted chunks.

    Every step's key is ``fold_in(key, step_index // hold)``, so the data depend only on
    the key and the number of envs, not on the chunk size, and each action is held for
    ``hold`` steps (blocks counted from the first step; 1: a fresh action every step).
    The step that ends an episode records the finished episode's ``final_obs`` /
    ``final_constraints`` as ``s', c'``; the next row of that env starts from the
    restart's ``s, c``.
    """

    def __init__(self, env, num_envs: int, chunk_steps: int, hold: int = 1):
        self.env = env
        self.num_envs = num_envs
        # Whole blocks per chunk (the data depend on the step index only, not on the
        # chunking), so that sample() can cut each chunk into blocks as it arrives.
        self.chunk_steps = math.ceil(chunk_steps / hold) * hold
        self.hold = hold
        self.env_steps = 0
        """Env steps (summed over envs) collected so far."""
        venv = wrap_for_training(env)
        action_size = env.action_size

        def reset(key):
            return venv.reset(jax.random.split(key, num_envs))

        def chunk(state, key, start):
            def body(state, t):
                a = jax.random.uniform(
                    jax.random.fold_in(key, t // hold),
                    (num_envs, action_size),
                    minval=-1.0,
                    maxval=1.0,
                )
                nxt = venv.step(state, a)
                tr = Transition(
                    obs=state.obs,
                    action=a,
                    c=state.info["constraints"],
                    c_next=nxt.info["final_constraints"],
                    next_obs=nxt.info["final_obs"],
                    done=nxt.done,
                )
                return nxt, tr

            return jax.lax.scan(body, state, start + jnp.arange(self.chunk_steps))

        key_spec = jax.eval_shape(lambda: jax.random.key(0))
        t0 = time.perf_counter()
        self._reset = jax.jit(reset).lower(key_spec).compile()
        state_spec = jax.eval_shape(reset, key_spec)
        int_spec = jax.ShapeDtypeStruct((), jnp.int32)
        self._chunk = jax.jit(chunk).lower(state_spec, key_spec, int_spec).compile()
        self.compile_s = time.perf_counter() - t0

    def collect(self, key: jax.Array, steps: int) -> Transition:
        """``steps`` steps of each env: a Transition with leading axes [steps, B]."""
        k_reset, k_act = jax.random.split(key)
        state = self._reset(k_reset)
        parts = []
        for i in range(math.ceil(steps / self.chunk_steps)):
            state, tr = self._chunk(state, k_act, jnp.int32(i * self.chunk_steps))
            parts.append(tr)
        out = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0)[:steps], *parts)
        self.env_steps += steps * self.num_envs
        return jax.block_until_ready(out)

    def sample(self, key: jax.Array, n: int) -> Transition:
        """Exactly ``n`` samples, flattened time-major to leading axis [n]: transitions
        (hold 1), or held-action blocks (:func:`held_blocks`), the first ``n`` of the
        rollout's blocks that lie within one episode. Blocks are taken chunk by chunk
        as the rollout goes (a chunk of whole blocks; the same samples as one long
        rollout cut into blocks), so the rollout stops as soon as it holds ``n``."""
        if self.hold == 1:
            steps = math.ceil(n / self.num_envs)
            tr = self.collect(key, steps)
            return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:])[:n], tr)
        k_reset, k_act = jax.random.split(key)
        state = self._reset(k_reset)
        parts, got, start = [], 0, 0
        while got < n:  # each chunk is whole blocks (see __init__)
            state, tr = self._chunk(state, k_act, jnp.int32(start))
            start += self.chunk_steps
            parts.append(held_blocks(jax.device_get(tr), self.hold))
            got += parts[-1].obs.shape[0]
        self.env_steps += start * self.num_envs
        return jax.tree.map(lambda *xs: jnp.asarray(np.concatenate(xs)[:n]), *parts)


def held_blocks(tr: Transition, horizon: int) -> Transition:
    """The samples of a horizon-H model from a held-action rollout [T, B] (numpy).

    One sample per block of H steps (rows kH .. kH + H - 1, the action held through
    it) whose rows all belong to one episode (no episode ends before its last row):
    ``s, a, c`` of its first row, ``c'`` the largest constraint value the block reaches
    (the max over its rows' post-step ``c'``, per constraint), ``s'`` and ``done`` of
    its last row. Flattened time-major to [N]; rows past the last whole block are left
    out."""
    steps = (tr.obs.shape[0] // horizon) * horizon

    def blocks(x):
        x = np.asarray(x)[:steps]
        return x.reshape((steps // horizon, horizon) + x.shape[1:])

    done = blocks(tr.done) > 0
    keep = ~np.any(done[:, :-1], axis=1)  # [blocks, B]
    first = lambda x: blocks(x)[:, 0][keep]
    last = lambda x: blocks(x)[:, -1][keep]
    return Transition(
        obs=first(tr.obs),
        action=first(tr.action),
        c=first(tr.c),
        c_next=np.max(blocks(tr.c_next), axis=1)[keep],
        next_obs=last(tr.next_obs),
        done=last(tr.done),
    )


class WideSpawn(Wrapper):
    """Starts episodes at rest anywhere across the task's walls, facing any way.

    Uniform random actions from the tasks' own starts rarely reach a wall: 0.7% of
    ball_run states and 0.05% of ball_circle states lie within 0.1 m of one, and the
    car (which spawns at the origin and, under random steering, drifts less than
    0.2 m sideways in an episode) never gets there. This wrapper draws the start's
    wall coordinate (the task's ``TaskSpec.safe_set``: walls at +-limit across one
    axis) from U(-(limit + 1), limit + 1) (1 m past each wall), the other
    coordinate from U(-limit, limit), and the heading from U(-pi, pi); the agent's
    own spawn height and joint noise are kept, and the env's ``reset_to`` finishes
    the reset as usual. Actions stay i.i.d. uniform, so they are independent of s.
    """

    MARGIN = 1.0

    def reset(self, rng: jax.Array) -> State:
        env = self.env
        # The task's walls: x = +-limit (axis 0, Circle) or y = +-limit (axis 1, Run).
        band = env.task_spec.safe_set
        axis, limit = band.axis, band.limit
        k_wall, k_other, k_yaw, k_agent = jax.random.split(rng, 4)
        wall = jax.random.uniform(
            k_wall, (), minval=-(limit + self.MARGIN), maxval=limit + self.MARGIN
        )
        other = jax.random.uniform(k_other, (), minval=-limit, maxval=limit)
        xy = jnp.stack([other, wall] if axis == 1 else [wall, other])
        qpos = env.agent.initial_qpos(xy, k_agent, jnp.asarray(env.mj_model.qpos0))
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        quat = jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        return env.reset_to(qpos.at[3:7].set(quat))


_COLLECTORS: dict[tuple, Collector] = {}


def collector_for(
    env_name: str,
    preset: str,
    num_envs: int,
    chunk_steps: int,
    spawn: str = "env",
    hold: int = 1,
) -> Collector:
    """A cached :class:`Collector` (each one compiles once per process)."""
    if spawn not in SPAWNS:
        raise ValueError(f"unknown spawn {spawn!r}; valid: {', '.join(SPAWNS)}")
    key = (env_name, preset, num_envs, chunk_steps, spawn, hold)
    if key not in _COLLECTORS:
        env = envs_mjx.make(env_name, preset)
        if spawn == "wide":
            env = WideSpawn(env)
        _COLLECTORS[key] = Collector(env, num_envs, chunk_steps, hold)
    return _COLLECTORS[key]


