"""What every command line shares: one line and exit code 2 for a checkpoint that cannot be loaded,
no MJX warp banner, and installs that keep the export extra's pinned dependencies out of the way."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from lf2wb_jax import evaluate, export, viewer

ROOT = Path(__file__).resolve().parents[1]


def _damage(run: Path, how: str) -> Path:
    """A copy of a tiny run damaged in one way (or a directory that is not one)."""
    if how == "missing":
        return run.parent / "never_written"
    if how == "empty":
        run.mkdir()
        return run
    shutil.copytree(_damage.source, run)
    step = run / "checkpoints" / "1"
    if how == "truncated":  # every data file of the policy item cut to a third
        for f in (step / "policy").rglob("d/*"):
            if f.is_file():
                f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    elif how == "garbage_config":
        (step / "config" / "metadata").write_text("garbage{")
    return run


def _evaluate(run: Path, tmp: Path) -> None:
    evaluate.main([str(run), "--protocols", "P1", "--trials", "2"])


def _viewer(run: Path, tmp: Path) -> None:
    viewer.main(viewer.ViewerArgs(run_dir=run, record=tmp / "ep.npz", no_serve=True))


def _export(run: Path, tmp: Path) -> None:
    export.main([str(run), "--out", str(tmp / "out"), "--format", "jax"])


@pytest.mark.parametrize("how", ["missing", "empty", "truncated", "garbage_config"])
@pytest.mark.parametrize(
    "command", [_evaluate, _viewer, _export], ids=["evaluate", "viewer", "export"]
)
def test_a_checkpoint_that_cannot_be_loaded_is_one_line_and_exit_code_2(
    command, how, tiny_run_dir, tmp_path, capfd
):
    _damage.source = tiny_run_dir
    run = _damage(tmp_path / "run", how)
    capfd.readouterr()
    with pytest.raises(SystemExit) as err:
        command(run, tmp_path)
    out, errs = capfd.readouterr()
    lines = errs.strip().splitlines()
    assert err.value.code == 2
    assert len(lines) == 1, errs[:2000]  # no traceback, no Orbax log flood
    assert str(run) in lines[0] and "error:" in lines[0] and "Traceback" not in out + errs
    reason = {
        "missing": r"no such run directory|does not exist",
        "empty": r"no complete checkpoint",
        "truncated": r"cannot load a checkpoint: .*(OUT_OF_RANGE|DATA_LOSS|Error reading)",
        "garbage_config": r"cannot load a checkpoint: its config is not valid JSON",
    }[how]
    assert re.search(reason, lines[0]), lines[0]
    if how == "missing":
        assert not run.exists()  # looking did not create it


def test_mjx_imports_without_the_warp_banner():
    code = "import envs.lite3, envs.randomize, lf2wb_jax.evaluate; print('imported')"
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "warp" not in (done.stdout + done.stderr).lower()
    assert done.stdout.strip() == "imported"  # other output is passed through


def test_installs_keep_the_export_extra_out_of_the_way():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = " ".join(meta["dependencies"])
    extras = meta["optional-dependencies"]
    assert "flatbuffers" in deps  # `export --format jax` works after `pip install -e .`
    assert not any("onnx" in d or "export" in d for d in extras["test"])
    assert any(d.startswith("jax2onnx") for d in extras["export"])
    readme = (ROOT / "README.md").read_text()
    assert "../shared" not in readme and "arXiv:2603.03138" in readme
    assert 'pip install -e ".[export]"' in readme
    test_command = re.search(r"^(pip install -e \"\.\[test\]\" && python -m pytest)", readme, re.M)
    assert test_command is not None
    # CI runs the README's command (pip through `python -m`, quietly).
    ci = [
        line.replace("python -m pip", "pip").replace(" -q ", " ")
        for line in (ROOT / ".ci" / "run").read_text().splitlines()
    ]
    assert test_command.group(1) in ci
