"""Shared set-up: the persistent compilation cache (the same folder as every experiment script,
experiments.runtime), so programs compiled once are loaded in later sessions."""

import os

# The probe envs (known values) are valid env= values in the tests and their subprocesses.
os.environ["SHRL_TEST_ENVS"] = "1"

SUBPROCESS_XLA_FLAGS = "--xla_backend_optimization_level=0"
"""XLA_FLAGS of the CLI runs some tests start. Those runs (sweeps, evaluations, several
processes) run for seconds but compile for tens: without LLVM's optimisations they compile
about 30% faster. Their checks are about files, signals, locks and runs equal to runs made
with the same flags, so the sweep's, the evaluation's and the multi-process tests set it
(test_run_cli's runs are compared row for row with in-process ones, so they do not); the
tests' own programs, which are held to hand values and to the reference's recordings,
compile as a user's do (the parity of a chaotic Ball Circle episode moves by a few %
between the two)."""


from experiments import runtime  # noqa: E402

runtime.setup()  # the cache and one device per core, as every command does where it starts
