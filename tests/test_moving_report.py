"""The report's moving-obstacles section on hand-made runs: AQRR-DDQN's lead over DDQN per moving scenario,
its verdict and Holm correction, the lead on the still twin, and the whole report with moving runs in it."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from aqrr.errors import ConfigError
from aqrr.learning.rundir import RunDir
from aqrr.study import verdicts
from aqrr.study.options import Options
from aqrr.study.reproduction import moving, report
from aqrr.world.scenarios import SCENARIOS

REPO = Path(__file__).resolve().parents[1]
QUICK = verdicts.Rules.from_params_file(REPO / "params.yaml", min_tail=1, resamples=2000)
SEEDS, EPISODES = 20, 12


def _episodes(gain: float, rng) -> pd.DataFrame:
    """Every episode reaches the goal in 50 steps with return 5 + gain (+ noise of sd 0.01)."""
    noise = rng.normal(0, 0.01, (SEEDS, EPISODES))
    rows = [
        {"seed": s, "episode": e, "return": 5.0 + gain + noise[s, e], "steps": 50, "success": True}
        for s in range(SEEDS)
        for e in range(EPISODES)
    ]
    return pd.DataFrame(rows).assign(collision=False, epsilon=0.5)


def _eval(ratio: float, moving_map: bool, map_seed: int = -1) -> pd.DataFrame:
    """Every training reaches one map's goal along a path `ratio` times the shortest (30 m)."""
    t = pd.DataFrame({"seed": range(SEEDS), "map_seed": map_seed, "success": True, "collision": False})
    t = t.assign(path_length=30.0 * ratio, shortest_path=30.0, optimality_ratio=ratio)
    if moving_map:
        t = t.assign(time_aware_path=30.0, time_aware_ratio=ratio)
    return t


# scenario -> (AQRR-DDQN's return gain over DDQN, its greedy path ratio, DDQN's)
GAINS = {
    "moving_fixed": (1.0, 1.1, 1.2),
    "moving_random": (0.0, 1.2, 1.2),
    "fixed": (0.5, 1.1, 1.2),
    "random": (0.0, 1.2, 1.2),
}


def _study() -> dict:
    rng = np.random.default_rng(0)
    study = {}
    for s, (gain, aq_ratio, base_ratio) in GAINS.items():
        for v, g, r in (("ddqn", 0.0, base_ratio), ("aqrr", gain, aq_ratio)):
            ev = _eval(r, s.startswith("moving"))
            study[(s, v)] = report.Run(s, v, Path("."), {}, {}, _episodes(g, rng), ev)
    return study


def test_leads_follow_the_numbers():
    df = moving.leads(_study(), Options(n_resamples=500, rules=QUICK)).set_index(["scenario", "measure"])
    assert list(dict.fromkeys(df.index.get_level_values(0))) == ["moving_fixed", "moving_random"]
    # moving_fixed: return +1 (reward per step +0.02) on every seed: leads, after Holm over the six tests.
    row = df.loc[("moving_fixed", "average_return")]
    assert row["lead"].value == pytest.approx(1.0, abs=0.01) and row["label"] == "leads"
    assert row["family"] and row["holm_p"] < 0.05
    assert df.loc[("moving_fixed", "average_reward_per_step"), "label"] == "leads"
    # The still twin's lead is +0.5, so the lead grew by 0.5 when the circles moved.
    assert row["still_twin"] == "fixed"
    assert row["still_lead"].value == pytest.approx(0.5, abs=0.01)
    assert row["lead_change"].value == pytest.approx(0.5, abs=0.01)
    # Greedy path over the time-aware path: 1.1 against 1.2, lower is better; outside the family.
    timed = df.loc[("moving_fixed", "greedy_time_ratio")]
    assert timed["lead"].value == pytest.approx(-0.1) and timed["label"] == "leads (exploratory)"
    assert not timed["family"] and np.isnan(timed["holm_p"])
    # moving_random: the same up to noise far inside the margins (1.0 in return, 0.01 in reward per step).
    for m in ("average_return", "average_reward_per_step", "greedy_success"):
        assert df.loc[("moving_random", m), "label"] == "equivalent", m
    assert int(df["family"].sum()) == 6  # three measures x two moving scenarios


def test_a_lead_the_other_way_trails_and_the_family_is_declared():
    study = _study()
    study[("moving_fixed", "ddqn")], study[("moving_fixed", "aqrr")] = (
        study[("moving_fixed", "aqrr")],
        study[("moving_fixed", "ddqn")],
    )
    opt = Options(n_resamples=500, rules=QUICK)
    df = moving.leads(study, opt, family=("average_return",)).set_index(["scenario", "measure"])
    assert df.loc[("moving_fixed", "average_return"), "label"] == "trails"
    assert df.loc[("moving_fixed", "average_reward_per_step"), "label"] == "trails (exploratory)"
    assert int(df["family"].sum()) == 2
    assert moving.family_from_params({"family": ["average_return"]}) == ("average_return",)
    for bad in (None, {}, {"family": []}, {"family": ["speed"]}, {"family": "average_return"}):
        with pytest.raises(ConfigError, match="moving.family must be a non-empty list of average_reward"):
            moving.family_from_params(bad)


def _write(runs: Path, s: str, v: str, gain: float, ratio: float) -> None:
    d = RunDir(runs / s / v)
    d.write_episodes(_episodes(gain, np.random.default_rng(len(s) + len(v))))
    d.write_metrics({"wall_time_per_training_s": 1.0})
    d.write_stage({"train_s": 1.0, "eval_s": 0.5, "recording_s": 0.1})
    path = np.array([[2.0, 2.0], [12.0, 12.0], [23.0, 23.0]])
    held_out = SCENARIOS[s].eval_map_seeds(1)
    d.write_eval(_eval(ratio, s.startswith("moving"), held_out[0] if held_out else -1), [path] * SEEDS)


def test_the_report_has_the_moving_scenarios_tables_and_section(tmp_path):
    runs = tmp_path / "runs"
    for s in ("fixed", "moving_fixed"):
        gain, aq_ratio, base_ratio = GAINS[s]
        _write(runs, s, "ddqn", 0.0, base_ratio)
        _write(runs, s, "aqrr", gain, aq_ratio)
    out = tmp_path / "reports"
    text = report.write_reproduction_report(
        runs, out, Options(n_resamples=50, rules=QUICK), render=False
    ).read_text()
    # Its table beside Table 2, without a paper column.
    assert (
        "### moving_fixed scenario (the fixed map with three of its circles patrolling; the paper has" in text
    )
    assert "(paper)" not in (out / "tables" / "table_moving_fixed.md").read_text()
    # The paper's claims stay on the paper's scenarios; the moving scenario has its own section and line.
    claims = pd.read_csv(out / "tables" / "claims.csv")
    assert not claims["claim"].str.contains("moving").any()
    assert "## 7. Moving obstacles: does AQRR-DDQN's lead hold?" in text
    assert "- Moving obstacles (the paper's future work; section 7): AQRR-DDQN minus DDQN" in text
    leads = pd.read_csv(out / "tables" / "moving_leads.csv").set_index("measure")
    assert leads.loc["average_return", "lead"] == pytest.approx(1.0, abs=0.01)
    assert leads.loc["average_return", "still_lead"] == pytest.approx(0.5, abs=0.01)
    # Greedy evaluation: the time-aware ratio on the moving scenario only.
    ev = pd.read_csv(out / "tables" / "greedy_evaluation.csv").set_index(["scenario", "variant"])
    assert ev.loc[("moving_fixed", "aqrr"), "time_ratio_median"] == pytest.approx(1.1)
    assert np.isnan(ev.loc[("fixed", "aqrr"), "time_ratio_median"])
    assert (out / "figures" / "paths_moving_fixed.png").exists()
    assert "the circles move on the `step` timeline, with the robots of each variant's first 10 seeds" in text
    # The ablation has its rows; the pooled rows stay the paper's scenarios'.
    abl = pd.read_csv(out / "tables" / "ablation.csv")
    assert set(abl["scenario"]) == {"fixed", "moving_fixed", "both"}
