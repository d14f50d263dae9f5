"""Everything a user runs: `python -m experiments.<script>`.

Importing this package sets up JAX for every script and the processes they start:
- the persistent compilation cache (compiling an MJX rollout takes tens of seconds here; a
  cached program loads in about a second): $JAX_COMPILATION_CACHE_DIR if set, else
  `.jax_cache` at the top of a source checkout (where the Makefile and the tests put it too),
  else ~/.cache/shrl_jax/xla;
- one XLA CPU device per usable core, so a run's seeds are spread over every core
  (`use_every_core`; a device count the user set wins).
Only jax is imported here, not the envs: a supervisor or a peer's worker that runs no JAX
program pays no more. Whatever steps the envs imports envs_mjx or shrl_jax, which set up
linear algebra that cannot wedge XLA's CPU thread pool (`envs_mjx._runtime`).
"""

import os

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CHECKOUT_CACHE = os.path.join(_ROOT, ".jax_cache")
_USER_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "shrl_jax", "xla")
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    _CHECKOUT_CACHE if os.path.exists(os.path.join(_ROOT, "pyproject.toml")) else _USER_CACHE,
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")



def use_every_core() -> int:
    """One XLA CPU device per core this process may use, unless the user chose a count.

    XLA runs one program per device, so a run whose seeds are sharded over the devices
    (shrl_jax.sharding) keeps every core busy; on one device a batched MJX program keeps
    about 1.2 cores busy. Must run before JAX starts its backend; a count set by
    `--xla_force_host_platform_device_count` in XLA_FLAGS, by JAX_NUM_CPU_DEVICES or by
    `jax.config` wins. Returns the device count it set (0: it left the count alone).
    """
    try:
        import jax
    except ImportError:  # a peer's own environment (.venv-fsrl) runs no JAX program
        return 0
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


use_every_core()
