"""Shared set-up: the persistent compilation cache (the same folder as every experiment script,
see experiments/__init__.py), so programs compiled once are loaded in later sessions."""

import os

# The probe envs (known values) are valid env= values in the tests and their subprocesses.
os.environ["SHRL_TEST_ENVS"] = "1"

import experiments  # noqa: F401  isort: skip  sets up JAX (cache, devices) before it starts

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
