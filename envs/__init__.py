"""Env physics and sensing: terrain, depth camera, elevation map, the Lite3 MJX env.

`make`, `tiny_config`, `default_config` and `names` are imported lazily so that `import envs`
stays light (no MuJoCo or MJX import until an env is asked for).
"""

from __future__ import annotations

from typing import Any

__all__ = ["default_config", "make", "names", "tiny_config"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from envs import registry

        return getattr(registry, name)
    raise AttributeError(f"module 'envs' has no attribute {name!r}")
