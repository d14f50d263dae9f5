"""Everything a user runs: `python -m experiments.<script>`.

Importing this package turns on JAX's persistent compilation cache for every script and the
processes they start (compiling an MJX rollout takes tens of seconds here; a cached program
loads in about a second). Set JAX_COMPILATION_CACHE_DIR to choose the folder.
"""

import os

os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "shrl_jax", "xla")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
