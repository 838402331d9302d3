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
# # Backbones on terrain memory
#
# The paper's claim is about memory: what the estimator wrote while walking *forward* must be
# retrievable when walking *backward* over the same steps and gaps, when the forward-looking depth
# camera no longer sees them. This notebook runs the terrain-memory benchmark
# (`lf2wb_jax.memory_bench`), which isolates that claim from the noise of RL:
#
# * a scripted base walks forward for $T_f$ seconds and back for $T_b$ along a lane, while the
#   env's own sensor code renders the depth camera, the proprioception and the true elevation map;
# * five estimators that differ **only** in their sequence model (DeltaNet, Gated DeltaNet, linear
#   attention, LSTM, Transformer-XL; parameter counts matched) are trained with the trainer's
#   estimator loss, windows of $K$ steps and a carried state;
# * each is evaluated on fresh lanes in the paper's protocols P1-P5 at difficulty
#   $\delta \in \{0.2, 0.4, 0.6, 0.8\}$, with the state carried over the whole episode.
#
# The quantity is the elevation-map RMSE (m) in the backward phase. What to look for: a backbone
# that remembers keeps the backward error close to its forward error; one that forgets or
# overloads drifts upwards along the backward path, and more so the longer the forward phase was.

# %%
import _common as nb

nb.setup()


import numpy as np

from lf2wb_jax import memory_bench as mb
from lf2wb_jax import protocols as P

SIZE = nb.notebook_size()
OUT = nb.out_dir("01_backbones_terrain_memory", SIZE)
print(f"size={SIZE}  device={nb.device_label()}  outputs in {OUT}")

# %% [markdown]
# ## The size switch
#
# `full` is the benchmark's GPU preset: all five backbones, every protocol and difficulty,
# 900 windows of $K=320$ on 64 streams per backbone, 32 lanes per cell (about ten minutes on one
# H100). `tiny` runs every stage of the same code on a CPU in a minute or so: two backbones
# (DeltaNet and linear attention, the pair whose difference the method is about), all five
# protocols at a tenth of their durations, two difficulties, a few training windows. A tiny run
# checks the plumbing; its numbers are not evidence for or against the method.

# %%
if SIZE == "full":
    cfg = mb.full_config()
else:
    cfg = mb.tiny_config(backbones=("deltanet", "linear_attention"), deltas=(0.4, 0.8))
protocols = cfg.protocol_list()
deltas = P.parse_deltas(cfg.deltas)
nb.markdown(
    nb.markdown_table(
        ["setting", "value"],
        [
            ["backbones", ", ".join(cfg.backbones)],
            ["protocols", ", ".join(p.label for p in protocols)],
            ["difficulties δ", ", ".join(f"{d:g}" for d in deltas)],
            ["training", f"{cfg.updates} windows of K={cfg.window} on {cfg.rows} streams"],
            ["training episodes", f"{cfg.train_lanes} lanes of {cfg.train_protocol().label}"],
            ["evaluation", f"{cfg.eval_lanes} lanes per (protocol, δ) cell"],
        ],
    )
)

# %% [markdown]
# ## Run the benchmark
#
# `run_benchmark` renders the training episodes, trains one estimator per backbone on the same
# streams (same seeds, same data order) and evaluates every cell; `write_outputs` stores the
# Markdown/CSV table, the per-step traces and the Fig. 3 PNG in the output folder.

# %%
log_lines: list[str] = []


def log(line: str) -> None:
    log_lines.append(line)
    if not line.startswith("  "):  # the per-window training lines are kept, not printed
        print(line, flush=True)


trained, cells, timings = mb.run_benchmark(cfg, log)
paths = mb.write_outputs(OUT, cfg, trained, cells, timings, SIZE)
print("wrote", ", ".join(p.name for p in paths.values()))

# %% [markdown]
# ## The P1-P5 × δ table (the paper's Table I layout)
#
# Backward-phase map RMSE in metres, lower is better, the best backbone of each column in bold.
# The second table is the parameter budget: the backbones are matched so that a difference in
# memory is not a difference in capacity.

# %%
nb.markdown(mb.results_table(cells, protocols, deltas, cfg.backbones))
nb.markdown(
    nb.markdown_table(
        ["backbone", "parameters", "in backbone", "last training map RMSE (m)", "train s"],
        [
            [t.kind, t.params_total, t.params_backbone, f"{t.final_loss:.3f}", f"{t.seconds:.0f}"]
            for t in trained
        ],
    )
)

# %% [markdown]
# ## RMSE along the backward path (the paper's Fig. 3)
#
# Mean map RMSE against the time since the backward phase began, one panel per protocol and
# difficulty. At the start of the backward phase the robot stands on terrain it has just seen;
# the further it walks back, the older the terrain under it is in memory.

# %%
nb.show_png(paths["figure"])

# %% [markdown]
# ## Forward vs backward error
#
# The forward-phase error is what the estimator achieves while the camera sees the terrain ahead;
# the backward-phase error is what it retrieves from memory. Their ratio separates "the estimator
# is poor" from "the memory is poor". Error bars: standard error over lanes.

# %%
by_cell = {(c.backbone, c.protocol.name, c.delta): c for c in cells}
fig, axes = nb.figure(1, len(protocols), width=3.0, height=2.6, sharey=True)
for j, p in enumerate(protocols):
    ax = axes[0, j]
    for b in cfg.backbones:
        stats = [
            nb.mean_and_sem(
                nb.lane_rmse(
                    by_cell[(b, p.name, d)].rmse[:, by_cell[(b, p.name, d)].forward_steps :]
                )
            )
            for d in deltas
        ]
        fwd = [by_cell[(b, p.name, d)].forward_rmse for d in deltas]
        (line,) = ax.plot(deltas, fwd, ls=":", lw=1)
        ax.errorbar(
            deltas, [m for m, _ in stats], yerr=[0 if np.isnan(s) else s for _, s in stats],
            color=line.get_color(), marker="o", ms=3, lw=1.2, capsize=2, label=b,
        )  # fmt: skip
    ax.set_title(p.label, fontsize=8)
    ax.set_xlabel("difficulty δ")
    ax.grid(alpha=0.3)
axes[0, 0].set_ylabel("map RMSE (m)\nsolid: backward, dotted: forward")
axes[0, 0].legend(fontsize=7)
fig.suptitle(f"Backward vs forward map RMSE ({SIZE}, {nb.device_label()})", fontsize=9)
nb.show(fig, OUT / "forward_vs_backward.png")

# %% [markdown]
# ## What the numbers show
#
# The text below is generated from this run's results (it changes when the numbers do). A
# difference counts as resolved only when it exceeds twice the combined standard error over
# lanes; with few lanes per cell most differences are not.


# %%
def backward_stats(b: str, protocol: str) -> tuple[float, float]:
    """Mean and SEM over every lane of every δ of one protocol (per-lane backward RMSE)."""
    per_lane = np.concatenate(
        [
            nb.lane_rmse(
                by_cell[(b, protocol, d)].rmse[:, by_cell[(b, protocol, d)].forward_steps :]
            )
            for d in deltas
        ]
    )
    return nb.mean_and_sem(per_lane)


scores = {(b, p.name): backward_stats(b, p.name) for b in cfg.backbones for p in protocols}
best = nb.best_by_column(scores)
lines = []
if SIZE == "tiny":
    lines.append(
        f"*Tiny run ({cfg.updates} training windows, {cfg.eval_lanes} lanes per cell): these "
        "sentences describe plumbing-check numbers, not the method.*\n"
    )
for p in protocols:
    r0, m0, r1, m1, separated = best[p.name]
    if r1 is None:
        lines.append(f"- **{p.label}**: only {r0} was run ({m0:.3f} m).")
        continue
    verdict = "a resolved difference" if separated else "within noise (not resolved)"
    lines.append(
        f"- **{p.label}**: lowest backward RMSE {r0} ({m0:.3f} m), then {r1} ({m1:.3f} m): {verdict}."
    )
wins = {b: 0 for b in cfg.backbones}
for p in protocols:
    for d in deltas:
        wins[min(cfg.backbones, key=lambda b: by_cell[(b, p.name, d)].backward_rmse)] += 1
n_cols = len(protocols) * len(deltas)
lines.append(
    "- Columns won (lowest backward RMSE per protocol × δ): "
    + ", ".join(f"{b} {w}/{n_cols}" for b, w in sorted(wins.items(), key=lambda kv: -kv[1]))
    + "."
)
# The paper's specific claims, checked where the run has the backbones and protocols they need.
names = {p.name for p in protocols}
if "deltanet" in cfg.backbones and len(cfg.backbones) > 1 and {"P3", "P5"} <= names:
    long_best = [best[n][0] for n in ("P3", "P5")]
    holds = all(b == "deltanet" for b in long_best)
    lines.append(
        f"- Paper: DeltaNet is best on the long protocols P3/P5. Here the best are "
        f"{long_best[0]} (P3) and {long_best[1]} (P5): the claim "
        f"{'holds' if holds else 'does not hold'} in this run."
    )
if {"deltanet", "linear_attention"} <= set(cfg.backbones) and {"P1", "P2", "P4"} <= names:
    ratio = {
        n: scores[("linear_attention", n)][0] / scores[("deltanet", n)][0]
        for n in ("P1", "P2", "P4")
    }
    grows = ratio["P2"] > ratio["P1"] and ratio["P4"] > ratio["P1"]
    lines.append(
        "- Paper: linear attention is hurt by overload when the forward phase is long (P2, P4 "
        f"write 2-3x more than P1). Its RMSE relative to DeltaNet is {ratio['P1']:.2f}x on P1, "
        f"{ratio['P2']:.2f}x on P2, {ratio['P4']:.2f}x on P4: the relative penalty "
        f"{'grows' if grows else 'does not grow'} with the forward phase here."
    )
gap = {
    b: np.mean(
        [
            by_cell[(b, p.name, d)].backward_rmse - by_cell[(b, p.name, d)].forward_rmse
            for p in protocols
            for d in deltas
        ]
    )
    for b in cfg.backbones
}
lines.append(
    "- Memory cost (backward minus forward RMSE, mean over cells): "
    + ", ".join(f"{b} {g:+.3f} m" for b, g in sorted(gap.items(), key=lambda kv: kv[1]))
    + "."
)
discussion = "\n".join(lines)
(OUT / "discussion.md").write_text(discussion + "\n")
nb.markdown(discussion)
