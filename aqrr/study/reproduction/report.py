"""The reproduction report: from a study folder of runs to tables (Markdown + CSV), figures (PNG), the
greedy-paths recording and README.md.

A study folder holds, for every (scenario, variant) that the train notebook ran:

    <runs>/<scenario>/<variant>/      a run directory (`aqrr.learning.rundir.RunDir`): the learner's files,
                                      the greedy evaluation and the stage's wall times
    <runs>/<scenario>/<variant>.ipynb the executed train notebook (papermill's metadata gives its wall time)

The scenarios and variants are the registries' main-study ones (`aqrr.world.scenarios.study_scenarios`,
`aqrr.learning.variants.study_variants`). The tables are computed in `tables` (the greedy evaluation by
detour in `difficulty`), the claims checked in `claims`, the moving-obstacles section's leads in `moving`,
the opening summary written by `summary`, the figures drawn in `figures` and the recording in
`greedy_recording`; this module loads the folder and writes them, with README.md rendered from
`aqrr/data/report_readme.md.j2`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from aqrr.learning import rundir, variants
from aqrr.learning.rundir import RunDir
from aqrr.study.machine import machine_info
from aqrr.study.options import Options
from aqrr.study.paired import ALPHA
from aqrr.study.reproduction import claims, difficulty, figures, greedy_recording, moving, summary, tables
from aqrr.study.templating import render_template
from aqrr.study.trainings import STREAK
from aqrr.world.scenarios import SCENARIOS, moving_scenarios, paper_scenarios, study_scenarios

__all__ = ["Run", "load_run", "load_study", "render_notebooks", "render_readme", "write_reproduction_report"]

README_TEMPLATE = "data/report_readme.md.j2"
GREEDY_RECORDING = "recordings/greedy_paths.rrd"
# The paper's figure of greedy paths for each of its tables (Figs. 7 and 10).
PAPER_PATHS_FIGURE = {2: 7, 3: 10}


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


def _notebook(runs_dir: Path, scenario: str, variant: str) -> Path:
    """The executed train notebook, which lies beside its run directory in the study folder."""
    return runs_dir / scenario / f"{variant}.ipynb"


def _has_run(runs_dir: Path, scenario: str, variant: str) -> bool:
    return RunDir(runs_dir / scenario / variant).exists(rundir.EPISODES)


def load_run(runs_dir: str | Path, scenario: str, variant: str) -> Run:
    runs_dir = Path(runs_dir)
    d = RunDir(runs_dir / scenario / variant)
    if not _has_run(runs_dir, scenario, variant):
        raise FileNotFoundError(f"no run at {d.path} (missing {rundir.EPISODES})")
    run = Run(
        scenario,
        variant,
        d.path,
        # Only the learner's resume check needs a run's config, so the report reads a run without one.
        d.read_config() if d.exists(rundir.CONFIG) else {},
        d.read_metrics(),
        d.read_episodes(),
        stage=d.read_stage(),
    )
    if d.has_eval():
        run.eval, run.eval_paths = d.read_eval()
    nb = _notebook(runs_dir, scenario, variant)
    if nb.exists():
        run.notebook = json.loads(nb.read_text()).get("metadata", {}).get("papermill", {})
    return run


def load_study(runs_dir: str | Path) -> dict[tuple[str, str], Run]:
    """Every run found under ``runs_dir``, keyed by (scenario, variant), in registry order."""
    runs_dir = Path(runs_dir)
    found = {
        (s, v): load_run(runs_dir, s, v)
        for s in study_scenarios()
        for v in variants.study_variants()
        if _has_run(runs_dir, s, v)
    }
    if not found:
        raise FileNotFoundError(f"no runs under {runs_dir} (expected <scenario>/<variant>/{rundir.EPISODES})")
    return found


# --- rendering ---------------------------------------------------------------------------------------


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


def render_readme(values: dict) -> str:
    """README.md from its template and one mapping of named values (see `_readme_values`)."""
    return render_template(README_TEMPLATE, values)


# --- the whole report --------------------------------------------------------------------------------


class _Writer:
    """Writes a report's tables and figures into its folder and returns what README.md shows of them."""

    def __init__(self, out: Path):
        self.out = out
        (out / "tables").mkdir(parents=True, exist_ok=True)
        (out / "figures").mkdir(parents=True, exist_ok=True)

    def table(self, name: str, df: pd.DataFrame, md: str | None = None) -> str:
        tables.estimates_to_frame(df).to_csv(self.out / "tables" / f"{name}.csv", index=False)
        md = tables.to_markdown(df) if md is None else md
        (self.out / "tables" / f"{name}.md").write_text(md + "\n")
        return md

    def figure(self, name: str, fig) -> str:
        import matplotlib.pyplot as plt

        if fig is None:
            return "(no data)"
        fig.savefig(self.out / "figures" / f"{name}.png", dpi=110)
        plt.close(fig)
        return f"![{name}](figures/{name}.png)"


def write_reproduction_report(
    runs_dir: str | Path,
    out_dir: str | Path,
    opt: Options | None = None,
    started: float | None = None,
    render: bool = True,
    moving_family: Sequence[str] = moving.DEFAULT_FAMILY,
) -> Path:
    """Write reports/: tables/*.md|csv, figures/*.png, notebooks/*.html, README.md; returns README's path.
    ``moving_family``: the measures of the moving-obstacles section's declared family (params.yaml's
    `moving.family`)."""
    opt = opt or Options()
    started = time.time() if started is None else started
    runs_dir, out = Path(runs_dir), Path(out_dir)
    w = _Writer(out)
    study = load_study(runs_dir)
    paper = tables.paper_tables()

    results = {s: tables.paper_comparison(study, s, opt, paper) for s in study_scenarios()}
    md = {
        "results": {
            s: w.table(SCENARIOS[s].table_name, results[s], tables.paper_comparison_markdown(results[s]))
            for s in study_scenarios()
        }
    }
    imp = tables.improvement(study, opt, paper)
    md["improvement"] = w.table(f"improvement_over_{variants.BASELINE}", imp)
    abl = tables.ablation(study, opt)
    md["ablation"] = w.table("ablation", abl, tables.ablation_markdown(abl))
    ev = tables.greedy_evaluation(study, opt)
    md["evaluation"] = w.table("greedy_evaluation", ev)
    detours = difficulty.detour_summary(study)
    by_detour, detour_diffs = difficulty.greedy_by_detour(study, opt)
    md["detours"] = w.table("detour_maps", detours) if len(detours) else ""
    md["by_detour"] = w.table("greedy_by_detour", by_detour) if len(by_detour) else ""
    md["by_detour_paired"] = w.table("greedy_by_detour_paired", detour_diffs) if len(detour_diffs) else ""
    cl = claims.claims(study, opt, ev, imp)
    md["claims"] = w.table("claims", cl, claims.claims_markdown(cl))
    leads = moving.leads(study, opt, moving_family)
    md["moving"] = moving.leads_markdown(leads)
    if len(leads):
        w.table("moving_leads", leads, md["moving"])
    figs = _figures(study, opt, w)
    evaluated = {key: run for key, run in study.items() if run.eval is not None}
    greedy = (
        greedy_recording.write_greedy_paths(
            out / GREEDY_RECORDING, evaluated, maps_per_scenario=opt.random_maps_shown
        )
        if evaluated
        else None
    )

    notebooks = sorted(runs_dir.glob("*/*.ipynb"))
    html = render_notebooks(notebooks, out / "notebooks") if render else []

    tm = tables.timing(study)
    report_s = time.time() - started
    tm = pd.concat([tm, pd.DataFrame([{"stage": "report", "wall_s": report_s}])], ignore_index=True)
    md["wall_time"] = w.table("wall_time", tm, tables.timing_markdown(tm))
    moving_line = moving.headline(leads)
    gist = {
        "lines": summary.summary(results, abl, detours, detour_diffs)
        + ([moving_line] if moving_line else []),
        "categories": summary.by_category(cl),
        "holm": summary.holm_note(cl),
    }
    values = _readme_values(study, opt, md=md, figs=figs, cl=cl, tm=tm, html=html, paper=paper, gist=gist)
    values["moving"] = _moving_values(moving_family, md["moving"], opt)
    values |= {
        "greedy_recording": greedy is not None,
        "greedy_maps": opt.random_maps_shown,
        "moving_robots": greedy_recording.MOVING_ROBOTS,
        "greedy_mb": greedy.stat().st_size / 1e6 if greedy is not None else 0.0,
    }
    values["tuning_headline"] = tuning_headline(out)
    path = out / "README.md"
    path.write_text(render_readme(values))
    return path


def tuning_headline(out: Path) -> str:
    """The tuning study's one line (its stage writes reports/tuning/headline.md, which the report stage
    depends on), or where it would come from."""
    path = out / "tuning" / "headline.md"
    if path.is_file():
        return path.read_text().strip()
    return "Tuned against tuned: not run here (`make tuning` writes reports/tuning.md and this line)."


def _figures(study, opt: Options, w: _Writer) -> dict[str, str]:
    """Every figure of the report, written; name -> its Markdown ("(no data)" where there is none)."""
    figs = {}
    boot = {"seed": opt.seed, "n_resamples": opt.n_resamples}
    for s in study_scenarios():
        sc = SCENARIOS[s]
        for name, vs in (
            ("learning_curves", variants.paper_variants()),
            ("learning_curves_ablation", variants.ablation_variants()),
        ):
            figs[f"{name}_{s}"] = w.figure(
                f"{name}_{s}", figures.figure_learning_curves(study, s, vs, **boot)
            )
        if sc.draws_map_seeds:
            fig = figures.figure_map_seed_paths(study, s, opt.random_maps_shown)
            figs[f"paths_{s}"] = w.figure(f"paths_{s}", fig)
        elif any(k[0] == s and r.eval is not None for k, r in study.items()):
            one, every_seed = figures.figure_one_map_paths(study, s)
            figs[f"paths_{s}"] = w.figure(f"paths_{s}", one)
            figs[f"paths_{s}_all_seeds"] = w.figure(f"paths_{s}_all_seeds", every_seed)
    figs["optimality_ratio"] = w.figure("optimality_ratio", figures.figure_optimality(study))
    return figs


def _moving_values(family: Sequence[str], table: str, opt: Options) -> dict:
    """What the moving-obstacles section says of its scenarios and tests."""
    scenarios = []
    for s in moving_scenarios():
        sc = SCENARIOS[s]
        m = sc.motion
        scenarios.append(
            {
                "name": s,
                "title": sc.title,
                "still_twin": sc.still_twin,
                "motion": f"{m.model}, {m.share:.0%} of the circles, {m.speed[0]:g} to {m.speed[1]:g} m per "
                f"step, segments of {m.length[0]:g} to {m.length[1]:g} m",
            }
        )
    tested = len(family) * len(scenarios)
    return {
        "scenarios": scenarios,
        "family": [moving.LABELS[f] for f in family],
        "tests": tested,
        "margins": {moving.LABELS[k]: opt.rules.margins.get(k) for k in moving.MEASURES},
        "table": table,
    }


def _train_parameter(study, name: str, default: str = "?") -> str:
    """The values of a train-notebook parameter the stages were run with (papermill records them)."""
    counts = sorted({str(r.notebook.get("parameters", {}).get(name, default)) for r in study.values()})
    return ", ".join(counts) or "?"


def _span(tm: pd.DataFrame) -> str:
    st, en = pd.to_datetime(tm["start"].dropna(), utc=True), pd.to_datetime(tm["end"].dropna(), utc=True)
    if st.empty:
        return ""
    return f" The train stages ran from {st.min():%Y-%m-%d %H:%M} to {en.max():%H:%M} UTC."


def _held_out(base: int) -> str:
    """A held-out seed base as the README writes it: 2^31 rather than 2147483648."""
    return f"2^{base.bit_length() - 1}" if base > 0 and base & (base - 1) == 0 else str(base)


def _scenario_values(s: str, md: dict, figs: dict) -> dict:
    sc = SCENARIOS[s]
    no = "(no data)"
    paths = [f"paths_{s}"] if sc.draws_map_seeds else [f"paths_{s}", f"paths_{s}_all_seeds"]
    return {
        "name": s,
        "paper_table": sc.paper_table,
        "moving": sc.moving,
        "title": sc.title,
        "table": md["results"][s],
        "draws_map_seeds": sc.draws_map_seeds,
        "paths_figure": PAPER_PATHS_FIGURE.get(sc.paper_table),
        "learning_curves": figs.get(f"learning_curves_{s}", no),
        "learning_curves_ablation": figs.get(f"learning_curves_ablation_{s}", no),
        "paths": [figs.get(name, no) for name in paths],
    }


def _readme_values(study, opt: Options, *, md, figs, cl, tm, html, paper, gist) -> dict:
    """The one mapping README.md's template renders: `md` the tables' Markdown, `figs` the figures', `cl`
    the claims, `tm` the wall times, `html` the rendered notebooks, `gist` the opening summary (its lines,
    the claims by verdict category, the Holm note)."""
    from aqrr.world.env import GOAL_RADIUS

    any_run = next(iter(study.values()))
    counts = cl["verdict"].value_counts()
    # Every run of a scenario is evaluated on the same maps, so any run's count is the scenario's.
    n_eval = {s: int(r.eval["map_seed"].nunique()) for (s, _), r in study.items() if r.eval is not None}
    machine = machine_info()  # the report stage runs on the machine the train stages ran on
    return {
        "runs": len(study),
        "seeds": int(any_run.episodes["seed"].nunique()),
        "episodes": int(any_run.episodes.groupby("seed").size().max()),
        "n_resamples": opt.n_resamples,
        "bootstrap_seed": opt.seed,
        "last": opt.last,
        "random_maps_shown": opt.random_maps_shown,
        "gist": gist,
        "verdicts": claims.VERDICTS,
        "alpha": ALPHA,
        "streak": STREAK,
        "detour_edges": difficulty.bin_labels(),
        "verdicts_counted": {v: counts.get(v, 0) for v in claims.VERDICTS},
        "rules": opt.rules,
        "family": int(cl["p_value"].notna().sum()),
        "tail": opt.rules.tail_at_threshold(int(cl["p_value"].notna().sum())),
        "claim_count": len(cl),
        "baseline": variants.label(variants.BASELINE),
        "method": variants.method(),
        "method_label": variants.label(variants.method()),
        "pooled": tables.POOLED,
        "scenario_count": tables.count_word(len(paper_scenarios())),
        "paper_variant_count": tables.count_word(len(variants.paper_variants())),
        "scenarios": [_scenario_values(s, md, figs) for s in study_scenarios()],
        "improvement": md["improvement"],
        "ablation": md["ablation"],
        "evaluation": md["evaluation"],
        "detours": md["detours"],
        "by_detour": md["by_detour"],
        "by_detour_paired": md["by_detour_paired"],
        "claims_table": md["claims"],
        "wall_time": md["wall_time"],
        "eval_maps": [(s, n_eval[s]) for s in study_scenarios() if s in n_eval],
        "held_out": [
            (s, _held_out(SCENARIOS[s].held_out_base))
            for s in study_scenarios()
            if SCENARIOS[s].held_out_base is not None
        ],
        "goal_radius": GOAL_RADIUS,
        "optimality_ratio": figs["optimality_ratio"],
        "total_s": float(np.nansum(tm["wall_s"])),
        "span": _span(tm),
        "machine": machine,
        "threads": _train_parameter(study, "threads"),
        "workers": _train_parameter(study, "workers", "1"),
        "paper_consistency": tables.paper_consistency(paper),
        "notebooks": html,
        "recording_example": f"{study_scenarios()[0]}/{variants.method()}",
    }
