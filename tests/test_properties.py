"""Property-based tests (hypothesis) of the safety projection and the key=value CLI.

1. ``shrl_jax.safety.projection`` on degenerate QPs (parallel, repeated, opposite and
   dependent rows, zero and tiny gradients, row scales 2^-48 to 2^48, actions 2^-20 to
   2^20, costs up to 2^32 times the actions, infeasible combinations, actions at and
   outside the box) against scipy references in float64: SLSQP for the QP, BFGS for
   the documented infeasible fall-back, HiGHS (linprog) for feasibility.
2. ``experiments.run.parse`` and ``experiments.cli.parse_overrides`` on arbitrary words:
   a config or a one-line ``error:`` exit, never another exception; then
   ``registry.validate`` passes or raises a one-line ValueError.

Every test runs under the profile below: derandomized (the same examples each run) and
without an example database, so CI is reproducible.
"""

from __future__ import annotations

import contextlib
import io

import jax
import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from envs_mjx import PRESET_NAMES
from experiments.cli import INT_LIMIT, parse_overrides
from experiments.run import SIGNED_KEYS, parse
from shrl_jax import configs
from shrl_jax.registry import ALGOS, RunConfig, env_names, validate
from shrl_jax.safety.projection import (
    DEFAULT_INFEASIBLE_PENALTY,
    DEFAULT_ZERO_TOL,
    project_into_box,
    project_with_info,
)
from tests.test_safety_layer import _penalty_reference, _slsqp

settings.register_profile(
    "shrl-deterministic",
    derandomize=True,  # examples from a fixed seed: CI sees the same ones every run
    database=None,  # no .hypothesis/ folder in the repository
    deadline=None,  # first calls compile (seconds); timing is not the property
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
DETERMINISTIC = settings.get_profile("shrl-deterministic")
"""The parent of every test's settings here (not loaded globally: other files keep
hypothesis's defaults)."""


# =============================================================== the projection
F32 = np.float32
SHAPE = (4, 3)
"""(K, A) of the free projection: one shape, compiled once (values are drawn, not
shapes); 4 rows in 3-D hold every degeneracy drawn, dependent sets of 3 included."""
_PROJ = jax.jit(project_with_info)
_BOX = jax.jit(project_into_box)

TOL_X = 1e-4
"""Allowed ||x - x_ref|| and violation, relative to the instance's scale S (_reduce).
float32 rounds the data and each step at eps ~ 1.2e-7 of S, and the projection accepts
a candidate within 256 eps (3e-5) of a wall; over 2,300 random draws of the strategy
below the largest error was 1e-5 of S (median 2e-8): 1e-4 leaves a factor 10."""
TOL_FEAS = 1e-4
"""Infeasibility is certain only beyond this margin of the best achievable scaled
violation s* (linprog): costs 2^32 times the actions, or an action put on a wall by
rounding, leave some gaps below float32's resolution of S, where either answer is
right."""
TOL_PEN = 1e-2
"""The infeasible fall-back against BFGS on its penalty objective: the penalised solve
rounds at about eps * rho = 1.2e-3 of S (as in test_safety_layer)."""

_KINDS = ("fresh", "fresh", "copy", "scaled", "negated", "combo", "zero")
"""How a row is made from earlier ones: copies, 2^p-scaled and negated copies are
exactly parallel in float32 (powers of two), combo is a sum of two earlier rows
(dependent, not parallel), zero is an action-independent row."""


@st.composite
def degenerate_qps(draw, k: int, a_dim: int, action_scales=(0, 0, -20, 20)):
    """(action, c, g, h) float32, exact on a grid of small integers times powers of two,
    so the float64 reference sees exactly the intended degeneracy.

    Row scales (2^-24 to 2^24, compounding over copies), the action scale 2^t and the
    cost scale 2^e (costs up to 2^32 times the actions) are all drawn; each row's new
    offsets follow its own scale, so every wall lies at a distance of order 2^(t+e).
    (Walls at wildly different distances would make one float32 tolerance, relative to
    the largest, meaningless for the near ones.)"""
    t = draw(st.sampled_from(action_scales))  # action space scaled by 2^t
    e = draw(st.sampled_from([0, 0, -8, 8, 32]))  # costs scaled by 2^e against it
    ints = st.integers(-3, 3)
    g, c, h = np.zeros((k, a_dim)), np.zeros(k), np.zeros(k)
    row_scale = np.ones(k)  # power of two from an integer row to g_i
    for i in range(k):
        kind = draw(st.sampled_from(_KINDS if i else ("fresh", "fresh", "zero")))
        j, m = (draw(st.integers(0, i - 1)) for _ in range(2)) if i else (0, 0)
        same_wall = False
        if kind == "fresh":
            g[i] = [draw(ints) for _ in range(a_dim)]
        elif kind == "combo":
            g[i] = g[j] + g[m]
            row_scale[i] = max(row_scale[j], row_scale[m])
        elif kind in ("copy", "scaled", "negated"):
            f = 1.0 if kind == "copy" else 2.0 ** draw(st.integers(-3, 3))
            f = -f if kind == "negated" else f
            g[i] = f * g[j]
            row_scale[i] = abs(f) * row_scale[j]
            same_wall = draw(st.booleans())  # negated: the other side of the wall
            c[i], h[i] = f * c[j], f * h[j]
        r = 2.0 ** draw(st.sampled_from([0, 0, -24, -12, 12, 24]))  # whole-row scale
        r = r if 2.0**-48 <= r * row_scale[i] <= 2.0**48 else 1.0  # costs stay finite
        row_scale[i] *= r
        g[i], c[i], h[i] = r * g[i], r * c[i], r * h[i]
        if not same_wall:
            unit = 2.0 ** (t + e) * row_scale[i]
            c[i] = draw(st.integers(-6, 6)) / 2 * unit
            h[i] = draw(st.integers(-6, 6)) / 2 * unit
    action = np.array([draw(st.integers(-6, 6)) / 2 for _ in range(a_dim)]) * 2.0**t
    if draw(st.booleans()):  # the action exactly on row 0's wall (up to rounding)
        h[0] = c[0] + g[0] @ action
    return tuple(v.astype(F32) for v in (action, c, g, h))


def _reduce(a, c, g, h):
    """The instance in float64 as unit rows in scaled displacement units,
    y = (x - a) / S, rows n_i . y <= sigma_i; rows with ||g_i|| <= zero_tol are left
    out (constants in x).
    S = ||a|| + the largest (|c_i| + |h_i|) / ||g_i||: the size of the numbers float32
    rounds in c + g.a - h and in a*, so the size of its rounding errors (in x units).
    Returns (n, sigma, S)."""
    a, c, g, h = (np.asarray(v, np.float64) for v in (a, c, g, h))
    norm = np.linalg.norm(g, axis=-1)
    live = norm > DEFAULT_ZERO_TOL
    n = g[live] / norm[live, None]
    beta = (h[live] - c[live]) / norm[live]  # n . x <= beta
    offsets = (np.abs(c[live]) + np.abs(h[live])) / norm[live]
    scale = np.linalg.norm(a) + (offsets.max() if offsets.size else 0.0)
    scale = max(scale, 1e-30)
    return n, (beta - n @ a) / scale, scale


def _best_violation(n, sigma, box=None):
    """s* = min over y of max_i (n_i . y - sigma_i), floored at -1 (feasible iff <= 0);
    box = (lo, hi) bounds on y per coordinate."""
    if n.shape[0] == 0:
        return -1.0
    a_dim = n.shape[1]
    bounds = [(None, None)] * a_dim if box is None else list(zip(*box))
    res = linprog(
        np.r_[np.zeros(a_dim), 1.0],
        A_ub=np.c_[n, -np.ones(len(n))],
        b_ub=sigma,
        bounds=bounds + [(-1.0, None)],
        method="highs",
    )
    assert res.status == 0, res.message
    return float(res.fun)


def _check_projection(a, c, g, h):
    """The properties of one instance: finite (and valid while the answer fits float32);
    a - a* = sum_i lambda_i g_i; a clearly safe action returned bit for bit; where
    feasible, the QP's solution (SLSQP); where not, feasible=False and the documented
    fall-back (penalty minimiser, BFGS); a violated zero row flags infeasible while
    the other rows are still projected onto."""
    out = jax.tree.map(np.asarray, _PROJ(a, c, g, h))
    assert all(np.isfinite(leaf).all() for leaf in out)
    n, sigma, scale = _reduce(a, c, g, h)
    if scale * (1.0 + np.abs(sigma).max(initial=0.0)) > 1e36:
        return  # the answer may not fit float32: valid=False (pass-through) is right
    assert out.valid
    x = out.safe_action.astype(np.float64)
    y = (x - a) / scale
    a64, c64, g64, h64 = (v.astype(np.float64) for v in (a, c, g, h))
    stationarity = a64 - x - out.multipliers.astype(np.float64) @ g64
    # (the fall-back's multipliers carry its eps * rho rounding)
    assert np.linalg.norm(stationarity) <= (TOL_X if out.feasible else TOL_PEN) * scale
    if sigma.size and sigma.min() >= TOL_FEAS:  # clearly safe: returned bit for bit
        assert np.array_equal(out.safe_action, a) and out.correction == 0.0
        assert out.n_active == 0
    s_star = _best_violation(n, sigma)
    if s_star > TOL_FEAS:
        assert not out.feasible
        ref = _penalty_reference(
            np.zeros(len(a)), np.zeros(len(n)), n, sigma, DEFAULT_INFEASIBLE_PENALTY
        )
        assert np.linalg.norm(y - ref) <= TOL_PEN, (y, ref)
        return
    ref = _qp_reference(n, sigma, s_star)
    if ref is not None:  # the projection onto the rows with g !~ 0, whatever the rest
        assert np.linalg.norm(y - ref) <= TOL_X, (y, ref)
        assert (n @ y - sigma <= TOL_X).all()
        np.testing.assert_allclose(
            out.correction, np.linalg.norm(ref) * scale, rtol=TOL_X, atol=TOL_X * scale
        )
        assert (out.multipliers * np.linalg.norm(g64, axis=-1) >= -TOL_X * scale).all()
        # rows with g ~ 0 are constants judged at the answer (project_with_info); one
        # within float32's rounding of its wall may go either way
        zero = np.linalg.norm(g64, axis=-1) <= DEFAULT_ZERO_TOL
        value = (c64 + g64 @ x - h64)[zero]
        size = np.abs(c64) + np.abs(h64) + _norms(g64) * _norms(x)
        rounding = TOL_FEAS * size[zero]
        if not (np.abs(value) < rounding).any():
            assert out.feasible == (not (value > 0).any())
    elif out.feasible:  # within float32's resolution of feasible: near-feasible
        assert (n @ y - sigma <= TOL_X).all()


def _qp_reference(n, sigma, s_star):
    """SLSQP's projection of 0 onto {n y <= sigma} where the LP found it feasible
    (s* <= 0), else None; also None where SLSQP fails on an s* within the LP's own
    tolerance of 0 (infeasible by less than float32 resolves: either answer is fine)."""
    if s_star > 0.0:
        return None
    try:
        return _slsqp(np.zeros(n.shape[1]), np.zeros(len(n)), n, sigma)
    except AssertionError:
        if s_star < -1e-7:
            raise
        return None


def _norms(v):
    return np.linalg.norm(v, axis=-1)


@settings(DETERMINISTIC, max_examples=200)
@given(qp=degenerate_qps(*SHAPE))
def test_projection_on_degenerate_qps_matches_reference(qp):
    _check_projection(*qp)


def test_projection_far_wall_found_by_hypothesis():
    """x2 <= -2^75 (a 2^-24 gradient, a 2^51 cost gap): every candidate's squared
    distance overflowed to inf and the unmoved action came back, valid and feasible."""
    g = np.zeros((4, 3), F32)
    g[:, 2] = 2.0**-24
    h = np.array([0.0, 0.0, -(2.0**51), 0.0], F32)
    _check_projection(np.zeros(3, F32), np.zeros(4, F32), g, h)


def test_projection_tiny_row_judged_at_the_answer_found_by_hypothesis():
    """A 2^-48 row (below zero_tol, so constant) violated by 2^-49 at the action but
    satisfied at the answer (0, 0, 0), which every row admits: feasible must hold."""
    g = np.zeros((4, 3), F32)
    g[[0, 3], 2], g[1, 2] = 2.0**-24, 2.0**-48
    a, zeros = np.array([0.0, 0.0, 0.5], F32), np.zeros(4, F32)
    _check_projection(a, zeros, g, zeros)


@settings(DETERMINISTIC, max_examples=120)
@given(qp=degenerate_qps(2, 2, action_scales=(0,)))
def test_box_projection_on_degenerate_qps(qp):
    """project_into_box ([-1, 1]^2, actions on the grid of halves in [-3, 3], so at and
    outside the box): always finite and inside the box; a clearly safe clipped action
    is returned bit for bit; where some action in the box is safe, in_box_feasible and
    the box-bounded QP's solution (SLSQP); where none is, in_box_feasible=False."""
    a, c, g, h = qp
    out = jax.tree.map(np.asarray, _BOX(a, c, g, h))
    assert all(np.isfinite(leaf).all() for leaf in out)
    x = out.safe_action.astype(np.float64)
    assert (np.abs(x) <= 1.0).all()
    a_c = np.clip(a, -1.0, 1.0)
    n, sigma, scale = _reduce(a_c, c, g, h)
    if sigma.size and sigma.min() >= TOL_FEAS:
        assert np.array_equal(out.safe_action, a_c) and out.correction == 0.0
    c64, g64, h64 = (v.astype(np.float64) for v in (c, g, h))
    zero = _norms(g64) <= DEFAULT_ZERO_TOL
    if (g64[zero] != 0).any():
        return  # tiny rows count as constants judged where each inner answer lies
    zero_violated = bool((c64 > h64)[zero].any())  # (the free projection's test)
    box_y = ((-1.0 - a_c) / scale, (1.0 - a_c) / scale)
    s_box = _best_violation(n, sigma, box_y)
    if s_box > TOL_FEAS or zero_violated:
        assert not out.in_box_feasible
    elif s_box <= 0.0:
        assert out.in_box_feasible
        beta = sigma * scale + n @ a_c  # n . x <= beta, unit rows
        ref = _slsqp(a_c, np.zeros(len(n)), n, beta, box=1.0)
        assert np.linalg.norm(x - ref) <= TOL_X * scale, (x, ref)
    if out.in_box_feasible:
        assert (n @ (x - a_c) / scale - sigma <= TOL_X).all()
    s_free = _best_violation(n, sigma)
    if s_free > TOL_FEAS or zero_violated:
        assert not out.feasible
    elif s_free <= 0.0:
        assert out.feasible


# ====================================================================== the CLI

_VALUES, _DOCS = configs.flatten(RunConfig())
_KEYS = sorted(_VALUES)
_CHOICES = {"env": env_names(), "algo": ALGOS, "preset": PRESET_NAMES}

_SPECIAL_VALUES = [
    "", " ", "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e3", "1e400", "-1e400",
    "1e-400", "-1", "-0", "0", "1", "-1.5", "0x10", "1_000", "9" * 400, "9" * 5000,
    "1,2", ",", ",,", "1,,2", "-1,2", " 1 , 2 ", "1,\n2", "-1\n,2", "1e3,2",
    "9" * 30 + ",1", "true", "False", "yes", "١٢", "²", "٣.٥", "1\x00", "é", "\n",
    "a\nb", "ball_run", "td3", "safe_hiro", "original", "\u2028",
]
values = st.one_of(
    st.sampled_from(_SPECIAL_VALUES),
    st.sampled_from(_SPECIAL_VALUES),
    st.text(max_size=12),
    st.integers(min_value=-(10**30), max_value=10**30).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.lists(st.integers(-(10**20), 10**20), max_size=3).map(
        lambda xs: ",".join(map(str, xs))
    ),
)
real_pairs = st.builds(lambda k, v: f"{k}={v}", st.sampled_from(_KEYS), values)
junk_pairs = st.builds(
    lambda k, v: f"{k}={v}",
    st.one_of(st.sampled_from(_KEYS).map(lambda k: k + "x"), st.text(max_size=10)),
    values,
)
words = st.one_of(
    real_pairs,
    real_pairs,
    real_pairs,
    junk_pairs,
    st.text(max_size=12),
    st.sampled_from(["help", "=", "==", "a=b=c", "seed=", "=1"]),
)
argvs = st.lists(words, max_size=4)


def _one_line_error(exc: SystemExit) -> None:
    """A SystemExit is a help exit (code 0) or a single-line 'error: ...' message."""
    if exc.code in (0, None):
        return
    msg = exc.code
    assert isinstance(msg, str), repr(msg)
    assert msg.startswith("error:"), msg
    assert len(msg.splitlines()) == 1 and "\n" not in msg and "\r" not in msg, msg


def _check_valid(flat: dict, given: set[str]) -> None:
    """Every parsed value has its default's type, respects the sign rule and choices,
    an int fits int64 and a float is finite."""
    for key, value in flat.items():
        default = _VALUES[key]
        assert type(value) is type(default), (key, value)
        if isinstance(value, tuple):
            assert all(type(v) is int and 0 <= v <= INT_LIMIT for v in value), key
        if type(value) is int:  # it must fit an int64 array (seeds, sizes, steps)
            assert abs(value) <= INT_LIMIT, (key, value)
        if isinstance(value, float):
            assert np.isfinite(value), (key, value)
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
        if numeric and key in given:
            assert value >= 0 or key in SIGNED_KEYS or default < 0, (key, value)
        if key in _CHOICES and key in given:
            assert value in _CHOICES[key], (key, value)


@settings(DETERMINISTIC, max_examples=200)
@given(argvs)
# found by this test: nan and 1e400 (inf) were accepted and pass every range check; a
# negative tuple's error echoed its raw text, newline included; ints past int64
@example(["checkpoint_s=nan"])
@example(["safety.threshold=-1e400"])
@example(["td3.hidden=-1\n,2"])
@example(["seed=" + "9" * 30])
@example(["steps=" + "9" * 5000])
def test_parse_overrides_gives_config_or_one_line_error(argv):
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            cfg = parse_overrides(argv, _VALUES, _DOCS, _CHOICES, signed=SIGNED_KEYS)
    except SystemExit as e:
        _one_line_error(e)
        return
    _check_valid(cfg, {a.partition("=")[0] for a in argv})


@settings(DETERMINISTIC, max_examples=200)
@given(argvs)
def test_run_parse_and_validate_give_config_or_one_line_error(argv):
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            cfg, given_keys, _ = parse(argv)
    except SystemExit as e:
        _one_line_error(e)
        return
    flat, _ = configs.flatten(cfg)
    _check_valid(flat, given_keys)
    try:
        validate(cfg)
    except ValueError as e:
        assert len(str(e).splitlines()) == 1, str(e)
