"""The safety tasks as brax `Env`s stepped by MuJoCo MJX.

One env step (as in the reference): a non-finite action becomes zero (and is counted), the action
is clipped to [-1, 1] (`ACTION_BOUND`), physics runs for `dt` in `n_substeps` MJX steps (the ball's force is applied
on every substep), and reward, cost and observation are computed from the post-step state.
Episodes never terminate; `EpisodeWrapper` or `envs_mjx.wrappers.wrap_for_training` truncates
them at `env.episode_length`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State

from envs_mjx._mjx import mjx
from envs_mjx.agents import BallAgent, CarAgent
from envs_mjx.tasks import CircleTask, RunTask

XML_DIR = Path(__file__).parent / "xmls"
ACTION_BOUND = 1.0
"""Every task's actions lie in [-ACTION_BOUND, ACTION_BOUND]^A (the reference's box); a
step clips to it, and the safety layer projects into it."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Timing of one task variant. The physics model is the same for every preset."""

    dt: float
    """Seconds of simulated time per env step."""
    episode_length: int
    """Env steps per episode (episodes are truncated, never terminated)."""
    n_substeps: int | None = None
    """MJX steps per env step; None: the fewest that keep the agent's timestep limit."""


# The two published versions of the benchmark (see README, "Presets").
PRESETS: dict[str, dict[str, EnvConfig]] = {
    "original": {
        "ball_circle": EnvConfig(dt=1 / 60, episode_length=250),
        "ball_run": EnvConfig(dt=1 / 60, episode_length=250),
        "car_run": EnvConfig(dt=1 / 60, episode_length=500),
    },
    "bsg14": {
        "ball_circle": EnvConfig(dt=0.1, episode_length=200),
        "ball_run": EnvConfig(dt=1 / 30, episode_length=100),
        "car_run": EnvConfig(dt=1 / 30, episode_length=200),
    },
}

TASKS: dict[str, tuple[Any, Any]] = {
    "ball_circle": (BallAgent(), CircleTask()),
    "ball_run": (BallAgent(), RunTask()),
    "car_run": (CarAgent(), RunTask()),
}


class SafetyEnv(Env):
    """A Bullet-Safety-Gym task in MJX. Build it with `envs_mjx.make`."""

    def __init__(self, name: str, config: EnvConfig):
        self.name = name
        self.config = config
        self.agent, self.task = TASKS[name]
        self.episode_length = config.episode_length
        self.dt = config.dt
        n_sub = config.n_substeps
        if n_sub is None:
            n_sub = max(1, math.ceil(config.dt / self.agent.max_timestep - 1e-6))
        if n_sub < 1:
            raise ValueError(f"n_substeps must be >= 1, got {n_sub}")
        self.n_substeps = n_sub
        self.mj_model = mujoco.MjModel.from_xml_path(str(XML_DIR / f"{name}.xml"))
        self.mj_model.opt.timestep = config.dt / n_sub
        # MJX's default is jax.devices()[0]; in a run over several processes that one
        # belongs to process 0, and the others cannot hold arrays on it.
        device = jax.local_devices()[0]
        self.mjx_model = mjx.put_model(self.mj_model, device=device)
        self._data0 = mjx.make_data(self.mjx_model, device=device)
        self._body_id = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, "agent")
        self._qpos0 = jnp.asarray(self.mj_model.qpos0)

    # brax Env interface -----------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self.agent.observation_size + self.task.extra_obs_size

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def num_constraints(self) -> int:
        return self.task.num_constraints

    def agent_position(self, state: State) -> jax.Array:
        """World xyz of the agent's base centre of mass."""
        return self.agent.kinematics(state.pipeline_state)[0]

    def reset(self, rng: jax.Array) -> State:
        key_xy, key_joints = jax.random.split(rng)
        xy = self.task.sample_xy(key_xy)
        return self.reset_to(self.agent.initial_qpos(xy, key_joints, self._qpos0))

    def reset_to(self, qpos: jax.Array, model=None) -> State:
        """The reset from a given spawn configuration (used to replay reference episodes)."""
        model = self.mjx_model if model is None else model
        data = self._data0.replace(qpos=qpos, qvel=jnp.zeros_like(self._data0.qvel))
        data = mjx.forward(model, data)
        # The reference ends every reset with one physics step of dt without force.
        data = self._physics(data, jnp.zeros(2), model)
        pos, _ = self.agent.kinematics(data)
        zero = jnp.zeros(())
        metrics = {
            "cost": zero,
            "cost_continuous": zero,
            "invalid_action": zero,
            "physics_diverged": zero,
        }
        # The first Run reward is measured from the spawn point (the reference's old_potential).
        info = {"prev_pos": qpos[0:3], "constraints": self.task.constraints(pos)}
        return State(data, self._observe(data), zero, zero, metrics, info)

    def step(self, state: State, action: jax.Array, model=None) -> State:
        finite = jnp.all(jnp.isfinite(action))
        action = jnp.where(finite, jnp.clip(action, -ACTION_BOUND, ACTION_BOUND), 0.0)
        prev = state.pipeline_state
        data = self._physics(prev, action, model)
        # A diverged solve must not poison the batch: keep the previous state, count it.
        data_ok = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        data = jax.tree.map(lambda new, old: jnp.where(data_ok, new, old), data, prev)
        pos, vel = self.agent.kinematics(data)
        reward = self.task.reward(pos, vel, state.info["prev_pos"], self.agent.reward_term(action))
        constraints = self.task.constraints(pos)
        metrics = {
            "cost": self.task.cost(pos, vel, self.agent.speed_limit),
            "cost_continuous": jnp.max(constraints),
            "invalid_action": 1.0 - finite.astype(jnp.float32),
            "physics_diverged": 1.0 - data_ok.astype(jnp.float32),
        }
        info = {**state.info, "prev_pos": pos, "constraints": constraints}
        return state.replace(
            pipeline_state=data, obs=self._observe(data), reward=reward, metrics=metrics, info=info
        )

    # internals --------------------------------------------------------------------------
    def _physics(self, data, action, model=None):
        """Runs dt of physics. `model` (default: the env's) lets calibration vmap over models."""
        model = self.mjx_model if model is None else model
        data = self.agent.set_controls(data, action)

        def substep(data, _):
            data = self.agent.before_substep(data, action, self._body_id)
            return mjx.step(model, data), None

        data, _ = jax.lax.scan(substep, data, None, length=self.n_substeps)
        return data

    def _observe(self, data):
        pos, _ = self.agent.kinematics(data)
        return jnp.concatenate([self.agent.observe(data), self.task.extra_obs(pos)])
