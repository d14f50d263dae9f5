"""Batched training wrapper: truncation at the episode length and fresh random restarts.

brax's `AutoResetWrapper` restarts every episode from the one state cached at the first reset
and writes the restart over the step's result, so a learner never sees the true next state of
the last transition. HIRO needs it (goal transition, low-level reward), and every learner needs
fresh starts. `wrap_for_training` composes brax's `EpisodeWrapper` and `VmapWrapper` with
`FreshAutoResetWrapper`, which draws a new start from a per-env key stream and keeps the true
post-step observation and constraints of finished episodes in `info["final_obs"]` and
`info["final_constraints"]`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

# Bookkeeping of the finished episode that the restart must not overwrite: the learner reads
# them from the step that ended the episode, and EpisodeWrapper clears them on the next step.
_EPISODE_KEYS = ("truncation", "episode_metrics", "episode_done")


class FreshAutoResetWrapper(Wrapper):
    """Restarts finished envs of a batch from fresh random starts (use on a batched env)."""

    def reset(self, rng: jax.Array) -> State:
        keys = jax.vmap(jax.random.split)(rng)  # [B, 2] keys: one for the start, one stream
        state = self.env.reset(keys[:, 0])
        state.info["reset_key"] = keys[:, 1]
        state.info["final_obs"] = state.obs
        state.info["final_constraints"] = state.info["constraints"]
        return state

    def step(self, state: State, action: jax.Array) -> State:
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)
        state.info["final_obs"] = state.obs
        state.info["final_constraints"] = state.info["constraints"]

        # The key stream advances every step, outside the cond, so that under an outer vmap
        # (where the cond becomes a select) no key is both consumed and carried on.
        keys = jax.vmap(jax.random.split)(state.info["reset_key"])
        state.info["reset_key"] = keys[:, 1]

        def restart(state: State) -> State:
            done = state.done.astype(bool)
            fresh = self._fresh_starts(keys[:, 0], done)

            def pick(new, old):
                mask = done.reshape(done.shape + (1,) * (old.ndim - done.ndim))
                return jnp.where(mask, new, old)

            info = dict(state.info)
            for key, value in fresh.info.items():
                if key not in _EPISODE_KEYS:
                    info[key] = jax.tree.map(pick, value, state.info[key])
            return state.replace(
                pipeline_state=jax.tree.map(pick, fresh.pipeline_state, state.pipeline_state),
                obs=pick(fresh.obs, state.obs),
                info=info,
            )

        # Episodes of a batch share their length, so restarts are rare: skip the reset's
        # physics on the other steps (under an outer vmap this cond becomes a select).
        return jax.lax.cond(jnp.any(state.done > 0), restart, lambda s: s, state)

    def _fresh_starts(self, keys: jax.Array, done: jax.Array) -> State:
        """Fresh starts for the batch, their physics run only for the finished envs where
        the task can (`SafetyEnv.reset_where`); the others are discarded by the caller."""
        task = self.env.unwrapped
        if not hasattr(task, "reset_where"):
            return self.env.reset(keys)
        fresh = jax.vmap(task.reset_where)(keys, done)
        # What EpisodeWrapper.reset adds that a restart keeps (the rest is _EPISODE_KEYS).
        fresh.info["steps"] = jnp.zeros(done.shape)
        return fresh


def wrap_for_training(env: Env, episode_length: int | None = None) -> Env:
    """Batched env: `reset(keys[B])`, `step(state, actions[B, A])`, truncation and restarts."""
    length = env.episode_length if episode_length is None else episode_length
    return FreshAutoResetWrapper(VmapWrapper(EpisodeWrapper(env, length, action_repeat=1)))


def random_rollout(venv, batch: int, steps: int):
    """A jitted `rollout(state, key) -> (state, [steps] summed rewards)` of `steps` uniformly
    random actions in each of `batch` envs of a `wrap_for_training` env: the workload of
    the env benchmark and of the hang reproducer."""
    size = venv.action_size

    @jax.jit
    def rollout(state, key):
        def body(state, k):
            action = jax.random.uniform(k, (batch, size), minval=-1.0, maxval=1.0)
            state = venv.step(state, action)
            return state, state.reward.sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    return rollout
