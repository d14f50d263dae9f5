"""Everything a user runs: `python -m experiments.<script>`.

Importing this package sets up JAX for every script and the processes they start:
- the persistent compilation cache (compiling an MJX rollout takes tens of seconds here; a
  cached program loads in about a second): $JAX_COMPILATION_CACHE_DIR if set, else
  `.jax_cache` at the top of a source checkout (where the Makefile and the tests put it too),
  else ~/.cache/shrl_jax/xla;
- one XLA CPU device per usable core, so a run's seeds are spread over every core
  (`envs_mjx._runtime.use_every_core`; a device count the user set wins);
- linear algebra that cannot wedge XLA's CPU thread pool (`envs_mjx._runtime`).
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

from envs_mjx import _runtime  # noqa: E402

_runtime.use_every_core()
