"""The sensitivity report: reports/sensitivity.md and reports/sensitivity/ (tables as Markdown and CSV,
figures as PNG), from the loaded cells (`cells`) and the answers (`answers`); notebooks/sensitivity.py calls
`write_sensitivity_report`. Every number in the text comes from the cells; the template is
aqrr/data/sensitivity.md.j2.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from aqrr.learning import variants
from aqrr.study import paired, verdicts
from aqrr.study.options import Options
from aqrr.study.sensitivity import answers, cells
from aqrr.study.sensitivity.questions import QUESTIONS, REFERENCE, primary_scenarios, sweeps
from aqrr.study.templating import render_template

TEMPLATE = "data/sensitivity.md.j2"
FOLDER = "sensitivity"
"""reports/<FOLDER>/ holds the tables and figures; reports/<FOLDER>.md is the report."""


def _holm(found: dict[str, answers.Answer]) -> dict[tuple[str, str], float]:
    """Each primary test's Holm-adjusted p over the whole declared family."""
    keys = [(name, s) for name, a in found.items() for s in a.p_values]
    adjusted = paired.holm([found[n].p_values[s] for n, s in keys])
    return dict(zip(keys, adjusted, strict=True))


def _closing_rows(found: dict[str, answers.Answer], holm: dict, alpha: float) -> list[dict]:
    rows = []
    for name, a in found.items():
        q = QUESTIONS[name]
        marked, ps = [], []
        for s in primary_scenarios(q):
            v, h = a.verdicts[s], holm[(name, s)]
            rejects = v in ("supported", "contradicted", "equivalent", "different")
            note = ", not after Holm" if rejects and not h < alpha else ""
            flip = f"; on Σ/Σ: {a.flips[s]}" if s in a.flips else ""
            marked.append(f"{v} ({s}{note}{flip})")
            ps.append(f"{s}: {verdicts.fmt_p(a.p_values[s])} / {verdicts.fmt_p(h)}")
        evidence = "; ".join(f"{s}: {a.evidence[s].split(': ', 1)[1]}" for s in primary_scenarios(q))
        rows.append(
            {"question": name, "explanation": q.explanation, "test": a.test, "claim": q.claim}
            | {"evidence": evidence, "verdicts": "; ".join(marked), "p": "; ".join(ps)}
        )
    return rows


def _seeds(sens: cells.Sensitivity, sweep: str) -> int:
    return max((len(f) for (sw, _), f in sens.cells.items() if sw == sweep), default=0)


def timing(sens: cells.Sensitivity) -> list[dict]:
    """Per sweep: its cells, their summed cell minutes, and its wall minutes from the first cell's start to
    the last one's finish (what the sweep took, but for starting Ray); then the total."""
    rows = []
    for sw in sweeps():
        t = [v for k, v in sens.times.items() if k[0] == sw]
        cell = sum(v["cell_s"] for v in t) / 60
        wall = (max(v["finished"] for v in t) - min(v["started"] for v in t)) / 60 if t else np.nan
        rows.append({"sweep": sw, "cells": len(t), "cell_min": cell, "wall_min": wall})
    total = {k: float(np.nansum([r[k] for r in rows])) for k in ("cells", "cell_min", "wall_min")}
    return rows + [{"sweep": "all", **total, "cells": int(total["cells"])}]


def _sizes(sens: cells.Sensitivity) -> dict:
    return {
        "cells": len(sens.cells),
        "per_sweep": {sw: sum(1 for k in sens.cells if k[0] == sw) for sw in sweeps()},
        "seeds": _seeds(sens, REFERENCE),
        "blocked_seeds": _seeds(sens, "blocked"),
        "timing": timing(sens),
        "eval_maps": sens.eval_maps,
    }


def write_sensitivity_report(
    runs: str | Path, out: str | Path, opt: Options, started: float | None = None
) -> Path:
    """Load every cell under ``runs`` (runs/sensitivity), write the tables and figures under
    ``out``/sensitivity/ and the report ``out``/sensitivity.md; return the report's path."""
    import matplotlib.pyplot as plt

    started = time.time() if started is None else started
    out = Path(out)
    folder = out / FOLDER
    (folder / "tables").mkdir(parents=True, exist_ok=True)
    (folder / "figures").mkdir(parents=True, exist_ok=True)
    sens = cells.load(runs, opt)
    family = sum(len(primary_scenarios(q)) for q in QUESTIONS.values())
    opt.rules.check_family(family)
    found = {name: answer(sens) for name, answer in answers.ANSWERS.items()}
    sections = []
    for name, q in QUESTIONS.items():
        df = cells.table(sens, q)
        df.to_csv(folder / "tables" / f"{name}.csv", index=False)
        md = cells.table_markdown(df, q)
        (folder / "tables" / f"{name}.md").write_text(md + "\n")
        fig = cells.figure(sens, q)
        fig.savefig(folder / "figures" / f"{name}.png", dpi=110)
        plt.close(fig)
        a = found[name]
        sections.append(
            {
                "name": name,
                "title": q.title,
                "explanation": q.explanation,
                "metric": cells.METRICS[q.metric],
                "figure": f"{FOLDER}/figures/{name}.png",
                "table": md,
                "answer": a.text,
                "extra": a.extra,
            }
        )
    holm = _holm(found)
    rules = opt.rules
    values = {
        "sections": sections,
        "closing": _closing_rows(found, holm, rules.alpha),
        "sizes": _sizes(sens),
        "last": opt.last,
        "n_resamples": opt.n_resamples,
        "baseline": variants.label(variants.BASELINE),
        "method": variants.label(variants.method()),
        "tests": family,
        "survivors": sum(1 for h in holm.values() if h < rules.alpha),
        "rules": rules,
        "tail": rules.tail_at_threshold(family),
        "margins": rules.margins,
        "flips": sum(len(a.flips) for a in found.values()),
        "elapsed": f"{time.time() - started:.0f}",
    }
    path = out / f"{FOLDER}.md"
    path.write_text(render_template(TEMPLATE, values))
    return path
