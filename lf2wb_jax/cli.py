"""What the command lines (evaluate, viewer, export) share at their edge: loading a checkpoint
so that any failure is one line on stderr and exit code 2, never a traceback.

A damaged checkpoint makes Orbax log every failed array read with its TensorStore spec through
the `asyncio` logger (tens of thousands of lines for one truncated file); while loading, that
logger is held at CRITICAL and the failure is summarised from its root cause instead.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NoReturn

EXIT_USAGE = 2  # argparse's code for a bad command line; also a run that cannot be loaded
_MAX_REASON = 240  # characters of an underlying error kept in the one line


def fail(prog: str, message: str) -> NoReturn:
    """Print `prog: error: message` (first line only) on stderr and exit with code 2."""
    line = " ".join(str(message).split("\n", 1)[0].split())
    print(f"{prog}: error: {line}", file=sys.stderr, flush=True)
    raise SystemExit(EXIT_USAGE)


def describe_error(err: BaseException) -> str:
    """One short line for an exception: its root cause's first line, the type where it helps."""
    root = err
    while root.__cause__ is not None:
        root = root.__cause__
    if isinstance(root, json.JSONDecodeError):
        return f"its config is not valid JSON ({root.msg} at line {root.lineno} col {root.colno})"
    text = str(root).strip().split("\n", 1)[0]
    text = text.split(" See full TensorStore details", 1)[0].strip()
    if len(text) > _MAX_REASON:
        text = text[: _MAX_REASON - 3].rstrip() + "..."
    kind = type(root).__name__
    if not text:
        return kind
    return text if isinstance(root, (FileNotFoundError, ValueError)) else f"{kind}: {text}"


@contextlib.contextmanager
def quiet_checkpoint_logs() -> Iterator[None]:
    """Hold Orbax's per-array error logging (the `asyncio` logger) at CRITICAL inside the block."""
    logger = logging.getLogger("asyncio")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def load_policy_or_exit(prog: str, path: str | Path, step: int | None = None) -> Any:
    """`train.load_policy(path, step)` for a command line: a missing, incomplete or damaged
    checkpoint (or garbage in its config) ends the process with one line naming `path`, code 2."""
    path = Path(path)
    if not path.exists():
        fail(prog, f"{path}: no such run directory or checkpoint")
    from lf2wb_jax.train import load_policy

    with quiet_checkpoint_logs():
        try:
            return load_policy(path, step)
        except Exception as err:  # the CLI edge: every way a load can fail is one line
            fail(prog, f"{path}: cannot load a checkpoint: {describe_error(err)}")
