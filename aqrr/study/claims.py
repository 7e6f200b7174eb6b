"""The paper's claims, each checked against a study's numbers and given a verdict, and the report's opening
summary of where ours and the paper's part. Computed from the tables of `aqrr.study.tables`, never typed.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import stats
from aqrr.study.tables import (
    METRIC_LABELS,
    Options,
    count_word,
    improvement,
    p_better_column,
    time_per_training,
    train_cache,
)
from aqrr.world.scenarios import SCENARIOS

VERDICTS = {
    "supported": "our means point the paper's way and every 95% CI excludes no effect",
    "not significant": "our means point the paper's way, but not every 95% CI excludes no effect",
    "not supported": "some mean of ours points the other way (no CI excluding it), or the paper's figure "
    "lies outside our 95% CI",
    "contradicted": "some mean of ours points the other way and its 95% CI excludes no effect",
    "inconclusive": "our 95% CI contains the paper's figure, but also no effect at all",
}

# The paper's attributions of a gain to one of AQRR's components, each tested with the ablation variant
# that has that component alone: (variant, per-training metric, higher is better, what the paper says).
# The time attribution is a separate claim: time has one measurement per variant, no per-training values.
PAPER_ATTRIBUTIONS = (
    ("prio_only", "average_steps", False, "reduces the average steps"),
    ("redist_only", "return_std", False, "makes late training more stable"),
)
PAPER_TIME_ATTRIBUTION = ("avg_only", "the averaged target (avg only)", "avg only")
"""The variant the paper credits with the shorter time, how the claim names it, and how its evidence does."""


def _verdict(target: pd.Series, others: dict[str, pd.Series], higher: bool, opt: Options) -> tuple[str, str]:
    """The paper's way is target's mean beating every other's. 'supported' when it does and every
    P(better) has its CI above 1/2; 'not significant' when it does but not every P's CI is; 'contradicted'
    when some other beats it with that P's CI below 1/2; otherwise 'not supported'."""
    sign = 1 if higher else -1
    ps = {v: stats.prob_improvement_ci([(sign * target, sign * o)], **opt.boot) for v, o in others.items()}
    means = {v: o.mean() for v, o in others.items()}
    best = all(sign * target.mean() > sign * m for m in means.values())
    evidence = ", ".join(f"P(better than {variants.label(v)}) = {p}" for v, p in ps.items())
    if best:
        return ("supported" if all(p.low > 0.5 for p in ps.values()) else "not significant"), evidence
    beaten = [v for v, m in means.items() if sign * target.mean() < sign * m]
    return ("contradicted" if any(ps[v].high < 0.5 for v in beaten) else "not supported"), evidence


def claims(
    study, opt: Options, evaluation: pd.DataFrame | None = None, improvements: pd.DataFrame | None = None
) -> pd.DataFrame:
    """The paper's claims, each checked against our data. Returns claim, verdict, evidence."""
    cache = train_cache(study, opt)
    improvements = improvement(study, opt) if improvements is None else improvements
    out = []
    for s in SCENARIOS:
        out += _method_claims(study, cache, s, opt, evaluation, improvements)
    for s in SCENARIOS:
        out += _attribution_claims(study, cache, s, opt)
    return pd.DataFrame(out, columns=["claim", "verdict", "evidence"])


def _claim(claim: str, verdict: str, evidence: str) -> dict:
    return {"claim": claim, "verdict": verdict, "evidence": evidence}


def _method_claims(study, cache, s: str, opt: Options, evaluation, improvements) -> list[dict]:
    """The paper's claims for its method against its baselines on one scenario (Tables 2/3, Figs. 6/9)."""
    table = SCENARIOS[s].paper_table
    ref = f" (Table {table})" if table else ""
    aq = variants.method()
    name = variants.label(aq)
    have = [v for v in variants.paper_variants() if (s, v) in cache]
    if aq not in have or len(have) < 2:
        return []
    others = [v for v in have if v != aq]
    times = {v: time_per_training(study[(s, v)]) for v in have}
    fastest = min(times, key=times.get)
    out = [
        _claim(
            f"{s}: {name} has the shortest average time{ref}",
            "supported" if fastest == aq else "not supported",
            "one measurement per variant, no CI: "
            + ", ".join(f"{variants.label(v)} {t:.3g} s" for v, t in times.items()),
        )
    ]
    for metric, higher, what in (
        ("average_steps", False, "the fewest average steps"),
        ("average_return", True, "the highest average return"),
        ("average_reward_per_step", True, "the highest average reward per step"),
    ):
        verdict, ev = _verdict(
            cache[(s, aq)][metric], {v: cache[(s, v)][metric] for v in others}, higher, opt
        )
        out.append(_claim(f"{s}: {name} has {what}{ref}", verdict, ev))
    out += _improvement_claims(improvements[improvements.scenario == s], s)
    verdict, ev = _verdict(
        cache[(s, aq)]["return_std"], {v: cache[(s, v)]["return_std"] for v in others}, False, opt
    )
    out.append(
        _claim(
            f"{s}: {name} is the most stable late in training" + (" (Figs. 6/9)" if table else ""),
            verdict,
            "per-training std of the return over the last episodes; " + ev,
        )
    )
    if evaluation is not None and len(evaluation):
        ev_s = evaluation[(evaluation.scenario == s) & evaluation.variant.isin(variants.paper_variants())]
        rates = {r.variant: (r.success_rate.value, r.collision_rate.value) for r in ev_s.itertuples()}
        ok = bool(rates) and all(sr == 1.0 and cr == 0.0 for sr, cr in rates.values())
        n = count_word(len(variants.paper_variants()))
        out.append(
            _claim(
                f"{s}: all {n} algorithms reach the goal without collision after training",
                "supported" if ok else "not supported",
                "greedy evaluation, success / collision rate: "
                + ", ".join(f"{variants.label(v)} {sr:.1%} / {cr:.1%}" for v, (sr, cr) in rates.items()),
            )
        )
    return out


def _improvement_claims(improvements: pd.DataFrame, s: str) -> list[dict]:
    """Each variant's improvement over the baseline: that there is one, and that it is the paper's size."""
    base = variants.label(variants.BASELINE)
    out = []
    for _, r in improvements.iterrows():
        if np.isnan(r.ours_pct):
            continue
        ci = f"{r.ours_pct:.2f}% [{r.ci_low:.2f}, {r.ci_high:.2f}]"
        if r.ci_low > 0:
            verdict = "supported"
        elif r.ours_pct > 0:
            verdict = "not significant"
        else:
            verdict = "contradicted" if r.ci_high < 0 else "not supported"
        name = variants.label(r.variant)
        out.append(_claim(f"{s}: {name} improves reward per step over {base}", verdict, f"ours {ci}"))
        if np.isnan(r.paper_pct):  # the paper states no figure for this scenario or variant
            continue
        inside = bool(r.ci_low <= r.paper_pct <= r.ci_high)
        where = "inside" if inside else ("below" if r.paper_pct < r.ci_low else "above")
        tables_where = "inside" if r.ci_low <= r.paper_pct_from_tables <= r.ci_high else "outside"
        out.append(
            _claim(
                f"{s}: {name} improves it by about {r.paper_pct:.2f}% (the paper's figure)",
                ("supported" if r.ci_low > 0 else "inconclusive") if inside else "not supported",
                f"the paper's {r.paper_pct:.2f}% is {where} our 95% CI {ci}"
                + ("" if inside else f" (ours {'larger' if where == 'below' else 'smaller'})")
                + f"; its Tables 2/3 give {r.paper_pct_from_tables:.2f}%, {tables_where} it",
            )
        )
    return out


def _attribution_claims(study, cache, s: str, opt: Options) -> list[dict]:
    """The paper's attributions of each gain to one component, tested with the ablation variants."""
    base = variants.BASELINE
    if (s, base) not in cache:
        return []
    name = variants.label(base)
    out = []
    v, claimed, evidenced = PAPER_TIME_ATTRIBUTION
    if (s, v) in study:
        ta, td = time_per_training(study[(s, v)]), time_per_training(study[(s, base)])
        out.append(
            _claim(
                f"{s}: {claimed} shortens the average time versus {name}",
                "supported" if ta < td else "not supported",
                f"one measurement each, no CI: {evidenced} {ta:.3g} s, {name} {td:.3g} s",
            )
        )
    for v, metric, higher, what in PAPER_ATTRIBUTIONS:
        if (s, v) in cache:
            verdict, ev = _verdict(cache[(s, v)][metric], {base: cache[(s, base)][metric]}, higher, opt)
            out.append(_claim(f"{s}: {variants.label(v)} {what} versus {name}", verdict, ev))
    return out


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
    singles, aq, p = variants.names("ablation"), variants.method(), p_better_column()
    for s in SCENARIOS:
        sub = abl[abl.scenario == s].set_index("variant")
        if aq not in sub.index or not any(v in sub.index for v in singles):
            continue
        rps = sub["average_reward_per_step"]
        best = max((v for v in singles if v in sub.index), key=lambda v: rps[v].value)
        worse = [v for v in singles if v in sub.index and sub.loc[v, p].value < 0.5]
        below = ", ".join(f"{variants.label(v)} {sub.loc[v, p]}" for v in worse)
        lines.append(
            f"- {s}, ablation: the best single switch by mean reward per step is {variants.label(best)}, "
            f"{rps[best]}, against {rps[aq]} for {variants.label(aq)} with all three"
            + (
                f"; P(better than {variants.label(variants.BASELINE)}) is below 1/2 for {below}"
                if worse
                else ""
            )
            + "."
        )
    return lines
