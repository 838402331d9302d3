"""Data parallelism: a one-axis device mesh over environments, and multi-host start-up.

Environments are split contiguously over the "envs" axis; parameters, optimiser state and
normaliser statistics are replicated; the update averages gradients with `pmean` (see ppo.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh

ENV_AXIS = "envs"


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> None:
    """Start `jax.distributed` (multi-host); arguments left None are auto-detected (SLURM, ...)."""
    jax.distributed.initialize(
        coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id
    )


def make_mesh(num_devices: int | None = None, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh named "envs" over `devices` (default: the first `num_devices` of all devices)."""
    devs = list(devices) if devices is not None else list(jax.devices())
    if num_devices is not None:
        if not 1 <= num_devices <= len(devs):
            raise ValueError(f"num_devices must be in [1, {len(devs)}], got {num_devices}")
        devs = devs[:num_devices]
    return Mesh(np.asarray(devs), (ENV_AXIS,))


def is_main_process() -> bool:
    """True on the process that logs and shows progress (process 0)."""
    return jax.process_index() == 0
