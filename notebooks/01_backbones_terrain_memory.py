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
#   $\delta \in \{0.2, 0.4, 0.6, 0.8\}$, with the state carried over the whole episode;
# * every backbone is trained with several seeds (in one compiled step, one after another), so
#   each number comes with the spread over seeds;
# * and two further views of the same estimators: P1 with the robot standing still for a while
#   between the phases ("a robot that waits"), and the error against the metres walked since the
#   recalled ground was last in the camera's view (the recall curve).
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
# `full` is the benchmark's GPU preset (`memory_bench.full_config()`): all five backbones, three
# seeds each, every protocol and difficulty, pauses of 0, 5, 10 and 20 s, windows of $K=320$ on
# 64 streams per seed, 32 lanes per cell (docs/memory.md gives its time on one H100); its
# figures and tables are also copied into docs/. `tiny` runs every stage of the same code on a CPU
# in a minute or so: two backbones (DeltaNet and linear attention, the pair whose difference the
# method is about), two seeds, all five protocols and the pauses at a tenth of their durations,
# two difficulties, a few training windows. A tiny run checks the plumbing; its numbers are not
# evidence for or against the method.

# %%
if SIZE == "full":
    cfg = mb.full_config(seed_batching=nb.seed_batching())
else:
    cfg = mb.tiny_config(
        backbones=("deltanet", "linear_attention"),
        deltas=(0.4, 0.8),
        seed_batching=nb.seed_batching(),
    )
protocols = cfg.protocol_list()
deltas = P.parse_deltas(cfg.deltas)
nb.markdown(
    nb.markdown_table(
        ["setting", "value"],
        [
            ["backbones", ", ".join(cfg.backbones)],
            ["training seeds", ", ".join(str(s) for s in cfg.training_seeds())],
            ["protocols", ", ".join(p.label for p in protocols)],
            ["pauses (in P1)", ", ".join(f"{p.pause_s:g} s" for p in cfg.pause_list())],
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
# `run_benchmark` renders the training episodes, trains every backbone's seeds on the same
# episodes (seed s: the same initialisation and stream order for every backbone) and evaluates
# every cell, every pause and the recall curve; `write_outputs` stores the Markdown/CSV tables,
# the per-step traces and the PNGs in the output folder. The trained estimators are kept in
# `nb.trained_dir(SIZE)`, where notebook 02 finds them.

# %%
# Every line is printed as it comes, the training's too (every tenth of its windows, with the
# seconds so far): a run cut off by a time limit still shows how far it got and at what rate (on
# the H100 in session 25, 360 s did not finish DeltaNet's 600 windows, and nothing said so).
result = mb.run_benchmark(cfg, lambda line: print(line, flush=True), nb.trained_dir(SIZE))
trained, cells = result.trained, result.cells
paths = mb.write_outputs(OUT, cfg, result, SIZE)
print("wrote", ", ".join(p.name for p in paths.values()))
nb.publish(paths["markdown"], "nb01_memory_bench.md", SIZE)
nb.publish(paths["csv"], "nb01_memory_bench.csv", SIZE)

# %% [markdown]
# ## The P1-P5 × δ table (the paper's Table I layout)
#
# Backward-phase map RMSE in metres, lower is better: mean ± sample standard deviation over the
# training seeds, the best mean of each column in bold. The second table is the parameter budget:
# the backbones are matched so that a difference in memory is not a difference in capacity.

# %%
nb.markdown(mb.results_table(cells, protocols, deltas, cfg.backbones))
nb.markdown(
    nb.markdown_table(
        ["backbone", "parameters", "in backbone", "last training map RMSE (m)", "train s"],
        [
            [
                t.kind,
                t.params_total,
                t.params_backbone,
                " ".join(f"{v:.3f}" for v in t.final_loss),
                f"{t.seconds:.0f}",
            ]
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
nb.publish(paths["figure"], "nb01_memory_bench_rmse.png", SIZE)

# %% [markdown]
# ## A robot that waits
#
# P1 again, on the same lanes with the same walks, but the robot stands still (commands zero, pose
# unchanged) for a while between the forward and the backward phase. The paper's argument: a
# Transformer-XL cache fills with redundant entries while the robot stands and loses the terrain
# once the pause exceeds its window (240 steps = 4.8 s at full size), whereas a delta-rule state
# barely changes when the same key is written again. No estimator saw a pause in training.

# %%
nb.markdown(mb.pause_table(result.pause_cells, cfg.backbones))
nb.show_png(paths["pause_figure"])
nb.publish(paths["pause_figure"], "nb01_memory_bench_pause.png", SIZE)

# %% [markdown]
# ## The recall curve
#
# For every backward step and every map row: how many metres the robot has walked since the
# ground that row shows was last inside the camera's footprint (0 while it is in view). Pooling
# the squared error by that distance shows where each memory fades; unlike time, the distance does
# not grow while the robot stands.

# %%
nb.markdown(mb.recall_table(result.recall, cfg))
nb.show_png(paths["recall_figure"])
nb.publish(paths["recall_figure"], "nb01_memory_bench_recall.png", SIZE)

# %% [markdown]
# ## Forward vs backward error
#
# The forward-phase error is what the estimator achieves while the camera sees the terrain ahead;
# the backward-phase error is what it retrieves from memory. Their ratio separates "the estimator
# is poor" from "the memory is poor". Error bars: standard deviation over the training seeds.

# %%
by_cell = {(c.backbone, c.protocol.name, c.delta): c for c in cells}
fig, axes = nb.figure(1, len(protocols), width=3.0, height=2.6, sharey=True)
for j, p in enumerate(protocols):
    ax = axes[0, j]
    for b in cfg.backbones:
        group = [by_cell[(b, p.name, d)] for d in deltas]
        std = [0 if np.isnan(c.backward_rmse_std) else c.backward_rmse_std for c in group]
        (line,) = ax.plot(deltas, [c.forward_rmse for c in group], ls=":", lw=1)
        ax.errorbar(
            deltas, [c.backward_rmse for c in group], yerr=std,
            color=line.get_color(), marker="o", ms=3, lw=1.2, capsize=2, label=b,
        )  # fmt: skip
    ax.set_title(p.label, fontsize=8)
    ax.set_xlabel("difficulty δ")
    ax.grid(alpha=0.3)
axes[0, 0].set_ylabel("map RMSE (m)\nsolid: backward, dotted: forward")
axes[0, 0].legend(fontsize=7)
fig.suptitle(f"Backward vs forward map RMSE ({SIZE}, {nb.device_label()})", fontsize=9)
nb.show(fig, OUT / "forward_vs_backward.png")
nb.publish(OUT / "forward_vs_backward.png", "nb01_forward_vs_backward.png", SIZE)

# %% [markdown]
# ## What the numbers show
#
# The text below is generated from this run's results (it changes when the numbers do). A
# difference counts as resolved only when it exceeds twice the combined standard error over the
# training seeds (each seed's backward RMSE pooled over every lane of every δ); with few seeds
# most differences are not.


# %%
def backward_stats(b: str, protocol: str) -> tuple[float, float]:
    """Mean and SEM over seeds of the backward RMSE pooled over every lane of every δ."""
    group = [by_cell[(b, protocol, d)] for d in deltas]
    per_seed = [
        P.pooled_rmse(np.concatenate([c.rmse[s][:, c.backward_start :] for c in group]))
        for s in range(cfg.seeds)
    ]
    return nb.mean_and_sem(np.asarray(per_seed))


scores = {(b, p.name): backward_stats(b, p.name) for b in cfg.backbones for p in protocols}
best = nb.best_by_column(scores)
lines = []
if SIZE == "tiny":
    lines.append(
        f"*Tiny run ({cfg.updates} training windows, {cfg.seeds} seeds, {cfg.eval_lanes} lanes "
        "per cell): these "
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
pauses = mb.pause_summary(result.pause_cells, cfg.backbones)
pause_protocols = cfg.pause_list()
if len(pause_protocols) > 1:
    first, last = pause_protocols[0], pause_protocols[-1]
    change = {b: pauses[(b, last.name)].mean() / pauses[(b, first.name)].mean() - 1
              for b in cfg.backbones}  # fmt: skip
    lines.append(
        f"- A robot that waits: from a {first.pause_s:g} s to a {last.pause_s:g} s pause the "
        "backward RMSE changes by "
        + ", ".join(f"{b} {100 * c:+.0f}%" for b, c in sorted(change.items(), key=lambda kv: kv[1]))
        + "."
    )
discussion = "\n".join(lines)
(OUT / "discussion.md").write_text(discussion + "\n")
nb.markdown(discussion)
nb.publish(OUT / "discussion.md", "nb01_discussion.md", SIZE)
