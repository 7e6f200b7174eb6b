"""Closed-form checks of the report's verdicts and the measures they rest on: each verdict category on a
tiny hand-made comparison whose verdict is known, the success-conditioned steps, the time analogue, the Holm
correction, the detour bins, and three of the committed report's numbers against the committed metrics."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from aqrr.errors import ConfigError
from aqrr.evaluation import summary
from aqrr.learning import variants
from aqrr.study import paired, stats, trainings, verdicts
from aqrr.study.options import Options
from aqrr.study.reproduction import claims, difficulty, report, tables
from aqrr.world import maps
from aqrr.world.scenarios import SCENARIOS, Scenario, study_scenarios

REPO = Path(__file__).resolve().parents[1]
MARGINS = yaml.safe_load((REPO / "params.yaml").read_text())["verdicts"]["margins"]
# One resample in the tail at a Holm threshold, so that a family's tests stay quick here.
OPT = Options(n_resamples=999, rules=verdicts.Rules(min_tail=1, resamples=999, margins=MARGINS))
FAMILY = verdicts.Rules(min_tail=1, resamples=2000, margins=MARGINS)
N = 20  # seeds of the hand-made comparisons


def _series(values) -> pd.Series:
    return pd.Series(np.asarray(values, dtype=float), index=pd.RangeIndex(len(values), name="seed"))


def _base() -> pd.Series:
    # Seeds differ a lot from one another; a paired comparison must not see that spread.
    return _series(10 + 5 * np.sin(np.arange(N)))


def _plus_minus(scale: float) -> np.ndarray:
    return scale * np.where(np.arange(N) % 2 == 0, 1.0, -1.0)  # mean exactly 0


# --- the direction verdicts --------------------------------------------------------------------------


def test_supported_when_every_paired_ci_is_on_the_papers_side():
    y = _base()
    c = claims.compare(y + 1, {"ddqn": y, "ms_ddqn": y - 2}, higher=True, opt=OPT, metric="average_return")
    assert c["verdict"] == "supported"
    # Constant differences: every resample on one side, p = 2 / (1 + 999) for both, and the claim's p is the
    # larger of the two (each comparison must hold).
    assert c["p_value"] == pytest.approx(2 / 1000)
    assert "+1.000 [+1.000, +1.000] (20 pairs)" in c["evidence"]


def test_contradicted_when_some_paired_ci_is_on_the_other_side():
    y = _base()
    c = claims.compare(
        y - 1, {"ddqn": y, "ms_ddqn": y + _plus_minus(1)}, higher=True, opt=OPT, metric="average_return"
    )
    assert c["verdict"] == "contradicted"
    assert c["p_value"] == pytest.approx(2 / 1000)  # the smallest among those pointing the other way
    # Lower is better: fewer steps by 1 everywhere is the paper's way.
    assert (
        claims.compare(y - 1, {"ddqn": y}, higher=False, opt=OPT, metric="average_return")["verdict"]
        == "supported"
    )


def test_equivalent_or_inconclusive_when_every_paired_ci_contains_zero():
    # Per-seed differences +1, -1, +1, ...: their mean is 0 and the bootstrap of it is symmetric about 0,
    # so the percentile CI (about ±0.45) contains 0. Whether that is equivalence is the TOST's to say:
    # within the return's margin of ±1 it is, within the optimality ratio's ±0.03 it is not.
    y = _base()
    c = claims.compare(y + _plus_minus(1), {"ddqn": y}, higher=True, opt=OPT, metric="average_return")
    assert c["verdict"] == "equivalent" and c["p_value"] < 0.05
    c = claims.compare(y + _plus_minus(1), {"ddqn": y}, higher=True, opt=OPT, metric="greedy_optimality")
    assert c["verdict"] == "inconclusive"
    # A resampled mean is (2k - 20) / 20 for k ~ Binomial(20, 1/2) plus rounding: p is about twice
    # P(k <= 10) = 2 x 0.588, capped at 1, or twice P(k < 10) = 0.82 where rounding puts the ties above 0.
    assert c["p_value"] > 0.8
    assert c["unpaired"].startswith("P(better than DDQN) = 0.")


def test_partly_supported_when_some_cis_are_on_the_papers_side_and_the_rest_contain_zero():
    y = _base()
    c = claims.compare(
        y + 1, {"ddqn": y, "ms_ddqn": y + 1 + _plus_minus(1)}, higher=True, opt=OPT, metric="average_return"
    )
    assert c["verdict"] == "partly supported"
    assert c["p_value"] > 0.8  # the largest: the ms_ddqn comparison's, which decides nothing


def test_not_testable_with_fewer_than_two_pairs():
    # No training of the target has a value (no successful last episode): nothing to pair.
    y = _base()
    c = claims.compare(_series([np.nan] * N), {"ddqn": y}, higher=False, opt=OPT, metric="average_return")
    assert c["verdict"] == "not testable here" and np.isnan(c["p_value"])


def test_pairs_drop_seeds_without_a_value_in_either_variant():
    x = _series([1.0, np.nan, 3.0, 4.0])
    y = pd.Series([0.0, 0.0, np.nan, 1.0, 9.0], index=pd.Index([0, 1, 2, 3, 7], name="seed"))
    a, b = paired.pairs(x, y)
    assert a.tolist() == [1.0, 4.0] and b.tolist() == [0.0, 1.0]  # seeds 0 and 3
    assert paired.difference(x, y, n_resamples=99).est.n == 2


# --- the size verdicts -------------------------------------------------------------------------------


def _ratio(x_over_y) -> paired.Paired:
    y = _base()
    return paired.ratio_pct(y * x_over_y, y, **OPT.boot)


def test_size_verdicts_of_a_constant_improvement():
    # x = 1.2 y on every seed: the paired ratio is 20% on every resample, CI [20, 20].
    pair = _ratio(1.2)
    assert (pair.est.value, pair.est.low, pair.est.high) == pytest.approx((20.0, 20.0, 20.0))
    reproduced = "direction reproduced, size not reproduced"
    assert claims.size_verdict(pair, 11.43) == (reproduced, pytest.approx(2 / 1000))  # ours larger
    assert claims.size_verdict(pair, 20.0)[0] == "supported"  # the figure is inside the CI
    assert claims.size_verdict(pair, 30.0)[0] == reproduced  # ours smaller, though positive
    assert claims.size_verdict(_ratio(0.9), 5.0)[0] == "contradicted"


def test_size_verdicts_of_a_noisy_improvement():
    # Ratios 1.5 and 0.6 on alternate seeds (y constant): mean 1.05, resampled means 0.6 + 0.9 k / 20 for
    # k ~ Binomial(20, 1/2) heads, so the 95% CI spans about -13% to +23%: it holds 0 and 5.38 both.
    y = _series(np.ones(N))
    x = _series(np.where(np.arange(N) % 2 == 0, 1.5, 0.6))
    wide = paired.ratio_pct(x, y, **OPT.boot)
    assert wide.est.low < 0 < 5.38 < wide.est.high
    assert claims.size_verdict(wide, 5.38)[0] == "inconclusive"
    # Ratios 1.01 and 0.99: the CI stays within about +-0.5%, holding 0 and excluding the paper's 5%.
    narrow = paired.ratio_pct(_series(1 + _plus_minus(0.01)), y, **OPT.boot)
    assert claims.size_verdict(narrow, 5.0)[0] == "not supported"


def _study(aqrr_gain: float) -> dict:
    """Every study variant on every study scenario: 30 trainings of 12 episodes, each a success in 50 steps
    with return 5 (+ aqrr_gain for the method) and a little noise; the method's time is the shortest."""
    rng = np.random.default_rng(0)
    study = {}
    for s in study_scenarios():
        for v in variants.study_variants():
            gain = aqrr_gain if v == variants.method() else 0.0
            ret = 5.0 + gain + rng.normal(0, 0.01, (30, 12))
            ep = pd.DataFrame(
                {"seed": np.repeat(np.arange(30), 12), "episode": np.tile(np.arange(12), 30)}
            ).assign(**{"return": ret.ravel(), "steps": 50, "success": True})
            metrics = {"wall_time_per_training_s": 1.0 if v == variants.method() else 2.0}
            study[(s, v)] = report.Run(s, v, Path("."), {}, metrics, ep)
    return study


def test_the_time_claims_are_not_testable_here_and_their_analogue_is():
    cl = claims.claims(_study(aqrr_gain=1.0), Options(n_resamples=200, rules=FAMILY)).set_index("claim")
    time_rows = cl[cl.index.str.contains("shortest average time \\(|shortens the average time")]
    assert len(time_rows) == 4 and set(time_rows.verdict) == {"not testable here"}
    assert time_rows.evidence.str.contains("one batched wall-clock figure per variant").all()
    assert time_rows.p_value.isna().all() and set(time_rows.survives_holm) == {"n/a"}
    # Every training of every variant reaches the goal in its first 5 episodes: the analogue's difference
    # is 0 on every seed.
    analogue = cl.loc[[c for c in cl.index if "consecutive episodes" in c]]
    assert len(analogue) == 4 and set(analogue.verdict) == {"equivalent"}


# --- the measures ------------------------------------------------------------------------------------


def _episodes(outcomes: dict[int, list[tuple[bool, int]]]) -> pd.DataFrame:
    rows = [
        {"seed": s, "episode": e, "return": 10.0 if ok else -1.0, "steps": n, "success": ok}
        for s, eps in outcomes.items()
        for e, (ok, n) in enumerate(eps)
    ]
    return pd.DataFrame(rows).sample(frac=1.0, random_state=1)  # order must not matter


def test_success_conditioned_steps():
    # Seed 0, last 4 episodes: successes in 80 and 60 steps, collisions after 10 and 30: literal mean 45,
    # success steps 70, success rate 1/2. Seed 1: no success in its last 4 -> no success-steps value.
    ep = _episodes(
        {
            0: [(True, 999), (True, 80), (False, 10), (True, 60), (False, 30)],
            1: [(True, 50), (False, 5), (False, 7), (False, 9), (False, 11)],
        }
    )
    pt = trainings.per_training(ep, last=4)
    assert pt.loc[0, "average_steps"] == 45.0 and pt.loc[0, "success_steps"] == 70.0
    assert pt.loc[0, "success"] == 0.5 and pt.loc[0, "successes"] == 2
    assert np.isnan(pt.loc[1, "success_steps"]) and pt.loc[1, "successes"] == 0
    # The existing columns are summary.per_training's, value for value.
    old = summary.per_training(ep, last=4)
    pd.testing.assert_frame_equal(pt[list(old.columns)], old)
    # Table 2's cell counts the trainings with a value: one here, kept without an interval.
    run = report.Run("fixed", variants.BASELINE, Path("."), {}, {"wall_time_per_training_s": 1.0}, ep)
    t2 = tables.paper_comparison({("fixed", variants.BASELINE): run}, "fixed", Options(last=4))
    row = t2.set_index(["metric", "variant"]).loc[("success_steps", variants.BASELINE)]
    assert (row["ours"], row["n"]) == (70.0, 1) and np.isnan(row["ci_low"]) and np.isnan(row["paper"])
    assert "70.000 (n = 1)" in tables.paper_comparison_markdown(t2)


def test_episodes_to_streak():
    s = [False, True, True, True, True, False, True, True, True, True, True, True]
    assert trainings.episodes_to_streak(s, 5) == (11, False)  # the run of 5 ends at the 11th episode
    assert trainings.episodes_to_streak([True] * 5, 5) == (5, False)
    assert trainings.episodes_to_streak([True, True, False] * 4, 5) == (12, True)  # censored at 12
    assert trainings.episodes_to_streak([True] * 3, 5) == (3, True)
    ep = _episodes({0: [(ok, 10) for ok in s], 1: [(False, 10)] * 12})
    pt = trainings.per_training(ep, last=4)
    assert pt["episodes_to_streak"].tolist() == [11.0, 12.0]
    assert pt["streak_censored"].tolist() == [False, True]


# --- multiplicity ------------------------------------------------------------------------------------


def test_holm_by_hand():
    # m = 4 p-values (NaN is no test): sorted 0.005, 0.01, 0.03, 0.04 -> x4, x3, x2, x1 = 0.02, 0.03,
    # 0.06, 0.04 -> running maximum 0.02, 0.03, 0.06, 0.06.
    adj = paired.holm([0.01, 0.04, 0.03, np.nan, 0.005])
    np.testing.assert_allclose(adj, [0.03, 0.06, 0.06, np.nan, 0.02])
    assert paired.holm([0.9, 0.8]).tolist() == [1.0, 1.0]  # 2 x 0.8 capped at 1, then the running max
    assert paired.holm([0.5]).tolist() == [0.5] and np.isnan(paired.holm([np.nan])).all()


def test_bootstrap_p_by_hand():
    # [-1, 1, 2, 3] against 0: at or below 0 one of 4 -> (1 + 1) / 5, at or above 3 -> (1 + 3) / 5.
    assert paired.bootstrap_p(np.array([-1.0, 1.0, 2.0, 3.0]), 0.0) == pytest.approx(2 * 2 / 5)
    assert paired.bootstrap_p(np.ones(9), 0.0) == pytest.approx(2 * 1 / 10)
    assert paired.bootstrap_p(np.zeros(9), 0.0) == 1.0  # all on the null: both shares 1, capped


def test_claims_table_marks_which_verdicts_survive_holm():
    # 1,200 resamples: the smallest p is 2 / 1201, and 28 of them stay below 0.05 after Holm.
    rules = verdicts.Rules(min_tail=1, resamples=1200, margins=MARGINS)
    cl = claims.claims(_study(aqrr_gain=1.0), Options(n_resamples=200, rules=rules))
    tested = cl["p_value"].notna()
    np.testing.assert_allclose(cl.loc[tested, "holm_p"], paired.holm(cl.loc[tested, "p_value"]))
    rejecting = cl["verdict"].isin(claims.REJECTING) & tested
    assert set(cl.loc[~rejecting, "survives_holm"]) == {"n/a"}
    assert int(tested.sum()) == 28 and "yes" in set(cl.loc[rejecting, "survives_holm"])
    # Too few resamples for the family: a p at its Holm threshold would rest on a handful of them.
    with pytest.raises(ConfigError, match="too few for a family of 28 tests"):
        claims.claims(
            _study(aqrr_gain=1.0),
            Options(n_resamples=200, rules=verdicts.Rules(margins=MARGINS, resamples=1000)),
        )


# --- greedy evaluation by detour ---------------------------------------------------------------------


def test_detour_bins():
    d = pd.Series([1.0, 1.005, 1.01, 1.02, 1.03, 1.2])
    labels = difficulty.bin_labels()
    assert labels == ["< 1.01", "1.01-1.03", ">= 1.03"]
    assert difficulty.detour_bins(d).tolist() == [labels[0]] * 2 + [labels[1]] * 2 + [labels[2]] * 2


def _line_map(seed):
    # Start (2, 2); goal 10 m straight up: a straight line of exactly 10 m on every map.
    return maps.Map(np.zeros((0, 3)), np.array([2.0, 2.0]), np.array([2.0, 12.0]), 0.0)


def _eval(success: list[list[bool]], shortest: list[float]) -> pd.DataFrame:
    rows = [
        {
            "seed": s,
            "map_seed": m,
            "success": ok,
            "collision": not ok,
            "path_length": 1.1 * shortest[m],
            "shortest_path": shortest[m],
            "optimality_ratio": 1.1 if ok else np.nan,
        }
        for s, row in enumerate(success)
        for m, ok in enumerate(row)
    ]
    return pd.DataFrame(rows)


def test_greedy_by_detour_pairs_the_method_with_the_baseline_per_bin(monkeypatch):
    # Three maps of detour 1.0, 1.02 and 1.5; the method succeeds everywhere, the baseline fails on the
    # hardest map with every seed and on the middle one with seed 0 only.
    lined = Scenario("lined", "lines", _line_map, draws_map_seeds=True, held_out_base=0)
    monkeypatch.setitem(SCENARIOS, "lined", lined)
    shortest = [10.0, 10.2, 15.0]
    aq, base = variants.method(), variants.BASELINE
    ep = pd.DataFrame({"seed": [0, 1, 2], "episode": 0, "return": 1.0, "steps": 1, "success": True})
    base_success = [[True, False, False], [True, True, False], [True, False, False]]
    study = {
        ("lined", aq): report.Run("lined", aq, Path("."), {}, {}, ep, _eval([[True] * 3] * 3, shortest)),
        ("lined", base): report.Run("lined", base, Path("."), {}, {}, ep, _eval(base_success, shortest)),
    }
    summary = difficulty.detour_summary(study).iloc[0]
    assert summary["maps"] == 3 and summary["mean_detour"] == pytest.approx((1.0 + 1.02 + 1.5) / 3)
    assert summary["unblocked_share"] == pytest.approx(1 / 3)
    per, diffs = difficulty.greedy_by_detour(study, Options(n_resamples=200))
    diffs = diffs.set_index("detour")
    # Bin by bin: the success-rate differences per seed are (0, 0, 0), (1, 0, 1) and (1, 1, 1).
    assert diffs.loc["< 1.01", "success_rate_diff"].value == 0.0
    assert diffs.loc["1.01-1.03", "success_rate_diff"].value == pytest.approx(2 / 3)
    hard = diffs.loc[">= 1.03", "success_rate_diff"]
    assert (hard.value, hard.low, hard.high, hard.n) == (1.0, 1.0, 1.0, 3)
    # No baseline success on the hardest map: its ratio difference has no pairs.
    assert diffs.loc[">= 1.03", "ratio_median_diff_n"] == 0
    rates = per.set_index(["detour", "variant"])["success_rate"]
    assert rates[(">= 1.03", base)].value == 0.0 and rates[(">= 1.03", aq)].value == 1.0


# --- the committed report's numbers ------------------------------------------------------------------


def _metric(scenario: str, variant: str, key: str) -> float:
    return json.loads((REPO / "metrics" / f"{scenario}-{variant}.json").read_text())[key]


def test_three_committed_numbers_match_the_committed_metrics():
    # The train stages write metrics/*.json (means over seeds of summary.per_training); the report's tables
    # must keep giving those same means, whatever columns and rows they gain.
    t2 = pd.read_csv(REPO / "reports" / "tables" / "table2_fixed.csv").set_index(["metric", "variant"])
    assert t2.loc[("average_return", "aqrr"), "ours"] == pytest.approx(
        _metric("fixed", "aqrr", "last10_return")
    )
    t3 = pd.read_csv(REPO / "reports" / "tables" / "table3_random.csv").set_index(["metric", "variant"])
    assert t3.loc[("average_steps", "ddqn"), "ours"] == pytest.approx(
        _metric("random", "ddqn", "last10_steps")
    )
    abl = pd.read_csv(REPO / "reports" / "tables" / "ablation.csv").set_index(["scenario", "variant"])
    assert abl.loc[("fixed", "prio_only"), "average_reward_per_step"] == pytest.approx(
        _metric("fixed", "prio_only", "last10_reward_per_step")
    )
    # The printed digits, as the report shows them.
    assert f"{t2.loc[('average_return', 'aqrr'), 'ours']:.3f}" == "15.610"
    assert f"{t3.loc[('average_steps', 'ddqn'), 'ours']:.3f}" == "54.553"
    assert f"{abl.loc[('fixed', 'prio_only'), 'average_reward_per_step']:.3f}" == "0.109"


# --- equivalence and the two definitions of reward per step -----------------------------------------


def test_tost_p_by_hand():
    # Resamples -0.5, -0.25, 0, 0.25, 0.5 and a margin of 0.4: at or below -0.4 one of 5, at or above +0.4
    # one of 5, so both one-sided p are (1 + 1) / 6 and the TOST p is 1/3; with a margin of 0.6 it is 1/6.
    pair = paired.Paired(stats.Estimate(0.0, -0.5, 0.5, 5), np.array([-0.5, -0.25, 0.0, 0.25, 0.5]))
    assert pair.tost_p(0.4) == pytest.approx(2 / 6) and pair.tost_p(0.6) == pytest.approx(1 / 6)
    assert verdicts.equality(pair, 0.6, alpha=0.2) == "equivalent"
    assert verdicts.equality(pair, 0.4, alpha=0.2) == "inconclusive"  # the CI holds 0: not "different"


def _two_variants(target: list[tuple[float, int, bool]], base: list[tuple[float, int, bool]]):
    """Per-training frames of two variants whose N seeds each end in the same last episodes."""
    frames = []
    for eps in (target, base):
        rows = [
            {"seed": s, "episode": e, "return": r, "steps": n, "success": ok}
            for s in range(N)
            for e, (r, n, ok) in enumerate(eps)
        ]
        ep = pd.DataFrame(rows)
        ep["return"] += 0.001 * ep["seed"] * (1 if eps is target else -1)  # a little seed-to-seed spread
        frames.append(trainings.per_training(ep, last=len(eps)))
    return frames


def test_a_hand_made_study_where_tost_says_equivalent_and_one_where_it_is_inconclusive():
    # Both variants end in ten 100-step successes of return 10 (± a thousandth per seed): equal, shown.
    same = [(10.0, 100, True)] * 10
    a, b = _two_variants(same, same)
    c = claims.compare(a["average_return"], {"ddqn": b["average_return"]}, True, OPT, "average_return")
    assert c["verdict"] == "equivalent"
    # Half the seeds a goal more, half a goal fewer: the mean difference is 0, its CI about ±5 in return,
    # wider than the ±1 margin: nothing is shown.
    y = _base()
    x = y + _plus_minus(10.0)
    c = claims.compare(x, {"ddqn": y}, True, OPT, "average_return")
    assert c["verdict"] == "inconclusive"


def test_the_two_reward_per_step_definitions_disagree_and_the_label_says_so():
    # The target: five successes (return 20 over 100 steps) and five early collisions (-1 over 2 steps).
    # Mean of per-episode ratios: (5 x 0.2 + 5 x -0.5) / 10 = -0.15; Σ return / Σ steps = 95 / 510 = 0.186.
    # The baseline: ten episodes of return 10 over 100 steps, 0.1 both ways.
    target = [(20.0, 100, True), (-1.0, 2, False)] * 5
    a, b = _two_variants(target, [(10.0, 100, True)] * 10)
    assert a["average_reward_per_step"].iloc[0] == pytest.approx(-0.15, abs=1e-3)
    assert a["reward_per_step_pooled"].iloc[0] == pytest.approx(95 / 510, abs=1e-3)
    claim = "x: AQRR-DDQN has the highest average reward per step"
    ratios = claims._compare_row(
        claim, a[claims.RPS], {"ddqn": b[claims.RPS]}, True, OPT, "AQRR-DDQN", claims.RPS
    )
    pooled = claims._compare_row(
        claim, a[claims.RPS_POOLED], {"ddqn": b[claims.RPS_POOLED]}, True, OPT, "AQRR-DDQN", claims.RPS_POOLED
    )
    row = claims._both_ways(ratios, pooled, "as the mean of per-episode ratios", "as Σ return / Σ steps")
    assert row["verdict"] == "contradicted"
    assert (
        row["label"]
        == "contradicted (as the mean of per-episode ratios only; as Σ return / Σ steps: supported)"
    )
    assert "as Σ return / Σ steps: DDQN +0.087" in row["evidence"]  # 0.186 - 0.100


def test_stability_rests_on_the_returns_of_successful_episodes():
    # Returns 10, 12 on successes and -1 on one failure: the mixed std is large, the successes' is 1.
    a, _ = _two_variants([(10.0, 100, True), (12.0, 100, True), (-1.0, 3, False)], [(10.0, 100, True)] * 3)
    assert a["success_return_std"].iloc[0] == pytest.approx(1.0)
    assert a["return_std"].iloc[0] > 5
    one, _ = _two_variants([(10.0, 100, True), (-1.0, 3, False)], [(10.0, 100, True)] * 2)
    assert one["success_return_std"].isna().all()  # fewer than two successes: no value


def test_bad_verdict_rules_are_one_line_naming_the_field():
    with pytest.raises(ConfigError, match=r"verdicts.alpha must be in \(0, 0.5\), got 0.7"):
        verdicts.Rules.from_params({"alpha": 0.7})
    with pytest.raises(ConfigError, match=r"verdicts.margins.success must be > 0, got -0.1"):
        verdicts.Rules.from_params({"margins": {"success": -0.1}})
    with pytest.raises(ConfigError, match="no equivalence margin declared for 'steps'"):
        verdicts.Rules.from_params({"margins": {"success": 0.1}}).margin("steps")
    rules = verdicts.Rules.from_params_file(REPO / "params.yaml")
    # The declared family sizes fit the declared resamples: 100 in the tail at each Holm threshold.
    rules.check_family(28)
    rules.check_family(15)
    assert rules.tail_at_threshold(28) >= rules.min_tail
