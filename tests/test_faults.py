"""Faults a trainer must survive (issue 18): damaged checkpoints, SIGKILL at any moment (a save
included), a disk that fills or turns read-only while saving. CPU, the fake trainer."""

from __future__ import annotations

import errno
import os
import random
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from lf2wb_jax import checkpoint as ckpt
from lf2wb_jax import config as C
from lf2wb_jax import train as T
from lf2wb_jax.train import CHECKPOINT_DIR, COMPACT_DIR, load_policy, read_metrics, train
from tests.fixtures_train import fake_train_config

REPO = Path(__file__).resolve().parents[1]


def _run(fake_trainer, run_dir, **overrides) -> Path:
    """A fake run (4 iterations, both kinds of checkpoint at 2 and 4 unless overridden)."""
    return train(fake_train_config(run_dir, **overrides), trainer=fake_trainer)


def _resume(fake_trainer, run_dir, **overrides) -> Path:
    cfg = C.apply_overrides(fake_train_config(run_dir, **overrides), {"run.resume": True})
    return train(cfg, trainer=fake_trainer)


def _truncate(step_dir: Path, item: str) -> None:
    """Every data file of one item of a checkpoint cut to a third (a copy cut short)."""
    files = [f for f in (step_dir / item).rglob("d/*") if f.is_file()]
    assert files, step_dir / item
    for f in files:
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])


def _iterations(run_dir) -> list[int]:
    return [int(r["iteration"]) for r in read_metrics(run_dir)]


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err[:3000]  # no traceback, no Orbax / asyncio log flood
    return lines[0]


def _no_orbax_logs(caplog) -> None:
    """Nothing of Orbax's logging (through absl, asyncio) got out; pytest's log capture, not
    stderr, would have received it."""
    leaked = [r for r in caplog.records if r.name in ("absl", "asyncio")]
    assert not leaked, [r.getMessage()[:300] for r in leaked[:3]]


# ----------------------------------------------------------------------------------------------
# Damaged checkpoints
# ----------------------------------------------------------------------------------------------


def test_resume_passes_over_a_damaged_checkpoint_in_one_line(fake_trainer, tmp_path, capfd, caplog):
    run = _run(fake_trainer, tmp_path / "a")
    _truncate(run / CHECKPOINT_DIR / "4", "state")
    capfd.readouterr()
    _resume(fake_trainer, run, **{"run.iterations": 6})
    out, err = capfd.readouterr()
    line = _one_line(err)
    assert f"checkpoint {run / CHECKPOINT_DIR / '4'} is damaged" in line, line
    assert "OUT_OF_RANGE" in line and "(moved to 4.damaged)" in line, line
    assert f"resuming from the compact checkpoint {run / COMPACT_DIR / '4'}" in out
    assert _iterations(run) == [1, 2, 3, 4, 5, 6]
    # Both kinds of step 4 damaged: back to the full step 2, and step 4 is saved afresh.
    run = _run(fake_trainer, tmp_path / "b")
    _truncate(run / CHECKPOINT_DIR / "4", "state")
    _truncate(run / COMPACT_DIR / "4", "compact")
    capfd.readouterr()
    _resume(fake_trainer, run, **{"run.iterations": 6})
    out, err = capfd.readouterr()
    assert len(err.strip().splitlines()) == 2, err[:3000]
    assert f"resuming from the checkpoint {run / CHECKPOINT_DIR / '2'} (bit-exact)" in out
    assert ckpt.all_steps(run / CHECKPOINT_DIR) == [6, 4, 2]
    assert (run / CHECKPOINT_DIR / "4.damaged").is_dir()  # kept for a look
    assert _iterations(run) == [1, 2, 3, 4, 5, 6]
    _no_orbax_logs(caplog)


def test_resume_names_a_checkpoint_of_an_older_state_layout(fake_trainer, tmp_path, capfd):
    """A full checkpoint written before a state leaf was added (session 29's env counter) is
    passed over in one line that says so, not as damage, and the run resumes from its compact
    checkpoint; the real state's leaf names match what Orbax saved (no false 'older layout')."""
    run = _run(fake_trainer, tmp_path / "a")
    target = T._state_target(fake_trainer, jax.random.PRNGKey(0))
    manager = ckpt.open_manager(run / CHECKPOINT_DIR, max_to_keep=None)
    assert ckpt._missing_leaves(manager, 4, target) == []
    manager.close()

    real = ckpt.restore

    def restore(directory, abstract, *args, **kwargs):  # a state layout with one leaf more
        grown = abstract._replace(rng={"rng": abstract.rng, "added": abstract.rng})
        return real(directory, grown, *args, **kwargs)

    capfd.readouterr()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ckpt, "restore", restore)
        _resume(fake_trainer, run, **{"run.iterations": 6})
    out, err = capfd.readouterr()
    line = _one_line(err)
    assert "was written by an older layout of the training state" in line, line
    assert "rng.added" in line and "damaged or unreadable" not in line, line
    assert f"resuming from the compact checkpoint {run / COMPACT_DIR / '4'}" in out
    assert _iterations(run) == [1, 2, 3, 4, 5, 6]


def test_resume_stops_in_one_line_when_no_checkpoint_restores(
    fake_trainer, tmp_path, capfd, monkeypatch
):
    run = _run(fake_trainer, tmp_path / "run")
    for step in ("2", "4"):
        _truncate(run / CHECKPOINT_DIR / step, "state")
        _truncate(run / COMPACT_DIR / step, "compact")
    monkeypatch.setattr(T, "build_trainer", lambda cfg: fake_trainer)
    capfd.readouterr()
    with pytest.raises(SystemExit) as exit_:
        T.main(["--preset", "tiny", "--run-dir", str(run), "--resume", "--run.iterations", "6"])
    line = _one_line(capfd.readouterr().err)
    assert exit_.value.code == 2
    assert line.startswith(f"train.py: error: --resume: none of the 4 checkpoints in {run}"), line
    assert f"the newest: checkpoint {run / CHECKPOINT_DIR / '4'} is damaged" in line, line


def test_garbage_in_a_config_names_the_file(fake_trainer, tmp_path, capfd, caplog):
    from lf2wb_jax.cli import describe_error

    run = _run(fake_trainer, tmp_path / "run")
    file = run / CHECKPOINT_DIR / "4" / "config" / "metadata"
    file.write_text("garbage{")
    with pytest.raises(ckpt.DamagedCheckpointError) as err:
        load_policy(run / CHECKPOINT_DIR / "4")  # a step named: no fallback
    assert f"its config {file} is not valid JSON" in str(err.value)
    assert "\n" not in str(err.value)
    assert str(file) in describe_error(err.value)  # the command lines' one-line summary
    capfd.readouterr()
    _resume(fake_trainer, run, **{"run.iterations": 6})
    out, errs = capfd.readouterr()
    assert str(file) in _one_line(errs)
    assert f"resuming from the compact checkpoint {run / COMPACT_DIR / '4'}" in out
    # Garbage in Orbax's own step metadata is logged by Orbax, not raised: held back.
    (run / CHECKPOINT_DIR / "6" / "_CHECKPOINT_METADATA").write_text("garbage{")
    capfd.readouterr()
    assert ckpt.all_steps(run / CHECKPOINT_DIR) == [6, 2]
    assert load_policy(run).step == 6 and capfd.readouterr().err == ""
    _no_orbax_logs(caplog)
    # Valid JSON that is no config at all is damage too, named as such.
    file = run / CHECKPOINT_DIR / "6" / "config" / "metadata"
    file.write_text("[1, 2]")
    with pytest.raises(ckpt.DamagedCheckpointError, match=re.escape(f"its config {file} holds")):
        ckpt.read_config(run / CHECKPOINT_DIR, 6)


def test_load_policy_falls_back_or_names_the_directory(fake_trainer, tmp_path, capfd, caplog):
    run = _run(fake_trainer, tmp_path / "run")
    _truncate(run / CHECKPOINT_DIR / "4", "policy")
    capfd.readouterr()
    policy = load_policy(run)
    assert policy.step == 4 and policy.path == run / COMPACT_DIR
    assert f"checkpoint {run / CHECKPOINT_DIR / '4'} is damaged" in _one_line(
        capfd.readouterr().err
    )
    with pytest.raises(ckpt.DamagedCheckpointError) as err:
        load_policy(run / CHECKPOINT_DIR / "4")
    text = str(err.value)
    assert text.startswith(f"checkpoint {run / CHECKPOINT_DIR / '4'} is damaged or unreadable")
    assert "\n" not in text and "TensorStore" not in text and len(text) < 600, text
    for step in ("2", "4"):
        _truncate(run / CHECKPOINT_DIR / step, "policy")
        _truncate(run / COMPACT_DIR / step, "compact")
    with pytest.raises(
        ckpt.DamagedCheckpointError, match=r"none of the 4 checkpoints in .* can be read"
    ):
        load_policy(run)
    # A damaged state item does not stop loading the policy item beside it.
    run = _run(fake_trainer, tmp_path / "state_only")
    (run / CHECKPOINT_DIR / "4" / "state" / "_METADATA").write_text("{")
    capfd.readouterr()
    policy = load_policy(run)
    assert policy.step == 4 and policy.path == run / CHECKPOINT_DIR
    assert capfd.readouterr().err == ""
    _no_orbax_logs(caplog)


# ----------------------------------------------------------------------------------------------
# A disk that fills, a run directory that turns read-only
# ----------------------------------------------------------------------------------------------


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _check_intact_and_resumable(fake_trainer, run: Path, compact: tuple = (2,)) -> None:
    """Step 2 is the newest full checkpoint; a resume completes the run."""
    assert ckpt.latest_step(run / CHECKPOINT_DIR) == 2
    assert ckpt.latest_step(run / COMPACT_DIR) in compact
    _resume(fake_trainer, run, **{"run.iterations": 6})
    assert _iterations(run) == [1, 2, 3, 4, 5, 6]


def test_a_full_disk_while_saving_is_one_line_and_keeps_the_previous_checkpoint(
    fake_trainer, tmp_path, capfd, caplog, monkeypatch
):
    # The second save refuses at once (the command line: one line, exit code 1).
    run = tmp_path / "sync"
    real_save, calls = ckpt.save, []

    def save(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            _no_space()
        real_save(*args, **kwargs)

    monkeypatch.setattr(ckpt, "save", save)
    monkeypatch.setattr(T, "build_trainer", lambda cfg: fake_trainer)
    argv = ["--preset", "tiny", "--run-dir", str(run), "--run.iterations", "6"]
    argv += ["--run.checkpoint-every", "2", "--run.no-progress"]
    capfd.readouterr()
    with pytest.raises(SystemExit) as exit_:
        T.main(argv)
    line = _one_line(capfd.readouterr().err)
    assert exit_.value.code == 1
    assert line.startswith(f"train.py: stopped: could not save checkpoint 4 in {run}"), line
    assert "No space left on device" in line and "step 2, is intact" in line, line
    monkeypatch.setattr(ckpt, "save", real_save)
    _check_intact_and_resumable(fake_trainer, run)

    # The disk fills while Orbax writes in the background (here: its final rename fails).
    run = tmp_path / "async"
    renamer = ocp.path.atomicity.AtomicRenameTemporaryPath
    real_finalize = renamer.finalize

    async def finalize(self, *args, **kwargs):
        if str(self.get_final()) == str((run / CHECKPOINT_DIR / "4").absolute()):
            _no_space()
        return await real_finalize(self, *args, **kwargs)

    monkeypatch.setattr(renamer, "finalize", finalize)
    capfd.readouterr()
    with pytest.raises(ckpt.CheckpointWriteError) as err:
        _run(fake_trainer, run, **{"run.iterations": 6})
    assert "could not save checkpoint 4" in str(err.value) and "\n" not in str(err.value)
    assert capfd.readouterr().err == ""
    _no_orbax_logs(caplog)  # Orbax's own error logs of the failure held back
    monkeypatch.setattr(renamer, "finalize", real_finalize)
    _check_intact_and_resumable(fake_trainer, run, compact=(2, 4))  # compact 4 was not stopped


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_run_dir_turned_read_only_while_saving_keeps_the_previous_checkpoint(
    fake_trainer, tmp_path, monkeypatch
):
    run = tmp_path / "run"
    real_start, calls = T._Checkpoints.start, []

    def start(self, step, state):
        calls.append(step)
        if len(calls) == 2:
            for d, _, _ in os.walk(run):
                os.chmod(d, 0o555)
        real_start(self, step, state)

    monkeypatch.setattr(T._Checkpoints, "start", start)
    try:
        with pytest.raises(ckpt.CheckpointWriteError, match="step 2, is intact") as err:
            _run(fake_trainer, run, **{"run.iterations": 6})
        assert "\n" not in str(err.value)
    finally:
        for d, _, _ in os.walk(run):
            os.chmod(d, 0o755)
    monkeypatch.setattr(T._Checkpoints, "start", real_start)
    _check_intact_and_resumable(fake_trainer, run)


# `python train.py` on the fake trainer, in a subprocess, with the run dir turning read-only
# once step 2 is down: Orbax cannot make step 4's directory (as root, too).
_READ_ONLY = textwrap.dedent(
    """
    import errno, sys
    import orbax.checkpoint as ocp
    from lf2wb_jax import ppo
    from lf2wb_jax import train as T
    from lf2wb_jax.jax_setup import enable_compilation_cache
    from tests.fixtures_train import fake_train_config, make_fake
    enable_compilation_cache()
    cfg = fake_train_config(sys.argv[1])
    env, est, ac = make_fake(cfg.ppo.num_envs)
    trainer = T.build_trainer(cfg, env=env, local_env=env, nets=ppo.Networks(est, ac))
    T.build_trainer = lambda cfg: trainer
    renamer = ocp.path.atomicity.AtomicRenameTemporaryPath
    real_create = renamer.create
    async def create(self):
        if str(self.get_final()).endswith("/4"):
            raise OSError(errno.EROFS, "Read-only file system", str(self.get()))
        return await real_create(self)
    renamer.create = create
    T.main(["--preset", "tiny", "--run-dir", sys.argv[1], "--run.iterations", "6",
            "--run.checkpoint-every", "2", "--run.no-progress"])
    """
)


def test_a_read_only_run_dir_stops_train_py_at_once_in_one_line(tmp_path):
    run = tmp_path / "run"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.monotonic()
    # Within the timeout: no writer thread of Orbax left waiting for the directory (5 minutes).
    done = subprocess.run(
        [sys.executable, "-c", _READ_ONLY, str(run)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    line = _one_line(done.stderr)
    assert done.returncode == 1, done.stdout[-3000:] + done.stderr[-3000:]
    assert line.startswith(f"train.py: stopped: could not save checkpoint 4 in {run}"), line
    assert "Read-only file system" in line and "step 2, is intact" in line, line
    assert ckpt.latest_step(run / CHECKPOINT_DIR) == ckpt.latest_step(run / COMPACT_DIR) == 2
    assert time.monotonic() - t0 < 60


def test_a_full_disk_at_resume_leaves_the_log_and_the_config_whole(
    fake_trainer, tmp_path, monkeypatch
):
    run = _run(fake_trainer, tmp_path / "run")
    real_write_text = Path.write_text
    # The rewrite of config.json, then (next in a resume) of metrics.jsonl, stops half-way.
    for name, unchanged in (
        ("config", (T.CONFIG_FILE, T.METRICS_FILE)),
        ("metrics", (T.METRICS_FILE,)),
    ):
        before = {f: (run / f).read_bytes() for f in unchanged}

        def write_text(self, data, *args, _name=name, **kwargs):
            if self.name.lstrip(".").startswith(f"{_name}."):  # the file or a copy aside
                real_write_text(self, data[: len(data) // 2], *args, **kwargs)
                _no_space()
            return real_write_text(self, data, *args, **kwargs)

        monkeypatch.setattr(Path, "write_text", write_text)
        with pytest.raises(OSError, match="No space left"):
            _resume(fake_trainer, run, **{"run.iterations": 6})
        monkeypatch.setattr(Path, "write_text", real_write_text)
        assert {f: (run / f).read_bytes() for f in unchanged} == before, name
    assert [p.name for p in run.iterdir() if p.name.startswith(".")] == []  # no leftovers


def test_a_metrics_row_torn_by_a_kill_is_dropped(fake_trainer, tmp_path):
    run = _run(fake_trainer, tmp_path / "run")
    with (run / T.METRICS_FILE).open("a") as f:
        f.write('{"iteration": 5, "loss/tot')  # killed in the middle of a row
    assert _iterations(run) == [1, 2, 3, 4]
    _resume(fake_trainer, run, **{"run.iterations": 6})
    assert _iterations(run) == [1, 2, 3, 4, 5, 6]


# ----------------------------------------------------------------------------------------------
# SIGKILL
# ----------------------------------------------------------------------------------------------

# A fake run of 12 iterations (checkpoints every 2, 2 kept) in a subprocess that SIGKILLs itself
# at argv[3]: "save:N" right after its N-th full save started (the files being written),
# "rename:DIR/STEP" when Orbax is about to rename that finished checkpoint into place,
# "row:N" right after metrics row N is written, on a slow disk (each checkpoint's last rename
# 0.5 s late);
# "none" runs on (the test may kill it from outside).
_KILLABLE = textwrap.dedent(
    """
    import os, signal, sys, time
    from pathlib import Path
    import orbax.checkpoint as ocp
    from lf2wb_jax import checkpoint as ckpt
    from lf2wb_jax import ppo
    from lf2wb_jax import train as T
    from lf2wb_jax.config import apply_overrides
    from lf2wb_jax.jax_setup import enable_compilation_cache
    from tests.fixtures_train import fake_train_config, make_fake
    enable_compilation_cache()
    run_dir, resume = sys.argv[1], sys.argv[2] == "resume"
    how, _, arg = sys.argv[3].partition(":")
    cfg = fake_train_config(run_dir, **{"run.iterations": 12, "run.keep_checkpoints": 2})
    cfg = apply_overrides(cfg, {"run.resume": resume})
    root = str(Path(run_dir).absolute())
    die = lambda: os.kill(os.getpid(), signal.SIGKILL)
    if how == "save":
        real_save, calls = ckpt.save, []
        def save(*args, **kwargs):
            real_save(*args, **kwargs)
            calls.append(1)
            if len(calls) == int(arg):
                die()
        ckpt.save = save
    renamer = ocp.path.atomicity.AtomicRenameTemporaryPath
    real_finalize = renamer.finalize
    async def finalize(self, *args, **kwargs):
        final = self.get_final()
        if how == "rename" and str(final) == f"{root}/{arg}":
            die()
        if how == "row" and str(final.parent.parent) == root:
            time.sleep(0.5)
        return await real_finalize(self, *args, **kwargs)
    renamer.finalize = finalize
    real_write = T.MetricsLog.write
    def write(self, row):
        real_write(self, row)
        if how == "row" and row["iteration"] == int(arg):
            die()
    T.MetricsLog.write = write
    env, est, ac = make_fake(cfg.ppo.num_envs)
    trainer = T.build_trainer(cfg, env=env, local_env=env, nets=ppo.Networks(est, ac))
    T.train(cfg, trainer=trainer)
    """
)
_EVERY, _TOTAL = 2, 12  # the child's run.checkpoint_every and run.iterations
_RESUMED = re.compile(r"resuming from the (compact )?checkpoint (\S+)/(\d+)")


def _start(run: Path, resume: bool, kill: str) -> subprocess.Popen:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    argv = [sys.executable, "-c", _KILLABLE, str(run), "resume" if resume else "fresh", kill]
    return subprocess.Popen(
        argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _kill_when(proc: subprocess.Popen, ready, delay: float = 0.0) -> None:
    """SIGKILL `proc` `delay` s after `ready()` first holds (unless it ended before)."""
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if ready():
            time.sleep(delay)
            proc.kill()
            return
        time.sleep(0.001)


def _finish(proc: subprocess.Popen) -> tuple[str, str]:
    out, err = proc.communicate(timeout=120)
    assert proc.returncode in (0, -9), out[-3000:] + err[-3000:]
    return out, err


def _last_row(run: Path) -> int:
    rows = _iterations(run) if (run / T.METRICS_FILE).exists() else []
    return rows[-1] if rows else 0


def _check_resumed(out: str, err: str, logged: int) -> tuple[int, bool]:
    """(step, compact) a resume started from: a complete checkpoint (none skipped as damaged),
    at most checkpoint_every logged iterations back."""
    assert "skipped" not in err and "Traceback" not in err, err[-3000:]
    found = _RESUMED.search(out)
    assert found is not None, out[-3000:] + err[-3000:]
    step = int(found.group(3))
    assert logged - _EVERY <= step <= logged, (logged, step)
    return step, found.group(1) is not None


def _resume_in_process(fake_trainer, run: Path, capfd) -> tuple[int, bool]:
    logged = _last_row(run)
    capfd.readouterr()
    _resume(fake_trainer, run, **{"run.iterations": _TOTAL, "run.keep_checkpoints": 2})
    return _check_resumed(*capfd.readouterr(), logged)


def _check_complete(run: Path) -> None:
    assert _iterations(run) == list(range(1, _TOTAL + 1))  # each once, in order
    assert ckpt.latest_step(run / CHECKPOINT_DIR) == ckpt.latest_step(run / COMPACT_DIR) == _TOTAL


def test_sigkill_inside_saves_resumes_from_a_complete_checkpoint(fake_trainer, tmp_path, capfd):
    """Killed while a save writes, just before one is renamed into place, and on a slow disk
    right after an iteration is logged: each resume starts from a complete checkpoint at most
    checkpoint_every iterations back, and the run ends as one never killed would."""
    run = tmp_path / "run"
    proc = _start(run, False, "save:2")  # the full save of step 4 under way
    _finish(proc)
    assert proc.returncode == -9 and _last_row(run) == 4
    logged = _last_row(run)
    proc = _start(run, True, "rename:compact/6")  # written, not yet renamed
    out, err = _finish(proc)
    assert proc.returncode == -9
    assert _check_resumed(out, err, logged) == (2, False)
    logged = _last_row(run)
    proc = _start(run, True, "row:9")  # with step 8 still being written (a slow disk)
    out, err = _finish(proc)
    assert proc.returncode == -9
    step, compact = _check_resumed(out, err, logged)
    assert step in (4, 6) and not compact  # full 6 renamed before the kill, or not yet
    assert _resume_in_process(fake_trainer, run, capfd) == (8, False)
    _check_complete(run)
    # Every resume was from a full checkpoint, so bit-exactly the uninterrupted run.
    straight = _run(fake_trainer, tmp_path / "straight", **{"run.iterations": _TOTAL})
    a = ckpt.restore_policy(straight / CHECKPOINT_DIR)
    b = ckpt.restore_policy(run / CHECKPOINT_DIR)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    losses = [[r["loss/total"] for r in read_metrics(d)] for d in (straight, run)]
    assert losses[0] == losses[1]


def test_sigkill_at_random_moments_loses_at_most_checkpoint_every(fake_trainer, tmp_path, capfd):
    rng = random.Random(18)
    run = tmp_path / "run"

    def saving() -> set[str]:
        dirs = [run / CHECKPOINT_DIR, run / COMPACT_DIR]
        return {
            f"{d}/{p.name}" for d in dirs for p in d.iterdir() if ".orbax-checkpoint-tmp" in p.name
        }

    # Seeded random moments once a checkpoint is complete (row 3 logged: step 2 is on disk) ...
    proc = _start(run, False, "none")
    _kill_when(proc, lambda: _last_row(run) >= 3, delay=rng.uniform(0.0, 0.8))
    _finish(proc)
    for kill in ("random", "saving"):
        logged, left = _last_row(run), saving()
        proc = _start(run, True, "none")
        if kill == "random":  # ... once the resumed run is past where the last one stopped,
            _kill_when(proc, lambda n=logged: _last_row(run) > n, delay=rng.uniform(0.0, 0.8))
        else:  # ... and the instant a new save's temporary directory appears.
            _kill_when(proc, lambda old=left: bool(saving() - old))
        out, err = _finish(proc)
        _check_resumed(out, err, logged)
        if proc.returncode == 0:  # the kill came too late: the run had ended
            break
    else:
        _resume_in_process(fake_trainer, run, capfd)
    _check_complete(run)
