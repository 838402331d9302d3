"""The notebooks: their analysis helpers against NumPy loops, their form, and every notebook
executed top to bottom at the `tiny` size in a real python3 kernel (jupytext -> nbclient).

A failing notebook fails here with the failing cell's index, first line, source and traceback.
"""

from __future__ import annotations

import csv
import importlib.util
import math
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
# Seconds one tiny notebook may take before it is stopped (CI: 2 cores, cold compilation cache).
TIMEOUT_S = float(os.environ.get("LF2WB_NOTEBOOK_TIMEOUT", "600"))


def _load_common():
    spec = importlib.util.spec_from_file_location("_common", NOTEBOOK_DIR / "_common.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("_common", module)
    spec.loader.exec_module(module)
    return module


nb = _load_common()


# ----------------------------------------------------------------------------- helpers


def _age_loop(x: np.ndarray, forward_steps: int, dt: float) -> np.ndarray:
    """Time since the forward walk was last at each backward position, by brute force."""
    out = []
    for t in range(forward_steps, x.shape[0]):
        reached = -np.inf
        last = 0
        for s in range(forward_steps):
            reached = max(reached, x[s])  # the farthest point reached so far
            if reached <= x[t]:
                last = s
        out.append((t - last) * dt)
    return np.asarray(out)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_time_since_seen_matches_a_loop(seed):
    rng = np.random.default_rng(seed)
    f, b = 40, 30
    # Forward with wobble (x may step back a little), then backward past the start.
    fwd = np.cumsum(rng.uniform(-0.01, 0.05, f))
    back = fwd[-1] - np.cumsum(rng.uniform(0.0, 0.08, b))
    x = np.concatenate([fwd, back])
    got = nb.time_since_seen(np.stack([x, x + 1.0]), f, 0.02)
    ref = _age_loop(x, f, 0.02)
    np.testing.assert_allclose(got[0], ref, atol=1e-12)
    np.testing.assert_allclose(got[1], ref, atol=1e-12)  # a shift along the lane changes nothing
    # At least the time since the turn, at most the time since the start.
    k = np.arange(b)
    assert np.all(got[0] >= (k + 1) * 0.02 - 1e-12) and np.all(got[0] <= (f + k) * 0.02 + 1e-12)


def test_binned_rmse_pools_squares_per_bin():
    rng = np.random.default_rng(3)
    age, rmse = rng.uniform(0, 10, 500), rng.uniform(0, 1, 500)
    rmse[::50] = np.nan
    edges = np.array([0.0, 2.5, 5.0, 7.5, 10.0])
    centres, pooled, count = nb.binned_rmse(age, rmse, edges)
    for i in range(4):
        sel = (age >= edges[i]) & (age < edges[i + 1]) & np.isfinite(rmse)
        assert count[i] == sel.sum()
        np.testing.assert_allclose(pooled[i], math.sqrt(np.mean(rmse[sel] ** 2)), rtol=1e-12)
    np.testing.assert_allclose(centres, [1.25, 3.75, 6.25, 8.75])
    _, pooled, _ = nb.binned_rmse(age, rmse, np.array([20.0, 30.0]))
    assert np.isnan(pooled).all()  # an empty bin is NaN, not 0


def test_lane_rmse_and_sem():
    rng = np.random.default_rng(4)
    r = rng.uniform(0, 1, (5, 40))
    r[1, 3] = np.nan
    want = [math.sqrt(np.nanmean(row**2)) for row in r]
    np.testing.assert_allclose(nb.lane_rmse(r), want, rtol=1e-12)
    m, s = nb.mean_and_sem(np.array([1.0, 2.0, 3.0, np.nan]))
    assert m == 2.0 and s == pytest.approx(1.0 / math.sqrt(3))
    assert math.isnan(nb.mean_and_sem(np.array([1.0]))[1])


def test_best_by_column_ranks_and_resolves():
    scores = {
        ("a", "P1"): (0.10, 0.01),
        ("b", "P1"): (0.20, 0.01),  # gap 0.1 >> 2 * 0.014: resolved
        ("a", "P2"): (0.31, 0.05),
        ("b", "P2"): (0.30, 0.05),  # gap 0.01 < 2 * 0.07: not resolved
    }
    out = nb.best_by_column(scores)
    assert out["P1"][:4] == ("a", 0.10, "b", 0.20) and out["P1"][4] is True
    assert out["P2"][0] == "b" and out["P2"][2] == "a" and out["P2"][4] is False


def test_size_switch_is_validated(monkeypatch):
    monkeypatch.setenv(nb.SIZE_ENV, "huge")
    with pytest.raises(ValueError, match="LF2WB_NOTEBOOK_SIZE.*'huge'"):
        nb.notebook_size()
    monkeypatch.setenv(nb.SIZE_ENV, "FULL")
    assert nb.notebook_size() == "full"
    monkeypatch.delenv(nb.SIZE_ENV)
    import jax

    assert nb.notebook_size() == ("tiny" if jax.default_backend() == "cpu" else "full")


# ----------------------------------------------------------------------------- form


def test_notebooks_are_percent_scripts_with_a_size_switch():
    import jupytext

    names = nb.NOTEBOOKS
    assert names == (
        "01_backbones_terrain_memory.py",
        "02_forgetting_and_overload.py",
        "03_training_costs.py",
        "04_training_a_policy.py",
    )
    assert not list(NOTEBOOK_DIR.glob("*.ipynb")), "outputs are not committed: .py files only"
    for name in names:
        book = jupytext.read(NOTEBOOK_DIR / name)
        kinds = [c.cell_type for c in book.cells]
        assert kinds[0] == "markdown" and kinds.count("markdown") >= 4, name
        code = "\n".join(c.source for c in book.cells if c.cell_type == "code")
        assert "nb.notebook_size()" in code and "nb.setup()" in code, name


# ----------------------------------------------------------------------------- execution


def test_a_failing_or_slow_cell_is_named(tmp_path):
    book = tmp_path / "broken.py"
    book.write_text("# %%\nx = 1\n\n# %%\nimport time\n\n# %%\nraise ValueError('boom')\n")
    with pytest.raises(
        nb.NotebookFailed,
        match=r"(?s)broken.py \(tiny\) failed in cell 2 .*raise ValueError.*ValueError: boom",
    ):
        nb.execute(str(book), "tiny", out=tmp_path, timeout_s=120)
    book.write_text("# %%\nimport time\n\n# %%\ntime.sleep(60)\n")
    with pytest.raises(nb.NotebookFailed, match=r"failed in cell 1 \('time.sleep\(60\)'\)"):
        nb.execute(str(book), "tiny", out=tmp_path, timeout_s=8)


def _run(name: str, tmp_path: Path) -> Path:
    try:
        _, seconds = nb.execute(name, "tiny", out=tmp_path, timeout_s=TIMEOUT_S)
    except nb.NotebookFailed as err:
        pytest.fail(str(err), pytrace=False)
    print(f"{name}: {seconds:.0f} s")
    out = tmp_path / Path(name).stem
    assert (out / (Path(name).stem + ".ipynb")).is_file()
    return out


def _executed_outputs(out: Path) -> list[dict]:
    import nbformat

    book = nbformat.read(next(out.glob("*.ipynb")), as_version=4)
    return [o for c in book.cells if c.cell_type == "code" for o in c.get("outputs", [])]


@pytest.mark.slow
def test_notebook_01_backbones_terrain_memory(tmp_path):
    out = _run("01_backbones_terrain_memory.py", tmp_path)
    for f in ("memory_bench.csv", "memory_bench_rmse.png", "forward_vs_backward.png"):
        assert (out / f).stat().st_size > 0, f
    # The discussion is computed: its column-win counts agree with the CSV the benchmark wrote.
    with (out / "memory_bench.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    cols: dict[tuple[str, str], list[tuple[float, str]]] = {}
    for r in rows:
        cols.setdefault((r["protocol"], r["delta"]), []).append(
            (float(r["backward_rmse_m"]), r["backbone"])
        )
    wins: dict[str, int] = {}
    for entries in cols.values():
        winner = min(entries)[1]
        wins[winner] = wins.get(winner, 0) + 1
    text = (out / "discussion.md").read_text()
    for backbone, w in wins.items():
        assert f"{backbone} {w}/{len(cols)}" in text, (backbone, w, text)
    assert any("image/png" in o.get("data", {}) for o in _executed_outputs(out))


@pytest.mark.slow
def test_notebook_02_forgetting_and_overload(tmp_path):
    out = _run("02_forgetting_and_overload.py", tmp_path)
    assert (out / "rmse_vs_age.png").stat().st_size > 0
    text = (out / "discussion.md").read_text()
    for backbone in ("deltanet", "gated_deltanet", "linear_attention"):
        assert f"**{backbone}**" in text
    summary = (out / "summary.md").read_text()
    assert (
        len(re.findall(r"^\| (deltanet|gated_deltanet|linear_attention) \|", summary, re.M)) == 12
    )


@pytest.mark.slow
def test_notebook_03_training_costs(tmp_path):
    out = _run("03_training_costs.py", tmp_path)
    table = (out / "training_costs.md").read_text()
    assert (
        "| transformer_xl | 64 |" in table
        and "| tiny | recurrent |" in table
        and "| tiny | 32 |" in table
    )
    assert (out / "chunk_size_sweep.png").stat().st_size > 0


@pytest.mark.slow
def test_notebook_04_training_a_policy(tmp_path):
    out = _run("04_training_a_policy.py", tmp_path)
    run = out / "run-deltanet"
    assert (run / "metrics.jsonl").read_text().count("\n") == 2  # two iterations logged
    assert (run / "eval" / "evaluation.csv").is_file() and (out / "rollout.npz").is_file()
    text = "".join(o.get("text", "") for o in _executed_outputs(out))
    assert "viewer started, played and stopped" in text
