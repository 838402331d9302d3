"""Constant time, measured: the exported ONNX step in onnxruntime, CPU, batch 1, ONE thread.

For each backbone (DeltaNet, Transformer-XL) the policy is exported with `lf2wb_jax.export`,
then run for 3000 steps of one episode with the state fed back; the per-step latency of
`session.run` alone is reported as p50/p99 in the windows of steps 1-100, 1000-1100 and
2900-3000 (1-based), so a cost that grows with the episode shows as a trend across windows.
The table also gives the state size and the largest |onnxruntime - JAX| over the episode.

    python benchmarks/bench_export.py --size tiny --out bench_export_tiny.md           # < 1 min CPU
    python benchmarks/bench_export.py --size full --out bench_export_full.md           # paper sizes
    python benchmarks/bench_export.py --size full --episode env --out ...              # MJX-recorded

`--size full` uses the paper preset networks (random weights unless `--run-dir KIND=DIR` names a
trained run: latency does not depend on the weights). `--episode env` records the episode from
the preset's env driven by the first backbone's JAX policy (MJX: slow to compile on CPU);
`scripted` (the default) uses `export.scripted_episode`.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

# Runnable as `python benchmarks/bench_export.py` from a checkout without installing the package.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._report import emit  # noqa: E402
from lf2wb_jax import config as config_lib  # noqa: E402
from lf2wb_jax import export, train  # noqa: E402
from lf2wb_jax.jax_setup import enable_compilation_cache  # noqa: E402
from lf2wb_jax.normalizer import init_normaliser  # noqa: E402
from networks.estimator import example_obs  # noqa: E402

WINDOWS = ((1, 100), (1000, 1100), (2900, 3000))  # 1-based, inclusive
BACKBONES = ("deltanet", "transformer_xl")


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (platform.processor() elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def random_policy(preset: str, kind: str, seed: int = 0) -> train.LoadedPolicy:
    """A policy of `preset` sizes with random weights and an identity normaliser."""
    cfg = config_lib.make_config(preset, backbone=kind)
    nets = train.build_networks(cfg, 12)
    cam = cfg.env.camera
    obs = example_obs(1, (cam.height, cam.width), 45, cfg.estimator.map_shape, 9)
    k1, k2 = jax.random.split(jax.random.key(seed))
    params = {
        "estimator": nets.estimator.init(k1, obs),
        "actor_critic": nets.actor_critic.init(k2, obs),
    }
    norm = init_normaliser({"proprio": jnp.zeros(45), "params": jnp.zeros(9)})
    return train.LoadedPolicy(cfg, params, norm, nets.estimator, nets.actor_critic, 0, Path())


def record_env_episode(step: export.PolicyStep, cfg, steps: int, seed: int = 0) -> dict:
    """proprio/depth/depth_age of `steps` env steps driven by the exported JAX step (one env,
    auto-reset; the policy state restarts with each episode)."""
    from envs import registry
    from envs.wrappers import wrap_for_training

    env = wrap_for_training(registry.make(cfg.run.env_name, config=cfg.env), 1)
    init = tuple(jnp.asarray(step.initial_state[n]) for n in step.state_names)
    n_out = len(step.outputs) - len(init)

    def body(carry, _):
        env_state, state = carry
        o = env_state.obs
        obs = (o["proprio"][0], o["depth"][0], o["depth_age"][0])
        outs = step.fn(*obs, *state)
        env_state = env.step(env_state, outs[1][None])
        done = env_state.done[0] > 0.5
        state = tuple(jnp.where(done, i, s) for i, s in zip(init, outs[n_out:], strict=True))
        return (env_state, state), obs

    run = jax.jit(lambda s: jax.lax.scan(body, (s, init), None, length=steps)[1])
    proprio, depth, age = run(env.reset(jax.random.PRNGKey(seed)))
    return {
        "proprio": np.asarray(proprio),
        "depth": np.asarray(depth),
        "depth_age": np.asarray(age),
    }


def window_stats(times_s: np.ndarray) -> list[tuple[float, float]]:
    """(p50, p99) in ms for each window of WINDOWS that fits in the episode."""
    stats = []
    for lo, hi in WINDOWS:
        if hi <= len(times_s):
            w = times_s[lo - 1 : hi] * 1e3
            stats.append((float(np.percentile(w, 50)), float(np.percentile(w, 99))))
    return stats


def bench_one(policy: train.LoadedPolicy, episode: dict, work: Path, warmup: int) -> dict:
    """Export `policy` to ONNX in `work`, time it over `episode`; a row of results."""
    step = export.make_policy_step(policy)
    t0 = time.perf_counter()
    export.write_export(step, work, export.ExportConfig(format="onnx"))
    export_s = time.perf_counter() - t0
    session = export.onnx_session(work / export.ONNX_FILE, threads=1)
    warm = {k: v[:warmup] for k, v in episode.items()}
    export.rollout_onnx(session, step.initial_state, **warm)
    got, times = export.rollout_onnx(
        session, step.initial_state, **episode, timer=time.perf_counter
    )
    ref = export.rollout_jax(step, **episode)
    err = max(
        float(np.max(np.abs(got[k].astype(np.float64) - ref[k])))
        for k in ref
        if np.issubdtype(ref[k].dtype, np.floating)
    )
    return {
        "backbone": policy.config.estimator.backbone.kind,
        "state_bytes": step.state_bytes,
        "onnx_bytes": (work / export.ONNX_FILE).stat().st_size,
        "windows": window_stats(times),
        "all": (float(np.percentile(times * 1e3, 50)), float(np.percentile(times * 1e3, 99))),
        "max_ms": float(times.max() * 1e3),
        "max_err": err,
        "export_s": export_s,
    }


def markdown(rows: list[dict], header: dict) -> str:
    """The results as a Markdown table with the machine named above it."""
    lines = [
        f"CPU: {header['cpu']} (onnxruntime {header['ort']}, CPUExecutionProvider, batch 1, "
        f"intra_op_num_threads=1, inter_op_num_threads=1); JAX device: {header['device']}",
        f"size: {header['size']}; episode: {header['episode']} ({header['steps']} steps, "
        f"after {header['warmup']} untimed warm-up steps); latency = one session.run, ms",
        "",
        "| backbone | state (bytes) | "
        + " | ".join(f"steps {lo}-{hi} p50 / p99" for lo, hi in WINDOWS)
        + " | all p50 / p99 / max | max abs err vs JAX |",
        "|---|---:|" + "---:|" * len(WINDOWS) + "---:|---:|",
    ]
    for r in rows:
        cells = [f"{p50:.3f} / {p99:.3f}" for p50, p99 in r["windows"]]
        cells += ["-"] * (len(WINDOWS) - len(cells))
        a50, a99 = r["all"]
        lines.append(
            f"| {r['backbone']} | {r['state_bytes']} | "
            + " | ".join(cells)
            + f" | {a50:.3f} / {a99:.3f} / {r['max_ms']:.2f} | {r['max_err']:.1e} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", choices=("tiny", "full"), default="tiny")
    parser.add_argument("--out", type=Path, default=None, help="write the table here too")
    parser.add_argument("--episode", choices=("scripted", "env"), default="scripted")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--backbones", default=",".join(BACKBONES))
    parser.add_argument(
        "--run-dir", action="append", default=[], help="KIND=RUN_DIR: a trained policy"
    )
    args = parser.parse_args()
    enable_compilation_cache()
    import onnxruntime as ort

    preset = "tiny" if args.size == "tiny" else "paper"
    runs = dict(item.split("=", 1) for item in args.run_dir)
    kinds = [k for k in args.backbones.split(",") if k]
    policies = [
        train.load_policy(runs[k]) if k in runs else random_policy(preset, k) for k in kinds
    ]
    cfg = policies[0].config
    if args.episode == "env":
        episode = record_env_episode(export.make_policy_step(policies[0]), cfg, args.steps)
    else:
        cam = cfg.env.camera
        episode = export.scripted_episode(
            args.steps,
            45,
            (cam.height, cam.width),
            cam.update_every,
            cfg.env.control.dt,
            cam.max_range,
        )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, policy in enumerate(policies):
            work = Path(tmp) / str(i)
            rows.append(bench_one(policy, episode, work, args.warmup))
    header = {
        "cpu": cpu_name(),
        "ort": ort.__version__,
        "device": jax.devices()[0].device_kind,
        "size": f"{args.size} ({preset} preset)",
        "episode": args.episode,
        "steps": args.steps,
        "warmup": args.warmup,
    }
    table = markdown(rows, header)
    emit(table, args.out)


if __name__ == "__main__":
    main()
