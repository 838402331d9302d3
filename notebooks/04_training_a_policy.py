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
# # Training a policy
#
# The whole loop from Python, the way `train.py` runs it: build a config from a preset, train
# (PPO on 320-step windows with the estimator's memory state carried between windows), read the
# learning curves from the run's JSONL log, evaluate the checkpoint in a forward-then-backward
# protocol, and look at a rollout of it in the viser viewer.
#
# Everything the notebook does is the library's public API:
# `lf2wb_jax.config.make_config`, `lf2wb_jax.train.train` / `read_metrics` / `load_policy`,
# `lf2wb_jax.evaluate.evaluate_run` / `write_tables`, `lf2wb_jax.recording.record_policy` and
# `lf2wb_jax.viewer.serve`.

# %%
import _common as nb

nb.setup()

import threading

import numpy as np

from lf2wb_jax import evaluate as ev
from lf2wb_jax import recording, viewer
from lf2wb_jax.config import make_config
from lf2wb_jax.train import load_policy, read_metrics, train

SIZE = nb.notebook_size()
OUT = nb.out_dir("04_training_a_policy", SIZE)
print(f"size={SIZE}  device={nb.device_label()}  outputs in {OUT}")

# %% [markdown]
# ## A small preset
#
# `tiny` is the trainer's CPU preset (8 environments, 16-step windows, 1.5 s → 1.5 s episodes,
# tiny networks) for two iterations: it exercises every stage, it does not learn to walk. `full`
# is the paper preset (1024 environments, $K=320$, 10 s → 10 s episodes) cut to a short run,
# long enough for the curves to move on one GPU; the paper trains for 1500 iterations.
# Any field can be overridden by its dotted name, as on the command line.

# %%
BACKBONE = "deltanet"
PRESET = "paper" if SIZE == "full" else "tiny"
ITERATIONS, CHECKPOINT_EVERY = (100, 25) if SIZE == "full" else (2, 2)
run_dir = OUT / f"run-{BACKBONE}"
cfg = make_config(
    PRESET,
    backbone=BACKBONE,
    run_dir=str(run_dir),
    overrides={
        "run.iterations": ITERATIONS,
        "run.checkpoint_every": CHECKPOINT_EVERY,
        "run.progress": False,
        # Re-running the notebook continues the same run instead of refusing to overwrite it.
        "run.resume": (run_dir / "checkpoints").exists(),
    },
)
nb.markdown(
    nb.markdown_table(
        ["setting", "value"],
        [
            ["backbone", cfg.backbone],
            ["environments × window", f"{cfg.ppo.num_envs} × {cfg.ppo.window_length} steps"],
            ["episode", cfg.env.command.describe()],
            ["iterations", cfg.run.iterations],
            ["run directory", run_dir],
        ],
    )
)

# %% [markdown]
# ## Train
#
# `train(cfg)` builds the env, the networks and the jitted update, compiles it once, runs the
# loop (JSONL + TensorBoard logging, Orbax checkpoints, a stop on NaN) and returns the run
# directory. Resuming is `run.resume=True` on the same directory.

# %%
run_dir = train(cfg)
print("run directory:", run_dir, "->", sorted(p.name for p in run_dir.iterdir()))

# %% [markdown]
# ## Learning curves from the JSONL log
#
# One row per logged iteration, the same scalars TensorBoard shows. The curves below are the
# ones that say whether training is healthy: reward per step, the estimator's loss (the map and
# velocity regression that the memory serves), episode length, and throughput.

# %%
rows = read_metrics(run_dir)
wanted = [
    ("rollout/reward_per_step", "reward per step"),
    ("loss/estimator", "estimator loss"),
    ("episode/length", "episode length (steps)"),
    ("time/env_steps_per_s", "env steps / s"),
]
present = [(k, t) for k, t in wanted if any(k in r for r in rows)]
print(f"{len(rows)} rows; keys: {', '.join(sorted(rows[-1]))}")
fig, axes = nb.figure(1, len(present), width=3.0, height=2.4)
for ax, (key, title) in zip(axes[0], present, strict=True):
    pts = [(r["env_steps"], r[key]) for r in rows if key in r]
    ax.plot(*zip(*pts, strict=True), marker="o", ms=3)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("env steps")
    ax.grid(alpha=0.3)
fig.suptitle(f"{cfg.backbone}, {SIZE} ({nb.device_label()})", fontsize=9)
nb.show(fig, OUT / "learning_curves.png")

# %% [markdown]
# ## Evaluate the checkpoint
#
# `evaluate_run` loads the latest complete checkpoint, builds the env from the run's own config
# with the protocol's command schedule and lanes at exactly each difficulty, and runs fixed-seed
# trials. Success = no termination and at least 90% of the commanded backward distance walked
# back over the forward walk's ground. `full`
# runs P1 and P3 at two difficulties with 64 trials per cell; `tiny` one short protocol with two.

# %%
if SIZE == "full":
    eval_cfg = ev.EvalConfig(protocols=("P1", "P3"), deltas=(0.2, 0.6), trials=64, batch=64)
else:
    tiny_s = 0.4  # 20 + 20 control steps (durations must be multiples of the 0.02 s step)
    eval_cfg = ev.EvalConfig(
        protocols=("P1",),
        durations=(("P1", tiny_s, tiny_s),),
        deltas=(0.4,),
        trials=2,
        lanes_per_delta=2,
        batch=2,
    )
policy, cells = ev.evaluate_run(run_dir, eval_cfg, log=print)
label = ev.run_label(policy, run_dir)
eval_paths = ev.write_tables(
    run_dir / "eval", "evaluation", [(label, cells)], eval_cfg, f"Checkpoint step {policy.step}. "
)
nb.markdown(eval_paths["markdown"].read_text())
nb.show_png(eval_paths["figure"])

# %%
lines = []
for c in cells:
    rate, lo, hi = c.rate()
    lines.append(
        f"- {c.protocol.label}, δ={c.delta:g}: {int(c.success.sum())}/{c.n} successes "
        f"({rate:.0f}%, 95% interval {lo:.0f}-{hi:.0f}%), backward map RMSE {c.backward_rmse():.3f} m."
    )
if SIZE == "tiny":
    lines.append(
        f"- Checkpoint step {policy.step} of a tiny run: an untrained policy is expected to fail."
    )
nb.markdown("\n".join(lines))

# %% [markdown]
# ## Open the viewer on the checkpoint
#
# `record_policy` rolls the checkpoint's deterministic policy out on one lane (the estimator's
# map prediction included) and `viewer.serve` shows it in a viser server: terrain, robot, the
# depth camera's frustum and image, the true map (white squares) and the predicted one (circles,
# green when accurate, red when off). Open the printed address in a browser. The recording is
# also saved, so it can be served later without an accelerator:
# `python -m lf2wb_jax.viewer --replay <file>`.
#
# In `tiny` mode (and in CI) the server is started without blocking, a few frames are played,
# and it is shut down in the same cell.

# %%
protocol = eval_cfg.protocol_list()[0]
rec = recording.record_policy(run_dir, protocol, eval_cfg.deltas[0], seed=0)
rec_path = rec.save(OUT / "rollout.npz")
server, scene = viewer.serve(rec, host="127.0.0.1", port=viewer.free_port(), lighting="simple")
stop = threading.Event()
player = threading.Thread(target=scene.run, args=(stop,), daemon=True)
player.start()
for t in np.linspace(0, rec.num_frames - 1, 4).astype(int):
    scene.show(int(t))
assert scene.frame == rec.num_frames - 1
print(
    f"{rec.num_frames} frames, saved to {rec_path}; policy: {load_policy(run_dir).step} iterations"
)
KEEP_SERVING = SIZE == "full" and nb.in_kernel()
if KEEP_SERVING:
    scene.playing = True
    print(f"viewer running at http://127.0.0.1:{server.get_port()} (run the next cell to stop it)")
else:
    stop.set()
    player.join(timeout=5)
    server.stop()
    print("viewer started, played and stopped (tiny mode)")

# %%
if KEEP_SERVING:  # stop the viewer when done looking
    stop.set()
    player.join(timeout=5)
    server.stop()
