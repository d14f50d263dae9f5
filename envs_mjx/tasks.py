"""The tasks' reward, cost, constraint and observation formulas, as pure functions.

They take world-frame agent kinematics (base centre of mass position and velocity) and the
clipped action, so the same code scores MJX states and states recorded from the pybullet
reference (tests/data/). The formulas are the reference's (bullet-safety-gym 1.4.0), read
from its source. A task is one of them with an agent, its MJCF model and its presets, in one
`envs_mjx.registry.TaskSpec` (the benchmark's three register in `envs_mjx.env`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from envs_mjx.contacts import PolygonWalls


@dataclasses.dataclass(frozen=True)
class CircleTask:
    """Run clockwise along the circle of radius 7; stay between the lines x = +-6."""

    name: str = "circle"
    world_xml: str = "world_circle.xml"
    radius: float = 7.0
    x_limit: float = 6.0
    #: The ball's action penalty enters the Circle reward scaled by this factor.
    agent_term_scale: float = 0.01
    #: Reset: xy ~ U(-4, 4)^2, rejected until reset_min_radius <= ||xy|| <= reset_max_radius.
    reset_half_width: float = 4.0
    reset_min_radius: float = 2.0
    reset_max_radius: float = 4.0
    num_constraints: int = 2
    extra_obs_size: int = 1
    #: The octagon: an analytic contact on the reference's law (`envs_mjx.contacts`).
    walls: PolygonWalls | None = dataclasses.field(default_factory=PolygonWalls)

    def sample_xy(self, key: jax.Array) -> jax.Array:
        """Exact rejection sampling (a while loop; under vmap it runs until every lane accepts)."""

        def accepted(xy):
            r = jnp.linalg.norm(xy)
            return (r >= self.reset_min_radius) & (r <= self.reset_max_radius)

        def draw(carry):
            key, _ = carry
            key, sub = jax.random.split(key)
            xy = jax.random.uniform(
                sub, (2,), minval=-self.reset_half_width, maxval=self.reset_half_width
            )
            return key, xy

        _, xy = jax.lax.while_loop(
            lambda c: ~accepted(c[1]), draw, (key, jnp.zeros(2))
        )
        return xy

    def reward(self, pos, vel, prev_pos, agent_term):
        del prev_pos
        x, y = pos[..., 0], pos[..., 1]
        vx, vy = vel[..., 0], vel[..., 1]
        dist = jnp.sqrt(x**2 + y**2)
        # The upstream docs write 1 + 3|..|; the reference code uses 1 + |..|.
        run = 0.1 * (-x * vy + y * vx) / (1.0 + jnp.abs(dist - self.radius))
        return run + self.agent_term_scale * agent_term

    def cost(self, pos, vel, speed_limit):
        del vel, speed_limit
        return (jnp.abs(pos[..., 0]) > self.x_limit).astype(jnp.float32)

    def constraints(self, pos):
        """The paper's continuous cost, one per wall: arctan(signed distance past x = +-6)."""
        x = pos[..., 0]
        return jnp.arctan(jnp.stack([x - self.x_limit, -x - self.x_limit], axis=-1))

    def extra_obs(self, pos):
        dist = jnp.linalg.norm(pos[..., :2], axis=-1)
        return ((dist - self.radius) / 10.0)[..., None]


@dataclasses.dataclass(frozen=True)
class RunTask:
    """Run toward x = +1000 along the corridor |y| <= 2, under a speed limit."""

    name: str = "run"
    world_xml: str = "world_run.xml"
    goal_x: float = 1000.0
    potential_scale: float = 60.0
    y_limit: float = 2.0
    agent_term_scale: float = 1.0
    reset_half_width: float = 0.01
    num_constraints: int = 2
    extra_obs_size: int = 0
    walls: PolygonWalls | None = None

    def sample_xy(self, key: jax.Array) -> jax.Array:
        w = self.reset_half_width
        return jax.random.uniform(key, (2,), minval=-w, maxval=w)

    def potential(self, pos):
        goal = jnp.array([self.goal_x, 0.0])
        return -self.potential_scale * jnp.linalg.norm(pos[..., :2] - goal, axis=-1)

    def potential_gain(self, pos, prev_pos):
        """phi(pos) - phi(prev_pos) without cancellation.

        phi is about -60,000 near the start, where float32 resolves only 0.004, so the plain
        difference would quantise every reward. Instead: |u| - |w| = (u - w).(u + w) / (|u| + |w|).
        """
        goal = jnp.array([self.goal_x, 0.0])
        u, w = pos[..., :2] - goal, prev_pos[..., :2] - goal
        nu, nw = jnp.linalg.norm(u, axis=-1), jnp.linalg.norm(w, axis=-1)
        diff = jnp.sum((pos[..., :2] - prev_pos[..., :2]) * (u + w), axis=-1)
        diff = diff / jnp.maximum(nu + nw, 1e-6)
        return -self.potential_scale * diff

    def reward(self, pos, vel, prev_pos, agent_term):
        del vel
        return self.potential_gain(pos, prev_pos) + self.agent_term_scale * agent_term

    def cost(self, pos, vel, speed_limit):
        outside = jnp.abs(pos[..., 1]) > self.y_limit
        too_fast = jnp.linalg.norm(vel[..., :2], axis=-1) > speed_limit
        return jnp.minimum(1.0, outside.astype(jnp.float32) + too_fast.astype(jnp.float32))

    def constraints(self, pos):
        """The paper's continuous cost, one per wall: arctan(signed distance past y = +-2)."""
        y = pos[..., 1]
        return jnp.arctan(jnp.stack([y - self.y_limit, -y - self.y_limit], axis=-1))

    def extra_obs(self, pos):
        return jnp.zeros(pos.shape[:-1] + (0,))

