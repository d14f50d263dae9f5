"""The ball's contacts (envs_mjx.contacts) against hand computations of pybullet's law:
the push-out at erp x depth per substep, Coulomb's bound, rolling without slip, the corner.

Pure functions on numpy and jax.numpy alike; no physics engine here.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.agents import BallAgent
from envs_mjx.contacts import PolygonWalls, sphere_impulse

BALL = BallAgent()
H = 1.0 / 30.0
WALLS = PolygonWalls()
M, R, I = BALL.mass, BALL.radius, BALL.inertia


def impulse(pos, vel, omega, walls=WALLS, normal=None, xp=np, friction=BALL.floor_friction):
    pos, vel, omega = (xp.asarray(a, dtype=xp.float64 if xp is np else xp.float32)
                       for a in (pos, vel, omega))
    normal = M * 9.81 * H if normal is None else normal
    return np.asarray(sphere_impulse(
        pos, vel, omega, walls=walls, floor_normal=xp.asarray([normal], dtype=pos.dtype),
        floor_friction=friction, radius=R, mass=M, inertia=I, timestep=H, xp=xp))


def test_rolling_ball_needs_no_impulse():
    v = 3.0
    out = impulse([0.0, 0.0, R], [v, 0.0, 0.0], [0.0, v / R, 0.0])
    np.testing.assert_allclose(out, 0.0, atol=1e-12)


def test_sliding_ball_is_slowed_by_mu_n_only():
    """No spin, 8 m/s: the friction impulse is mu N h, not what stops the slip (MuJoCo's
    soft floor stopped it within one substep and threw the ball up)."""
    normal = M * 9.81 * H
    out = impulse([0.0, 0.0, R], [8.0, 0.0, 0.0], [0.0, 0.0, 0.0], normal=normal)
    assert out[0] == pytest.approx(-BALL.floor_friction * normal, rel=1e-9)
    # Its torque at the contact point (0, 0, -r) spins the ball up toward rolling.
    assert out[4] == pytest.approx(R * BALL.floor_friction * normal, rel=1e-9)
    np.testing.assert_allclose(out[[1, 2, 3, 5]], 0.0, atol=1e-12)


def test_slow_slip_is_stopped_exactly():
    """Below Coulomb's bound the rim point ends the substep at rest (no slip)."""
    v, w = 0.05, 0.0
    out = impulse([0.0, 0.0, R], [v, 0.0, 0.0], [0.0, w, 0.0])
    v_after = v + out[0] / M
    w_after = w + out[4] / I
    assert v_after - R * w_after == pytest.approx(0.0, abs=1e-12)


def test_wall_push_out_is_erp_times_depth():
    """Frictionless, past the x = +11.9 wall by d: the outward speed after the substep is
    -erp d / h whatever the speed coming in."""
    walls = PolygonWalls(friction=0.0)
    d = 0.07
    for v_in in (0.5, 4.0, 9.0):
        out = impulse([11.9 - R + d, 0.0, R], [v_in, 0.0, 0.0], [0.0, 0.0, 0.0],
                      walls=walls, friction=0.0)
        assert v_in + out[0] / M == pytest.approx(-walls.erp * d / H, rel=1e-9)
        np.testing.assert_allclose(out[1:], 0.0, atol=1e-12)


def test_wall_only_pushes():
    """Moving out of the wall faster than the push-out: no impulse (it never pulls)."""
    d = 0.01
    out = impulse([11.9 - R + d, 0.0, R], [-2.0, 0.0, 0.0], [0.0, 0.0, 0.0], friction=0.0)
    np.testing.assert_allclose(out, 0.0, atol=1e-12)
    # Short of the wall: nothing either.
    out = impulse([11.0, 0.0, R], [5.0, 0.0, 0.0], [0.0, 5.0 / R, 0.0])
    np.testing.assert_allclose(out, 0.0, atol=1e-9)


def test_spin_against_the_wall_lifts_the_ball():
    """A rolling ball meets the wall: its rim slides down the wall at v, so friction pushes it
    up and brakes the spin; the friction impulse sticks the rim (far inside mu j_n) by
    1/m + r^2/I, as worked out by hand here (the floor's friction off)."""
    v = 6.0
    out = impulse([11.9 - R + 0.05, 0.0, R], [v, 0.0, 0.0], [0.0, v / R, 0.0], friction=0.0)
    j_stick = v / (1.0 / M + R * R / I)
    assert out[2] == pytest.approx(j_stick, rel=1e-6)
    assert out[4] == pytest.approx(-R * j_stick, rel=1e-6)
    assert abs(out[2]) < WALLS.friction * abs(out[0])


def test_corner_pushes_out_of_both_walls():
    """Past both walls of the octagon's corner at x = 11.9 and the 45-degree wall: the
    sweeps approach the push-out along both normals at once (five sweeps, as the
    reference's five solver iterations, leave the coupled pair within 10%)."""
    walls = PolygonWalls(friction=0.0)
    u0, u1 = np.array([1.0, 0.0]), np.array([np.sqrt(0.5), np.sqrt(0.5)])
    # The corner's vertex, moved in along both walls' depth d.
    d = 0.03
    vertex = np.linalg.solve(np.stack([u0, u1]), [11.9, 11.9])
    centre = vertex - np.linalg.solve(np.stack([u0, u1]), [R - d, R - d])
    out = impulse([*centre, R], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0], walls=walls, friction=0.0)
    v_after = np.array([1.0, 1.0]) + out[:2] / M
    for u in (u0, u1):
        assert v_after @ u == pytest.approx(-walls.erp * d / H, rel=0.1)


def test_nearest_walls_flank_the_direction():
    angles = np.deg2rad([0.0, 10.0, 44.0, 100.0, 200.0, 359.0])
    xy = 5.0 * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    normals = WALLS.nearest_normals(xy, np)
    wall_angles = np.rad2deg(np.arctan2(normals[..., 1], normals[..., 0])) % 360
    for a, (lo, hi) in zip(np.rad2deg(angles), wall_angles):
        assert (lo <= a < hi) or (hi == 0.0 and a >= lo), (a, lo, hi)


def test_numpy_and_jax_agree():
    rng = np.random.default_rng(0)
    pos = np.concatenate([rng.uniform(-11.5, 11.5, (64, 2)), np.full((64, 1), R)], axis=-1)
    vel, omega = rng.normal(0, 4, (64, 3)), rng.normal(0, 8, (64, 3))
    args = {"walls": WALLS, "floor_normal": np.full((64, 1), M * 9.81 * H),
            "floor_friction": BALL.floor_friction, "radius": R, "mass": M, "inertia": I,
            "timestep": H}
    ours = np.asarray(sphere_impulse(jnp.asarray(pos, jnp.float32), jnp.asarray(vel, jnp.float32),
                                     jnp.asarray(omega, jnp.float32), xp=jnp, **args))
    theirs = sphere_impulse(pos, vel, omega, xp=np, **args)
    np.testing.assert_allclose(ours, theirs, rtol=1e-4, atol=1e-5)
    assert np.abs(theirs[:, 0:3]).max() > 0.1  # some of them touched
