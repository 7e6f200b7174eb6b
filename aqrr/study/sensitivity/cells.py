"""The sensitivity study's cells, as `aqrr sweep` wrote them under runs/sensitivity/: loaded into one
per-training frame each, and shown per question of `questions` as a table and a figure (`report` writes
them; `answers` computes the answers from the same cells).

Measures are the main report's (`aqrr.study.trainings.per_training`: the last ``last`` episodes of each
training), plus the greedy evaluation per training: the share of its evaluation maps it reached the goal
on, and its mean path length over the shortest path where it did. Intervals are 95% bootstrap CIs over
trainings; a comparison of two arms of one scenario is paired by seed (`aqrr.study.paired`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import paired, stats
from aqrr.study.options import Options
from aqrr.study.reproduction.difficulty import map_detours
from aqrr.study.sensitivity.questions import QUESTIONS, Arm, Question, cell_of
from aqrr.study.trainings import load_cell

METRICS = {
    "average_reward_per_step": "reward per step",
    "reward_per_step_pooled": "reward per step (Σ return / Σ steps)",
    "success": "success rate",
    "success_steps": "steps (episodes that reached the goal)",
    "average_return": "return",
    "greedy_success": "greedy success rate",
    "greedy_optimality": "greedy path / shortest path",
}
"""The measures of every table, by per-training column, with the label tables and figures show."""
SERIES_COLOURS = ("C1", "C2", "C4", "C5", "C6", "C8", "C9")
"""A question's lines: never C0 or C3, the colours of the DDQN and AQRR lines here and in the main report."""


@dataclass
class Sensitivity:
    """The loaded cells: a per-training frame (one row per seed) by (sweep, cell name), and each cell's
    timing from its completion marker (cell_s: train + eval seconds; started, finished: epoch seconds)."""

    cells: dict[tuple[str, str], pd.DataFrame]
    times: dict[tuple[str, str], dict] = field(default_factory=dict)
    opt: Options = field(default_factory=Options)
    eval_maps: int = 0
    """Held-out maps each training of a map-drawing scenario was evaluated on."""
    detours: dict[str, np.ndarray] = field(default_factory=dict)
    """By map-drawing scenario: its held-out maps' detour (shortest path / straight line)."""

    def frame(self, q: Question, arm: Arm, scenario: str) -> pd.DataFrame:
        return self.cells[cell_of(q, arm, scenario)]

    def arm(self, q: Question, level: str, series: str | None = None) -> Arm:
        """The arm of ``q`` at ``level`` (and in ``series``, where levels repeat across series)."""
        hits = [a for a in q.arms if a.level == level and (series is None or a.series == series)]
        if len(hits) != 1:
            raise KeyError(f"question {q.name}: {len(hits)} arms at level {level!r} in series {series!r}")
        return hits[0]

    def values(self, q: Question, level: str, scenario: str, series: str | None = None, metric=None):
        return self.frame(q, self.arm(q, level, series), scenario)[metric or q.metric]

    def reference(self, scenario: str, variant: str) -> pd.DataFrame:
        """A variant at the study's protocol on a scenario: the reference cell, or the blocked question's."""
        for q in QUESTIONS.values():
            if scenario in q.scenarios:
                for a in q.arms:
                    if a.variant == variant and not a.set and a.budget == 1 and a.on(scenario):
                        return self.frame(q, a, scenario)
        raise KeyError(f"no reference cell of {variant} on {scenario}")


def load(runs: str | Path, opt: Options) -> Sensitivity:
    """Every cell the questions declare, from runs/<sweep>/<cell>/."""
    runs = Path(runs)
    out = Sensitivity({}, {}, opt)
    for q in QUESTIONS.values():
        for a in q.arms:
            for s in q.scenarios:
                if not a.on(s):
                    continue
                key = cell_of(q, a, s)
                if key not in out.cells:
                    out.cells[key], out.times[key], maps, table = load_cell(runs.joinpath(*key), opt.last)
                    out.eval_maps = max(out.eval_maps, maps)
                    if maps > 1 and s not in out.detours:
                        out.detours[s] = map_detours(s, table).to_numpy()
    return out


# --- tables ------------------------------------------------------------------------------------------


def baseline_of(sens: Sensitivity, q: Question, arm: Arm, scenario: str) -> pd.Series:
    """What an arm is compared with: DDQN at the same swept value where the question trains DDQN there
    (the horizon's γ, the budget, the shaping weight, the averaging's C), else the question's own DDQN at
    the protocol on that scenario (the blocked question's, at its seeds), else the reference DDQN."""
    mine = [a for a in q.arms if a.variant == variants.BASELINE and a.on(scenario)]
    same = [a for a in mine if a.level == arm.level] or [a for a in mine if not a.set and a.budget == 1]
    f = sens.frame(q, same[0], scenario) if same else sens.reference(scenario, variants.BASELINE)
    return f[q.metric]


def table(sens: Sensitivity, q: Question) -> pd.DataFrame:
    """One row per (scenario, arm): every measure's mean with its CI and n, and the paired difference of
    the question's measure against DDQN (`baseline_of`) on the same scenario and seeds."""
    rows = []
    for s in q.scenarios:
        for a in (a for a in q.arms if a.on(s)):
            base = baseline_of(sens, q, a, s)
            f = sens.frame(q, a, s)
            row = {"scenario": s, "series": a.series, "level": a.level, "cell": "/".join(cell_of(q, a, s))}
            row["trainings"] = len(f)
            for m in METRICS:
                est = stats.mean_ci(f[m], **sens.opt.boot) if m in f else stats.NAN
                row |= {m: est.value, f"{m}_low": est.low, f"{m}_high": est.high, f"{m}_n": est.n}
            d = paired.difference(f[q.metric], base, **sens.opt.boot)
            row |= {"vs_ddqn": d.est.value, "vs_ddqn_low": d.est.low, "vs_ddqn_high": d.est.high}
            rows.append(row)
    return pd.DataFrame(rows)


def _cell(v: float, lo: float, hi: float, digits: int = 3, signed: bool = False) -> str:
    if np.isnan(v):
        return "n/a"
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    return f"{f.format(v)} [{f.format(lo)}, {f.format(hi)}]"


def table_markdown(df: pd.DataFrame, q: Question) -> str:
    cols = ["scenario", "arm", "trainings", *METRICS.values(), f"{METRICS[q.metric]} − DDQN (paired)"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in df.itertuples(index=False):
        r = r._asdict()
        cells = [r["scenario"], f"{r['series']}: {r['level']}", str(r["trainings"])]
        for m in METRICS:
            c = _cell(r[m], r[f"{m}_low"], r[f"{m}_high"], 3 if m != "success_steps" else 1)
            cells.append(c if r[f"{m}_n"] == r["trainings"] or np.isnan(r[m]) else f"{c} (n = {r[f'{m}_n']})")
        cells.append(_cell(r["vs_ddqn"], r["vs_ddqn_low"], r["vs_ddqn_high"], signed=True))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- figures -----------------------------------------------------------------------------------------


def figure(sens: Sensitivity, q: Question):
    """The question's measure against the swept value, per scenario, with 95% CIs and the DDQN and AQRR
    reference lines (their CIs shaded)."""
    import matplotlib.pyplot as plt

    levels = list(dict.fromkeys(a.level for a in q.arms))
    series = list(dict.fromkeys(a.series for a in q.arms))
    # Lines only where every series sweeps the same values (γ, budget, shaping weight): elsewhere the x
    # ticks are categories, and a line between them would suggest an order.
    ordered = len(series) > 1 and len({tuple(a.level for a in q.arms if a.series == n) for n in series}) == 1
    fig, axes = plt.subplots(
        1, len(q.scenarios), figsize=(max(5.0, 1.1 * len(levels)) * len(q.scenarios), 3.8)
    )
    axes = np.atleast_1d(axes)
    for ax, s in zip(axes, q.scenarios, strict=True):
        for name, colour in ((variants.BASELINE, "0.35"), (variants.method(), "C3")):
            est = stats.mean_ci(sens.reference(s, name)[q.metric], **sens.opt.boot)
            ax.axhline(est.value, color=colour, lw=1, ls="--", label=f"{variants.label(name)} (protocol)")
            ax.axhspan(est.low, est.high, color=colour, alpha=0.12, lw=0)
        for i, name in enumerate(series):
            arms = [a for a in q.arms if a.series == name and a.on(s)]
            if not arms:
                continue
            x = [levels.index(a.level) + 0.12 * (i - (len(series) - 1) / 2) for a in arms]
            ests = [stats.mean_ci(sens.frame(q, a, s)[q.metric], **sens.opt.boot) for a in arms]
            y = np.array([e.value for e in ests])
            err = np.array([[e.value - e.low for e in ests], [e.high - e.value for e in ests]])
            ax.errorbar(
                x,
                y,
                yerr=err,
                fmt="o-" if ordered else "o",
                capsize=3,
                label=name,
                ms=4,
                color=SERIES_COLOURS[i % len(SERIES_COLOURS)],
            )
        ax.set_xticks(range(len(levels)), levels, rotation=20 if len(levels) > 4 else 0, fontsize=8)
        ax.set_title(f"{s} scenario", fontsize=9)
        ax.set_ylabel(METRICS[q.metric], fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].legend(fontsize=7, loc="best")
    fig.suptitle(q.title, fontsize=10)
    fig.tight_layout()
    return fig
