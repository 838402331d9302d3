"""Orbax checkpoints of a TrainState plus the resolved config that produced it.

Two kinds, written side by side by the trainer:
- full (`state` + `policy` + `config`): the whole TrainState, every env's MJX state included
  (about 376 MiB at the paper preset); `--resume` from it continues bit-exactly.
- compact (`compact` + `config`, about 16 MiB at the paper preset): parameters, optimiser,
  normaliser, learning rate, RNG, per-env sampling keys and curriculum lanes, iteration. The env
  state is re-initialised on the saved lanes when it is resumed, so it continues the run (not
  bit-exactly) on a fresh machine, where the full one is too large to bring along.

Saves are atomic (Orbax writes into a temporary directory and renames it once complete), so a
kill mid-save leaves the previous checkpoint as the latest complete one; `latest_step` only
sees finalised checkpoints (Orbax's own bookkeeping, not a glob over directory names).
Restoring checks the stored config against the current one before any array is read. Arrays are
restored onto this machine's devices whatever machine wrote them (a GPU checkpoint loads on a CPU).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

STATE_ITEM = "state"  # the whole TrainState (resume)
POLICY_ITEM = "policy"  # {"params", "normaliser"} alone: what evaluation/export load
CONFIG_ITEM = "config"
COMPACT_ITEM = "compact"  # the compact checkpoint (see the module docstring)
ARRAY_ITEMS = (STATE_ITEM, POLICY_ITEM, COMPACT_ITEM)
# Fields that may legitimately change between a run and its resume (length, logging, paths).
RESUMABLE_FIELDS = (
    "run.iterations",
    "run.run_dir",
    "run.resume",
    "run.checkpoint_every",
    "run.keep_checkpoints",
    "run.log_every",
    "run.progress",
    "run.distributed",
    "run.num_devices",
    "run.tensorboard",
    "run.fast_compile",
    "run.time_budget_min",
    "run.init_from",
)


class ConfigMismatchError(ValueError):
    """A checkpoint was written by a different configuration than the one restoring it."""


def open_manager(directory: str | Path, max_to_keep: int | None = 3) -> ocp.CheckpointManager:
    """An Orbax manager over `directory` (created if missing) keeping the newest `max_to_keep`."""
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    # Handlers named up front (not inferred from the first save) so that a fresh process can read
    # an item's metadata before restoring it (see `_local_target`).
    handlers: dict[str, Any] = {name: ocp.StandardCheckpointHandler() for name in ARRAY_ITEMS}
    handlers[CONFIG_ITEM] = ocp.JsonCheckpointHandler()
    return ocp.CheckpointManager(
        Path(directory).absolute(), options=options, item_handlers=handlers
    )


def save(
    manager: ocp.CheckpointManager,
    step: int,
    state: Any,
    config: Mapping[str, Any],
    policy: Any | None = None,
) -> None:
    """Start an (async, atomic) save of `state`, `config` (JSON-able dict) and `policy` as `step`.

    Returns once the arrays are copied off the device, so the caller may donate them next.
    """
    items = {
        STATE_ITEM: ocp.args.StandardSave(_fill_empty(state)),
        CONFIG_ITEM: ocp.args.JsonSave(dict(config)),
    }
    if policy is not None:
        items[POLICY_ITEM] = ocp.args.StandardSave(policy)
    manager.save(step, args=ocp.args.Composite(**items), force=True)


def save_compact(
    manager: ocp.CheckpointManager, step: int, compact: Any, config: Mapping[str, Any]
) -> None:
    """Start an (async, atomic) save of a compact checkpoint (see `compact_tree`) as `step`."""
    items = {
        COMPACT_ITEM: ocp.args.StandardSave(compact),
        CONFIG_ITEM: ocp.args.JsonSave(dict(config)),
    }
    manager.save(step, args=ocp.args.Composite(**items), force=True)


def directory_bytes(path: str | Path) -> int:
    """Total size in bytes of the files under `path`."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def _fill_empty(tree: Any) -> Any:
    """Zero-size leaves (e.g. mjx.Data.act of an actuator-free model) as 1-element placeholders:
    Orbax refuses to save empty arrays; `_restore_empty` puts the empty arrays back."""

    def _one(x: Any) -> Any:
        return np.zeros((1,), x.dtype) if hasattr(x, "shape") and math.prod(x.shape) == 0 else x

    return jax.tree.map(_one, tree)


def _restore_empty(abstract: Any, restored: Any) -> Any:
    def _one(a: Any, r: Any) -> Any:
        if math.prod(a.shape) != 0:
            return r
        sharding = getattr(a, "sharding", None)
        empty = np.zeros(a.shape, a.dtype)
        return jax.device_put(empty, sharding) if sharding is not None else jnp.asarray(empty)

    return jax.tree.map(_one, abstract, restored)


def latest_step(directory: str | Path) -> int | None:
    """The step of the newest complete checkpoint in `directory`, or None."""
    if not Path(directory).exists():
        return None
    manager = open_manager(directory, max_to_keep=None)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1} (lists kept as values)."""
    flat: dict[str, Any] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten_config(value, prefix=f"{name}."))
        else:
            flat[name] = value
    return flat


def config_differences(
    saved: Mapping[str, Any], current: Mapping[str, Any], ignore: Iterable[str] = RESUMABLE_FIELDS
) -> list[str]:
    """Dotted field names whose values differ (JSON-normalised), minus the `ignore`d ones."""
    # A JSON round trip makes tuples and lists compare equal, as they do after a save.
    a = flatten_config(json.loads(json.dumps(saved)))
    b = flatten_config(json.loads(json.dumps(current)))
    skip = set(ignore)
    return sorted(
        f"{k}: checkpoint={a.get(k, '<missing>')!r} current={b.get(k, '<missing>')!r}"
        for k in set(a) | set(b)
        if k not in skip and a.get(k, "<missing>") != b.get(k, "<missing>")
    )


def _restore_item(
    directory: str | Path, step: int | None, item: str, args: Any | None = None
) -> tuple[Any, int]:
    """One item of checkpoint `step` (default: latest complete) and that step.

    `args` None restores an array item onto this process's first device (`_local_target`).
    """
    manager = open_manager(directory, max_to_keep=None)
    try:
        step = manager.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {directory}")
        if args is None:
            args = ocp.args.StandardRestore(_local_target(manager, step, item, directory))
        restored = manager.restore(step, args=ocp.args.Composite(**{item: args}))
        return restored[item], step
    finally:
        manager.close()


def _local_target(manager: ocp.CheckpointManager, step: int, item: str, directory: Any) -> Any:
    """ShapeDtypeStructs of a stored array item on this process's first device.

    Orbax refuses a target-less restore on another topology (a GPU checkpoint read on a CPU).
    """
    metadata = manager.item_metadata(step)[item]
    if metadata is None:
        raise FileNotFoundError(f"checkpoint {directory} step {step} has no {item!r} item")
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(
        lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device), metadata.tree
    )


def has_item(directory: str | Path, step: int, item: str) -> bool:
    """Whether checkpoint `step` in `directory` holds `item` (e.g. POLICY_ITEM, COMPACT_ITEM)."""
    return (Path(directory) / str(step) / item).is_dir()


def read_config(directory: str | Path, step: int | None = None) -> tuple[dict[str, Any], int]:
    """The config stored with checkpoint `step` (default: latest complete) and that step."""
    config, step = _restore_item(directory, step, CONFIG_ITEM, ocp.args.JsonRestore())
    return dict(config), step


def check_config(directory: str | Path, current: Mapping[str, Any], step: int | None = None) -> int:
    """Raise ConfigMismatchError if checkpoint `step` (default latest) has another config; return step."""
    saved, step = read_config(directory, step)
    diffs = config_differences(saved, current)
    if diffs:
        raise ConfigMismatchError(
            f"checkpoint {directory} (step {step}) was written by another config:\n  "
            + "\n  ".join(diffs)
        )
    return step


def restore(
    directory: str | Path,
    abstract_state: Any,
    current_config: Mapping[str, Any] | None = None,
    step: int | None = None,
) -> tuple[Any, int]:
    """Restore checkpoint `step` (default latest complete) onto `abstract_state`'s shardings.

    `abstract_state` is a pytree of jax.ShapeDtypeStruct (with `.sharding`) or arrays; with
    `current_config` the stored config is checked first (ConfigMismatchError on a difference).
    """
    if current_config is not None:
        step = check_config(directory, current_config, step)
    manager = open_manager(directory, max_to_keep=None)
    try:
        step = manager.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
        restored = manager.restore(
            step,
            args=ocp.args.Composite(
                **{STATE_ITEM: ocp.args.StandardRestore(_fill_empty(abstract))}
            ),
        )
        return _restore_empty(abstract, restored[STATE_ITEM]), step
    finally:
        manager.close()


def restore_policy(directory: str | Path, step: int | None = None) -> Any:
    """{"params", "normaliser"} (nested dicts of arrays) of checkpoint `step` (default latest).

    From the "policy" item of a full checkpoint, or from the "compact" item of a compact one.
    """
    manager = open_manager(directory, max_to_keep=None)
    try:
        step = manager.latest_step() if step is None else step
    finally:
        manager.close()
    if step is None:
        raise FileNotFoundError(f"no complete checkpoint in {directory}")
    if has_item(directory, step, POLICY_ITEM):
        return _restore_item(directory, step, POLICY_ITEM)[0]
    compact = _restore_item(directory, step, COMPACT_ITEM)[0]
    return {"params": compact["params"], "normaliser": compact["normaliser"]}


def restore_compact(
    directory: str | Path,
    abstract: Any,
    current_config: Mapping[str, Any] | None = None,
    step: int | None = None,
) -> tuple[Any, int]:
    """The compact item of checkpoint `step` (default latest) onto `abstract`'s shardings.

    `abstract` is the `compact_tree` of an abstract TrainState (ShapeDtypeStructs with
    shardings); with `current_config` the stored config is checked first.
    """
    if current_config is not None:
        step = check_config(directory, current_config, step)
    tree, step = _restore_item(directory, step, COMPACT_ITEM, ocp.args.StandardRestore(abstract))
    return tree, step
