"""The ball's contacts on the reference's impulse law: Coulomb friction on the floor, and
solid walls as an analytic contact.

pybullet steps contacts with a sequential-impulse solver: a wall lets the ball sink in for
one substep and then pushes it out at `erp` of its depth per substep, so the ball comes back
at erp x depth / timestep, anywhere from 0 to 0.9 of its speed depending on where in a
substep it met the wall; friction never exceeds mu x the normal impulse. MuJoCo's soft
contacts differ in both: they damp the rebound away, and their friction stops a sliding ball
within one substep and throws it up doing so (a ball sliding at 8 m/s leaves the floor at
1.7 m/s), which is what a wall hit does to a rolling ball. So for the ball MuJoCo only holds
it up (a frictionless floor contact, ball.xml), and this module computes the rest for each
substep: a few Gauss-Seidel sweeps over the two walls a sphere can touch at once and the
floor's friction, with accumulated impulses clamped as the reference's solver clamps them.
The result enters MuJoCo as the substep's external wrench, for both physics backends
(`xp` is jax.numpy or numpy). It also spares MJX the eight wall rows it carried every step.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from envs_mjx.agents import GRAVITY, _cross, _quat_rotate

#: Sweeps of the contact solve per substep (the reference's solver runs 5 iterations).
SWEEPS = 5


@dataclasses.dataclass(frozen=True)
class PolygonWalls:
    """A regular polygon of solid walls around the origin, inner faces `apothem` from it;
    wall i's outward normal points at angle 2 pi i / sides."""

    apothem: float = 11.9
    sides: int = 8
    #: The reference's error reduction: the share of the depth pushed out per substep.
    erp: float = 0.9
    #: Ball-wall friction coefficient (the reference multiplies the bodies' coefficients).
    friction: float = 0.55

    def nearest_normals(self, xy, xp=jnp):
        """The outward normals [..., 2, 3] of the two walls flanking the direction of xy:
        the only ones a body inside the polygon, smaller than a side, can touch at once."""
        sector = 2.0 * math.pi / self.sides
        first = xp.floor(xp.arctan2(xy[..., 1], xy[..., 0]) / sector)
        angle = xp.stack([first, first + 1.0], axis=-1) * sector
        return xp.stack([xp.cos(angle), xp.sin(angle), xp.zeros_like(angle)], axis=-1)


def _rim_impulse(slip, accumulated, limit, k_inv, xp):
    """Coulomb friction at a rim point: the accumulated tangential impulse after adding the
    one that stops `slip`, clamped to the disc of radius `limit`."""
    j = accumulated - slip * k_inv
    size = xp.sqrt(xp.sum(j * j, axis=-1, keepdims=True))
    return j * xp.minimum(1.0, limit / xp.maximum(size, 1e-12))


def sphere_impulse(pos, vel, omega, *, walls, floor_normal, floor_friction, radius, mass,
                   inertia, timestep, xp=jnp):
    """The contacts' world-frame impulse [..., 6] (force, torque) on a sphere over one substep.

    pos: the centre [..., 3]; vel, omega: the velocity and world angular velocity the sphere
    would end the substep with without these contacts [..., 3]; walls: `PolygonWalls` or
    None; floor_normal: the floor's normal impulse this substep [..., 1] (0 off the floor),
    which bounds its friction.
    """
    m, r, h = mass, radius, timestep
    # A tangential impulse at the rim moves the rim point by (1/m + r^2/I) per unit.
    k_inv = 1.0 / (1.0 / m + r * r / inertia)
    floor_limit = floor_friction * floor_normal
    if walls is None:  # the floor alone: one contact, solved exactly in one step
        slip = xp.concatenate([vel[..., 0:1] - r * omega[..., 1:2],
                               vel[..., 1:2] + r * omega[..., 0:1]], axis=-1)
        j = _rim_impulse(slip, 0.0, floor_limit, k_inv, xp)
        zero = xp.zeros_like(j[..., :1])
        return xp.concatenate([j, zero, r * j[..., 1:2], -r * j[..., 0:1], zero], axis=-1)
    v, w = vel, omega
    zero = xp.zeros_like(v[..., :1])
    floor_arm = xp.concatenate([zero, zero, -r + zero], axis=-1)
    horizontal = xp.concatenate([1.0 + zero, 1.0 + zero, zero], axis=-1)
    floor_j = xp.zeros_like(v)
    normal = walls.nearest_normals(pos[..., 0:2], xp).astype(pos.dtype)  # [..., 2, 3]
    # [..., 2]: how far the sphere reaches past each of those walls (> 0: in contact).
    depth = xp.sum(pos[..., None, :] * normal, axis=-1) + r - walls.apothem
    target = -walls.erp * xp.maximum(depth, 0.0) / h
    touching = depth > 0.0
    wall_n = [xp.zeros_like(depth[..., 0:1]) for _ in range(2)]
    wall_t = [xp.zeros_like(v) for _ in range(2)]

    def apply(v, w, j, arm):
        return v + j / m, w + _cross(arm, j, xp) / inertia

    for _ in range(SWEEPS):
        for c in range(2):
            u = normal[..., c, :]
            gap = xp.sum(v * u, axis=-1, keepdims=True) - target[..., c:c + 1]
            new = xp.where(touching[..., c:c + 1], xp.maximum(wall_n[c] + m * gap, 0.0), 0.0)
            v = v - (new - wall_n[c]) * u / m
            wall_n[c] = new
            arm = r * u
            slip = v + _cross(w, arm, xp)
            slip = slip - xp.sum(slip * u, axis=-1, keepdims=True) * u
            new_t = _rim_impulse(slip, wall_t[c], walls.friction * new, k_inv, xp)
            v, w = apply(v, w, new_t - wall_t[c], arm)
            wall_t[c] = new_t
        slip = (v + _cross(w, floor_arm, xp)) * horizontal
        new_floor = _rim_impulse(slip, floor_j, floor_limit, k_inv, xp)
        v, w = apply(v, w, new_floor - floor_j, floor_arm)
        floor_j = new_floor
    return xp.concatenate([m * (v - vel), inertia * (w - omega)], axis=-1)


def ball_wrench(ball, walls, qpos, qvel, wrench, timestep, xp=jnp):
    """The ball's contacts for one substep as a world-frame wrench [..., 6], given the
    substep's other wrench on it: the floor's friction and the walls (`PolygonWalls`, or
    None). `ball`: the agent (`agents.BallAgent`: its mass, radius, inertia, friction)."""
    m, inertia, h = ball.mass, ball.inertia, timestep
    v = qvel[..., 0:3] + h * wrench[..., 0:3] / m
    w = _quat_rotate(qpos[..., 3:7], qvel[..., 3:6], xp) + h * wrench[..., 3:6] / inertia
    # The floor's normal impulse: what stops the ball's fall this substep, gravity's
    # included (the ball at rest: m g h; a landing: its momentum as well).
    on_floor = qpos[..., 2:3] < ball.spawn_height + 0.02
    normal = on_floor * xp.maximum(-m * (v[..., 2:3] - GRAVITY * h), 0.0)
    impulse = sphere_impulse(
        qpos[..., 0:3], v, w, walls=walls, floor_normal=normal,
        floor_friction=ball.floor_friction, radius=ball.radius, mass=m, inertia=inertia,
        timestep=h, xp=xp,
    )
    return impulse / h
