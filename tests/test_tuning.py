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


def test_a_tuning_sweep_is_every_method_at_every_grid_cell_on_the_tuning_seeds(tmp_path):
    p = protocol.from_params(PARAMS)
    for s in p.scenarios:
        cells = _load(tmp_path, protocol.tuning_spec(PARAMS, s))
        assert len(cells) == len(p.methods) * 15 and {c.scenario for c in cells} == {s}
        assert {c.seeds for c in cells} == {p.tuning_seeds}
        assert {(c.variant, c.config.gamma, c.config.lr) for c in cells} == {
            (m, g, lr) for m in p.methods for g, lr in p.grid()
        }
        for c in cells:  # Table 1 under every cell but the grid's two fields
            for k, v in PARAMS["config"].items():
                if k not in protocol.GRID_FIELDS:
                    assert getattr(c.config, k) == v, (c.name, k)
        # A method's 15 settings may share one batch: one population per method (aqrr sweep's grouping).
        assert len({batch_key(c) for c in cells}) == len(p.methods)
        assert (s == "random") == all(c.eval_maps == PARAMS["eval"]["maps"] for c in cells)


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
    chosen = {"random": {m: {"gamma": 0.9, "lr": 1e-3} for m in p.methods}}
    chosen["random"]["ddqn"] = {"gamma": 0.6, "lr": 1e-3}  # ddqn keeps the protocol
    cells = {c.name: c for c in _load(tmp_path, protocol.judging_spec(PARAMS, "random", chosen))}
    for m in p.methods:
        for setting in {chosen["random"][m]["gamma"]: None} and [
            (chosen["random"][m]["gamma"], 1e-3),
            p.protocol,
        ]:
            assert cells[protocol.cell_name("random", m, setting)].seeds == p.test_seeds
    assert len([n for n in cells if "budget" not in n]) == 2 * len(p.methods) - 1
    budget = cells[protocol.cell_name("random", "aqrr", (0.9, 1e-3), budget=3)]
    assert budget.seeds == tuple(range(2000, 2030)) and budget.config.episodes == 300
    assert budget.config.eps_decay_episodes == 3 * PARAMS["config"]["eps_decay_episodes"]
    with pytest.raises(ConfigError, match="no gamma and lr of every method on fixed"):
        protocol.judging_spec(PARAMS, "fixed", chosen)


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
    small["tuning"] |= {"methods": ["ddqn"], "grid": {"gamma": [0.6], "lr": [0.001]}}
    small["tuning"]["budget"]["methods"] = ["ddqn"]
    p = protocol.from_params(small)
    d = RunDir(tmp_path / protocol.cell_name("fixed", "ddqn", (0.6, 0.001)))
    eps = pd.DataFrame(
        {"seed": [1000] * 3 + [1001] * 3, "episode": [0, 1, 2] * 2, "return": [0.0, 4, 6, 1, 2, 8.0]}
    ).assign(steps=50, success=True)
    d.write_episodes(eps)
    with pytest.raises(ConfigError, match="no finished cell"):
        protocol.scores(tmp_path, p, "fixed", last=2)
    (d.path / SWEEP_MARKER).write_text("{}")
    assert protocol.scores(tmp_path, p, "fixed", last=2) == {("fixed", "ddqn", (0.6, 0.001)): 5.0}


def test_the_command_writes_a_spec_or_one_line_exit_2(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "t.yaml"
    cmd = [sys.executable, "-m", "aqrr.study.tuning.protocol"]
    r = subprocess.run([*cmd, "tuning", "fixed", "--out", str(out)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0 and len(load_spec(out)) == 75
    bad = tmp_path / "bad.yaml"
    r = subprocess.run(
        [*cmd, "judging", "fixed", "--out", str(bad)], capture_output=True, text=True, cwd=REPO
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--chosen" in r.stderr and not bad.exists()
    r = subprocess.run([*cmd, "tuning", "maze", "--out", str(bad)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "unknown tuning scenario 'maze'" in r.stderr and not bad.exists()
