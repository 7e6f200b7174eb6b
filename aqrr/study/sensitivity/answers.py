"""Each sensitivity question's answer, computed from the loaded cells (`cells`): one primary test per
tested scenario, its verdict under the declared rules (`aqrr.study.verdicts`, params.yaml's `verdicts`), and
a paragraph per scenario.

The primary tests form the declared family: their p-values come from `Options.test_boot` (enough resamples
to carry Holm) and the report corrects them together. Every other interval in an answer is **exploratory**:
no correction covers it, and the text says so. A question whose measure is reward per step is tested both
ways, on the mean of per-episode ratios (the paper's) and on Σ return / Σ steps; a verdict that differs
between the two is flagged. Where a question picks the best of several settings, it picks on the same seeds
it tests, and the paragraph says so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import paired, stats, verdicts
from aqrr.study.sensitivity.cells import METRICS, Sensitivity
from aqrr.study.sensitivity.questions import (
    BLOCKED_AGAINST,
    CONSISTENCY_TARGETS,
    MATCHED_GAMMAS,
    QUESTIONS,
    primary_scenarios,
)

VERDICTS = tuple(dict.fromkeys((*verdicts.DIRECTION, *verdicts.EQUALITY)))
RPS, POOLED = "average_reward_per_step", "reward_per_step_pooled"
EXPL = f"*{verdicts.EXPLORATORY}*"


@dataclass(frozen=True)
class Answer:
    question: str
    test: str
    """What the verdict rests on, in a few words."""
    verdicts: dict[str, str]
    """By tested scenario."""
    evidence: dict[str, str]
    """By tested scenario: the estimate the verdict rests on, with its CI."""
    text: str
    pairs: dict[str, paired.Paired]
    """By tested scenario: that estimate, with its bootstrap distribution (for the p-values)."""
    p_values: dict[str, float] = field(default_factory=dict)
    """By tested scenario: the p the verdict rests on (two-sided for a direction, TOST for an equality)."""
    flips: dict[str, str] = field(default_factory=dict)
    """By tested scenario, where the verdict on Σ return / Σ steps differs: that verdict."""
    extra: str = ""
    """Markdown after the paragraphs: an exploratory table."""

    @property
    def verdict(self) -> str:
        found = set(self.verdicts.values())
        if len(found) == 1:
            return found.pop()
        return "mixed: " + "; ".join(f"{v} ({s})" for s, v in self.verdicts.items())


def aligned(*series: pd.Series) -> tuple[np.ndarray, ...]:
    """The series' values on the seeds all of them have, none NaN, in seed order."""
    both = pd.concat({i: s.astype(float) for i, s in enumerate(series)}, axis=1, join="inner").dropna()
    both = both.sort_index()
    return tuple(both[i].to_numpy() for i in range(len(series)))


def _paired(arrays, statistic, boot: dict) -> paired.Paired:
    return paired._bootstrap(arrays, statistic, confidence=stats.CONFIDENCE, **boot)


def diff_of_diffs(a, b, c, d, boot: dict) -> paired.Paired:
    """Mean over seeds of (a - b) - (c - d): four cells on the same seeds, seeds resampled."""
    return _paired(aligned(a, b, c, d), lambda a, b, c, d, axis=-1: (a - b - (c - d)).mean(axis=axis), boot)


def lead_change_pp(x1, y1, x2, y2, boot: dict) -> paired.Paired:
    """100 · (mean x1 / mean y1 - mean x2 / mean y2) in percentage points: two % leads on the same seeds
    (seed s gives both scenarios' trainings the same initial network), seeds resampled with all four."""

    def stat(a, b, c, d, axis=-1):
        m = lambda v: np.mean(v, axis=axis)  # noqa: E731
        return 100 * (m(a) / m(b) - m(c) / m(d))

    return _paired(aligned(x1, y1, x2, y2), stat, boot)


def share(best, ddqn0, red0, boot: dict) -> paired.Paired:
    """(mean best - mean ddqn0) / (mean red0 - mean ddqn0) in %: the share of redistribution's gain over
    DDQN that DDQN's best γ recovers, seeds resampled with all three."""

    def stat(b, d, r, axis=-1):
        m = lambda v: np.mean(v, axis=axis)  # noqa: E731
        return 100 * (m(b) - m(d)) / (m(r) - m(d))

    return _paired(aligned(best, ddqn0, red0), stat, boot)


def _best(sens: Sensitivity, q, levels, s: str, series: str | None = None, metric: str | None = None):
    """The level whose mean of the measure is best (highest), and its values."""
    vals = {lv: sens.values(q, lv, s, series, metric) for lv in levels}
    top = max(vals, key=lambda lv: np.nanmean(vals[lv]))
    return top, vals[top]


def judge(q, pair: paired.Paired, sign: int, metric: str, sens: Sensitivity) -> tuple[str, float]:
    """(verdict, p) of a primary test under the declared rules."""
    rules = sens.opt.rules
    margin = rules.margin(q.margin or metric)
    if q.claim == "equality":
        v = verdicts.equality(pair, margin, rules.alpha)
    else:
        v = verdicts.direction(pair, sign, margin, rules.alpha)
    return v, verdicts.p_value(pair, v, margin, q.claim)


OneTest = Callable[[str, str], tuple[str, paired.Paired, str]]
"""(scenario, measure) -> (what is tested, its estimate, the paragraph)."""


def _per_scenario(q, sens: Sensitivity, one: OneTest, test: str, sign: int = 1, extra: str = "") -> Answer:
    verdict_of, evidence, lines, pairs, ps, flips = {}, {}, [], {}, {}, {}
    for s in primary_scenarios(q):
        what, pairs[s], sentence = one(s, q.metric)
        verdict_of[s], ps[s] = judge(q, pairs[s], sign, q.metric, sens)
        evidence[s] = f"{what}: {_fmt(q, pairs[s])}"
        line = f"- **{s}**: {sentence} Verdict: **{verdict_of[s]}** (p = {verdicts.fmt_p(ps[s])})."
        if q.metric == RPS:
            _, alt, _ = one(s, POOLED)
            v2, p2 = judge(q, alt, sign, POOLED, sens)
            line += f" On Σ return / Σ steps: {_fmt(q, alt)}, {v2} (p = {verdicts.fmt_p(p2)})"
            if v2 != verdict_of[s]:
                flips[s] = v2
                line += ": **the verdict flips between the two definitions**"
            line += "."
        lines.append(line)
    return Answer(q.name, test, verdict_of, evidence, "\n".join(lines), pairs, ps, flips, extra)


def _fmt(q, pair: paired.Paired) -> str:
    return pair.fmt(1, " pp") if q.margin == "pp" else pair.fmt(4)


def _m(q, metric: str | None = None) -> str:
    return METRICS[metric or q.metric]


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def horizon(sens: Sensitivity) -> Answer:
    q = QUESTIONS["horizon"]
    gammas = [a.level for a in q.arms if a.series == "DDQN"]
    tb, eb = sens.opt.test_boot, sens.opt.boot

    def one(s, m):
        red0 = sens.values(q, gammas[0], s, "redistribution only", m)
        ddqn0 = sens.values(q, gammas[0], s, "DDQN", m)
        g, best = _best(sens, q, gammas, s, "DDQN", m)
        gr, best_r = _best(sens, q, gammas, s, "redistribution only", m)
        d = paired.difference(best, red0, **tb)
        rec = share(best, ddqn0, red0, eb)
        tuned = paired.difference(best, best_r, **eb)
        return (
            f"DDQN at its best γ − redistribution only at {gammas[0]}",
            d,
            f"DDQN at its best discount ({g} of the five) minus redistribution only at {gammas[0]}: "
            f"{d.fmt(4)} in {_m(q, m)}, against an equivalence margin of ±{sens.opt.rules.margin(m):g} "
            f"(TOST). It recovers {rec.fmt(0, '%')} of redistribution's gain over DDQN at {gammas[0]} "
            f"({EXPL}). Both sides tuned, each at its own best γ (DDQN {g}, redistribution {gr}), DDQN minus "
            f"redistribution: {tuned.fmt(4)} ({EXPL}). Every best γ is picked on the same seeds it is "
            "judged on, which favours the explanation.",
        )

    lines = [
        "Redistribution only − DDQN at equal γ (the interaction: what redistribution adds at each discount), "
        f"and with both sides tuned, each at its own best γ (picked on the same seeds), paired, {EXPL}:",
        "",
        _row(["scenario", *gammas, "both tuned"]),
        "|---|" + "---|" * (len(gammas) + 1),
    ]
    for s in q.scenarios:
        diffs = [
            paired.difference(
                sens.values(q, g, s, "redistribution only"), sens.values(q, g, s, "DDQN"), **eb
            ).fmt(4)
            for g in gammas
        ]
        gd, best_d = _best(sens, q, gammas, s, "DDQN")
        gr, best_r = _best(sens, q, gammas, s, "redistribution only")
        tuned = paired.difference(best_r, best_d, **eb).fmt(4)
        lines.append(_row([s, *diffs, f"{tuned} (redistribution at {gr}, DDQN at {gd})"]))
    return _per_scenario(
        q,
        sens,
        one,
        "TOST: DDQN at its best γ − redistribution only at γ = 0.6 (reward per step)",
        extra="\n".join(lines),
    )


def consistency(sens: Sensitivity) -> Answer:
    q = QUESTIONS["consistency"]
    levels = [f"γ = {g}" for g in MATCHED_GAMMAS]
    names = [label for label, _, _ in CONSISTENCY_TARGETS]
    paper, cons = names[0], names[1]
    tb, eb = sens.opt.test_boot, sens.opt.boot

    def one(s, m):
        gp, best_p = _best(sens, q, levels, s, paper, m)
        gc, best_c = _best(sens, q, levels, s, cons, m)
        d = paired.difference(best_p, best_c, **tb)
        others = []
        for n in names[2:]:
            gn, best_n = _best(sens, q, levels, s, n, m)
            others.append(f"{n} at its best {gn}: {paired.difference(best_p, best_n, **eb).fmt(4)}")
        return (
            "paper target − consistent target, each at its best γ",
            d,
            f"each target at its own best discount of {', '.join(levels)} (the paper's {gp}, the consistent "
            f"{gc}), the paper's minus the consistent: {d.fmt(4)} in {_m(q, m)}; the paper's minus "
            + "; ".join(others)
            + f" ({EXPL}). The best γ are picked on the same seeds. At equal γ the paper's target "
            "weights rewards like a longer horizon, so the equal-γ differences below mix target and horizon.",
        )

    lines = [
        f"The paper's target minus each other target at equal γ, paired, {EXPL}:",
        "",
        _row(["scenario", "γ", *names[1:]]),
        "|---|---|" + "---|" * (len(names) - 1),
    ]
    for s in q.scenarios:
        for lv in levels:
            p = sens.values(q, lv, s, paper)
            diffs = [paired.difference(p, sens.values(q, lv, s, n), **eb).fmt(4) for n in names[1:]]
            lines.append(_row([s, lv, *diffs]))
    return _per_scenario(
        q,
        sens,
        one,
        "paper − consistent target, each at its best γ (reward per step)",
        extra="\n".join(lines),
    )


def leave_one_out(sens: Sensitivity) -> Answer:
    q = QUESTIONS["leave_one_out"]
    tb, eb = sens.opt.test_boot, sens.opt.boot

    def one(s, m):
        full = sens.values(q, "AQRR (all three)", s, metric=m)
        red = sens.values(q, "redistribution only", s, metric=m)
        by_r = paired.difference(full, sens.values(q, "AQRR, ranked by reward", s, metric=m), **tb)
        parts = {
            lv: paired.difference(sens.values(q, lv, s, metric=m), red, **eb)
            for lv in ("+ selection", "+ averaging", "AQRR (all three)")
        }
        added = "; ".join(f"{lv}: {p.fmt(4)}" for lv, p in parts.items())
        return (
            "AQRR − AQRR ranked by reward",
            by_r,
            f"AQRR ranking by the stored r′ minus AQRR ranking by the immediate reward: {by_r.fmt(4)} in "
            f"{_m(q, m)}. Over redistribution only ({EXPL}): {added}.",
        )

    return _per_scenario(q, sens, one, "AQRR − AQRR ranked by immediate reward (reward per step)")


def averaging(sens: Sensitivity) -> Answer:
    q = QUESTIONS["averaging"]
    short = ["K = 2", "C = 25", "snapshot every C/K = 20"]
    tb, eb = sens.opt.test_boot, sens.opt.boot

    def one(s, m):
        lv, best = _best(sens, q, short, s, "averaging", m)
        ddqn_c25 = sens.values(q, "C = 25", s, "DDQN", m)
        ddqn = sens.reference(s, variants.BASELINE)[m]
        same_c = ddqn_c25 if lv == "C = 25" else ddqn
        d = paired.difference(best, same_c, **tb)
        vs_k5 = paired.difference(best, sens.values(q, "K = 5, C = 100", s, "averaging", m), **eb)
        sync = paired.difference(ddqn_c25, ddqn, **eb)
        avg25 = paired.difference(sens.values(q, "C = 25", s, "averaging", m), ddqn_c25, **eb)
        return (
            f"avg only at {lv} − DDQN at the same C",
            d,
            f"the best shorter window, {lv}, minus DDQN at the same target sync: {d.fmt(4)} in {_m(q, m)} "
            f"(picked on the same seeds). {EXPL}: against K = 5, C = 100 {vs_k5.fmt(4)}; syncing alone, DDQN "
            f"at C = 25 minus DDQN at C = 100, {sync.fmt(4)}; averaging at C = 25 minus DDQN at C = 25 "
            f"{avg25.fmt(4)}.",
        )

    return _per_scenario(q, sens, one, "best shorter window − DDQN at the same C (reward per step)")


def selection(sens: Sensitivity) -> Answer:
    q = QUESTIONS["selection"]
    levels = [a.level for a in q.arms]

    def one(s, m):
        lv, best = _best(sens, q, levels, s, metric=m)
        d = paired.difference(best, sens.reference(s, variants.BASELINE)[m], **sens.opt.test_boot)
        return (
            f"prioritized only at {lv} − DDQN",
            d,
            f"the best setting, {lv}, minus DDQN: {d.fmt(4)} in {_m(q, m)}; picked on the same seeds.",
        )

    return _per_scenario(q, sens, one, "best h/c of prioritized only − DDQN (reward per step)")


def detours(sens: Sensitivity) -> str:
    """The held-out maps' detour (shortest path / straight line) per scenario of the blocked question."""
    q = QUESTIONS["blocked"]
    lines = [
        "The held-out evaluation maps' detour (shortest path over the straight line; 1 = the line is free):",
        "",
        _row(["scenario", "maps", "free line (detour = 1)", "median", "90th percentile", "detour ≥ 1.03"]),
        "|---|---|---|---|---|---|",
    ]
    for s in q.scenarios:
        d = sens.detours.get(s)
        if d is None or not len(d):
            continue
        lines.append(
            _row(
                [
                    s,
                    str(len(d)),
                    f"{np.mean(np.abs(d - 1) < 1e-9):.0%}",
                    f"{np.median(d):.3f}",
                    f"{np.percentile(d, 90):.3f}",
                    f"{np.mean(d >= 1.03):.0%}",
                ]
            )
        )
    return "\n".join(lines)


def blocked(sens: Sensitivity) -> Answer:
    q = QUESTIONS["blocked"]
    aq, base = BLOCKED_AGAINST[1], BLOCKED_AGAINST[0]
    eb = sens.opt.boot

    def cellv(s, v, m):
        series = "blocked maps" if s == "blocked" else "random maps"
        return sens.values(q, variants.label(v), s, series, m)

    def one(s, m):
        b = [cellv("blocked", v, m) for v in (aq, base)]
        r = [cellv("random", v, m) for v in (aq, base)]
        grow = lead_change_pp(*b, *r, sens.opt.test_boot)
        lead_b, lead_r = paired.ratio_pct(*b, **eb), paired.ratio_pct(*r, **eb)
        return (
            "AQRR's % lead over DDQN, blocked − random",
            grow,
            f"AQRR's lead over DDQN in {_m(q, m)} is {lead_b.fmt(1, '%')} on blocked maps and "
            f"{lead_r.fmt(1, '%')} on random maps ({EXPL}), both over the same seeds 0..{grow.est.n - 1}; "
            f"the change of the lead, blocked minus random, paired by seed: {grow.fmt(1, ' pp')}, against "
            f"a margin of ±{sens.opt.rules.margin('pp'):g} pp.",
        )

    return _per_scenario(
        q,
        sens,
        one,
        "AQRR's % lead over DDQN, blocked − random, in pp (reward per step)",
        extra=detours(sens),
    )


def _lead_change(q, sens: Sensitivity, new: str, old: str, what: str) -> Answer:
    """How a variant's lead over DDQN changes from level ``old`` to ``new``, per seed and paired."""
    base = "DDQN"
    others = [n for n in dict.fromkeys(a.series for a in q.arms) if n != base]

    def one(s, m):
        parts, key = [], None
        for name in others:
            x_new, x_old = (sens.values(q, lv, s, name, m) for lv in (new, old))
            d_new, d_old = (sens.values(q, lv, s, base, m) for lv in (new, old))
            is_key = name == q.arms[-1].series
            boot = sens.opt.test_boot if is_key else sens.opt.boot
            dd = diff_of_diffs(x_new, d_new, x_old, d_old, boot)
            lead = paired.difference(x_new, d_new, **sens.opt.boot)
            tag = "" if is_key else f" ({EXPL})"
            parts.append(f"{name}'s lead over DDQN at {new} is {lead.fmt(4)}, a change of {dd.fmt(4)}{tag}")
            key = dd if is_key else key
        return (
            f"change of AQRR's lead over DDQN, {new} − {old}",
            key,
            f"in {_m(q, m)}: " + "; ".join(parts) + ".",
        )

    return _per_scenario(q, sens, one, what, sign=-1)


def budget(sens: Sensitivity) -> Answer:
    return _lead_change(
        QUESTIONS["budget"],
        sens,
        "300 episodes",
        "100 episodes",
        "change of AQRR's lead over DDQN, 300 − 100 episodes (reward per step)",
    )


def shaping(sens: Sensitivity) -> Answer:
    return _lead_change(
        QUESTIONS["shaping"],
        sens,
        "progress_scale = 1",
        "progress_scale = 10",
        "change of AQRR's lead over DDQN in success rate, progress_scale 1 − 10",
    )


ANSWERS: dict[str, Callable[[Sensitivity], Answer]] = {
    "horizon": horizon,
    "consistency": consistency,
    "leave_one_out": leave_one_out,
    "averaging": averaging,
    "selection": selection,
    "blocked": blocked,
    "budget": budget,
    "shaping": shaping,
}
"""One answer per question of `questions.QUESTIONS` (a test holds the keys equal)."""
