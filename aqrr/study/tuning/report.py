"""The tuning report: reports/tuning.md and reports/tuning/{tables,figures}/, from the loaded cells and the
comparisons of `results`; notebooks/tuning.py calls `write_tuning_report`. Every number in the text comes
from the cells; the template is aqrr/data/tuning.md.j2. It also writes reports/tuning/headline.md, the one
line the main report shows of this study.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd

from aqrr.learning import variants
from aqrr.study import stats, verdicts
from aqrr.study.options import Options
from aqrr.study.templating import render_template
from aqrr.study.tuning import results
from aqrr.study.tuning.protocol import MEASURES, REDISTRIBUTION, Protocol

TEMPLATE = "data/tuning.md.j2"
FOLDER = "tuning"
HEADLINE = "headline.md"
"""reports/tuning/headline.md: what the tuned comparison found, in one line (the main report shows it)."""
ANSWER_MEASURES = ("average_return", "average_reward_per_step", "greedy_success")


def _lab(m: str) -> str:
    return variants.label(m)


def _setting(g: float, lr: float) -> str:
    return f"γ {g:g}, lr {lr:g}"


def _c(c: results.Comparison, alpha: float) -> str:
    return f"{c.pair.fmt(3)}: **{c.label(alpha)}**"


def _find(found, kind, s, a, measure) -> results.Comparison | None:
    for c in found:
        if (c.kind, c.scenario, c.a, c.measure) == (kind, s, a, measure):
            return c
    return None


def answer_table(t: results.Tuning, found: list[results.Comparison]) -> str:
    """By method and scenario: the chosen setting, then each family measure's difference from tuned DDQN."""
    alpha, base = t.opt.rules.alpha, variants.BASELINE
    head = ["scenario", "method", "chosen (tuning seeds)"] + [
        f"{results.LABELS[m]} vs tuned {_lab(base)}" for m in ANSWER_MEASURES
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in t.p.scenarios:
        for m in t.p.methods:
            g, lr = t.chosen[s][m]
            row = [s, _lab(m), _setting(g, lr)]
            for measure in ANSWER_MEASURES:
                if m == base:
                    values = t.tuned(s, m).get(measure)
                    mean = stats.mean_ci(values, **t.opt.boot).fmt(3) if values is not None else None
                    row.append(f"{mean} (its mean)" if mean else "n/a")
                else:
                    c = _find(found, "against_ddqn", s, m, measure)
                    row.append(_c(c, alpha) if c else "n/a")
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def comparison_frame(found: list[results.Comparison], alpha: float) -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "kind": c.kind,
                "scenario": c.scenario,
                "a": c.a,
                "b": c.b,
                "measure": c.measure,
                "estimate": c.pair.est.value,
                "low": c.pair.est.low,
                "high": c.pair.est.high,
                "pairs": c.pair.est.n,
                "p": c.p,
                "holm_p": c.holm,
                "family": c.family,
                "verdict": c.verdict,
                "label": c.label(alpha),
            }
            for c in found
        ]
    )


def comparison_markdown(found: list[results.Comparison], kind: str, alpha: float) -> str:
    rows = [c for c in found if c.kind == kind]
    head = "| scenario | comparison | measure | difference [95% CI] | p | Holm p | verdict |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for c in rows:
        who = f"{_lab(c.a)} − {_lab(c.b)}" if c.a != c.b else _lab(c.a)
        lines.append(
            f"| {c.scenario} | {who} | {results.LABELS[c.measure]} | {c.pair.fmt(3)} | "
            f"{verdicts.fmt_p(c.p)} | {verdicts.fmt_p(c.holm) if c.family else '—'} | {c.label(alpha)} |"
        )
    return "\n".join(lines)


def grid_markdown(t: results.Tuning, s: str, m: str) -> str:
    """γ down, lr across: the criterion's tuning-seed mean [CI]; the chosen cell bold, the protocol's †."""
    df = results.grid_table(t, s, m)
    lines = ["| γ \\ lr | " + " | ".join(f"{lr:g}" for lr in t.p.lrs) + " |", "|---|" + "---|" * len(t.p.lrs)]
    for g in t.p.gammas:
        cells = []
        for lr in t.p.lrs:
            r = df[(df["gamma"] == g) & (df["lr"] == lr)].iloc[0]
            text = f"{r['mean']:.2f} [{r['low']:.2f}, {r['high']:.2f}]"
            text = f"**{text}**" if r["chosen"] else text
            cells.append(text + (" †" if r["protocol"] else ""))
        lines.append(f"| {g:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def heatmaps(t: results.Tuning):
    """Per scenario (rows) and method (columns): the criterion's tuning-seed mean over the grid, the chosen
    cell outlined, the protocol's marked †."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    p = t.p
    fig, axes = plt.subplots(
        len(p.scenarios),
        len(p.methods),
        figsize=(2.6 * len(p.methods), 2.6 * len(p.scenarios) + 0.4),
        squeeze=False,
        constrained_layout=True,
    )
    for i, s in enumerate(p.scenarios):
        means = {m: results.grid_table(t, s, m) for m in p.methods}
        lo = np.nanmin([df["mean"].min() for df in means.values()])
        hi = np.nanmax([df["mean"].max() for df in means.values()])
        for j, m in enumerate(p.methods):
            ax, df = axes[i][j], means[m]
            z = df["mean"].to_numpy().reshape(len(p.gammas), len(p.lrs))
            im = ax.imshow(z, cmap="viridis", vmin=lo, vmax=hi, aspect="auto")
            for (a, b), v in np.ndenumerate(z):
                r = df.iloc[a * len(p.lrs) + b]
                mark = " †" if r["protocol"] else ""
                ax.text(b, a, f"{v:.1f}{mark}", ha="center", va="center", fontsize=7, color="w")
                if r["chosen"]:
                    ax.add_patch(Rectangle((b - 0.5, a - 0.5), 1, 1, fill=False, ec="red", lw=2))
            ax.set_xticks(range(len(p.lrs)), [f"{x:g}" for x in p.lrs], fontsize=7)
            ax.set_yticks(range(len(p.gammas)), [f"{x:g}" for x in p.gammas], fontsize=7)
            ax.set_title(f"{s}: {_lab(m)}", fontsize=9)
            if j == 0:
                ax.set_ylabel("γ")
            if i == len(p.scenarios) - 1:
                ax.set_xlabel("lr")
        fig.colorbar(
            im, ax=axes[i].tolist(), shrink=0.8, label=f"{results.LABELS[p.criterion]} (tuning seeds)"
        )
    return fig


def forest(t: results.Tuning, found: list[results.Comparison]):
    """The family's differences on the test seeds with their 95% CIs, the margins shaded."""
    import matplotlib.pyplot as plt

    p, rules = t.p, t.opt.rules
    fam = [c for c in found if c.kind in results.FAMILY_KINDS]
    per_panel = max(1, len(fam) // max(1, len(p.family) * len(p.scenarios)))
    fig, axes = plt.subplots(
        len(p.scenarios),
        len(p.family),
        figsize=(4.2 * len(p.family), len(p.scenarios) * (0.35 * per_panel + 1.0) + 0.5),
        squeeze=False,
        constrained_layout=True,
    )
    for i, s in enumerate(p.scenarios):
        for j, measure in enumerate(p.family):
            ax = axes[i][j]
            rows = [c for c in fam if c.scenario == s and c.measure == measure]
            for y, c in enumerate(rows):
                e = c.pair.est
                colour = {"better": "C2", "worse": "C3", "equivalent": "C0"}.get(c.verdict, "0.4")
                ax.errorbar(e.value, y, xerr=[[e.value - e.low], [e.high - e.value]], fmt="o", color=colour)
            margin = rules.margin(measure)
            ax.axvspan(-margin, margin, color="0.9", zorder=0)
            ax.axvline(0, color="k", lw=0.8)
            names = [
                f"{_lab(c.a)} − {_lab(c.b)}" + (f" ({p.budget_multiple}x)" if c.kind == "budget" else "")
                for c in rows
            ]
            ax.set_yticks(range(len(rows)), names, fontsize=7)
            ax.invert_yaxis()
            ax.set_title(f"{s}: {results.LABELS[measure]}", fontsize=9)
    title = (
        "tuned against tuned, test seeds: difference [95% CI]; shaded: the equivalence margin; "
        "green better, red worse, blue equivalent, grey inconclusive"
    )
    fig.suptitle(title, fontsize=9)
    return fig


def choices(t: results.Tuning) -> list[dict]:
    rows = []
    crit = t.p.criterion
    for s in t.p.scenarios:
        for m in t.p.methods:
            g, lr = t.chosen[s][m]
            top = results.grid_table(t, s, m)
            score = top[top["chosen"]].iloc[0]
            proto = top[top["protocol"]].iloc[0]
            test = t.tuned(s, m)[crit]
            rows.append(
                {
                    "scenario": s,
                    "method": _lab(m),
                    "chosen": _setting(g, lr),
                    "tuning": f"{score['mean']:.2f} [{score['low']:.2f}, {score['high']:.2f}]",
                    "protocol_tuning": f"{proto['mean']:.2f} [{proto['low']:.2f}, {proto['high']:.2f}]",
                    "test": f"{float(test.mean()):.2f}",
                    "within": results.stability(top),
                    "optimism": results.optimism(t, s, m).fmt(2),
                    "protocol_optimism": results.optimism(t, s, m, t.p.protocol).fmt(2),
                }
            )
    return rows


def timing(t: results.Tuning) -> list[dict]:
    """Per sweep: cells, summed cell minutes, wall minutes (first cell's start to the last one's finish)."""
    rows = []
    for sw in (results.TUNING, results.JUDGING):
        v = [x for k, x in t.times.items() if k[0] == sw]
        wall = (max(x["finished"] for x in v) - min(x["started"] for x in v)) / 60 if v else np.nan
        rows.append(
            {"sweep": sw, "cells": len(v), "cell_min": sum(x["cell_s"] for x in v) / 60, "wall_min": wall}
        )
    rows.append(
        {"sweep": "all", "cells": sum(r["cells"] for r in rows)}
        | {k: float(np.nansum([r[k] for r in rows])) for k in ("cell_min", "wall_min")}
    )
    return rows


def _claim(found, kind: str, s: str, a: str, measure: str, alpha: float) -> str:
    c = _find(found, kind, s, a, measure)
    return f"{s}: {c.pair.fmt(3)}, {c.label(alpha)}" if c else f"{s}: n/a"


def claims(t: results.Tuning, found: list[results.Comparison]) -> list[dict]:
    """The paper's claims this study can speak to, at the protocol (fresh seeds) and tuned against tuned."""
    alpha, base, aqrr, p = t.opt.rules.alpha, variants.BASELINE, variants.method(), t.p
    rps = "average_reward_per_step"
    out = []
    for m, paper in ((aqrr, "Tables 2/3"), ("ms_ddqn", "Tables 2/3"), ("ecms_ddqn", "Tables 2/3")):
        if m not in p.methods:
            continue
        out.append(
            {
                "claim": f"{_lab(m)} has a higher reward per step than {_lab(base)} ({paper})",
                "protocol": "; ".join(_claim(found, "at_protocol", s, m, rps, alpha) for s in p.scenarios),
                "tuned": "; ".join(_claim(found, "against_ddqn", s, m, rps, alpha) for s in p.scenarios),
            }
        )
    out.append(
        {
            "claim": f"averaging and selection add to redistribution ({_lab(aqrr)} against "
            f"{_lab(REDISTRIBUTION)}, return)",
            "protocol": "the main study's ablation (reports/README.md)",
            "tuned": "; ".join(
                _claim(found, "against_redistribution", s, aqrr, "average_return", alpha) for s in p.scenarios
            ),
        }
    )
    if {aqrr, base} <= set(p.budget_methods):
        out.append(
            {
                "claim": f"{_lab(aqrr)}'s lead is more than faster learning: it holds with "
                f"{p.budget_multiple}x the episodes (return)",
                "protocol": "the sensitivity study's budget question (reports/sensitivity.md)",
                "tuned": "; ".join(
                    _claim(found, "budget", s, aqrr, "average_return", alpha) for s in p.scenarios
                ),
            }
        )
    return out


def headline(t: results.Tuning, found: list[results.Comparison]) -> str:
    """One line: tuned AQRR-DDQN against tuned DDQN on the criterion, per scenario."""
    alpha, aqrr = t.opt.rules.alpha, variants.method()
    parts = []
    for s in t.p.scenarios:
        c = _find(found, "against_ddqn", s, aqrr, t.p.criterion)
        rps = _find(found, "against_ddqn", s, aqrr, "average_reward_per_step")
        parts.append(
            f"{s}: return {c.pair.fmt(2)} ({c.label(alpha)}), "
            f"reward per step {rps.pair.fmt(3)} ({rps.label(alpha)})"
        )
    return (
        f"Tuned against tuned (each method at its best γ and lr, chosen on {len(t.p.tuning_seeds)} tuning "
        "seeds, "
        f"judged on {len(t.p.test_seeds)} fresh ones), {_lab(aqrr)} minus {_lab(variants.BASELINE)}: "
        + "; ".join(parts)
        + " ([the tuning study](tuning.md))."
    )


def write_tuning_report(
    runs: str | Path, chosen: dict, p: Protocol, out: str | Path, opt: Options, started: float | None = None
) -> Path:
    """Load both sweeps under ``runs`` (runs/tuning), write the tables and figures under ``out``/tuning/,
    the headline and the report ``out``/tuning.md; return the report's path."""
    import matplotlib.pyplot as plt

    started = time.time() if started is None else started
    out = Path(out)
    folder = out / FOLDER
    (folder / "tables").mkdir(parents=True, exist_ok=True)
    (folder / "figures").mkdir(parents=True, exist_ok=True)
    t = results.load(runs, p, chosen, opt)
    found = results.comparisons(t)
    alpha = opt.rules.alpha
    comparison_frame(found, alpha).to_csv(folder / "tables" / "comparisons.csv", index=False)
    grids = []
    for s in p.scenarios:
        for m in p.methods:
            results.grid_table(t, s, m).to_csv(folder / "tables" / f"grid_{s}_{m}.csv", index=False)
            grids.append({"scenario": s, "method": _lab(m), "table": grid_markdown(t, s, m)})
    for name, fig in (("heatmaps", heatmaps(t)), ("forest", forest(t, found))):
        fig.savefig(folder / "figures" / f"{name}.png", dpi=110)
        plt.close(fig)
    line = headline(t, found)
    (folder / HEADLINE).write_text(line + "\n")
    fam = [c for c in found if c.family]
    change = results.budget_change(t, p.criterion)
    values = {
        "p": p,
        "answer": answer_table(t, found),
        "headline": line,
        "claims": claims(t, found),
        "kinds": [
            {
                "kind": k,
                "title": results.KIND_TITLES[k].format(k=p.budget_multiple),
                "table": comparison_markdown(found, k, alpha),
            }
            for k in ("against_ddqn", "against_redistribution", "budget", "against_protocol", "at_protocol")
            if any(c.kind == k for c in found)
        ],
        "choices": choices(t),
        "grids": grids,
        "budget_change": {s: v.fmt(2) for s, v in change.items()},
        "timing": timing(t),
        "rules": opt.rules,
        "tests": len(fam),
        "survivors": sum(1 for c in fam if c.holm < alpha),
        "tail": opt.rules.tail_at_threshold(len(fam)),
        "family": ", ".join(results.LABELS[m] for m in p.family),
        "measures": ", ".join(
            f"{results.LABELS[m]} ({'higher' if s > 0 else 'lower'})" for m, s in MEASURES.items()
        ),
        "last": opt.last,
        "n_resamples": opt.n_resamples,
        "eval_maps": t.eval_maps,
        "methods": ", ".join(_lab(m) for m in p.methods),
        "elapsed": f"{time.time() - started:.0f}",
    }
    path = out / f"{FOLDER}.md"
    path.write_text(render_template(TEMPLATE, values))
    return path
