"""The GPU-machine scripts (benchmarks/*.sh) are never run by CI at full size; a syntax error or a
bad argument check there would cost a scarce device call. These checks run in seconds."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from benchmarks import run_summary

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((REPO / "benchmarks").glob("*.sh"))


def test_there_are_scripts_to_check():
    assert {p.name for p in SCRIPTS} >= {
        "gpu_train.sh",
        "memory_gpu.sh",
        "gpu_session.sh",
        "gpu_combo.sh",
    }


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_script_parses(script):
    out = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def _compare(tmp_path: Path, arms: str, **extra: str) -> subprocess.CompletedProcess:
    """`gpu_train.sh compare` with a `python3` on PATH that only records that it was called."""
    return _gpu_train(tmp_path, ["compare", "0.1"], ARMS=arms, **extra)


def _gpu_train(tmp_path: Path, args: list[str], **extra: str) -> subprocess.CompletedProcess:
    """`gpu_train.sh ARGS` with a `python3` on PATH that only records that it was called."""
    stub = tmp_path / "bin"
    stub.mkdir(exist_ok=True)
    (stub / "python3").write_text(f'#!/bin/sh\necho "$@" >> {tmp_path / "python3_calls"}\n')
    (stub / "python3").chmod(0o755)
    env = dict(
        os.environ,
        PRESET="tiny",
        OUT=str(tmp_path / "out"),
        RUNS=str(tmp_path / "r"),
        PATH=f"{stub}{os.pathsep}{os.environ['PATH']}",
        LF2WB_JAX_CACHE=str(tmp_path / "cache"),  # not this machine's own cache
        JAX_CACHE_ARCHIVE=str(tmp_path / "none.tgz"),
    )
    env.update(extra)
    return subprocess.run(
        ["bash", "benchmarks/gpu_train.sh", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    ("arms", "message"),
    [
        (" ", "ARMS is empty"),  # unset or empty ARMS means the default arms
        ("4096:64 feet=env.control.collision=feet", "'feet=env.control.collision=feet' is neither"),
        ("4096x64", "'4096x64' is neither"),
        ("8:2 8:2", "two arms have the same name: e8m2 e8m2"),
        ("a=--seed=1\na=--seed=2", "two arms have the same name"),  # arms on separate lines
        ("deltanet=--seed=1", "'deltanet' is reserved"),
    ],
)
def test_compare_rejects_bad_arms_before_installing_or_training(tmp_path, arms, message):
    out = _compare(tmp_path, arms)
    assert out.returncode == 2 and message in out.stderr, out.stderr
    # No python3 ran: neither the wheel check nor any training started.
    assert not (tmp_path / "python3_calls").exists()
    assert not any((tmp_path / "r").iterdir())


def test_compare_passes_an_arms_items_as_separate_arguments(tmp_path):
    """A tuple field's values follow its flag as their own items (tyro reads them so)."""
    _compare(tmp_path, "hind=--env.control.default-pose-hind,0,-0.75,1.3,--seed=3")
    calls = (tmp_path / "python3_calls").read_text().splitlines()
    trains = [c for c in calls if c.startswith("train.py")]
    assert len(trains) == 1, calls
    assert " --env.control.default-pose-hind 0 -0.75 1.3 --seed=3 " in f" {trains[0]} ", trains
    assert f"--run-dir {tmp_path / 'r' / 'hind'}" in trains[0]


def test_continue_from_an_arm_resumes_that_arm_as_the_run(tmp_path):
    """FROM=NAME makes a compare arm of this machine the run `continue` resumes; a missing arm,
    or FROM with `start`, stops before anything runs."""
    arm = tmp_path / "r" / "sharp"
    (arm / "checkpoints").mkdir(parents=True)  # an arm that crashed before its first save
    (tmp_path / "r" / "deltanet" / "checkpoints" / "5").mkdir(parents=True)
    for args, name in [
        (["continue", "0.1"], "sharp"),
        (["start", "0.1"], "sharp"),
        (["continue", "0.1"], "deltanet"),  # would delete itself
        (["continue", "0.1"], "../r/sharp"),
    ]:
        out = _gpu_train(tmp_path, args, FROM=name)
        assert out.returncode == 2 and f"FROM={name}" in out.stderr, out.stderr
    assert not (tmp_path / "python3_calls").exists()
    (arm / "checkpoints" / "22").mkdir(parents=True)
    (arm / "compact" / "22").mkdir(parents=True)
    (arm / "config.json").write_text("{}")
    (tmp_path / "r" / "deltanet" / "stale").write_text("")  # the run it replaces
    _gpu_train(tmp_path, ["continue", "0.1"], FROM="sharp")
    run = tmp_path / "r" / "deltanet"
    assert (run / "checkpoints" / "22").is_dir() and not (run / "stale").exists()
    trains = [c for c in (tmp_path / "python3_calls").read_text().splitlines() if "train.py" in c]
    assert len(trains) == 1 and f"--run-dir {run} " in trains[0] and "--resume" in trains[0]


def test_the_compilation_cache_goes_to_out_and_comes_back_from_a_carried_archive(tmp_path):
    """Every call leaves the machine's JAX cache in OUT (15 MiB parts); a carried archive fills
    an empty cache before anything compiles, and a warm machine's own cache is kept."""
    import tarfile

    cache = tmp_path / "cache"
    (cache / "sub").mkdir(parents=True)
    (cache / "sub" / "entry").write_bytes(os.urandom(1000))  # as XLA writes: binary, nested
    out = _compare(tmp_path, "a=--seed=1")  # the stub trains nothing, so pack fails: exit 1
    assert out.returncode == 1 and "saved the JAX compilation cache" in out.stdout, out.stderr
    parts = sorted((tmp_path / "out").glob("jax_cache.tgz.*"))
    assert [p.name for p in parts] == ["jax_cache.tgz.00"]
    archive = tmp_path / "carried.tgz"
    archive.write_bytes(b"".join(p.read_bytes() for p in parts))
    with tarfile.open(archive) as tar:
        assert "./sub/entry" in tar.getnames()
    fresh = tmp_path / "fresh"
    again = _compare(
        tmp_path, "a=--seed=1", LF2WB_JAX_CACHE=str(fresh), JAX_CACHE_ARCHIVE=str(archive)
    )
    assert "restored the JAX compilation cache" in again.stdout, again.stderr
    assert (fresh / "sub" / "entry").read_bytes() == (cache / "sub" / "entry").read_bytes()
    (cache / "sub" / "entry").write_bytes(b"newer")  # a warm machine: its own cache wins
    kept = _compare(tmp_path, "a=--seed=1", JAX_CACHE_ARCHIVE=str(archive))
    assert "restored" not in kept.stdout and (cache / "sub" / "entry").read_bytes() == b"newer"
    # A cache too large to carry is not saved: its parts would only take files from the call.
    (cache / "sub" / "entry").write_bytes(os.urandom(3 * 2**20))  # incompressible, 3 MiB
    big = _compare(tmp_path, "a=--seed=1", JAX_CACHE_MAX_MIB="1")
    assert "is 3 MiB, over JAX_CACHE_MAX_MIB=1: not saved" in big.stdout, big.stdout
    assert not list((tmp_path / "out").glob("jax_cache.tgz.*"))


def _memory_gpu(
    tmp_path: Path, parts: str | None, extra_env: dict[str, str] | None = None
) -> tuple[subprocess.CompletedProcess, list[str]]:
    """memory_gpu.sh from a scratch copy of the layout, with `python` stubbed to record its calls."""
    (tmp_path / "benchmarks").mkdir(exist_ok=True)
    script = tmp_path / "benchmarks" / "memory_gpu.sh"
    for name in ("memory_gpu.sh", "wheels.sh"):  # the script sources wheels.sh beside it
        (tmp_path / "benchmarks" / name).write_text((REPO / "benchmarks" / name).read_text())
    stub = tmp_path / "bin"
    stub.mkdir(exist_ok=True)
    calls = tmp_path / "python_calls"
    calls.unlink(missing_ok=True)  # this call's python runs only
    (stub / "python").write_text(
        f'#!/bin/sh\necho "$@ [$LF2WB_SEED_BATCHING] [PYTHONPATH=$PYTHONPATH]" >> {calls}\n'
    )
    (stub / "python").chmod(0o755)
    env = dict(os.environ, MEMORY_GPU_SIZE="tiny", PATH=f"{stub}{os.pathsep}{os.environ['PATH']}")
    env["LF2WB_WHEELS_READY"] = "1"  # the wheels' check has a test of its own (below)
    for name in ("MEMORY_GPU_PARTS", "MEMORY_GPU_SEED_BATCHING", "LF2WB_SEED_BATCHING"):
        env.pop(name, None)
    env.update(extra_env or {})
    if parts is not None:
        env["MEMORY_GPU_PARTS"] = parts
    out = subprocess.run(
        ["bash", str(script), str(tmp_path / "out")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    ran = [c.split()[0] for c in calls.read_text().splitlines()] if calls.exists() else []
    return out, [c for c in ran if c != "-c"]  # without the version line's `python -c`


def test_memory_gpu_rejects_an_unknown_part_before_running_anything(tmp_path):
    out, ran = _memory_gpu(tmp_path, "notebook01 notebook3")
    assert out.returncode == 2 and "unknown part 'notebook3'" in out.stderr, out.stderr
    assert ran == [] and not (tmp_path / "out").exists()


def _python3_stub(tmp_path: Path, pip_ok: bool, imports: bool) -> None:
    """`python3` for wheels.sh: `-m pip ...` exits per pip_ok, the import check per imports."""
    stub = tmp_path / "bin"
    stub.mkdir(exist_ok=True)
    check = "exit 0" if imports else "echo 'ModuleNotFoundError: No module named mujoco'; exit 1"
    pip = "exit 0" if pip_ok else "exit 1"
    body = f'#!/bin/sh\ncase "$1" in -m) {pip};; -c) {check};; esac\nexit 0\n'
    (stub / "python3").write_text(body)
    (stub / "python3").chmod(0o755)


def test_memory_gpu_installs_the_wheels_first_and_stops_when_they_do_not_import(tmp_path):
    """Session 29's probe ran without the carried wheels and died at `import mujoco`: the script
    now installs them into /tmp/site, puts it on the path, and runs no part if they fail."""
    check = {"LF2WB_WHEELS_READY": ""}  # the check on (the helper skips it by default)
    _python3_stub(tmp_path, pip_ok=True, imports=True)
    out, ran = _memory_gpu(tmp_path, "probe", check)
    assert out.returncode == 0 and ran == ["benchmarks/bench_memory_train.py"], out.stderr
    assert "PYTHONPATH=/tmp/site:" in (tmp_path / "python_calls").read_text()
    _python3_stub(tmp_path, pip_ok=False, imports=False)  # no wheels to install
    out, ran = _memory_gpu(tmp_path, "probe", check)
    assert out.returncode == 1 and ran == [], (out.stdout, out.stderr)
    _python3_stub(tmp_path, pip_ok=True, imports=False)  # installed, still not importing
    out, ran = _memory_gpu(tmp_path, "probe", check)
    assert out.returncode == 1 and ran == [], (out.stdout, out.stderr)
    said = "the carried wheels do not import (ModuleNotFoundError: No module named mujoco)"
    assert said in out.stderr
    # ... and in the log in OUT_DIR, which a device call brings back (its stderr may be cut).
    assert said in (tmp_path / "out" / "memory_gpu_log.txt").read_text()


def test_memory_gpu_parts_run_in_order_and_keep_the_estimators_notebook02_reuses(tmp_path):
    raw = tmp_path / "runs" / "memory_gpu"
    raw.mkdir(parents=True)
    (raw / "estimators.msgpack").write_text("from notebook 01")
    out, ran = _memory_gpu(tmp_path, "estimator notebook02")  # the order given does not matter
    assert out.returncode == 0, out.stderr
    # Notebook 02 before the cost table, whose 240 s limit would otherwise take its time.
    assert ran == ["notebooks/02_forgetting_and_overload.py", "benchmarks/bench_estimator.py"]
    assert (raw / "estimators.msgpack").exists()  # without notebook 01 the raw outputs stay
    out, ran = _memory_gpu(tmp_path, "estimator probe")  # the probe runs only when named, first
    assert out.returncode == 0, out.stderr
    assert ran == ["benchmarks/bench_memory_train.py", "benchmarks/bench_estimator.py"]
    _memory_gpu(tmp_path, "notebook02", {"MEMORY_GPU_SEED_BATCHING": "vmap"})
    assert "02_forgetting_and_overload.py [vmap]" in (tmp_path / "python_calls").read_text()
    out, ran = _memory_gpu(tmp_path, "notebook02", {"MEMORY_GPU_SEED_BATCHING": "mapped"})
    assert out.returncode == 2 and "unknown layout 'mapped'" in out.stderr and ran == []
    out, ran = _memory_gpu(tmp_path, None)  # the default: all three, a fresh benchmark
    assert out.returncode == 0, out.stderr
    assert ran == [
        "notebooks/01_backbones_terrain_memory.py",
        "notebooks/02_forgetting_and_overload.py",
        "benchmarks/bench_estimator.py",
    ]
    calls = (tmp_path / "python_calls").read_text()
    assert "01_backbones_terrain_memory.py [map]" in calls  # the notebooks' default seed layout
    assert not (raw / "estimators.msgpack").exists()


def test_run_summary_counts_this_calls_rows_and_survives_a_torn_line(tmp_path, capsys):
    """gpu_train.sh's one line per run: the rows after the iteration logged before the call."""
    rows = [
        {"iteration": i, "time/iteration_s": t, "time/compile_s": c}
        for i, t, c in [
            (1, 3.0, 90.0),
            (2, 3.1, 90.0),
            (3, 9.0, 21.0),
            (4, 3.4, 21.0),
            (5, 3.6, 21.0),
        ]
    ]
    text = "\n".join(map(json.dumps, rows)) + '\n\n{"iteration": 6, "time/itera'  # killed mid-write
    (tmp_path / "metrics.jsonl").write_text(text)
    assert [r["iteration"] for r in run_summary.read_rows(tmp_path / "metrics.jsonl")] == [
        1,
        2,
        3,
        4,
        5,
    ]
    # The first row of the call (its compile's iteration) is left out of the median.
    assert run_summary.main([str(tmp_path), "--since", "2"]) == 0
    assert capsys.readouterr().out == (
        f"{tmp_path.name}: iterations 3 -> 5 in this call (3), compile 21 s, "
        "median iteration 3.50 s\n"
    )
    run_summary.main([str(tmp_path), "--since", "5"])
    assert "no iterations after 5 in this call" in capsys.readouterr().out
    run_summary.main([str(tmp_path), "--last"])
    assert capsys.readouterr().out == "5\n"
    run_summary.main([str(tmp_path / "missing"), "--last"])  # a fresh arm: nothing before it
    assert capsys.readouterr().out == "0\n"
