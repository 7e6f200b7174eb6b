"""The paper's claims, each checked against a study's numbers and given a verdict, with the p-value the
verdict rests on and whether it survives a Holm correction over all claims. Computed from the per-training
measures of `aqrr.study.trainings` and the tables of `tables`, never typed. The report's opening
summary of where ours and the paper's part is in `summary`.

Every 'variant vs variant' verdict rests on paired comparisons over seeds (`aqrr.study.paired`); the
unpaired P(better) is kept beside it as a second column.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import paired, stats, verdicts
from aqrr.study.options import Options
from aqrr.study.reproduction.tables import count_word, improvement, time_per_training, train_cache
from aqrr.study.trainings import STREAK
from aqrr.world.scenarios import SCENARIOS, paper_scenarios

VERDICTS = {
    "supported": "every paired 95% CI lies on the paper's side of no effect (for a claimed size, it also "
    "contains the paper's figure); for 'all reach the goal', every greedy success rate is 100% and every "
    "collision rate 0%",
    "direction reproduced, size not reproduced": "a claimed size: our paired 95% CI lies on the paper's side "
    "of no effect but excludes the paper's figure (the evidence gives both sizes)",
    "partly supported": "a claim against several variants: some paired 95% CIs lie on the paper's side of "
    "no effect, the others contain it, none lies on the other side",
    "equivalent": "every paired 95% CI contains no effect and a TOST at the declared margin (params.yaml's "
    "`verdicts`) places every difference within it: no effect, shown",
    "inconclusive": "every paired 95% CI contains no effect but the TOST cannot place them all within the "
    "margin (for a claimed size: the CI contains both no effect and the paper's figure): neither shown",
    "not supported": "a claimed size: our paired 95% CI contains no effect and excludes the paper's figure; "
    "or some greedy success rate is below 100% or collision rate above 0%",
    "contradicted": "some paired 95% CI lies on the other side of no effect",
    "not testable here": "the measurement cannot be made in this setup: the paper's per-training times (a "
    "variant's seeds train as one batch, so there is one wall-clock figure per variant and no time per "
    "training), or a comparison with fewer than two seeds where both variants have a value",
}
REJECTING = (
    "supported",
    "direction reproduced, size not reproduced",
    "not supported",
    "contradicted",
    "equivalent",
)
"""The verdicts that rest on a test rejecting something; the others reject nothing, so a multiplicity
correction cannot change them."""
TIME_UNTESTABLE = (
    "a variant's seeds train together as one batch, so a training has no wall time of its own; the one "
    "batched wall-clock figure per variant cannot test the paper's per-training times"
)
"""Why the time claims are not testable here, in one line."""
COLUMNS = ["claim", "verdict", "label", "evidence", "unpaired", "p_value", "holm_p", "survives_holm"]
"""`verdict` is the category (a key of VERDICTS); `label` is what the report prints: the category and, where
the verdict rests on one definition of a measure and the other definition gives another, both."""
RPS, RPS_POOLED = "average_reward_per_step", "reward_per_step_pooled"

# The paper's attributions of a gain to one of AQRR's components, each tested with the ablation variant
# that has that component alone: (variant, per-training metric, higher is better, what the paper says).
# Steps are judged on the episodes that reached the goal (`aqrr.study.trainings`); the literal figure is
# given beside them.
PAPER_ATTRIBUTIONS = (
    ("prio_only", "success_steps", False, "reduces the average steps"),
    ("redist_only", "success_return_std", False, "makes late training more stable"),
)
PAPER_TIME_ATTRIBUTION = ("avg_only", "the averaged target (avg only)", "avg only")
"""The variant the paper credits with the shorter time, how the claim names it, and how its evidence does."""


def _row(
    claim: str, verdict: str, evidence: str, unpaired: str = "", p: float = float("nan"), label: str = ""
) -> dict:
    return {
        "claim": claim,
        "verdict": verdict,
        "label": label or verdict,
        "evidence": evidence,
        "unpaired": unpaired,
        "p_value": p,
    }


def compare(target: pd.Series, others: dict[str, pd.Series], higher: bool, opt: Options, metric: str) -> dict:
    """Verdict, p-value and evidence of 'target beats every one of others' from paired differences over
    seeds (target minus other; `higher` says which way is the paper's), at ``metric``'s declared margin.

    The p-value is the one the verdict rests on: for 'supported' (and for 'inconclusive', which rejects
    nothing) the largest of the comparisons' p, since every one must hold (an intersection-union test); for
    'equivalent' the largest of their TOST p; for 'contradicted' the smallest among the comparisons whose CI
    lies the other way, since one suffices.
    """
    sign = 1 if higher else -1
    margin = opt.rules.margin(metric)
    tests = {v: paired.difference(target, o, **opt.test_boot) for v, o in others.items()}
    sides = {v: sign * t.side(0.0) for v, t in tests.items()}
    ps = {v: t.p(0.0) for v, t in tests.items()}
    evidence = ", ".join(f"{variants.label(v)} {t.fmt()}" for v, t in tests.items())
    unpaired = ", ".join(
        f"P(better than {variants.label(v)}) = "
        + str(stats.prob_improvement_ci([(sign * target, sign * o)], **opt.boot))
        for v, o in others.items()
    )
    if not all(t.ok for t in tests.values()):
        verdict, p = "not testable here", float("nan")
    elif any(x < 0 for x in sides.values()):
        verdict, p = "contradicted", min(ps[v] for v, x in sides.items() if x < 0)
    elif all(x > 0 for x in sides.values()):
        verdict, p = "supported", max(ps.values())
    elif any(x > 0 for x in sides.values()):
        verdict, p = "partly supported", max(ps.values())
    else:
        tost = max(t.tost_p(margin) for t in tests.values())
        verdict, p = ("equivalent", tost) if tost < opt.rules.alpha else ("inconclusive", max(ps.values()))
    return {"verdict": verdict, "p_value": p, "evidence": evidence, "unpaired": unpaired}


def _compare_row(
    claim: str, target, others, higher: bool, opt: Options, name: str, metric: str, note: str = ""
) -> dict:
    c = compare(target, others, higher, opt, metric)
    evidence = f"{note}paired difference, {name} minus: {c['evidence']}"
    return _row(claim, c["verdict"], evidence, c["unpaired"], c["p_value"])


def _both_ways(row: dict, other: dict, what: str, other_what: str, evidence: bool = True) -> dict:
    """``row``'s verdict rests on one definition of its measure; where ``other``'s (the other definition)
    differs, the label says so (the verdict holds {what} only), and the evidence carries both."""
    if other["verdict"] != row["verdict"]:
        row["label"] = f"{row['verdict']} ({what} only; {other_what}: {other['verdict']})"
    if evidence:
        row["evidence"] += f"; {other_what}: {other['evidence'].split('minus: ', 1)[-1]}"
    return row


def claims(
    study, opt: Options, evaluation: pd.DataFrame | None = None, improvements: pd.DataFrame | None = None
) -> pd.DataFrame:
    """The paper's claims, each checked against our data: claim, verdict, evidence (paired), unpaired (the
    unpaired P(better) or CI), the p-value the verdict rests on, its Holm-adjusted p over every claim with
    a p-value, and whether a verdict that rejects something survives that correction at `paired.ALPHA`."""
    cache = train_cache(study, opt)
    improvements = improvement(study, opt) if improvements is None else improvements
    out = []
    for s in paper_scenarios():
        out += _method_claims(study, cache, s, opt, evaluation, improvements)
    for s in paper_scenarios():
        out += _attribution_claims(study, cache, s, opt)
    df = pd.DataFrame(out, columns=COLUMNS[:6])
    opt.rules.check_family(int(df["p_value"].notna().sum()))
    df["holm_p"] = paired.holm(df["p_value"].to_numpy())
    rejects = df["verdict"].isin(REJECTING) & df["holm_p"].notna()
    survives = np.where(df["holm_p"] < paired.ALPHA, "yes", "no")
    df["survives_holm"] = np.where(rejects, survives, "n/a")
    return df[COLUMNS]


def claims_markdown(cl: pd.DataFrame) -> str:
    """The claims as the report prints them: the label as the verdict, p-values to two significant digits
    (below 0.001) or four decimals."""
    show = cl.drop(columns="verdict").rename(columns={"label": "verdict"})
    for c in ("p_value", "holm_p"):
        show[c] = show[c].map(verdicts.fmt_p)
    return show.to_markdown(index=False)


def _times(study, s: str, vs) -> str:
    return ", ".join(f"{variants.label(v)} {time_per_training(study[(s, v)]):.3g} s" for v in vs)


def _censored(cache, s: str, vs) -> str:
    counts = ", ".join(f"{variants.label(v)} {int(cache[(s, v)]['streak_censored'].sum())}" for v in vs)
    return f"trainings censored (never {STREAK} in a row): {counts}; "


def _literal_steps(cache, s: str, target: str, others, opt: Options) -> str:
    """The literal steps (all last episodes) beside a success-steps verdict: paired and the success rates."""
    pt = cache[(s, target)]
    steps = "average_steps"
    lit = ", ".join(
        f"{variants.label(v)} {paired.difference(pt[steps], cache[(s, v)][steps], **opt.boot).fmt()}"
        for v in others
    )
    rates = ", ".join(f"{variants.label(v)} {cache[(s, v)]['success'].mean():.1%}" for v in (*others, target))
    n = ", ".join(
        f"{variants.label(v)} {cache[(s, v)]['success_steps'].notna().sum()}" for v in (*others, target)
    )
    return (
        f"; Formula 14 literal (all last episodes), paired, {variants.label(target)} minus: {lit}; success "
        f"rate over those episodes: {rates}; trainings with a success-steps value: {n}"
    )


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

    def vs(metric):
        return cache[(s, aq)][metric], {v: cache[(s, v)][metric] for v in others}

    out = [
        _row(
            f"{s}: {name} has the shortest average time{ref}",
            "not testable here",
            f"{TIME_UNTESTABLE}; measured, not comparable: {_times(study, s, have)}",
        ),
        _compare_row(
            f"{s}: {name} first reaches the goal in {STREAK} consecutive episodes soonest (testable analogue "
            "of the shortest average time)",
            *vs("episodes_to_streak"),
            False,
            opt,
            name,
            "episodes_to_streak",
            _censored(cache, s, have),
        ),
    ]
    claim = f"{s}: {name} has the fewest average steps{ref}"
    steps = _compare_row(
        claim,
        *vs("success_steps"),
        False,
        opt,
        name,
        "success_steps",
        "steps of the last episodes that reached the goal; ",
    )
    literal = _compare_row(claim, *vs("average_steps"), False, opt, name, "average_steps")
    steps = _both_ways(
        steps, literal, "on the steps of successful episodes", "Formula 14 literal", evidence=False
    )
    steps["evidence"] += _literal_steps(cache, s, aq, others, opt)
    out.append(steps)
    out.append(
        _compare_row(
            f"{s}: {name} has the highest average return{ref}",
            *vs("average_return"),
            True,
            opt,
            name,
            "average_return",
        )
    )
    claim = f"{s}: {name} has the highest average reward per step{ref}"
    row = _compare_row(claim, *vs(RPS), True, opt, name, RPS)
    pooled = _compare_row(claim, *vs(RPS_POOLED), True, opt, name, RPS_POOLED)
    out.append(_both_ways(row, pooled, "as the mean of per-episode ratios", "as Σ return / Σ steps"))
    out += _improvement_claims(cache, improvements[improvements.scenario == s], s, opt)
    stable = _compare_row(
        f"{s}: {name} is the most stable late in training" + (" (Figs. 6/9)" if table else ""),
        *vs("success_return_std"),
        False,
        opt,
        name,
        "success_return_std",
        "per-training std of the returns of the last episodes that reached the goal (a training with fewer "
        "than two drops out); ",
    )
    mixed = compare(*vs("return_std"), False, opt, "return_std")
    stable["evidence"] += (
        f"; exploratory, the std of all last episodes' returns (successes and failures mixed, which falls as "
        f"the success rate rises): {mixed['evidence']}"
    )
    out.append(stable)
    if evaluation is not None and len(evaluation):
        out.append(_greedy_claim(evaluation, s))
    return out


def _greedy_claim(evaluation: pd.DataFrame, s: str) -> dict:
    ev_s = evaluation[(evaluation.scenario == s) & evaluation.variant.isin(variants.paper_variants())]
    rates = {r.variant: (r.success_rate.value, r.collision_rate.value) for r in ev_s.itertuples()}
    ok = bool(rates) and all(sr == 1.0 and cr == 0.0 for sr, cr in rates.values())
    n = count_word(len(variants.paper_variants()))
    return _row(
        f"{s}: all {n} algorithms reach the goal without collision after training",
        "supported" if ok else "not supported",
        "greedy evaluation, success / collision rate: "
        + ", ".join(f"{variants.label(v)} {sr:.1%} / {cr:.1%}" for v, (sr, cr) in rates.items()),
    )


def _improvement_claims(cache, improvements: pd.DataFrame, s: str, opt: Options) -> list[dict]:
    """Each variant's improvement over the baseline: that there is one, and that it is the paper's size;
    both judged on the paired ratio of means over seeds."""
    base = variants.BASELINE
    out = []
    rules = opt.rules
    for _, r in improvements.iterrows():
        if np.isnan(r.ours_pct) or (s, r.variant) not in cache or (s, base) not in cache:
            continue
        pair = paired.ratio_pct(cache[(s, r.variant)][RPS], cache[(s, base)][RPS], **opt.test_boot)
        pooled = paired.ratio_pct(
            cache[(s, r.variant)][RPS_POOLED], cache[(s, base)][RPS_POOLED], **opt.test_boot
        )
        unpaired = f"unpaired {r.ours_pct:.2f}% [{r.ci_low:.2f}, {r.ci_high:.2f}]"
        name = variants.label(r.variant)
        verdict = verdicts.direction(pair, 1, rules.margin("pct"), rules.alpha)
        other = verdicts.direction(pooled, 1, rules.margin("pct"), rules.alpha)
        p = verdicts.p_value(pair, verdict, rules.margin("pct"))
        label = (
            verdict
            if other == verdict
            else f"{verdict} (as the mean of per-episode ratios only; as Σ return / Σ steps: {other})"
        )
        out.append(
            _row(
                f"{s}: {name} improves reward per step over {variants.label(base)}",
                verdict,
                f"paired {pair.fmt(2, '%')}; as Σ return / Σ steps {pooled.fmt(2, '%')}",
                unpaired,
                p,
                label,
            )
        )
        if not np.isnan(r.paper_pct):  # the paper states a figure for this scenario and variant
            out.append(_size_claim(s, name, r, pair, unpaired))
    return out


def size_verdict(pair: paired.Paired, figure: float) -> tuple[str, float]:
    """Verdict and p-value of 'the improvement is about `figure`' (a positive %) from its paired CI: the p
    is that of no effect, and where the verdict also rests on excluding the figure, the larger of the two."""
    p0, pf = pair.p(0.0), pair.p(figure)
    if not pair.ok:
        return "not testable here", float("nan")
    side0 = pair.side(0.0)
    if side0 < 0:
        return "contradicted", p0
    if pair.est.contains(figure):
        return ("supported" if side0 > 0 else "inconclusive"), p0
    if side0 > 0:
        return "direction reproduced, size not reproduced", max(p0, pf)
    return "not supported", pf


def _size_claim(s: str, name: str, r, pair: paired.Paired, unpaired: str) -> dict:
    verdict, p = size_verdict(pair, r.paper_pct)
    e = pair.est
    where = "inside" if e.contains(r.paper_pct) else ("below" if r.paper_pct < e.low else "above")
    tables_where = "inside" if e.contains(r.paper_pct_from_tables) else "outside"
    unpaired_where = "inside" if r.ci_low <= r.paper_pct <= r.ci_high else "outside"
    label = verdict
    if verdict == "direction reproduced, size not reproduced":
        label += f" (paper {r.paper_pct:.2f}%, ours {pair.fmt(1, '%')})"
    return _row(
        f"{s}: {name} improves it by about {r.paper_pct:.2f}% (the paper's figure)",
        verdict,
        f"the paper's {r.paper_pct:.2f}% is {where} our paired 95% CI {pair.fmt(2, '%')}"
        + ("" if where == "inside" else f" (ours {'larger' if where == 'below' else 'smaller'})")
        + f"; its Tables 2/3 give {r.paper_pct_from_tables:.2f}%, {tables_where} it",
        f"{unpaired}, the paper's figure {unpaired_where} it",
        p,
        label,
    )


def _attribution_claims(study, cache, s: str, opt: Options) -> list[dict]:
    """The paper's attributions of each gain to one component, tested with the ablation variants."""
    base = variants.BASELINE
    if (s, base) not in cache:
        return []
    name = variants.label(base)
    out = []
    v, claimed, evidenced = PAPER_TIME_ATTRIBUTION
    if (s, v) in study:
        out.append(
            _row(
                f"{s}: {claimed} shortens the average time versus {name}",
                "not testable here",
                f"{TIME_UNTESTABLE}; measured, not comparable: {_times(study, s, (v, base))}",
            )
        )
        out.append(
            _compare_row(
                f"{s}: {claimed} reaches the goal in {STREAK} consecutive episodes sooner than {name} "
                "(testable analogue of the shorter time)",
                cache[(s, v)]["episodes_to_streak"],
                {base: cache[(s, base)]["episodes_to_streak"]},
                False,
                opt,
                evidenced,
                "episodes_to_streak",
                _censored(cache, s, (v, base)),
            )
        )
    for v, metric, higher, what in PAPER_ATTRIBUTIONS:
        if (s, v) not in cache:
            continue
        row = _compare_row(
            f"{s}: {variants.label(v)} {what} versus {name}",
            cache[(s, v)][metric],
            {base: cache[(s, base)][metric]},
            higher,
            opt,
            variants.label(v),
            metric,
            {
                "success_steps": "steps of the last episodes that reached the goal; ",
                "success_return_std": "per-training std of the returns of the last episodes that reached "
                "the goal (a training with fewer than two drops out); ",
            }.get(metric, ""),
        )
        if metric == "success_steps":
            row["evidence"] += _literal_steps(cache, s, v, (base,), opt)
        out.append(row)
    return out
