"""The report's tables, computed from a study's runs (see `report`); the paper's claims checked
against them are in `claims`.

Metric definitions (paper §4.1(4); see docs/study.md for the reasoning):
- one *training* is one seed's 100 episodes; every figure in Tables 2/3 is a mean over trainings with a 95%
  bootstrap CI (unit: training);
- average return, average steps and average reward per step are means over the last ``last`` (10)
  episodes of each training; reward per step is the mean of the per-episode ratios return/steps (Formula 15);
- average time is the wall time of the batch divided by the number of trainings in it (one measurement,
  no CI): our seeds train together, so a training has no wall time of its own.

The scenarios (the main study's, `study_scenarios`) and variants come from their registries
(`aqrr.world.scenarios.SCENARIOS`,
`aqrr.learning.variants.VARIANTS`), read when a table is made, so one registered later has its rows too.
A study is a dict (scenario, variant) -> run, where a run has .episodes, .metrics, .eval, .stage and
.notebook (`report.Run`).
"""

from __future__ import annotations

from importlib import resources

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import paired, stats
from aqrr.study.options import Options
from aqrr.study.trainings import STREAK, per_training
from aqrr.world.scenarios import SCENARIOS, paper_scenarios, study_scenarios

# The % improvements over the baseline in reward per step as the paper's text states them (§4.2, after
# Tables 2 and 3), by paper table. They are not what its tables give (`paper_pct_from_tables` in
# `improvement`); the report shows both.
PAPER_IMPROVEMENT = {
    2: {"ms_ddqn": 5.38, "ecms_ddqn": 6.45, "aqrr": 11.43},
    3: {"ms_ddqn": 3.50, "ecms_ddqn": 5.59, "aqrr": 8.33},
}
METRICS = ("average_time_s", "average_return", "average_steps", "average_reward_per_step")
"""The paper's four figures of Tables 2 and 3."""
TABLE_METRICS = (
    "average_time_s",
    "episodes_to_streak",
    "episodes_to_streak_censored",
    "average_return",
    "average_steps",
    "success_steps",
    "success_rate",
    "average_reward_per_step",
    "reward_per_step_pooled",
)
"""The rows of our Tables 2 and 3: the paper's four and, beside them, the time analogue with its censored
count, the steps of successful episodes, the success rate and reward per step as a ratio of sums (the paper
has no figure of these)."""
COLUMN = {"success_rate": "success"}
"""A table metric's column in the per-training frame, where the two names differ."""
METRIC_LABELS = {
    "average_time_s": "average time (s; batch wall clock, not comparable)",
    "episodes_to_streak": f"episodes to {STREAK} goals in a row (time analogue)",
    "average_return": "average return",
    "average_steps": "average steps (all last episodes, Formula 14)",
    "success_steps": "average steps (last episodes that reached the goal)",
    "success_rate": "success rate (last episodes)",
    "average_reward_per_step": "average reward per step (mean of per-episode ratios, Formula 15)",
    "reward_per_step_pooled": "reward per step (Σ return / Σ steps of the same episodes)",
}
POOLED_RPS = "reward_per_step_pooled"
"""Reward per step as Σ return / Σ steps (`aqrr.study.trainings`), beside the paper's mean of ratios."""
POOLED = "both"
"""The scenario column of the ablation rows pooled over the paper's two scenarios (`paper_scenarios`)."""


def p_better_column() -> str:
    return f"p_better_than_{variants.BASELINE}"


def paired_column() -> str:
    """The ablation's paired difference in reward per step against the baseline."""
    return f"paired_diff_vs_{variants.BASELINE}"


def count_word(n: int) -> str:
    return {2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}.get(n, str(n))


# --- the paper's numbers -----------------------------------------------------------------------------


def paper_tables() -> pd.DataFrame:
    """The paper's Tables 2 and 3, long form: table, scenario, metric, variant, value."""
    with resources.files("aqrr").joinpath("data/paper_tables.csv").open() as f:
        wide = pd.read_csv(f)
    return wide.melt(id_vars=["table", "scenario", "metric"], var_name="variant", value_name="value")


def _paper(paper: pd.DataFrame, scenario: str, metric: str, variant: str) -> float:
    """The paper's figure for our scenario (through the paper table it reproduces); NaN where none."""
    table = SCENARIOS[scenario].paper_table
    hit = paper[(paper.table == table) & (paper.metric == metric) & (paper.variant == variant)]
    return float(hit.value.iloc[0]) if len(hit) else float("nan")


def _paper_improvement(scenario: str, variant: str) -> float:
    return PAPER_IMPROVEMENT.get(SCENARIOS[scenario].paper_table, {}).get(variant, float("nan"))


def paper_consistency(paper: pd.DataFrame | None = None) -> str:
    """Whether the paper's reward per step equals its return / steps: evidence that its 'average steps' is
    taken over the same last-10 episodes as the return (the text names only return and reward per step)."""
    paper = paper_tables() if paper is None else paper
    w = paper.pivot_table(index=["scenario", "variant"], columns="metric", values="value")
    ratio = w["average_return"] / w["average_steps"]
    err = (ratio - w["average_reward_per_step"]).abs()
    return (
        f"In the paper's tables, average return / average steps is within {err.max():.4f} of the printed "
        f"reward per step in all {len(err)} columns (median {err.median():.4f}), close though not exact: "
        "the printed values have 3 decimals, and Formula 15's mean of per-episode ratios need not equal "
        "the ratio of the means."
    )


# --- per-training metrics ----------------------------------------------------------------------------


def time_per_training(run) -> float:
    m = run.metrics
    if "wall_time_per_training_s" in m:
        return float(m["wall_time_per_training_s"])
    return float(m.get("wall_time_s", np.nan)) / max(1, run.episodes["seed"].nunique())


def train_cache(study, opt: Options) -> dict:
    return {k: per_training(r.episodes, opt.last) for k, r in study.items()}


# --- tables ------------------------------------------------------------------------------------------


def paper_comparison(study, scenario: str, opt: Options, paper: pd.DataFrame | None = None) -> pd.DataFrame:
    """The scenario's Table 2 or 3, long form: a row per (metric, variant) of `TABLE_METRICS`, ours with CI
    and n (the trainings with a value: a training with no successful last episode has no success steps),
    and the paper's (NaN for a metric or scenario the paper has no figure of)."""
    paper = paper_tables() if paper is None else paper
    rows = []
    for v in variants.paper_variants():
        run = study.get((scenario, v))
        pt = per_training(run.episodes, opt.last) if run else None
        for m in TABLE_METRICS:
            if run is None:
                est = stats.NAN
            elif m == "average_time_s":
                t = time_per_training(run)
                est = stats.Estimate(t, np.nan, np.nan, int(run.episodes["seed"].nunique()))
            elif m == "episodes_to_streak_censored":
                est = stats.Estimate(float(pt["streak_censored"].sum()), np.nan, np.nan, len(pt))
            elif m in METRICS:
                est = stats.mean_ci(pt[m], **opt.boot)
            else:
                est = mean_with_count(pt[COLUMN.get(m, m)], opt)
            rows.append(
                {
                    "metric": m,
                    "variant": v,
                    "ours": est.value,
                    "ci_low": est.low,
                    "ci_high": est.high,
                    "n": est.n,
                    "paper": _paper(paper, scenario, m, v),
                }
            )
    return pd.DataFrame(rows)


def paper_comparison_markdown(df: pd.DataFrame) -> str:
    """Ours beside the paper's, a column pair per variant; no paper column where the paper has no figure.
    The censored count joins the time analogue's cell, and a cell over fewer trainings than the table's
    says how many."""
    cols = {}
    shown = [m for m in TABLE_METRICS if m != "episodes_to_streak_censored"]
    for v in variants.paper_variants():
        sub = df[df.variant == v].set_index("metric")
        trainings = sub.loc["average_return", "n"]
        cells = []
        for m in shown:
            cell = _fmt_row(sub.loc[m])
            if m == "episodes_to_streak" and not np.isnan(sub.loc[m, "ours"]):
                cell += f" ({sub.loc['episodes_to_streak_censored', 'ours']:.0f} censored)"
            elif sub.loc[m, "n"] < trainings:
                cell += f" (n = {sub.loc[m, 'n']})"
            cells.append(cell)
        cols[f"{variants.label(v)} (ours)"] = cells
        if sub["paper"].notna().any():
            cols[f"{variants.label(v)} (paper)"] = [_fmt_paper(sub.loc[m, "paper"]) for m in shown]
    return pd.DataFrame(cols, index=[METRIC_LABELS[m] for m in shown]).to_markdown()


def mean_with_count(x: pd.Series, opt: Options) -> stats.Estimate:
    """`stats.mean_ci` with n the trainings that have a value, and a lone value kept (without a CI) where
    `stats.mean_ci` needs two to resample."""
    est, n = stats.mean_ci(x, **opt.boot), int(x.notna().sum())
    if n == 1:
        return stats.Estimate(float(x.mean()), np.nan, np.nan, 1)
    return stats.Estimate(est.value, est.low, est.high, n)


def _fmt_paper(x: float) -> str:
    return "" if np.isnan(x) else f"{x:.3f}"


def _fmt_row(r) -> str:
    if np.isnan(r["ours"]):
        return "n/a"
    if np.isnan(r["ci_low"]):
        return f"{r['ours']:.3f}"
    return f"{r['ours']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"


def improvement(study, opt: Options, paper: pd.DataFrame | None = None) -> pd.DataFrame:
    """% improvement over the baseline in average reward per step: ours (ratio of means, with CI), the
    paper's as its text states it, and as its own Tables 2 and 3 give it; then the same ratio over the
    seeds both variants have with a paired CI (seeds resampled with their pairs), its pairs and its
    bootstrap p-value against no improvement (`aqrr.study.paired`), which the claims use."""
    paper = paper_tables() if paper is None else paper
    cache = train_cache(study, opt)
    rps = "average_reward_per_step"
    rows = []
    for s in study_scenarios():
        base = cache.get((s, variants.BASELINE))
        for v in variants.paper_variants():
            if v == variants.BASELINE:
                continue
            cur = cache.get((s, v))
            if base is None or cur is None:
                est, pair, pooled = stats.NAN, paired.NAN, paired.NAN
            else:
                r = stats.ratio_ci(cur[rps], base[rps], **opt.boot)
                est = stats.Estimate(100 * (r.value - 1), 100 * (r.low - 1), 100 * (r.high - 1), r.n)
                pair = paired.ratio_pct(cur[rps], base[rps], **opt.test_boot)
                pooled = paired.ratio_pct(cur[POOLED_RPS], base[POOLED_RPS], **opt.boot)
            from_tables = _paper(paper, s, rps, v) / _paper(paper, s, rps, variants.BASELINE)
            rows.append(
                {
                    "scenario": s,
                    "variant": v,
                    "ours_pct": est.value,
                    "ci_low": est.low,
                    "ci_high": est.high,
                    "paper_pct": _paper_improvement(s, v),
                    "paper_pct_from_tables": 100 * (from_tables - 1),
                    "paired_pct": pair.est.value,
                    "paired_ci_low": pair.est.low,
                    "paired_ci_high": pair.est.high,
                    "paired_n": pair.est.n,
                    "paired_p": pair.p(0.0),
                    "paired_pct_pooled": pooled.est.value,
                    "paired_pooled_low": pooled.est.low,
                    "paired_pooled_high": pooled.est.high,
                }
            )
    return pd.DataFrame(rows)


def ablation(study, opt: Options) -> pd.DataFrame:
    """The baseline and AQRR's switches one at a time, per scenario and pooled over the paper's scenarios
    (stratified by scenario; the moving ones have their own rows and section).

    P(variant > baseline) compares per-training average reward per step; the pooled P is the mean over
    scenarios. After those columns: the success rate and the steps of successful episodes over the same
    last episodes, the time analogue with its censored count, and the paired difference in reward per step
    against the baseline with its p-value (per scenario only: pooled, it would mix scales as the IQM would).
    """
    cache = train_cache(study, opt)
    base, rps = variants.BASELINE, "average_reward_per_step"
    rows = []
    for v in variants.ablation_variants():
        for s in (*study_scenarios(), POOLED):
            if s == POOLED and v == base:  # its only pooled figure would be P against itself
                continue
            scen = paper_scenarios() if s == POOLED else (s,)
            have = [x for x in scen if (x, v) in cache]
            if not have:
                continue
            row = {"scenario": s, "variant": v}
            if s != POOLED:
                pt = cache[(s, v)]
                row["average_time_s"] = time_per_training(study[(s, v)])
                for m in ("average_return", "average_steps", rps, POOLED_RPS):
                    row[m] = stats.mean_ci(pt[m], **opt.boot)
            # Pooled over the scenarios the IQM would mix scales (reward per step is higher on random
            # maps); P(better than the baseline) is computed per scenario and averaged, so it pools fairly.
            rs = [cache[(x, v)][rps] for x in have]
            row["iqm_reward_per_step"] = stats.NAN if s == POOLED else stats.iqm_ci(rs, **opt.boot)
            pairs = [(cache[(x, v)][rps], cache[(x, base)][rps]) for x in have if (x, base) in cache]
            better = pairs and v != base  # against itself it is 1/2 by construction
            row[p_better_column()] = stats.prob_improvement_ci(pairs, **opt.boot) if better else stats.NAN
            if s != POOLED:
                row.update(_ablation_additions(cache, s, v, opt))
            rows.append(row)
    df = pd.DataFrame(rows)
    counts = {c: "Int64" for c in ("success_steps_n", "streak_censored") if c in df}
    return df.astype(counts)


def ablation_markdown(abl: pd.DataFrame) -> str:
    """The ablation as two Markdown tables: the paper's measures with IQM and P(better), then (per
    scenario) the measures beside them and the paired difference."""
    if p_better_column() not in abl:
        return to_markdown(abl)
    cut = list(abl.columns).index(p_better_column()) + 1
    first = to_markdown(abl.iloc[:, :cut])
    rest = abl[abl.scenario != POOLED]
    second = to_markdown(rest[["scenario", "variant", *abl.columns[cut:]]])
    return first + "\n\n" + second


def _ablation_additions(cache, s: str, v: str, opt: Options) -> dict:
    """The ablation's columns beside the paper's measures, for one (scenario, variant)."""
    pt, base, rps = cache[(s, v)], variants.BASELINE, "average_reward_per_step"
    pair = pooled = paired.NAN
    if v != base and (s, base) in cache:
        pair = paired.difference(pt[rps], cache[(s, base)][rps], **opt.boot)
        pooled = paired.difference(pt[POOLED_RPS], cache[(s, base)][POOLED_RPS], **opt.boot)
    return {
        "success_rate": mean_with_count(pt["success"], opt),
        "success_steps": mean_with_count(pt["success_steps"], opt),
        "success_steps_n": int(pt["success_steps"].notna().sum()),
        "episodes_to_streak": mean_with_count(pt["episodes_to_streak"], opt),
        "streak_censored": int(pt["streak_censored"].sum()),
        paired_column(): pair.est,
        f"{paired_column()}_p": pair.p(0.0),
        f"{paired_column()}_pooled": pooled.est,
    }


def goal_disc_ratio(t: pd.DataFrame) -> pd.Series:
    """Path length / shortest path to the goal disc (the centre within GOAL_RADIUS of the goal, where an
    episode succeeds), for successful episodes; NaN otherwise. That shortest path is the one to the goal's
    centre less GOAL_RADIUS: the disc is free of obstacles (every goal keeps more than GOAL_RADIUS plus the
    robot's radius to every obstacle edge and wall, tested), so the straight last GOAL_RADIUS into the centre
    is always free, and no path reaches the disc sooner. Unlike the optimality ratio to the centre, which the
    issue asks for, it cannot fall below 1."""
    from aqrr.world.env import GOAL_RADIUS

    ratio = t["path_length"] / (t["shortest_path"] - GOAL_RADIUS)
    return ratio.where(t["success"].astype(bool))


def greedy_evaluation(study, opt: Options) -> pd.DataFrame:
    """Success and collision rates (per-training rates, CI over trainings) and, over successful episodes,
    the optimality ratio path length / exact shortest path (to the goal's centre) and the same to the goal
    disc (`goal_disc_ratio`): median and IQM of all of them, with a bootstrap CI that resamples trainings
    (each with its episodes on every map), as every other interval; on a moving scenario also the median
    path / time-aware path (`aqrr.world.timed`: the shortest path that dodges the circles as they move)."""
    rows = []
    for (s, v), run in study.items():
        if run.eval is None:
            continue
        t = run.eval.assign(disc_ratio=goal_disc_ratio(run.eval))
        per_seed = t.groupby("seed")[["success", "collision"]].mean()
        trainings = [g for _, g in t.groupby("seed")]
        by_training = [g["optimality_ratio"].to_numpy() for g in trainings]
        by_training_disc = [g["disc_ratio"].to_numpy() for g in trainings]
        row = {
            "scenario": s,
            "variant": v,
            "maps": int(t["map_seed"].nunique()),
            "episodes": len(t),
            "success_rate": stats.mean_ci(per_seed["success"], **opt.boot),
            "collision_rate": stats.mean_ci(per_seed["collision"], **opt.boot),
            "ratio_median": stats.cluster_ci(by_training, np.median, **opt.boot),
            "ratio_iqm": stats.cluster_ci(by_training, stats.iqm, **opt.boot),
            "disc_ratio_median": stats.cluster_ci(by_training_disc, np.median, **opt.boot),
            "disc_ratio_iqm": stats.cluster_ci(by_training_disc, stats.iqm, **opt.boot),
        }
        if "time_aware_ratio" in t:  # a moving scenario: path over the time-aware path, too
            by_training_timed = [g["time_aware_ratio"].to_numpy() for g in trainings]
            row["time_ratio_median"] = stats.cluster_ci(by_training_timed, np.median, **opt.boot)
        rows.append(row)
    df = pd.DataFrame(rows)
    if df.empty:
        return df
    order = {"scenario": list(SCENARIOS), "variant": list(variants.VARIANTS)}
    rank = {c: {name: i for i, name in enumerate(names)} for c, names in order.items()}
    return df.sort_values(["scenario", "variant"], key=lambda c: c.map(rank[c.name]))


def timing(study) -> pd.DataFrame:
    """Wall time of each train stage (papermill's measure of the executed notebook) and its parts."""
    rows = []
    for (s, v), run in study.items():
        nb, st = run.notebook, run.stage
        rows.append(
            {
                "stage": f"train@{s}-{v}",
                "start": nb.get("start_time"),
                "end": nb.get("end_time"),
                "wall_s": nb.get("duration", np.nan),
                "train_s": st.get("train_s", np.nan),
                "eval_s": st.get("eval_s", np.nan),
                "recording_s": st.get("recording_s", np.nan),
                "seeds": int(run.episodes["seed"].nunique()),
                "episodes": int(run.episodes.groupby("seed").size().max()),
                "env_steps": int(run.episodes["steps"].sum()),
            }
        )
    df = pd.DataFrame(rows)
    return df.astype({c: "Int64" for c in ("seeds", "episodes", "env_steps")}) if len(df) else df


# --- Markdown and CSV --------------------------------------------------------------------------------


def _clock(iso) -> str:
    return pd.Timestamp(iso).strftime("%H:%M:%S") if isinstance(iso, str) else ""


def timing_markdown(tm: pd.DataFrame) -> str:
    """The wall-time table with its start and end as clock times."""
    return to_markdown(tm.assign(start=tm["start"].map(_clock), end=tm["end"].map(_clock)))


def estimates_to_frame(df: pd.DataFrame) -> pd.DataFrame:
    """Split every Estimate cell into <col>, <col>_low, <col>_high numeric columns (for CSV)."""
    out = {}
    for c in df.columns:
        if df[c].map(lambda x: isinstance(x, stats.Estimate)).any():
            # A missing cell (NaN, e.g. no time for the pooled rows) stays NaN in all three columns.
            for suffix, attr in (("", "value"), ("_low", "low"), ("_high", "high")):
                out[c + suffix] = df[c].map(lambda e, a=attr: getattr(e, a, np.nan))
        else:
            out[c] = df[c]
    return pd.DataFrame(out)


def to_markdown(df: pd.DataFrame, digits: int = 3) -> str:
    def cell(x):
        if isinstance(x, stats.Estimate):
            return x.fmt(digits)
        if x is None or x is pd.NA:
            return ""
        if isinstance(x, float):
            return "n/a" if np.isnan(x) else f"{x:.{digits}f}"
        return x

    return df.map(cell).rename(columns=lambda c: c.replace("_", " ")).to_markdown(index=False)
