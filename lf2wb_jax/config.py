"""The training configuration: env + estimator + policy + PPO + run, presets, overrides, CLI.

    cfg = make_config("tiny", backbone="lstm", overrides={"ppo.learning_rate": 3e-4})
    python train.py --preset paper --backbone gated_deltanet --ppo.num-envs 2048

Every part is a frozen dataclass validated when built (a ValueError that names the field), so
bad input fails before any compilation or compute.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax

from envs import registry as env_registry
from envs.elevation import map_shape
from envs.lite3 import EnvConfig
from lf2wb_jax.ppo import PPOConfig
from lf2wb_jax.ppo import tiny_config as tiny_ppo_config
from networks import actor_critic as actor_critic_lib
from networks import estimator as estimator_lib
from networks.actor_critic import ActorCriticConfig
from networks.backbones import BACKBONES
from networks.estimator import EstimatorConfig

PRESETS: tuple[str, ...] = ("tiny", "paper")


@dataclass(frozen=True)
class RunConfig:
    """What a run does around the algorithm: length, seed, where it writes, how it checkpoints."""

    env_name: str = "lite3_fwdbwd"
    seed: int = 0
    iterations: int = 1500  # PPO updates (each num_envs x window_length env steps)
    run_dir: str | None = None  # None: runs/<date>-<time>-<backbone>-s<seed>
    resume: bool = False  # continue from the run dir's latest complete checkpoint
    checkpoint_every: int = 50  # iterations between checkpoints (and one at the end)
    keep_checkpoints: int = 3
    log_every: int = 1  # iterations between JSONL/TensorBoard rows
    progress: bool = True  # tqdm progress bar
    tensorboard: bool = True
    distributed: bool = False  # jax.distributed.initialize() first (multi-host)
    num_devices: int | None = None  # local data-parallel devices (None: all)
    # XLA backend optimisation off: ~2.5x faster compiles, slower steps (the CPU tiny preset,
    # where compiling dominates); never for timing runs.
    fast_compile: bool = False
    # Wall-clock budget of one `train` call in minutes, compile included: the loop stops after
    # the iteration that crosses it and checkpoints, so a run fits a time-limited machine.
    time_budget_min: float | None = None
    # Warm start (a fresh run only): parameters and observation statistics from this run dir /
    # checkpoint dir (full or compact), whose config may differ (a staged schedule); the
    # iteration count starts afresh, and the curriculum too unless init_curriculum.
    init_from: str | None = None
    # With init_from: also the source's Adam moments and adaptive learning rate (as rsl_rl's
    # load(load_optimizer=True)). A fresh Adam's first steps move every parameter by about the
    # full rate, which jolts a trained policy (and, through its latent, the estimator's output).
    init_optimizer: bool = True
    # With init_from: start every env on the source's curriculum lane (level, terrain type, from
    # its compact checkpoint) instead of the initial levels, so a staged arm measures its config
    # change from where the lineage stood rather than after a climb back up the curriculum.
    init_curriculum: bool = False

    def __post_init__(self) -> None:
        if self.env_name not in env_registry.names():
            raise ValueError(
                f"run.env_name must be one of {env_registry.names()}, got {self.env_name!r}"
            )
        for name in ("iterations", "checkpoint_every", "keep_checkpoints", "log_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"run.{name} must be a positive integer, got {value!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"run.seed must be a non-negative integer, got {self.seed!r}")
        if self.time_budget_min is not None and not self.time_budget_min > 0:
            raise ValueError(
                f"run.time_budget_min must be > 0 or None, got {self.time_budget_min!r}"
            )
        if self.num_devices is not None and self.num_devices < 1:
            raise ValueError(f"run.num_devices must be >= 1 or None, got {self.num_devices!r}")
        if self.init_curriculum and self.init_from is None:
            raise ValueError("run.init_curriculum needs run.init_from (the run to take lanes from)")


@dataclass(frozen=True)
class TrainConfig:
    """The whole run: defaults are the paper preset (see `paper_config` / `tiny_config`)."""

    env: EnvConfig = field(default_factory=EnvConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    policy: ActorCriticConfig = field(default_factory=ActorCriticConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(
                f"estimator.backbone.kind must be one of {BACKBONES}, got {self.backbone!r}"
            )
        env_map = tuple(map_shape(self.env.map))
        if tuple(self.estimator.map_shape) != env_map:
            raise ValueError(
                f"estimator.map_shape={tuple(self.estimator.map_shape)} must equal the env's map "
                f"shape {env_map} (from env.map)"
            )
        bound = self.ppo.action_bound
        if bound is not None and bound != self.env.control.action_clip:
            raise ValueError(
                f"ppo.action_bound={bound} must equal env.control.action_clip="
                f"{self.env.control.action_clip} or be None (the env's clip; the bounds loss "
                "pulls the actor's mean back inside it)"
            )
        if self.estimator.max_depth != self.env.camera.max_range:
            raise ValueError(
                f"estimator.max_depth={self.estimator.max_depth} must equal "
                f"env.camera.max_range={self.env.camera.max_range}"
            )

    @property
    def backbone(self) -> str:
        """The estimator's sequence-model kind ("deltanet", "lstm", ...)."""
        return self.estimator.backbone.kind

    @property
    def env_steps_per_iteration(self) -> int:
        """Environment steps collected by one update (num_envs x window_length)."""
        return self.ppo.num_envs * self.ppo.window_length

    @property
    def gradient_steps_per_million(self) -> float:
        """Gradient steps the learner takes per million env steps (epochs x minibatches / data)."""
        steps = self.ppo.num_epochs * self.ppo.num_minibatches
        return steps * 1e6 / self.env_steps_per_iteration


def paper_config() -> TrainConfig:
    """The paper preset: 1024 envs, K = 320, 20 s forward-then-backward episodes."""
    return TrainConfig()


def tiny_config() -> TrainConfig:
    """The CPU preset: a handful of envs, short windows and episodes; finishes in minutes."""
    env = env_registry.tiny_config("lite3_fwdbwd")
    return TrainConfig(
        env=env,
        estimator=dataclasses.replace(estimator_lib.tiny_config(), map_shape=map_shape(env.map)),
        policy=actor_critic_lib.tiny_config(),
        ppo=tiny_ppo_config(),
        run=RunConfig(iterations=20, checkpoint_every=5, fast_compile=True),
    )


def default_preset() -> str:
    """ "paper" where an accelerator is present (GPU/TPU), "tiny" on a CPU-only machine."""
    return "paper" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "tiny"


def preset_config(name: str) -> TrainConfig:
    """The named preset ("tiny" or "paper")."""
    if name == "tiny":
        return tiny_config()
    if name == "paper":
        return paper_config()
    raise ValueError(f"unknown preset {name!r}; presets: {PRESETS}")


# ----------------------------------------------------------------------------------------------
# Overrides by dotted name, dict round trips
# ----------------------------------------------------------------------------------------------


def replace_path(cfg: Any, path: str, value: Any) -> Any:
    """`cfg` with the field at dotted `path` ("ppo.learning_rate") replaced (validated again)."""
    head, _, rest = path.partition(".")
    if not dataclasses.is_dataclass(cfg):
        raise ValueError(f"config field {path!r}: {type(cfg).__name__} has no fields")
    names = [f.name for f in dataclasses.fields(cfg)]
    if head not in names:
        raise ValueError(f"unknown config field {head!r} in {type(cfg).__name__}; fields: {names}")
    if rest:
        value = replace_path(getattr(cfg, head), rest, value)
    return dataclasses.replace(cfg, **{head: value})


def apply_overrides(cfg: TrainConfig, overrides: Mapping[str, Any]) -> TrainConfig:
    """Apply {"dotted.name": value} overrides in order; unknown names raise ValueError."""
    for path, value in overrides.items():
        try:
            cfg = replace_path(cfg, path, value)
        except ValueError as err:
            raise ValueError(f"override {path}={value!r}: {err}") from None
    return cfg


def make_config(
    preset: str | None = None,
    backbone: str | None = None,
    seed: int | None = None,
    run_dir: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> TrainConfig:
    """A preset (default: `default_preset()`) with the common options and dotted overrides."""
    cfg = preset_config(preset or default_preset())
    common = common_overrides(backbone, seed, run_dir)
    return apply_overrides(cfg, {**common, **dict(overrides or {})})


def common_overrides(
    backbone: str | None = None, seed: int | None = None, run_dir: str | None = None
) -> dict[str, Any]:
    """The dotted overrides of the common options (None: leave the field as it is)."""
    common: dict[str, Any] = {}
    if backbone is not None:
        if backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {backbone!r}; backbones: {BACKBONES}")
        common["estimator.backbone.kind"] = backbone
    if seed is not None:
        common["run.seed"] = seed
    if run_dir is not None:
        common["run.run_dir"] = str(run_dir)
    return common


def to_dict(cfg: Any) -> dict[str, Any]:
    """The config as nested JSON-able dicts (tuples become lists in JSON)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _coerce(tp: Any, value: Any) -> Any:
    """Rebuild `value` (from JSON) as type `tp`: dataclasses recursively, lists as tuples."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        for option in options:
            if dataclasses.is_dataclass(option) and isinstance(value, Mapping):
                return from_dict(option, value)
        return _coerce(options[0], value) if len(options) == 1 else _tuples(value)
    if dataclasses.is_dataclass(tp) and isinstance(value, Mapping):
        return from_dict(tp, value)
    return _tuples(value)


def _tuples(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return tuple(_tuples(v) for v in value)
    return value


def from_dict(cls: type, data: Mapping[str, Any]) -> Any:
    """Inverse of `to_dict` for dataclass `cls`; unknown keys raise ValueError."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no fields {unknown}")
    return cls(**{k: _coerce(hints[k], v) for k, v in data.items()})


def save_config(cfg: TrainConfig, path: str | Path, preset: str | None = None) -> None:
    """Write the resolved config as JSON (with the preset it started from)."""
    payload = {"preset": preset, "config": to_dict(cfg)}
    Path(path).write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")


def load_config(path: str | Path) -> TrainConfig:
    """Read a config written by `save_config` (or a bare `to_dict` JSON)."""
    return load_config_and_preset(path)[0]


def load_config_and_preset(path: str | Path) -> tuple[TrainConfig, str | None]:
    """A config written by `save_config` and the preset it started from (None if not recorded)."""
    data = json.loads(Path(path).read_text())
    preset = data.get("preset") if "config" in data else None
    return from_dict(TrainConfig, data.get("config", data)), preset


# ----------------------------------------------------------------------------------------------
# Command line (tyro)
# ----------------------------------------------------------------------------------------------


def _preset_arg(argv: Sequence[str]) -> tuple[str | None, list[str]]:
    """Split `--preset NAME` / `--preset=NAME` off argv (it picks the defaults tyro shows)."""
    rest, preset, it = [], None, iter(argv)
    for arg in it:
        if arg == "--preset":
            preset = next(it, None)
            if preset is None:
                raise ValueError("--preset needs a value: " + ", ".join(PRESETS))
        elif arg.startswith("--preset="):
            preset = arg.split("=", 1)[1]
        else:
            rest.append(arg)
    return preset, rest


def _shortcut(rest: list[str], flag: str) -> tuple[str | None, list[str]]:
    out, value, i = [], None, 0
    while i < len(rest):
        arg = rest[i]
        if arg == flag:
            if i + 1 >= len(rest):
                raise ValueError(f"{flag} needs a value")
            value, i = rest[i + 1], i + 2
            continue
        if arg.startswith(flag + "="):
            value = arg.split("=", 1)[1]
        else:
            out.append(arg)
        i += 1
    return value, out


def _peek(rest: Sequence[str], flag: str) -> str | None:
    """The value of `flag VALUE` / `flag=VALUE` in `rest` (the last one), without removing it."""
    return _shortcut(list(rest), flag)[0]


def _resume_base(run_dir: str, preset: str | None) -> tuple[TrainConfig, str | None] | None:
    """The stored config of the run in `run_dir` (and its preset) as a resume's defaults."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        return None  # train() reports a run dir with nothing to resume
    try:
        stored, stored_preset = load_config_and_preset(path)
    except (ValueError, TypeError, json.JSONDecodeError) as err:
        raise ValueError(f"--resume: cannot read {path}: {err}") from None
    if preset is not None and stored_preset is not None and preset != stored_preset:
        raise ValueError(
            f"--resume: {run_dir} was started from --preset {stored_preset}, not {preset}; a resume "
            "continues the run's stored config (config.json): pass only the fields to change"
        )
    # A time budget belongs to one call, a warm start to a run's first call, the progress bar and
    # the device layout to one machine: none of them carries over (their defaults apply).
    fresh = RunConfig()
    once = {
        f"run.{name}": getattr(fresh, name)
        # init_curriculum before init_from: each override is checked on its own, and the flag
        # without its source is refused
        for name in (
            "time_budget_min",
            "init_curriculum",
            "init_from",
            "progress",
            "distributed",
            "num_devices",
        )
    }
    return apply_overrides(stored, once), stored_preset or preset


SHORTCUTS = ("--preset", "--backbone", "--seed", "--run-dir", "--resume", "--time-budget-min",
             "--init-from")  # fmt: skip


def _check_plain_flags(rest: Sequence[str]) -> None:
    """Refuse a dotless flag that is no shortcut (tyro's suggestions list only dotted fields)."""
    import difflib

    for arg in rest:
        flag = arg.split("=", 1)[0]
        if not flag.startswith("--") or "." in flag or flag in ("--help", "--resume"):
            continue
        near = difflib.get_close_matches(flag, SHORTCUTS, n=1, cutoff=0.6)
        hint = f"did you mean {near[0]}? " if near else ""
        raise ValueError(
            f"unknown option {flag}: {hint}the shortcuts are {', '.join(SHORTCUTS)}; every other "
            "option is a config field, --<section>.<field> (see --help)"
        )


def parse_args(argv: Sequence[str] | None = None) -> tuple[TrainConfig, str]:
    """Parse the training command line into (config, preset name).

    `--preset tiny|paper` picks the defaults (default: `default_preset()`); `--backbone`,
    `--seed`, `--run-dir`, `--resume`, `--time-budget-min` and `--init-from` are shortcuts for
    their config fields; every other
    field is `--<section>.<field>` (e.g. `--ppo.learning-rate 3e-4`, `--env.command.t-forward 8`).
    A resume (`--resume` or `--run.resume`) takes its defaults from the run's own `config.json`,
    so only the fields to change are given again.
    """
    import sys

    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    preset, rest = _preset_arg(argv)
    backbone, rest = _shortcut(rest, "--backbone")
    seed, rest = _shortcut(rest, "--seed")
    run_dir, rest = _shortcut(rest, "--run-dir")
    budget, rest = _shortcut(rest, "--time-budget-min")
    init_from, rest = _shortcut(rest, "--init-from")
    _check_plain_flags(rest)
    resume = "--resume" in rest or "--run.resume" in rest
    rest = [a for a in rest if a != "--resume"]
    run_dir_value = run_dir if run_dir is not None else _peek(rest, "--run.run-dir")
    if resume and run_dir_value is None:
        raise ValueError("--resume needs --run-dir DIR: the run directory to continue")
    if seed is not None:
        try:
            seed = int(seed)
        except ValueError:
            raise ValueError(f"--seed needs an integer, got {seed!r}") from None
    stored = _resume_base(run_dir_value, preset) if resume else None
    if stored is None:
        preset = preset or default_preset()
        base = make_config(preset, backbone=backbone, seed=seed, run_dir=run_dir)
    else:
        base, preset = stored[0], stored[1] or default_preset()
        base = apply_overrides(base, common_overrides(backbone, seed, run_dir))
    extra: dict[str, Any] = {"run.resume": True} if resume else {}
    if budget is not None:
        try:
            extra["run.time_budget_min"] = float(budget)
        except ValueError:
            raise ValueError(f"--time-budget-min needs minutes, got {budget!r}") from None
    if init_from is not None:
        extra["run.init_from"] = init_from
    base = apply_overrides(base, extra)
    cfg = tyro.cli(
        TrainConfig,
        default=base,
        args=rest,
        prog="train.py",
        description=(
            "Train the LF2WB estimator + policy with windowed PPO. Shortcuts: --preset tiny|paper, "
            f"--backbone {{{','.join(BACKBONES)}}}, --seed N, --run-dir DIR, --resume (the run's "
            "config.json gives the defaults), --time-budget-min MIN, --init-from RUN_OR_CHECKPOINT."
        ),
    )
    return cfg, preset
