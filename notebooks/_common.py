"""Small helpers shared by the notebooks: the size switch, outputs, display, and a runner.

Each notebook starts with `import _common as nb` (Jupyter runs a notebook with its own folder as
the working directory), then `nb.setup()`, which puts the repository on `sys.path` (so the
notebooks run from a plain checkout too), turns on JAX's persistent compilation cache (as
`train.py` and the tests do) and true float32 matmuls (as the tests do; `train.py` runs at JAX's
default precision, TF32 on an H100).

The size switch is the environment variable LF2WB_NOTEBOOK_SIZE (`tiny` | `full`; default: tiny
on a CPU-only machine, full where an accelerator is present). Outputs (figures, tables, run
directories) go to LF2WB_NOTEBOOK_OUT/<notebook>/ if that is set, else runs/notebooks/<size>/.
LF2WB_SEED_BATCHING (`map` | `vmap`, default map) picks how the memory benchmark's training step
holds its seeds (`memory_bench.BenchConfig.seed_batching`: the same estimators, another speed).
At `full` size the figures and tables a notebook `publish`es are also copied into docs/img/ and
docs/tables/ (named nbNN_*), where the documentation links them; `tiny` runs never touch docs/.

Run notebooks without Jupyter's UI (what the tests do, and how the GPU figures are made):

    python notebooks/_common.py 01_backbones_terrain_memory.py --size full
    python notebooks/_common.py --all --size tiny

which executes them with a real kernel and writes the executed .ipynb beside their figures.
The .py files are also plain Python scripts: `python notebooks/01_backbones_terrain_memory.py`
runs one without any Jupyter package installed (figures are then only written to files).
"""

from __future__ import annotations

import io
import math
import os
import re
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

SIZES: tuple[str, ...] = ("tiny", "full")
SIZE_ENV = "LF2WB_NOTEBOOK_SIZE"
OUT_ENV = "LF2WB_NOTEBOOK_OUT"
SEED_BATCHING_ENV = "LF2WB_SEED_BATCHING"
NOTEBOOK_DIR = Path(__file__).resolve().parent
REPO_ROOT = NOTEBOOK_DIR.parent
NOTEBOOKS: tuple[str, ...] = tuple(sorted(p.name for p in NOTEBOOK_DIR.glob("[0-9][0-9]_*.py")))


# ----------------------------------------------------------------------------------------------
# Set-up, size switch, outputs


def setup() -> None:
    """Make the repository importable and apply the project's JAX settings (cache, precision)."""
    if str(REPO_ROOT) not in sys.path:
        sys.path.insert(0, str(REPO_ROOT))
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    from lf2wb_jax.jax_setup import enable_compilation_cache, set_matmul_precision

    enable_compilation_cache()
    set_matmul_precision("highest")


def notebook_size(default: str | None = None) -> str:
    """`tiny` or `full`, from LF2WB_NOTEBOOK_SIZE (default: full on an accelerator, tiny on CPU)."""
    value = os.environ.get(SIZE_ENV, "").strip().lower() or default
    if not value:
        import jax

        value = "tiny" if jax.default_backend() == "cpu" else "full"
    if value not in SIZES:
        raise ValueError(f"{SIZE_ENV} must be one of {SIZES}, got {value!r}")
    return value


def seed_batching() -> str:
    """How the memory benchmark trains its seeds, from LF2WB_SEED_BATCHING (default `map`)."""
    from lf2wb_jax.memory_bench import SEED_BATCHING

    value = os.environ.get(SEED_BATCHING_ENV, "").strip().lower() or "map"
    if value not in SEED_BATCHING:
        raise ValueError(f"{SEED_BATCHING_ENV} must be one of {SEED_BATCHING}, got {value!r}")
    return value


def out_dir(notebook: str, size: str) -> Path:
    """The folder a notebook writes to (created): $LF2WB_NOTEBOOK_OUT/<notebook> or runs/..."""
    base = os.environ.get(OUT_ENV)
    path = Path(base) / notebook if base else REPO_ROOT / "runs" / "notebooks" / size / notebook
    path.mkdir(parents=True, exist_ok=True)
    return path


def trained_dir(size: str) -> Path:
    """Where the notebooks keep the memory benchmark's trained estimators (shared by 01 and 02:
    02 reuses what 01 trained with the same settings): $LF2WB_NOTEBOOK_OUT/trained or runs/..."""
    base = os.environ.get(OUT_ENV)
    return (Path(base) if base else REPO_ROOT / "runs" / "notebooks" / size) / "trained"


def publish(path: str | Path, name: str, size: str) -> Path | None:
    """At `full` size, copy a figure (.png) into docs/img/<name> or a table (.md, .csv) into
    docs/tables/<name>; returns the copy (None at other sizes: tiny runs never write to docs/)."""
    if size != "full":
        return None
    import shutil

    src = Path(path)
    folder = "img" if src.suffix == ".png" else "tables"
    dest = REPO_ROOT / "docs" / folder / name
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dest)
    print(f"published {dest.relative_to(REPO_ROOT)}")
    return dest


def device_label() -> str:
    """The device the run uses, in words (e.g. 'NVIDIA H100 80GB HBM3 (gpu)')."""
    import jax

    d = jax.devices()[0]
    return f"{d.device_kind} ({d.platform})"


# ----------------------------------------------------------------------------------------------
# Display: works in a kernel (rich output) and as a plain script (text + files)


def in_kernel() -> bool:
    """True inside a Jupyter kernel (rich display available)."""
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    shell = get_ipython()
    return shell is not None and hasattr(shell, "kernel")


def markdown(text: str) -> None:
    """Show Markdown (printed as text outside a kernel)."""
    if in_kernel():
        from IPython.display import Markdown, display

        display(Markdown(text))
    else:
        print(text)


def figure(nrows: int = 1, ncols: int = 1, width: float = 4.0, height: float = 3.0, **kw: Any):
    """A matplotlib (Figure, axes [nrows, ncols]) not managed by pyplot (shown only by `show`)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def show(fig: Any, path: str | Path | None = None, dpi: int = 110) -> Path | None:
    """Save `fig` to `path` (PNG) if given and display it; returns the path."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    if path is not None:
        Path(path).write_bytes(buf.getvalue())
    if in_kernel():
        from IPython.display import Image, display

        display(Image(data=buf.getvalue(), format="png"))
    elif path is not None:
        print(f"figure: {path}")
    return Path(path) if path is not None else None


def show_png(path: str | Path) -> None:
    """Display a PNG file written by a library function."""
    if in_kernel():
        from IPython.display import Image, display

        display(Image(filename=str(path)))
    else:
        print(f"figure: {path}")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table from a header and rows (values formatted with str)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Analysis helpers (pure NumPy; tested in tests/test_notebooks.py)


def lane_rmse(rmse_t: np.ndarray) -> np.ndarray:
    """Per-lane pooled RMSE [N] from per-step RMSE traces [N, T] (m), NaN steps skipped."""
    sq = np.square(np.asarray(rmse_t, np.float64))
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.nanmean(sq, axis=-1))


def mean_and_sem(values: np.ndarray) -> tuple[float, float]:
    """Mean and standard error of the mean of 1-D `values` (sem NaN for fewer than 2)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    sem = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else float("nan")
    return float(v.mean()), sem


def time_since_seen(x: np.ndarray, forward_steps: int, dt: float) -> np.ndarray:
    """For every backward step, seconds since the base was last at its current lane position
    while walking forward: [..., T] base x (m, after each step) -> [..., T - forward_steps].

    Walking back over its own path, the robot at x_t stands where it stood at the last forward
    step s with x_s <= x_t (x grows while walking forward); its camera saw that patch a little
    earlier still (it looks ~0.3-1.5 m ahead), so this is a lower bound on the terrain's age in
    memory. Positions behind the start (x_t < x_0) count as seen at step 0.
    """
    x = np.asarray(x, np.float64)
    fwd = np.maximum.accumulate(x[..., :forward_steps], axis=-1)  # monotone, robust to wobble
    back = x[..., forward_steps:]
    flat_f = fwd.reshape(-1, forward_steps)
    flat_b = back.reshape(flat_f.shape[0], -1)
    out = np.empty(flat_b.shape, np.float64)
    for i, (f, b) in enumerate(zip(flat_f, flat_b, strict=True)):
        # Last forward step whose (running-max) position is <= x_t.
        s = np.searchsorted(f, b, side="right") - 1
        s = np.clip(s, 0, forward_steps - 1)
        out[i] = (forward_steps + np.arange(b.size) - s) * dt
    return out.reshape(back.shape)


def binned_rmse(
    age: np.ndarray, rmse: np.ndarray, edges: np.ndarray, min_count: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pool per-step RMSE by age bin: (bin centres [M], pooled RMSE [M], step counts [M]).

    Pooled = sqrt(mean of squared per-step RMSE) over the steps in the bin (every step has the
    same number of map cells, so this is the RMSE over all their cells); NaN where fewer than
    `min_count` steps fall in a bin.
    """
    a = np.asarray(age, np.float64).ravel()
    r = np.asarray(rmse, np.float64).ravel()
    ok = np.isfinite(a) & np.isfinite(r)
    a, r = a[ok], r[ok]
    idx = np.digitize(a, edges) - 1
    m = len(edges) - 1
    inside = (idx >= 0) & (idx < m)
    count = np.bincount(idx[inside], minlength=m)
    total = np.bincount(idx[inside], weights=np.square(r[inside]), minlength=m)
    with np.errstate(invalid="ignore", divide="ignore"):
        pooled = np.where(count >= max(1, min_count), np.sqrt(total / np.maximum(count, 1)), np.nan)
    return 0.5 * (edges[:-1] + edges[1:]), pooled, count


def best_by_column(
    scores: Mapping[tuple[str, str], tuple[float, float]],
) -> dict[str, tuple[str, float, str | None, float, bool]]:
    """For each column c of scores[(row, c)] = (mean, sem), lower is better:
    {c: (best row, its mean, runner-up row or None, runner-up mean, separated)}, where
    `separated` is True when the gap exceeds twice the combined standard error.
    """
    columns = list(dict.fromkeys(c for _, c in scores))
    out = {}
    for c in columns:
        ranked = sorted(((m, s, r) for (r, cc), (m, s) in scores.items() if cc == c))
        m0, s0, r0 = ranked[0]
        if len(ranked) == 1:
            out[c] = (r0, m0, None, float("nan"), False)
            continue
        m1, s1, r1 = ranked[1]
        se = math.hypot(s0, s1)
        separated = bool(np.isfinite(se) and (m1 - m0) > 2.0 * se)
        out[c] = (r0, m0, r1, m1, separated)
    return out


# ----------------------------------------------------------------------------------------------
# Executing notebooks (the tests and the command line)


class NotebookFailed(RuntimeError):
    """A cell raised or the notebook ran past its time budget; the message names the cell."""


def execute(
    name: str,
    size: str = "tiny",
    out: str | Path | None = None,
    timeout_s: float = 600.0,
    save: bool = True,
) -> tuple[Any, float]:
    """Run notebook `name` (a jupytext percent .py in notebooks/, or an absolute path) in a
    fresh python3 kernel at `size`.

    The whole notebook must finish within `timeout_s` (each cell gets what is left). Returns
    (executed nbformat notebook, seconds). Raises NotebookFailed naming the failing cell, with
    its source and the error. With `save`, the executed .ipynb is written to the output folder.
    """
    import jupytext
    import nbclient
    from nbclient.exceptions import CellExecutionError, CellTimeoutError, DeadKernelError

    if size not in SIZES:
        raise ValueError(f"size must be one of {SIZES}, got {size!r}")
    path = Path(name) if Path(name).is_absolute() else NOTEBOOK_DIR / name
    name = path.name
    nb = jupytext.read(path)
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    env = {SIZE_ENV: size}
    if out is not None:
        env[OUT_ENV] = str(out)
    deadline = time.monotonic() + timeout_s
    running: dict[str, Any] = {}
    client = nbclient.NotebookClient(
        nb,
        kernel_name="python3",
        timeout=int(timeout_s),
        timeout_func=lambda cell: max(1, int(deadline - time.monotonic())),
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
        allow_errors=False,
        on_cell_execute=lambda cell, cell_index: running.update(cell=cell, index=cell_index),
    )
    saved = {k: os.environ.get(k) for k in (*env, "PYTHONPATH")}
    os.environ.update(env)  # the kernel inherits this process's environment
    os.environ["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(REPO_ROOT), saved["PYTHONPATH"]) if p
    )
    t0 = time.monotonic()
    try:
        client.execute()
    except (CellExecutionError, CellTimeoutError, DeadKernelError) as err:
        where = "before the first cell"
        if running:
            first = running["cell"].source.strip().splitlines()[0]
            where = f"cell {running['index']} ({first!r})"
        elapsed = time.monotonic() - t0
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(err))  # no terminal colours in a test log
        raise NotebookFailed(
            f"{name} ({size}) failed in {where} after {elapsed:.0f} s of {timeout_s:.0f} s:\n{text}"
        ) from None
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    seconds = time.monotonic() - t0
    if save:
        import nbformat

        target = out_dir(Path(name).stem, size) if out is None else Path(out) / Path(name).stem
        target.mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, target / (Path(name).stem + ".ipynb"))
    return nb, seconds


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: execute notebooks at a size and save them executed, with their figures."""
    import argparse

    ap = argparse.ArgumentParser(prog="python notebooks/_common.py", description=main.__doc__)
    ap.add_argument("notebooks", nargs="*", help=f"file names, from {', '.join(NOTEBOOKS)}")
    ap.add_argument("--all", action="store_true", help="every notebook")
    ap.add_argument("--size", choices=SIZES, default=None, help="default: from the platform")
    ap.add_argument("--out", type=Path, default=None, help="output folder (LF2WB_NOTEBOOK_OUT)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per notebook")
    args = ap.parse_args(argv)
    names = list(NOTEBOOKS) if args.all else args.notebooks
    if not names:
        ap.error("name notebooks or pass --all")
    size = args.size
    if size is None:
        setup()
        size = notebook_size()
    for name in names:
        _, seconds = execute(Path(name).name, size, args.out, args.timeout)
        print(f"{name} ({size}): {seconds:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
