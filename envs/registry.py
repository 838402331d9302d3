"""Envs by name with overrides (the MuJoCo Playground habit) and their tiny CPU configs."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from envs import curriculum, depth, elevation, terrain
from envs.lite3 import CommandConfig, EnvConfig, Lite3Env


def _tiny_lite3() -> EnvConfig:
    """CPU tests: the tiny terrain and camera, 1.5 s forward + 1.5 s backward episodes."""
    return EnvConfig(
        terrain=terrain.tiny_config(),
        camera=depth.tiny_config(),
        map=elevation.tiny_config(),
        curriculum=curriculum.tiny_config(),
        command=CommandConfig(t_forward=1.5, t_backward=1.5),
    )


_ENVS: dict[str, tuple[type[Lite3Env], Callable[[], EnvConfig], Callable[[], EnvConfig]]] = {
    "lite3_fwdbwd": (Lite3Env, EnvConfig, _tiny_lite3),
}


def names() -> tuple[str, ...]:
    """Registered env names."""
    return tuple(_ENVS)


def _lookup(name: str) -> tuple[type[Lite3Env], Callable[[], EnvConfig], Callable[[], EnvConfig]]:
    if name not in _ENVS:
        raise ValueError(f"unknown env name {name!r}; registered: {names()}")
    return _ENVS[name]


def default_config(name: str = "lite3_fwdbwd") -> EnvConfig:
    """The paper-preset config of env `name`."""
    return _lookup(name)[1]()


def tiny_config(name: str = "lite3_fwdbwd") -> EnvConfig:
    """The tiny (CPU, tests) config of env `name`."""
    return _lookup(name)[2]()


def apply_overrides(cfg: Any, overrides: dict[str, Any]) -> Any:
    """`cfg` with fields replaced: keys are field names or dotted paths ("command.t_forward");
    a dict value for a nested config field overrides inside it. Unknown fields raise ValueError."""
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        elif isinstance(value, dict):
            nested.setdefault(head, {}).update(value)
        else:
            flat[key] = value
    fields = {f.name for f in dataclasses.fields(cfg)}
    for key in list(flat) + list(nested):
        if key not in fields:
            raise ValueError(f"{type(cfg).__name__} has no field {key!r}; fields: {sorted(fields)}")
    for key, sub in nested.items():
        flat[key] = apply_overrides(getattr(cfg, key), sub)
    return dataclasses.replace(cfg, **flat)


def make(name: str = "lite3_fwdbwd", config: EnvConfig | None = None, **overrides: Any) -> Lite3Env:
    """Build env `name` from `config` (default: its paper preset) with `overrides` applied.

    Overrides: `make("lite3_fwdbwd", command={"t_forward": 20.0})` or
    `make("lite3_fwdbwd", **{"control.kp": 25.0})`.
    """
    cls, default, _ = _lookup(name)
    cfg = apply_overrides(default() if config is None else config, overrides)
    return cls(cfg)
