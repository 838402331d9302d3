"""What the env pays a policy that cannot walk yet: zero actions and Gaussian action noise.

Rolls `--envs` envs (terrain types cycled) from one curriculum level for `--steps` control steps
with actions ~ N(0, std^2) (std 0 = the default pose held), for each `--std` and each `--set`
variant of the paper env, and reports per variant: how long the episodes last (the first one
per env, capped at --steps), why they end (and whether nose up), the mean forward velocity, the
step reward, the share of alive steps whose unclipped total is below 0 (`only_positive_rewards`
turns those into 0: no signal), and the largest penalty terms. The first question for a learner that does not learn: does moving earn
more than standing, and does exploring cost more than the task pays?

    python benchmarks/untrained_rollout.py --size tiny --steps 40 --out /tmp/untrained.md  # check
    python benchmarks/untrained_rollout.py --std 0,0.5,0.84 --set "" \\
        --set "episode.thigh_contact_terminates=true,terrain.level_deltas=[0.1,0.2,...,1.0]" \\
        --set control.action_scale=0.125 --out docs/tables/untrained_rollout.md  # CPU, ~5 min

A variant is one `--set` of comma-separated `field.path=value` env overrides ("" = the
defaults; values parsed as JSON, else kept as strings). Physics only (`Lite3Env.physics_step`:
no depth frames, which do not change rewards or terminations), one jitted scan per variant.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import envs  # noqa: E402
from benchmarks._report import emit  # noqa: E402
from envs import rewards  # noqa: E402
from envs.lite3 import CAUSES, Lite3Env  # noqa: E402
from lf2wb_jax.jax_setup import device_description, enable_compilation_cache  # noqa: E402


def parse_variant(text: str) -> dict[str, Any]:
    """`"a.b=1,c=[0,1],d=x"` -> {"a.b": 1, "c": (0, 1), "d": "x"}; "" -> {} (JSON where it parses)."""
    out: dict[str, Any] = {}
    items = re.split(r",(?![^\[]*\])", text)  # commas outside [...] lists separate items
    for item in filter(None, (s.strip() for s in items)):
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set item {item!r}: expected field.path=value")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out[key] = tuple(parsed) if isinstance(parsed, list) else parsed  # configs hold tuples
    return out


def make_rollout(env: Lite3Env, n: int, steps: int, level: int) -> Any:
    """A jitted (key [2], std []) -> per-step arrays [steps, n] of one rollout of `n` envs (types
    cycled) on `level` with actions ~ N(0, std^2); std is traced, so one compile serves all."""
    types = jnp.arange(n, dtype=jnp.int32) % env.cfg.terrain.num_types
    levels = jnp.full(n, level, jnp.int32)

    def start(k, lv, ty):
        return env.reset_on_lane(k, lv, ty, jnp.int32(0), render=False)

    def body(carry, key):
        s, alive, std = carry
        s = jax.vmap(env.physics_step)(s, std * jax.random.normal(key, (n, 12)))
        terms = {k: s.metrics[f"reward/{k}"] for k in rewards.TERMS}
        raw = rewards.alive_total(terms)
        out = {"alive": alive, "done": s.done > 0.5, "cause": s.info["termination_cause"]}
        # World x velocity along the lane, and the world z of the body's x axis (> 0: nose up);
        # physics_step does not auto-reset, so an ended env keeps its last pose here.
        w, x, y, z = (s.pipeline_state.qpos[:, 3 + i] for i in range(4))
        out.update(vx=s.pipeline_state.qvel[:, 0], nose=2.0 * (x * z - w * y))
        out.update(reward=s.reward, raw=raw, **terms)
        return (s, alive & (s.done < 0.5), std), out

    @jax.jit
    def run(key: jax.Array, std: jax.Array) -> dict:
        k_reset, k_steps = jax.random.split(key)
        state = jax.vmap(start)(jax.random.split(k_reset, n), levels, types)
        carry = (state, jnp.ones(n, bool), std)
        return jax.lax.scan(body, carry, jax.random.split(k_steps, steps))[1]

    return run


def summarise(o: dict, steps: int) -> dict[str, Any]:
    """Episode length, causes, reward and clip share from `make_rollout`'s arrays (alive steps)."""
    done = o["done"]
    ended = done.any(0)
    first = np.where(ended, done.argmax(0) + 1, steps)
    causes = [CAUSES[int(o["cause"][f - 1, i])] for i, f in enumerate(first) if ended[i]]
    nose_up = sum(int(o["nose"][f - 1, i] > 0) for i, f in enumerate(first) if ended[i])
    alive = o["alive"]
    penalties = {k: float(o[k][alive].mean()) for k in rewards.TERMS if k != "termination"}
    worst = sorted(penalties.items(), key=lambda kv: kv[1])[:3]
    return {
        "length": float(first.mean()),
        "ended": f"{int(ended.sum())}/{len(first)}",
        "causes": ", ".join(f"{c} {causes.count(c)}" for c in sorted(set(causes))) or "-",
        "reward": float(o["reward"][alive].mean()),
        "clipped": float((o["raw"][alive] < 0).mean()),
        "tracking": float(o["tracking_lin_vel"][alive].mean()),
        "vx": float(o["vx"][alive].mean()),
        "nose_up": f"{nose_up}/{int(ended.sum())}",
        "worst": ", ".join(f"{k} {v:+.4f}" for k, v in worst),
    }


def main(argv: list[str] | None = None) -> None:
    """Parse the flags, roll every (variant, std) and print (and --out) the table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--size", choices=("paper", "tiny"), default="paper")
    ap.add_argument("--envs", type=int, default=12, help="envs per variant (types cycled)")
    ap.add_argument("--steps", type=int, default=400, help="control steps (50 Hz)")
    ap.add_argument("--std", default="0,0.84", help="comma-separated action noise std values")
    ap.add_argument("--level", type=int, default=0, help="curriculum level of every env")
    ap.add_argument("--set", action="append", dest="variants", help="env overrides (repeatable)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    enable_compilation_cache()
    stds = [float(s) for s in args.std.split(",") if s.strip()]
    variants = args.variants or [""]
    base = envs.default_config() if args.size == "paper" else envs.tiny_config()
    rows = []
    for text in variants:
        env = envs.make(config=base, **parse_variant(text))
        if not 0 <= args.level < env.cfg.terrain.num_levels:
            raise ValueError(f"--level {args.level}: the env has {env.cfg.terrain.num_levels}")
        run = make_rollout(env, args.envs, args.steps, args.level)
        for std in stds:
            t0 = time.perf_counter()
            o = jax.tree.map(np.asarray, run(jax.random.PRNGKey(args.seed), jnp.float32(std)))
            s = summarise(o, args.steps)
            print(f"{text or 'defaults'} std {std}: {time.perf_counter() - t0:.0f} s", flush=True)
            rows.append((text or "defaults", env.cfg.terrain.deltas[args.level], std, s))
    lines = [
        f"### An untrained policy in the env ({args.size}, level {args.level}) "
        f"on {device_description()}",
        "",
        f"{args.envs} envs (terrain types cycled), {args.steps} control steps, actions ~ N(0, std^2) "
        "(std 0: the default pose held). Episode length: each env's first episode, capped at the "
        "rollout. Rewards are means over alive steps, per step (dt-scaled). Clipped: share of "
        "alive steps whose total before the clip at 0 is negative. Command: "
        f"`python benchmarks/untrained_rollout.py {shlex.join(sys.argv[1:] if argv is None else argv)}`.",
        "",
        "| env overrides | level's delta | std | episode length (steps) | ended | causes | "
        "nose up at the end | v_x (m/s) | reward/step | clipped | tracking_lin_vel | "
        "largest penalties |",
        "|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---|",
    ]
    for text, delta, std, s in rows:
        lines.append(
            f"| {text} | {delta:g} | {std:g} | {s['length']:.0f} | {s['ended']} | {s['causes']} | "
            f"{s['nose_up']} | {s['vx']:+.2f} | {s['reward']:+.4f} | {s['clipped']:.0%} | "
            f"{s['tracking']:+.4f} | {s['worst']} |"
        )
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
