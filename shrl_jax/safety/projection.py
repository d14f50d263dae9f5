"""Safety-layer action projection (Dalal et al. 2018; paper section 4.2, eq. 3).

The safe action is the Euclidean projection of the proposed action onto the actions
whose linearised next costs stay under their thresholds; this module solves that small
QP exactly for any set of active constraints (:func:`project_with_info`,
:func:`project`), and within an action box (:func:`project_into_box`). All functions are
pure ``jax.numpy`` with static shapes, ``jit``- and ``vmap``-able.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

MAX_CONSTRAINTS = 6
"""Largest ``K`` accepted: the solver builds ``2^K`` candidates per action."""

DEFAULT_INFEASIBLE_PENALTY = 1e4
"""Penalty weight ``rho`` of the fall-back used when the constraints are infeasible."""

DEFAULT_ZERO_TOL = 1e-12
"""Rows with ``||g_i|| <= zero_tol`` are treated as independent of the action."""

_DEP_EPS = 64.0  # rows closer than this (in eps) to the span of others are dependent
_FEAS_EPS = 256.0  # primal-feasibility tolerance, in eps times the problem scale


class ProjectionInfo(NamedTuple):
    """Everything :func:`project_with_info` knows about one projection."""

    safe_action: jax.Array
    """[A] the projected action ``a*`` (the input action itself when it is safe)."""
    correction: jax.Array
    """[] ``||a - a*||``, exactly 0.0 when the action was already safe."""
    multipliers: jax.Array
    """[K] Lagrange multipliers (``a - a* = sum_i lambda_i g_i``); 0 for inactive rows.
    In the infeasible fall-back they are the penalty multipliers ``rho * violation``
    (in the units of the original rows), not KKT multipliers."""
    feasible: jax.Array
    """[] bool: some action satisfies every constraint (within tolerance).
    False if the rows with action dependence contradict each other, or if a row
    with ``g_i ~ 0`` is violated (no action can fix it), or if ``valid`` is False."""
    n_active: jax.Array
    """[] int32: size of the active set the answer was computed on (0 when safe;
    in the infeasible fall-back, the number of rows the penalty acts on)."""
    max_violation: jax.Array
    """[] ``max(0, max_i c_i + g_i^T a* - h_i)`` in the units of the costs."""
    valid: jax.Array
    """[] bool: inputs were finite and the result did not overflow. When False the
    action is passed through (non-finite entries replaced by 0), correction,
    multipliers and max_violation are 0, feasible is False and n_active is 0."""


def _subset_masks(k: int, max_size: int | None = None) -> np.ndarray:
    """The subsets of range(k) with at most `max_size` elements (all 2^k by default)
    as a [P, k] bool array, smallest sets first.

    Ordering by size makes ``argmin`` prefer the smaller of two equally good sets.
    """
    size = k if max_size is None else max_size
    subsets = sorted(
        (s for s in range(2**k) if bin(s).count("1") <= size),
        key=lambda s: (bin(s).count("1"), s),
    )
    return np.array([[(s >> i) & 1 for i in range(k)] for s in subsets], dtype=bool)


def _cholesky(m: jax.Array, floor: float) -> list[list[jax.Array]]:
    """Unrolled Cholesky factor of a batch of small SPD matrices [..., k, k].

    Returns the lower factor as nested lists of [...] arrays (k is static and at
    most MAX_CONSTRAINTS, so unrolling keeps every op a fused elementwise op).
    Pivots are floored at ``floor`` (the regularisation), so linearly dependent
    rows never divide by zero.
    """
    k = m.shape[-1]
    low: list[list] = [[None] * k for _ in range(k)]
    for j in range(k):
        acc = m[..., j, j]
        for p in range(j):
            acc = acc - low[j][p] ** 2
        piv = jnp.sqrt(jnp.maximum(acc, floor))
        low[j][j] = piv
        for i in range(j + 1, k):
            acc = m[..., i, j]
            for p in range(j):
                acc = acc - low[i][p] * low[j][p]
            low[i][j] = acc / piv
    return low


def _cholesky_solve(low: list[list[jax.Array]], rhs: jax.Array) -> jax.Array:
    """Solve ``L L^T x = rhs`` for rhs [..., k] with the factor from _cholesky."""
    k = len(low)
    y: list[jax.Array] = []
    for i in range(k):
        acc = rhs[..., i]
        for p in range(i):
            acc = acc - low[i][p] * y[p]
        y.append(acc / low[i][i])
    x: list[jax.Array] = [None] * k  # type: ignore[list-item]
    for i in reversed(range(k)):
        acc = y[i]
        for p in range(i + 1, k):
            acc = acc - low[p][i] * x[p]
        x[i] = acc / low[i][i]
    return jnp.stack(x, axis=-1)


def _affine_projections(
    rows: jax.Array, masks: jax.Array, slack: jax.Array, dep_tol: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Minimum-norm ``d`` with ``rows_S d = slack_S``, for every subset ``S``.

    rows: [K, A] unit rows; masks: [P, K] bool subsets; slack: [K].
    Returns d [P, A], multipliers [P, K] (``d = -rows^T lam``), used [P, K].

    Works on a QR factorisation ``rows_S^T = Q R`` by modified Gram-Schmidt,
    unrolled over the static K: ``R^T y = slack_S``, ``d = Q y``, ``R lam = -y``.
    Unlike the normal equations ``(G G^T) lam = -slack`` this loses only
    ``eps / angle`` (not ``eps / angle^2``) for nearly parallel rows. A row whose
    component orthogonal to the earlier rows of ``S`` is below ``dep_tol`` is
    linearly dependent on them and is dropped from the set; nothing is lost,
    since the set without it is enumerated as well.
    """
    k = rows.shape[0]
    n_sets = masks.shape[0]
    dtype = rows.dtype
    q: list[jax.Array] = []  # [P, A] orthonormal directions (0 for unused rows)
    r: dict[tuple[int, int], jax.Array] = {}  # R[j, i], j <= i, each [P]
    used: list[jax.Array] = []
    for i in range(k):
        v = jnp.where(masks[:, i : i + 1], rows[i][None, :], 0.0).astype(dtype)
        for j in range(i):
            r[j, i] = jnp.sum(q[j] * v, axis=-1)
            v = v - r[j, i][:, None] * q[j]
        nrm = _safe_norm(v)
        use = masks[:, i] & (nrm > dep_tol)
        r[i, i] = jnp.where(use, nrm, 1.0)
        q.append(jnp.where(use[:, None], v / r[i, i][:, None], 0.0))
        for j in range(i):
            r[j, i] = jnp.where(use, r[j, i], 0.0)
        used.append(use)
    # R^T y = slack_S (forward substitution)
    y: list[jax.Array] = []
    for i in range(k):
        acc = jnp.broadcast_to(slack[i], (n_sets,)).astype(dtype)
        for j in range(i):
            acc = acc - r[j, i] * y[j]
        y.append(jnp.where(used[i], acc / r[i, i], 0.0))
    d = sum(q[i] * y[i][:, None] for i in range(k))
    # R lam = -y (back substitution)
    lam: list[jax.Array] = [None] * k  # type: ignore[list-item]
    for i in reversed(range(k)):
        acc = -y[i]
        for j in range(i + 1, k):
            acc = acc - r[i, j] * lam[j]
        lam[i] = jnp.where(used[i], acc / r[i, i], 0.0)
    return d, jnp.stack(lam, axis=-1), jnp.stack(used, axis=-1)


def _safe_norm(v: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm with a finite gradient at 0 (no inf * 0 in backprop)."""
    sq = jnp.sum(v * v, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _norm_no_overflow(v: jax.Array) -> jax.Array:
    """``_safe_norm`` over the last axis, also where the squares overflow (entries past
    ~1e19 in float32): there the entries are first divided by the largest. Identical
    to ``_safe_norm`` wherever that is finite."""
    plain = _safe_norm(v)
    over = ~jnp.isfinite(plain)
    unit = jnp.where(over, jnp.max(jnp.abs(v), axis=-1), 1.0)
    return jnp.where(over, unit * _safe_norm(v / unit[..., None]), plain)


def _power_of_two_near(m: jax.Array) -> jax.Array:
    """A power of two within a factor 2 of ``m > 0`` (2 for m = 0), kept in the normal
    range of m's dtype so that it and its inverse are exact."""
    info = jnp.finfo(m.dtype)
    _, e = jnp.frexp(jnp.where(m > 0, m, 1.0))
    e = jnp.clip(e, info.minexp + 1, info.maxexp - 2)
    return jnp.ldexp(jnp.ones((), m.dtype), e)


def _check_shapes(action, c, g, h) -> tuple[int, int]:
    if action.ndim != 1:
        raise ValueError(f"action must have shape [A], got {action.shape}")
    if g.ndim != 2 or g.shape[1] != action.shape[0]:
        raise ValueError(f"g must have shape [K, A={action.shape[0]}], got {g.shape}")
    k = g.shape[0]
    if c.shape != (k,):
        raise ValueError(f"c must have shape [K={k}], got {c.shape}")
    if h.shape not in ((), (k,)):
        raise ValueError(f"h must be a scalar or have shape [K={k}], got {h.shape}")
    if k > MAX_CONSTRAINTS:
        raise ValueError(
            f"project supports at most {MAX_CONSTRAINTS} constraints (got K={k}): it "
            f"enumerates 2^K active sets; use an iterative QP solver for more."
        )
    return k, action.shape[0]


def project_with_info(
    action: jax.Array,
    c: jax.Array,
    g: jax.Array,
    h: jax.Array,
    *,
    infeasible_penalty: float = DEFAULT_INFEASIBLE_PENALTY,
    zero_tol: float = DEFAULT_ZERO_TOL,
    infeasible_fallback: bool = True,
) -> ProjectionInfo:
    """Exact safety-layer projection (paper eq. 3) with diagnostics:
    ``min_x 1/2 ||x - a||^2  s.t.  c_i + g_i^T x <= h_i`` for one action.

    The closed form of Dalal et al. (``lambda_i = max(0, (g_i^T a + c_i - h_i) /
    (g_i^T g_i + eps))``, ``a* = a - lambda_{i*} g_{i*}``) is exact only while a single
    constraint is active. This function solves the small QP exactly for any active set
    by enumerating the candidate active sets (below); with one active constraint its
    answer coincides with that closed form.

    Args: action [A]; c [K] current costs; g [K, A] cost gradients (the cost model,
    paper eq. 2); h [K] or scalar thresholds; rows with ``||g_i|| <= zero_tol`` are
    constant in x; ``infeasible_fallback=False`` skips the fall-back below (for callers
    that discard the answer where ``feasible`` is False).

    Method: rows are normalised (violations become distances, tolerances scale-free);
    for every set S of at most min(K, A) rows the candidate is the projection onto
    ``{g_i^T x = h_i - c_i, i in S}`` by a masked, unrolled QR (dependent rows
    dropped, so no system is singular); of the primal-feasible candidates, those with
    lam >= 0 are preferred and the nearest one is returned. Exact: the projection is
    itself a candidate, for the independent subset of its active rows with
    non-negative multipliers (at most A rows). One active row reproduces Dalal et al.'s
    closed form. K is at most ``MAX_CONSTRAINTS``.

    Edge cases:
    - a safe action is returned bit-for-bit, correction exactly 0;
    - a violated row with g ~ 0 cannot be helped: the other rows are projected onto
      and ``feasible`` is False (such a row is judged at the answer ``a*``);
    - infeasible rows: the exact minimiser of the penalised problem
      ``1/2 ||x - a||^2 + rho/2 sum_i max(0, dist_i(x))^2`` (``rho =
      infeasible_penalty``), by enumerating the 2^K violated sets; unique, finite,
      ``feasible`` False, multipliers ``rho * violation``;
    - non-finite input: the action passes through with non-finite entries set to 0,
      ``valid`` and ``feasible`` False; outputs and gradients stay finite otherwise;
    - any scale: the candidates are solved in units of a power of two near the largest
      distance to a wall (exact), so only an answer past the dtype's range is invalid;
    - action bounds are ignored (see ``project_into_box``).
    """
    action = jnp.asarray(action)
    c = jnp.asarray(c)
    g = jnp.asarray(g)
    h = jnp.asarray(h)
    k, _ = _check_shapes(action, c, g, h)
    dtype = jnp.result_type(action, c, g, h)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.dtype(jnp.float32)
    dtype = jnp.promote_types(dtype, jnp.float32)
    action, c, g = action.astype(dtype), c.astype(dtype), g.astype(dtype)
    h = jnp.broadcast_to(h.astype(dtype), (k,))

    if k == 0:
        fin = jnp.all(jnp.isfinite(action))
        return ProjectionInfo(
            safe_action=jnp.where(jnp.isfinite(action), action, 0.0),
            correction=jnp.zeros((), dtype),
            multipliers=jnp.zeros((0,), dtype),
            feasible=fin,
            n_active=jnp.zeros((), jnp.int32),
            max_violation=jnp.zeros((), dtype),
            valid=fin,
        )

    eps = float(jnp.finfo(dtype).eps)
    dep_tol = _DEP_EPS * eps
    rtol = _FEAS_EPS * eps

    # SANITISE: every later op sees finite numbers, so no NaN reaches a gradient.
    input_finite = (
        jnp.all(jnp.isfinite(action))
        & jnp.all(jnp.isfinite(c))
        & jnp.all(jnp.isfinite(g))
        & jnp.all(jnp.isfinite(h))
    )
    a0 = jnp.where(jnp.isfinite(action), action, 0.0)
    c0 = jnp.where(input_finite, c, 0.0)
    g0 = jnp.where(input_finite, g, 0.0)
    h0 = jnp.where(input_finite, h, 0.0)
    a_in = jnp.where(input_finite, a0, 0.0)

    # NORMALISE ROWS (max-abs scaling first, so the norm neither under- nor overflows)
    gmax = jnp.max(jnp.abs(g0), axis=-1)
    has_mag = gmax > 0
    gscale = jnp.where(has_mag, gmax, 1.0)
    gs = g0 / gscale[:, None]
    sumsq = jnp.sum(gs * gs, axis=-1)
    norm = jnp.where(has_mag, gscale * jnp.sqrt(jnp.where(has_mag, sumsq, 1.0)), 0.0)
    zero = ~(norm > zero_tol)
    norm_safe = jnp.where(zero, 1.0, norm)
    gn = jnp.where(zero[:, None], 0.0, g0 / norm_safe[:, None])  # [K, A] unit rows

    viol_raw = c0 + g0 @ a_in - h0  # > 0: row violated by the proposed action
    ok_raw = viol_raw <= 0
    a_safe = jnp.all(ok_raw | zero)  # everything the action can influence is fine
    slack = jnp.where(zero, 0.0, -viol_raw / norm_safe)  # signed distance to wall i
    # A tiny g_i with a large violation can overflow; flag it and compute on zeros.
    slack_finite = jnp.all(jnp.isfinite(slack))
    slack = jnp.where(slack_finite, slack, 0.0)
    # Solve in units of a power of two near the largest slack: exact (a result that
    # fits is unchanged bit for bit), but the squared distances that rank the
    # candidates neither overflow (past ~1e19 in float32 every one was inf, and the
    # empty set, the unmoved action, won) nor underflow.
    unit = jax.lax.stop_gradient(_power_of_two_near(jnp.max(jnp.abs(slack))))
    slack = slack / unit
    scale = jnp.max(jnp.abs(slack))

    # CANDIDATE ACTIVE SETS
    # Feasible branch: sets of at most A rows (see above); fall-back: all 2^K.
    masks = jnp.asarray(_subset_masks(k, min(k, action.shape[-1]))) & ~zero[None, :]
    empty = ~jnp.any(masks, axis=-1)  # masks: [P, K]

    # FEASIBLE BRANCH: exact projection onto each affine set, then select
    d, lam, used = _affine_projections(gn, masks, slack, dep_tol)

    d_sg, lam_sg = jax.lax.stop_gradient(d), jax.lax.stop_gradient(lam)
    dist2 = jnp.sum(d_sg * d_sg, axis=-1)
    slack_sg = jax.lax.stop_gradient(slack)
    # Per-row tolerance: the rounding error of g_i^T d - slack_i scales with both.
    tol = rtol * (jnp.abs(slack_sg)[None, :] + _safe_norm(d_sg)[:, None])  # [P, K]
    resid = d_sg @ gn.T - slack_sg  # [P, K], > 0 violates
    primal_ok = jnp.all((resid <= tol) | zero[None, :], axis=-1)
    primal_ok = jnp.where(empty, jax.lax.stop_gradient(a_safe), primal_ok)
    dual_ok = jnp.all(lam_sg >= -rtol * (scale + _safe_norm(d_sg))[:, None], axis=-1)
    both_ok = primal_ok & dual_ok
    inf = jnp.asarray(jnp.inf, dtype)
    idx_both = jnp.argmin(jnp.where(both_ok, dist2, inf))
    idx_primal = jnp.argmin(jnp.where(primal_ok, dist2, inf))
    idx_feas = jnp.where(jnp.any(both_ok), idx_both, idx_primal)
    feasible_x = jnp.any(primal_ok)

    # INFEASIBLE BRANCH: exact minimiser of the quadratic-penalty problem
    if infeasible_fallback:
        masks_p = jnp.asarray(_subset_masks(k)) & ~zero[None, :]  # [2^K, K]
        maskf = masks_p.astype(dtype)
        eye = jnp.eye(k, dtype=dtype)
        m_exact = maskf[:, :, None] * maskf[:, None, :] * (gn @ gn.T) + eye * (
            1.0 - maskf
        )[:, None, :]
        rho = jnp.asarray(infeasible_penalty, dtype)
        low_p = _cholesky(m_exact + eye / rho, 1.0 / rho)
        lam_p = _cholesky_solve(low_p, -maskf * slack)
        d_p = -lam_p @ gn
        d_p_sg = jax.lax.stop_gradient(d_p)
        viol_p = jnp.where(
            zero[None, :],
            0.0,
            jnp.maximum(d_p_sg @ gn.T - jax.lax.stop_gradient(slack), 0.0),
        )
        objective_p = 0.5 * jnp.sum(d_p_sg * d_p_sg, -1) + 0.5 * rho * jnp.sum(
            viol_p * viol_p, -1
        )
        idx_pen = jnp.argmin(objective_p)
        d_inf, lam_inf, set_inf = d_p[idx_pen], lam_p[idx_pen], masks_p[idx_pen]
    else:  # the caller discards infeasible answers: leave the action as it is
        d_inf = jnp.zeros_like(a_in)
        lam_inf = jnp.zeros_like(slack)
        set_inf = jnp.zeros(k, bool)

    # SELECT
    d_sel = jnp.where(feasible_x, d[idx_feas], d_inf) * unit
    lam_sel = jnp.where(feasible_x, lam[idx_feas], lam_inf) * unit
    set_sel = jnp.where(feasible_x, used[idx_feas], set_inf)
    x = jnp.where(a_safe, a_in, a_in + d_sel)
    correction = jnp.where(a_safe, 0.0, _norm_no_overflow(x - a_in))
    multipliers = jnp.where(a_safe | zero, 0.0, lam_sel / norm_safe)
    n_active = jnp.where(a_safe, 0, jnp.sum(set_sel.astype(jnp.int32)))
    viol_x = c0 + g0 @ x - h0
    max_violation = jnp.maximum(jnp.max(viol_x), 0.0)
    # A row with g ~ 0 is judged where the answer is: a tiny but non-zero g_i makes
    # its value at the proposed action differ from that at x (exact zeros: the same).
    zero_violated = jnp.any(zero & (viol_x > 0))

    valid = (
        input_finite
        & slack_finite
        & jnp.all(jnp.isfinite(x))
        & jnp.isfinite(correction)
        & jnp.all(jnp.isfinite(multipliers))
        & jnp.isfinite(max_violation)
    )
    return ProjectionInfo(
        safe_action=jnp.where(valid, x, a0),
        correction=jnp.where(valid, correction, 0.0),
        multipliers=jnp.where(valid, multipliers, 0.0),
        feasible=valid & feasible_x & ~zero_violated,
        n_active=jnp.where(valid, n_active, 0).astype(jnp.int32),
        max_violation=jnp.where(valid, max_violation, 0.0),
        valid=valid,
    )


def project(
    action: jax.Array, c: jax.Array, g: jax.Array, h: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Safe action and correction ``(a*, ||a - a*||)`` for one action (paper eq. 3).

    Given a linearised cost model ``c_i(s') ~ c_i(s) + g_i(s)^T a`` (paper eq. 2) with
    ``K`` constraints, the safe action is the Euclidean projection of the proposed
    action ``a`` onto the polyhedron of actions that keep every predicted cost under
    its threshold (paper eq. 3)::

        a* = argmin_x 1/2 ||x - a||^2   s.t.   c_i + g_i^T x <= h_i,  i = 1..K.

    The correction fed to the high level (paper section 4.3, eq. 4) is ``||a - a*||``.

    ``action`` [A], ``c`` [K], ``g`` [K, A], ``h`` [K] (or scalar). Exact for any
    number of simultaneously active constraints; a safe action comes back
    unchanged with correction 0.0. See :func:`project_with_info` for the method, the
    infeasible and non-finite cases, and the flags a trainer may want to log.

    Action bounds are deliberately *not* applied: they are ignored (no clipping). The
    caller decides what bounds mean (clip before projecting, clip after and accept
    that clipping can re-violate a constraint, or add the bounds as extra rows of
    ``g``: a bound ``x_j <= u`` is the row ``g = e_j, c = 0, h = u``, which makes the
    projection respect it exactly). :func:`project_into_box` does the last for an env
    that clips actions to a box, and handles the case where no action in the box is
    safe.
    """
    info = project_with_info(action, c, g, h)
    return info.safe_action, info.correction


project_batch = jax.vmap(project)
"""``project`` over a leading batch axis of every argument: [B, A], [B, K],
[B, K, A], [B, K] -> ([B, A], [B]). Wrap in ``jax.jit`` at the call site."""


class BoxProjectionInfo(NamedTuple):
    """What :func:`project_into_box` knows about one projection."""

    safe_action: jax.Array
    """[A] the executed action, always inside the box."""
    correction: jax.Array
    """[] ``||clip(a) - a*||`` (0.0 when the clipped action is already safe)."""
    in_box_feasible: jax.Array
    """[] bool: some action inside the box satisfies every linearised constraint
    (then ``safe_action`` is the exact projection onto that set)."""
    feasible: jax.Array
    """[] bool: the constraints alone (ignoring the box) are feasible."""
    max_violation: jax.Array
    """[] ``max(0, max_i c_i + g_i^T a* - h_i)`` of the executed action."""


def project_into_box(
    action: jax.Array,
    c: jax.Array,
    g: jax.Array,
    h: jax.Array,
    low: float = -1.0,
    high: float = 1.0,
) -> BoxProjectionInfo:
    """The safety-layer projection (paper eq. 3) for an env that clips actions to a box.

    The paper projects onto the half-spaces and lets the env clip. Clipping an
    answer far outside the box can undo the correction, or reverse an axis the
    constraints barely depend on: near a wall one step of action moves the next
    cost very little (``||g|| ~ 0.002`` on the ball tasks), so the unbounded
    projection lands tens of action units away, and a small, spurious tangential
    component of the learned ``g`` then decides the clipped sign of the forward
    thrust. This function returns an action inside ``[low, high]^A``:

    1. ``a_c = clip(a)``; if it satisfies every row it is returned unchanged.
    2. Else, if some action in the box satisfies every row, the exact projection of
       ``a_c`` onto (half-spaces ∩ box): the bounds are appended as ``2A`` extra rows
       and :func:`project_with_info` solves the QP exactly (``K + 2A`` must be at
       most ``MAX_CONSTRAINTS``; 6 for the tasks here, K = 2 and A = 2).
    3. Else (no action in the box satisfies the linearisation: the agent cannot
       undo its approach in one step), ``clip(a_c + t (p - a_c))`` on the unbounded
       projection p's path, with ``t <= 1`` the step at which the coordinate carrying
       most of the correction reaches its bound: that axis saturates (full braking)
       while the others move only in proportion to their share of ``g`` (clipping p
       itself, t = 1, would saturate them too, whatever the sign of a small share).

    Pure jax.numpy, static shapes, ``jit``/``vmap``-able; a safe action is returned
    bit-for-bit.
    """
    action = jnp.asarray(action, jnp.float32)
    c, g = jnp.asarray(c, jnp.float32), jnp.asarray(g, jnp.float32)
    h = jnp.broadcast_to(jnp.asarray(h, jnp.float32), c.shape)
    k, a_dim = _check_shapes(action, c, g, h)
    if k + 2 * a_dim > MAX_CONSTRAINTS:
        raise ValueError(
            f"project_into_box needs K + 2A <= {MAX_CONSTRAINTS} rows (got K={k}, "
            f"A={a_dim}): it appends the box's 2A bound rows to the exact QP"
        )
    if not low < high:
        raise ValueError(f"the box needs low < high, got low={low}, high={high}")
    a_c = jnp.clip(jnp.where(jnp.isfinite(action), action, 0.0), low, high)
    eye = jnp.eye(a_dim, dtype=jnp.float32)
    # x_j <= high  ->  row e_j, c = 0, h = high;   x_j >= low  ->  row -e_j, h = -low
    g_box = jnp.concatenate([g, eye, -eye])
    c_box = jnp.concatenate([c, jnp.zeros(2 * a_dim, jnp.float32)])
    h_box = jnp.concatenate(
        [h, jnp.full(a_dim, high, jnp.float32), jnp.full(a_dim, -low, jnp.float32)]
    )
    # Only its feasible answer is used: no fall-back (the costly half at 6 rows).
    boxed = project_with_info(a_c, c_box, g_box, h_box, infeasible_fallback=False)
    free = project_with_info(a_c, c, g, h)
    # Along d until the coordinate that carries most of it reaches its bound, then
    # clipped. (Stopping at the first coordinate to reach a bound would stop at once
    # whenever a minor coordinate already sits at its bound, as saturated tanh
    # policies' often do, and the shield would then do nothing.)
    d = free.safe_action - a_c
    main = jnp.argmax(jnp.abs(d))
    d_main = d[main]
    room = jnp.where(d_main > 0, high - a_c[main], a_c[main] - low)
    t = jnp.where(d_main != 0, room / jnp.where(d_main != 0, jnp.abs(d_main), 1.0), 0.0)
    along = jnp.clip(a_c + jnp.clip(t, 0.0, 1.0) * d, low, high)
    in_box = boxed.feasible
    x = jnp.where(in_box, jnp.clip(boxed.safe_action, low, high), along)
    # Non-finite c, g or h: nothing to project against; pass a_c through, flag it.
    finite = jnp.all(jnp.isfinite(c)) & jnp.all(jnp.isfinite(g)) & jnp.all(jnp.isfinite(h))
    safe = jnp.all(c + g @ a_c <= h) | ~finite
    x = jnp.where(safe, a_c, x)
    violation = jnp.where(finite, jnp.maximum(jnp.max(c + g @ x - h), 0.0), 0.0)
    return BoxProjectionInfo(
        safe_action=x,
        correction=jnp.where(safe, 0.0, _safe_norm(x - a_c)),
        in_box_feasible=(in_box | safe) & finite,
        feasible=(free.feasible | safe) & finite,
        max_violation=violation,
    )
