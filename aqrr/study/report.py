"""The study report: from a study folder of runs to tables (Markdown + CSV), figures (PNG) and README.md.

A study folder holds, for every (scenario, variant) that the train notebook ran:

    <runs>/<scenario>/<variant>/     the learner's run files plus eval.parquet, eval_paths.npz, stage.json
    <runs>/<scenario>/<variant>.ipynb the executed train notebook (papermill's metadata gives its wall time)

Metric definitions (paper §4.1(4); see docs/study.md for the reasoning):
- one *training* is one seed's 100 episodes; every figure in Tables 2/3 is a mean over trainings with a 95%
  bootstrap CI (unit: training);
- average return, average steps and average reward per step are means over the last ``last`` (10)
  episodes of each training; reward per step is the mean of the per-episode ratios return/steps (Formula 15);
- average time is the wall time of the batch divided by the number of trainings in it (one measurement,
  no CI): our seeds train together, so a training has no wall time of its own.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd

from aqrr.commands.bench import machine_info
from aqrr.study import stats
from aqrr.study.evaluate import load_eval, save_eval  # noqa: F401  (re-exported for the notebooks)
from aqrr.study.plotting import COLORS, LABELS, plot_learning_curves, plot_paths_on_map, shortest  # noqa: F401
from aqrr.study.stats import per_training

SCENARIOS = ("fixed", "random")
VARIANTS = ("ddqn", "ms_ddqn", "ecms_ddqn", "avg_only", "redist_only", "prio_only", "aqrr")
PAPER_VARIANTS = ("ddqn", "ms_ddqn", "ecms_ddqn", "aqrr")
ABLATION = ("ddqn", "avg_only", "redist_only", "prio_only", "aqrr")
# The % improvements over DDQN in reward per step as the paper's text states them (§4.2, after Tables 2 and
# 3). They are not what its tables give (`paper_pct_from_tables` in `improvement`); the report shows both.
PAPER_IMPROVEMENT = {
    "fixed": {"ms_ddqn": 5.38, "ecms_ddqn": 6.45, "aqrr": 11.43},
    "random": {"ms_ddqn": 3.50, "ecms_ddqn": 5.59, "aqrr": 8.33},
}
METRICS = ("average_time_s", "average_return", "average_steps", "average_reward_per_step")
METRIC_LABELS = {
    "average_time_s": "average time (s)",
    "average_return": "average return",
    "average_steps": "average steps",
    "average_reward_per_step": "average reward per step",
}


# --- the study folder --------------------------------------------------------------------------------


@dataclass
class Run:
    """Everything one train-notebook stage wrote."""

    scenario: str
    variant: str
    dir: Path
    config: dict
    metrics: dict
    episodes: pd.DataFrame
    eval: pd.DataFrame | None = None
    eval_paths: list[np.ndarray] | None = None
    stage: dict = field(default_factory=dict)
    notebook: dict = field(default_factory=dict)  # papermill metadata of the executed notebook


def _json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


def load_run(runs_dir: str | Path, scenario: str, variant: str) -> Run:
    d = Path(runs_dir) / scenario / variant
    if not (d / "episodes.parquet").exists():
        raise FileNotFoundError(f"no run at {d} (missing episodes.parquet)")
    run = Run(
        scenario,
        variant,
        d,
        _json(d / "config.json"),
        _json(d / "metrics.json"),
        pd.read_parquet(d / "episodes.parquet"),
        stage=_json(d / "stage.json"),
    )
    if (d / "eval.parquet").exists():
        run.eval, run.eval_paths = load_eval(d)
    nb = Path(runs_dir) / scenario / f"{variant}.ipynb"
    if nb.exists():
        run.notebook = json.loads(nb.read_text()).get("metadata", {}).get("papermill", {})
    return run


def load_study(runs_dir: str | Path) -> dict[tuple[str, str], Run]:
    """Every run found under ``runs_dir``, keyed by (scenario, variant)."""
    found = {
        (s, v): load_run(runs_dir, s, v)
        for s in SCENARIOS
        for v in VARIANTS
        if (Path(runs_dir) / s / v / "episodes.parquet").exists()
    }
    if not found:
        raise FileNotFoundError(f"no runs under {runs_dir} (expected <scenario>/<variant>/episodes.parquet)")
    return found


def paper_tables() -> pd.DataFrame:
    """The paper's Tables 2 and 3, long form: table, scenario, metric, variant, value."""
    with resources.files("aqrr").joinpath("data/paper_tables.csv").open() as f:
        wide = pd.read_csv(f)
    by_label = {v: k for k, v in LABELS.items()}
    long = wide.melt(id_vars=["table", "scenario", "metric"], var_name="label", value_name="value")
    long["variant"] = long.pop("label").map(by_label)
    return long


def _paper(paper: pd.DataFrame, scenario: str, metric: str, variant: str) -> float:
    hit = paper[(paper.scenario == scenario) & (paper.metric == metric) & (paper.variant == variant)]
    return float(hit.value.iloc[0]) if len(hit) else float("nan")


# --- per-training metrics ----------------------------------------------------------------------------


def time_per_training(run: Run) -> float:
    m = run.metrics
    if "wall_time_per_training_s" in m:
        return float(m["wall_time_per_training_s"])
    return float(m.get("wall_time_s", np.nan)) / max(1, run.episodes["seed"].nunique())


@dataclass
class Options:
    last: int = 10
    n_resamples: int = stats.N_RESAMPLES
    seed: int = 0
    random_maps_shown: int = 6

    @property
    def boot(self) -> dict:
        return {"n_resamples": self.n_resamples, "seed": self.seed}


# --- tables ------------------------------------------------------------------------------------------


def _train_cache(study, opt: Options) -> dict:
    return {k: per_training(r.episodes, opt.last) for k, r in study.items()}


def paper_comparison(study, scenario: str, opt: Options, paper: pd.DataFrame | None = None) -> pd.DataFrame:
    """Table 2 (fixed) or 3 (random), long form: a row per (metric, variant), ours with CI and the paper's."""
    paper = paper_tables() if paper is None else paper
    rows = []
    for v in PAPER_VARIANTS:
        run = study.get((scenario, v))
        pt = per_training(run.episodes, opt.last) if run else None
        for m in METRICS:
            if run is None:
                est = stats.NAN
            elif m == "average_time_s":
                t = time_per_training(run)
                est = stats.Estimate(t, np.nan, np.nan, int(run.episodes["seed"].nunique()))
            else:
                est = stats.mean_ci(pt[m], **opt.boot)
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
    cols = {}
    for v in PAPER_VARIANTS:
        sub = df[df.variant == v].set_index("metric")
        cols[f"{LABELS[v]} (ours)"] = [_fmt_row(sub.loc[m]) for m in METRICS]
        cols[f"{LABELS[v]} (paper)"] = [f"{sub.loc[m, 'paper']:.3f}" for m in METRICS]
    return pd.DataFrame(cols, index=[METRIC_LABELS[m] for m in METRICS]).to_markdown()


def _fmt_row(r) -> str:
    if np.isnan(r["ours"]):
        return "n/a"
    if np.isnan(r["ci_low"]):
        return f"{r['ours']:.3f}"
    return f"{r['ours']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"


def improvement(study, opt: Options, paper: pd.DataFrame | None = None) -> pd.DataFrame:
    """% improvement over DDQN in average reward per step: ours (ratio of means, with CI), the paper's as
    its text states it, and as its own Tables 2 and 3 give it."""
    paper = paper_tables() if paper is None else paper
    cache = _train_cache(study, opt)
    rows = []
    for s in SCENARIOS:
        base = cache.get((s, "ddqn"))
        for v in ("ms_ddqn", "ecms_ddqn", "aqrr"):
            cur = cache.get((s, v))
            if base is None or cur is None:
                est = stats.NAN
            else:
                r = stats.ratio_ci(
                    cur["average_reward_per_step"], base["average_reward_per_step"], **opt.boot
                )
                est = stats.Estimate(100 * (r.value - 1), 100 * (r.low - 1), 100 * (r.high - 1), r.n)
            rows.append(
                {
                    "scenario": s,
                    "variant": v,
                    "ours_pct": est.value,
                    "ci_low": est.low,
                    "ci_high": est.high,
                    "paper_pct": PAPER_IMPROVEMENT[s][v],
                    "paper_pct_from_tables": 100
                    * (
                        _paper(paper, s, "average_reward_per_step", v)
                        / _paper(paper, s, "average_reward_per_step", "ddqn")
                        - 1
                    ),
                }
            )
    return pd.DataFrame(rows)


def ablation(study, opt: Options) -> pd.DataFrame:
    """ddqn and AQRR's switches one at a time, per scenario and pooled over both (stratified by scenario).

    P(variant > ddqn) compares per-training average reward per step; the pooled P is the mean over scenarios.
    """
    cache = _train_cache(study, opt)
    rows = []
    for v in ABLATION:
        for s in (*SCENARIOS, "both"):
            if s == "both" and v == "ddqn":  # its only pooled figure would be P against itself
                continue
            scen = SCENARIOS if s == "both" else (s,)
            have = [x for x in scen if (x, v) in cache]
            if not have:
                continue
            rps = [cache[(x, v)]["average_reward_per_step"] for x in have]
            row = {"scenario": s, "variant": v}
            if s != "both":
                pt = cache[(s, v)]
                row["average_time_s"] = time_per_training(study[(s, v)])
                for m in ("average_return", "average_steps", "average_reward_per_step"):
                    row[m] = stats.mean_ci(pt[m], **opt.boot)
            # Pooled over both scenarios the IQM would mix two scales (reward per step is higher on random
            # maps); P(better than DDQN) is computed per scenario and averaged, so it pools fairly.
            row["iqm_reward_per_step"] = stats.NAN if s == "both" else stats.iqm_ci(rps, **opt.boot)
            pairs = [
                (cache[(x, v)]["average_reward_per_step"], cache[(x, "ddqn")]["average_reward_per_step"])
                for x in have
                if (x, "ddqn") in cache
            ]
            better = pairs and v != "ddqn"  # against itself it is 1/2 by construction
            row["p_better_than_ddqn"] = stats.prob_improvement_ci(pairs, **opt.boot) if better else stats.NAN
            rows.append(row)
    return pd.DataFrame(rows)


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
    (each with its episodes on every map), as every other interval."""
    rows = []
    for (s, v), run in study.items():
        if run.eval is None:
            continue
        t = run.eval.assign(disc_ratio=goal_disc_ratio(run.eval))
        per_seed = t.groupby("seed")[["success", "collision"]].mean()
        trainings = [g for _, g in t.groupby("seed")]
        by_training = [g["optimality_ratio"].to_numpy() for g in trainings]
        by_training_disc = [g["disc_ratio"].to_numpy() for g in trainings]
        rows.append(
            {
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
        )
    df = pd.DataFrame(rows)
    order = {v: i for i, v in enumerate(VARIANTS)}
    return df.sort_values(["scenario", "variant"], key=lambda c: c.map(order) if c.name == "variant" else c)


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


def _clock(iso) -> str:
    return pd.Timestamp(iso).strftime("%H:%M:%S") if isinstance(iso, str) else ""


def estimates_to_frame(df: pd.DataFrame) -> pd.DataFrame:
    """Split every Estimate cell into <col>, <col>_low, <col>_high numeric columns (for CSV)."""
    out = {}
    for c in df.columns:
        if df[c].map(lambda x: isinstance(x, stats.Estimate)).any():
            # A missing cell (NaN, e.g. no time for the pooled "both" rows) stays NaN in all three columns.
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


# --- claims: computed from the numbers, never typed ----------------------------------------------------


VERDICTS = {
    "supported": "our means point the paper's way and every 95% CI excludes no effect",
    "not significant": "our means point the paper's way, but not every 95% CI excludes no effect",
    "not supported": "some mean of ours points the other way (no CI excluding it), or the paper's figure "
    "lies outside our 95% CI",
    "contradicted": "some mean of ours points the other way and its 95% CI excludes no effect",
    "inconclusive": "our 95% CI contains the paper's figure, but also no effect at all",
}


def _verdict(target: pd.Series, others: dict[str, pd.Series], higher: bool, opt: Options) -> tuple[str, str]:
    """The paper's way is target's mean beating every other's. 'supported' when it does and every
    P(better) has its CI above 1/2; 'not significant' when it does but not every P's CI is; 'contradicted'
    when some other beats it with that P's CI below 1/2; otherwise 'not supported'."""
    sign = 1 if higher else -1
    ps = {v: stats.prob_improvement_ci([(sign * target, sign * o)], **opt.boot) for v, o in others.items()}
    means = {v: o.mean() for v, o in others.items()}
    best = all(sign * target.mean() > sign * m for m in means.values())
    evidence = ", ".join(f"P(better than {LABELS[v]}) = {p}" for v, p in ps.items())
    if best:
        return ("supported" if all(p.low > 0.5 for p in ps.values()) else "not significant"), evidence
    beaten = [v for v, m in means.items() if sign * target.mean() < sign * m]
    return ("contradicted" if any(ps[v].high < 0.5 for v in beaten) else "not supported"), evidence


def claims(
    study, opt: Options, evaluation: pd.DataFrame | None = None, improvements: pd.DataFrame | None = None
) -> pd.DataFrame:
    """The paper's claims, each checked against our data. Returns claim, verdict, evidence."""
    cache = _train_cache(study, opt)
    improvements = improvement(study, opt) if improvements is None else improvements
    out = []

    def add(claim, verdict, evidence):
        out.append({"claim": claim, "verdict": verdict, "evidence": evidence})

    for s in SCENARIOS:
        tab = "Table 2" if s == "fixed" else "Table 3"
        have = [v for v in PAPER_VARIANTS if (s, v) in cache]
        if "aqrr" not in have or len(have) < 2:
            continue
        others = [v for v in have if v != "aqrr"]
        times = {v: time_per_training(study[(s, v)]) for v in have}
        fastest = min(times, key=times.get)
        add(
            f"{s}: AQRR-DDQN has the shortest average time ({tab})",
            "supported" if fastest == "aqrr" else "not supported",
            "one measurement per variant, no CI: "
            + ", ".join(f"{LABELS[v]} {t:.3g} s" for v, t in times.items()),
        )
        for metric, higher, what in (
            ("average_steps", False, "the fewest average steps"),
            ("average_return", True, "the highest average return"),
            ("average_reward_per_step", True, "the highest average reward per step"),
        ):
            verdict, ev = _verdict(
                cache[(s, "aqrr")][metric], {v: cache[(s, v)][metric] for v in others}, higher, opt
            )
            add(f"{s}: AQRR-DDQN has {what} ({tab})", verdict, ev)
        for _, r in improvements[improvements.scenario == s].iterrows():
            if np.isnan(r.ours_pct):
                continue
            ci = f"{r.ours_pct:.2f}% [{r.ci_low:.2f}, {r.ci_high:.2f}]"
            inside = bool(r.ci_low <= r.paper_pct <= r.ci_high)
            if r.ci_low > 0:
                verdict = "supported"
            elif r.ours_pct > 0:
                verdict = "not significant"
            else:
                verdict = "contradicted" if r.ci_high < 0 else "not supported"
            add(f"{s}: {LABELS[r.variant]} improves reward per step over DDQN", verdict, f"ours {ci}")
            where = "inside" if inside else ("below" if r.paper_pct < r.ci_low else "above")
            tables_where = "inside" if r.ci_low <= r.paper_pct_from_tables <= r.ci_high else "outside"
            add(
                f"{s}: {LABELS[r.variant]} improves it by about {r.paper_pct:.2f}% (the paper's figure)",
                ("supported" if r.ci_low > 0 else "inconclusive") if inside else "not supported",
                f"the paper's {r.paper_pct:.2f}% is {where} our 95% CI {ci}"
                + ("" if inside else f" (ours {'larger' if where == 'below' else 'smaller'})")
                + f"; its Tables 2/3 give {r.paper_pct_from_tables:.2f}%, {tables_where} it",
            )
        verdict, ev = _verdict(
            cache[(s, "aqrr")]["return_std"], {v: cache[(s, v)]["return_std"] for v in others}, False, opt
        )
        add(
            f"{s}: AQRR-DDQN is the most stable late in training (Figs. 6/9)",
            verdict,
            "per-training std of the return over the last episodes; " + ev,
        )
        if evaluation is not None and len(evaluation):
            ev_s = evaluation[(evaluation.scenario == s) & evaluation.variant.isin(PAPER_VARIANTS)]
            rates = {r.variant: (r.success_rate.value, r.collision_rate.value) for r in ev_s.itertuples()}
            ok = bool(rates) and all(sr == 1.0 and cr == 0.0 for sr, cr in rates.values())
            add(
                f"{s}: all four algorithms reach the goal without collision after training",
                "supported" if ok else "not supported",
                "greedy evaluation, success / collision rate: "
                + ", ".join(f"{LABELS[v]} {sr:.1%} / {cr:.1%}" for v, (sr, cr) in rates.items()),
            )
    # The paper's attributions of each gain to one component, tested with the ablation variants.
    for s in SCENARIOS:
        if (s, "ddqn") not in cache:
            continue
        base = cache[(s, "ddqn")]
        if (s, "avg_only") in study:
            ta, td = time_per_training(study[(s, "avg_only")]), time_per_training(study[(s, "ddqn")])
            add(
                f"{s}: the averaged target (avg only) shortens the average time versus DDQN",
                "supported" if ta < td else "not supported",
                f"one measurement each, no CI: avg only {ta:.3g} s, DDQN {td:.3g} s",
            )
        for v, metric, higher, what in (
            ("prio_only", "average_steps", False, "reduces the average steps"),
            ("redist_only", "return_std", False, "makes late training more stable"),
        ):
            if (s, v) in cache:
                verdict, ev = _verdict(cache[(s, v)][metric], {"ddqn": base[metric]}, higher, opt)
                add(f"{s}: {LABELS[v]} {what} versus DDQN", verdict, ev)
    return pd.DataFrame(out, columns=["claim", "verdict", "evidence"])


def summary(tables: dict[str, pd.DataFrame], abl: pd.DataFrame) -> list[str]:
    """Where our numbers and the paper's part, as Markdown bullets computed from Tables 2/3 and the
    ablation (the report opens with them)."""
    lines = []
    for m in ("average_return", "average_steps", "average_reward_per_step"):
        rows = pd.concat([t[t.metric == m] for t in tables.values()]).dropna(
            subset=["ours", "ci_low", "paper"]
        )
        if not len(rows):
            continue
        below, above = int((rows.paper < rows.ci_low).sum()), int((rows.paper > rows.ci_high).sum())
        diff = 100 * (rows.ours / rows.paper - 1)
        lines.append(
            f"- {METRIC_LABELS[m].capitalize()}: the paper's value lies outside our 95% CI in "
            f"{below + above} of {len(rows)} columns of Tables 2 and 3 (ours higher in {below}, lower in "
            f"{above}); ours differs from the paper's by {diff.min():+.0f}% to {diff.max():+.0f}%."
        )
    singles = ("avg_only", "redist_only", "prio_only")
    for s in SCENARIOS:
        sub = abl[abl.scenario == s].set_index("variant")
        if "aqrr" not in sub.index or not any(v in sub.index for v in singles):
            continue
        rps = sub["average_reward_per_step"]
        best = max((v for v in singles if v in sub.index), key=lambda v: rps[v].value)
        worse = [v for v in singles if v in sub.index and sub.loc[v, "p_better_than_ddqn"].value < 0.5]
        below = ", ".join(f"{LABELS[v]} {sub.loc[v, 'p_better_than_ddqn']}" for v in worse)
        lines.append(
            f"- {s}, ablation: the best single switch by mean reward per step is {LABELS[best]}, "
            f"{rps[best]}, against {rps['aqrr']} for AQRR-DDQN with all three"
            + (f"; P(better than DDQN) is below 1/2 for {below}" if worse else "")
            + "."
        )
    return lines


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


# --- figures -----------------------------------------------------------------------------------------


def _eval_path(run: Run, seed: int, map_seed: int):
    t = run.eval
    hit = np.flatnonzero((t["seed"].to_numpy() == seed) & (t["map_seed"].to_numpy() == map_seed))
    return run.eval_paths[int(hit[0])] if len(hit) else None


def figure_fixed_paths(study, seed: int = 0):
    """Fig. 7: the paths of the four paper algorithms on the fixed map, training ``seed`` (chosen in advance,
    never the best), plus every seed's path per algorithm in a second figure."""
    import matplotlib.pyplot as plt

    from aqrr.world.scenarios import make_map

    m = make_map("fixed")
    runs = {
        v: study[("fixed", v)]
        for v in PAPER_VARIANTS
        if ("fixed", v) in study and study[("fixed", v)].eval is not None
    }
    fig, ax = plt.subplots(figsize=(6, 6))
    plot_paths_on_map(
        ax,
        m,
        {v: p for v, r in runs.items() if (p := _eval_path(r, seed, -1)) is not None},
        title=f"fixed map, greedy paths of training seed {seed}",
    )
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()

    fig_all, axes = plt.subplots(2, 2, figsize=(10, 10))
    for ax, (v, r) in zip(axes.ravel(), runs.items(), strict=False):
        plot_paths_on_map(ax, m, {}, title=f"{LABELS[v]}: all {len(r.eval_paths)} seeds")
        for p in r.eval_paths:
            ax.plot(p[:, 0], p[:, 1], color=COLORS[v], alpha=0.15, lw=0.8)
    fig_all.tight_layout()
    return fig, fig_all


def figure_random_paths(study, opt: Options, seed: int = 0):
    """Fig. 10: the four paper algorithms on the first held-out random maps (training ``seed``)."""
    import matplotlib.pyplot as plt

    from aqrr.world.scenarios import make_map

    runs = {
        v: study[("random", v)]
        for v in PAPER_VARIANTS
        if ("random", v) in study and study[("random", v)].eval is not None
    }
    if not runs:
        return None
    map_seeds = list(dict.fromkeys(next(iter(runs.values())).eval["map_seed"].astype(int)))
    map_seeds = map_seeds[: opt.random_maps_shown]
    cols = min(3, len(map_seeds))
    rows = int(np.ceil(len(map_seeds) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 4.5 * rows), squeeze=False)
    for ax, ms in zip(axes.ravel(), map_seeds, strict=False):
        paths = {v: p for v, r in runs.items() if (p := _eval_path(r, seed, ms)) is not None}
        plot_paths_on_map(ax, make_map("random", ms), paths, title=f"map seed {ms}")
    for ax in axes.ravel()[len(map_seeds) :]:
        ax.set_visible(False)
    axes.ravel()[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def figure_optimality(study):
    """Distributions of path length / shortest path over successful greedy episodes, per variant."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, s in zip(axes, SCENARIOS, strict=True):
        vs = [v for v in VARIANTS if (s, v) in study and study[(s, v)].eval is not None]
        data = [study[(s, v)].eval["optimality_ratio"].dropna().to_numpy() for v in vs]
        keep = [i for i, d in enumerate(data) if len(d)]
        if keep:
            bp = ax.boxplot(
                [data[i] for i in keep],
                tick_labels=[LABELS[vs[i]] for i in keep],
                showfliers=False,
                patch_artist=True,
            )
            for patch, i in zip(bp["boxes"], keep, strict=True):
                patch.set_facecolor(COLORS[vs[i]])
                patch.set_alpha(0.5)
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_title(f"{s}: path length / shortest path (successful episodes)", fontsize=9)
        ax.tick_params(axis="x", rotation=30, labelsize=8)
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig


# --- the whole report --------------------------------------------------------------------------------


def render_notebooks(notebooks: list[Path], out_dir: Path) -> list[Path]:
    """HTML of executed notebooks without their input cells (nbconvert), one file each."""
    from nbconvert import HTMLExporter

    exporter = HTMLExporter(exclude_input=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for nb in notebooks:
        html, _ = exporter.from_filename(str(nb))
        name = f"train-{nb.parent.name}-{nb.stem}.html" if nb.parent.name in SCENARIOS else f"{nb.stem}.html"
        (out_dir / name).write_text(html)
        written.append(out_dir / name)
    return written


def write_report(
    runs_dir: str | Path,
    out_dir: str | Path,
    opt: Options | None = None,
    started: float | None = None,
    render: bool = True,
) -> Path:
    """Write reports/: tables/*.md|csv, figures/*.png, notebooks/*.html, README.md; returns README's path."""
    import matplotlib.pyplot as plt

    opt = opt or Options()
    started = time.time() if started is None else started
    runs_dir, out = Path(runs_dir), Path(out_dir)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    study = load_study(runs_dir)
    paper = paper_tables()

    def table(name: str, df: pd.DataFrame, md: str | None = None) -> str:
        estimates_to_frame(df).to_csv(out / "tables" / f"{name}.csv", index=False)
        md = to_markdown(df) if md is None else md
        (out / "tables" / f"{name}.md").write_text(md + "\n")
        return md

    def figure(name: str, fig) -> str:
        if fig is None:
            return "(no data)"
        fig.savefig(out / "figures" / f"{name}.png", dpi=110)
        plt.close(fig)
        return f"![{name}](figures/{name}.png)"

    tables = {s: paper_comparison(study, s, opt, paper) for s in SCENARIOS}
    md_tables = {
        s: table(f"table{2 if s == 'fixed' else 3}_{s}", tables[s], paper_comparison_markdown(tables[s]))
        for s in SCENARIOS
    }
    imp = improvement(study, opt, paper)
    md_imp = table("improvement_over_ddqn", imp)
    abl = ablation(study, opt)
    md_abl = table("ablation", abl)
    ev = greedy_evaluation(study, opt)
    md_ev = table("greedy_evaluation", ev)
    cl = claims(study, opt, ev, imp)
    md_cl = table("claims", cl)

    figs = {}
    for s in SCENARIOS:
        for name, vs in (("learning_curves", PAPER_VARIANTS), ("learning_curves_ablation", ABLATION)):
            runs = {v: study[(s, v)].episodes for v in vs if (s, v) in study}
            if runs:
                fig, ax = plt.subplots(figsize=(7, 4))
                plot_learning_curves(ax, runs, seed=opt.seed, n_resamples=opt.n_resamples)
                ax.set_title(f"{s} scenario: return per episode, mean and 95% CI over seeds", fontsize=9)
                fig.tight_layout()
                figs[f"{name}_{s}"] = figure(f"{name}_{s}", fig)
    if any(s == "fixed" and r.eval is not None for (s, _), r in study.items()):
        f1, f2 = figure_fixed_paths(study)
        figs["paths_fixed"], figs["paths_fixed_all_seeds"] = (
            figure("paths_fixed", f1),
            figure("paths_fixed_all_seeds", f2),
        )
    figs["paths_random"] = figure("paths_random", figure_random_paths(study, opt))
    figs["optimality_ratio"] = figure("optimality_ratio", figure_optimality(study))

    notebooks = sorted(runs_dir.glob("*/*.ipynb"))
    html = render_notebooks(notebooks, out / "notebooks") if render else []

    tm = timing(study)
    report_s = time.time() - started
    tm = pd.concat([tm, pd.DataFrame([{"stage": "report", "wall_s": report_s}])], ignore_index=True)
    md_tm = table(
        "wall_time", tm, to_markdown(tm.assign(start=tm["start"].map(_clock), end=tm["end"].map(_clock)))
    )
    machine = machine_info()  # the report stage runs on the machine the train stages ran on
    readme = _readme(
        study,
        opt,
        md_tables,
        md_imp,
        md_abl,
        md_ev,
        md_cl,
        cl,
        figs,
        md_tm,
        tm,
        machine,
        html,
        paper,
        summary(tables, abl),
    )
    path = out / "README.md"
    path.write_text(readme)
    return path


def _train_parameter(study, name: str, default: str = "?") -> str:
    """The values of a train-notebook parameter the stages were run with (papermill records them)."""
    counts = sorted({str(r.notebook.get("parameters", {}).get(name, default)) for r in study.values()})
    return ", ".join(counts) or "?"


def _span(tm: pd.DataFrame) -> str:
    st, en = pd.to_datetime(tm["start"].dropna(), utc=True), pd.to_datetime(tm["end"].dropna(), utc=True)
    if st.empty:
        return ""
    return f" The train stages ran from {st.min():%Y-%m-%d %H:%M} to {en.max():%H:%M} UTC."


def _readme(
    study, opt, md_tables, md_imp, md_abl, md_ev, md_cl, cl, figs, md_tm, tm, machine, html, paper, gist
) -> str:
    from aqrr.world.env import GOAL_RADIUS

    any_run = next(iter(study.values()))
    seeds = int(any_run.episodes["seed"].nunique())
    episodes = int(any_run.episodes.groupby("seed").size().max())
    total = float(np.nansum(tm["wall_s"]))
    counts = cl["verdict"].value_counts()
    n_eval = {s: int(r.eval["map_seed"].nunique()) for (s, _), r in study.items() if r.eval is not None}
    lines = [
        "# AQRR-DDQN reproduction: study report",
        "",
        f"Generated by `dvc repro` (stage `report`) from {len(study)} runs of {seeds} trainings x {episodes} "
        f"episodes each. Every number below is computed from the runs; nothing is typed in by hand. "
        f"Intervals are 95% percentile bootstrap CIs ({opt.n_resamples} resamples, seed {opt.seed}); "
        "the unit "
        f"of resampling is one training (seed). Metric definitions and choices: `docs/study.md`.",
        "",
        "## Where ours and the paper's part",
        "",
        *gist,
        "- The paper's claims, checked one by one (section 6): "
        + ", ".join(f"{counts.get(v, 0)} {v}" for v in VERDICTS)
        + f" of {len(cl)}.",
        "",
        "## 1. Tables 2 and 3 beside the paper",
        "",
        f"Return, steps and reward per step: mean over the last {opt.last} episodes of each training, then "
        "mean over trainings. **Average time** is what we measured: the wall time of the whole batch of "
        "trainings (a variant's seeds train together, batched, split over the worker processes of "
        "section 5) divided by the number of trainings. It is a single measurement, so it has no CI, and "
        "it is not comparable in absolute terms with the paper's (an i5-8300H laptop with an RTX 3060; "
        "how it scheduled its trainings the paper does not say).",
        "",
        "### Table 2: fixed scenario",
        "",
        md_tables["fixed"],
        "",
        "### Table 3: random scenario",
        "",
        md_tables["random"],
        "",
        "### Improvement over DDQN in average reward per step (%)",
        "",
        "Ours is 100 x (mean of the variant / mean of DDQN - 1), with a bootstrap CI resampling both. "
        "`paper pct` is the figure the paper's text states; `paper pct from tables` is what its own "
        "Tables 2 and 3 give, which differs.",
        "",
        md_imp,
        "",
        "## 2. Ablation: AQRR's three switches one at a time",
        "",
        "`avg_only` = averaged target (K=5), `redist_only` = Formula 8/9 rewards, `prio_only` = "
        "reward-prioritized selection; `aqrr` has all three. IQM = interquartile mean of the per-training "
        "reward per step. P(better than DDQN) = probability that a random training of the variant has a "
        "higher reward per step than a random DDQN training (ties count 1/2); n/a for DDQN itself. The "
        "`both` rows give only that P, the mean over the two scenarios with a bootstrap stratified by "
        "scenario: an IQM pooled over them would mix two scales.",
        "",
        md_abl,
        "",
        "## 3. Greedy evaluation",
        "",
        "Each training's final network acts greedily (no exploration) on "
        + ", ".join(f"{n} {s} map(s)" for s, n in sorted(set(n_eval.items())))
        + " (random: held-out map seeds 2^31 + i, disjoint from every training map and the same for every "
        "variant). Success and collision rates: per training, then mean over trainings. "
        "Optimality ratio (ratio): path "
        "length / exact shortest path (clearance = the robot radius) over successful episodes; median "
        "and IQM over all of them, with a bootstrap that resamples trainings. The shortest path runs to "
        f"the goal's centre, while an episode succeeds within {GOAL_RADIUS} m of it, so a ratio can fall "
        "slightly below 1. Disc ratio: the same against the shortest path to that goal disc (the one to "
        f"the centre less {GOAL_RADIUS} m, since the disc is free of obstacles), which cannot fall below 1.",
        "",
        md_ev,
        "",
        "## 4. Figures",
        "",
        "Learning curves (as Figs. 6 and 9), the four paper algorithms:",
        "",
        figs.get("learning_curves_fixed", "(no data)"),
        figs.get("learning_curves_random", "(no data)"),
        "",
        "The same for the ablation variants:",
        "",
        figs.get("learning_curves_ablation_fixed", "(no data)"),
        figs.get("learning_curves_ablation_random", "(no data)"),
        "",
        "Greedy paths on the fixed map (as Fig. 7; training seed 0, fixed in advance, and all seeds):",
        "",
        figs.get("paths_fixed", "(no data)"),
        figs.get("paths_fixed_all_seeds", "(no data)"),
        "",
        f"Greedy paths on the first {opt.random_maps_shown} held-out random maps "
        "(as Fig. 10; training seed 0):",
        "",
        figs.get("paths_random", "(no data)"),
        "",
        "Optimality ratio distributions:",
        "",
        figs.get("optimality_ratio", "(no data)"),
        "",
        "## 5. Wall time and machine",
        "",
        f"Whole study: **{total:.0f} s ({total / 60:.1f} min)**, the sum of the stages below "
        "(dvc runs them one "
        f"after the other).{_span(tm)} Stage wall time is papermill's duration of the executed notebook "
        "(kernel start included); train/eval/recording are measured inside it.",
        "",
        "Machine (the one the report stage ran on; `dvc repro` runs every stage on one): "
        f"{machine.get('cpu')}, {machine.get('cores')} cores, {machine.get('platform')}, Python "
        f"{machine.get('python')}, torch {machine.get('torch')} (MKL_CBWR={machine.get('mkl_cbwr')}); "
        "torch threads in the train stages: "
        f"{_train_parameter(study, 'threads')} (the `threads` parameter; 0 = torch's default), worker "
        f"processes: {_train_parameter(study, 'workers', '1')} (the `workers` parameter; the seeds are "
        "split over them, which changes no result). The same code and seeds give the same results bit for "
        "bit on the same kind of CPU; on another kind that is not assured: torch's CPU matmuls (MKL) may "
        "round differently there, and a training's trajectories then part like another draw "
        '(docs/study.md, "Another machine").',
        "",
        md_tm,
        "",
        "## 6. Deviations and assumptions",
        "",
        "Choices where the paper is silent (details in `docs/study.md` and `docs/learner.md`):",
        "",
        "- Average time: batch wall time / number of trainings (see section 1).",
        f"- Average steps: over the same last {opt.last} episodes as return and reward per step. "
        + paper_consistency(paper),
        "- Reward per step: mean over episodes of return / steps (Formula 15), not mean return / mean steps.",
        "- Intervals: percentile bootstrap over trainings; the paper reports point values only.",
        "- Figures 7 and 10 show training seed 0 (chosen before running), never a selected best seed.",
        "- MS-DDQN uses n = 3 step returns, ECMS-DDQN's pool share rule and the epsilon schedule are our "
        "assumptions (`docs/learner.md`); the environment's reward and sensing follow §4.1 "
        "(`docs/environment.md`).",
        "- Formula 9 double-counts the future: r'_t = r_t + sum_k gamma^k r_{t+k} is already a discounted "
        "return, and the target adds gamma Q(s', a') on top, so every future reward enters the target twice. "
        "We implement it literally (`redistribution: paper`), as the paper's results rest on it.",
        "",
        f"### Which of the paper's claims our data supports ({len(cl)} checked: "
        + ", ".join(f"{counts.get(v, 0)} {v}" for v in VERDICTS)
        + ")",
        "",
        "Verdicts are computed from the numbers above: "
        + "; ".join(f"**{v}**: {why}" for v, why in VERDICTS.items())
        + ". 'The paper's way' compares our means; the CIs are those of P(better) against 1/2 for the "
        "per-training comparisons and of the improvement against 0. The time rows rest on one measurement "
        "per variant (no CI), so their verdicts say only which measured time was shortest.",
        "",
        md_cl,
        "",
        "## Notebooks",
        "",
        "Executed notebooks (nbconvert, input hidden): "
        + (", ".join(f"[{p.stem}](notebooks/{p.name})" for p in html) if html else "(not rendered)"),
        "",
        "Each (scenario, variant) also has a rerun recording at `runs/<scenario>/<variant>.rrd` "
        "(DVC-cached, not in git): `rerun runs/fixed/aqrr.rrd`.",
        "",
    ]
    return "\n".join(lines)
