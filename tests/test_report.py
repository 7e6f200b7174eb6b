"""The report's metrics on hand-made runs: last-10 means, the paper's tables, claims computed from numbers,
and a whole report of a tiny study whose scenario and variant are registered only for the test."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from aqrr.evaluation.summary import per_training
from aqrr.learning import variants
from aqrr.learning.rundir import RunDir
from aqrr.study import verdicts
from aqrr.study.options import Options
from aqrr.study.reproduction import claims, report, summary, tables
from aqrr.world.scenarios import SCENARIOS, study_scenarios

REPO = Path(__file__).resolve().parents[1]
QUICK = verdicts.Rules.from_params_file(REPO / "params.yaml", min_tail=1, resamples=2000)


def _episodes(seeds: int, episodes: int, ret, steps) -> pd.DataFrame:
    rows = [
        {
            "seed": s,
            "episode": e,
            "return": ret(s, e),
            "steps": steps(s, e),
            "success": True,
            "collision": False,
            "epsilon": 0.5,
        }
        for s in range(seeds)
        for e in range(episodes)
    ]
    return pd.DataFrame(rows)


def test_per_training_uses_last_episodes_only():
    # Episodes 0..9 have return 0 and 100 steps; episodes 10..19 return 2*(seed+1) in 10 steps.
    ep = _episodes(3, 20, lambda s, e: 0.0 if e < 10 else 2.0 * (s + 1), lambda s, e: 100 if e < 10 else 10)
    pt = per_training(ep.sample(frac=1.0, random_state=0), last=10)  # order must not matter
    np.testing.assert_allclose(pt["average_return"], [2.0, 4.0, 6.0])
    np.testing.assert_allclose(pt["average_steps"], [10.0, 10.0, 10.0])
    np.testing.assert_allclose(pt["average_reward_per_step"], [0.2, 0.4, 0.6])
    np.testing.assert_allclose(pt["return_std"], 0.0)


def test_reward_per_step_is_mean_of_ratios():
    # Two last episodes: 1/1 and 9/9 -> mean of ratios 1.0 (mean return / mean steps would also be 1.0),
    # 1/1 and 9/3 -> (1 + 3) / 2 = 2.0, not 10 / 4 = 2.5.
    ep = _episodes(1, 2, lambda s, e: [1.0, 9.0][e], lambda s, e: [1, 3][e])
    assert per_training(ep, last=2)["average_reward_per_step"].iloc[0] == pytest.approx(2.0)


def test_paper_tables_and_consistency():
    paper = tables.paper_tables()
    assert len(paper) == 2 * 4 * 4
    assert set(paper.variant) == set(variants.paper_variants())  # keyed by preset name, not display label
    hit = paper[(paper.scenario == "fixed") & (paper.metric == "average_return") & (paper.variant == "aqrr")]
    assert hit.value.iloc[0] == 9.337
    assert "8 columns" in tables.paper_consistency(paper)


def test_eval_round_trip(tmp_path):
    table = pd.DataFrame({"seed": [0, 1], "map_seed": [-1, -1], "optimality_ratio": [1.1, np.nan]})
    paths = [np.zeros((3, 2)), np.arange(10.0).reshape(5, 2)]
    RunDir(tmp_path).write_eval(table, paths)
    t, p = RunDir(tmp_path).read_eval()
    pd.testing.assert_frame_equal(t, table)
    assert [x.tolist() for x in p] == [x.tolist() for x in paths]
    with pytest.raises(ValueError, match="paths"):
        RunDir(tmp_path).write_eval(table, paths[:1])


def _study(aqrr_gain: float) -> dict:
    rng = np.random.default_rng(0)
    study = {}
    for s in study_scenarios():
        for v in variants.study_variants():
            gain = aqrr_gain if v == "aqrr" else 0.0
            noise = rng.normal(0, 0.01, (30, 12))
            ep = _episodes(30, 12, lambda a, e, g=gain, n=noise: 5.0 + g + n[a, e], lambda a, e: 50)
            time_s = 1.0 if v == "aqrr" else 2.0
            study[(s, v)] = report.Run(s, v, Path("."), {}, {"wall_time_per_training_s": time_s}, ep)
    return study


def test_claims_follow_the_numbers():
    margins = yaml.safe_load((REPO / "params.yaml").read_text())["verdicts"]["margins"]
    rules = verdicts.Rules(min_tail=1, resamples=2000, margins=margins)
    opt = Options(n_resamples=500, rules=rules)
    # 2000 resamples: the smallest p is 2 / 2001, small enough to survive Holm over the 28 claims with one.
    better = claims.claims(_study(aqrr_gain=1.0), Options(n_resamples=2000, rules=rules)).set_index("claim")
    verdict = better["verdict"]
    assert verdict["fixed: AQRR-DDQN has the highest average reward per step (Table 2)"] == "supported"
    # One batched wall-clock figure per variant cannot test per-training times, whichever is shorter.
    assert verdict["random: AQRR-DDQN has the shortest average time (Table 3)"] == "not testable here"
    assert verdict["fixed: AQRR-DDQN improves reward per step over DDQN"] == "supported"
    # 1/5 higher reward per step is a 20% improvement: the paper's 11.43% lies below our CI.
    size = "fixed: AQRR-DDQN improves it by about 11.43% (the paper's figure)"
    assert verdict[size] == "direction reproduced, size not reproduced"
    assert better.loc[size, "label"].startswith(verdict[size] + " (paper 11.43%, ours +20.0% [")
    # The paper's own Table 2 gives 0.105 / 0.093 - 1 = 12.90%, not its text's 11.43%.
    assert better.loc[size, "evidence"].endswith("(ours larger); its Tables 2/3 give 12.90%, outside it")
    assert better.loc[size, "unpaired"].startswith("unpaired 20.")
    assert better.loc[size, "survives_holm"] == "yes"  # every resample on one side: 28 x 2 / 2001 < 0.05
    # Every episode succeeds in 50 steps for every variant: equal steps, shown (every difference is 0).
    assert verdict["fixed: AQRR-DDQN has the fewest average steps (Table 2)"] == "equivalent"
    assert better.loc["fixed: AQRR-DDQN has the fewest average steps (Table 2)", "survives_holm"] == "yes"
    # Clearly worse: the other way, significantly.
    worse = claims.claims(_study(aqrr_gain=-1.0), opt).set_index("claim")["verdict"]
    assert worse["fixed: AQRR-DDQN has the highest average reward per step (Table 2)"] == "contradicted"
    assert worse["random: AQRR-DDQN improves reward per step over DDQN"] == "contradicted"
    # A hair worse, within the noise: the paired CI contains no effect, and the TOST places it well
    # inside the margins (0.01 in reward per step, 5 points of %).
    tie = claims.claims(_study(aqrr_gain=-0.0005), opt).set_index("claim")["verdict"]
    assert tie["fixed: AQRR-DDQN has the highest average reward per step (Table 2)"] == "equivalent"
    assert tie["fixed: AQRR-DDQN improves reward per step over DDQN"] == "equivalent"


def test_ablation_and_improvement_tables():
    opt = Options(n_resamples=300)
    study = _study(aqrr_gain=1.0)
    imp = tables.improvement(study, opt).set_index(["scenario", "variant"])
    assert imp.loc[("fixed", "aqrr"), "ours_pct"] == pytest.approx(20.0, abs=0.5)
    assert imp.loc[("fixed", "ms_ddqn"), "paper_pct"] == 5.38
    abl = tables.ablation(study, opt).set_index(["scenario", "variant"])
    assert abl.loc[("both", "aqrr"), "p_better_than_ddqn"].value == 1.0
    assert np.isnan(abl.loc[("fixed", "ddqn"), "p_better_than_ddqn"].value)  # not against itself
    assert np.isnan(abl.loc[("both", "aqrr"), "iqm_reward_per_step"].value)  # two scales: not pooled
    assert abl.loc[("fixed", "aqrr"), "iqm_reward_per_step"].value == pytest.approx(0.12, abs=1e-3)
    assert imp.loc[("fixed", "aqrr"), "paper_pct_from_tables"] == pytest.approx(100 * (0.105 / 0.093 - 1))
    assert imp.loc[("random", "ms_ddqn"), "paper_pct_from_tables"] == pytest.approx(100 * (0.148 / 0.143 - 1))


def test_summary_says_where_ours_and_the_papers_part():
    opt = Options(n_resamples=300)
    study = _study(aqrr_gain=1.0)
    results = {s: tables.paper_comparison(study, s, opt) for s in study_scenarios()}
    lines = summary.summary(results, tables.ablation(study, opt))
    # Every return of ours is 5 (+1 for AQRR) per 10-episode mean against the paper's 8.85 to 9.52: all 8
    # paper values lie above our CIs. Steps: ours 50 against the paper's 60.63 to 94.66, all above too, the
    # literal figure and the one over successful episodes alike (every episode succeeds here).
    assert lines[0].startswith("- Average return: the paper's value lies outside our 95% CI in 8 of 8")
    assert "(ours higher in 0, lower in 8)" in lines[0]
    assert lines[1].startswith("- Average steps (all last episodes, Formula 14):")
    assert "(ours higher in 0, lower in 8)" in lines[1]
    assert lines[2].startswith("- Average steps (last episodes that reached the goal), against the paper's")
    assert lines[2].endswith("; 0 of 240 trainings have no successful last episode.")
    # Reward per step: ours 0.1 (0.12 for AQRR) against the paper's 0.093 to 0.156; 0.1 is above the fixed
    # map's 0.093 to 0.099 and below the random maps' 0.143 to 0.151; AQRR's 0.12 is above 0.105 and below
    # 0.156.
    assert "(ours higher in 4, lower in 4)" in lines[3]
    assert lines[4].startswith(
        "- Success rate over the same last episodes (the paper gives none): 100% to 100%"
    )
    assert lines[5].startswith("- Average time: not testable here (")
    # Ablation: the single switches equal DDQN up to noise; AQRR is the best, higher by its paired CI.
    assert lines[6].startswith("- fixed, ablation: the best single switch by mean reward per step is")
    assert (
        "AQRR-DDQN +0.020 [+0.020, +0.020] (30 pairs), P(better) 1.000 [1.000, 1.000], above 1/2" in lines[6]
    )
    assert "below 1/2" not in lines[6]


def test_greedy_evaluation_gives_the_ratio_to_the_goal_centre_and_to_the_goal_disc():
    from aqrr.world.env import GOAL_RADIUS

    # Two trainings on two maps (shortest paths 10.6 and 20.6 m to the centre, 10 and 20 to the disc);
    # training 1 fails on the second map, so only three episodes count.
    ev = pd.DataFrame(
        {
            "seed": [0, 0, 1, 1],
            "map_seed": [5, 6, 5, 6],
            "success": [True, True, True, False],
            "collision": [False, False, False, True],
            "path_length": [11.0, 24.0, 12.0, 7.0],
            "shortest_path": [10.0 + GOAL_RADIUS, 20.0 + GOAL_RADIUS, 10.0 + GOAL_RADIUS, 20.0 + GOAL_RADIUS],
        }
    )
    ev["optimality_ratio"] = np.where(ev["success"], ev["path_length"] / ev["shortest_path"], np.nan)
    np.testing.assert_allclose(tables.goal_disc_ratio(ev), [1.1, 1.2, 1.2, np.nan])
    study = {
        ("random", "ddqn"): report.Run(
            "random", "ddqn", Path("."), {}, {}, _episodes(2, 1, *[lambda a, e: 1] * 2), ev
        )
    }
    row = tables.greedy_evaluation(study, Options(n_resamples=200)).iloc[0]
    assert (row["maps"], row["episodes"]) == (2, 4)
    assert row["success_rate"].value == 0.75 and row["collision_rate"].value == 0.25
    assert row["disc_ratio_median"].value == pytest.approx(1.2)  # median of 1.1, 1.2, 1.2
    assert row["ratio_median"].value == pytest.approx(12.0 / 10.6)  # median of 11/10.6, 24/20.6, 12/10.6
    assert row["disc_ratio_median"].value > row["ratio_median"].value


def _write_run(runs: Path, scenario: str, variant: str, gain: float, one_map: bool = True) -> None:
    """A run directory as the train notebook leaves it: two trainings of 12 episodes, greedily evaluated."""
    rng = np.random.default_rng(len(scenario) + len(variant))
    noise = rng.normal(0, 0.01, (2, 12))
    d = RunDir(runs / scenario / variant)
    d.write_config({"scenario": scenario, "variant": variant})
    d.write_episodes(_episodes(2, 12, lambda a, e: 5.0 + gain + noise[a, e], lambda a, e: 50))
    d.write_metrics({"wall_time_per_training_s": 2.0 - gain})
    d.write_stage({"train_s": 1.0, "eval_s": 0.5, "recording_s": 0.1})
    map_seed = -1 if one_map else 7
    path = np.array([[2.0, 2.0], [12.0, 12.0], [23.0, 23.0]])
    d.write_eval(
        pd.DataFrame(
            {
                "seed": [0, 1],
                "map_seed": [map_seed, map_seed],
                "success": [True, True],
                "collision": [False, False],
                "path_length": [30.5, 31.0],
                "shortest_path": [30.0, 30.0],
                "optimality_ratio": [30.5 / 30.0, 31.0 / 30.0],
            }
        ),
        [path, path],
    )


def test_a_scenario_and_a_variant_registered_later_appear_in_the_report(tmp_path, monkeypatch):
    from aqrr.learning.config import Config
    from aqrr.learning.variants import VARIANTS, Variant
    from aqrr.world import maps
    from aqrr.world.scenarios import Scenario

    maze = Scenario("maze", "a maze", lambda _seed: maps.FIXED_MAP, draws_map_seeds=False, held_out_base=None)
    monkeypatch.setitem(SCENARIOS, "maze", maze)
    monkeypatch.setitem(VARIANTS, "wide", Variant("wide", Config(), "wide net", "C7", "ablation"))
    runs = tmp_path / "runs"
    for s in ("fixed", "maze"):
        for v, gain in (("ddqn", 0.0), ("wide", 0.5), ("aqrr", 1.0)):
            _write_run(runs, s, v, gain)

    study = report.load_study(runs)
    # In registry order: the new variant after every other.
    assert list(study) == [(s, v) for s in ("fixed", "maze") for v in ("ddqn", "aqrr", "wide")]
    readme = report.write_reproduction_report(
        runs, tmp_path / "reports", Options(n_resamples=50, rules=QUICK), render=False
    )
    out = tmp_path / "reports"

    # Its own results table, with our columns and none of the paper's (the paper has no table of it).
    md = (out / "tables" / "table_maze.md").read_text()
    assert "AQRR-DDQN (ours)" in md and "(paper)" not in md
    assert "AQRR-DDQN (paper)" in (out / "tables" / "table2_fixed.md").read_text()
    results = pd.read_csv(out / "tables" / "table_maze.csv")
    assert results["paper"].isna().all() and results["ours"].notna().any()
    # The new variant is in the ablation, on both scenarios and pooled.
    abl = pd.read_csv(out / "tables" / "ablation.csv").set_index(["scenario", "variant"])
    for s in ("fixed", "maze", tables.POOLED):
        assert abl.loc[(s, "wide"), "p_better_than_ddqn"] == 1.0
    assert abl.loc[("maze", "aqrr"), "average_reward_per_step"] == pytest.approx(0.12, abs=1e-3)
    imp = pd.read_csv(out / "tables" / "improvement_over_ddqn.csv").set_index(["scenario", "variant"])
    assert imp.loc[("maze", "aqrr"), "ours_pct"] == pytest.approx(20.0, abs=0.5)
    assert np.isnan(imp.loc[("maze", "aqrr"), "paper_pct"])
    ev = pd.read_csv(out / "tables" / "greedy_evaluation.csv")
    assert list(zip(ev.scenario, ev.variant, strict=True)) == list(study)
    verdicts = pd.read_csv(out / "tables" / "claims.csv").set_index("claim")["verdict"]
    # The paper's claims are checked on the scenarios of its tables only, not on one it never ran.
    assert not any(c.startswith("maze:") for c in verdicts.index)
    # Two seeds, AQRR-DDQN's reward per step 0.02 above DDQN's on both: every paired resample is above 0.
    assert verdicts["fixed: AQRR-DDQN has the highest average reward per step (Table 2)"] == "supported"
    # Its figures, and README.md showing all of it.
    for name in ("learning_curves", "learning_curves_ablation", "paths"):
        assert (out / "figures" / f"{name}_maze.png").exists()
    assert (out / "figures" / "paths_maze_all_seeds.png").exists()
    text = readme.read_text()
    assert "### Table 2: fixed scenario" in text and "### maze scenario" in text
    assert "Greedy paths on the maze map (training seed 0, fixed in advance, and all seeds):" in text
    assert "![paths_maze_all_seeds](figures/paths_maze_all_seeds.png)" in text
    assert "held-out random maps (as Fig. 10; training seed 0):\n\n(no data)" in text  # no random runs
    assert "| maze       | wide      |" in text
    assert "the mean over the paper's two scenarios" in text
