"""Each sensitivity question's answer, computed from the loaded cells (`cells`): a test of
its explanation with a 95% CI, the verdict the CI gives, and a paragraph of one or two sentences per
scenario.

A verdict follows its interval, as in the main report: the explanation predicts the sign of one estimate;
`supported` where the CI lies on the predicted side of 0, `not supported` where it lies on the other side,
`no difference` where it contains 0 (the data can neither confirm nor rule the explanation out). Where a
question picks the best of several settings, it picks on the same data it tests, which favours the
explanation; the paragraph says so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import paired, stats
from aqrr.study.sensitivity.cells import METRICS, Sensitivity
from aqrr.study.sensitivity.questions import QUESTIONS

VERDICTS = ("supported", "no difference", "not supported", "not testable here")


@dataclass(frozen=True)
class Answer:
    question: str
    test: str
    """What the verdict rests on, in a few words."""
    verdicts: dict[str, str]
    """By scenario."""
    evidence: dict[str, str]
    """By scenario: the estimate the verdict rests on, with its CI."""
    text: str
    pairs: dict[str, paired.Paired]
    """By scenario: that estimate, with its bootstrap distribution (for the p-values)."""

    @property
    def verdict(self) -> str:
        found = set(self.verdicts.values())
        if len(found) == 1:
            return found.pop()
        return "mixed: " + "; ".join(f"{v} ({s})" for s, v in self.verdicts.items())


def verdict(pair: paired.Paired, direction: int = 1) -> str:
    if not pair.ok:
        return "not testable here"
    return {1: "supported", 0: "no difference", -1: "not supported"}[pair.side(0) * direction]


def _side_words(pair: paired.Paired, above: str, none: str, below: str) -> str:
    return {1: above, 0: none, -1: below}[pair.side(0)] if pair.ok else "not measurable"


def aligned(*series: pd.Series) -> tuple[np.ndarray, ...]:
    """The series' values on the seeds all of them have, none NaN, in seed order."""
    both = pd.concat({i: s.astype(float) for i, s in enumerate(series)}, axis=1, join="inner").dropna()
    both = both.sort_index()
    return tuple(both[i].to_numpy() for i in range(len(series)))


def diff_of_diffs(a, b, c, d, sens: Sensitivity) -> paired.Paired:
    """Mean over seeds of (a - b) - (c - d): four cells of one scenario on the same seeds, seeds resampled."""
    x = aligned(a, b, c, d)
    return paired._bootstrap(
        x,
        lambda a, b, c, d, axis=-1: (a - b - (c - d)).mean(axis=axis),
        confidence=stats.CONFIDENCE,
        **_boot(sens),
    )


def _boot(sens: Sensitivity) -> dict:
    return {"n_resamples": sens.opt.n_resamples, "seed": sens.opt.seed}


def two_groups_pct(x1, y1, x2, y2, sens: Sensitivity) -> paired.Paired:
    """100 · (mean x1 / mean y1 - mean x2 / mean y2): two scenarios' paired % leads compared, each resampled
    over its own seeds (the scenarios share no maps, so nothing pairs them)."""
    a = aligned(x1, y1)
    b = aligned(x2, y2)
    if min(a[0].size, b[0].size) < 2:
        return paired.NAN
    rng = np.random.default_rng(sens.opt.seed)
    n = sens.opt.n_resamples
    ia = rng.integers(0, a[0].size, (n, a[0].size))
    ib = rng.integers(0, b[0].size, (n, b[0].size))
    dist = 100 * (a[0][ia].mean(1) / a[1][ia].mean(1) - b[0][ib].mean(1) / b[1][ib].mean(1))
    value = 100 * (a[0].mean() / a[1].mean() - b[0].mean() / b[1].mean())
    lo, hi = np.percentile(dist, [2.5, 97.5])
    return paired.Paired(stats.Estimate(float(value), float(lo), float(hi), min(a[0].size, b[0].size)), dist)


def _best(sens: Sensitivity, q, levels, s: str, series: str | None = None, metric: str | None = None):
    """The level whose mean of the question's measure is best (highest), and its values."""
    vals = {lv: sens.values(q, lv, s, series, metric) for lv in levels}
    top = max(vals, key=lambda lv: np.nanmean(vals[lv]))
    return top, vals[top]


def _per_scenario(
    q, sens: Sensitivity, one: Callable[[str], tuple[str, paired.Paired, str]], test: str, sign=1
):
    verdicts, evidence, lines, pairs = {}, {}, [], {}
    for s in q.scenarios:
        what, pairs[s], sentence = one(s)
        verdicts[s], evidence[s] = verdict(pairs[s], sign), f"{what}: {pairs[s].fmt(4)}"
        lines.append(f"- **{s}**: {sentence}")
    return Answer(q.name, test, verdicts, evidence, "\n".join(lines), pairs)


def _m(q) -> str:
    return METRICS[q.metric]


def horizon(sens: Sensitivity) -> Answer:
    q = QUESTIONS["horizon"]
    gammas = [a.level for a in q.arms if a.series == "DDQN"]

    def one(s):
        red = sens.values(q, gammas[0], s, "redistribution only")
        ddqn0 = sens.values(q, gammas[0], s, "DDQN")
        g, best = _best(sens, q, gammas, s, "DDQN")
        d = paired.difference(best, red, **_boot(sens))
        pct = paired.ratio_pct(best, red, **_boot(sens))
        gain = np.nanmean(red) - np.nanmean(ddqn0)
        share = (np.nanmean(best) - np.nanmean(ddqn0)) / gain if gain else np.nan
        recovers = "n/a" if np.isnan(share) else f"{share:.0%}"
        words = _side_words(d, "above it", "indistinguishable from it", "below it")
        return (
            f"DDQN at {g} − redistribution only at {gammas[0]}",
            d,
            f"DDQN's best discount, {g} of the five, differs from redistribution only at {gammas[0]} by "
            f"{pct.fmt(1, '%')} in {_m(q)} ({words}; paired difference {d.fmt(4)}); it recovers {recovers} "
            f"(point estimate) of redistribution's gain over DDQN at {gammas[0]}. The best γ is picked on "
            "the same seeds, which favours the explanation.",
        )

    return _per_scenario(
        q, sens, one, "best-γ DDQN − redistribution only at γ = 0.6 (reward per step)", sign=1
    )


def consistency(sens: Sensitivity) -> Answer:
    q = QUESTIONS["consistency"]

    def one(s):
        paper = sens.values(q, "paper", s)
        cons = paired.difference(paper, sens.values(q, "consistent", s), **_boot(sens))
        mixed = paired.difference(paper, sens.values(q, "mixed β = 0.5", s), **_boot(sens))
        n, best = _best(sens, q, ["n = 3", "n = 10", "n = 30"], s)
        nstep = paired.difference(best, paper, **_boot(sens))
        words = _side_words(cons, "beats", "is indistinguishable from", "falls short of")
        return (
            "paper − consistent",
            cons,
            f"the paper's double-counting target {words} the consistent one ({cons.fmt(4)} in {_m(q)}; "
            f"against mixed β = 0.5: {mixed.fmt(4)}). The best n-step return, {n}, minus the paper's "
            f"redistribution: {nstep.fmt(4)}.",
        )

    return _per_scenario(q, sens, one, "paper target − consistent target (reward per step)")


def leave_one_out(sens: Sensitivity) -> Answer:
    q = QUESTIONS["leave_one_out"]

    def one(s):
        full = sens.values(q, "AQRR (all three)", s)
        red = sens.values(q, "redistribution only", s)
        by_r = paired.difference(full, sens.values(q, "AQRR, ranked by reward", s), **_boot(sens))
        parts = {
            lv: paired.difference(sens.values(q, lv, s), red, **_boot(sens))
            for lv in ("+ selection", "+ averaging", "AQRR (all three)")
        }
        added = "; ".join(f"{lv}: {p.fmt(4)}" for lv, p in parts.items())
        words = _side_words(by_r, "better than", "indistinguishable from", "worse than")
        return (
            "AQRR − AQRR ranked by reward",
            by_r,
            f"AQRR ranking by the stored r′ is {words} AQRR ranking by the immediate reward ({by_r.fmt(4)} "
            f"in {_m(q)}). Over redistribution only, in {_m(q)}: {added}.",
        )

    return _per_scenario(q, sens, one, "AQRR − AQRR ranked by immediate reward (reward per step)")


def averaging(sens: Sensitivity) -> Answer:
    q = QUESTIONS["averaging"]
    short = ["K = 2", "C = 25", "snapshot every C/K = 20"]

    def one(s):
        ref = sens.values(q, "K = 5, C = 100", s)
        lv, best = _best(sens, q, short, s)
        d = paired.difference(best, ref, **_boot(sens))
        vs = paired.difference(best, sens.reference(s, variants.BASELINE)[q.metric], **_boot(sens))
        words = _side_words(d, "better than", "indistinguishable from", "worse than")
        return (
            f"{lv} − K = 5, C = 100",
            d,
            f"the best shorter window, {lv}, is {words} K = 5, C = 100 ({d.fmt(4)} in {_m(q)}), and against "
            f"DDQN {vs.fmt(4)}. The best window is picked on the same seeds.",
        )

    return _per_scenario(q, sens, one, "best shorter window − K = 5, C = 100 (reward per step)")


def selection(sens: Sensitivity) -> Answer:
    q = QUESTIONS["selection"]
    levels = [a.level for a in q.arms]

    def one(s):
        lv, best = _best(sens, q, levels, s)
        d = paired.difference(best, sens.reference(s, variants.BASELINE)[q.metric], **_boot(sens))
        words = _side_words(d, "better than", "indistinguishable from", "worse than")
        return (
            f"prioritized only at {lv} − DDQN",
            d,
            f"the best setting, {lv}, is {words} DDQN ({d.fmt(4)} in {_m(q)}); picked on the same seeds.",
        )

    return _per_scenario(q, sens, one, "best h/c of prioritized only − DDQN (reward per step)")


def blocked(sens: Sensitivity) -> Answer:
    q = QUESTIONS["blocked"]
    aq, base = variants.method(), variants.BASELINE

    def one(s):
        lead_b = paired.ratio_pct(
            sens.reference(s, aq)[q.metric], sens.reference(s, base)[q.metric], **_boot(sens)
        )
        ref = [sens.reference("random", v)[q.metric] for v in (aq, base)]
        lead_r = paired.ratio_pct(*ref, **_boot(sens))
        grow = two_groups_pct(sens.reference(s, aq)[q.metric], sens.reference(s, base)[q.metric], *ref, sens)
        words = _side_words(grow, "larger than", "indistinguishable from", "smaller than")
        return (
            "AQRR's % lead over DDQN, blocked − random",
            grow,
            f"AQRR's lead over DDQN in {_m(q)} is {lead_b.fmt(1, '%')} on blocked maps against "
            f"{lead_r.fmt(1, '%')} on random maps: {words} it (difference {grow.fmt(1, ' pp')}, the two "
            "resampled independently).",
        )

    return _per_scenario(q, sens, one, "AQRR's % lead over DDQN, blocked − random (reward per step)")


def _lead_change(q, sens: Sensitivity, new: str, old: str, what: str) -> Answer:
    """How a variant's lead over DDQN changes from level ``old`` to ``new``, per seed and paired."""
    base = "DDQN"
    others = [n for n in dict.fromkeys(a.series for a in q.arms) if n != base]

    def one(s):
        parts, key = [], None
        for name in others:
            x_new, x_old = (sens.values(q, lv, s, name) for lv in (new, old))
            d_new, d_old = (sens.values(q, lv, s, base) for lv in (new, old))
            dd = diff_of_diffs(x_new, d_new, x_old, d_old, sens)
            lead = paired.difference(x_new, d_new, **_boot(sens))
            parts.append(f"{name}'s lead over DDQN at {new} is {lead.fmt(4)}, a change of {dd.fmt(4)}")
            key = dd if name == q.arms[-1].series else key
        return (
            f"change of AQRR's lead over DDQN, {new} − {old}",
            key,
            f"in {_m(q)}: " + "; ".join(parts) + ".",
        )

    return _per_scenario(q, sens, one, what, sign=-1)


def budget(sens: Sensitivity) -> Answer:
    return _lead_change(
        QUESTIONS["budget"],
        sens,
        "300 episodes",
        "100 episodes",
        "change of AQRR's lead over DDQN, 300 − 100 episodes",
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
