"""`mujoco.mjx`, imported without the warp noise.

MJX tries to import NVIDIA warp at import time and prints "Failed to import warp" when it is
missing (always, on a CPU machine). That line is not an error for us, so it must not reach users.
Every module of the project imports mjx from here.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
