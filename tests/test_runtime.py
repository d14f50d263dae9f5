"""The XLA CPU set-up of envs_mjx._runtime: LAPACK-free linear algebra that matches NumPy,
no LAPACK call left in the physics, one device per core unless the user chose a count, and
a guard that jaxlib's elementwise kernels agree with NumPy on long arrays."""

import itertools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx import _runtime
from jax._src.interpreters import mlir
from jax.extend.core import jaxprs_in_params
from jax._src.lax import linalg

N = 5000  # jax-ml/jax#39352: jaxlib 0.10.2's arctan was wrong for arrays of >= 50 elements


@pytest.mark.parametrize(
    "name, domain",
    [("arctan", (-50, 50)), ("tanh", (-8, 8)), ("exp", (-20, 20)), ("log", (1e-3, 1e3)),
     ("sqrt", (0, 1e4)), ("sin", (-10, 10)), ("cos", (-10, 10)), ("log1p", (-0.9, 10))],
)
def test_elementwise_agree_with_numpy_on_long_arrays(name, domain):
    x = np.random.default_rng(0).uniform(*domain, N).astype(np.float32)
    got = np.asarray(jax.jit(getattr(jnp, name))(x))
    want = getattr(np, name)(x.astype(np.float64))
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=2e-6)


def test_arctan2_agrees_with_numpy_on_long_arrays():
    y, x = np.random.default_rng(1).normal(size=(2, N)).astype(np.float32)
    got = np.asarray(jax.jit(jnp.arctan2)(y, x))
    np.testing.assert_allclose(got, np.arctan2(y.astype(np.float64), x), atol=2e-6)


def _spd(batch, n, seed=0):
    a = np.random.default_rng(seed).normal(size=(batch, n, n))
    return a @ np.swapaxes(a, -1, -2) + n * np.eye(n)


@pytest.mark.parametrize("n", [1, 3, 12, 40])  # 40: XLA's own expansion, above the unroll
def test_cholesky_matches_numpy(n):
    a = _spd(7, n)
    got = np.asarray(jax.jit(jax.vmap(jnp.linalg.cholesky))(jnp.asarray(a, jnp.float32)))
    np.testing.assert_allclose(got, np.linalg.cholesky(a), rtol=1e-4, atol=1e-4 * n)


def test_cholesky_of_indefinite_matrix_is_nan_as_with_lapack():
    got = jax.jit(jnp.linalg.cholesky)(jnp.array([[1.0, 2.0], [2.0, 1.0]]))
    assert np.isnan(np.asarray(got)[1, 1])


@pytest.mark.parametrize(
    "left_side, lower, transpose_a, unit_diagonal",
    list(itertools.product([True, False], repeat=4)),
)
def test_triangular_solve_every_variant_matches_scipy(left_side, lower, transpose_a,
                                                      unit_diagonal):
    rng = np.random.default_rng(2)
    a = rng.normal(size=(3, 6, 6)) + 6 * np.eye(6)
    b = rng.normal(size=(3, 6, 4) if left_side else (3, 4, 6))
    got = np.asarray(jax.jit(lambda a, b: jax.lax.linalg.triangular_solve(
        a, b, left_side=left_side, lower=lower, transpose_a=transpose_a,
        unit_diagonal=unit_diagonal))(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    for i in range(3):
        t = np.tril(a[i]) if lower else np.triu(a[i])
        if unit_diagonal:
            np.fill_diagonal(t, 1.0)
        op = t.T if transpose_a else t
        want = np.linalg.solve(op, b[i]) if left_side else np.linalg.solve(op.T, b[i].T).T
        np.testing.assert_allclose(got[i], want, rtol=1e-4, atol=1e-4)


def test_solves_and_gradients_match_numpy_without_lapack_calls():
    a, b = _spd(64, 12), np.random.default_rng(3).normal(size=(64, 12))
    a32, b32 = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    cho = jax.vmap(lambda a, b: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b))
    want = np.linalg.solve(a, b[..., None])[..., 0]
    for fn in (cho, jax.vmap(jnp.linalg.solve)):
        assert "custom_call" not in jax.jit(fn).lower(a32, b32).as_text()
        np.testing.assert_allclose(np.asarray(jax.jit(fn)(a32, b32)), want, rtol=1e-4,
                                   atol=1e-5)
    # d/db of sum(A^-1 b) = A^-T 1: the transpose rule runs the triangular solves again.
    g = jax.jit(jax.grad(lambda b: cho(a32, b).sum()))(b32)
    np.testing.assert_allclose(np.asarray(g), np.linalg.solve(np.swapaxes(a, -1, -2),
                                                              np.ones((64, 12, 1)))[..., 0],
                               rtol=1e-4, atol=1e-5)


def _primitives(jaxpr) -> set[str]:
    """Every primitive of a jaxpr, its sub-jaxprs' (scan, while, cond, pjit) included."""
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for sub in jaxprs_in_params(eqn.params):
            names |= _primitives(sub)
    return names


LAPACK_BACKED = {"cholesky", "triangular_solve", "lu", "qr", "householder_product", "eig",
                 "eigh", "svd", "schur", "hessenberg", "tridiagonal", "tridiagonal_solve"}
"""jax.lax.linalg's primitives, which jaxlib lowers to LAPACK kernels on CPU."""


def test_batched_physics_step_has_no_lapack_call():
    """MJX's Newton solver and mass matrix factor with cho_factor: none of it may reach
    jaxlib's LAPACK kernels, whose batch split over the thread pool wedges. The step's
    linear algebra is only what `_runtime` lowers without LAPACK (those lowerings are
    checked to emit no LAPACK call above), and the CPU lowerings in use are its own.
    (Lowering the whole car step to text took 70 s; its jaxpr takes seconds.)"""
    assert _runtime.use_native_linalg()
    env = envs_mjx.make("car_run", backend="mjx")
    # Traced only (shapes, no execution): an eager vmapped MJX reset dispatches op by op
    # and took minutes.
    states = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.key(0), 8))
    actions = jax.ShapeDtypeStruct((8, 2), jnp.float32)
    used = _primitives(jax.make_jaxpr(jax.vmap(env.step))(states, actions).jaxpr)
    linalg_used = used & LAPACK_BACKED
    assert "cholesky" in linalg_used and linalg_used <= {"cholesky", "triangular_solve", "lu"}
    cpu = mlir._platform_specific_lowerings["cpu"]
    assert cpu[linalg.cholesky_p].rule is _runtime._cholesky_lowering
    assert cpu[linalg.triangular_solve_p].rule is _runtime._triangular_solve_lowering
    assert cpu[linalg.lu_p].rule is _runtime._lu_lowering


def _devices(env_extra: dict, code: str = "from experiments import runtime; "
             "runtime.setup(); import jax; print(jax.device_count())") -> int:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.update(env_extra)
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env, capture_output=True, text=True, timeout=120, check=True)
    return int(out.stdout.split()[-1])


def test_one_device_per_core_unless_the_user_chose():
    assert _devices({}) == len(os.sched_getaffinity(0))
    assert _devices({"XLA_FLAGS": "--xla_force_host_platform_device_count=3"}) == 3
    assert _devices({"JAX_NUM_CPU_DEVICES": "1"}) == 1


def test_importing_the_packages_sets_nothing_up():
    """Only `runtime.setup()` chooses devices and the cache: an import leaves JAX as it is."""
    code = ("import experiments, experiments.run, envs_mjx, shrl_jax, jax; "
            "print(jax.config.jax_compilation_cache_dir is None and jax.device_count())")
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.pop("XLA_FLAGS", None)
    env.pop("JAX_NUM_CPU_DEVICES", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=120, check=True)
    assert out.stdout.split()[-1] == "1"
