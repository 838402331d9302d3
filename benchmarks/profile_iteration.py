"""Where one training iteration's time goes: its phases in ms and as a share, per env count.

    python benchmarks/profile_iteration.py --preset tiny --reset-capacity 2 \\
        --out /tmp/profile_tiny.md      # CPU check: ~6 min cold on 2 cores, ~1 min cache warm
    python benchmarks/profile_iteration.py --preset paper --num-envs 4096 \\
        --out profile_iteration.md      # one H100, about 4 min
    python benchmarks/profile_iteration.py --preset paper --phases env \\
        --num-envs 1024,2048,4096,8192 --collision feet  # env only: ~1.5 min per count and mode

Every phase is its own jitted function, compiled ahead of time (compile seconds are printed and
tabled), called once to warm up, then timed over --reps calls with `block_until_ready` (the
median; bench_env.py's two scans report their best, as that script does). Rollout phases are
timed per control step and scale with the window length K: depth by K / camera.update_every,
the auto-reset by K x the share of steps on which some env finished (counted in the measured
rollout). The iteration is the measured rollout (`ppo.collect_window` over --rollout-steps
steps, scaled to K) + GAE + each epoch (`ppo.optimise_window` run with one epoch, GAE
subtracted). Indented rows are parts of the row above them and are not added again; a
"remainder" row is its parent minus its measured parts (glue, and what XLA fuses across them).
The estimator's share counts its rollout step and its replay (forward + backward) in every
minibatch of every epoch.

Before timing, the batch's episode step counters are spread over the episode, as they are
mid-training, so envs time out (and reset) on most steps. The optimisation runs on a synthetic
window of the real shapes (random floats): its cost does not depend on the values. --kernels
adds the top GPU kernels of the rollout and of one epoch (benchmarks/profile_kernels.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks._report import write_report  # noqa: E402
from benchmarks.bench_env import bench_bare, bench_full  # noqa: E402
from envs import registry  # noqa: E402
from envs.elevation import sample_elevation_map  # noqa: E402
from envs.wrappers import wrap_for_training  # noqa: E402
from lf2wb_jax import ppo  # noqa: E402
from lf2wb_jax.config import TrainConfig, default_preset, make_config  # noqa: E402
from lf2wb_jax.jax_setup import enable_compilation_cache  # noqa: E402
from lf2wb_jax.train import FAST_COMPILE_OPTIONS, build_trainer  # noqa: E402
from networks.actor_critic import gaussian_log_prob, sample_action  # noqa: E402

ESTIMATOR_BAR = 0.15  # issue 16: above this share a fused delta-rule kernel is worth its GPU time
ENV_BAR = 0.85  # issue 16: full env steps/s >= 0.85 x bare MJX physics steps/s

Timing = tuple[float | None, float | None]  # (compile s, ms per call); None where it failed


@dataclasses.dataclass
class Row:
    """One phase: ms per call, calls per iteration, nesting level (0 adds to the iteration)."""

    name: str
    ms: float | None
    calls: float
    compile_s: float | None = None
    level: int = 0
    note: str = ""

    @property
    def per_iteration(self) -> float | None:
        """ms per iteration (None where the phase failed)."""
        return None if self.ms is None else self.ms * self.calls


@dataclasses.dataclass
class Section:
    """The rows of one (collision, num_envs) and the summary figures read from them."""

    collision: str
    num_envs: int
    reset_capacity: int
    rows: list[Row]
    comparison: list[Row]
    summary: dict[str, float | None]
    notes: list[str]


class Timer:
    """AOT-compiles, warms up and times jitted phases; a failing phase is reported, not raised."""

    def __init__(self, reps: int) -> None:
        self.reps = reps
        self.failures: list[str] = []
        self.kept: dict[str, tuple[Any, tuple]] = {}

    def run(
        self,
        name: str,
        fn: Callable,
        *args: Any,
        reps: int | None = None,
        advance: Callable[[Any, tuple], tuple] | None = None,
        keep: bool = False,
    ) -> tuple[float | None, list[float], Any]:
        """(compile s, [ms of each timed call], last output) of jit(fn)(*args).

        `advance(out, args) -> args` feeds each call's output into the next (a rollout that
        goes on); `keep` holds on to the executable and its arguments for --kernels / --trace.
        """
        try:
            t0 = time.perf_counter()
            exe = jax.jit(fn).lower(*args).compile()
            compile_s = time.perf_counter() - t0
            out = jax.block_until_ready(exe(*args))  # warm-up
            times = []
            for _ in range(self.reps if reps is None else reps):
                if advance is not None:
                    args = advance(out, args)
                t0 = time.perf_counter()
                out = jax.block_until_ready(exe(*args))
                times.append(1e3 * (time.perf_counter() - t0))
        except Exception as err:  # noqa: BLE001 -- one broken phase must not lose the others
            self.failed(name, err)
            return None, [], None
        if keep:
            self.kept[name] = (exe, args)
        med = statistics.median(times) if times else float("nan")
        print(f"  {name}: {med:.3f} ms/call (compile {compile_s:.1f} s)", flush=True)
        return compile_s, times, out

    def time(self, name: str, fn: Callable, *args: Any) -> Timing:
        """(compile s, median ms per call) of jit(fn)(*args)."""
        compile_s, times, _ = self.run(name, fn, *args)
        return compile_s, (statistics.median(times) if times else None)

    def bench(self, name: str, fn: Callable, n: int, *args: Any) -> Timing:
        """(compile + first call s, ms per control step) of a bench_env.py function (steps/s)."""
        try:
            steps_per_s, first = fn(*args)
        except Exception as err:  # noqa: BLE001
            self.failed(name, err)
            return None, None
        ms = 1e3 * n / steps_per_s
        print(f"  {name}: {ms:.3f} ms/step (compile + first call {first:.1f} s)", flush=True)
        return first, ms

    def failed(self, name: str, err: Exception) -> None:
        """Record and print a phase that raised (its rows read n/a)."""
        first_line = str(err).splitlines()[0] if str(err) else ""
        msg = f"{name}: {type(err).__name__}: {first_line}"[:300]
        print(f"  FAILED {msg}", flush=True)
        self.failures.append(msg)


# ----------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------


def spread_episodes(env_state: Any, episode_steps: int, key: jax.Array) -> Any:
    """The batch with its episode step counters spread over [0, each env's episode length), as
    mid-training (the length: info["schedule"] where the env draws phases, else episode_steps)."""
    info = env_state.info
    if not isinstance(info, dict) or "step" not in info:
        return env_state
    end = info["schedule"][..., 1] if "schedule" in info else episode_steps
    u = jax.random.uniform(key, info["step"].shape)
    step = jnp.minimum(jnp.floor(u * end), jnp.asarray(end) - 1).astype(info["step"].dtype)
    return env_state.replace(info=dict(info, step=step))


def synthetic_window(shapes: Any, est_start: Any, key: jax.Array) -> Any:
    """A Window of `shapes` (jax.eval_shape of collect_window): random floats, zero ints and
    flags, frame indices spread over the stored frames, and the given estimator start state."""
    leaves, treedef = jax.tree.flatten(shapes._replace(est_start=None))
    keys = jax.random.split(key, len(leaves))

    def fill(s: jax.ShapeDtypeStruct, k: jax.Array) -> jax.Array:
        if jnp.issubdtype(s.dtype, jnp.floating):
            return (0.1 * jax.random.normal(k, s.shape)).astype(s.dtype)
        return jnp.zeros(s.shape, s.dtype)

    window = jax.tree.unflatten(treedef, [fill(s, k) for s, k in zip(leaves, keys, strict=True)])
    obs, frame_keys = dict(window.obs), getattr(ppo, "FRAME_KEYS", ())
    if frame_keys and frame_keys[0] in obs:  # deduplicated depth: [F, B, H, W] frames
        steps, batch = obs[frame_keys[0]].shape
        frames = obs["depth"].shape[0]
        index = jnp.minimum(jnp.arange(steps) * frames // steps, frames - 1)
        obs[frame_keys[0]] = jnp.broadcast_to(index[:, None], (steps, batch)).astype(
            obs[frame_keys[0]].dtype
        )
    return window._replace(obs=obs, est_start=est_start)


def _yaw(quat: jax.Array) -> jax.Array:
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# ----------------------------------------------------------------------------------------------
# Phases
# ----------------------------------------------------------------------------------------------


def env_phases(
    base_env: Any, env: Any, env_state: Any, args: argparse.Namespace, timer: Timer
) -> dict[str, Timing]:
    """The env: bare MJX vs the full training env (bench_env.py's scans), then its parts."""
    n, steps, reps = env.batch_size, args.env_steps, args.reps
    t: dict[str, Timing] = {}
    t["bare"] = timer.bench("bare MJX physics", bench_bare, n, base_env, n, steps, reps)
    t["full"] = timer.bench(
        "full env step", bench_full, n, base_env, n, steps, reps, env.reset_capacity, env_state
    )
    if args.old_reset and env.reset_capacity < n:
        t["full_old"] = timer.bench(
            "full env step, old reset", bench_full, n, base_env, n, steps, reps, n, env_state
        )
    t["depth"] = timer.time("depth refresh", jax.vmap(base_env.depth_refresh), env_state)
    t["obs"] = timer.time(
        "observation + map",
        jax.vmap(lambda s: base_env._observe(s.pipeline_state, s.info)),
        env_state,
    )
    map_cfg = base_env.cfg.map
    t["map"] = timer.time(
        "elevation map",
        jax.vmap(lambda q: sample_elevation_map(base_env.terrain, q[:3], _yaw(q[3:7]), map_cfg)),
        env_state.pipeline_state.qpos,
    )

    def contacts(d: Any) -> tuple:
        feet = base_env._foot_contacts(d)
        return feet, base_env._body_contacts(d), base_env._rim_height(d.qpos[:3])

    t["contacts"] = timer.time(
        "contacts + fall check", jax.vmap(contacts), env_state.pipeline_state
    )
    if args.physics_step:
        zeros = jnp.zeros((n, base_env.action_size))
        t["physics_step"] = timer.time(
            "physics_step", jax.vmap(base_env.physics_step), env_state, zeros
        )
    # Any count of done envs up to R costs the same (R slots are built): half of R are done.
    done = (jnp.arange(n) < max(1, env.reset_capacity // 2)).astype(jnp.float32)
    done_state = env_state.replace(done=done)
    t["reset"] = timer.time("reset, sparse", env._reset_done, done_state)
    old = wrap_for_training(base_env, n, n)
    t["reset_old"] = timer.time("reset, full (old)", old._reset_done, done_state)
    return t


def rollout_phases(
    cfg: TrainConfig, trainer: Any, state: Any, args: argparse.Namespace, timer: Timer
) -> tuple[dict[str, Timing], float, Any]:
    """Estimator step, actor, and the measured rollout (ms per step); the share of steps with a
    reset, counted in that rollout; the state after it."""
    pc, nets, norm = cfg.ppo, trainer.nets, state.normaliser
    obs = state.env_state.obs
    obs = dict(obs, depth=obs["depth"].astype(pc.depth_dtype).astype(jnp.float32))  # as stored

    def est_step(p: Any, s: Any, o: dict, reset: jax.Array) -> Any:
        nobs = ppo.apply_normaliser(norm, o, pc)
        return nets.estimator.step(p["estimator"], s, ppo.deployable(nobs), reset)

    def act(p: Any, est_out: Any, o: dict, final: dict, keys: jax.Array) -> Any:
        mean, log_std, value = ppo.policy_values(
            nets, p, est_out, ppo.apply_normaliser(norm, o, pc)
        )
        action = jax.vmap(sample_action)(keys, mean, log_std)
        final_value = ppo.critic_value(nets, p, ppo.apply_normaliser(norm, final, pc))
        return action, gaussian_log_prob(mean, log_std, action), value, final_value

    t: dict[str, Timing] = {}
    c, times, out = timer.run(
        "estimator step", est_step, state.params, state.est_state, obs, state.prev_done
    )
    t["estimator"] = (c, statistics.median(times) if times else None)
    t["actor"] = (None, None)
    if out is not None:
        final = state.env_state.info["final_obs"]
        t["actor"] = timer.time(
            "actor + critic + sampling", act, state.params, out[1], obs, final, state.action_keys
        )
    short = dataclasses.replace(pc, window_length=args.rollout_steps)
    c, times, out = timer.run(
        "rollout (collect_window)",
        lambda s: ppo.collect_window(short, trainer.env, nets, s),
        state,
        advance=lambda o, a: (o[0],),
        keep=True,
    )
    t["rollout"] = (c, statistics.median(times) / args.rollout_steps if times else None)
    if out is None:
        return t, 1.0, state
    p_any = float(jnp.mean(jnp.any(out[1].done > 0.5, axis=1)))  # done [S, N]
    return t, p_any, out[0]


def optimisation_phases(
    cfg: TrainConfig, trainer: Any, state: Any, timer: Timer
) -> tuple[dict[str, Timing], list[float]]:
    """GAE, the estimator replay of one minibatch (fwd + bwd), and [ms of each epoch]."""
    pc, nets = cfg.ppo, trainer.nets
    n = pc.num_envs
    t: dict[str, Timing] = {"gae": (None, None), "replay": (None, None)}
    try:
        shapes = jax.eval_shape(lambda s: ppo.collect_window(pc, trainer.env, nets, s)[1], state)
        # The estimator state goes in as an argument: closed over, it would be baked into the
        # program as a constant (128 MiB at 4096 envs).
        window = jax.jit(lambda key, est: synthetic_window(shapes, est, key))(
            jax.random.PRNGKey(7), state.est_state
        )
    except Exception as err:  # noqa: BLE001
        timer.failed("synthetic window", err)
        return t, []
    last_value = jnp.zeros((n,), jnp.float32)

    def run_gae(w: Any, lv: jax.Array) -> Any:
        return ppo.gae(
            w.reward, w.value, w.done, w.truncation, w.final_value, lv, pc.gamma, pc.gae_lambda
        )

    t["gae"] = timer.time("GAE", run_gae, window, last_value)
    one = dataclasses.replace(pc, num_epochs=1)
    c, times, _ = timer.run(
        "epoch (optimise_window, 1 epoch)",
        lambda s, w, lv: ppo.optimise_window(one, nets, s, w, lv),
        state,
        window,
        last_value,
        reps=pc.num_epochs,  # one timed call per epoch, each going on from the last
        advance=lambda o, a: (o[0], *a[1:]),
        keep=True,
    )
    t["epoch"] = (c, None)
    gae_ms = t["gae"][1] or 0.0
    epochs = [ms - gae_ms for ms in times]

    bm = n // pc.num_minibatches
    mb_obs = jax.tree.map(lambda x: jnp.swapaxes(x[:, :bm], 0, 1), window.obs)  # [Bm, T, ...]
    mb_reset = jnp.swapaxes(window.reset[:, :bm], 0, 1)
    mb_start = jax.tree.map(lambda x: x[:bm], window.est_start)

    def replay(p_est: Any, obs: dict, resets: jax.Array, start: Any) -> Any:
        def loss(p: Any) -> jax.Array:
            f32 = dict(obs, depth=obs["depth"].astype(jnp.float32))
            nobs = ppo.apply_normaliser(state.normaliser, f32, pc)
            _, out = nets.estimator.sequence(p, start, ppo.deployable(nobs), resets)
            priv = obs["privileged"]
            map_err = jnp.mean(jnp.square(out.map - priv["map"]))
            return map_err + jnp.mean(jnp.square(out.base_vel - priv["base_vel"]))

        return jax.value_and_grad(loss)(p_est)

    t["replay"] = timer.time(
        "estimator replay fwd+bwd (1 minibatch)",
        replay,
        state.params["estimator"],
        mb_obs,
        mb_reset,
        mb_start,
    )
    return t, epochs


def measure_update(trainer: Any, state: Any, timer: Timer) -> str:
    """One real update (train.py's update_fn), compiled and warmed up, then timed once."""
    try:
        t0 = time.perf_counter()
        exe = trainer.compile_update(state)
        compile_s = time.perf_counter() - t0
        state, _ = jax.block_until_ready(exe(state))
        t0 = time.perf_counter()
        jax.block_until_ready(exe(state))
        s = time.perf_counter() - t0
    except Exception as err:  # noqa: BLE001
        timer.failed("measured update", err)
        return "Measured update (train.py's update_fn): failed."
    print(f"  measured update: {s:.3f} s (compile {compile_s:.1f} s)", flush=True)
    return f"Measured update (train.py's update_fn, after a warm-up): {s:.3f} s (compile {compile_s:.1f} s)."


# ----------------------------------------------------------------------------------------------
# Rows and tables
# ----------------------------------------------------------------------------------------------


def _remainder(parent: float | None, parts: list[Row], k: int, name: str, level: int) -> Row:
    """Row `name`: the parent's ms per control step minus its direct `parts` (scaled per step)."""
    if parent is None or any(r.per_iteration is None for r in parts):
        return Row(name, None, k, level=level)
    return Row(name, parent - sum(r.per_iteration for r in parts) / k, k, level=level)


def iteration_ms(rows: list[Row]) -> float:
    """Sum of the level-0 rows (ms per iteration)."""
    return sum(r.per_iteration for r in rows if r.level == 0 and r.per_iteration is not None)


def build_rows(
    t: dict[str, Timing],
    epochs: list[float],
    cfg: TrainConfig,
    every: int,
    r_cap: int,
    p_any: float,
) -> tuple[list[Row], list[Row]]:
    """(rows of the iteration, rows for comparison) from the measured phases."""
    pc = cfg.ppo
    n, k = pc.num_envs, pc.window_length
    full = "rollout" in t
    top = 1 if full else 0  # the env step's level: under the rollout, or the top itself

    def row(key: str, name: str, calls: float, level: int, note: str = "") -> Row:
        c, ms = t.get(key, (None, None))
        return Row(name, ms, calls, c, level, note)

    sparse = f"auto-reset, sparse ({r_cap} slots)" if r_cap < n else "auto-reset (R >= N: full)"
    parts = [
        row("bare", "bare MJX physics (n_substeps x mjx.step)", k, top + 1),
        row("depth", "depth refresh (on the camera tick)", k / every, top + 1),
        row("obs", "observation + elevation map", k, top + 1),
        row("contacts", "contacts + fall check", k, top + 1),
        row("reset", sparse, k * p_any, top + 1, f"on {p_any:.0%} of the steps"),
    ]
    env_row = row("full", "full env step (wrap_for_training)", k, top)
    rest = _remainder(env_row.ms, parts, k, "env remainder", top + 1)
    rest.note = "PD torques, randomised model, rewards, terminations, bookkeeping"
    env_rows = [env_row, *parts[:3], row("map", "elevation map alone", k, top + 2)]
    env_rows += [*parts[3:], rest]
    rows = env_rows
    if full:
        policy = [
            row("estimator", "estimator step (normalise + step)", k, 1),
            row("actor", "actor + critic + sampling + final value", k, 1),
        ]
        roll = row("rollout", "rollout (collect_window), per step", k, 0)
        roll_rest = _remainder(roll.ms, [env_row, *policy], k, "rollout remainder", 1)
        roll_rest.note = "storing the window, normaliser, metrics, scan glue"
        rows = [roll, *env_rows, *policy, roll_rest, row("gae", "GAE", 1, 0)]
        c_ep = t.get("epoch", (None, None))[0]
        for i, ms in enumerate(epochs):
            name = f"epoch {i + 1} ({pc.num_minibatches} minibatches)"
            rows.append(Row(name, ms, 1, c_ep if i == 0 else None, 0, "incl. normaliser update"))
        if not epochs:
            rows.append(Row(f"epochs ({pc.num_epochs})", None, pc.num_epochs, c_ep))
        bm = n // pc.num_minibatches
        name = f"estimator replay fwd+bwd ({bm} windows; in every epoch)"
        rows.append(row("replay", name, pc.num_minibatches * pc.num_epochs, 1))
    comparison = [row("reset_old", "auto-reset, old full path (all envs)", k * p_any, 0)]
    if "full_old" in t:
        comparison.append(row("full_old", "full env step with the old full reset", k, 0))
    if "physics_step" in t:
        comparison.append(row("physics_step", "physics_step (no depth, no reset)", k, 0))
    return rows, comparison


def summarise(t: dict[str, Timing], rows: list[Row], cfg: TrainConfig, p_any: float | None) -> dict:
    """The summary figures: bare/full ratio, resets, iteration, steps/s, estimator share."""
    n, k = cfg.ppo.num_envs, cfg.ppo.window_length
    ms = {key: v[1] for key, v in t.items()}
    total = iteration_ms(rows) if "rollout" in t else None
    est = None
    rep = next((r for r in rows if r.name.startswith("estimator replay")), None)
    if ms.get("estimator") is not None and rep is not None and rep.per_iteration is not None:
        est = ms["estimator"] * k + rep.per_iteration
    bare, full, old = ms.get("bare"), ms.get("full"), ms.get("full_old")
    return {
        "bare": bare,
        "full": full,
        "ratio": bare / full if bare and full else None,
        "old_ratio": bare / old if bare and old else None,
        "reset_sparse": ms.get("reset"),
        "reset_full": ms.get("reset_old"),
        "p_any": p_any,
        "iteration_ms": total,
        "env_steps_per_s": n * k / (total / 1e3) if total else None,
        "estimator_share": est / total if est and total else None,
    }


def _fmt(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def section_table(sec: Section, cfg: TrainConfig) -> str:
    """Markdown table of one section's phases (ms per call, calls, ms per iteration, share)."""
    total = iteration_ms(sec.rows)
    pc = cfg.ppo
    lines = [
        f"#### {sec.collision}, {sec.num_envs} envs (K = {pc.window_length}, {pc.num_epochs} "
        f"epochs x {pc.num_minibatches} minibatches, reset capacity {sec.reset_capacity})",
        "",
        "| phase | ms / call | calls / iteration | ms / iteration | share | compile s | note |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in sec.rows + [Row("**iteration** (sum of the unindented rows)", total, 1)]:
        share = r.per_iteration / total if r.per_iteration is not None and total else None
        lines.append(
            f"| {'&nbsp;' * 4 * r.level}{r.name} | {_fmt(r.ms, '.3f')} | {r.calls:g} | "
            f"{_fmt(r.per_iteration, ',.1f')} | {_fmt(share, '.1%')} | "
            f"{_fmt(r.compile_s, '.1f')} | {r.note} |"
        )
    lines += ["", "Not in the iteration (for comparison):", ""]
    lines += ["| phase | ms / call | calls / iteration | ms / iteration | compile s |"]
    lines += ["|---|---:|---:|---:|---:|"]
    for r in sec.comparison:
        lines.append(
            f"| {r.name} | {_fmt(r.ms, '.3f')} | {r.calls:g} | "
            f"{_fmt(r.per_iteration, ',.1f')} | {_fmt(r.compile_s, '.1f')} |"
        )
    return "\n".join(lines + ([""] + sec.notes if sec.notes else []))


def summary_table(sections: list[Section]) -> str:
    """One row per (collision, envs) with the issue's bars."""
    lines = [
        "| collision | envs | R | bare MJX ms/step | full env ms/step | full / bare steps/s "
        f"(bar {ENV_BAR}) | old-reset env / bare | reset sparse ms | reset full ms | steps "
        "with a reset | iteration s | env steps/s incl. learning | estimator share (bar 15%) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for s in sections:
        q = s.summary
        share = q["estimator_share"]
        above = None if share is None else ("above" if share > ESTIMATOR_BAR else "below")
        share_txt = "n/a" if share is None else f"{share:.1%} ({above})"
        it = q["iteration_ms"]
        lines.append(
            f"| {s.collision} | {s.num_envs} | {s.reset_capacity} | {_fmt(q['bare'], '.2f')} | "
            f"{_fmt(q['full'], '.2f')} | {_fmt(q['ratio'], '.2f')} | "
            f"{_fmt(q['old_ratio'], '.2f')} | {_fmt(q['reset_sparse'], '.2f')} | "
            f"{_fmt(q['reset_full'], '.2f')} | {_fmt(q['p_any'], '.0%')} | "
            f"{_fmt(None if it is None else it / 1e3, '.2f')} | "
            f"{_fmt(q['env_steps_per_s'], ',.0f')} | {share_txt} |"
        )
    return "\n".join(lines)


def report(
    sections: list[Section], cfgs: list[TrainConfig], args: argparse.Namespace, failures: list
) -> str:
    """The whole Markdown report: device, summary, one phase table per section, failures."""
    dev = jax.devices()[0]
    lines = [
        f"### One training iteration by phase ({args.preset} preset, {cfgs[0].backbone}) on "
        f"{dev.device_kind} ({jax.default_backend()}, jax {jax.__version__})",
        "",
        f"Separately jitted phases, {args.reps} timed calls each after a warm-up (median; the "
        f"bench_env.py scans: best of {args.reps} scans of {args.env_steps} steps); the rollout "
        f"measured over {args.rollout_steps} steps and scaled to K. Command: "
        f"`python benchmarks/profile_iteration.py {' '.join(sys.argv[1:])}`.",
        "",
        summary_table(sections),
    ]
    for sec, cfg in zip(sections, cfgs, strict=True):
        lines += ["", section_table(sec, cfg)]
    if failures:
        lines += ["", "Phases that failed:", ""] + [f"- `{f}`" for f in failures]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------


def profile_env_count(
    cfg: TrainConfig, base_env: Any, args: argparse.Namespace, timer: Timer
) -> Section:
    """Every phase of one iteration for cfg.ppo.num_envs envs (or the env phases alone)."""
    n = cfg.ppo.num_envs
    env_cfg = base_env.cfg
    env = wrap_for_training(base_env, n, args.reset_capacity)
    key = jax.random.PRNGKey(cfg.run.seed)
    print(f"== {env_cfg.control.collision}, {n} envs, reset capacity {env.reset_capacity}")
    t0 = time.perf_counter()
    full = args.phases == "all"
    trainer = build_trainer(cfg, env=env, local_env=env, donate=False) if full else None
    state = trainer.init(key) if full else None
    env_state = state.env_state if full else jax.jit(env.reset)(key)
    env_state = spread_episodes(env_state, env_cfg.episode_steps, jax.random.fold_in(key, 1))
    jax.block_until_ready(env_state)
    print(f"  setup (build, init, first reset): {time.perf_counter() - t0:.1f} s", flush=True)

    t = env_phases(base_env, env, env_state, args, timer)
    notes, epochs, p_any = [], [], 1.0
    if full:
        state = state._replace(env_state=env_state)
        t_roll, p_any, state = rollout_phases(cfg, trainer, state, args, timer)
        t_opt, epochs = optimisation_phases(cfg, trainer, state, timer)
        t.update(t_roll, **t_opt)
        if args.measure_iteration:
            notes.append(measure_update(trainer, state, timer))
    else:
        notes.append("Env phases only (--phases env): the reset is counted on every step.")
    rows, comparison = build_rows(
        t, epochs, cfg, env_cfg.camera.update_every, env.reset_capacity, p_any
    )
    summary = summarise(t, rows, cfg, p_any if full else None)
    return Section(
        env_cfg.control.collision, n, env.reset_capacity, rows, comparison, summary, notes
    )


def _kernels(timer: Timer) -> str:
    """Top GPU kernels of the kept executables (the rollout, one epoch)."""
    from benchmarks.profile_kernels import top_kernels

    return "\n".join(
        f"#### Kernels: {name}\n\n{top_kernels(exe, call_args, reps=2)}"
        for name, (exe, call_args) in timer.kept.items()
    )


def _trace(timer: Timer, path: Path) -> None:
    """One call of each kept executable under jax.profiler.trace(path)."""
    with jax.profiler.trace(str(path)):
        for exe, call_args in timer.kept.values():
            jax.block_until_ready(exe(*call_args))


def main() -> None:
    """Command line: profile every (collision, num_envs) and write the Markdown report."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=("tiny", "paper"), default=None)
    p.add_argument("--backbone", default=None)
    p.add_argument("--num-envs", default=None, help="comma list (default: the preset's)")
    p.add_argument("--collision", default=None, help="comma list of env.control.collision values")
    p.add_argument("--phases", choices=("all", "env"), default="all")
    p.add_argument("--reset-capacity", type=int, default=None, help="R (default: the wrapper's)")
    p.add_argument("--rollout-steps", type=int, default=None, help="steps of the timed rollout")
    p.add_argument("--env-steps", type=int, default=None, help="steps per bench_env.py scan")
    p.add_argument("--reps", type=int, default=None, help="timed calls per phase")
    p.add_argument("--old-reset", action="store_true", help="also the env step, old full reset")
    p.add_argument("--physics-step", action="store_true", help="also Lite3Env.physics_step alone")
    p.add_argument("--measure-iteration", action="store_true", help="also time the real update")
    p.add_argument("--kernels", action="store_true", help="top GPU kernels: rollout, one epoch")
    p.add_argument("--trace", type=Path, default=None, help="write a jax.profiler trace here")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    if args.preset == "tiny":
        # The tiny preset's fast compiles (train.py's run.fast_compile) for every phase alike,
        # bench_env.py's scans included: set before anything starts the backend.
        flags = " ".join(f"--{k}={str(v).lower()}" for k, v in FAST_COMPILE_OPTIONS.items())
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()
    enable_compilation_cache()
    args.preset = args.preset or default_preset()
    base = make_config(args.preset, backbone=args.backbone)
    counts = [int(x) for x in args.num_envs.split(",")] if args.num_envs else [base.ppo.num_envs]
    modes = args.collision.split(",") if args.collision else [base.env.control.collision]
    every = base.env.camera.update_every
    args.rollout_steps = min(args.rollout_steps or 4 * every, base.ppo.window_length)
    args.env_steps = args.env_steps or (10 if args.preset == "tiny" else 20)
    args.reps = args.reps or (3 if args.preset == "tiny" else 2)

    t_start = time.perf_counter()
    sections: list[Section] = []
    cfgs: list[TrainConfig] = []
    failures: list[str] = []
    kernels = ""
    for mode in modes:
        overrides = {"env.control.collision": mode, "run.num_devices": 1}
        cfg_mode = make_config(args.preset, backbone=args.backbone, overrides=overrides)
        base_env = registry.make(cfg_mode.run.env_name, config=cfg_mode.env)
        for n in counts:
            cfg = dataclasses.replace(cfg_mode, ppo=dataclasses.replace(cfg_mode.ppo, num_envs=n))
            timer = Timer(args.reps)
            sections.append(profile_env_count(cfg, base_env, args, timer))
            cfgs.append(cfg)
            failures += timer.failures
            if args.kernels and timer.kept:
                kernels += f"\n### {mode}, {n} envs\n\n{_kernels(timer)}"
            if args.trace is not None and timer.kept:
                _trace(timer, args.trace / f"{mode}_{n}")
            text = report(sections, cfgs, args, failures) + kernels
            if args.out is not None:  # rewritten after each section: a cut-off run keeps its part
                write_report(text, args.out)
            print(f"  [{time.perf_counter() - t_start:.0f} s so far]", flush=True)
    print(text)
    print(f"wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
