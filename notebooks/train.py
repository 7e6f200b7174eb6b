# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.6
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Train one cell of the study: one variant on one scenario
#
# Trains every seed of `variant` on `scenario` as one batch, evaluates each final network greedily on
# held-out maps, writes the results and a rerun recording, and shows the return curve and the paths.
# `dvc repro` runs this notebook once per (scenario, variant) with papermill; see `docs/study.md`.

# %%
import json
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
import yaml

from aqrr.evaluation import plotting
from aqrr.evaluation import recording as rec
from aqrr.evaluation.greedy import evaluate
from aqrr.evaluation.summary import per_training
from aqrr.learning.rundir import RunDir
from aqrr.learning.training import train
from aqrr.learning.variants import preset
from aqrr.learning.workers import stop_worker_server
from aqrr.world.scenarios import scenario as get_scenario

# %% tags=["parameters"]
scenario = "fixed"  # a scenario of aqrr.world.scenarios.SCENARIOS
variant = "aqrr"  # a variant of aqrr.learning.variants.VARIANTS
seeds = 4  # number of trainings: seeds 0 .. seeds-1
episodes = 10  # episodes per training
device = "cpu"
threads = 0  # torch CPU threads; 0: the torch default
workers = 1  # processes the seeds are split over (the result is the same for any number)
out = "runs/fixed/aqrr"  # the run folder
recording = ""  # the .rrd to write; empty: <out>.rrd
metrics = ""  # a small DVC metrics JSON to write; empty: none
params_file = ""  # a params.yaml whose config section overrides the preset values; empty: none
eval_maps = 100  # scenarios that draw maps: the number of held-out evaluation maps (seeds: the scenario's)
trace_seeds = 3  # training trajectories of seeds 0 .. trace_seeds-1 are recorded ...
trace_episodes = 4  # ... at this many episodes, evenly spaced from the first to the last

# %%
t0 = time.time()
if int(threads):
    torch.set_num_threads(int(threads))
sc = get_scenario(scenario)
run_dir = RunDir(out)
overrides = yaml.safe_load(Path(params_file).read_text()).get("config", {}) if params_file else {}
cfg = preset(variant).with_values(overrides).replace(episodes=int(episodes))
seed_list = list(range(int(seeds)))
traced_episodes = sorted({int(round(e)) for e in np.linspace(0, cfg.episodes - 1, int(trace_episodes))})
print(f"{variant} on {scenario}: {len(seed_list)} seeds x {cfg.episodes} episodes on {device}")
print(cfg.to_json())

# %% [markdown]
# ## Train

# %%
res = train(
    cfg,
    seeds=seed_list,
    scenario=scenario,
    out=out,
    device=device,
    progress=True,
    trace_seeds=tuple(seed_list[: int(trace_seeds)]),
    trace_episodes=tuple(traced_episodes),
    workers=int(workers),
)
train_s = time.time() - t0
stop_worker_server()  # else the kernel is killed at shutdown and leaves a /tmp/pymp-* folder behind
# The checkpoints (replay buffers included: hundreds of MB at 100 seeds) only serve to resume an interrupted
# training. A finished stage never needs them, and DVC would cache a copy of them for every stage.
run_dir.clear_checkpoints()
episodes_df = res.episodes
print(f"trained in {train_s:.1f} s ({res.metrics['wall_time_per_training_s']:.2f} s per training, amortised)")

# %% [markdown]
# ## Greedy evaluation on held-out maps
# A scenario with one map is evaluated on it; one that draws maps on the same `eval_maps` held-out map seeds
# for every variant.

# %%
t1 = time.time()
map_seeds = sc.eval_map_seeds(int(eval_maps))
ev = evaluate(out, scenario=scenario, map_seeds=map_seeds, device=device)
run_dir.write_eval(ev.table, ev.paths)
eval_s = time.time() - t1
print(ev.table[["success", "collision", "truncated", "steps", "optimality_ratio"]].mean().to_string())

# %% [markdown]
# ## Recording and metrics

# %%
t2 = time.time()
rrd = rec.write_recording(
    recording or f"{out}.rrd",
    scenario=scenario,
    variant=variant,
    traces=run_dir.read_traces(),
    episodes=episodes_df,
    eval_table=ev.table,
    eval_paths=ev.paths,
)
recording_s = time.time() - t2
stage = {"train_s": train_s, "eval_s": eval_s, "recording_s": recording_s}
run_dir.write_stage(stage)
pt = per_training(episodes_df)
if metrics:
    summary = {
        "wall_time_per_training_s": res.metrics["wall_time_per_training_s"],
        "last10_return": pt["average_return"].mean(),
        "last10_steps": pt["average_steps"].mean(),
        "last10_reward_per_step": pt["average_reward_per_step"].mean(),
        "eval_success_rate": ev.table["success"].mean(),
        "eval_collision_rate": ev.table["collision"].mean(),
        "eval_optimality_ratio_median": ev.table["optimality_ratio"].median(),
    }
    # JSON has no NaN (the median is NaN when no greedy episode succeeded): write null instead.
    summary = {k: None if np.isnan(v) else float(v) for k, v in summary.items()}
    Path(metrics).parent.mkdir(parents=True, exist_ok=True)
    Path(metrics).write_text(json.dumps(summary, indent=2))
print(f"recording: {rrd} ({rrd.stat().st_size / 1e6:.1f} MB); open it with `rerun {rrd}`")

# %% [markdown]
# ## Return per episode (mean over seeds, 95% bootstrap band)

# %%
fig, ax = plt.subplots(figsize=(7, 4))
plotting.plot_learning_curves(ax, {variant: episodes_df})
ax.set_title(f"{variant} on {scenario}")
plt.show()

# %% [markdown]
# ## Greedy paths
# Seed 0 on the first evaluation maps, with the exact shortest path dashed.

# %%
shown = list(dict.fromkeys(ev.table["map_seed"].astype(int)))[:3]
fig, axes = plt.subplots(1, len(shown), figsize=(5 * len(shown), 5), squeeze=False)
for ax, ms in zip(axes[0], shown, strict=True):
    m = sc.map(None if ms < 0 else ms)
    rows = np.flatnonzero(ev.table["map_seed"].to_numpy() == ms)
    plotting.plot_paths_on_map(
        ax, m, {variant: ev.paths[rows[0]]}, title=f"{scenario} map" if ms < 0 else f"map {ms}"
    )
    for i in rows[1:]:  # the other seeds, faint
        ax.plot(ev.paths[i][:, 0], ev.paths[i][:, 1], color="0.5", alpha=0.2, lw=0.7)
plt.show()
print(f"stage done in {time.time() - t0:.1f} s")
