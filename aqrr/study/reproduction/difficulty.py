"""Greedy evaluation split by how hard a held-out map is: its *detour*, the exact shortest path (around the
obstacles inflated by the robot's radius, `aqrr.world.geometry.shortest_path`, as the evaluation stores it)
over the straight line from start to goal. A detour of 1 means the straight line is not blocked at all.

Only still scenarios whose greedy evaluation runs on many maps (`Scenario.draws_map_seeds`) are split; a
one-map scenario has a single detour, and a moving map's would be that of its circles where they start.
The maps are binned at `DETOUR_EDGES`; per bin the report gives every variant's success rate (per
training, CI over trainings) and median optimality ratio (clustered CI, as in `tables.greedy_evaluation`),
and the method minus the baseline per bin with paired CIs over seeds: in success rate, and in the
per-training median optimality ratio over the bin's successful episodes (a seed where either variant
succeeded on none of the bin's maps drops out, and n says so).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import paired, stats
from aqrr.world.scenarios import SCENARIOS, make_map, study_scenarios

DETOUR_EDGES = (1.01, 1.03)
"""Bin edges of the detour (shortest path / straight line): below 1.01, 1.01 to 1.03, 1.03 and above."""
UNBLOCKED = 1e-9
"""A map whose detour is within this of 1 has a free straight line."""


def bin_labels(edges=DETOUR_EDGES) -> list[str]:
    """'< 1.01', '1.01-1.03', '>= 1.03' for the default edges: each bin holds its lower edge."""
    inner = [f"{a:g}-{b:g}" for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return [f"< {edges[0]:g}", *inner, f">= {edges[-1]:g}"]


def map_detours(scenario: str, table: pd.DataFrame) -> pd.Series:
    """Detour of every map of an evaluation table (indexed by map seed)."""
    shortest = table.groupby("map_seed")["shortest_path"].first()
    straight = {}
    for m in shortest.index:
        mp = make_map(scenario, int(m))
        straight[m] = float(np.linalg.norm(np.asarray(mp.goal) - np.asarray(mp.start)))
    return (shortest / pd.Series(straight)).rename("detour")


def detour_bins(detour: pd.Series, edges=DETOUR_EDGES) -> pd.Series:
    """The bin label of each map."""
    cuts = [-np.inf, *edges, np.inf]
    return pd.cut(detour, cuts, right=False, labels=bin_labels(edges)).astype(str)


def _scenario_detours(study, s: str) -> pd.Series | None:
    tabs = [r.eval for (sc, _), r in study.items() if sc == s and r.eval is not None]
    # A moving map's detour would be the still circles' (where they start): not the difficulty it poses.
    if not tabs or not SCENARIOS[s].draws_map_seeds or SCENARIOS[s].moving:
        return None
    return map_detours(s, pd.concat(tabs)[["map_seed", "shortest_path"]].drop_duplicates("map_seed"))


def detour_summary(study) -> pd.DataFrame:
    """Per scenario with many maps: the maps, their mean detour, the share with a free straight line and the
    maps per bin."""
    rows = []
    for s in study_scenarios():
        d = _scenario_detours(study, s)
        if d is None:
            continue
        counts = detour_bins(d).value_counts()
        row = {"scenario": s, "maps": len(d), "mean_detour": float(d.mean())}
        row["unblocked_share"] = float(np.mean(np.abs(d - 1) <= UNBLOCKED))
        row.update({f"maps {b}": int(counts.get(b, 0)) for b in bin_labels()})
        rows.append(row)
    return pd.DataFrame(rows)


def _per_training(t: pd.DataFrame) -> pd.DataFrame:
    g = t.groupby("seed")
    return pd.DataFrame({"success": g["success"].mean(), "ratio": g["optimality_ratio"].median()})


def greedy_by_detour(study, opt) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per variant and bin: success rate and median optimality ratio; per bin: the method minus the
    baseline, paired over seeds), for every scenario with many maps. `opt` is the report's Options."""
    rows, diffs = [], []
    aq, base = variants.method(), variants.BASELINE
    for s in study_scenarios():
        d = _scenario_detours(study, s)
        if d is None:
            continue
        bins = detour_bins(d)
        for b in bin_labels():
            maps = bins.index[bins == b]
            per = {}
            for v in variants.VARIANTS:
                run = study.get((s, v))
                if run is None or run.eval is None:
                    continue
                t = run.eval[run.eval["map_seed"].isin(maps)]
                per[v] = _per_training(t)
                rows.append(_bin_row(s, b, len(maps), v, t, per[v], opt))
            if aq in per and base in per:
                diffs.append(_bin_diff(s, b, len(maps), per[aq], per[base], opt))
    return pd.DataFrame(rows), pd.DataFrame(diffs)


def _bin_row(s: str, b: str, maps: int, v: str, t: pd.DataFrame, per: pd.DataFrame, opt) -> dict:
    ratios = [g["optimality_ratio"].to_numpy() for _, g in t.groupby("seed")]
    return {
        "scenario": s,
        "detour": b,
        "maps": maps,
        "variant": v,
        "success_rate": stats.mean_ci(per["success"], **opt.boot),
        "ratio_median": stats.cluster_ci(ratios, np.median, **opt.boot),
    }


def _bin_diff(s: str, b: str, maps: int, aq: pd.DataFrame, base: pd.DataFrame, opt) -> dict:
    success = paired.difference(aq["success"], base["success"], **opt.boot)
    ratio = paired.difference(aq["ratio"], base["ratio"], **opt.boot)
    return {
        "scenario": s,
        "detour": b,
        "maps": maps,
        "comparison": f"{variants.method()} - {variants.BASELINE}",
        "success_rate_diff": success.est,
        "success_rate_diff_p": success.p(0.0),
        "ratio_median_diff": ratio.est,
        "ratio_median_diff_n": ratio.est.n,
        "ratio_median_diff_p": ratio.p(0.0),
    }
