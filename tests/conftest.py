"""Shared set-up: the persistent compilation cache (the same folder as every experiment script,
experiments.runtime), so programs compiled once are loaded in later sessions."""

import os

# The probe envs (known values) are valid env= values in the tests and their subprocesses.
os.environ["SHRL_TEST_ENVS"] = "1"

TEST_XLA_FLAGS = "--xla_backend_optimization_level=0"
"""XLA_FLAGS of every test program, in this process and in the CLI runs tests start. The
tests' programs run for seconds but compile for tens: without LLVM's optimisations they
compile about 30% faster, and the suite fits its 15 minutes. The checks are about
behaviour (hand values, equal runs, files, signals) and hold at any optimisation level;
the replays held to the reference's recordings (experiments.fidelity) compile with full
optimisation whatever the flags say, as a user's run does (the parity of a chaotic Ball
Circle episode moves by a few % between the two)."""
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()


from experiments import runtime  # noqa: E402

runtime.setup()  # the cache and one device per core, as every command does where it starts


HEAVY_FIRST = ("test_run_cli.py", "test_envs.py", "test_sweep.py", "test_hiro.py",
               "test_trpo.py", "test_safety_extensions.py", "test_constrained.py",
               "test_evaluate.py", "test_shield.py", "test_safety_layer.py")
"""The files that take longest (seconds of compiling and subprocesses), scheduled first:
`make test` hands whole files to its two workers in collection order, and a long file
started last leaves the other worker idle while it runs."""


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file
