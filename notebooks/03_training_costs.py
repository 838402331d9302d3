# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Training-side costs
#
# What does a backbone cost where training spends its time, in the windowed update that replays a
# $K$-step rollout window with gradients? Two questions:
#
# 1. **Per backbone, over memory horizons.** The delta family and the LSTM carry a constant-size
#    state: how far back they can remember does not appear in their cost. Transformer-XL
#    remembers exactly its attention window, and pays for it: its cached memory and its attention
#    grow with the horizon. We time one forward+backward pass of the estimator over a training
#    window with each backbone and read XLA's account of the compiled program's memory.
# 2. **Chunkwise form vs recurrence.** Inside the update the delta rule runs in its chunkwise
#    form (`networks.deltanet.delta_rule_chunk`): matrix products over chunks of $C$ steps
#    instead of a $T$-step scan. How does the chunk size trade time against memory?

# %%
import _common as nb

nb.setup()

import sys

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(nb.REPO_ROOT / "benchmarks"))
import bench_deltanet as bd  # the operator benchmark: inputs, jitted forms, timing
import bench_estimator as be  # the estimator's training-window fwd+bwd

from networks import backbones as bb

SIZE = nb.notebook_size()
OUT = nb.out_dir("03_training_costs", SIZE)
print(f"size={SIZE}  device={nb.device_label()}  outputs in {OUT}")

# %% [markdown]
# ## Sizes
#
# `full`: the paper's estimator (d_model 128, 2 layers, 4 heads), 1024 environments, $K=320$,
# horizons 80-640 steps (1.6-12.8 s at 50 Hz), and the operator at the RL shape and at a long
# sequence. `tiny`: the tiny estimator, 8 environments, $K=32$, horizons 8 and 64, DeltaNet against
# Transformer-XL only (the contrast the question is about), one small operator shape and two
# chunk sizes (each measured program is one more compilation, which is what costs on a CPU). CPU
# timings say little about a GPU; the *shape* of the curves (flat vs growing) is the point.
# 1024 environments (the paper preset's; it had 4096 until session 5), as in
# `bench_estimator --size full`: the fwd+bwd of all 4096 x 320 steps at once needs 76-311 GB
# (beyond one 80 GB card; the trainer replays 64-env minibatches), and a quarter of it keeps
# every backbone on the card.

# %%
if SIZE == "full":
    KINDS = bb.BACKBONES
    BATCH, WINDOW, HORIZONS, REPS = be.SIZES["full"]["envs"], 320, (80, 160, 240, 320, 640), 10
    OP_SHAPES = [bd.Shape("RL", 4096, 320, 4, 32, 32), bd.Shape("long", 8, 4096, 8, 64, 64)]
    CHUNKS = (8, 16, 32, 64, 128)
else:
    KINDS = ("deltanet", "transformer_xl")
    BATCH, WINDOW, HORIZONS, REPS = 8, 32, (8, 64), 3
    OP_SHAPES = [bd.Shape("tiny", 4, 128, 2, 16, 16)]
    CHUNKS = (8, 32)


def measured(fn, inputs) -> tuple[float, float]:
    """(median ms, peak MiB) of a jitted one-argument function; NaN where it does not fit."""
    try:
        ms, peak = bd.time_compiled(fn, inputs, REPS)
    except Exception as err:  # noqa: BLE001 (an OOM at a large horizon is a result)
        print(f"  not measured: {str(err).splitlines()[0][:160]}")
        return float("nan"), float("nan")
    return ms, peak / 2**20


# %% [markdown]
# ## 1. One update per backbone over memory horizons
#
# `bench_estimator` times `jax.value_and_grad` of the estimator's loss (depth CNN, proprio MLP,
# backbone, heads) over a $[B, K]$ window of observations, with a detached carried state, as the
# trainer's update does, and reads the compiled program's memory. For Transformer-XL the horizon
# is its attention window `txl_window`; for the others the horizon is not a parameter at all, so
# they are measured once and drawn flat.

# %%
costs = {}  # (kind, horizon) -> (ms, MiB, state bytes per env)
for kind in KINDS:
    horizons = HORIZONS if kind == "transformer_xl" else HORIZONS[:1]
    for h in horizons:
        overrides = {"txl_window": h} if kind == "transformer_xl" else {}
        try:
            stats = be._train_step_stats(SIZE, kind, BATCH, WINDOW, **overrides)
        except Exception as err:  # noqa: BLE001 (an OOM at a large horizon is a result)
            print(f"  {kind} horizon {h}: not measured ({str(err).splitlines()[0][:160]})")
            continue
        mib = float("nan") if stats["bytes"] is None else stats["bytes"] / 2**20
        ms = float("nan") if stats["ms"] is None else stats["ms"]  # None: compiled, OOM at run
        costs[(kind, h)] = (ms, mib, stats["state"])
        print(f"{kind:17s} horizon {h:4d}: {ms:8.2f} ms  peak {mib:8.1f} MiB  "
              f"state {stats['state'] / 1024:.1f} KiB/env")  # fmt: skip

# %%
fig, axes = nb.figure(1, 3, width=3.3, height=2.7)
for i, kind in enumerate(KINDS):
    hs = [h for (k, h) in costs if k == kind]
    vals = np.array([costs[(kind, h)] for h in hs], np.float64)
    if len(hs) == 1:  # constant in the horizon: draw it across the sweep
        hs, vals = list(HORIZONS), np.repeat(vals, len(HORIZONS), axis=0)
    for ax, col in zip(axes[0], range(3), strict=True):
        y = vals[:, col] / (1024 if col == 2 else 1)
        ax.plot(
            hs,
            y,
            marker="o",
            ms=3,
            color=f"C{i}",
            ls="-" if kind == "transformer_xl" else "--",
            label=kind,
        )
for ax, title in zip(
    axes[0], ["fwd+bwd time (ms)", "peak memory (MiB)", "state per env (KiB)"], strict=True
):
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("memory horizon (steps)")
    ax.grid(alpha=0.3)
axes[0, 0].legend(fontsize=7)
fig.suptitle(f"One update over K={WINDOW} at B={BATCH} ({SIZE}, {nb.device_label()})", fontsize=9)
nb.show(fig, OUT / "update_cost_vs_horizon.png")

rows = [
    [k, h, f"{ms:.2f}", f"{mib:.1f}", f"{sb / 1024:.1f}"] for (k, h), (ms, mib, sb) in costs.items()
]
table1 = nb.markdown_table(["backbone", "horizon", "fwd+bwd ms", "peak MiB", "state KiB/env"], rows)
nb.markdown(table1)

# %% [markdown]
# ## 2. Chunk size: the chunkwise form against the recurrence
#
# `bench_deltanet` builds the operator's inputs as the layer makes them (L2-normalised q, k; a
# sigmoid β) and times forward and forward+backward. The recurrence's backward keeps one state
# per step; the chunkwise form keeps one per chunk but does $O(C^2)$ work inside each chunk, so
# memory falls with $C$ while intra-chunk work rises.

# %%
sweep = {}  # (shape, form) -> (fwd ms, fwd+bwd ms, fwd+bwd MiB)
for shape in OP_SHAPES:
    inputs = bd.make_inputs(shape, "delta", jnp.float32)
    for chunk in (None, *CHUNKS):
        if chunk is not None and chunk > shape.t:
            continue
        fwd, fwd_bwd = bd.make_fns("delta", chunk)
        t_fwd, _ = measured(fwd, inputs)
        t_bwd, m_bwd = measured(fwd_bwd, inputs)
        form = "recurrent" if chunk is None else chunk
        sweep[(shape.name, form)] = (t_fwd, t_bwd, m_bwd)
        print(
            f"{shape.name} {str(form):>9}: fwd {t_fwd:8.2f} ms  fwd+bwd {t_bwd:8.2f} ms  peak {m_bwd:8.1f} MiB"
        )

# %%
fig, axes = nb.figure(len(OP_SHAPES), 2, width=3.6, height=2.6)
for i, shape in enumerate(OP_SHAPES):
    cs = [c for (s, c) in sweep if s == shape.name and c != "recurrent"]
    rec = sweep[(shape.name, "recurrent")]
    for j, (col, label) in enumerate([(1, "fwd+bwd time (ms)"), (2, "fwd+bwd peak memory (MiB)")]):
        ax = axes[i, j]
        ax.plot(cs, [sweep[(shape.name, c)][col] for c in cs], marker="o", ms=3, label="chunkwise")
        if col == 1:
            ax.plot(
                cs,
                [sweep[(shape.name, c)][0] for c in cs],
                marker=".",
                ls=":",
                label="chunkwise, fwd only",
            )
        ax.axhline(rec[col], color="k", ls="--", lw=1, label="recurrence (lax.scan)")
        ax.set_xscale("log", base=2)
        ax.set_xlabel("chunk size C")
        ax.set_title(
            f"{label}\n{shape.name} (B={shape.b}, T={shape.t}, H={shape.h}, K=V={shape.k})",
            fontsize=8,
        )
        ax.grid(alpha=0.3)
axes[0, 0].legend(fontsize=7)
fig.suptitle(f"Delta rule: chunk-size sweep ({SIZE}, {nb.device_label()})", fontsize=9)
nb.show(fig, OUT / "chunk_size_sweep.png")

rows = [[s, c, f"{a:.2f}", f"{b:.2f}", f"{m:.1f}", f"{sweep[(s, 'recurrent')][1] / b:.2f}x"]
        for (s, c), (a, b, m) in sweep.items()]  # fmt: skip
table2 = nb.markdown_table(
    ["shape", "form (C)", "fwd ms", "fwd+bwd ms", "peak MiB", "speed-up vs recurrence"], rows
)
nb.markdown(table2)
(OUT / "training_costs.md").write_text(
    f"Device: {nb.device_label()}, size {SIZE}.\n\n{table1}\n\n{table2}\n"
)

# %% [markdown]
# ## Reading the numbers
#
# Generated from this run's measurements.

# %%
lines = []
txl = [(h, costs[("transformer_xl", h)]) for h in HORIZONS if ("transformer_xl", h) in costs]
if len(txl) > 1:
    (h0, c0), (h1, c1) = txl[0], txl[-1]
    lines.append(
        f"- Transformer-XL from horizon {h0} to {h1}: time x{c1[0] / c0[0]:.2f}, peak memory "
        f"x{c1[1] / c0[1]:.2f}, state x{c1[2] / c0[2]:.1f} ({c1[2] / 1024:.0f} KiB per env)."
    )
for kind in KINDS:
    if kind != "transformer_xl":
        ms, mib, sb = costs[(kind, HORIZONS[0])]
        lines.append(
            f"- {kind}: {ms:.2f} ms, {mib:.1f} MiB, {sb / 1024:.0f} KiB of state per env at every horizon."
        )
for shape in OP_SHAPES:
    cs = [c for (s, c) in sweep if s == shape.name and c != "recurrent"]
    if not cs:
        continue
    fastest = min(cs, key=lambda c: sweep[(shape.name, c)][1])
    rec = sweep[(shape.name, "recurrent")]
    best = sweep[(shape.name, fastest)]
    lines.append(
        f"- Operator {shape.name}: the fastest chunk size is C={fastest} ({best[1]:.2f} ms fwd+bwd, "
        f"{rec[1] / best[1]:.2f}x the recurrence), peak memory {best[2]:.1f} MiB vs {rec[2]:.1f} MiB."
    )
nb.markdown("\n".join(lines))
