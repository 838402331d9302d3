"""Which loss teaches a trained run's estimator: its own map and velocity loss, or the policy's?

    python benchmarks/estimator_gradients.py pretrained/deltanet   # ~7 min on 2 CPU cores
    python benchmarks/estimator_gradients.py RUN --num-envs 48 --windows 4 --out grads.md

Rebuilds the run from its config with fewer envs (each started on a lane of the checkpoint's
curriculum, the levels where training left them), loads the checkpoint's parameters and
normaliser, rolls consecutive 320-step windows out with the run's own policy (the trainer's
`collect_window`, the estimator state carried as in training) and, on every minibatch of each
window, splits the estimator's gradient into the part from its supervised loss (est_coef x L_est)
and the part from the rest of the total (the actor's terms, which reach it through
`policy_grad_into_estimator`; `ppo.estimator_gradient_split`). Nothing is updated. Prints per
window the two norms, their ratio and cosine, and the map error by region, which the trainer also
logs every iteration (`ppo/est_grad_norm_*`, first minibatch only). The first window starts at the
episodes' start (forward phase only: its backward-phase error is n/a); a 20 s episode's backward
phase begins in the second.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._report import emit  # noqa: E402
from lf2wb_jax.jax_setup import device_description, enable_compilation_cache  # noqa: E402

SPLIT_KEYS = ("ppo/est_grad_norm_supervised", "ppo/est_grad_norm_policy", "ppo/est_grad_cosine")
REGION_KEYS = ("loss/map_mse_front", "loss/map_mse_rear", "loss/map_mse_rear_backward")


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("run_dir", type=Path, help="training run directory (or pretrained/deltanet)")
    p.add_argument(
        "--num-envs", type=int, default=24, help="envs rolled out (terrain types cycle every 6)"
    )
    p.add_argument("--minibatches", type=int, default=2, help="minibatches each window is split in")
    p.add_argument("--windows", type=int, default=3, help="consecutive windows (K steps each)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = p.parse_args(argv)
    if args.num_envs < 1 or args.num_envs % args.minibatches:
        p.error(f"--num-envs {args.num_envs} must be a positive multiple of --minibatches")
    if args.windows < 1:
        p.error(f"--windows must be >= 1, got {args.windows}")
    return args


def _mse(per_minibatch: np.ndarray) -> str:
    """A region's map MSE, mean over the minibatches that have any of its cells: `map_region_mse`
    gives exactly 0 to a minibatch without a backward-phase step, which is not a perfect map."""
    seen = per_minibatch[per_minibatch > 0]
    return f"{seen.mean():.4f}" if seen.size else "n/a"


def _lanes(run_dir: Path, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(level [n], terrain_type [n]): the first n lanes of the newest compact checkpoint."""
    from lf2wb_jax import checkpoint as ckpt
    from lf2wb_jax.train import COMPACT_DIR

    directory = run_dir / COMPACT_DIR
    if not directory.is_dir():
        return None
    tree, _ = ckpt.restore_compact(directory, None)
    lanes = tree.get("curriculum")
    if lanes is None:
        return None
    level, kind = np.asarray(lanes["level"]), np.asarray(lanes["terrain_type"])
    if len(level) < n:
        raise ValueError(f"--num-envs {n}: the checkpoint holds only {len(level)} lanes")
    return level[:n], kind[:n]


def main(argv: list[str] | None = None) -> None:
    """Roll the windows out, split each minibatch's estimator gradient, print the table."""
    args = _parse(argv)
    enable_compilation_cache()
    import jax
    import jax.numpy as jnp

    from lf2wb_jax import ppo, train
    from lf2wb_jax.config import load_config

    if not (args.run_dir / "config.json").is_file():
        raise FileNotFoundError(f"{args.run_dir}: no config.json (not a run directory)")
    cfg = load_config(args.run_dir / "config.json")
    cfg = dataclasses.replace(
        cfg,
        ppo=dataclasses.replace(cfg.ppo, num_envs=args.num_envs, num_minibatches=args.minibatches),
    )
    env, _ = train.build_envs(cfg, 1)
    nets = train.build_networks(cfg, env.action_size)
    pcfg = train.ppo_config(cfg)
    lanes = _lanes(args.run_dir, args.num_envs)
    init = jax.jit(functools.partial(ppo.init_state, pcfg, env, nets))
    state = init(
        jax.random.PRNGKey(args.seed), None if lanes is None else tuple(map(jnp.asarray, lanes))
    )
    state = train.warm_start(state, args.run_dir)
    collect = jax.jit(functools.partial(ppo.collect_window, pcfg, env, nets))

    @jax.jit
    def split_window(state: ppo.TrainState, window: ppo.Window) -> dict:
        """The split and region errors per minibatch [M] of one window (no update)."""
        nobs = ppo.apply_normaliser(state.normaliser, state.env_state.obs, pcfg)
        last_value = ppo.critic_value(nets, state.params, nobs)
        batch = ppo.window_batch(pcfg, window, last_value)
        rows = []
        for m in range(args.minibatches):
            slots = jnp.full((args.num_envs // args.minibatches,), m, jnp.int32)
            mb = ppo.minibatch_of(batch, window, slots, args.minibatches)
            out = ppo.estimator_gradient_split(state.params, pcfg, nets, state.normaliser, mb)
            _, aux = ppo.minibatch_loss(state.params, pcfg, nets, state.normaliser, mb)
            rows.append({**out, **{k: aux[k] for k in REGION_KEYS}})
        return jax.tree.map(lambda *x: jnp.stack(x), *rows)

    lines = [
        f"### Estimator gradient split of {args.run_dir} ({args.num_envs} envs on the "
        f"checkpoint's first lanes, {args.minibatches} minibatches per window; "
        f"{device_description()})",
        "",
        "| window | steps | supervised norm | policy norm | policy / supervised | cosine "
        "| map MSE front | rear | rear, backward phase |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    k = cfg.ppo.window_length
    for w in range(args.windows):
        state, window, _ = collect(state)
        out = {key: np.asarray(v) for key, v in split_window(state, window).items()}
        sup, pol = out[SPLIT_KEYS[0]], out[SPLIT_KEYS[1]]
        lines.append(
            f"| {w + 1} | {w * k}-{(w + 1) * k} | {sup.mean():.3g} | {pol.mean():.3g} | "
            f"{np.mean(pol / sup):.2f} | {out[SPLIT_KEYS[2]].mean():+.3f} | "
            + " | ".join(_mse(out[key]) for key in REGION_KEYS)
            + " |"
        )
        print(lines[-1], flush=True)
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
