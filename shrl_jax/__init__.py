"""Learning: TD3, HIRO, TRPO, the safety layer and the scan-compiled trainer."""

# Linear algebra that cannot wedge XLA's CPU thread pool, for every program of the package.
from envs_mjx import _runtime  # noqa: F401
