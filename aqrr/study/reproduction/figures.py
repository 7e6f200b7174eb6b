"""The report's figures, from a loaded study (aqrr.study.reproduction.report.load_study).

Kept apart from aqrr.evaluation.plotting, which the train notebook uses too: the train stages depend on that
module, so a change to a report figure here does not retrain the study.
"""

from __future__ import annotations

import numpy as np

from aqrr.evaluation.plotting import plot_learning_curves, plot_paths_on_map
from aqrr.learning import variants
from aqrr.world.scenarios import SCENARIOS, study_scenarios


def figure_learning_curves(study, scenario: str, names, seed: int = 0, n_resamples: int = 2000):
    """Return per episode of the variants `names` on one scenario (Figs. 6/9); None without runs."""
    import matplotlib.pyplot as plt

    runs = {v: study[(scenario, v)].episodes for v in names if (scenario, v) in study}
    if not runs:
        return None
    fig, ax = plt.subplots(figsize=(7, 4))
    plot_learning_curves(ax, runs, seed=seed, n_resamples=n_resamples)
    ax.set_title(f"{scenario} scenario: return per episode, mean and 95% CI over seeds", fontsize=9)
    fig.tight_layout()
    return fig


def _evaluated(study, scenario: str) -> dict:
    """The paper variants' runs on `scenario` that have a greedy evaluation, by variant."""
    keys = [(scenario, v) for v in variants.paper_variants()]
    return {k[1]: study[k] for k in keys if k in study and study[k].eval is not None}


def _eval_path(run, seed: int, map_seed: int):
    t = run.eval
    hit = np.flatnonzero((t["seed"].to_numpy() == seed) & (t["map_seed"].to_numpy() == map_seed))
    return run.eval_paths[int(hit[0])] if len(hit) else None


def draw_patrols(ax, m) -> None:
    """On a moving map, each patrolling circle's segment (dotted) and the circle at both its ends (faint):
    a still figure draws the circles where they start."""
    from matplotlib.patches import Circle

    for j, (a, b) in m.patrols().items():
        ax.plot([a[0], b[0]], [a[1], b[1]], ":", color="0.3", lw=1)
        for c in (a, b):
            r = m.obstacles[j, 2]
            ax.add_patch(Circle(tuple(c), r, facecolor="0.6", alpha=0.25, edgecolor="0.4", linestyle=":"))


def figure_one_map_paths(study, scenario: str, seed: int = 0):
    """Fig. 7 for a scenario with one map: the paper variants' paths, training `seed` (chosen in advance,
    never the best), plus every seed's path per variant in a second figure."""
    import matplotlib.pyplot as plt

    m = SCENARIOS[scenario].map()
    runs = _evaluated(study, scenario)
    fig, ax = plt.subplots(figsize=(6, 6))
    plot_paths_on_map(
        ax,
        m,
        # A one-map scenario's evaluation rows name no map: map_seed -1 (aqrr.evaluation.greedy).
        {v: p for v, r in runs.items() if (p := _eval_path(r, seed, -1)) is not None},
        title=f"{scenario} map, greedy paths of training seed {seed}",
    )
    draw_patrols(ax, m)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()

    rows = max(2, int(np.ceil(len(runs) / 2)))
    fig_all, axes = plt.subplots(rows, 2, figsize=(10, 5 * rows))
    for ax, (v, r) in zip(axes.ravel(), runs.items(), strict=False):
        plot_paths_on_map(ax, m, {}, title=f"{variants.label(v)}: all {len(r.eval_paths)} seeds")
        draw_patrols(ax, m)
        for p in r.eval_paths:
            ax.plot(p[:, 0], p[:, 1], color=variants.color(v), alpha=0.15, lw=0.8)
    fig_all.tight_layout()
    return fig, fig_all


def figure_map_seed_paths(study, scenario: str, maps_shown: int, seed: int = 0):
    """Fig. 10 for a scenario that draws its maps: the paper variants on the first `maps_shown` held-out
    maps (training `seed`); None without an evaluated run."""
    import matplotlib.pyplot as plt

    runs = _evaluated(study, scenario)
    if not runs:
        return None
    map_seeds = list(dict.fromkeys(next(iter(runs.values())).eval["map_seed"].astype(int)))
    map_seeds = map_seeds[:maps_shown]
    cols = min(3, len(map_seeds))
    rows = int(np.ceil(len(map_seeds) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 4.5 * rows), squeeze=False)
    for ax, ms in zip(axes.ravel(), map_seeds, strict=False):
        paths = {v: p for v, r in runs.items() if (p := _eval_path(r, seed, ms)) is not None}
        m = SCENARIOS[scenario].map(ms)
        plot_paths_on_map(ax, m, paths, title=f"map seed {ms}")
        draw_patrols(ax, m)
    for ax in axes.ravel()[len(map_seeds) :]:
        ax.set_visible(False)
    axes.ravel()[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def figure_optimality(study):
    """Distributions of path length / shortest path over successful greedy episodes, per variant, a panel
    per scenario."""
    import matplotlib.pyplot as plt

    shown = study_scenarios()
    fig, axes = plt.subplots(1, len(shown), figsize=(6 * len(shown), 4.5), squeeze=False)
    for ax, s in zip(axes.ravel(), shown, strict=True):
        vs = [v for v in variants.VARIANTS if (s, v) in study and study[(s, v)].eval is not None]
        data = [study[(s, v)].eval["optimality_ratio"].dropna().to_numpy() for v in vs]
        keep = [i for i, d in enumerate(data) if len(d)]
        if keep:
            bp = ax.boxplot(
                [data[i] for i in keep],
                tick_labels=[variants.label(vs[i]) for i in keep],
                showfliers=False,
                patch_artist=True,
            )
            for patch, i in zip(bp["boxes"], keep, strict=True):
                patch.set_facecolor(variants.color(vs[i]))
                patch.set_alpha(0.5)
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_title(f"{s}: path length / shortest path (successful episodes)", fontsize=9)
        ax.tick_params(axis="x", rotation=30, labelsize=8)
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig
