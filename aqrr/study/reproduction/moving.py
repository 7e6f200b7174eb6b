"""The report's moving-obstacles section: does AQRR-DDQN's lead over DDQN hold when obstacles move? The
paper's conclusion names moving obstacles as its future work; the moving scenarios
(`aqrr.world.scenarios.moving_scenarios`) train every variant at the protocol as the still ones do.

On every moving scenario, AQRR-DDQN minus DDQN, paired by seed, on each measure of `MEASURES`, judged by
the verdict rules (`aqrr.study.verdicts`) in the words of a lead: **leads** (the paired 95% CI lies on
AQRR-DDQN's better side of 0), **trails** (the other side), **equivalent** (the TOST at the measure's
declared margin), **inconclusive**. The declared family (params.yaml's `moving.family`, on every moving
scenario) is tested with the rules' resamples and Holm-corrected; the other measures are exploratory.
Beside each lead: the lead on the scenario's still twin (`Scenario.still_twin`) and the change from it,
paired by seed (seed s starts both from the same network): exploratory, as two scenarios' maps differ.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from aqrr.errors import ConfigError
from aqrr.learning import variants
from aqrr.study import paired, verdicts
from aqrr.study.options import Options
from aqrr.study.trainings import per_training, per_training_greedy
from aqrr.world.scenarios import SCENARIOS, moving_scenarios

MEASURES = {
    "average_reward_per_step": +1,
    "average_return": +1,
    "success": +1,
    "success_steps": -1,
    "greedy_success": +1,
    "greedy_time_ratio": -1,
}
"""The per-training measures a lead is tested on, with the sign of 'better'."""
LABELS = {
    "average_reward_per_step": "reward per step",
    "average_return": "return",
    "success": "success rate (last episodes)",
    "success_steps": "steps (last episodes that reached the goal)",
    "greedy_success": "greedy success rate",
    "greedy_time_ratio": "greedy path / time-aware path",
}
DEFAULT_FAMILY = ("average_reward_per_step", "average_return", "greedy_success")
"""The family a hand-made call tests; the study's is declared in params.yaml's `moving.family`."""
WORDS = {"supported": "leads", "contradicted": "trails"}


def family_from_params(section) -> tuple[str, ...]:
    """params.yaml's `moving.family`, checked; one line naming what is allowed for a bad value."""
    family = (section or {}).get("family") if isinstance(section, dict) else None
    if not family or not isinstance(family, list) or not set(family) <= set(MEASURES):
        raise ConfigError(
            f"params: moving.family must be a non-empty list of {', '.join(MEASURES)}, got {family}"
        )
    return tuple(family)


def per_training_moving(run, last: int) -> pd.DataFrame:
    """A run's per-training measures (one row per seed) with its greedy ones: the share of held-out maps
    reached and the mean path / time-aware path over the reached ones."""
    frame = per_training(run.episodes, last)
    if run.eval is None:
        return frame
    greedy = per_training_greedy(run.eval)
    if "time_aware_ratio" in run.eval:
        greedy["greedy_time_ratio"] = run.eval.groupby("seed")["time_aware_ratio"].mean()
    return frame.join(greedy)


def _lead(cache, s: str, measure: str) -> pd.Series | None:
    aq, base = cache.get((s, variants.method())), cache.get((s, variants.BASELINE))
    if aq is None or base is None or measure not in aq or measure not in base:
        return None
    return (aq[measure] - base[measure]).dropna()


def leads(study, opt: Options, family: Sequence[str] = DEFAULT_FAMILY) -> pd.DataFrame:
    """Per moving scenario and measure: DDQN's and AQRR-DDQN's means, the paired lead with its p-value,
    verdict and (for the family) Holm-adjusted p, and the lead on the still twin and the change from it."""
    aq, base, rules = variants.method(), variants.BASELINE, opt.rules
    cache = {k: per_training_moving(r, opt.last) for k, r in study.items()}
    rows = []
    for s in moving_scenarios():
        twin = SCENARIOS[s].still_twin
        for measure, sign in MEASURES.items():
            lead = _lead(cache, s, measure)
            if lead is None:
                continue
            tested = measure in family
            boot = opt.test_boot if tested else opt.boot
            pair = paired.difference(cache[(s, aq)][measure], cache[(s, base)][measure], **boot)
            margin = rules.margin(measure)
            v = verdicts.direction(pair, sign, margin, rules.alpha)
            still = _lead(cache, twin, measure) if twin else None
            twin_pair = change = paired.NAN
            if still is not None:
                twin_pair = paired.difference(
                    cache[(twin, aq)][measure], cache[(twin, base)][measure], **opt.boot
                )
                change = paired.difference(lead, still, **opt.boot)
            rows.append(
                {
                    "scenario": s,
                    "measure": measure,
                    "family": tested,
                    base: float(cache[(s, base)][measure].mean()),
                    aq: float(cache[(s, aq)][measure].mean()),
                    "lead": pair.est,
                    "verdict": WORDS.get(v, v),
                    "p_value": verdicts.p_value(pair, v, margin),
                    "still_twin": twin or "",
                    "still_lead": twin_pair.est,
                    "lead_change": change.est,
                }
            )
    df = pd.DataFrame(rows)
    if df.empty:
        return df
    fam = df.index[df["family"] & df["p_value"].notna()]
    rules.check_family(len(fam))
    df["holm_p"] = np.nan
    df.loc[fam, "holm_p"] = paired.holm(df.loc[fam, "p_value"].to_numpy())
    df["label"] = [_label(r, rules.alpha) for r in df.itertuples()]
    return df


def _label(r, alpha: float) -> str:
    """The verdict as a reader should take it: after Holm in the family, else exploratory."""
    if not r.family:
        return f"{r.verdict} ({verdicts.EXPLORATORY})"
    rejects = r.verdict in ("leads", "trails", "equivalent")
    return f"{r.verdict}, not after Holm" if rejects and not r.holm_p < alpha else r.verdict


def _fmt(est) -> str:
    """A paired estimate as the tables print one, with its pairs; empty without one."""
    pair = paired.Paired(est)
    return pair.fmt() if pair.ok else ""


def leads_markdown(df: pd.DataFrame) -> str:
    """The leads as the report prints them: one row per scenario and measure."""
    if df.empty:
        return "(no moving scenario was run)"
    aq, base = variants.method(), variants.BASELINE
    still = [
        f"{t}: {_fmt(e)}" if _fmt(e) else "" for t, e in zip(df["still_twin"], df["still_lead"], strict=True)
    ]
    show = pd.DataFrame(
        {
            "scenario": df["scenario"],
            "measure": df["measure"].map(LABELS),
            variants.label(base): df[base].map(lambda x: f"{x:.3f}"),
            variants.label(aq): df[aq].map(lambda x: f"{x:.3f}"),
            "lead (paired)": df["lead"].map(paired.Paired).map(paired.Paired.fmt),
            "verdict": df["label"],
            "p value": df["p_value"].map(verdicts.fmt_p),
            "holm p": df["holm_p"].map(verdicts.fmt_p),
            "still twin's lead": still,
            "change from it": df["lead_change"].map(_fmt),
        }
    )
    return show.to_markdown(index=False, disable_numparse=True)


def headline(df: pd.DataFrame) -> str | None:
    """The report's opening line on moving obstacles: the family's leads, each with its verdict."""
    if df.empty:
        return None
    fam = df[df["family"]]
    parts = []
    for s, sub in fam.groupby("scenario", sort=False):
        cells = ", ".join(
            f"{LABELS[r.measure]} {paired.Paired(r.lead).fmt()}: {r.label}" for r in sub.itertuples()
        )
        parts.append(f"{s}: {cells}")
    return (
        f"- Moving obstacles (the paper's future work; section 7): {variants.label(variants.method())} minus "
        f"{variants.label(variants.BASELINE)}, paired by seed, " + "; ".join(parts) + "."
    )
