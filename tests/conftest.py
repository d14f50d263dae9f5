"""Shared set-up: the persistent compilation cache (the same folder as every experiment script,
see experiments/__init__.py), so programs compiled once are loaded in later sessions."""

import os

# The probe envs (known values) are valid env= values in the tests and their subprocesses.
os.environ["SHRL_TEST_ENVS"] = "1"

TEST_XLA_FLAGS = "--xla_backend_optimization_level=0"
"""The tests' programs run for seconds but compile for tens of seconds: without LLVM's
optimisations a fresh clone's suite compiles about 30% faster and runs no slower overall.
What the programs compute is the same; user runs keep the full optimisation. Set here, so
the tests' subprocesses inherit it (their helpers keep it: `subprocess_xla_flags`)."""
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()


def subprocess_xla_flags(devices: int = 1) -> str:
    """XLA_FLAGS for a test's subprocess: the tests' own, and `devices` CPU devices."""
    if devices > 1:
        return f"{TEST_XLA_FLAGS} --xla_force_host_platform_device_count={devices}"
    return TEST_XLA_FLAGS

import experiments  # noqa: F401  isort: skip  sets up JAX (cache, devices) before it starts

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
