"""The training loop around the jitted update, and the `train.py` command line.

    from lf2wb_jax.config import make_config
    from lf2wb_jax.train import train, load_policy, read_metrics
    run_dir = train(make_config("tiny"))          # -> Path of the run directory
    rows = read_metrics(run_dir)                  # the JSONL scalars, one dict per iteration
    policy = load_policy(run_dir)                 # config, params, normaliser, networks

A run directory holds `config.json` (the resolved config), `metrics.jsonl`, `tb/` (TensorBoard),
`checkpoints/` (Orbax: the whole TrainState + the config, saved atomically) and `compact/` (the
compact checkpoints: everything but the env state, small enough to carry to another machine;
see lf2wb_jax/checkpoint.py). `--resume` continues from whichever of the two is newer.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import functools
import json
import math
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.lite3 import ControlConfig
from lf2wb_jax import action_map, ppo
from lf2wb_jax import checkpoint as ckpt
from lf2wb_jax.config import TrainConfig, from_dict, parse_args, save_config, to_dict
from lf2wb_jax.jax_setup import device_description
from lf2wb_jax.normalizer import NormaliserState, normalise
from lf2wb_jax.sharding import initialize_distributed, is_main_process, make_mesh

CHECKPOINT_DIR = "checkpoints"
COMPACT_DIR = "compact"
METRICS_FILE = "metrics.jsonl"
HISTORY_FILE = "history.jsonl"  # the metrics of the runs a warm-started run descends from
DEVICES_PREFIX = "devices: "  # the log line naming the machine (benchmarks read it back)
CONFIG_FILE = "config.json"


class TrainingDiverged(RuntimeError):
    """A loss, the parameters or the physics became non-finite (NaN / inf)."""


FAST_COMPILE_OPTIONS = {
    "xla_backend_optimization_level": 0,
    "xla_llvm_disable_expensive_passes": True,
}


class Trainer(NamedTuple):
    """The built pieces of a run; reusable across `train` calls (compiled once, on first use)."""

    cfg: TrainConfig
    env: Any  # the batched training env over all num_envs (reset)
    nets: ppo.Networks
    mesh: jax.sharding.Mesh
    init_fn: Callable[[jax.Array], ppo.TrainState]  # jitted
    update_fn: Callable[[ppo.TrainState], tuple[ppo.TrainState, dict]]  # jitted, sharded
    compiled: dict  # memo of AOT-compiled executables (see `compile_update`)

    @property
    def compiler_options(self) -> dict[str, Any] | None:
        """XLA options for this run's compiles (fast, unoptimised code with run.fast_compile)."""
        return dict(FAST_COMPILE_OPTIONS) if self.cfg.run.fast_compile else None

    def init(self, rng: jax.Array) -> ppo.TrainState:
        """A fresh TrainState (compiled once per Trainer)."""
        if "init" not in self.compiled:
            self.compiled["init"] = self.init_fn.lower(rng).compile(self.compiler_options)
        return self.compiled["init"](rng)

    def compile_update(self, state: ppo.TrainState) -> Callable:
        """The AOT-compiled update for states shaped like `state` (compiled once per Trainer)."""
        if "update" not in self.compiled:
            self.compiled["update"] = self.update_fn.lower(state).compile(self.compiler_options)
        return self.compiled["update"]


# ----------------------------------------------------------------------------------------------
# Building
# ----------------------------------------------------------------------------------------------


def build_networks(cfg: TrainConfig, action_size: int) -> ppo.Networks:
    """The estimator and actor-critic objects the config describes."""
    from networks.actor_critic import ActorCritic
    from networks.estimator import Estimator

    if cfg.policy.num_actions != action_size:
        raise ValueError(
            f"policy.num_actions={cfg.policy.num_actions} but the env has {action_size} actions"
        )
    return ppo.Networks(estimator=Estimator(cfg.estimator), actor_critic=ActorCritic(cfg.policy))


def build_envs(cfg: TrainConfig, num_shards: int) -> tuple[Any, Any]:
    """(env over all num_envs for reset, env over one device's share for step)."""
    from envs import registry
    from envs.wrappers import wrap_for_training

    base = registry.make(cfg.run.env_name, config=cfg.env)
    n = cfg.ppo.num_envs
    return wrap_for_training(base, n), wrap_for_training(base, n // num_shards)


def ppo_config(cfg: TrainConfig) -> ppo.PPOConfig:
    """The PPO config the trainer runs: `ppo.action_bound` None becomes the env's action clip."""
    if cfg.ppo.action_bound is not None:
        return cfg.ppo
    return dataclasses.replace(cfg.ppo, action_bound=float(cfg.env.control.action_clip))


def build_trainer(
    cfg: TrainConfig,
    env: Any | None = None,
    local_env: Any | None = None,
    nets: ppo.Networks | None = None,
    mesh: jax.sharding.Mesh | None = None,
    donate: bool = True,
) -> Trainer:
    """Make the env, networks, mesh and the jitted init/update (nothing is compiled yet).

    `env`/`local_env`/`nets` replace the config's own (tests use a small fake env).
    """
    mesh = mesh if mesh is not None else make_mesh(cfg.run.num_devices)
    num_shards = mesh.shape[ppo.ENV_AXIS]
    if cfg.ppo.num_envs % (num_shards * cfg.ppo.num_minibatches):
        raise ValueError(
            f"ppo.num_envs={cfg.ppo.num_envs} must be divisible by devices x minibatches "
            f"= {num_shards} x {cfg.ppo.num_minibatches}"
        )
    if env is None:
        env, local_env = build_envs(cfg, num_shards)
    if nets is None:
        nets = build_networks(cfg, env.action_size)
    init_fn, update_fn = ppo.make_train_step(
        ppo_config(cfg),
        env,
        nets.estimator,
        nets.actor_critic,
        mesh=mesh,
        donate=donate,
        local_env=local_env,
    )
    return Trainer(cfg, env, nets, mesh, init_fn, update_fn, {})


# ----------------------------------------------------------------------------------------------
# Logging
# ----------------------------------------------------------------------------------------------


class MetricsLog:
    """JSONL rows (always) + TensorBoard scalars (optional), written by the main process only."""

    def __init__(self, run_dir: Path, tensorboard: bool, start_iteration: int) -> None:
        self.path = run_dir / METRICS_FILE
        self.enabled = is_main_process()
        self._tb = None
        if not self.enabled:
            return
        _truncate_jsonl(self.path, start_iteration)
        self._file = self.path.open("a")
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(run_dir / "tb"), purge_step=start_iteration + 1)

    def write(self, row: dict[str, float]) -> None:
        """Append one row (must contain "iteration")."""
        if not self.enabled:
            return
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        if self._tb is not None:
            step = int(row["iteration"])
            for key, value in row.items():
                if key != "iteration":
                    self._tb.add_scalar(key, value, step)

    def close(self) -> None:
        """Flush and close the files."""
        if not self.enabled:
            return
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def _truncate_jsonl(path: Path, keep_up_to: int) -> None:
    """Drop rows after `keep_up_to` (work a resume will redo, so the log has no duplicates)."""
    if not path.exists():
        return
    kept = [r for r in _jsonl_rows(path.read_text()) if r.get("iteration", 0) <= keep_up_to]
    # Written aside and renamed: a kill or a full disk mid-write leaves the old log whole.
    _replace_file(path, lambda tmp: tmp.write_text("".join(json.dumps(r) + "\n" for r in kept)))


def _jsonl_rows(text: str) -> list[dict[str, Any]]:
    """The rows of a JSONL text; a torn last line (the process killed mid-write) is dropped."""
    lines = [line for line in text.splitlines() if line.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i < len(lines) - 1:
                raise
    return rows


def _replace_file(path: Path, write: Callable[[Path], Any]) -> None:
    """`write(tmp)` next to `path`, then rename it over `path` (atomic on POSIX)."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def read_metrics(run_dir: str | Path) -> list[dict[str, float]]:
    """The JSONL scalars of a run, one dict per logged iteration."""
    return _jsonl_rows((Path(run_dir) / METRICS_FILE).read_text())


def read_history(run_dir: str | Path) -> list[dict[str, float]]:
    """A run's metrics after those of the runs it was warm-started from (`--init-from`, in
    order), each row tagged with its stage index under `curves.STAGE_KEY`."""
    from lf2wb_jax.curves import STAGE_KEY

    path = Path(run_dir) / HISTORY_FILE
    before = _jsonl_rows(path.read_text()) if path.is_file() else []
    stage = int(before[-1][STAGE_KEY]) + 1 if before else 0
    return before + [{**r, STAGE_KEY: stage} for r in read_metrics(run_dir)]


def _record_history(run_dir: Path, directory: Path, step: int) -> None:
    """Write into `run_dir`, atomically, the history of the run whose checkpoint `directory`
    (its checkpoints/ or compact/) at `step` a warm start read: that run's history and its
    metrics up to `step` (rows logged after the checkpoint are not part of what was loaded).
    Nothing when the checkpoint is not inside a run directory with metrics."""
    from lf2wb_jax.curves import STAGE_KEY

    source = directory.parent
    if directory.name not in (CHECKPOINT_DIR, COMPACT_DIR) or not (source / METRICS_FILE).is_file():
        return
    rows = read_history(source)
    own = rows[-1][STAGE_KEY] if rows else 0  # the source's own rows are its last stage
    rows = [r for r in rows if r[STAGE_KEY] < own or r.get("iteration", 0) <= step]
    text = "".join(json.dumps(r) + "\n" for r in rows)
    _replace_file(run_dir / HISTORY_FILE, lambda tmp: tmp.write_text(text))


def check_finite(metrics: dict[str, float], iteration: int) -> None:
    """Raise TrainingDiverged naming the first non-finite loss / parameter / physics quantity."""
    for key in ("env/physics_finite", "params/finite"):
        if key in metrics and metrics[key] < 1.0:
            what = "the physics (obs or reward)" if key.startswith("env") else "the parameters"
            raise TrainingDiverged(
                f"iteration {iteration}: NaN/inf in {what} ({key}={metrics[key]})"
            )
    for key, value in metrics.items():
        if not math.isfinite(value):
            raise TrainingDiverged(f"iteration {iteration}: {key} is {value}")


# ----------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------


def resolve_run_dir(cfg: TrainConfig) -> Path:
    """The run directory: cfg.run.run_dir, or runs/<date>-<time>-<backbone>-s<seed>."""
    if cfg.run.run_dir:
        return Path(cfg.run.run_dir)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{cfg.backbone}-s{cfg.run.seed}"


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Treat SIGTERM (a kill from a scheduler) like Ctrl-C, so the same clean exit runs."""

    def _raise(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, _raise)
    except ValueError:  # not the main thread (e.g. a notebook worker): nothing to install
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _scalars(metrics: dict[str, jax.Array]) -> dict[str, float]:
    return {k: float(v) for k, v in jax.device_get(metrics).items()}


class ResumePoint(NamedTuple):
    """Where a resume continues from: the checkpoint directory, its step, and its kind."""

    directory: Path
    step: int
    compact: bool


def _resume_points(run_dir: Path) -> list[ResumePoint]:
    """The complete checkpoints of a run, newest first; full before compact at one step
    (bit-exact)."""
    points = [
        ResumePoint(run_dir / name, step, compact)
        for name, compact in ((CHECKPOINT_DIR, False), (COMPACT_DIR, True))
        for step in ckpt.all_steps(run_dir / name)
    ]
    return sorted(points, key=lambda p: (-p.step, p.compact))


def _resume_point(run_dir: Path) -> ResumePoint | None:
    """The newest complete checkpoint of a run, full or compact (full wins a tie: bit-exact)."""
    points = _resume_points(run_dir)
    return points[0] if points else None


def _prepare_run_dir(
    cfg: TrainConfig, run_dir: Path
) -> tuple[list[ResumePoint], list[ckpt.DamagedCheckpointError]]:
    """Check resume / fresh-start rules before anything is compiled.

    Returns the checkpoints to try resuming from, newest first (none for a fresh start), the
    first with its config checked, and the newer ones whose config could not be read.
    """
    points = _resume_points(run_dir)
    if cfg.run.resume:
        if not points:
            raise FileNotFoundError(
                f"--resume: no complete checkpoint in {run_dir / CHECKPOINT_DIR} or "
                f"{run_dir / COMPACT_DIR}"
            )
        damaged = []
        current = to_dict(cfg)
        for i, point in enumerate(points):
            try:
                saved, _ = ckpt.read_config(point.directory, point.step)
            except ckpt.DamagedCheckpointError as err:
                damaged.append(err)
                continue
            where = f"checkpoint {point.directory} (step {point.step})"
            ckpt.check_saved_config(saved, current, where)
            added = ckpt.added_fields(saved, current)
            if added and is_main_process():
                print(
                    f"{point.directory / str(point.step)} predates {len(added)} config fields; "
                    "they take this run's values: "
                    + ", ".join(f"{k}={v!r}" for k, v in added.items())
                )
            if point.step >= cfg.run.iterations:
                print(
                    f"run {run_dir} already has {point.step} >= "
                    f"run.iterations={cfg.run.iterations} iterations"
                )
            return points[i:], damaged
        raise _none_restores(run_dir, damaged, "--resume: ")
    if points:
        raise FileExistsError(
            f"{run_dir} already holds checkpoints (latest step {points[0].step}): pass --resume "
            "to continue it, or a new --run-dir"
        )
    if cfg.run.init_from is not None:
        source = Path(cfg.run.init_from)
        if not source.exists():
            raise FileNotFoundError(f"--init-from: {source} does not exist")
        directory, step = _find_checkpoint_dir(source)
        if (step if step is not None else ckpt.latest_step(directory)) is None:
            raise FileNotFoundError(f"--init-from: no complete checkpoint in {directory}")
    return [], []


def _none_restores(
    where: Path, damaged: list[ckpt.DamagedCheckpointError], prefix: str = ""
) -> ckpt.DamagedCheckpointError:
    """One error for "every checkpoint of `where` is damaged", with the newest's reason."""
    text = str(damaged[0])
    if len(damaged) > 1:
        text = f"none of the {len(damaged)} checkpoints in {where} can be read; the newest: {text}"
    error = ckpt.DamagedCheckpointError(prefix + text)
    error.__cause__ = damaged[0].__cause__  # a JSON error naming its file stays the root cause
    return error


def _report_skipped(
    damaged: list[ckpt.DamagedCheckpointError], now: Path, move_aside: bool = False
) -> None:
    """One line on stderr per damaged checkpoint passed over for the older `now`; with
    `move_aside` each is renamed out of the way of the resumed run's saves of its step."""
    for err in damaged:
        moved = ""
        if move_aside and err.path is not None:
            moved = f" (moved to {ckpt.move_aside(err.path).name})"
        print(f"skipped: {err}{moved}; using {now} instead", file=sys.stderr, flush=True)


def train(
    cfg: TrainConfig,
    trainer: Trainer | None = None,
    preset: str | None = None,
    stop_after: int | None = None,
    time_budget_s: float | None = None,
) -> Path:
    """Train per `cfg` (resuming if cfg.run.resume); returns the run directory.

    `trainer` reuses already built/compiled pieces (must be built from an equal config);
    `stop_after` ends the loop after that many iterations of this call, `time_budget_s` after
    the iteration that crosses that many seconds (compile excluded); both checkpoint on exit.
    """
    t_call = time.perf_counter()
    run_dir = resolve_run_dir(cfg)
    points, damaged = _prepare_run_dir(cfg, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    main = is_main_process()
    if main:
        # Written aside and renamed: a kill or a full disk never leaves a torn config.json.
        _replace_file(run_dir / CONFIG_FILE, lambda tmp: save_config(cfg, tmp, preset))
        print(f"run directory: {run_dir}", flush=True)
        # The log names the machine, so a figure read from it later says what gave it.
        print(f"{DEVICES_PREFIX}{device_description()}", flush=True)
    trainer = trainer if trainer is not None else build_trainer(cfg)
    if ckpt.config_differences(to_dict(trainer.cfg), to_dict(cfg)):
        raise ValueError("train(): `trainer` was built from a different config")

    key = jax.random.PRNGKey(cfg.run.seed)
    if not points:
        lanes = None
        # Read once: the lanes, the parameters and the optimiser all come from this checkpoint.
        source = None if cfg.run.init_from is None else WarmSource.open(Path(cfg.run.init_from))
        if source is not None and cfg.run.init_curriculum:
            lanes = source_lanes(source, cfg)  # refused before any compile
        state = trainer.init(key) if lanes is None else init_on_lanes(trainer, key, lanes)
        start = 0
        if main:  # a fresh run has no history unless warm-started (below)
            (run_dir / HISTORY_FILE).unlink(missing_ok=True)
        if source is not None:
            warm = _warm_start(state, source, cfg.run.init_optimizer, cfg.ppo, cfg.env.control)
            state, source_dir, source_step, carried = warm
            if main:
                _record_history(run_dir, source_dir, source_step)
                carried += () if lanes is None else ("curriculum lanes",)
                names = ", ".join(c for c in carried if c != REMAPPED)
                print(f"initialised {names} from {cfg.run.init_from}")
                if REMAPPED in carried:
                    print(
                        "  its default pose or action scale differs from this run's: the actor's "
                        "output layer and the normaliser were re-expressed to command the same "
                        "joint targets (lf2wb_jax.action_map)"
                    )
    else:
        state, start = _restore_newest(trainer, cfg, key, run_dir, points, damaged)

    if main and "update" not in trainer.compiled:
        print(f"compiling the update ({_COMPILE_HINT})", flush=True)
    t0 = time.perf_counter()
    update = trainer.compile_update(state)
    compile_s = time.perf_counter() - t0
    total = cfg.run.iterations
    end = total if stop_after is None else min(total, start + stop_after)
    budget_s = None if cfg.run.time_budget_min is None else 60.0 * cfg.run.time_budget_min
    budget_stop = False  # whether the wall-clock budget ended this call before `total`
    log = MetricsLog(run_dir, cfg.run.tensorboard, start)
    checkpoints = _Checkpoints(run_dir, cfg, saved=start if points else None)
    bar = _progress(cfg, start, total)
    steps_per_iter = cfg.env_steps_per_iteration
    last: dict[str, float] = {}
    wall0 = time.perf_counter()
    try:
        # Orbax's logging held: a failed save is raised to `checkpoints` and reported in one line.
        with _sigterm_as_interrupt(), ckpt.quiet_logs():
            it = start
            while it < end:
                t = time.perf_counter()
                new_state, metrics = update(state)
                scalars = _scalars(metrics)  # also waits for the update to finish
                dt = time.perf_counter() - t
                check_finite(scalars, it + 1)
                state, it = new_state, it + 1
                scalars.update(
                    {
                        "iteration": it,
                        "env_steps": it * steps_per_iter,
                        "time/iteration_s": dt,
                        "time/env_steps_per_s": steps_per_iter / dt,
                        "time/wall_s": time.perf_counter() - wall0,
                        "time/compile_s": compile_s,
                    }
                )
                if scalars.get("episode/count", 0.0) > 0:
                    last = scalars
                checkpoints.finish()  # before this iteration is logged (see `_Checkpoints`)
                # Decided before the log row, so the row of the last iteration is always written.
                if time_budget_s is not None and time.perf_counter() - wall0 >= time_budget_s:
                    end = it
                if budget_s is not None and time.perf_counter() - t_call >= budget_s:
                    end, budget_stop = it, it < total
                if it % cfg.run.log_every == 0 or it == end:
                    log.write(scalars)
                if it % cfg.run.checkpoint_every == 0 or it == total or it == end:
                    checkpoints.start(it, state)
                _show(bar, scalars, last)
            checkpoints.finish()
    except TrainingDiverged as err:
        where = checkpoints.settle()
        raise TrainingDiverged(f"{err}; last good checkpoint: {where}") from None
    except KeyboardInterrupt:
        where = checkpoints.settle()
        print(
            f"\ninterrupted: the last complete checkpoint is {where}; continue with --resume",
            file=sys.stderr,
        )
        raise
    finally:
        checkpoints.close()
        log.close()
        if bar is not None:
            bar.close()
    if main and budget_stop:
        print(
            f"time budget of {cfg.run.time_budget_min:g} min reached after iteration {it} of "
            f"{total}; continue with --resume",
            flush=True,
        )
    if main and checkpoints.saved is not None:
        _print_outputs(run_dir, checkpoints.saved)
    return run_dir


class _Checkpoints:
    """The run's two checkpoint managers (full and compact), saving side by side.

    A save runs in the background while the next update computes, and is waited for before
    that update is logged: whenever the process dies, a complete checkpoint at most
    `checkpoint_every` logged iterations old is on disk. A save that fails (a full disk, a
    read-only directory) is one CheckpointWriteError line; the previous checkpoints stay.
    """

    def __init__(self, run_dir: Path, cfg: TrainConfig, saved: int | None) -> None:
        self.run_dir, self.cfg = run_dir, cfg
        self.dirs = (run_dir / CHECKPOINT_DIR, run_dir / COMPACT_DIR)
        self.managers = [ckpt.open_manager(d, cfg.run.keep_checkpoints) for d in self.dirs]
        self.saved = saved  # the newest step complete on disk (both kinds)
        self.pending: int | None = None  # the step being written

    def start(self, step: int, state: ppo.TrainState) -> None:
        """Start writing both kinds of checkpoint of `state` as `step`."""
        self.finish()
        config = to_dict(self.cfg)
        try:
            ckpt.save(self.managers[0], step, state, config, policy=_policy_tree(state))
            ckpt.save_compact(self.managers[1], step, compact_tree(state), config)
        except Exception as err:  # Orbax's, TensorStore's or the OS's: one line either way
            raise self._failed(step, err) from None
        self.pending = step

    def finish(self) -> None:
        """Wait until the save in progress (if any) is complete on disk."""
        if self.pending is None:
            return
        step, self.pending = self.pending, None
        try:
            for manager in self.managers:
                manager.wait_until_finished()
        except Exception as err:
            raise self._failed(step, err) from None
        # Orbax can log rather than raise a failed commit (`_finalize_checkpoint`): check that the
        # step directories were renamed into place.
        missing = [d / str(step) for d in self.dirs if not (d / str(step)).is_dir()]
        if missing and is_main_process():
            raise self._failed(step, f"{missing[0]} was not finalised")
        self.saved = step

    def settle(self) -> str:
        """Finish the save in progress (its failure held back); where the newest complete one is."""
        with contextlib.suppress(ckpt.CheckpointWriteError), ckpt.quiet_logs():
            self.finish()
        if self.saved is None:
            return "none yet"
        return f"step {self.saved} in {self.dirs[0]}"

    def close(self) -> None:
        """Close both managers (a failed save was reported already: not raised again here)."""
        with ckpt.quiet_logs():
            for manager in self.managers:
                with contextlib.suppress(Exception):
                    manager.close()

    def _failed(self, step: int, err: BaseException | str) -> ckpt.CheckpointWriteError:
        reason = err if isinstance(err, str) else ckpt.one_line(err)
        last = "none was complete yet"
        if self.saved is not None:
            last = f"the last complete one, step {self.saved}, is intact"
        return ckpt.CheckpointWriteError(
            f"could not save checkpoint {step} in {self.run_dir}: {reason}; {last}"
        )


_COMPILE_HINT = (
    "first run: about 1.5 min for the paper preset on an H100 or H200 (56-86 s measured), under a minute for "
    "the tiny preset on a CPU; seconds when JAX's compilation cache already holds it"
)


def _print_outputs(run_dir: Path, step: int) -> None:
    """Where the run wrote its results (the compact checkpoint with its size)."""
    compact = run_dir / COMPACT_DIR / str(step)
    size = ckpt.directory_bytes(compact) / 2**20 if compact.exists() else float("nan")
    print(f"metrics: {run_dir / METRICS_FILE} (TensorBoard: {run_dir / 'tb'})")
    print(
        f"checkpoint: {run_dir / CHECKPOINT_DIR / str(step)} (whole TrainState, bit-exact resume)"
    )
    print(f"compact checkpoint: {compact} ({size:.1f} MiB; resumes on any machine)")


def _policy_tree(state: ppo.TrainState) -> dict[str, Any]:
    return {"params": state.params, "normaliser": state.normaliser}


def _lanes(env_state: Any) -> tuple[jax.Array, jax.Array] | None:
    """(level [N], terrain_type [N]) of an env state with a curriculum, else None."""
    info = getattr(env_state, "info", None)
    curriculum = info.get("curriculum") if isinstance(info, dict) else None
    if isinstance(curriculum, dict) and "level" in curriculum:
        return curriculum["level"], curriculum["terrain_type"]
    return None


def compact_tree(state: ppo.TrainState) -> dict[str, Any]:
    """What a compact checkpoint holds: everything of `state` but the env and estimator state.

    The per-env curriculum lanes (level, terrain type) are kept, so a resumed run restarts its
    envs where they were in the curriculum.
    """
    tree = {
        "params": state.params,
        "opt_state": state.opt_state,
        "normaliser": state.normaliser,
        "learning_rate": state.learning_rate,
        "rng": state.rng,
        "iteration": state.iteration,
        "action_keys": state.action_keys,
    }
    lanes = _lanes(state.env_state)
    if lanes is not None:
        tree["curriculum"] = {"level": lanes[0], "terrain_type": lanes[1]}
    return tree


def _state_target(trainer: Trainer, key: jax.Array) -> ppo.TrainState:
    """The TrainState's ShapeDtypeStructs with this mesh's shardings (a restore target)."""
    abstract = jax.eval_shape(trainer.init_fn, key)
    shardings = ppo.state_shardings(abstract, trainer.mesh)
    return jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings
    )


def init_on_lanes(
    trainer: Trainer,
    key: jax.Array,
    lanes: tuple[jax.Array | np.ndarray, jax.Array | np.ndarray] | None,
    target: ppo.TrainState | None = None,
) -> ppo.TrainState:
    """A fresh TrainState whose envs start on `lanes` (level [N], terrain type [N]; None: the
    initial distribution), laid out as `target` (this mesh's abstract state, built if None)."""
    target = _state_target(trainer, key) if target is None else target
    if lanes is not None:  # laid out as the state's own lanes (a global array on every process)
        where = target.env_state.info["curriculum"]["level"].sharding
        lanes = tuple(jax.device_put(x, where) for x in lanes)
    init = jax.jit(
        functools.partial(ppo.init_state, trainer.cfg.ppo, trainer.env, trainer.nets),
        out_shardings=jax.tree.map(lambda t: t.sharding, target),
    )
    return init.lower(key, lanes).compile(trainer.compiler_options)(key, lanes)


def source_lanes(source: Path | WarmSource, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """The curriculum lanes (level [N], terrain type [N], int32) of the compact checkpoint that
    `source` (a run dir or checkpoint, or one already opened) resolves to, for
    `--run.init-curriculum`.

    Refused, naming the field, where they would not mean the same lanes in `cfg`: another
    number of envs, levels, terrain types or level difficulties.
    """
    if not isinstance(source, WarmSource):
        source = WarmSource.open(Path(source))
    origin = f"--run.init-curriculum from {source.path}"
    step, tree = source.step, source.compact
    if tree is None:
        raise FileNotFoundError(
            f"{origin}: no compact checkpoint of step {step} (it holds the curriculum lanes)"
        )
    if "curriculum" not in tree:
        raise ValueError(f"{origin}: its checkpoint of step {step} holds no curriculum lanes")
    mine, theirs = cfg.env.terrain, source.cfg.env.terrain
    for name in ("num_levels", "terrain_types", "level_deltas"):
        if getattr(mine, name) != getattr(theirs, name):
            raise ValueError(
                f"{origin}: env.terrain.{name} is {getattr(theirs, name)!r} there, "
                f"{getattr(mine, name)!r} here, so its lanes are other terrain"
            )
    level = np.asarray(tree["curriculum"]["level"], np.int32)
    terrain_type = np.asarray(tree["curriculum"]["terrain_type"], np.int32)
    if level.shape != (cfg.ppo.num_envs,):
        raise ValueError(
            f"{origin}: it has lanes for {level.shape[0]} envs, ppo.num_envs is {cfg.ppo.num_envs}"
        )
    return level, terrain_type


def _compact_dir(directory: Path, step: int) -> Path | None:
    """The directory holding checkpoint `step`'s compact item: `directory` itself, or the run's
    compact/ beside a full checkpoint's checkpoints/; None if neither has one."""
    if ckpt.has_item(directory, step, ckpt.COMPACT_ITEM):
        return directory
    beside = directory.parent / COMPACT_DIR
    if beside.is_dir() and ckpt.has_item(beside, step, ckpt.COMPACT_ITEM):
        return beside
    return None


def _restore_compact(
    trainer: Trainer, cfg: TrainConfig, key: jax.Array, point: ResumePoint
) -> tuple[ppo.TrainState, int]:
    """A TrainState from a compact checkpoint: fresh envs (on the saved lanes), the rest restored."""
    target = _state_target(trainer, key)
    tree, step = ckpt.restore_compact(
        point.directory, compact_tree(target), to_dict(cfg), point.step
    )
    # A new env key per resume step: the restarted episodes do not repeat the run's first ones.
    env_key = jax.random.fold_in(key, step)
    lanes = None
    if "curriculum" in tree:
        lanes = (tree["curriculum"]["level"], tree["curriculum"]["terrain_type"])
    fresh = init_on_lanes(trainer, env_key, lanes, target)
    state = fresh._replace(
        params=tree["params"],
        opt_state=tree["opt_state"],
        normaliser=tree["normaliser"],
        learning_rate=tree["learning_rate"],
        rng=tree["rng"],
        iteration=tree["iteration"],
        action_keys=tree["action_keys"],
    )
    return state, step


def _restore_newest(
    trainer: Trainer,
    cfg: TrainConfig,
    key: jax.Array,
    run_dir: Path,
    points: list[ResumePoint],
    damaged: list[ckpt.DamagedCheckpointError],
) -> tuple[ppo.TrainState, int]:
    """The TrainState of the newest of `points` that restores, and its step.

    `points[0]` had its config checked already; `damaged` are newer ones found unreadable.
    Each damaged checkpoint is reported in one line before the resume is announced.
    """
    damaged = list(damaged)
    for i, point in enumerate(points):
        where = point.directory / str(point.step)
        try:
            if i > 0:
                ckpt.check_config(point.directory, to_dict(cfg), point.step)
            if point.compact:
                state, start = _restore_compact(trainer, cfg, key, point)
            else:
                target = _state_target(trainer, key)
                state, start = ckpt.restore(point.directory, target, step=point.step)
        except ckpt.DamagedCheckpointError as err:
            damaged.append(err)
            continue
        if is_main_process():
            _report_skipped(damaged, where, move_aside=True)
            if point.compact:
                print(
                    f"resuming from the compact checkpoint {where}: env states re-initialised on "
                    "the saved lanes (not bit-exact)",
                    flush=True,
                )
            else:
                print(f"resuming from the checkpoint {where} (bit-exact)", flush=True)
        return ppo.TrainState(*state) if not isinstance(state, ppo.TrainState) else state, start
    raise _none_restores(run_dir, damaged, "--resume: ")


def _keyed_leaves(tree: Any) -> dict[str, Any]:
    return {ckpt.leaf_name(path): leaf for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def _match_tree(target: Any, source: Any, what: str, origin: str) -> Any:
    """`source`'s arrays in `target`'s structure and shardings; ValueError naming any mismatch."""
    have = _keyed_leaves(source)
    problems = []
    paths = jax.tree_util.tree_leaves_with_path(target)
    for path, leaf in paths:
        name, shown = ckpt.leaf_name(path), jax.tree_util.keystr(path)
        if name not in have:
            problems.append(f"{what}{shown}: missing")
        elif tuple(have[name].shape) != tuple(leaf.shape):
            problems.append(
                f"{what}{shown}: shape {tuple(have[name].shape)} != {tuple(leaf.shape)}"
            )
    if problems:
        raise ValueError(
            f"--init-from {origin}: its networks differ from this config's ({len(problems)} "
            "parameters): " + "; ".join(problems[:8]) + ("; ..." if len(problems) > 8 else "")
        )
    leaves = [
        jax.device_put(jnp.asarray(have[ckpt.leaf_name(p)], leaf.dtype), leaf.sharding)
        for p, leaf in paths
    ]
    return jax.tree_util.tree_unflatten(jax.tree.structure(target), leaves)


REMAPPED = "remapped actions"  # in _warm_start's carried names: the action map was re-expressed


def warm_start(
    state: ppo.TrainState,
    source: str | Path,
    optimizer: bool = False,
    ppo_cfg: ppo.PPOConfig | None = None,
    control: ControlConfig | None = None,
) -> ppo.TrainState:
    """`state` with parameters and normaliser statistics from a run / checkpoint at `source`.

    The source's config may differ (env, curriculum, PPO schedule) as long as the networks have
    the same parameter shapes. With `optimizer`, also the source's Adam moments and (if
    `ppo_cfg` is adaptive) its learning rate, clipped to `ppo_cfg`'s [lr_min, lr_max]; envs and
    iteration stay `state`'s. With `control` (this run's) differing from the source's in the
    default pose or action scale, the policy is re-expressed to command the same joint targets
    (`lf2wb_jax.action_map`).
    """
    return _warm_start(state, WarmSource.open(Path(source)), optimizer, ppo_cfg, control)[0]


@dataclass
class WarmSource:
    """A warm start's checkpoint, read once: the newest one that reads under `path`, its
    config, policy tree (parameters, normaliser), directory and step; its compact item (the
    curriculum lanes, the optimiser) is read on first use, None where it has none."""

    path: Path
    cfg: TrainConfig
    policy: Any
    directory: Path
    step: int

    @classmethod
    def open(cls, path: Path) -> WarmSource:
        """The checkpoint `path` (a run dir or checkpoint) resolves to; raises if none reads."""
        return cls(path, *_read_policy(path, None))

    @functools.cached_property
    def compact(self) -> Any | None:
        """The compact item of this step (its own directory's or the run's compact/), or None."""
        compact_dir = _compact_dir(self.directory, self.step)
        if compact_dir is None:
            return None
        return ckpt.restore_compact(compact_dir, None, step=self.step)[0]


def _warm_start(
    state: ppo.TrainState,
    source: WarmSource,
    optimizer: bool = False,
    ppo_cfg: ppo.PPOConfig | None = None,
    control: ControlConfig | None = None,
) -> tuple[ppo.TrainState, Path, int, tuple[str, ...]]:
    """`warm_start`, plus the checkpoint directory and step it read and what it carried over."""
    origin, tree = str(source.path), source.policy
    params = _match_tree(state.params, tree["params"], "params", origin)
    norm = tree["normaliser"]
    normaliser = NormaliserState(
        count=_match_tree(state.normaliser.count, norm["count"], "normaliser.count", origin),
        mean=_match_tree(state.normaliser.mean, norm["mean"], "normaliser.mean", origin),
        var=_match_tree(state.normaliser.var, norm["var"], "normaliser.var", origin),
    )
    carried: tuple[str, ...] = ("parameters", "normaliser")
    if control is not None:
        moved, moved_norm = action_map.remap_policy(
            params, normaliser, source.cfg.env.control, control
        )
        if moved is not params:  # the source's action map differs from this run's
            params = _match_tree(params, moved, "params", origin)
            normaliser = normaliser._replace(
                mean=_match_tree(normaliser.mean, moved_norm.mean, "normaliser.mean", origin),
                var=_match_tree(normaliser.var, moved_norm.var, "normaliser.var", origin),
            )
            carried += (REMAPPED,)
    state = state._replace(params=params, normaliser=normaliser)
    if optimizer:
        state, more = _warm_optimizer(state, source, ppo_cfg)
        carried += more
    return state, source.directory, source.step, carried


def _warm_optimizer(
    state: ppo.TrainState, source: WarmSource, ppo_cfg: ppo.PPOConfig | None
) -> tuple[ppo.TrainState, tuple[str, ...]]:
    """`state` with the Adam moments (and adaptive learning rate) of the source's checkpoint,
    and the names of what it took.

    They are read from its compact item (a full checkpoint's run has one of the same step
    beside it); without one the optimiser stays fresh, said in one line on stderr.
    """
    origin, tree = str(source.path), source.compact
    if tree is None:
        print(
            f"--init-from {origin}: no compact checkpoint of step {source.step}, so the "
            "optimiser starts fresh",
            file=sys.stderr,
            flush=True,
        )
        return state, ()
    try:
        opt_state = _match_tree(state.opt_state, tree["opt_state"], "opt_state", origin)
    except ValueError as err:
        raise ValueError(f"{err} (pass --run.no-init-optimizer for a fresh optimiser)") from None
    state = state._replace(opt_state=opt_state)
    if ppo_cfg is None or ppo_cfg.lr_schedule != "adaptive":
        return state, ("optimiser",)
    saved = float(jax.device_get(tree["learning_rate"]))
    clipped = min(max(saved, ppo_cfg.lr_min), ppo_cfg.lr_max)
    lr = jax.device_put(
        jnp.asarray(clipped, state.learning_rate.dtype), state.learning_rate.sharding
    )
    return state._replace(learning_rate=lr), ("optimiser", "learning rate")


def _progress(cfg: TrainConfig, start: int, total: int) -> Any:
    if not (cfg.run.progress and is_main_process()):
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=start, unit="it", dynamic_ncols=True, desc="train")


def _show(bar: Any, scalars: dict[str, float], last_episodes: dict[str, float]) -> None:
    """The progress bar's figures; ep_len from the last iteration that ended episodes, else '-'."""
    if bar is None:
        return
    bar.update(1)
    ep_len = last_episodes.get("episode/length") if last_episodes else None
    bar.set_postfix(
        {
            "steps/s": f"{scalars['time/env_steps_per_s']:.3g}",
            "reward": f"{scalars['rollout/reward_per_step']:.3f}",
            "ep_len": "-" if ep_len is None else f"{ep_len:.0f}",
            "est": f"{scalars['loss/estimator']:.3g}",
        },
        refresh=False,
    )


# ----------------------------------------------------------------------------------------------
# Loading a trained policy (evaluation, export, viewer)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoadedPolicy:
    """What evaluation/export/viewer need from a checkpoint.

    `params` = {"estimator": ..., "actor_critic": ...}; `normaliser` applies to obs["proprio"]
    and obs["privileged"]["params"] (see `ppo.apply_normaliser`).
    """

    config: TrainConfig
    params: Any
    normaliser: NormaliserState
    estimator: Any
    actor_critic: Any
    step: int
    path: Path

    def normalise(self, obs: dict) -> dict:
        """Raw env obs (any batch shape, with "privileged") normalised as in training."""
        return ppo.apply_normaliser(self.normaliser, obs, self.config.ppo)

    def act(self, est_state: Any, obs: dict, reset: jax.Array) -> tuple[Any, jax.Array, Any]:
        """One deterministic control step: (est_state, action mean [B, A], EstimatorOutput).

        `obs` is the raw batched env obs (only proprio/depth/depth_age are read, so a deployed
        robot needs no privileged part); `reset` [B] bool marks an episode's first step (the
        estimator state is zeroed first). Jittable.
        """
        cfg = self.config.ppo
        nobs = dict(ppo.deployable(obs))
        if cfg.normalize_observations:
            stats = NormaliserState(
                self.normaliser.count,
                self.normaliser.mean["proprio"],
                self.normaliser.var["proprio"],
            )
            nobs["proprio"] = normalise(stats, nobs["proprio"], clip=cfg.obs_clip)
        if cfg.depth_dtype != "float32":
            nobs["depth"] = nobs["depth"].astype(cfg.depth_dtype).astype(jnp.float32)
        est_state, out = self.estimator.step(self.params["estimator"], est_state, nobs, reset)
        mean, _ = self.actor_critic.actor(
            self.params["actor_critic"], out.map, out.base_vel, nobs["proprio"]
        )
        return est_state, mean, out


def _find_checkpoint_dir(path: Path) -> tuple[Path, int | None]:
    """(checkpoint directory, step or None) from a run dir, its checkpoints/ or compact/, or one
    step dir. A run dir gives whichever of checkpoints/ and compact/ is newer (full on a tie)."""
    if path.name.isdigit() and (path / "_CHECKPOINT_METADATA").is_file():
        return path.parent, int(path.name)  # a step dir (a compact one holds a compact/ item)
    if (path / CHECKPOINT_DIR).is_dir() or (path / COMPACT_DIR).is_dir():
        point = _resume_point(path)
        if point is not None:
            return point.directory, None
        return path / CHECKPOINT_DIR, None
    if path.name.isdigit() and path.parent.is_dir():
        return path.parent, int(path.name)
    return path, None


def _policy_candidates(path: Path, step: int | None) -> list[tuple[Path, int]]:
    """(checkpoint directory, step) to load a policy from, newest first: the one named by
    `step` or a step dir, else every complete checkpoint under `path`."""
    directory, path_step = _find_checkpoint_dir(path)
    step = step if step is not None else path_step
    if step is not None:
        return [(directory, step)]
    if (path / CHECKPOINT_DIR).is_dir() or (path / COMPACT_DIR).is_dir():
        return [(p.directory, p.step) for p in _resume_points(path)]
    return [(directory, s) for s in ckpt.all_steps(directory)]


def _read_policy(path: Path, step: int | None) -> tuple[TrainConfig, Any, Path, int]:
    """(config, policy tree, checkpoint directory, step) of the newest checkpoint under
    `path` that reads; a damaged one is passed over with one line on stderr."""
    candidates = _policy_candidates(path, step)
    if not candidates:
        directory, _ = _find_checkpoint_dir(path)
        raise FileNotFoundError(f"no complete checkpoint in {directory}")
    damaged = []
    for directory, s in candidates:
        try:
            cfg = _config_of(ckpt.read_config(directory, s)[0], directory, s)
            tree = ckpt.restore_policy(directory, s)
        except ckpt.DamagedCheckpointError as err:
            damaged.append(err)
            continue
        _report_skipped(damaged, directory / str(s))
        return cfg, tree, directory, s
    raise _none_restores(path, damaged)


def _config_of(cfg_dict: dict, directory: Path, step: int) -> TrainConfig:
    """The TrainConfig a checkpoint's config describes; DamagedCheckpointError if none."""
    try:
        return from_dict(TrainConfig, cfg_dict)
    except (TypeError, ValueError, KeyError) as err:
        where = directory / str(step)
        raise ckpt.DamagedCheckpointError(
            f"checkpoint {where} is damaged: its config "
            f"{where / ckpt.CONFIG_ITEM / ckpt.CONFIG_FILENAME} is not a training config "
            f"({' '.join(str(err).split())})",
            where,
        ) from None


def load_policy(path: str | Path, step: int | None = None) -> LoadedPolicy:
    """Load config, parameters and normaliser from a run dir / checkpoint dir / step dir.

    Only the small "policy" item (or a compact checkpoint's parameters) is read, no env state;
    nothing is compiled. Without a step, a damaged newest checkpoint is passed over (one line
    on stderr) for the newest one that reads; DamagedCheckpointError (one line) if none does.
    """
    cfg, tree, ckpt_dir, step = _read_policy(Path(path), step)
    normaliser = NormaliserState(
        count=jnp.asarray(tree["normaliser"]["count"]),
        mean=jax.tree.map(jnp.asarray, tree["normaliser"]["mean"]),
        var=jax.tree.map(jnp.asarray, tree["normaliser"]["var"]),
    )
    from envs import registry

    action_size = registry.make(cfg.run.env_name, config=cfg.env).action_size
    nets = build_networks(cfg, action_size)
    params = jax.tree.map(jnp.asarray, tree["params"])
    return LoadedPolicy(cfg, params, normaliser, nets.estimator, nets.actor_critic, step, ckpt_dir)


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> None:
    """`python train.py [--preset tiny|paper] [--backbone B] [--seed N] [--run-dir D] [--resume] [--a.b v]`."""
    try:
        cfg, preset = parse_args(argv)
    except ValueError as err:
        print(f"train.py: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    if cfg.run.distributed:
        initialize_distributed()
    from lf2wb_jax.jax_setup import enable_compilation_cache

    enable_compilation_cache()
    try:
        run_dir = train(cfg, preset=preset)
    except (ValueError, FileNotFoundError, FileExistsError, ckpt.ConfigMismatchError) as err:
        print(f"train.py: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except (TrainingDiverged, OSError) as err:  # OSError: a save failed, a full disk, ...
        print(f"train.py: stopped: {' '.join(str(err).split())}", file=sys.stderr)
        raise SystemExit(1) from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    del run_dir  # train() printed it at the start and its outputs at the end
