"""The tuning study's results: its sweeps' cells loaded (`load`), and the comparisons its report shows
(`comparisons`, `optimism`, `stability`), each a paired difference by test seed with its CI, p-value and
verdict.

Verdicts follow `aqrr.study.verdicts`, in the words of a comparison: **better** (the paired 95% CI lies on
the better side of 0), **worse**, **equivalent** (the TOST at the measure's declared margin) and
**inconclusive**.
The declared family (params.yaml `tuning.family`: its measures, on every scenario, for each tuned method
against tuned DDQN, tuned AQRR-DDQN against tuned redistribution only, and the budget arm) is tested with
the verdict rules' resamples and carries a Holm correction; every other interval is exploratory.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import paired, stats, verdicts
from aqrr.study.options import Options
from aqrr.study.trainings import load_cell
from aqrr.study.tuning.protocol import MEASURES, REDISTRIBUTION, Protocol, cell_name, picks

TUNING, JUDGING = "tuning", "judging"
"""The two sweeps' folders under the study's runs directory."""
WORDS = {"supported": "better", "contradicted": "worse"}
"""A direction verdict in the words of 'A is better than B'."""
LABELS = {
    "average_return": "return",
    "average_reward_per_step": "reward per step",
    "reward_per_step_pooled": "reward per step (Σ return / Σ steps)",
    "success": "success rate",
    "success_steps": "steps (episodes that reached the goal)",
    "greedy_success": "greedy success rate",
    "greedy_optimality": "greedy path / shortest path",
}


@dataclass
class Tuning:
    """The loaded cells: per-training frames (one row per seed) of the tuning sweep by (scenario, method,
    setting) and of the judging sweep by (scenario, method, setting, budget multiple); each cell's timing by
    (sweep, cell name)."""

    p: Protocol
    opt: Options
    chosen: dict[str, dict[str, tuple[float, float]]]
    grid: dict[tuple, pd.DataFrame] = field(default_factory=dict)
    test: dict[tuple, pd.DataFrame] = field(default_factory=dict)
    times: dict[tuple[str, str], dict] = field(default_factory=dict)
    eval_maps: int = 0

    def tuned(self, s: str, m: str, budget: int = 1) -> pd.DataFrame:
        return self.test[(s, m, self.chosen[s][m], budget)]

    def at_protocol(self, s: str, m: str) -> pd.DataFrame:
        return self.test[(s, m, self.p.protocol, 1)]


def load(runs: str | Path, p: Protocol, chosen: Mapping, opt: Options) -> Tuning:
    """Every cell of both sweeps under ``runs`` (runs/tuning/{tuning,judging}/<cell>/)."""
    runs = Path(runs)
    t = Tuning(p, opt, {s: picks(p, chosen, s) for s in p.scenarios})

    def put(sweep: str, name: str) -> pd.DataFrame:
        frame, timing, maps, _ = load_cell(runs / sweep / name, opt.last)
        t.times[(sweep, name)] = timing
        t.eval_maps = max(t.eval_maps, maps)
        return frame

    for s in p.scenarios:
        for m in p.methods:
            for setting in p.grid():
                t.grid[(s, m, setting)] = put(TUNING, cell_name(s, m, setting))
            for setting in dict.fromkeys((t.chosen[s][m], p.protocol)):
                t.test[(s, m, setting, 1)] = put(JUDGING, cell_name(s, m, setting))
        for m in p.budget_methods:
            setting = t.chosen[s][m]
            name = cell_name(s, m, setting, p.budget_multiple)
            t.test[(s, m, setting, p.budget_multiple)] = put(JUDGING, name)
    return t


@dataclass(frozen=True)
class Comparison:
    """One paired difference a − b by test seed, on one measure of one scenario."""

    kind: str
    """against_ddqn, against_redistribution, budget (the family's kinds), against_protocol, at_protocol."""
    scenario: str
    a: str
    b: str
    measure: str
    pair: paired.Paired
    family: bool
    verdict: str
    p: float
    holm: float = float("nan")
    note: str = ""

    def label(self, alpha: float) -> str:
        """The verdict as a reader should take it: after Holm for the family, else exploratory."""
        if self.note:
            return self.note
        if not self.family:
            return f"{self.verdict} ({verdicts.EXPLORATORY})"
        rejects = self.verdict in ("better", "worse", "equivalent")
        return f"{self.verdict}, not after Holm" if rejects and not self.holm < alpha else self.verdict


FAMILY_KINDS = ("against_ddqn", "against_redistribution", "budget")
KIND_TITLES = {
    "against_ddqn": "Tuned against tuned DDQN",
    "against_redistribution": "Tuned AQRR-DDQN against tuned redistribution only",
    "budget": "The budget arm: AQRR-DDQN against DDQN, both tuned, with {k}x the episodes",
    "against_protocol": "What tuning buys: each method tuned against itself at the protocol",
    "at_protocol": "At the protocol: each method against DDQN, both untuned (the main study's comparison, "
    "on fresh seeds)",
}


def _pairs(t: Tuning) -> list[tuple[str, str, str, pd.DataFrame, pd.DataFrame, str]]:
    """(kind, scenario, a, b, frame a, frame b, note) of every comparison the report makes."""
    p, base, aqrr = t.p, variants.BASELINE, variants.method()
    out = []
    for s in p.scenarios:
        for m in p.methods:
            if m != base:
                out.append(("against_ddqn", s, m, base, t.tuned(s, m), t.tuned(s, base), ""))
        out.append(
            (
                "against_redistribution",
                s,
                aqrr,
                REDISTRIBUTION,
                t.tuned(s, aqrr),
                t.tuned(s, REDISTRIBUTION),
                "",
            )
        )
        if {aqrr, base} <= set(p.budget_methods):
            k = p.budget_multiple
            out.append(("budget", s, aqrr, base, t.tuned(s, aqrr, k), t.tuned(s, base, k), ""))
        for m in p.methods:
            same = t.chosen[s][m] == p.protocol
            note = "not testable here (the protocol was chosen)" if same else ""
            out.append(("against_protocol", s, m, m, t.tuned(s, m), t.at_protocol(s, m), note))
        for m in p.methods:
            if m != base:
                out.append(("at_protocol", s, m, base, t.at_protocol(s, m), t.at_protocol(s, base), ""))
    return out


def comparisons(t: Tuning) -> list[Comparison]:
    """Every comparison on every measure; the family's with Holm-adjusted p-values."""
    rules, found = t.opt.rules, []
    for kind, s, a, b, fa, fb, note in _pairs(t):
        for measure, sign in MEASURES.items():
            if measure not in fa or measure not in fb:
                continue
            family = kind in FAMILY_KINDS and measure in t.p.family and not note
            boot = t.opt.test_boot if family else t.opt.boot
            pair = paired.difference(fa[measure], fb[measure], **boot)
            margin = rules.margin(measure)
            v = verdicts.direction(pair, sign, margin, rules.alpha)
            p_val = verdicts.p_value(pair, v, margin)
            found.append(Comparison(kind, s, a, b, measure, pair, family, WORDS.get(v, v), p_val, note=note))
    fam = [i for i, c in enumerate(found) if c.family and not np.isnan(c.p)]
    rules.check_family(len(fam))
    for i, h in zip(fam, paired.holm([found[i].p for i in fam]), strict=True):
        found[i] = dataclasses.replace(found[i], holm=h)
    return found


def budget_change(t: Tuning, measure: str) -> dict[str, paired.Paired]:
    """Per scenario: AQRR-DDQN's lead over DDQN (both tuned) at the budget's episodes minus the lead at the
    study's, paired by seed on the budget arm's seeds (exploratory)."""
    p, base, aqrr, out = t.p, variants.BASELINE, variants.method(), {}
    if not {aqrr, base} <= set(p.budget_methods):
        return out
    for s in p.scenarios:
        k = p.budget_multiple
        long = t.tuned(s, aqrr, k)[measure] - t.tuned(s, base, k)[measure]
        short = (t.tuned(s, aqrr)[measure] - t.tuned(s, base)[measure]).reindex(long.index)
        out[s] = paired.difference(long, short, **t.opt.boot)
    return out


def grid_table(t: Tuning, s: str, m: str) -> pd.DataFrame:
    """The tuning-seed mean of the criterion with its CI at every grid cell of a method on a scenario."""
    rows = []
    for g, lr in t.p.grid():
        est = stats.mean_ci(t.grid[(s, m, (g, lr))][t.p.criterion], **t.opt.boot)
        rows.append(
            {"gamma": g, "lr": lr, "mean": est.value, "low": est.low, "high": est.high, "n": est.n}
            | {"chosen": (g, lr) == t.chosen[s][m], "protocol": (g, lr) == t.p.protocol}
        )
    return pd.DataFrame(rows)


def stability(df: pd.DataFrame) -> int:
    """Grid cells other than the chosen one whose tuning-seed mean lies inside the chosen one's 95% CI:
    how many settings the tuning seeds cannot tell from the chosen one (``df``: `grid_table`'s)."""
    top = df[df["chosen"]].iloc[0]
    others = df[~df["chosen"]]
    return int(((others["mean"] >= top["low"]) & (others["mean"] <= top["high"])).sum())


def _diff(*samples, axis=-1):
    return np.mean(samples[0], axis=axis) - np.mean(samples[1], axis=axis)


def optimism(t: Tuning, s: str, m: str, setting: tuple[float, float] | None = None) -> stats.Estimate:
    """A setting's criterion on the tuning seeds minus on the test seeds (two independent samples of
    seeds, an unpaired bootstrap; exploratory). For the chosen setting (the default) this is the selection's
    optimism; for the protocol, which nobody chose, what the seeds alone make of it."""
    setting = setting or t.chosen[s][m]
    crit = t.p.criterion
    return stats.bootstrap_ci(
        [t.grid[(s, m, setting)][crit], t.test[(s, m, setting, 1)][crit]], _diff, **t.opt.boot
    )
