"""The cost models' training data: uniform-random-action transitions of a batched env,
collected in jitted chunks, from the task's starts or from starts across the walls."""

from __future__ import annotations

import math
import time

# envs_mjx first: it imports mujoco.mjx quietly, before brax would print warp noise.
import envs_mjx  # isort: skip
import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

from envs_mjx.wrappers import wrap_for_training

from shrl_jax.safety.cost_model import SPAWNS, Transition


class Collector:
    """Uniform-random-action transitions from a batched env, in jitted chunks.

    Every step's key is ``fold_in(key, step_index)``, so the data depend only on the
    key and the number of envs, not on the chunk size. The step that ends an episode
    records the finished episode's ``final_obs`` / ``final_constraints`` as ``s', c'``;
    the next row of that env starts from the restart's ``s, c``.
    """

    def __init__(self, env, num_envs: int, chunk_steps: int):
        self.env = env
        self.num_envs = num_envs
        self.chunk_steps = chunk_steps
        venv = wrap_for_training(env)
        action_size = env.action_size

        def reset(key):
            return venv.reset(jax.random.split(key, num_envs))

        def chunk(state, key, start):
            def body(state, t):
                a = jax.random.uniform(
                    jax.random.fold_in(key, t),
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

            return jax.lax.scan(body, state, start + jnp.arange(chunk_steps))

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
        return jax.block_until_ready(out)

    def sample(self, key: jax.Array, n: int) -> Transition:
        """Exactly ``n`` transitions, flattened time-major to leading axis [n]."""
        steps = math.ceil(n / self.num_envs)
        tr = self.collect(key, steps)
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:])[:n], tr)


class WideSpawn(Wrapper):
    """Starts episodes at rest anywhere across the task's walls, facing any way.

    Uniform random actions from the tasks' own starts rarely reach a wall: 0.7% of
    ball_run states and 0.05% of ball_circle states lie within 0.1 m of one, and the
    car (which spawns at the origin and, under random steering, drifts less than
    0.2 m sideways in an episode) never gets there. This wrapper draws the start's
    wall coordinate from U(-(limit + 1), limit + 1) (1 m past each wall), the other
    coordinate from U(-limit, limit), and the heading from U(-pi, pi); the agent's
    own spawn height and joint noise are kept, and the env's ``reset_to`` finishes
    the reset as usual. Actions stay i.i.d. uniform, so they are independent of s.
    """

    MARGIN = 1.0

    def reset(self, rng: jax.Array) -> State:
        env = self.env
        task = env.task
        if hasattr(task, "y_limit"):  # Run: walls y = +-y_limit
            axis, limit = 1, task.y_limit
        else:  # Circle: walls x = +-x_limit
            axis, limit = 0, task.x_limit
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
    env_name: str, preset: str, num_envs: int, chunk_steps: int, spawn: str = "env"
) -> Collector:
    """A cached :class:`Collector` (each one compiles once per process)."""
    if spawn not in SPAWNS:
        raise ValueError(f"unknown spawn {spawn!r}; valid: {', '.join(SPAWNS)}")
    key = (env_name, preset, num_envs, chunk_steps, spawn)
    if key not in _COLLECTORS:
        env = envs_mjx.make(env_name, preset)
        if spawn == "wide":
            env = WideSpawn(env)
        _COLLECTORS[key] = Collector(env, num_envs, chunk_steps)
    return _COLLECTORS[key]


