"""The report's opening: where our numbers and the paper's part, as Markdown bullets computed from Tables 2
and 3, the ablation, the greedy evaluation by detour and the claims' verdicts (by category, with the Holm
correction). Every sentence follows the intervals: a difference is named only where its CI excludes none.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import paired, stats
from aqrr.study.reproduction import claims
from aqrr.study.reproduction.tables import METRIC_LABELS, p_better_column, paired_column
from aqrr.study.trainings import STREAK
from aqrr.world.scenarios import paper_scenarios


def _cap(text: str) -> str:
    return text[:1].upper() + text[1:]


def _side(low: float, high: float, null: float) -> int:
    return 1 if low > null else (-1 if high < null else 0)


def _rows(tables: dict[str, pd.DataFrame], metric: str) -> pd.DataFrame:
    return pd.concat([t[t.metric == metric] for t in tables.values()])


def _against_paper(rows: pd.DataFrame, label: str) -> str | None:
    rows = rows.dropna(subset=["ours", "ci_low", "paper"])
    if not len(rows):
        return None
    below, above = int((rows.paper < rows.ci_low).sum()), int((rows.paper > rows.ci_high).sum())
    diff = 100 * (rows.ours / rows.paper - 1)
    return (
        f"- {_cap(label)}: the paper's value lies outside our 95% CI in "
        f"{below + above} of {len(rows)} columns of Tables 2 and 3 (ours higher in {below}, lower in "
        f"{above}); ours differs from the paper's by {diff.min():+.0f}% to {diff.max():+.0f}%."
    )


def _paper_measures(tables: dict[str, pd.DataFrame]) -> list[str]:
    lines = []
    for m in ("average_return", "average_steps"):
        lines.append(_against_paper(_rows(tables, m), METRIC_LABELS[m]))
    # The paper does not say which episodes its steps count; its figure is set against ours both ways.
    steps = _rows(tables, "success_steps").copy()
    literal = _rows(tables, "average_steps")
    steps["paper"] = literal["paper"].to_numpy()
    line = _against_paper(steps, METRIC_LABELS["success_steps"] + ", against the paper's average steps")
    if line:
        trainings = _rows(tables, "average_return")["n"].to_numpy()
        lacking = int((trainings - steps["n"].to_numpy()).sum())
        line = line[:-1] + f"; {lacking} of {int(trainings.sum())} trainings have no successful last episode."
    lines += [
        line,
        _against_paper(_rows(tables, "average_reward_per_step"), METRIC_LABELS["average_reward_per_step"]),
    ]
    rates = _rows(tables, "success_rate").dropna(subset=["ours"])
    if len(rates):
        lines.append(
            f"- Success rate over the same last episodes (the paper gives none): {rates.ours.min():.0%} to "
            f"{rates.ours.max():.0%} across the {len(rates)} columns; return, reward per step and the "
            "stability (return std) mix successful and failed episodes in these proportions."
        )
    return [x for x in lines if x]


def _time_line(tables: dict[str, pd.DataFrame]) -> str | None:
    parts = []
    for s, t in tables.items():
        sub = t.set_index(["metric", "variant"])
        cells = []
        for v in variants.paper_variants():
            if ("episodes_to_streak", v) not in sub.index or np.isnan(
                sub.loc[("episodes_to_streak", v), "ours"]
            ):
                continue
            r, c = sub.loc[("episodes_to_streak", v)], sub.loc[("episodes_to_streak_censored", v), "ours"]
            est = stats.Estimate(r.ours, r.ci_low, r.ci_high, int(r.n))
            cells.append(f"{variants.label(v)} {est.fmt(1)} ({c:.0f} censored)")
        if cells:
            parts.append(f"{s}: " + ", ".join(cells))
    if not parts:
        return None
    return (
        f"- Average time: not testable here ({claims.TIME_UNTESTABLE}). Its testable analogue, the "
        f"episodes until a training first reaches the goal in {STREAK} consecutive episodes (censored at "
        "the training's episode count): " + "; ".join(parts) + "."
    )


def _ablation(abl: pd.DataFrame) -> list[str]:
    """Per scenario: the best single switch, and every switch against the baseline by its paired CI, with
    P(better) and where its CI lies against 1/2."""
    lines = []
    singles, aq, p, d = variants.names("ablation"), variants.method(), p_better_column(), paired_column()
    base = variants.label(variants.BASELINE)
    for s in paper_scenarios():
        sub = abl[abl.scenario == s].set_index("variant")
        if aq not in sub.index or not any(v in sub.index for v in singles) or d not in sub:
            continue
        rps = sub["average_reward_per_step"]
        best = max((v for v in singles if v in sub.index), key=lambda v: rps[v].value)
        groups = {1: [], 0: [], -1: []}
        for v in (*singles, aq):
            if v not in sub.index or np.isnan(sub.loc[v, d].value):
                continue
            e, pb = sub.loc[v, d], sub.loc[v, p]
            where = {1: "above", 0: "containing", -1: "below"}[_side(pb.low, pb.high, 0.5)]
            groups[_side(e.low, e.high, 0.0)].append(
                f"{variants.label(v)} {paired.Paired(e).fmt()}, P(better) {pb}, {where} 1/2"
            )
        names = {1: f"higher than {base}", 0: f"not distinguishable from {base}", -1: f"lower than {base}"}
        said = "; ".join(f"{names[k]}: " + "; ".join(g) for k, g in groups.items() if g)
        lines.append(
            f"- {s}, ablation: the best single switch by mean reward per step is {variants.label(best)}, "
            f"{rps[best]}, against {rps[aq]} for {variants.label(aq)} with all three. By the paired "
            f"difference in reward per step (the verdicts' basis): {said}."
        )
    return lines


def _detour(summary: pd.DataFrame | None, diffs: pd.DataFrame | None) -> list[str]:
    if summary is None or diffs is None or not len(diffs):
        return []
    lines = []
    for r in summary.itertuples():
        sub = diffs[diffs.scenario == r.scenario]
        cells = "; ".join(
            f"{x.detour} ({x.maps} maps) {paired.Paired(x.success_rate_diff).fmt()}" for x in sub.itertuples()
        )
        lines.append(
            f"- {r.scenario}, greedy evaluation by detour (shortest path / straight line): on the "
            f"{r.maps} held-out maps the shortest path is on average {100 * (r.mean_detour - 1):.1f}% longer "
            f"than the straight line, and {r.unblocked_share:.0%} of maps are not blocked at all. "
            f"{variants.label(variants.method())} minus {variants.label(variants.BASELINE)} in success "
            f"rate, paired over seeds, by detour: {cells}."
        )
    return lines


def summary(
    tables: dict[str, pd.DataFrame],
    abl: pd.DataFrame,
    detours: pd.DataFrame | None = None,
    detour_diffs: pd.DataFrame | None = None,
) -> list[str]:
    """Where our numbers and the paper's part, as Markdown bullets (the report opens with them; the claims'
    categories follow, from `by_category`). On the paper's scenarios only: the moving ones have their own
    line (`moving.headline`)."""
    tables = {s: t for s, t in tables.items() if s in paper_scenarios()}
    lines = _paper_measures(tables)
    time_line = _time_line(tables)
    lines += [time_line] if time_line else []
    return lines + _ablation(abl) + _detour(detours, diffs=detour_diffs)


def by_category(cl: pd.DataFrame) -> list[str]:
    """One bullet per verdict category that occurs, with its count and its claims, in `claims.VERDICTS`
    order."""
    lines = []
    for v in claims.VERDICTS:
        hit = cl[cl.verdict == v]
        if len(hit):
            pairs = zip(hit["claim"], hit["label"], strict=True)
            named = [c if lb == v else f"{c} {lb.removeprefix(v).strip()}" for c, lb in pairs]
            lines.append(f"- **{v}** ({len(hit)}): " + "; ".join(named) + ".")
    return lines


def holm_note(cl: pd.DataFrame) -> str:
    """Which verdicts survive the Holm correction over every claim with a p-value."""
    tested = int(cl["p_value"].notna().sum())
    rejecting = cl[cl["survives_holm"] != "n/a"]
    lost = rejecting[rejecting["survives_holm"] == "no"]
    text = (
        f"Multiplicity: {tested} claims have a p-value; of the {len(rejecting)} verdicts that rest on a test "
        f"rejecting something, {len(rejecting) - len(lost)} survive a Holm correction over those {tested} "
        f"(family-wise {paired.ALPHA:.0%})"
    )
    if len(lost):
        text += "; these do not: " + "; ".join(f"{r.claim} ({r.label})" for r in lost.itertuples())
    return text + "."
