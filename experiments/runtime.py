"""The JAX set-up of a process that runs experiments, done where a command starts.

Every `python -m experiments.<script>` calls `setup()` first thing in its `__main__` block, never
on import: the persistent compilation cache (a compiled MJX rollout takes tens of seconds
here; a cached one loads in about a second) and one XLA CPU device per usable core (a run's
seeds are sharded over the devices). A script of your own that imports `envs_mjx` or
`shrl_jax` gets the same by calling `experiments.runtime.setup()` before its first JAX call.
"""

from __future__ import annotations

import os

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cache_dir() -> str:
    """Where compiled programs are cached: $JAX_COMPILATION_CACHE_DIR if set, else
    `.jax_cache` at the top of a source checkout (where the Makefile and the tests put it
    too), else ~/.cache/shrl_jax/xla."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    if os.path.exists(os.path.join(_ROOT, "pyproject.toml")):
        return os.path.join(_ROOT, ".jax_cache")
    return os.path.join(os.path.expanduser("~"), ".cache", "shrl_jax", "xla")


def use_every_core() -> int:
    """One XLA CPU device per core this process may use, unless the user chose a count.

    XLA runs one program per device, so a run whose seeds are sharded over the devices
    (shrl_jax.sharding) keeps every core busy; on one device a batched MJX program keeps
    about 1.2 cores busy. Must run before JAX starts its backend; a count set by
    `--xla_force_host_platform_device_count` in XLA_FLAGS, by JAX_NUM_CPU_DEVICES or by
    `jax.config` wins. Returns the device count it set (0: it left the count alone).
    """
    import jax
    from jax._src import xla_bridge

    if (
        "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
        or jax.config.jax_num_cpu_devices >= 0
        or xla_bridge.backends_are_initialized()
    ):
        return 0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    count = max(1, cores or 1)
    jax.config.update("jax_num_cpu_devices", count)
    return count


def setup() -> None:
    """The compilation cache (`cache_dir()`, programs that compile for at least a second)
    and one device per core (`use_every_core`). Call it before the first JAX computation;
    later calls change nothing a running backend uses."""
    import jax

    jax.config.update("jax_compilation_cache_dir", cache_dir())
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    use_every_core()
