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
# # Forgetting and overload: DeltaNet vs Gated DeltaNet vs linear attention
#
# The three delta-family backbones share one state shape (a $d_k \times d_v$ matrix per head) and
# differ only in how they write to it:
#
# | backbone | write | failure mode it invites |
# |---|---|---|
# | linear attention | $S_t = S_{t-1} + v_t k_t^\top$ | **overload**: every write adds interference; nothing is ever removed, so the read-out of *any* key degrades as the number of writes grows |
# | Gated DeltaNet | $S_t = \alpha_t S_{t-1}(I - \beta_t k_t k_t^\top) + \beta_t v_t k_t^\top$ | **forgetting**: the decay $\alpha_t < 1$ fades old entries, so terrain seen long ago is lost |
# | DeltaNet | $S_t = S_{t-1}(I - \beta_t k_t k_t^\top) + \beta_t v_t k_t^\top$ | neither by construction: a write first *removes* what the key held |
#
# The experiment: train each estimator on the benchmark's training walks (10 s → 10 s, the env's
# episode, unless `train_walk_protocol` says otherwise), then walk forward for 10, 20, 30 and
# 60 s over the same lanes and back for as long, and measure the
# elevation-map error of the backward phase against **how long ago the terrain under the robot
# was seen**. Forgetting shows as error that grows with age; overload as error that is high even
# for recently seen terrain and grows with the forward duration.

# %%
import _common as nb

nb.setup()

import dataclasses
import math

import jax
import numpy as np

from lf2wb_jax import memory_bench as mb
from lf2wb_jax import protocols as P

SIZE = nb.notebook_size()
OUT = nb.out_dir("02_forgetting_and_overload", SIZE)
print(f"size={SIZE}  device={nb.device_label()}  outputs in {OUT}")

# %% [markdown]
# ## Configuration
#
# `full`: the benchmark's GPU preset (its training windows and seeds per backbone, 32 evaluation
# lanes), forward phases of 10, 20, 30 and 60 s; figures and tables also go to docs/. `tiny`: the
# benchmark's CPU preset, whose durations are scaled by 0.1 (1, 2, 3 and 6 s forward), two lanes.
# The evaluation lanes are the same for every duration and every backbone, at one difficulty;
# each walk has the same speeds for every duration (same keys), so the forward duration is the
# only thing that changes.

# %%
BACKBONES = ("deltanet", "gated_deltanet", "linear_attention")
FORWARD_S = (10.0, 20.0, 30.0, 60.0)  # before the size's time scale
DELTA = 0.6

base = mb.full_config() if SIZE == "full" else mb.tiny_config()
base = dataclasses.replace(base, seed_batching=nb.seed_batching())
# (render_batch bounds the ray-casting memory of the 120 s walks; it does not change training)
cfg = dataclasses.replace(base, backbones=BACKBONES, render_batch=min(base.render_batch, 8))
dt = cfg.walk.dt
durations = [round(f * cfg.time_scale, 6) for f in FORWARD_S]
schedules = [P.Protocol(f"F{f:g}", f, f).schedule(dt) for f in durations]

# Lanes long enough for the longest forward phase at the fastest commanded speed.
speed = cfg.walk.command.forward_speed[1]
t_cfg = cfg.terrain
need = t_cfg.start_x + max(durations) * speed + t_cfg.end_margin
eval_terrain = dataclasses.replace(
    t_cfg,
    lane_length=round(math.ceil(need / t_cfg.resolution) * t_cfg.resolution, 6),
    protocol_forward_s=max(durations),
    max_forward_speed=speed,
)
nb.markdown(
    nb.markdown_table(
        ["setting", "value"],
        [
            ["backbones", ", ".join(BACKBONES)],
            ["forward = backward durations (s)", ", ".join(f"{f:g}" for f in durations)],
            [
                "training",
                f"{cfg.updates} windows of K={cfg.window}, {cfg.train_protocol().label} episodes, "
                f"seeds {', '.join(str(s) for s in cfg.training_seeds())}",
            ],
            [
                "evaluation",
                f"{cfg.eval_lanes} lanes at δ={DELTA}, {eval_terrain.lane_length:g} m long",
            ],
        ],
    )
)

# %% [markdown]
# ## Train the three estimators
#
# Exactly as the benchmark trains them (`memory_bench.get_trained`): the same rendered episodes,
# streams and seeds for every backbone. Where notebook 01 already trained a backbone with the
# same settings (its estimators are kept in `nb.trained_dir(SIZE)`), they are loaded instead:
# the same estimators, not a new training.

# %%
trained = {tr.kind: tr for tr in mb.get_trained(cfg, BACKBONES, nb.trained_dir(SIZE), log=print)}
for kind, tr in trained.items():
    print(f"{kind:17s} {tr.params_backbone} backbone parameters, {len(tr.seeds)} seeds, last "
          f"training map RMSE {' '.join(f'{v:.3f}' for v in tr.final_loss)} m")  # fmt: skip

# %% [markdown]
# ## Walk forward for longer and longer
#
# One rendering serves every duration: the walk switches direction at a traced step, so the
# episodes are rendered once at the longest length and each duration uses its first
# $2 T_f / \Delta t$ steps. The estimator runs over the whole episode with its state carried.

# %%
n = cfg.eval_lanes
types = [cfg.terrain_types[i % len(cfg.terrain_types)] for i in range(n)]
lanes = mb.make_lanes(eval_terrain, [DELTA] * n, types, [20_000_000 + i for i in range(n)])
longest = max(s.total_steps for s in schedules)
every = cfg.walk.camera.update_every
evaluators = {
    k: mb.make_evaluator(tr, cfg.window, every, cfg.map_target_clip) for k, tr in trained.items()
}
results = {}  # (backbone, forward_s) -> dict(age [N, T_b], rmse [S, N, T], forward_steps)
for f, sched in zip(durations, schedules, strict=True):
    ep = mb.render_episodes(
        lanes,
        sched,
        cfg.walk,
        jax.random.PRNGKey(cfg.seed + 11),
        cfg.render_batch,
        num_steps=longest,
    )
    x = np.asarray(ep.pose.pos[:, : sched.total_steps, 0])
    age = nb.time_since_seen(x, sched.forward_steps, dt)
    for kind, evaluate in evaluators.items():
        rmse = mb.step_rmse(evaluate(ep, sched.total_steps))  # [S, N, T]
        results[(kind, f)] = {"age": age, "rmse": rmse, "forward_steps": sched.forward_steps}
    print(f"forward {f:g} s: walked {np.mean(x[:, sched.forward_steps - 1] - x[:, 0]):.1f} m forward, "
          f"{np.mean(x[:, sched.forward_steps - 1] - x[:, -1]):.1f} m back")  # fmt: skip
    del ep

# %% [markdown]
# ## Read-out error against how long ago the terrain was seen
#
# For each backward step, "age" is the time since the robot last stood at that lane position
# while walking forward (`_common.time_since_seen`; the camera saw the patch a little earlier
# still, so this is a lower bound). Per-step RMSE is pooled in age bins over every lane and seed.
# The dotted lines are each backbone's forward-phase error: what it achieves while it can see.

# %%
colors = {k: f"C{i}" for i, k in enumerate(BACKBONES)}
fig, axes = nb.figure(1, len(durations), width=3.1, height=2.7, sharey=True)
binned = {}
for j, f in enumerate(durations):
    ax = axes[0, j]
    for kind in BACKBONES:
        r = results[(kind, f)]
        fs = r["forward_steps"]
        edges = np.linspace(0.0, 2 * f, 17)  # ages run from 0 to about 2 T_f
        back = r["rmse"][:, :, fs:]
        centres, pooled, count = nb.binned_rmse(np.broadcast_to(r["age"], back.shape), back, edges)
        binned[(kind, f)] = (centres, pooled, count)
        ax.plot(centres, pooled, color=colors[kind], marker="o", ms=2.5, lw=1.2, label=kind)
        ax.axhline(P.pooled_rmse(r["rmse"][:, :, :fs]), color=colors[kind], ls=":", lw=0.9)
    ax.set_title(f"forward {f:g} s → back {f:g} s", fontsize=8)
    ax.set_xlabel("time since terrain was seen (s)")
    ax.set_xlim(0, 2 * f)
    ax.grid(alpha=0.3)
axes[0, 0].set_ylabel("backward map RMSE (m)")
axes[0, 0].legend(fontsize=7)
fig.suptitle(
    f"Read-out error vs age of the memory, δ={DELTA} ({SIZE}, {nb.device_label()})", fontsize=9
)
nb.show(fig, OUT / "rmse_vs_age.png")
nb.publish(OUT / "rmse_vs_age.png", "nb02_rmse_vs_age.png", SIZE)

# %% [markdown]
# ## Overload: backward error as the forward phase grows
#
# Pooled backward-phase RMSE per duration (solid, error bars: standard deviation over seeds)
# against the forward-phase RMSE (dotted). A backbone whose memory overloads gets worse with every
# extra second of forward walking even though each lane position is revisited just as soon after
# the turn.

# %%
fig, axes = nb.figure(1, 2, width=3.8, height=2.8)
summary = {}
for kind in BACKBONES:
    back = []
    fwd = []
    for f in durations:
        r = results[(kind, f)]
        fs = r["forward_steps"]
        per_seed = np.array([P.pooled_rmse(x[:, fs:]) for x in r["rmse"]])
        std = float(per_seed.std(ddof=1)) if per_seed.size > 1 else float("nan")
        back.append((float(per_seed.mean()), std))
        fwd.append(P.pooled_rmse(r["rmse"][:, :, :fs]))
        # Recently seen terrain only (age below 20% of the forward phase): overload, not forgetting.
        recent = np.broadcast_to(r["age"] < 0.2 * f, r["rmse"][:, :, fs:].shape)
        summary[(kind, f)] = {
            "backward": back[-1][0],
            "backward_std": std,
            "recent": P.pooled_rmse(r["rmse"][:, :, fs:], recent),
            "forward": fwd[-1],
        }
    axes[0, 0].errorbar(
        durations, [m for m, _ in back], yerr=[0 if np.isnan(s) else s for _, s in back],
        color=colors[kind], marker="o", ms=3, capsize=2, label=kind,
    )  # fmt: skip
    axes[0, 0].plot(durations, fwd, color=colors[kind], ls=":", lw=1)
    axes[0, 1].plot(durations, [summary[(kind, f)]["recent"] for f in durations],
                    color=colors[kind], marker="s", ms=3, label=kind)  # fmt: skip
axes[0, 0].set_title("whole backward phase (dotted: forward phase)", fontsize=8)
axes[0, 1].set_title("recently seen terrain only (age < 0.2 T_f)", fontsize=8)
for ax in axes[0]:
    ax.set_xlabel("forward duration T_f (s)")
    ax.set_ylabel("map RMSE (m)")
    ax.grid(alpha=0.3)
axes[0, 0].legend(fontsize=7)
nb.show(fig, OUT / "rmse_vs_forward_duration.png")
nb.publish(OUT / "rmse_vs_forward_duration.png", "nb02_rmse_vs_forward_duration.png", SIZE)

rows = [
    [kind, f"{f:g}", f"{s['forward']:.3f}", f"{s['backward']:.3f} ± {s['backward_std']:.3f}",
     f"{s['recent']:.3f}"]
    for (kind, f), s in summary.items()
]  # fmt: skip
table = nb.markdown_table(
    ["backbone", "T_f (s)", "forward RMSE", "backward RMSE (± seeds' std)", "backward, recent"],
    rows,
)
(OUT / "summary.md").write_text(
    f"Device: {nb.device_label()}, δ={DELTA}, {n} lanes, {cfg.seeds} seeds.\n\n{table}\n"
)
nb.publish(OUT / "summary.md", "nb02_summary.md", SIZE)
nb.markdown(table)

# %% [markdown]
# ## What this run shows
#
# Generated from the numbers above. "Forgetting slope" is a least-squares fit of the binned
# backward RMSE against age in the longest walk (count-weighted); "overload growth" compares the
# error on recently seen terrain after the longest and the shortest forward phase.


# %%
def forgetting_slope(kind: str, f: float) -> float:
    """RMSE increase per second of age (m/s), count-weighted linear fit of the binned curve."""
    centres, pooled, count = binned[(kind, f)]
    ok = np.isfinite(pooled) & (count > 0)
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(centres[ok], pooled[ok], 1, w=np.sqrt(count[ok]))[0])


f_short, f_long = durations[0], durations[-1]
lines = []
if SIZE == "tiny":
    lines.append(
        f"*Tiny run ({cfg.updates} training windows, {n} lanes, {cfg.seeds} seeds): a plumbing "
        "check, not evidence.*\n"
    )
for kind in BACKBONES:
    slope = forgetting_slope(kind, f_long)
    grow = summary[(kind, f_long)]["recent"] / summary[(kind, f_short)]["recent"]
    lines.append(
        f"- **{kind}**: backward RMSE {summary[(kind, f_short)]['backward']:.3f} m after {f_short:g} s "
        f"forward, {summary[(kind, f_long)]['backward']:.3f} m after {f_long:g} s; forgetting slope "
        f"{1000 * slope:+.1f} mm per second of age; recently-seen error x{grow:.2f} from "
        f"{f_short:g} s to {f_long:g} s forward."
    )
best_long = min(BACKBONES, key=lambda k: summary[(k, f_long)]["backward"])
most_forget = max(BACKBONES, key=lambda k: forgetting_slope(k, f_long))
most_overload = max(
    BACKBONES, key=lambda k: summary[(k, f_long)]["recent"] / summary[(k, f_short)]["recent"]
)
lines.append(
    f"- After the longest forward phase the lowest backward error is {best_long}'s; the steepest "
    f"error-vs-age slope is {most_forget}'s; the largest growth of recently-seen error with the "
    f"forward duration is {most_overload}'s."
)
expected = {"forgetting": "gated_deltanet", "overload": "linear_attention", "best": "deltanet"}
found = {"forgetting": most_forget, "overload": most_overload, "best": best_long}
agree = [k for k in expected if expected[k] == found[k]]
lines.append(
    f"- The mechanism's prediction (forgetting: gated_deltanet, overload: linear_attention, best: "
    f"deltanet) matches this run on {len(agree)} of 3 points"
    + (f" ({', '.join(agree)})." if agree else ".")
)
discussion = "\n".join(lines)
(OUT / "discussion.md").write_text(discussion + "\n")
nb.publish(OUT / "discussion.md", "nb02_discussion.md", SIZE)
nb.markdown(discussion)
