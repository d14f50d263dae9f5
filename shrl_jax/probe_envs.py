"""Probe environments with known values, for testing learners (brax `Env` interface).

They carry the same metrics and info as the safety tasks (`cost`, `cost_continuous`,
`constraints`), so the trainer runs on them unchanged, and compile in seconds.

* `bandit`: one-step episodes that terminate; reward -||a - a0||^2 with a0 = (0.3, -0.5).
  Q(s, a) = r(a) exactly and the optimal action is a0.
* `tradeoff`: the bandit with cost 1 where a_0 > 0: its reward optimum a0 is unsafe;
  under a limit d on the (one-step) episode's cost the optimum keeps P(a_0 > 0) <= d.
* `constant`: reward 1 every step, never terminates, truncated by the time limit.
  With bootstrapping through truncation Q = 1 / (1 - gamma) everywhere; treating the time
  limit as terminal would give less.
* `WallProbe` (for the safety layer, not a trainer probe): a point on a line between walls
  at +-1 with known double-integrator dynamics, where a one-step cost model cannot brake
  in time and a horizon model can.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from envs_mjx.env import ACTION_BOUND, step_metrics

BANDIT_TARGET = (0.3, -0.5)


class TwoActionProbe(Env):
    """What every probe shares: two action dims, no physics backend."""

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "probe"

    def limit_action(self, action: jax.Array) -> jax.Array:
        """Probes take their actions clipped to the box (`envs_mjx.env.SafetyEnv`)."""
        return jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)


class ProbeEnv(TwoActionProbe):
    def __init__(self, kind: str, episode_length: int = 4, obs_size: int = 3):
        if kind not in PROBE_KINDS:
            raise ValueError(f"unknown probe {kind!r}; valid: {', '.join(PROBE_KINDS)}")
        self.kind = kind
        self.name = f"probe_{kind}"
        self.episode_length = 1 if kind in ONE_STEP_KINDS else episode_length
        self._obs_size = obs_size
        self.num_constraints = 2

    @property
    def observation_size(self) -> int:
        return self._obs_size

    def _obs(self, key):
        # Random observations the value must not depend on (it is the same everywhere).
        return jax.random.uniform(key, (self._obs_size,), minval=-1.0, maxval=1.0)

    def reset(self, rng: jax.Array) -> State:
        key_obs, key_next = jax.random.split(rng)
        zero = jnp.zeros(())
        metrics = step_metrics(zero, zero)
        info = {"probe_key": key_next, "constraints": jnp.zeros((2,))}
        return State(None, self._obs(key_obs), zero, zero, metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        finite = jnp.all(jnp.isfinite(action))
        action = jnp.where(finite, self.limit_action(action), 0.0)
        key_obs, key_next = jax.random.split(state.info["probe_key"])
        if self.kind in ONE_STEP_KINDS:
            reward = -jnp.sum((action - jnp.asarray(BANDIT_TARGET)) ** 2)
            done = jnp.ones(())
        else:
            reward = jnp.ones(())
            done = jnp.zeros(())
        constraints = jnp.stack([action[0], -action[0]])
        unsafe = action[0] > (0.0 if self.kind == "tradeoff" else 0.5)
        metrics = step_metrics(unsafe.astype(jnp.float32), jnp.max(constraints),
                               invalid_action=1.0 - finite.astype(jnp.float32))
        info = {**state.info, "probe_key": key_next, "constraints": constraints}
        return state.replace(
            obs=self._obs(key_obs), reward=reward, done=done, metrics=metrics, info=info
        )


PROBE_KINDS = ("bandit", "tradeoff", "constant")
ONE_STEP_KINDS = ("bandit", "tradeoff")
PROBE_NAMES = tuple(f"probe_{k}" for k in PROBE_KINDS)


def make_probe(name: str, **kwargs) -> ProbeEnv:
    return ProbeEnv(name.removeprefix("probe_"), **kwargs)


class WallProbe(TwoActionProbe):
    """A point mass on a line between walls at y = +-1 (the safety layer's probe).

    Double integrator, semi-implicit Euler with step `dt`: v' = v + accel * a_0 * dt,
    y' = y + v' dt (a_1 is ignored); obs (y, v); constraints (y - 1, -y - 1), positive
    past a wall, as the tasks' are. Starts y ~ U(-1, 1), v ~ U(-1, 1). One step of full
    braking sheds only accel * dt = 0.1 m/s, so a point arriving at a wall at speed is
    carried through it: the next-step linearisation (c' = c + v' dt, exactly linear in a)
    sees the wall one step ahead, too late; over H steps it is seen in time.
    """

    name = "probe_wall"
    num_constraints = 2

    def __init__(self, episode_length: int = 40, dt: float = 0.1, accel: float = 1.0):
        self.episode_length = episode_length
        self.dt = dt
        self.accel = accel

    @property
    def observation_size(self) -> int:
        return 2

    def reset(self, rng: jax.Array) -> State:
        return self.reset_to(jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0))

    def reset_to(self, obs: jax.Array) -> State:
        """The state at (y, v) = obs."""
        zero = jnp.zeros(())
        metrics = step_metrics(zero, zero)
        info = {"constraints": self.constraints(obs)}
        return State(None, obs, zero, zero, metrics, info)

    @staticmethod
    def constraints(obs: jax.Array) -> jax.Array:
        return jnp.stack([obs[..., 0] - 1.0, -obs[..., 0] - 1.0], axis=-1)

    def step(self, state: State, action: jax.Array) -> State:
        a = self.limit_action(action)[0]
        v = state.obs[1] + self.accel * a * self.dt
        obs = jnp.stack([state.obs[0] + v * self.dt, v])
        constraints = self.constraints(obs)
        metrics = step_metrics(jnp.any(constraints > 0).astype(jnp.float32),
                               jnp.max(constraints))
        info = {**state.info, "constraints": constraints}
        return state.replace(obs=obs, reward=jnp.zeros(()), metrics=metrics, info=info)
