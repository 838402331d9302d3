"""MuJoCo MJX, imported once for the whole project without its warp banner.

`mujoco.mjx` tries the optional NVIDIA Warp backend at import and, when it is not installed,
prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to stdout: noise on
every command, since this project uses only MJX's JAX backend. Every module here imports MJX
from this one (`from envs._mjx import mjx`), before Brax (whose env base imports MJX too), so
those two lines are dropped; anything else MJX prints at import passes through unchanged.
"""

from __future__ import annotations

import contextlib
import io

_WARP_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")

_captured = io.StringIO()
with contextlib.redirect_stdout(_captured):  # a no-op if MJX was imported already
    from mujoco import mjx
_rest = [ln for ln in _captured.getvalue().splitlines() if not ln.startswith(_WARP_LINES)]
if _rest:
    print("\n".join(_rest))

__all__ = ["mjx"]
