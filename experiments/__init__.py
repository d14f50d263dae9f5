"""Everything a user runs: `python -m experiments.<script>`.

Importing this package turns on JAX's persistent compilation cache for every script and the
processes they start (compiling an MJX rollout takes tens of seconds here; a cached program
loads in about a second). The folder: $JAX_COMPILATION_CACHE_DIR if set, else `.jax_cache` at
the top of a source checkout (where the Makefile and the tests put it too), else
~/.cache/shrl_jax/xla.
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
