"""Everything a user runs: `python -m experiments.<script>`.

Importing the package changes nothing: each script sets up JAX (the compilation cache, one
device per core) where it starts, with `experiments.runtime.setup()`.
"""
