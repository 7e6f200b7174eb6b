"""The tuning study's protocol (aqrr.study.tuning.protocol): params.yaml's declaration read and checked, the
SPECs of its sweeps held to it, and the choice of a setting on hand-made scores."""

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from aqrr.errors import ConfigError
from aqrr.learning.rundir import SWEEP_MARKER, RunDir
from aqrr.study.tuning import protocol
from aqrr.sweep.groups import batch_key
from aqrr.sweep.spec import load_spec

REPO = Path(__file__).resolve().parents[1]
PARAMS = yaml.safe_load((REPO / "params.yaml").read_text())


def _load(tmp_path, spec: dict):
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return load_spec(path)


def test_the_declaration_is_the_issue_s():
    p = protocol.from_params(PARAMS)
    assert p.methods == ("ddqn", "ms_ddqn", "ecms_ddqn", "redist_only", "aqrr")
    assert p.gammas == (0.6, 0.75, 0.84, 0.9, 0.95) and p.lrs == (3e-4, 1e-3, 3e-3)
    assert p.tuning_seeds == tuple(range(1000, 1020)) and p.test_seeds == tuple(range(2000, 2100))
    assert p.protocol == (PARAMS["config"]["gamma"], PARAMS["config"]["lr"]) and p.protocol in p.grid()
    assert p.criterion == "average_return" and p.budget_methods == ("ddqn", "aqrr")


def test_the_tuning_sweep_is_every_method_at_every_grid_cell_on_the_tuning_seeds(tmp_path):
    p = protocol.from_params(PARAMS)
    cells = _load(tmp_path, protocol.tuning_spec(PARAMS))
    assert len(cells) == len(p.scenarios) * len(p.methods) * 15
    assert {c.seeds for c in cells} == {p.tuning_seeds}
    assert {(c.scenario, c.variant, c.config.gamma, c.config.lr) for c in cells} == {
        (s, m, g, lr) for s in p.scenarios for m in p.methods for g, lr in p.grid()
    }
    for c in cells:  # Table 1 under every cell but the grid's two fields
        for k, v in PARAMS["config"].items():
            if k not in protocol.GRID_FIELDS:
                assert getattr(c.config, k) == v, (c.name, k)
        assert (c.scenario == "random") == (c.eval_maps == PARAMS["eval"]["maps"])
    # A method's 15 settings on a scenario may share one batch: one population each (aqrr sweep's grouping).
    assert len({batch_key(c) for c in cells}) == len(p.scenarios) * len(p.methods)


def test_a_moving_scenario_is_tuned_by_naming_it(tmp_path):
    params = copy.deepcopy(PARAMS)
    params["tuning"]["scenarios"] = ["moving_fixed", "moving_random"]
    cells = _load(tmp_path, protocol.tuning_spec(params))
    assert {c.scenario for c in cells} == {"moving_fixed", "moving_random"}
    # The moving random maps are evaluated on their own held-out maps; the one moving map on itself.
    evaluated = {c.scenario: c.map_seeds() for c in cells}
    assert evaluated["moving_random"][0] == 2**33 and evaluated["moving_fixed"] is None


def test_choose_takes_the_highest_mean_and_breaks_ties_by_grid_order():
    p = protocol.from_params(PARAMS)
    scores = {(s, m, g): 1.0 for s in p.scenarios for m in p.methods for g in p.grid()}
    scores[("fixed", "ddqn", (0.9, 1e-3))] = 2.0
    scores[("fixed", "ddqn", (0.95, 3e-3))] = 2.0  # a tie: the earlier cell wins
    scores[("fixed", "aqrr", (0.6, 3e-4))] = np.nan  # NaN never wins
    scores[("random", "aqrr", (0.6, 3e-4))] = 5.0
    got = protocol.choose(p, scores)
    assert got["fixed"]["ddqn"] == {"gamma": 0.9, "lr": 1e-3, "score": 2.0}
    assert (got["fixed"]["aqrr"]["gamma"], got["fixed"]["aqrr"]["lr"]) == (0.6, 1e-3)  # first finite tie
    assert got["random"]["aqrr"]["score"] == 5.0
    scores.update({("fixed", "ms_ddqn", g): np.nan for g in p.grid()})
    with pytest.raises(ConfigError, match="no finite average_return for ms_ddqn on fixed"):
        protocol.choose(p, scores)


def test_the_judging_sweep_trains_a_protocol_setting_that_is_also_chosen_once(tmp_path):
    p = protocol.from_params(PARAMS)
    chosen = {s: {m: {"gamma": 0.9, "lr": 1e-3} for m in p.methods} for s in p.scenarios}
    chosen["random"]["ddqn"] = {"gamma": 0.6, "lr": 1e-3}  # ddqn keeps the protocol on random maps
    cells = {c.name: c for c in _load(tmp_path, protocol.judging_spec(PARAMS, chosen))}
    for s in p.scenarios:
        for m in p.methods:
            for setting in ((chosen[s][m]["gamma"], 1e-3), p.protocol):
                assert cells[protocol.cell_name(s, m, setting)].seeds == p.test_seeds
    assert len([n for n in cells if "budget" not in n]) == 2 * len(p.methods) * len(p.scenarios) - 1
    budget = cells[protocol.cell_name("random", "aqrr", (0.9, 1e-3), budget=3)]
    assert budget.seeds == tuple(range(2000, 2030)) and budget.config.episodes == 300
    assert budget.config.eps_decay_episodes == 3 * PARAMS["config"]["eps_decay_episodes"]
    del chosen["fixed"]["aqrr"]
    with pytest.raises(ConfigError, match="no gamma and lr of every method on fixed"):
        protocol.judging_spec(PARAMS, chosen)


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda t: t.update(tuning_seeds={"first": 90, "count": 20}),
            "must be disjoint; 90 is in two of them",
        ),
        (lambda t: t.update(methods=["ddqn", "nope"]), "tuning.methods: unknown"),
        (lambda t: t["grid"].update(gamma=[0.75, 0.9]), "the protocol's \\(gamma, lr\\) = \\(0.6, 0.001\\)"),
        (lambda t: t["grid"].update(lr=[-1.0, 0.001]), "tuning.grid.lr: lr must be a finite number > 0"),
        (lambda t: t.update(criterion="average_reward_per_step"), "tuning.criterion must be one of"),
        (lambda t: t["budget"].update(methods=["prio_only"]), "budget.methods must be among"),
    ],
)
def test_a_bad_declaration_is_one_line(edit, message):
    params = copy.deepcopy(PARAMS)
    edit(params["tuning"])
    with pytest.raises(ConfigError, match=message) as err:
        protocol.from_params(params)
    assert "\n" not in str(err.value)


def test_scores_read_a_finished_sweep(tmp_path):
    import pandas as pd

    small = copy.deepcopy(PARAMS)
    small["tuning"] |= {"methods": ["ddqn", "redist_only", "aqrr"], "grid": {"gamma": [0.6], "lr": [0.001]}}
    p = protocol.from_params(small)
    for m in p.methods:
        _cell(tmp_path, protocol.cell_name("fixed", m, (0.6, 0.001)), {1000: 1.0, 1001: 3.0})
    d = RunDir(tmp_path / protocol.cell_name("fixed", "ddqn", (0.6, 0.001)))
    eps = pd.DataFrame(
        {"seed": [1000] * 3 + [1001] * 3, "episode": [0, 1, 2] * 2, "return": [0.0, 4, 6, 1, 2, 8.0]}
    ).assign(steps=50, success=True)
    d.write_episodes(eps)
    (d.path / SWEEP_MARKER).unlink()
    with pytest.raises(ConfigError, match="no finished cell"):
        protocol.scores(tmp_path, p, "fixed", last=2)
    (d.path / SWEEP_MARKER).write_text("{}")
    got = protocol.scores(tmp_path, p, "fixed", last=2)
    assert got[("fixed", "ddqn", (0.6, 0.001))] == 5.0 and got[("fixed", "aqrr", (0.6, 0.001))] == 2.0


def test_the_command_writes_a_spec_or_one_line_exit_2(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "t.yaml"
    cmd = [sys.executable, "-m", "aqrr.study.tuning.protocol"]
    r = subprocess.run([*cmd, "tuning", "--out", str(out)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0 and len(load_spec(out)) == 150
    bad = tmp_path / "bad.yaml"
    r = subprocess.run([*cmd, "judging", "--out", str(bad)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--chosen" in r.stderr and not bad.exists()
    broken = tmp_path / "params.yaml"
    broken.write_text(yaml.safe_dump(PARAMS | {"tuning": PARAMS["tuning"] | {"scenarios": ["maze"]}}))
    r = subprocess.run(
        [*cmd, "tuning", "--params", str(broken), "--out", str(bad)], capture_output=True, text=True, cwd=REPO
    )
    assert r.returncode == 2 and "tuning.scenarios: unknown ['maze']" in r.stderr and not bad.exists()


# --- the results and the report, on a hand-made study ------------------------------------------------

SMALL = {
    "methods": ["ddqn", "redist_only", "aqrr"],
    "scenarios": ["fixed"],
    "grid": {"gamma": [0.6, 0.9], "lr": [0.001]},
    "tuning_seeds": {"first": 1000, "count": 4},
    "test_seeds": {"first": 2000, "count": 10},
    "episodes": 3,
    "budget": {"methods": ["ddqn", "aqrr"], "multiple": 3, "seeds": 4},
}
TUNING_MEANS = {  # the criterion's level at each grid cell on the tuning seeds
    ("ddqn", 0.6): 1.0,
    ("ddqn", 0.9): 3.0,
    ("redist_only", 0.6): 5.0,
    ("redist_only", 0.9): 4.0,
    ("aqrr", 0.6): 4.0,
    ("aqrr", 0.9): 6.0,
}


def _base(seed: int) -> float:
    return 2.0 + 0.5 * (seed % 5)


def _cell(root: Path, name: str, returns: dict[int, float], t0: float = 0.0) -> None:
    """A finished sweep cell whose every episode of seed s returns ``returns[s]`` in 50 steps."""
    import json

    import pandas as pd

    d = RunDir(root / name)
    rows = [{"seed": s, "episode": e, "return": r} for s, r in returns.items() for e in range(3)]
    d.write_episodes(pd.DataFrame(rows).assign(steps=50, success=True))
    marker = {"train_s": 60.0, "eval_s": 0.0, "started_at": t0, "finished_at": t0 + 60.0}
    (d.path / SWEEP_MARKER).write_text(json.dumps(marker))


def _small_study(tmp_path):
    params = copy.deepcopy(PARAMS)
    params["tuning"] |= copy.deepcopy(SMALL)
    p = protocol.from_params(params)
    runs = tmp_path / "runs"
    for (m, g), level in TUNING_MEANS.items():
        seeds = {s: level + 0.1 * (s % 4) for s in p.tuning_seeds}
        _cell(runs / "tuning", protocol.cell_name("fixed", m, (g, 0.001)), seeds)
    test = {  # the judging sweep's cells: (method, gamma, budget) -> return of seed s
        ("ddqn", 0.9, 1): _base,
        ("ddqn", 0.6, 1): lambda s: _base(s) - 1.0,
        ("aqrr", 0.9, 1): lambda s: _base(s) + 3.0,
        ("aqrr", 0.6, 1): lambda s: _base(s) + 1.0,
        ("redist_only", 0.6, 1): lambda s: _base(s) + 3.0 + (0.1 if s % 2 else -0.1),
        ("ddqn", 0.9, 3): lambda s: _base(s) + 2.0,
        ("aqrr", 0.9, 3): lambda s: _base(s) + 3.0,
    }
    for (m, g, k), f in test.items():
        seeds = p.test_seeds[: p.budget_seeds] if k > 1 else p.test_seeds
        _cell(
            runs / "judging", protocol.cell_name("fixed", m, (g, 0.001), k), {s: f(s) for s in seeds}, 100.0
        )
    return params, p, runs


def _opt():
    from aqrr.study.options import Options
    from aqrr.study.verdicts import Rules

    return Options(n_resamples=500, rules=Rules.from_params(PARAMS["verdicts"]))


def test_the_choice_and_the_comparisons_are_the_hand_made_study_s(tmp_path):
    from aqrr.study.tuning import results

    params, p, runs = _small_study(tmp_path)
    chosen_file = tmp_path / "chosen.yaml"
    assert (
        protocol.main(["choose", "--runs", str(runs / "tuning"), "--out", str(chosen_file)]) == 2
    )  # no params
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(params))
    cmd = ["choose", "--params", str(params_file), "--runs", str(runs / "tuning"), "--out", str(chosen_file)]
    assert protocol.main(cmd) == 0
    chosen = yaml.safe_load(chosen_file.read_text())
    assert {m: (c["gamma"], c["lr"]) for m, c in chosen["fixed"].items()} == {
        "ddqn": (0.9, 0.001),
        "redist_only": (0.6, 0.001),
        "aqrr": (0.9, 0.001),
    }
    t = results.load(runs, p, chosen, _opt())
    found = {(c.kind, c.a, c.measure): c for c in results.comparisons(t)}
    lead = found[("against_ddqn", "aqrr", "average_return")]
    assert lead.pair.est.value == pytest.approx(3.0) and lead.verdict == "better" and lead.family
    assert lead.holm < 0.05 and lead.label(0.05) == "better"
    same = found[("against_redistribution", "aqrr", "average_return")]
    assert same.pair.est.value == pytest.approx(0.0) and same.verdict == "equivalent"
    assert found[("against_protocol", "ddqn", "average_return")].pair.est.value == pytest.approx(1.0)
    assert "protocol was chosen" in found[("against_protocol", "redist_only", "average_return")].label(0.05)
    rps = found[("against_ddqn", "aqrr", "average_reward_per_step")]  # 3 more return in 50 steps
    assert rps.pair.est.value == pytest.approx(3.0 / 50) and rps.family
    assert not found[("against_protocol", "aqrr", "average_return")].family
    # the budget arm: a lead of +1 at 3x the episodes against +3 at 1x on the same 4 seeds
    assert found[("budget", "aqrr", "average_return")].pair.est.value == pytest.approx(1.0)
    assert results.budget_change(t, "average_return")["fixed"].est.value == pytest.approx(-2.0)
    # optimism: tuning mean 6 + 0.1 * mean(s % 4 over 1000..1003) = 6.15 against the test mean
    test_mean = np.mean([_base(s) + 3.0 for s in p.test_seeds])
    assert results.optimism(t, "fixed", "aqrr").value == pytest.approx(6.15 - test_mean)
    assert results.stability(results.grid_table(t, "fixed", "aqrr")) == 0  # 4.15 lies far outside 6.15's CI


def test_the_report_says_the_answer_first_and_the_main_report_quotes_it(tmp_path):
    from aqrr.study.reproduction.report import tuning_headline
    from aqrr.study.tuning.report import write_tuning_report

    params, p, runs = _small_study(tmp_path)
    scores = protocol.scores(runs / "tuning", p, "fixed", last=10)
    chosen = protocol.choose(p, scores)
    out = tmp_path / "reports"
    assert "not run here" in tuning_headline(out)
    path = write_tuning_report(runs, chosen, p, out, _opt())
    text = path.read_text()
    assert text.index("## The answer") < text.index("## What this means for the paper's claims")
    assert "| fixed | AQRR-DDQN | γ 0.9, lr 0.001 | +3.000 [+3.000, +3.000] (10 pairs): **better** |" in text
    ddqn_row = next(r for r in text.splitlines() if r.startswith("| fixed | DDQN | γ 0.9"))
    assert ddqn_row.count("|") == 7 and "(its mean)" in ddqn_row and ddqn_row.endswith("| n/a |")  # no greedy
    line = tuning_headline(out)
    assert line in text and "return +3.00" in line and "(better)" in line
    for f in (
        "figures/heatmaps.png",
        "figures/forest.png",
        "tables/comparisons.csv",
        "tables/grid_fixed_aqrr.csv",
    ):
        assert (out / "tuning" / f).is_file(), f
    assert "**6.15 [" in text  # the chosen cell of aqrr's grid, in bold


def test_the_stages_run_the_declared_protocol_in_order():
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    spec, sweep, choice = stages["tuning_spec"], stages["tuning_sweep"], stages["tuning_choice"]
    jspec, jsweep, report = stages["judging_spec"], stages["judging_sweep"], stages["tuning"]
    assert "protocol tuning --out runs/tuning/tuning.yaml" in spec["cmd"] and "tuning" in spec["params"]
    assert "runs/tuning/tuning.yaml" in sweep["deps"] and "--out runs/tuning/tuning" in sweep["cmd"]
    assert "runs/tuning/tuning" in choice["deps"] and "tuning" in choice["params"]
    chosen = "reports/tuning/chosen.yaml"
    assert [o for o in choice["outs"] if isinstance(o, dict) and chosen in o] == [{chosen: {"cache": False}}]
    assert chosen in jspec["deps"] and f"--chosen {chosen}" in jspec["cmd"] and "tuning" in jspec["params"]
    assert "runs/tuning/judging.yaml" in jsweep["deps"] and "--out runs/tuning/judging" in jsweep["cmd"]
    for s in (sweep, jsweep):  # a sweep keeps finished cells between runs
        assert list(s["outs"][0].values()) == [{"persist": True}]
    assert {"runs/tuning/tuning", "runs/tuning/judging", chosen} <= set(report["deps"])
    assert {"tuning", "verdicts"} <= set(report["params"])
    assert "reports/tuning/headline.md" in stages["report"]["deps"]  # the main report quotes its line
