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

from lf2wb_jax import checkpoint as ckpt
from lf2wb_jax import ppo
from lf2wb_jax.config import TrainConfig, from_dict, parse_args, save_config, to_dict
from lf2wb_jax.normalizer import NormaliserState, normalise
from lf2wb_jax.sharding import initialize_distributed, is_main_process, make_mesh

CHECKPOINT_DIR = "checkpoints"
COMPACT_DIR = "compact"
METRICS_FILE = "metrics.jsonl"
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
        cfg.ppo,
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
    rows = [line for line in path.read_text().splitlines() if line.strip()]
    kept = [r for r in rows if json.loads(r).get("iteration", 0) <= keep_up_to]
    path.write_text("".join(r + "\n" for r in kept))


def read_metrics(run_dir: str | Path) -> list[dict[str, float]]:
    """The JSONL scalars of a run, one dict per logged iteration."""
    path = Path(run_dir) / METRICS_FILE
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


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


def _resume_point(run_dir: Path) -> ResumePoint | None:
    """The newest complete checkpoint of a run, full or compact (full wins a tie: bit-exact)."""
    full = ckpt.latest_step(run_dir / CHECKPOINT_DIR)
    compact = ckpt.latest_step(run_dir / COMPACT_DIR)
    if full is None and compact is None:
        return None
    if compact is None or (full is not None and full >= compact):
        return ResumePoint(run_dir / CHECKPOINT_DIR, full, False)
    return ResumePoint(run_dir / COMPACT_DIR, compact, True)


def _prepare_run_dir(cfg: TrainConfig, run_dir: Path) -> ResumePoint | None:
    """Check resume / fresh-start rules before anything is compiled; return the resume point."""
    point = _resume_point(run_dir)
    if cfg.run.resume:
        if point is None:
            raise FileNotFoundError(
                f"--resume: no complete checkpoint in {run_dir / CHECKPOINT_DIR} or "
                f"{run_dir / COMPACT_DIR}"
            )
        ckpt.check_config(point.directory, to_dict(cfg), point.step)
        if point.step >= cfg.run.iterations:
            print(
                f"run {run_dir} already has {point.step} >= run.iterations={cfg.run.iterations} "
                "iterations"
            )
        return point
    if point is not None:
        raise FileExistsError(
            f"{run_dir} already holds checkpoints (latest step {point.step}): pass --resume to "
            "continue it, or a new --run-dir"
        )
    if cfg.run.init_from is not None:
        source = Path(cfg.run.init_from)
        if not source.exists():
            raise FileNotFoundError(f"--init-from: {source} does not exist")
        directory, step = _find_checkpoint_dir(source)
        if (step if step is not None else ckpt.latest_step(directory)) is None:
            raise FileNotFoundError(f"--init-from: no complete checkpoint in {directory}")
    return None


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
    point = _prepare_run_dir(cfg, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    main = is_main_process()
    if main:
        save_config(cfg, run_dir / CONFIG_FILE, preset)
        print(f"run directory: {run_dir}", flush=True)
    trainer = trainer if trainer is not None else build_trainer(cfg)
    if ckpt.config_differences(to_dict(trainer.cfg), to_dict(cfg)):
        raise ValueError("train(): `trainer` was built from a different config")

    key = jax.random.PRNGKey(cfg.run.seed)
    if point is None:
        state = trainer.init(key)
        start = 0
        if cfg.run.init_from is not None:
            state = warm_start(state, cfg.run.init_from)
            if main:
                print(f"initialised parameters and normaliser from {cfg.run.init_from}")
    elif point.compact:
        state, start = _restore_compact(trainer, cfg, key, point)
        if main:
            print(
                f"resuming from the compact checkpoint {point.directory / str(start)}: env states "
                "re-initialised on the saved lanes (not bit-exact)"
            )
    else:
        state, start = ckpt.restore(
            point.directory, _state_target(trainer, key), to_dict(cfg), point.step
        )
        state = ppo.TrainState(*state) if not isinstance(state, ppo.TrainState) else state

    if main and "update" not in trainer.compiled:
        print(f"compiling the update ({_COMPILE_HINT})", flush=True)
    t0 = time.perf_counter()
    update = trainer.compile_update(state)
    compile_s = time.perf_counter() - t0
    total = cfg.run.iterations
    end = total if stop_after is None else min(total, start + stop_after)
    budget_s = None if cfg.run.time_budget_min is None else 60.0 * cfg.run.time_budget_min
    manager = ckpt.open_manager(run_dir / CHECKPOINT_DIR, cfg.run.keep_checkpoints)
    compact_manager = ckpt.open_manager(run_dir / COMPACT_DIR, cfg.run.keep_checkpoints)
    log = MetricsLog(run_dir, cfg.run.tensorboard, start)
    bar = _progress(cfg, start, total)
    steps_per_iter = cfg.env_steps_per_iteration
    saved = start if point is not None else None
    last: dict[str, float] = {}
    wall0 = time.perf_counter()
    try:
        with _sigterm_as_interrupt():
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
                if it % cfg.run.log_every == 0 or it == end:
                    log.write(scalars)
                if time_budget_s is not None and time.perf_counter() - wall0 >= time_budget_s:
                    end = it
                if budget_s is not None and time.perf_counter() - t_call >= budget_s:
                    end = it
                if it % cfg.run.checkpoint_every == 0 or it == total or it == end:
                    ckpt.save(manager, it, state, to_dict(cfg), policy=_policy_tree(state))
                    ckpt.save_compact(compact_manager, it, compact_tree(state), to_dict(cfg))
                    saved = it
                _show(bar, scalars, last)
    except TrainingDiverged as err:
        where = f"step {saved}" if saved is not None else "none yet"
        raise TrainingDiverged(
            f"{err}; last good checkpoint: {where} in {run_dir / CHECKPOINT_DIR}"
        ) from None
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: the last complete checkpoint (step {saved}) is in {run_dir / CHECKPOINT_DIR};"
            " continue with --resume",
            file=sys.stderr,
        )
        raise
    finally:
        for m in (manager, compact_manager):
            m.wait_until_finished()
            m.close()
        log.close()
        if bar is not None:
            bar.close()
    if main and saved is not None:
        _print_outputs(run_dir, saved)
    return run_dir


_COMPILE_HINT = (
    "first run: about 70 s for the paper preset on an H100, under a minute for the tiny preset "
    "on a CPU; seconds when JAX's compilation cache already holds it"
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
    shardings = jax.tree.map(lambda t: t.sharding, target)
    init = jax.jit(
        functools.partial(ppo.init_state, cfg.ppo, trainer.env, trainer.nets),
        out_shardings=shardings,
    )
    fresh = init(env_key, lanes)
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


def _keyed_leaves(tree: Any) -> dict[str, Any]:
    return {
        jax.tree_util.keystr(path): leaf for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
    }


def _match_tree(target: Any, source: Any, what: str, origin: str) -> Any:
    """`source`'s arrays in `target`'s structure and shardings; ValueError naming any mismatch."""
    have = _keyed_leaves(source)
    problems = []
    paths = jax.tree_util.tree_leaves_with_path(target)
    for path, leaf in paths:
        name = jax.tree_util.keystr(path)
        if name not in have:
            problems.append(f"{what}{name}: missing")
        elif tuple(have[name].shape) != tuple(leaf.shape):
            problems.append(f"{what}{name}: shape {tuple(have[name].shape)} != {tuple(leaf.shape)}")
    if problems:
        raise ValueError(
            f"--init-from {origin}: its networks differ from this config's ({len(problems)} "
            "parameters): " + "; ".join(problems[:8]) + ("; ..." if len(problems) > 8 else "")
        )
    leaves = [
        jax.device_put(jnp.asarray(have[jax.tree_util.keystr(p)], leaf.dtype), leaf.sharding)
        for p, leaf in paths
    ]
    return jax.tree_util.tree_unflatten(jax.tree.structure(target), leaves)


def warm_start(state: ppo.TrainState, source: str | Path) -> ppo.TrainState:
    """`state` with parameters and normaliser statistics from a run / checkpoint at `source`.

    The source's config may differ (env, curriculum, PPO schedule) as long as the networks have
    the same parameter shapes; optimiser, learning rate, envs and iteration stay `state`'s.
    """
    directory, step = _find_checkpoint_dir(Path(source))
    tree = ckpt.restore_policy(directory, step)
    params = _match_tree(state.params, tree["params"], "params", str(source))
    norm = tree["normaliser"]
    normaliser = NormaliserState(
        count=_match_tree(state.normaliser.count, norm["count"], "normaliser.count", str(source)),
        mean=_match_tree(state.normaliser.mean, norm["mean"], "normaliser.mean", str(source)),
        var=_match_tree(state.normaliser.var, norm["var"], "normaliser.var", str(source)),
    )
    return state._replace(params=params, normaliser=normaliser)


def _progress(cfg: TrainConfig, start: int, total: int) -> Any:
    if not (cfg.run.progress and is_main_process()):
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=start, unit="it", dynamic_ncols=True, desc="train")


def _show(bar: Any, scalars: dict[str, float], last_episodes: dict[str, float]) -> None:
    if bar is None:
        return
    bar.update(1)
    ep = last_episodes or scalars
    bar.set_postfix(
        {
            "steps/s": f"{scalars['time/env_steps_per_s']:.3g}",
            "reward": f"{scalars['rollout/reward_per_step']:.3f}",
            "ep_len": f"{ep.get('episode/length', 0.0):.0f}",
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
    if (path / CHECKPOINT_DIR).is_dir() or (path / COMPACT_DIR).is_dir():
        point = _resume_point(path)
        if point is not None:
            return point.directory, None
        return path / CHECKPOINT_DIR, None
    if path.name.isdigit() and path.parent.is_dir():
        return path.parent, int(path.name)
    return path, None


def load_policy(path: str | Path, step: int | None = None) -> LoadedPolicy:
    """Load config, parameters and normaliser from a run dir / checkpoint dir / step dir.

    Only the small "policy" item (or a compact checkpoint's parameters) is read, no env state;
    nothing is compiled.
    """
    ckpt_dir, path_step = _find_checkpoint_dir(Path(path))
    step = step if step is not None else path_step
    cfg_dict, step = ckpt.read_config(ckpt_dir, step)
    cfg = from_dict(TrainConfig, cfg_dict)
    tree = ckpt.restore_policy(ckpt_dir, step)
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
    except TrainingDiverged as err:
        print(f"train.py: stopped: {err}", file=sys.stderr)
        raise SystemExit(1) from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    del run_dir  # train() printed it at the start and its outputs at the end
