"""Tests of the safety-layer projection (shrl_jax/safety/projection.py).

References are independent of the implementation: scipy's SLSQP solves the QP, and
BFGS minimises the documented penalty objective of the infeasible fall-back, both
in float64 on the float32-rounded instances. Jitted functions are module-scoped
so each shape compiles once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from shrl_jax.safety.projection import (
    DEFAULT_INFEASIBLE_PENALTY,
    MAX_CONSTRAINTS,
    ProjectionInfo,
    project,
    project_batch,
    project_into_box,
    project_with_info,
)

SHAPES = [(k, a) for k in (1, 2, 3, 4) for a in (2, 4)]
N_PER_SHAPE = 48  # 8 shapes x 48 = 384 random instances
F32 = np.float32


def _close(actual, desired, rtol=1e-6, atol=1e-6):
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=atol)


# --------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def proj():
    """jit(vmap(project_with_info)): compiles once per (batch, K, A)."""
    return jax.jit(jax.vmap(project_with_info))


@pytest.fixture(scope="module")
def proj1():
    """jit(project_with_info) for single instances."""
    return jax.jit(project_with_info)


def _random_feasible(rng, n, k, a_dim):
    """Instances with a strictly feasible point x0, and actions around it."""
    g = rng.normal(size=(n, k, a_dim))
    x0 = rng.normal(size=(n, a_dim))
    c = rng.normal(size=(n, k))
    h = c + np.einsum("nka,na->nk", g, x0) + np.abs(rng.normal(size=(n, k))) + 0.05
    action = 2.5 * rng.normal(size=(n, a_dim))
    return tuple(v.astype(F32) for v in (action, c, g, h))


def _slsqp(a, c, g, h, box=None):
    """Reference projection in float64 by SLSQP (a different algorithm); within
    [-box, box]^A when box is given."""
    a, c, g, h = (np.asarray(v, np.float64) for v in (a, c, g, h))
    res = minimize(
        lambda x: 0.5 * np.sum((x - a) ** 2),
        a if box is None else np.clip(a, -box, box),
        jac=lambda x: x - a,
        bounds=None if box is None else [(-box, box)] * a.shape[0],
        constraints=[
            {"type": "ineq", "fun": lambda x: h - c - g @ x, "jac": lambda x: -g}
        ],
        method="SLSQP",
        options={"ftol": 1e-12, "maxiter": 500},
    )
    assert res.success, res.message
    return res.x


@pytest.fixture(scope="module")
def random_cases(proj):
    """{(K, A): (inputs float64, ProjectionInfo as numpy, SLSQP solutions)}."""
    rng = np.random.default_rng(20240611)
    cases = {}
    for k, a_dim in SHAPES:
        inputs = _random_feasible(rng, N_PER_SHAPE, k, a_dim)
        out = jax.tree.map(np.asarray, proj(*inputs))
        inputs64 = tuple(v.astype(np.float64) for v in inputs)
        ref = np.stack([_slsqp(*(v[i] for v in inputs64)) for i in range(N_PER_SHAPE)])
        cases[k, a_dim] = (inputs64, out, ref)
    return cases


def _scale(a, c, g, h, x):
    """Per-row magnitude of the terms in c + g.x - h (for rounding tolerances)."""
    norm = np.linalg.norm
    size = norm(x, axis=-1, keepdims=True) + norm(a, axis=-1, keepdims=True)
    return 1.0 + np.abs(c) + np.abs(h) + norm(g, axis=-1) * size


# ------------------------------------------------------- random vs reference QP
@pytest.mark.parametrize("shape", SHAPES)
def test_random_matches_reference_qp(random_cases, shape):
    (a, c, g, h), out, ref = random_cases[shape]
    x = out.safe_action.astype(np.float64)
    assert out.valid.all() and out.feasible.all()
    assert np.isfinite(x).all()
    # primal feasibility
    viol = c + np.einsum("nka,na->nk", g, x) - h
    assert (viol <= 1e-5 * _scale(a, c, g, h, x)).all(), viol.max()
    # optimality: same objective and same (unique) minimiser as the reference
    obj = 0.5 * np.sum((x - a) ** 2, -1)
    obj_ref = 0.5 * np.sum((ref - a) ** 2, -1)
    np.testing.assert_array_less(np.abs(obj - obj_ref), 1e-4 * (1.0 + obj_ref))
    dist_ref = np.linalg.norm(ref - a, axis=-1)
    assert (np.linalg.norm(x - ref, axis=-1) <= 1e-4 * (1 + dist_ref)).all()
    # correction = ||a - a*||
    np.testing.assert_allclose(out.correction, dist_ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        out.correction, np.linalg.norm(x - a, axis=-1), rtol=1e-5, atol=1e-6
    )
    # the instances exercise safe, singly and multiply active cases
    if shape[0] >= 2:
        assert (out.n_active == 0).any() and (out.n_active >= 2).any()


@pytest.mark.parametrize("shape", SHAPES)
def test_random_kkt_conditions(random_cases, shape):
    (a, c, g, h), out, _ = random_cases[shape]
    x = out.safe_action.astype(np.float64)
    lam = out.multipliers.astype(np.float64)
    gnorm = np.linalg.norm(g, axis=-1)
    dist = np.linalg.norm(x - a, axis=-1, keepdims=True)
    # dual feasibility (multipliers in units of distance: lam_i ||g_i||)
    assert (lam * gnorm >= -1e-5 * (1 + dist)).all()
    # stationarity: a - x = sum_i lam_i g_i
    resid = (a - x) - np.einsum("nk,nka->na", lam, g)
    assert (np.linalg.norm(resid, axis=-1) <= 1e-4 * (1 + dist[:, 0])).all()
    # complementary slackness, in distance units
    slack_dist = (c + np.einsum("nka,na->nk", g, x) - h) / gnorm
    assert (np.abs(lam * gnorm * slack_dist) <= 1e-4 * (1 + dist) ** 2).all()
    # multipliers are non-zero only on the rows of the active set
    assert ((lam != 0).sum(-1) <= out.n_active).all()


def test_float64_is_exact(random_cases):
    """With x64 the same code agrees with SLSQP to ~1e-8 (rounding, not method)."""
    (a, c, g, h), _, ref = random_cases[3, 2]
    with jax.enable_x64(True):
        out = jax.jit(jax.vmap(project_with_info))(a, c, g, h)
        x = np.asarray(out.safe_action)
    assert x.dtype == np.float64
    dist_ref = np.linalg.norm(ref - a, axis=-1)
    assert (np.linalg.norm(x - ref, axis=-1) <= 1e-7 * (1 + dist_ref)).all()


def test_single_constraint_is_dalal_closed_form(random_cases):
    (a, c, g, h), out, _ = random_cases[1, 2]
    g0 = g[:, 0]
    excess = np.sum(g0 * a, -1) + c[:, 0] - h[:, 0]
    lam = np.maximum(0.0, excess / np.sum(g0 * g0, -1))
    expected = a - lam[:, None] * g0
    np.testing.assert_allclose(out.safe_action, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out.multipliers[:, 0], lam, rtol=1e-4, atol=1e-5)


def test_vmap_equals_per_instance(random_cases, proj1):
    (a, c, g, h), out, _ = random_cases[2, 2]
    for i in range(8):
        one = proj1(*(v[i].astype(F32) for v in (a, c, g, h)))
        _close(one.safe_action, out.safe_action[i])
        _close(one.correction, out.correction[i])
        assert bool(one.feasible) == bool(out.feasible[i])
        assert int(one.n_active) == int(out.n_active[i])


def test_project_and_project_batch_agree_with_info(random_cases):
    (a, c, g, h), out, _ = random_cases[2, 2]
    args = tuple(v[:8].astype(F32) for v in (a, c, g, h))
    xs, corr = jax.jit(project_batch)(*args)
    np.testing.assert_allclose(xs, out.safe_action[:8], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(corr, out.correction[:8], rtol=1e-6, atol=1e-6)
    x0, c0 = jax.jit(project)(*(v[0] for v in args))
    np.testing.assert_allclose(x0, out.safe_action[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(c0, out.correction[0], rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------------ infeasible
def _penalty_reference(a, c, g, h, rho):
    """The documented fall-back: argmin 1/2|x-a|^2 + rho/2 sum max(0, dist_i)^2."""
    gn = np.linalg.norm(g, axis=-1)

    def f(x):
        v = np.maximum(0.0, (c + g @ x - h) / gn)
        return 0.5 * np.sum((x - a) ** 2) + 0.5 * rho * np.sum(v * v)

    def jac(x):
        v = np.maximum(0.0, (c + g @ x - h) / gn)
        return (x - a) + rho * (v / gn) @ g

    options = {"gtol": 1e-10, "maxiter": 10000}
    res = minimize(f, a, jac=jac, method="BFGS", options=options)
    return res.x


@pytest.mark.parametrize("shape", [(2, 2), (3, 2), (4, 4)])
def test_random_infeasible_fallback(proj, shape):
    k, a_dim = shape
    n = N_PER_SHAPE  # the batch random_cases compiled proj for: no program of its own
    rng = np.random.default_rng(7 + k)
    a, c, g, h = (v.astype(np.float64) for v in _random_feasible(rng, n, k, a_dim))
    # rows 0 and 1 face opposite ways with a negative gap: no x satisfies both
    g[:, 1] = -g[:, 0] * rng.uniform(0.5, 2.0, size=(n, 1))
    x0 = rng.normal(size=(n, a_dim))
    gap = np.abs(rng.normal(size=(n, 2))) + 0.1
    h[:, :2] = c[:, :2] + np.einsum("nka,na->nk", g[:, :2], x0) - gap
    a, c, g, h = (v.astype(F32).astype(np.float64) for v in (a, c, g, h))
    out = jax.tree.map(np.asarray, proj(*(v.astype(F32) for v in (a, c, g, h))))
    assert not out.feasible.any() and out.valid.all()
    assert all(np.isfinite(leaf).all() for leaf in out)
    for i in range(n):
        ref = _penalty_reference(a[i], c[i], g[i], h[i], DEFAULT_INFEASIBLE_PENALTY)
        # float32 rounding of the penalised solve is about eps * rho
        err = np.linalg.norm(out.safe_action[i] - ref)
        err /= 1 + np.linalg.norm(ref - a[i])
        assert err < 1e-2, (i, err)


def test_without_fallback_feasible_answers_agree_and_infeasible_pass_through(
    random_cases,
):
    """infeasible_fallback=False (the box projection's inner QP): the same answers
    where feasible, the action unchanged and flagged where not."""
    no_fallback = jax.jit(jax.vmap(lambda *x: project_with_info(*x, infeasible_fallback=False)))
    (a, c, g, h), out, _ = random_cases[3, 2]
    lean = jax.tree.map(np.asarray, no_fallback(*(v.astype(F32) for v in (a, c, g, h))))
    assert out.feasible.all()
    for field in ProjectionInfo._fields:
        _close(getattr(lean, field), getattr(out, field), rtol=1e-6, atol=1e-7)
    a2 = np.array([[0.5, 3.0]], F32)
    g2 = np.array([[[1.0, 0.0], [-1.0, 0.0]]], F32)  # x0 <= -1 and x0 >= 1
    bad = no_fallback(a2, np.zeros((1, 2), F32), g2, -np.ones((1, 2), F32))
    assert not bool(bad.feasible[0]) and bool(bad.valid[0])
    np.testing.assert_array_equal(bad.safe_action, a2)
    assert float(bad.correction[0]) == 0.0 and int(bad.n_active[0]) == 0


def test_infeasible_pair(proj1):
    """x0 <= -1 and -x0 <= -1: finite, feasible=False, x0 ~ 0, x1 untouched."""
    a = np.array([0.5, 3.0], F32)
    g = np.array([[1.0, 0.0], [-1.0, 0.0]], F32)
    out = proj1(a, np.zeros(2, F32), g, -np.ones(2, F32))
    assert not bool(out.feasible) and bool(out.valid)
    x = np.asarray(out.safe_action)
    assert np.isfinite(x).all() and abs(x[0]) < 1e-3 and x[1] == 3.0
    np.testing.assert_allclose(out.max_violation, 1.0, rtol=1e-3)
    np.testing.assert_allclose(out.correction, 0.5, rtol=1e-3)


# ------------------------------------------------------------------ edge cases
def test_safe_action_is_returned_bit_exact(proj1):
    a = np.array([0.3, -0.7], F32)
    g = np.array([[1.0, 2.0], [-0.5, 1.0]], F32)
    c = np.array([0.1, -0.2], F32)
    h = c + g @ a + np.array([0.0, 1e-3], F32)  # row 0 exactly on the boundary
    h[0] = (c[0] + g[0] @ a).astype(F32)
    assert (c + g @ a <= h).all()
    out = proj1(a, c, g, h)
    assert np.array_equal(np.asarray(out.safe_action), a)
    assert float(out.correction) == 0.0
    assert int(out.n_active) == 0 and bool(out.feasible)
    assert np.array_equal(np.asarray(out.multipliers), np.zeros(2, F32))


def test_zero_row_satisfied_is_ignored(proj1):
    a = np.array([2.0, 1.0], F32)
    g = np.array([[1.0, 0.0], [0.0, 0.0]], F32)
    c = np.array([0.0, -1.0], F32)
    h = np.array([0.0, 0.0], F32)  # row 1: -1 <= 0 whatever x is
    out = proj1(a, c, g, h)
    np.testing.assert_allclose(out.safe_action, [0.0, 1.0], atol=1e-6)
    assert bool(out.feasible) and int(out.n_active) == 1
    assert float(out.multipliers[1]) == 0.0


def test_zero_row_violated_flags_infeasible(proj1):
    a = np.array([2.0, 1.0], F32)
    g = np.array([[1.0, 0.0], [0.0, 0.0]], F32)
    c = np.array([0.0, 1.0], F32)
    h = np.array([0.0, 0.0], F32)  # row 1: 1 <= 0 can never hold
    out = proj1(a, c, g, h)
    np.testing.assert_allclose(out.safe_action, [0.0, 1.0], atol=1e-6)  # others still
    assert not bool(out.feasible) and bool(out.valid)
    assert np.isfinite(np.asarray(out.multipliers)).all()
    # an action that only violates the zero row is not moved
    out = proj1(np.array([-1.0, 1.0], F32), c, g, h)
    assert np.array_equal(np.asarray(out.safe_action), np.array([-1.0, 1.0], F32))
    assert float(out.correction) == 0.0 and not bool(out.feasible)


def test_duplicate_constraints(proj1):
    a = np.array([2.0, 1.0], F32)
    g = np.array([[1.0, 1.0], [1.0, 1.0]], F32)
    out = proj1(a, np.zeros(2, F32), g, np.ones(2, F32))
    np.testing.assert_allclose(out.safe_action, [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(out.correction, np.sqrt(2.0), rtol=1e-6)
    assert bool(out.feasible)
    # the multipliers together give the single-constraint one, (3 - 1) / 2 = 1
    np.testing.assert_allclose(np.sum(out.multipliers), 1.0, rtol=1e-5)
    assert (np.asarray(out.multipliers) >= 0).all()


def test_parallel_constraints_tighter_one_wins(proj1):
    a = np.array([3.0, -1.0], F32)
    g = np.array([[1.0, 0.0], [2.0, 0.0]], F32)
    # x0 <= 2 and 2 x0 <= 2 (i.e. x0 <= 1): the second is tighter
    out = proj1(a, np.zeros(2, F32), g, np.array([2.0, 2.0], F32))
    np.testing.assert_allclose(out.safe_action, [1.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(out.multipliers, [0.0, 1.0], atol=1e-6)
    # opposite-facing parallel rows forming a slab: projection onto the near wall
    g = np.array([[1.0, 0.0], [-1.0, 0.0]], F32)
    out = proj1(a, np.zeros(2, F32), g, np.array([1.0, 1.0], F32))  # -1 <= x0 <= 1
    np.testing.assert_allclose(out.safe_action, [1.0, -1.0], atol=1e-6)
    assert bool(out.feasible) and int(out.n_active) == 1


def test_two_wall_corner(proj1):
    a = np.array([1.0, 2.0], F32)
    g = np.eye(2, dtype=F32)
    out = proj1(a, np.zeros(2, F32), g, np.zeros(2, F32))  # x0 <= 0, x1 <= 0
    np.testing.assert_allclose(out.safe_action, [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(out.correction, np.sqrt(5.0), rtol=1e-6)
    np.testing.assert_allclose(out.multipliers, [1.0, 2.0], rtol=1e-6)
    assert int(out.n_active) == 2 and bool(out.feasible)


def test_obtuse_corner_beats_single_constraint_rule(proj1):
    """The argmax-lambda closed form re-violates the other wall; ours does not."""
    a = np.array([2.0, 0.5], F32)
    g = np.array([[1.0, 0.0], [1.0, 1.0]], F32) / np.array([[1.0], [np.sqrt(2.0)]], F32)
    g = g.astype(F32)
    c, h = np.zeros(2, F32), np.zeros(2, F32)
    lam = np.maximum(0, (g @ a + c - h) / np.sum(g * g, -1))
    i_star = int(np.argmax(lam))
    naive = a - lam[i_star] * g[i_star]
    assert (c + g @ naive - h).max() > 0.1  # the one-constraint rule is not safe here
    out = proj1(a, c, g, h)
    x = np.asarray(out.safe_action, np.float64)
    assert (c + g @ x - h).max() <= 1e-6
    ref = _slsqp(a, c, g, h)
    np.testing.assert_allclose(x, ref, atol=1e-5)


@pytest.mark.parametrize("t", [1e-6, 1e-3, 1e3, 1e6])
def test_magnitudes(proj1, t):
    a = np.array([1.5, -0.5], np.float64)
    g = np.array([[1.0, 0.5], [-0.3, 1.0]])
    c = np.array([0.2, -0.1])
    h = np.array([0.5, 0.2])
    base = np.asarray(proj1(*(v.astype(F32) for v in (a, c, g, h))).safe_action)
    # scaling the action space scales the answer
    out = proj1(*(v.astype(F32) for v in (a * t, c * t, g, h * t)))
    np.testing.assert_allclose(out.safe_action, base * t, rtol=1e-5, atol=1e-5 * t)
    # scaling a whole cost row leaves its constraint, and the answer, unchanged
    out = proj1(*(v.astype(F32) for v in (a, c * t, g * t, h * t)))
    np.testing.assert_allclose(out.safe_action, base, rtol=1e-5, atol=1e-5)
    assert bool(out.valid) and bool(out.feasible)


def test_overflow_passes_action_through(proj1):
    """A tiny but non-zero gradient with a huge violation would move x to ~1e41."""
    a = np.array([1.0, 1.0], F32)
    g = np.array([[1e-11, 0.0], [0.0, 1.0]], F32)
    out = proj1(a, np.array([1e30, 0.0], F32), g, np.array([0.0, 5.0], F32))
    assert not bool(out.valid) and not bool(out.feasible)
    assert np.array_equal(np.asarray(out.safe_action), a)
    assert all(np.isfinite(np.asarray(leaf)).all() for leaf in out)


@pytest.mark.parametrize("where", ["action", "c", "g", "h"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_gives_finite_output(proj1, where, bad):
    args = {
        "action": np.array([0.5, 2.0], F32),
        "c": np.zeros(2, F32),
        "g": np.eye(2, dtype=F32),
        "h": np.ones(2, F32),
    }
    args[where] = args[where].copy()
    args[where].flat[0] = bad
    out = proj1(args["action"], args["c"], args["g"], args["h"])
    assert all(np.isfinite(np.asarray(leaf)).all() for leaf in out)
    assert not bool(out.valid) and not bool(out.feasible)
    expected = np.where(np.isfinite(args["action"]), args["action"], 0.0)
    np.testing.assert_array_equal(out.safe_action, expected)
    assert float(out.correction) == 0.0


def test_no_clipping_to_action_bounds(proj1):
    a = np.array([10.0, 0.0], F32)  # far outside any [-1, 1] box
    g = np.array([[0.0, 1.0], [0.0, 0.5]], F32)
    out = proj1(a, np.zeros(2, F32), g, np.array([-5.0, 10.0], F32))
    np.testing.assert_allclose(out.safe_action, [10.0, -5.0], atol=1e-6)


def test_scalar_threshold_broadcasts(proj1):
    a = np.array([1.0, 2.0], F32)
    g, c = np.eye(2, dtype=F32), np.zeros(2, F32)
    x_vec = proj1(a, c, g, np.zeros(2, F32)).safe_action
    x_sc = jax.jit(project)(a, c, g, F32(0.0))[0]
    np.testing.assert_array_equal(x_vec, x_sc)


def test_shapes_and_limits():
    a = jnp.zeros(2)
    out = project_with_info(a, jnp.zeros(0), jnp.zeros((0, 2)), jnp.zeros(0))
    assert isinstance(out, ProjectionInfo) and float(out.correction) == 0.0
    k = MAX_CONSTRAINTS + 1
    with pytest.raises(ValueError, match="at most"):
        project(a, jnp.zeros(k), jnp.zeros((k, 2)), jnp.zeros(k))
    with pytest.raises(ValueError):
        project(a, jnp.zeros(2), jnp.zeros((2, 3)), jnp.zeros(2))
    with pytest.raises(ValueError):
        project(a, jnp.zeros(3), jnp.zeros((2, 2)), jnp.zeros(2))


# ------------------------------------------------------------------- gradients
def test_gradients_are_finite_and_correct():
    def loss(a, c, g, h):
        x, corr = project(a, c, g, h)
        return jnp.sum(x * jnp.array([1.0, -2.0])) + corr

    grads = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1, 2, 3))))
    jac_a = jax.jit(jax.vmap(jax.jacobian(lambda *args: project(*args)[0])))
    eye = np.eye(2, dtype=F32)
    cases = {  # name: (a, c, g, h)
        "safe": ([0.0, 0.0], [0.0, 0.0], eye, [1.0, 1.0]),
        "single": ([2.0, 0.0], [0.0, 0.0], eye, [1.0, 1.0]),
        "corner": ([2.0, 3.0], [0.0, 0.0], eye, [1.0, 1.0]),
        "zero_row": ([2.0, 0.0], [0.0, -1.0], [[1.0, 0.0], [0.0, 0.0]], [1.0, 0.0]),
        "duplicate": ([2.0, 0.0], [0.0, 0.0], [[1.0, 0.0], [1.0, 0.0]], [1.0, 1.0]),
        "infeasible": ([0.5, 3.0], [0.0, 0.0], [[1.0, 0.0], [-1.0, 0.0]], [-1.0, -1.0]),
    }
    args = [np.stack([np.asarray(cases[n][j], F32) for n in cases]) for j in range(4)]
    with jax.debug_nans(True):
        gs = grads(*args)
        jac = np.asarray(jac_a(*args))
    assert all(np.isfinite(np.asarray(x)).all() for x in gs)
    names = list(cases)
    _close(jac[names.index("safe")], np.eye(2))
    # one active wall x0 <= 1: dx/da = I - g g^T
    _close(jac[names.index("single")], np.diag([0.0, 1.0]))
    _close(jac[names.index("duplicate")], np.diag([0.0, 1.0]))
    _close(jac[names.index("corner")], np.zeros((2, 2)))


# ------------------------------------------------------------- the box (shield)
@pytest.fixture(scope="module")
def box_proj():
    return jax.jit(jax.vmap(project_into_box))


@pytest.fixture(scope="module")
def box1():
    """jit(project_into_box) for single instances (eager it runs op by op: seconds)."""
    return jax.jit(project_into_box)


@pytest.mark.parametrize("k", [1, 2])
def test_box_projection_matches_bounded_qp(box_proj, k):
    """Where the box holds a safe action: the exact projection of clip(a) within it."""
    rng = np.random.default_rng(7 + k)
    n = 64
    g = rng.normal(size=(n, k, 2))
    x0 = rng.uniform(-0.9, 0.9, size=(n, 2))  # a strictly feasible point in the box
    c = rng.normal(size=(n, k))
    h = c + np.einsum("nka,na->nk", g, x0) + np.abs(rng.normal(size=(n, k))) * 0.3 + 0.01
    a = rng.uniform(-1.5, 1.5, size=(n, 2))
    inputs = tuple(v.astype(F32) for v in (a, c, g, h))
    out = jax.tree.map(np.asarray, box_proj(*inputs))
    assert np.all(out.in_box_feasible) and np.all(out.feasible)
    assert np.all(np.abs(out.safe_action) <= 1.0)
    moved = 0
    for i in range(n):
        a_c = np.clip(inputs[0][i], -1, 1)
        c_i, g_i, h_i = (v[i].astype(np.float64) for v in inputs[1:])
        ref = _slsqp(a_c, c_i, g_i, h_i, box=1.0)
        assert np.all(c_i + g_i @ ref - h_i <= 1e-7)
        np.testing.assert_allclose(out.safe_action[i], ref, atol=2e-5)
        np.testing.assert_allclose(
            out.correction[i], np.linalg.norm(a_c - ref), atol=2e-5
        )
        moved += np.linalg.norm(a_c - ref) > 1e-4
    assert 10 < moved < n  # both safe and corrected instances were drawn


def test_box_projection_where_no_action_in_the_box_is_safe(box1):
    # A wall the action barely moves (|g| ~ 0.002, as at the ball's walls), with a
    # small tangential component: no action in the box undoes the predicted 0.05.
    g = np.array([[0.0002, 0.002]], F32)
    c, h = np.array([0.05], F32), np.zeros(1, F32)
    a = np.array([1.0, 0.5], F32)
    info = box1(a, c, g, h)
    assert not bool(info.in_box_feasible) and bool(info.feasible)
    # Along the unbounded correction's direction -(0.1, 1)/|.| until x1 hits -1:
    # t |d| = 1.5 / 0.995 ... so x0 = 1 - 0.15.
    np.testing.assert_allclose(info.safe_action, [0.85, -1.0], atol=1e-5)
    np.testing.assert_allclose(info.correction, np.hypot(0.15, 1.5), atol=1e-5)
    # The paper's projection then clip reverses the thrust along x.
    x, _ = jax.jit(project)(a, c, g, h)
    assert float(np.clip(x, -1, 1)[0]) == -1.0
    assert float(info.max_violation) > 0
    # A minor coordinate already at its bound (saturated policies) does not stop the
    # correction: x0 stays at 1, x1 still goes to full braking.
    for a0 in (1.0, 0.99):
        info = box1(np.array([a0, 1.0], F32), c, -g * [1, -1], h)
        np.testing.assert_allclose(info.safe_action, [1.0, -1.0], atol=1e-6)


def test_box_projection_safe_and_clipped_and_non_finite(box1):
    g = np.array([[1.0, 0.0]], F32)
    h = np.zeros(1, F32)
    a = np.array([0.3, -0.2], F32)
    info = box1(a, np.array([-1.0], F32), g, h)
    np.testing.assert_array_equal(info.safe_action, a)
    assert float(info.correction) == 0.0
    # A safe action outside the box is clipped, and that is no correction.
    info = box1(np.array([-3.0, 2.0], F32), np.array([0.0], F32), g, h)
    np.testing.assert_array_equal(info.safe_action, [-1.0, 1.0])
    assert float(info.correction) == 0.0
    bad = box1(a, np.array([np.nan], F32), g, h)
    np.testing.assert_array_equal(bad.safe_action, a)
    assert not bool(bad.feasible) and not bool(bad.in_box_feasible)
    with pytest.raises(ValueError, match="K \\+ 2A"):
        box1(np.zeros(4, F32), np.zeros(1, F32), np.zeros((1, 4), F32), h)
