"""XLA CPU set-up applied on import, so that batched programs never wedge.

jaxlib 0.10's LAPACK kernels (Cholesky, triangular solve, LU, ...) split a batch over XLA's
intra-op thread pool and block a pool thread until the pieces finish. When every pool thread
is inside such a kernel at once, nobody runs the pieces: the process hangs with all threads
idle. MJX's Newton solver and dense mass matrix factor with `cho_factor` on every step, so a
vmapped MJX step hits this on any machine with more than one core (docs/hangs.md).

`use_native_linalg()` lowers Cholesky, triangular solve and LU on CPU without LAPACK: small
matrices (the physics' n <= 32) as unrolled column loops of batched vector ops, larger ones as
XLA's own HLO expansions. Neither waits on the pool. Same results up to rounding;
`SHRL_LAPACK=1` keeps jaxlib's lowerings.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np
from jax._src.interpreters import mlir
from jax._src.lax import linalg

# Above this size the unrolled loops cost more to compile than XLA's expansion costs to run.
UNROLL_MAX_N = 32
_REAL = (np.dtype(np.float32), np.dtype(np.float64))
_applied = False


def cholesky_unrolled(a):
    """Lower Cholesky factor of [..., n, n] (reads the lower triangle), column by column."""
    n = a.shape[-1]
    cols = []
    for j in range(n):
        s = a[..., j:, j]
        if j:
            prev = jnp.stack(cols, axis=-1)  # [..., n, j]
            s = s - jnp.einsum("...ik,...k->...i", prev[..., j:, :], prev[..., j, :])
        d = jnp.sqrt(s[..., :1])
        col = jnp.concatenate([d, s[..., 1:] / d], axis=-1)
        cols.append(jnp.concatenate([jnp.zeros(a.shape[:-2] + (j,), a.dtype), col], axis=-1))
    return jnp.stack(cols, axis=-1)


def triangular_solve_unrolled(a, b, *, left_side, lower, transpose_a, conjugate_a,
                              unit_diagonal):
    """Solves op(a) x = b (left_side) or x op(a) = b by substitution, one row at a time."""
    m = jnp.conj(a) if conjugate_a else a
    if transpose_a:
        m, lower = jnp.swapaxes(m, -1, -2), not lower
    if not left_side:  # x M = b  <=>  M^T x^T = b^T
        m, lower, b = jnp.swapaxes(m, -1, -2), not lower, jnp.swapaxes(b, -1, -2)
    n = m.shape[-1]
    order = range(n) if lower else range(n - 1, -1, -1)
    rows: dict[int, jnp.ndarray] = {}
    for i in order:
        r = b[..., i, :]
        done = sorted(rows)
        if done:
            r = r - jnp.einsum("...k,...kc->...c", m[..., i, np.array(done)],
                               jnp.stack([rows[k] for k in done], axis=-2))
        rows[i] = r if unit_diagonal else r / m[..., i, i][..., None]
    x = jnp.stack([rows[i] for i in range(n)], axis=-2)
    return x if left_side else jnp.swapaxes(x, -1, -2)


def _small_real(aval) -> bool:
    return aval.shape[-1] <= UNROLL_MAX_N and np.dtype(aval.dtype) in _REAL


def _cholesky_lowering(ctx, x):
    if _small_real(ctx.avals_in[0]):
        return mlir.lower_fun(cholesky_unrolled, multiple_results=False)(ctx, x)
    return linalg._cholesky_lowering(ctx, x)


def _triangular_solve_lowering(ctx, a, b, **params):
    if _small_real(ctx.avals_in[0]):
        fun = lambda a, b: triangular_solve_unrolled(a, b, **params)  # noqa: E731
        return mlir.lower_fun(fun, multiple_results=False)(ctx, a, b)
    return linalg._triangular_solve_lowering(ctx, a, b, **params)


# jax's generic LU is a loop of row operations with triangular solves (above).
_lu_lowering = mlir.lower_fun(linalg._lu_python, multiple_results=True)


def use_native_linalg() -> bool:
    """Registers the non-LAPACK CPU lowerings (idempotent). Returns whether they are in use."""
    global _applied
    if os.environ.get("SHRL_LAPACK") == "1":
        return False
    if not _applied:
        mlir.register_lowering(linalg.cholesky_p, _cholesky_lowering, platform="cpu")
        mlir.register_lowering(
            linalg.triangular_solve_p, _triangular_solve_lowering, platform="cpu"
        )
        mlir.register_lowering(linalg.lu_p, _lu_lowering, platform="cpu")
        _applied = True
    return True


use_native_linalg()
