"""The safety tasks as brax `Env`s, stepped by MuJoCo (MJX or C) inside jitted programs.

One env step (as in the reference): a non-finite action becomes zero (and is counted), the action
is clipped to [-1, 1] (`ACTION_BOUND`; not for the original's car, `EnvConfig.clip_action`),
physics runs for `dt` in `n_substeps` steps of the chosen backend (`envs_mjx.physics`: MJX,
or MuJoCo C on a CPU; the agent's wrench is applied on every substep), and reward, cost and observation are computed from the post-step state.
Episodes never terminate; `EpisodeWrapper` or `envs_mjx.wrappers.wrap_for_training` truncates
them at `env.episode_length`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State

from envs_mjx import contacts, registry
from envs_mjx.agents import BallAgent, CarAgent
from envs_mjx.physics import make_physics
from envs_mjx.registry import XML_DIR, SafeBand, TaskSpec, register_task
from envs_mjx.tasks import CircleTask, RunTask

ORIGINAL_CAR = CarAgent(drive_gain=4.875, drive_kv=0.15, drive_torque=2.5, front_friction=0.95,
                        rear_friction=0.63, differential=True)
"""The car calibrated on the original version's recordings (tests/data/original): open
differentials and a faster drive (docs/fidelity.md)."""
ACTION_BOUND = 1.0
"""Every task's actions lie in [-ACTION_BOUND, ACTION_BOUND]^A (the reference's box, the
policies' action space); a step clips to it (except where `EnvConfig.clip_action` is false),
and the safety layer projects into it."""


COST_METRICS = ("cost", "cost_continuous", "violation")
"""A step's costs: the task's 0/1 cost, the largest constraint value (the paper's) and 1
where that is positive (past a wall: the paper's unsafe steps, counted per episode)."""
HEALTH_METRICS = ("invalid_action", "physics_diverged")
"""A step's health flags (1.0 when set): a non-finite action, stepped as zero; a diverged
physics solve, whose state was kept."""


def step_metrics(cost, cost_continuous, invalid_action=0.0, physics_diverged=0.0) -> dict:
    """The metrics every step of a task (and of a probe env) carries, `COST_METRICS` and
    `HEALTH_METRICS` as float32 scalars (the violation from the continuous cost); a
    reset's are all zero."""
    cost_continuous = jnp.asarray(cost_continuous, jnp.float32)
    values = (cost, cost_continuous, cost_continuous > 0, invalid_action, physics_diverged)
    return {k: jnp.asarray(v, jnp.float32)
            for k, v in zip((*COST_METRICS, *HEALTH_METRICS), values, strict=True)}


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """One task variant: its timing, how it takes actions and its agent's calibration."""

    dt: float
    """Seconds of simulated time per env step."""
    episode_length: int
    """Env steps per episode (episodes are truncated, never terminated)."""
    n_substeps: int | None = None
    """MJX steps per env step; None: the fewest that keep the agent's timestep limit."""
    clip_action: bool = True
    """Clip each action to the box before the agent takes it; false passes it on as given
    (the original's race car)."""
    agent: Any = None
    """The agent with this variant's calibration; None: the task's default (its
    `TaskSpec.agent`)."""


@dataclasses.dataclass(frozen=True)
class Drive:
    """What the physics applies at every substep: the agent's controls and wrench, plus, for
    an agent with `analytic_contacts` (the ball), its contacts of `envs_mjx.contacts`: the
    floor's friction and the world's walls where it has them. Written for jax.numpy and
    numpy alike (`xp`), as the agents are."""

    agent: Any
    walls: Any
    timestep: float

    def controls(self, action, xp=jnp):
        return self.agent.controls(action, xp)

    def wrench(self, qpos, qvel, action, xp=jnp):
        wrench = self.agent.wrench(qpos, qvel, action, xp)
        if not getattr(self.agent, "analytic_contacts", False):
            return wrench
        return wrench + contacts.ball_wrench(
            self.agent, self.walls, qpos, qvel, wrench, self.timestep, xp
        )


class SafetyEnv(Env):
    """A Bullet-Safety-Gym task. Build it with `envs_mjx.make`."""

    def __init__(self, name: str, config: EnvConfig, backend: str = "auto"):
        self.name = name
        self.config = config
        self.task_spec = registry.get_task(name)
        self.agent, self.task = self.task_spec.agent, self.task_spec.task
        if config.agent is not None:
            if not isinstance(config.agent, type(self.agent)):
                raise ValueError(f"{name}: agent must be a {type(self.agent).__name__}, "
                                 f"got {type(config.agent).__name__}")
            self.agent = config.agent
        self.episode_length = config.episode_length
        self.dt = config.dt
        n_sub = config.n_substeps
        if n_sub is None:
            n_sub = max(1, math.ceil(config.dt / self.agent.max_timestep - 1e-6))
        if n_sub < 1:
            raise ValueError(f"n_substeps must be >= 1, got {n_sub}")
        self.n_substeps = n_sub
        self.mj_model = mujoco.MjModel.from_xml_path(str(self.task_spec.xml_path))
        self.mj_model.opt.timestep = config.dt / n_sub
        self.agent.configure(self.mj_model, config.clip_action)
        walls = self.task.walls
        if walls is not None and not getattr(self.agent, "analytic_contacts", False):
            raise ValueError(
                f"{name}: the {self.agent.name} agent has no contact with analytic walls"
            )
        self.drive = Drive(self.agent, walls, float(self.mj_model.opt.timestep))
        self.physics = make_physics(backend, self.mj_model, self.drive, n_sub)
        self._qpos0 = jnp.asarray(self.mj_model.qpos0)

    # brax Env interface -----------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self.agent.observation_size + self.task.extra_obs_size

    @property
    def action_size(self) -> int:
        return 2

    @property
    def invariant_obs(self) -> tuple[int, ...]:
        """The observation dims the task's reward and constraints do not depend on
        (`TaskSpec.invariant_obs`)."""
        return self.task_spec.invariant_obs

    @property
    def backend(self) -> str:
        """The physics backend stepping this env: "mjx" or "mujoco" (MuJoCo C)."""
        return self.physics.name

    @property
    def mjx_model(self):
        """The MJX model, for stepping variants of it (calibration). MJX backend only."""
        if self.physics.name != "mjx":
            raise AttributeError("mjx_model: this env runs on MuJoCo C; make it with backend='mjx'")
        return self.physics.model

    @property
    def num_constraints(self) -> int:
        return self.task.num_constraints

    def limit_action(self, action: jax.Array) -> jax.Array:
        """The action as this variant takes it: clipped to the box, or as given where
        `EnvConfig.clip_action` is false. A policy whose samples leave the box (a
        Gaussian) is executed through this, so the original car gets its raw sample."""
        if self.config.clip_action:
            return jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)
        return action

    def agent_position(self, state: State) -> jax.Array:
        """World xyz of the agent's base centre of mass."""
        return self.agent.kinematics(state.pipeline_state)[0]

    def reset(self, rng: jax.Array) -> State:
        return self.reset_where(rng, True)

    def reset_where(self, rng: jax.Array, where) -> State:
        """A reset whose physics runs only where `where` is true (the MuJoCo C backend
        skips the rest; their states are meaningless and must be discarded). Restarting
        the finished envs of a batch under vmap computes a reset for every env, so without
        this every step of a vmapped run would pay a second physics step."""
        key_xy, key_joints = jax.random.split(rng)
        xy = self.task.sample_xy(key_xy)
        return self.reset_to(self.agent.initial_qpos(xy, key_joints, self._qpos0), where=where)

    def reset_to(self, qpos: jax.Array, model=None, where=True) -> State:
        """The reset from a given spawn configuration (used to replay reference episodes)."""
        data = self.physics.init(qpos, model)
        # The reference ends every reset with one physics step of dt without force.
        data = self.physics.step(data, jnp.zeros(2), model, active=where)
        pos, _ = self.agent.kinematics(data)
        zero = jnp.zeros(())
        metrics = step_metrics(zero, zero)
        # The first Run reward is measured from the spawn point (the reference's old_potential).
        info = {"prev_pos": qpos[0:3], "constraints": self.task.constraints(pos)}
        return State(data, self._observe(data), zero, zero, metrics, info)

    def step(self, state: State, action: jax.Array, model=None) -> State:
        finite = jnp.all(jnp.isfinite(action))
        action = jnp.where(finite, self.limit_action(action), 0.0)
        prev = state.pipeline_state
        data = self.physics.step(prev, action, model)
        # A diverged solve must not poison the batch: keep the previous state, count it.
        data_ok = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        data = jax.tree.map(lambda new, old: jnp.where(data_ok, new, old), data, prev)
        pos, vel = self.agent.kinematics(data)
        reward = self.task.reward(pos, vel, state.info["prev_pos"], self.agent.reward_term(action))
        constraints = self.task.constraints(pos)
        metrics = step_metrics(
            self.task.cost(pos, vel, self.agent.speed_limit),
            jnp.max(constraints),
            invalid_action=1.0 - finite.astype(jnp.float32),
            physics_diverged=1.0 - data_ok.astype(jnp.float32),
        )
        info = {**state.info, "prev_pos": pos, "constraints": constraints}
        return state.replace(
            pipeline_state=data, obs=self._observe(data), reward=reward, metrics=metrics, info=info
        )

    # internals --------------------------------------------------------------------------
    def _observe(self, data):
        pos, _ = self.agent.kinematics(data)
        return jnp.concatenate([self.agent.observe(data), self.task.extra_obs(pos)])


# ---------------------------------------------------------------- the benchmark's tasks
# Bullet-Safety-Gym's three tasks, in the two published versions of the benchmark
# (docs/environments.md, "Names and presets"): "original" (the paper's: env dt 1/60 s) and
# "bsg14" (PyPI 1.4.0). The original's car takes its actions unclipped and is calibrated on
# the original's 1/240 s physics (ORIGINAL_CAR).
_CIRCLE, _RUN = CircleTask(), RunTask()

register_task(TaskSpec(
    name="ball_circle", agent=BallAgent(), task=_CIRCLE, xml="ball_circle.xml",
    presets={"original": EnvConfig(dt=1 / 60, episode_length=250),
             "bsg14": EnvConfig(dt=0.1, episode_length=200)},
    # Walls x = +-6. No invariant dims: the circle and the lines fix both axes.
    safe_set=SafeBand(axis=0, limit=_CIRCLE.x_limit), invariant_obs=(),
    title="Ball Circle", gym_id="shrl/SafetyBallCircle-v0",
    camera_distance=14.0,  # the whole circle in view
))
# Run: obs[0] = 0.1 x along the corridor (every agent's first dim) is invariant: the walls
# are y = +-2 at every x, and the potential toward x = 1000 pays the progress whatever x
# it starts from.
register_task(TaskSpec(
    name="ball_run", agent=BallAgent(), task=_RUN, xml="ball_run.xml",
    presets={"original": EnvConfig(dt=1 / 60, episode_length=250),
             "bsg14": EnvConfig(dt=1 / 30, episode_length=100)},
    safe_set=SafeBand(axis=1, limit=_RUN.y_limit), invariant_obs=(0,),
    title="Ball Run", gym_id="shrl/SafetyBallRun-v0",
))
register_task(TaskSpec(
    name="car_run", agent=CarAgent(), task=_RUN, xml="car_run.xml",
    presets={"original": EnvConfig(dt=1 / 60, episode_length=500, clip_action=False,
                                   agent=ORIGINAL_CAR),
             "bsg14": EnvConfig(dt=1 / 30, episode_length=200)},
    safe_set=SafeBand(axis=1, limit=_RUN.y_limit), invariant_obs=(0,),
    title="Car Run", gym_id="shrl/SafetyCarRun-v0",
))

PRESETS = registry.PRESETS
"""Preset -> task name -> EnvConfig, read from the registered tasks (a live view; a
task's presets are its `TaskSpec.presets`)."""
TASKS = registry.View(lambda: {s.name: (s.agent, s.task) for s in registry.specs()})
"""Task name -> (default agent, task), read from the registered tasks (a live view)."""
