"""The sensitivity study: its questions' SPECs (aqrr.study.sensitivity.questions), the answers' tests on
per-training frames whose effects are known (aqrr.study.sensitivity.answers), and the pipeline's lists. The
report written from real cells is the smoke pipeline's (tests/test_smoke.py)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from aqrr.errors import ConfigError
from aqrr.learning import variants
from aqrr.study import verdicts
from aqrr.study.options import Options
from aqrr.study.sensitivity import answers, cells, questions, report
from aqrr.study.sensitivity.questions import QUESTIONS, REFERENCE, cell_of, primary_scenarios, spec, sweeps
from aqrr.sweep.spec import load_spec

REPO = Path(__file__).resolve().parent.parent
PARAMS = yaml.safe_load((REPO / "params.yaml").read_text())
SEEDS = 12
# The declared margins; one resample in the tail at a Holm threshold keeps the tests quick.
RULES = verdicts.Rules(min_tail=1, resamples=2000, margins=PARAMS["verdicts"]["margins"])


def _specs(tmp_path, params=PARAMS) -> dict[str, list]:
    out = {}
    for sw in sweeps():
        path = tmp_path / f"{sw}.yaml"
        path.write_text(yaml.safe_dump(spec(sw, params), sort_keys=False, allow_unicode=True))
        out[sw] = load_spec(path)
    return out


def test_the_pipeline_lists_every_sweep_and_the_report_reads_them_all():
    assert PARAMS["sensitivity"]["sweeps"] == list(sweeps())
    stage = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]["sensitivity"]
    assert {f"runs/sensitivity/{sw}" for sw in sweeps()} <= set(stage["deps"])
    assert set(answers.ANSWERS) == set(QUESTIONS)


def test_a_question_takes_a_moving_scenario_by_its_name(tmp_path, monkeypatch):
    import dataclasses

    horizon = dataclasses.replace(QUESTIONS["horizon"], scenarios=("fixed", "moving_random"))
    monkeypatch.setitem(QUESTIONS, "horizon", horizon)
    cells = _specs(tmp_path)["horizon"]
    on_moving = [c for c in cells if c.scenario == "moving_random"]
    assert len(on_moving) == len(horizon.arms)  # every arm, on its own held-out maps
    assert all(c.map_seeds()[0] == 2**33 and len(c.map_seeds()) == PARAMS["eval"]["maps"] for c in on_moving)


def test_every_sweep_spec_is_valid_and_every_arm_has_exactly_one_cell(tmp_path):
    specs = _specs(tmp_path)
    where = {(sw, c.name): c for sw, cs in specs.items() for c in cs}
    assert len(where) == sum(map(len, specs.values()))  # no cell twice
    n = PARAMS["sensitivity"]["seeds"]
    for q in QUESTIONS.values():
        for arm in q.arms:
            for s in filter(arm.on, q.scenarios):
                c = where[cell_of(q, arm, s)]
                assert (c.variant, c.scenario) == (arm.variant, s)
                assert c.seeds == tuple(range(PARAMS["sensitivity"][q.seeds]))  # 0..n-1 everywhere: paired
                assert c.config.episodes == PARAMS["sensitivity"]["episodes"] * arm.budget
                for k, v in arm.set.items():
                    assert getattr(c.config, k) == v
                # Table 1 under every cell, unless the arm changes it
                for k, v in PARAMS["config"].items():
                    if k not in arm.set and k != "eps_decay_episodes":
                        assert getattr(c.config, k) == v, (c.name, k)
                assert c.config.eps_decay_episodes == PARAMS["config"]["eps_decay_episodes"] * arm.budget
    # Reference cells are each variant at the protocol, shared by every question that shows it.
    ref = {c.name: c for c in specs[REFERENCE]}
    assert ref["fixed-ddqn"].config == variants.preset("ddqn").replace(**PARAMS["config"], episodes=100)
    assert (
        ref["random-ddqn"].seeds == tuple(range(n)) and ref["random-ddqn"].eval_maps == PARAMS["eval"]["maps"]
    )
    assert ref["fixed-ddqn"].eval_maps is None  # one map
    blocked = specs["blocked"]
    assert {c.variant for c in blocked if c.scenario == "blocked"} == set(variants.study_variants())
    assert {c.variant for c in blocked if c.scenario == "random"} == set(questions.BLOCKED_AGAINST)
    assert {len(c.seeds) for c in blocked} == {PARAMS["sensitivity"]["blocked_seeds"]}
    # A training two questions declare is trained once: the consistency question's paper target at
    # γ = 0.84 is the horizon question's redistribution at 0.84, DDQN at C = 25 is new.
    assert "fixed-redist_only-gamma=0.84" not in {c.name for c in specs["consistency"]}
    assert "fixed-redist_only-gamma=0.84-redistribution=consistent" in {c.name for c in specs["consistency"]}
    assert "fixed-ddqn-target_sync=25" in {c.name for c in specs["averaging"]}


def test_the_grid_is_the_issue_s():
    q = QUESTIONS
    assert [float(a.set.get("gamma", 0.6)) for a in q["horizon"].arms if a.variant == "ddqn"] == [
        0.6,
        0.75,
        0.84,
        0.9,
        0.95,
    ]
    assert {a.set.get("redistribution") for a in q["consistency"].arms if a.variant == "redist_only"} == {
        None,
        "consistent",
        "mixed",
    }
    lo = {a.variant: a.set for a in q["leave_one_out"].arms}
    assert (
        variants.preset("redist_select").avg_k == 1
        and variants.preset("redist_select").selection != "uniform"
    )
    assert variants.preset("redist_avg").avg_k == 5 and variants.preset("redist_avg").selection == "uniform"
    assert lo["aqrr"] in ({}, {"prio_key": "reward"})
    assert {a.budget for a in q["budget"].arms} == {1, 3}
    assert {a.set.get("progress_scale") for a in q["shaping"].arms} == {None, 1.0}
    assert variants.study_variants() == tuple(a.variant for a in q["blocked"].arms if a.on("blocked"))
    cons = {(a.series, float(a.set.get("gamma", 0.6))) for a in q["consistency"].arms}
    assert {g for _, g in cons} == {0.6, 0.84, 0.9} and len(cons) == 5 * 3  # every target at every γ


def test_a_smoke_size_spec_shrinks_only_the_sizes(tmp_path):
    small = {
        **PARAMS,
        "sensitivity": {**PARAMS["sensitivity"], "seeds": 2, "episodes": 3, "blocked_seeds": 2},
    }
    specs = _specs(tmp_path, small)
    assert {len(c.seeds) for cs in specs.values() for c in cs} == {2}
    assert {c.config.episodes for c in specs["budget"]} == {9}  # the 100-episode arms are reference cells


def test_a_bad_sweep_name_or_params_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match="unknown sweep 'nope'; choose one of: reference, horizon"):
        spec("nope", PARAMS)
    with pytest.raises(ConfigError, match="params: sensitivity"):
        spec("horizon", {"config": {}})
    out = tmp_path / "x.yaml"
    r = subprocess.run(
        [sys.executable, "-m", "aqrr.study.sensitivity.questions", "nope", "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "unknown sweep" in r.stderr
    assert not out.exists()


# --- answers on frames with known effects ------------------------------------------------------------


def _frame(mean: float, rng, metric_noise=0.001) -> pd.DataFrame:
    """A per-training frame of SEEDS seeds whose every measure is `mean` plus small noise."""
    noise = rng.normal(0, metric_noise, SEEDS)
    cols = {m: mean + noise for m in cells.METRICS}
    return pd.DataFrame(cols, index=pd.Index(range(SEEDS), name="seed"))


def _sens(effects: dict[tuple[str, str], float], default: float = 1.0) -> cells.Sensitivity:
    """Every declared cell at `default`, except the (sweep, cell name) keys of `effects`."""
    rng = np.random.default_rng(0)
    frames = {}
    for q in QUESTIONS.values():
        for a in q.arms:
            for s in filter(a.on, q.scenarios):
                key = cell_of(q, a, s)
                frames[key] = _frame(effects.get(key, default), rng)
    times = {k: {"cell_s": 60.0, "started": 0.0, "finished": 30.0 * (i + 1)} for i, k in enumerate(frames)}
    return cells.Sensitivity(frames, times, Options(n_resamples=400, rules=RULES))


def test_horizon_is_an_equality_judged_by_tost_not_by_a_ci_that_contains_0():
    # redistribution +0.1 over DDQN at 0.6; DDQN at 0.9 gets all of it, on the fixed map only
    red = {(REFERENCE, f"{s}-redist_only"): 1.1 for s in ("fixed", "random")}
    sens = _sens({**red, ("horizon", "fixed-ddqn-gamma=0.9"): 1.1})
    a = answers.horizon(sens)
    assert a.verdicts["fixed"] == "equivalent" and "γ = 0.9" in a.text
    assert "+100%" in a.text and "*exploratory*" in a.text  # the share comes with its interval
    assert a.p_values["fixed"] < 0.05 and a.p_values["fixed"] == a.pairs["fixed"].tost_p(0.01)
    assert a.verdicts["random"] == "different"  # DDQN is 0.1 below at every γ
    sens = _sens({**red, ("horizon", "fixed-ddqn-gamma=0.9"): 1.3})
    assert answers.horizon(sens).verdicts["fixed"] == "different"
    # the interaction table: redistribution − DDQN at each γ, +0.100 at 0.6 only
    assert a.extra.count("\n| fixed |") == 1 and "+0.1000" in a.extra


def test_consistency_and_leave_one_out_verdicts_follow_the_sign():
    cons = ("redist_only-redistribution=consistent", "redist_only-gamma=0.84-redistribution=consistent")
    cons += ("redist_only-gamma=0.9-redistribution=consistent",)
    sens = _sens({("consistency", f"fixed-{c}"): 0.8 for c in cons})
    a = answers.consistency(sens)
    assert a.verdicts == {"fixed": "supported", "random": "equivalent"}
    # one consistent cell lower does not matter: each target is taken at its own best γ
    sens = _sens({("consistency", f"fixed-{cons[0]}"): 0.8})
    assert answers.consistency(sens).verdicts["fixed"] == "equivalent"
    sens = _sens({("leave_one_out", "random-aqrr-prio_key=reward"): 1.2})
    assert answers.leave_one_out(sens).verdicts == {"fixed": "equivalent", "random": "contradicted"}


def test_averaging_at_c_25_is_compared_with_ddqn_at_c_25():
    # averaging at C = 25 is 0.1 up, and so is DDQN at C = 25: the sync, not the averaging
    eff = {("averaging", f"{s}-avg_only-target_sync=25"): 1.1 for s in ("fixed", "random")}
    eff |= {("averaging", f"{s}-ddqn-target_sync=25"): 1.1 for s in ("fixed", "random")}
    a = answers.averaging(_sens(eff))
    assert a.verdicts == {"fixed": "equivalent", "random": "equivalent"} and "C = 25" in a.text
    del eff[("averaging", "fixed-ddqn-target_sync=25")]
    assert answers.averaging(_sens(eff)).verdicts["fixed"] == "supported"


def test_a_lead_that_shrinks_with_more_episodes_supports_the_budget_explanation():
    # AQRR +0.2 over DDQN at 100 episodes, +0.05 at 300: the lead changes by -0.15 on both scenarios
    eff = {}
    for s in ("fixed", "random"):
        eff[(REFERENCE, f"{s}-aqrr")] = 1.2
        eff[("budget", f"{s}-aqrr-budget=3x")] = 1.05
    a = answers.budget(_sens(eff))
    assert a.verdicts == {"fixed": "supported", "random": "supported"}
    assert a.pairs["fixed"].est.value == pytest.approx(-0.15, abs=0.003)


def test_diff_of_diffs_and_the_paired_lead_change_are_the_hand_computed_values():
    idx = pd.Index(range(4), name="seed")
    a, b = pd.Series([3.0, 5, 4, 6], idx), pd.Series([1.0, 1, 2, 2], idx)
    c, d = pd.Series([2.0, 2, 2, 3], idx), pd.Series([1.0, 2, 1, 1], idx)
    boot = {"n_resamples": 400, "seed": 0}
    dd = answers.diff_of_diffs(a, b, c, d, boot)
    assert dd.est.value == pytest.approx(np.mean((a - b) - (c - d)))
    assert dd.est.low <= dd.est.value <= dd.est.high and dd.est.n == 4
    g = answers.lead_change_pp(a, b, c, d, boot)
    assert g.est.value == pytest.approx(100 * (a.mean() / b.mean() - c.mean() / d.mean()))
    # a seed missing from one of the four cells drops that seed: the lead change is paired by seed
    assert answers.diff_of_diffs(a, b, c.drop(0), d, boot).est.n == 3
    assert answers.lead_change_pp(a, b, c.drop(0), d, boot).est.n == 3


def test_the_blocked_lead_is_compared_with_the_random_maps_lead_at_its_own_seeds():
    eff = {("blocked", "blocked-aqrr"): 1.5, ("blocked", "random-aqrr"): 1.1}
    a = answers.blocked(_sens(eff))
    assert a.verdicts == {"blocked": "supported"}
    assert a.pairs["blocked"].est.value == pytest.approx(40.0, abs=0.5)  # +50% against +10%
    assert f"({SEEDS} pairs)" in a.text and " pp [" in a.text
    # the 30-seed reference cells do not enter it
    eff = {("blocked", "blocked-aqrr"): 1.5, (REFERENCE, "random-aqrr"): 1.5}
    assert answers.blocked(_sens(eff)).pairs["blocked"].est.value == pytest.approx(50.0, abs=0.5)


def test_every_answer_runs_and_every_table_and_figure_is_made():
    sens = _sens({})
    for name, q in QUESTIONS.items():
        a = answers.ANSWERS[name](sens)
        assert set(a.verdicts) == set(primary_scenarios(q)) and set(a.verdicts.values()) <= set(
            answers.VERDICTS
        )
        assert set(a.p_values) == set(primary_scenarios(q))
        df = cells.table(sens, q)
        assert len(df) == sum(a.on(s) for a in q.arms for s in q.scenarios)
        assert cells.table_markdown(df, q).count("\n") == len(df) + 1
        import matplotlib.pyplot as plt

        plt.close(cells.figure(sens, q))
    assert questions.question("horizon").metric == "average_reward_per_step"


def test_a_row_is_compared_with_ddqn_at_the_same_swept_value_where_there_is_one():
    eff = {("budget", "fixed-ddqn-budget=3x"): 0.9, ("budget", "fixed-aqrr-budget=3x"): 1.05}
    eff[("selection", "fixed-prio_only-top_h=0.25")] = 1.2
    sens = _sens(eff)
    rows = cells.table(sens, QUESTIONS["budget"]).set_index(["scenario", "series", "level"])
    assert rows.loc[("fixed", "AQRR-DDQN", "300 episodes"), "vs_ddqn"] == pytest.approx(0.15, abs=0.003)
    assert rows.loc[("fixed", "AQRR-DDQN", "100 episodes"), "vs_ddqn"] == pytest.approx(0.0, abs=0.003)
    # selection trains no DDQN: its rows are compared with DDQN at the protocol
    rows = cells.table(sens, QUESTIONS["selection"]).set_index(["scenario", "level"])
    assert rows.loc[("fixed", "h = 0.25"), "vs_ddqn"] == pytest.approx(0.2, abs=0.003)


def test_timing_sums_cells_and_spans_each_sweep():
    sens = _sens({})
    rows = {r["sweep"]: r for r in report.timing(sens)}
    n_ref = sum(1 for k in sens.cells if k[0] == REFERENCE)
    assert rows[REFERENCE]["cells"] == n_ref and rows[REFERENCE]["cell_min"] == pytest.approx(n_ref)
    last = max(30.0 * (i + 1) for i, k in enumerate(sens.cells) if k[0] == REFERENCE)
    assert rows[REFERENCE]["wall_min"] == pytest.approx(last / 60)  # every cell started at 0
    assert rows["all"]["cells"] == len(sens.cells)


def test_the_report_has_a_section_a_table_and_a_figure_per_question(tmp_path, monkeypatch):
    sens = _sens({(REFERENCE, f"{s}-aqrr"): 1.2 for s in ("fixed", "random")})
    monkeypatch.setattr(cells, "load", lambda runs, opt: sens)
    path = report.write_sensitivity_report(tmp_path / "runs", tmp_path, sens.opt)
    assert path == tmp_path / f"{report.FOLDER}.md"
    text = path.read_text()
    n_tests = sum(len(primary_scenarios(q)) for q in QUESTIONS.values())
    assert f"the {n_tests} primary tests" in text and "TOST" in text and "*exploratory*" in text
    closing = text[text.index("## What explains") : text.index("<a id=")]
    for name, q in QUESTIONS.items():
        assert f"## {q.title}" in text and f"[{name}](#{name})" in closing
        for kind, ext in (("tables", "csv"), ("tables", "md"), ("figures", "png")):
            assert (tmp_path / report.FOLDER / kind / f"{name}.{ext}").is_file()


def test_a_verdict_that_flips_between_the_two_reward_per_step_definitions_is_flagged():
    red = {(REFERENCE, f"{s}-redist_only"): 1.1 for s in ("fixed", "random")}
    sens = _sens({**red, ("horizon", "fixed-ddqn-gamma=0.9"): 1.1})
    # DDQN at 0.9 matches redistribution in the mean of ratios, but falls 0.3 short in Σ return / Σ steps
    sens.cells[("horizon", "fixed-ddqn-gamma=0.9")]["reward_per_step_pooled"] -= 0.3
    a = answers.horizon(sens)
    assert a.verdicts["fixed"] == "equivalent" and a.flips == {"fixed": "different"}
    assert "flips between the two definitions" in a.text
    assert not answers.horizon(_sens({**red, ("horizon", "fixed-ddqn-gamma=0.9"): 1.1})).flips


def test_the_family_needs_enough_resamples_for_holm(tmp_path, monkeypatch):
    sens = _sens({})
    sens.opt.rules = verdicts.Rules(margins=RULES.margins, resamples=5000)  # 100 in the tail needs 60,000
    monkeypatch.setattr(cells, "load", lambda runs, opt: sens)
    with pytest.raises(ConfigError, match="too few for a family of 15 tests"):
        report.write_sensitivity_report(tmp_path / "runs", tmp_path, sens.opt)
