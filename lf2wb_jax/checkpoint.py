"""Orbax checkpoints of a TrainState plus the resolved config that produced it.

Two kinds, written side by side by the trainer:
- full (`state` + `policy` + `config`): the whole TrainState, every env's MJX state included
  (376 MiB measured at 4096 envs; nearly all of it is env state, which scales with the env
  count); `--resume` from it continues bit-exactly.
- compact (`compact` + `config`, 15 MiB at the paper preset): parameters, optimiser,
  normaliser, learning rate, RNG, per-env sampling keys and curriculum lanes, iteration. The env
  state is re-initialised on the saved lanes when it is resumed, so it continues the run (not
  bit-exactly) on a fresh machine, where the full one is too large to bring along.

Saves are atomic (Orbax writes into a temporary directory and renames it once complete), so a
kill mid-save leaves the previous checkpoint as the latest complete one; `latest_step` only
sees finalised checkpoints (Orbax's own bookkeeping, not a glob over directory names).
Restoring checks the stored config against the current one before any array is read. Arrays are
restored onto this machine's devices whatever machine wrote them (a GPU checkpoint loads on a CPU).

A finalised checkpoint that cannot be read back (a truncated file, garbage in its metadata) raises
DamagedCheckpointError, one line naming its step directory, with Orbax's logging held meanwhile:
for one truncated file it logs every failed array read with its TensorStore spec (tens of
thousands of lines). The trainer then tries the next older checkpoint (lf2wb_jax/train.py).
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import math
from collections.abc import Iterable, Iterator, Mapping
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
    "run.init_optimizer",
    "run.init_curriculum",
    "ppo.log_gradient_split",  # a metric only: the update's arithmetic is the same either way
)


CONFIG_FILENAME = "metadata"  # the JSON file inside a checkpoint's config item
_MAX_REASON = 300  # characters of an underlying error kept in a one-line message


class ConfigMismatchError(ValueError):
    """A checkpoint was written by a different configuration than the one restoring it."""


class DamagedCheckpointError(ValueError):
    """A finalised checkpoint could not be read back (a truncated file, garbage metadata)."""

    def __init__(self, message: str, path: Path | None = None) -> None:
        super().__init__(message)
        self.path = path  # the step directory, where one checkpoint is meant


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (a full disk, a read-only run directory)."""


class _OrbaxNoise(logging.Filter):
    """Drops Orbax's own records and asyncio's (Orbax's reads and writes run on asyncio)."""

    def filter(self, record: logging.LogRecord) -> bool:
        path = record.pathname.replace("\\", "/")
        return record.name != "asyncio" and "/orbax/" not in path


@contextlib.contextmanager
def quiet_logs() -> Iterator[None]:
    """Silence Orbax's logging (through absl and asyncio) inside the block.

    Its failures reach the caller as exceptions, which this module and the trainer turn into one
    line; what it logs besides is a traceback and a TensorStore spec per failed array.
    """
    noise = _OrbaxNoise()
    loggers = [logging.getLogger(name) for name in ("absl", "asyncio")]
    for logger in loggers:
        logger.addFilter(noise)
    try:
        yield
    finally:
        for logger in loggers:
            logger.removeFilter(noise)


def one_line(err: BaseException) -> str:
    """An exception's root cause as one short line (Orbax wraps TensorStore's error, which
    names the file, in a generic one whose text is a TensorStore spec dump)."""
    root = err
    while root.__cause__ is not None:
        root = root.__cause__
    text = " ".join(str(root).split("\n", 1)[0].split())
    for tail in (" See full TensorStore details", " [tensorstore_spec="):
        text = text.split(tail, 1)[0]
    if len(text) > _MAX_REASON:
        text = text[: _MAX_REASON - 3].rstrip() + "..."
    return text or type(root).__name__


class OlderLayoutError(DamagedCheckpointError):
    """A full checkpoint whose state lacks leaves the present code's state has (a field added
    since it was written, e.g. an env info counter): unreadable as it is, but not damaged."""

    def __init__(self, message: str, path: Path | None, missing: list[str]) -> None:
        super().__init__(message, path)
        self.missing = missing


def leaf_name(path: tuple, sep: str = "/") -> str:
    """A leaf's key path as "a/b/0/c", the same whether a level is a dict, a NamedTuple or a list
    (Orbax restores an optimiser state's NamedTuples as dicts when read without a target); with
    `sep="."` the name Orbax gives the array it saves ("info.x", "a.0")."""
    return sep.join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def _leaf_names(tree: Any) -> list[str]:
    """Orbax's names of a pytree's leaves (`leaf_name` with dots)."""
    return [leaf_name(path, ".") for path, _ in jax.tree_util.tree_leaves_with_path(tree)]


def _missing_leaves(manager: ocp.CheckpointManager, step: int, abstract: Any) -> list[str]:
    """Leaves of `abstract` (a state target) that checkpoint `step`'s state item does not hold;
    empty where its metadata does not read (then the checkpoint is damaged, not older)."""
    try:
        saved = manager.item_metadata(step)[STATE_ITEM]
        tree = getattr(saved, "tree", saved)
        held = {getattr(m, "name", None) for m in jax.tree.leaves(tree)}
    except Exception:  # noqa: BLE001 - unreadable metadata: the caller's damaged error stands
        return []
    return [n for n in _leaf_names(_fill_empty(abstract)) if n not in held]


def _damaged(where: Path, item: str, err: BaseException) -> DamagedCheckpointError:
    """The DamagedCheckpointError for a failed read of `item` in step directory `where`."""
    root = err
    while root.__cause__ is not None:
        root = root.__cause__
    if isinstance(root, json.JSONDecodeError) and item == CONFIG_ITEM:
        # Orbax's JSON error names no file: name it, here and in the root cause, which is what
        # the command lines' one-line summary (lf2wb_jax/cli.py) reads.
        file = where / item / CONFIG_FILENAME
        error = DamagedCheckpointError(
            f"checkpoint {where} is damaged: its config {file} is not valid JSON ({root})", where
        )
        error.__cause__ = json.JSONDecodeError(f"{file}: {root.msg}", root.doc, root.pos)
        return error
    if isinstance(root, json.JSONDecodeError):
        return DamagedCheckpointError(
            f"checkpoint {where} is damaged: a metadata file of {where / item} is not valid "
            f"JSON ({root})",
            where,
        )
    return DamagedCheckpointError(
        f"checkpoint {where} is damaged or unreadable: {one_line(err)}", where
    )


def move_aside(step_dir: str | Path) -> Path:
    """Rename a damaged checkpoint's step directory to `<step>.damaged` (kept for a look; no
    longer a checkpoint to Orbax, so a resumed run can save that step again)."""
    step_dir = Path(step_dir)
    target, n = step_dir.with_name(f"{step_dir.name}.damaged"), 1
    while target.exists():
        n += 1
        target = step_dir.with_name(f"{step_dir.name}.damaged-{n}")
    step_dir.rename(target)
    return target


@contextlib.contextmanager
def _reading(directory: str | Path, step: int, item: str) -> Iterator[None]:
    """Any failure to read `item` of checkpoint `step` as one DamagedCheckpointError line."""
    with quiet_logs():
        try:
            yield
            return
        except (ConfigMismatchError, DamagedCheckpointError):
            raise
        except Exception as err:  # a finalised checkpoint that fails to read: damaged
            error = _damaged(Path(directory) / str(step), item, err)
        # Raised outside the handler, so that no __context__ keeps the failed reads' frames alive;
        # their leftover asyncio tasks are freed (and logged, unheard) while the logs are held.
        gc.collect()
        raise error


def open_manager(directory: str | Path, max_to_keep: int | None = 3) -> ocp.CheckpointManager:
    """An Orbax manager over `directory` (created if missing) keeping the newest `max_to_keep`."""
    # Step directories made before `save` returns: where one cannot be made (a read-only run
    # dir) `save` raises at once, where Orbax's background directory creation leaves its
    # writer threads waiting 5 minutes for it, holding the process open.
    sync_dirs = ocp.AsyncOptions(create_directories_asynchronously=False)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, create=True, async_options=sync_dirs
    )
    # Handlers named up front (not inferred from the first save) so that a fresh process can
    # restore one item alone.
    handlers: dict[str, Any] = {name: ocp.StandardCheckpointHandler() for name in ARRAY_ITEMS}
    handlers[CONFIG_ITEM] = ocp.JsonCheckpointHandler(filename=CONFIG_FILENAME)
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
    steps = all_steps(directory)
    return steps[0] if steps else None


def all_steps(directory: str | Path) -> list[int]:
    """The steps of the complete checkpoints in `directory`, newest first."""
    if not Path(directory).exists():
        return []
    with quiet_logs():  # garbage in a step's _CHECKPOINT_METADATA is logged, not raised
        manager = open_manager(directory, max_to_keep=None)
        try:
            return sorted(manager.all_steps(), reverse=True)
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
    saved: Mapping[str, Any],
    current: Mapping[str, Any],
    ignore: Iterable[str] = RESUMABLE_FIELDS,
    allow_added: bool = False,
) -> list[str]:
    """Dotted field names whose values differ (JSON-normalised), minus the `ignore`d ones; with
    `allow_added`, also minus the fields `saved` does not have (see `added_fields`)."""
    a, b = _normalised(saved), _normalised(current)
    skip = set(ignore) | (set(b) - set(a) if allow_added else set())
    return sorted(
        f"{k}: checkpoint={a.get(k, '<missing>')!r} current={b.get(k, '<missing>')!r}"
        for k in set(a) | set(b)
        if k not in skip and a.get(k, "<missing>") != b.get(k, "<missing>")
    )


def added_fields(
    saved: Mapping[str, Any], current: Mapping[str, Any], ignore: Iterable[str] = RESUMABLE_FIELDS
) -> dict[str, Any]:
    """{dotted name: current value} of the fields `current` has and `saved` lacks (minus the
    `ignore`d ones): fields the code gained after the checkpoint was written, which a resume
    takes at their current values."""
    a, b = _normalised(saved), _normalised(current)
    return {k: b[k] for k in sorted(set(b) - set(a) - set(ignore))}


def _normalised(config: Mapping[str, Any]) -> dict[str, Any]:
    """The flattened config after a JSON round trip (tuples and lists compare equal, as they do
    after a save)."""
    return flatten_config(json.loads(json.dumps(config)))


def _restore_item(
    directory: str | Path, step: int | None, item: str, args: Any | None = None
) -> tuple[Any, int]:
    """One item of checkpoint `step` (default: latest complete) and that step.

    `args` None restores an array item onto this process's first device (`_local_target`).
    """
    step = latest_step(directory) if step is None else step
    if step is None:
        raise FileNotFoundError(f"no complete checkpoint in {directory}")
    with _reading(directory, step, item):
        manager = open_manager(directory, max_to_keep=None)
        try:
            if args is None:
                args = ocp.args.StandardRestore(_local_target(step, item, directory))
            restored = manager.restore(step, args=ocp.args.Composite(**{item: args}))
        finally:
            manager.close()
    return restored[item], step


def _local_target(step: int, item: str, directory: Any) -> Any:
    """ShapeDtypeStructs of a stored array item on this process's first device.

    Orbax refuses a target-less restore on another topology (a GPU checkpoint read on a CPU).
    Only this item's metadata is read (a damaged state item does not stop a policy load).
    """
    if not has_item(directory, step, item):
        raise FileNotFoundError(f"checkpoint {directory} step {step} has no {item!r} item")
    # Orbax wants absolute paths (a relative run dir, e.g. pretrained/deltanet, is common).
    metadata = ocp.StandardCheckpointHandler().metadata(
        (Path(directory) / str(step) / item).absolute()
    )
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
    if not isinstance(config, Mapping):
        where = Path(directory) / str(step)
        raise DamagedCheckpointError(
            f"checkpoint {where} is damaged: its config {where / CONFIG_ITEM / CONFIG_FILENAME} "
            f"holds {type(config).__name__}, not a JSON object",
            where,
        )
    return dict(config), step


def check_config(directory: str | Path, current: Mapping[str, Any], step: int | None = None) -> int:
    """Raise ConfigMismatchError if checkpoint `step` (default latest) has another config; return step."""
    saved, step = read_config(directory, step)
    check_saved_config(saved, current, f"checkpoint {directory} (step {step})")
    return step


def check_saved_config(saved: Mapping[str, Any], current: Mapping[str, Any], where: str) -> None:
    """Raise ConfigMismatchError (naming `where` and the fields) if `saved` differs from `current`."""
    # A field the checkpoint predates is no conflict: the code gained it later (added_fields).
    diffs = config_differences(saved, current, allow_added=True)
    if diffs:
        raise ConfigMismatchError(
            f"{where} was written by another config:\n  " + "\n  ".join(diffs)
        )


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
    step = latest_step(directory) if step is None else step
    if step is None:
        raise FileNotFoundError(f"no complete checkpoint in {directory}")
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
    target = ocp.args.Composite(**{STATE_ITEM: ocp.args.StandardRestore(_fill_empty(abstract))})
    with _reading(directory, step, STATE_ITEM):
        manager = open_manager(directory, max_to_keep=None)
        try:
            try:
                restored = manager.restore(step, args=target)
            except Exception:
                # Told apart from damage only after a failed read: the metadata costs a file read.
                missing = _missing_leaves(manager, step, abstract)
                if not missing:
                    raise
                where = Path(directory) / str(step)
                shown = ", ".join(missing[:4]) + (
                    f" and {len(missing) - 4} more" if missing[4:] else ""
                )
                raise OlderLayoutError(
                    f"checkpoint {where} was written by an older layout of the training state: "
                    f"it lacks {shown} (added since), so it cannot resume this code's run",
                    where,
                    missing,
                ) from None
        finally:
            manager.close()
    return _restore_empty(abstract, restored[STATE_ITEM]), step


def restore_policy(directory: str | Path, step: int | None = None) -> Any:
    """{"params", "normaliser"} (nested dicts of arrays) of checkpoint `step` (default latest).

    From the "policy" item of a full checkpoint, or from the "compact" item of a compact one.
    """
    step = latest_step(directory) if step is None else step
    if step is None:
        raise FileNotFoundError(f"no complete checkpoint in {directory}")
    if has_item(directory, step, POLICY_ITEM):
        return _restore_item(directory, step, POLICY_ITEM)[0]
    compact = _restore_item(directory, step, COMPACT_ITEM)[0]
    return {"params": compact["params"], "normaliser": compact["normaliser"]}


def restore_compact(
    directory: str | Path,
    abstract: Any | None,
    current_config: Mapping[str, Any] | None = None,
    step: int | None = None,
) -> tuple[Any, int]:
    """The compact item of checkpoint `step` (default latest) onto `abstract`'s shardings.

    `abstract` is the `compact_tree` of an abstract TrainState (ShapeDtypeStructs with
    shardings), or None for the stored tree as nested dicts on this process's first device (a
    warm start reads it so); with `current_config` the stored config is checked first.
    """
    if current_config is not None:
        step = check_config(directory, current_config, step)
    args = None if abstract is None else ocp.args.StandardRestore(abstract)
    tree, step = _restore_item(directory, step, COMPACT_ITEM, args)
    return tree, step
