"""Control steps per second of the Lite3 env: bare MJX physics vs the full env, per batch size.

(a) bare: the same MjModel (terrain hfield, collision mode), n_substeps x mjx.step per control
    step with a constant ctrl, vmapped over the batch; nothing else.
(b) full: the training stack (wrap_for_training): PD substeps, randomised physics, rewards,
    termination, elevation map every step, depth ray cast on the 10 Hz tick, auto-reset with the
    curriculum.
Both run `--steps` control steps inside one jitted lax.scan (dispatch amortised), timed after a
warm-up call. Prints a Markdown table naming the device and writes it to --out.

    python benchmarks/bench_env.py --size tiny --out /tmp/bench_env.md          # CPU check, < 1 min
    python benchmarks/bench_env.py --size full --out bench_env.md               # 1024/4096/8192
    python benchmarks/bench_env.py --size full --batches 4096 --modes feet feet_shanks all --bare-only
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from mujoco import mjx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import envs  # noqa: E402
from benchmarks._report import emit  # noqa: E402
from envs import constants as C  # noqa: E402
from envs.lite3 import Lite3Env  # noqa: E402
from envs.terrain import lane_start  # noqa: E402
from envs.wrappers import wrap_for_training  # noqa: E402
from lf2wb_jax.jax_setup import enable_compilation_cache  # noqa: E402

if TYPE_CHECKING:
    from brax.envs.base import State


def _time(fn, carry, repeats: int) -> tuple[float, float]:
    """(compile+first-call seconds, best seconds of `repeats` further calls)."""
    t0 = time.perf_counter()
    carry = jax.block_until_ready(fn(carry))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        carry = jax.block_until_ready(fn(carry))
        best = min(best, time.perf_counter() - t0)
    return first, best


def bench_bare(env: Lite3Env, batch: int, steps: int, repeats: int) -> tuple[float, float]:
    """Steps/s and compile s of bare MJX physics for `batch` envs."""
    model = env.mjx_model
    n_sub = env.cfg.control.n_substeps
    start = lane_start(env.cfg.terrain, 0, 0)
    qpos = jnp.concatenate(
        [start + jnp.array([0.0, 0.0, C.NOMINAL_BASE_HEIGHT]), jnp.array([1.0, 0, 0, 0]), env._q0]
    )
    one = mjx.make_data(model).replace(qpos=qpos)
    data = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), one)

    def control_step(d: mjx.Data, _: None) -> tuple[mjx.Data, None]:
        def sub(d: mjx.Data, _: None) -> tuple[mjx.Data, None]:
            return jax.vmap(mjx.step, in_axes=(None, 0))(model, d), None

        return jax.lax.scan(sub, d, None, length=n_sub)[0], None

    run = jax.jit(lambda d: jax.lax.scan(control_step, d, None, length=steps)[0])
    first, best = _time(run, data, repeats)
    return batch * steps / best, first


def bench_full(
    env: Lite3Env,
    batch: int,
    steps: int,
    repeats: int,
    reset_capacity: int | None = None,
    state: State | None = None,
) -> tuple[float, float]:
    """Steps/s and compile s of the full training env for `batch` envs (random actions).

    `reset_capacity`: the auto-reset's R (None: its default; `batch`: the full-reset path).
    `state`: the batch State[batch] to start from (default: a fresh reset).
    """
    train_env = wrap_for_training(env, batch, reset_capacity)
    if state is None:
        state = jax.jit(train_env.reset)(jax.random.PRNGKey(0))

    def body(carry: tuple, _: None) -> tuple[tuple, None]:
        s, key = carry
        key, k = jax.random.split(key)
        action = 0.3 * jax.random.normal(k, (batch, env.action_size))
        return (train_env.step(s, action), key), None

    run = jax.jit(lambda c: jax.lax.scan(body, c, None, length=steps)[0])
    first, best = _time(run, (state, jax.random.PRNGKey(1)), repeats)
    return batch * steps / best, first


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--size", choices=("tiny", "full"), default="tiny")
    p.add_argument("--batches", type=int, nargs="*", default=None)
    p.add_argument(
        "--modes", nargs="*", default=["feet_shanks"], help="ControlConfig.collision values"
    )
    p.add_argument("--steps", type=int, default=None, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--bare-only", action="store_true")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    enable_compilation_cache()

    tiny = args.size == "tiny"
    batches = args.batches or ([4] if tiny else [1024, 4096, 8192])
    steps = args.steps or (10 if tiny else 100)
    base_cfg = envs.tiny_config() if tiny else envs.default_config()
    device = jax.devices()[0].device_kind
    rows = []
    for mode in args.modes:
        env = envs.make(config=base_cfg, control={"collision": mode})
        for b in batches:
            bare, c_bare = bench_bare(env, b, steps, args.repeats)
            if args.bare_only:
                rows.append((mode, b, bare, None, None, c_bare, None))
            else:
                full, c_full = bench_full(env, b, steps, args.repeats)
                rows.append((mode, b, bare, full, full / bare, c_bare, c_full))
            print(rows[-1], flush=True)

    hf = env.mj_model.hfield_nrow[0] * env.mj_model.hfield_ncol[0]
    cam = base_cfg.camera
    lines = [
        f"### Lite3 env throughput ({args.size}) on {device} ({jax.default_backend()})",
        "",
        f"hfield {env.mj_model.hfield_nrow[0]} x {env.mj_model.hfield_ncol[0]} ({hf / 1e6:.2f} M cells), "
        f"camera {cam.width} x {cam.height} every {cam.update_every} steps, {steps} control steps "
        f"per timed scan, best of {args.repeats}; control step = {base_cfg.control.n_substeps} "
        "physics steps.",
        "",
        "| collision | envs | bare MJX steps/s | full env steps/s | full / bare | compile bare s | compile full s |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for mode, b, bare, full, ratio, cb, cf in rows:
        fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
        lines.append(
            f"| {mode} | {b} | {bare:,.0f} | {fmt(full, ',.0f')} | {fmt(ratio, '.2f')} | {cb:.1f} | {fmt(cf, '.1f')} |"
        )
    table = "\n".join(lines)
    emit(table, args.out)


if __name__ == "__main__":
    main()
