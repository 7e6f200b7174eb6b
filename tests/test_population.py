"""Settings as a batch axis: a population's settings each give, file by file, what they give trained alone;
the per-row/structural declaration; the sweep's groups (without Ray: run_group, the grouping rule, the
command's checks)."""

import json

import numpy as np
import pytest
import torch

from aqrr.commands.cli import main
from aqrr.errors import ConfigError
from aqrr.learning.config import PER_ROW_FIELDS, STRUCTURAL_FIELDS, Config
from aqrr.learning.loop import StoppedEarly
from aqrr.learning.rows import Rows, power
from aqrr.learning.rundir import RunDir
from aqrr.learning.training import train
from aqrr.learning.variants import preset
from aqrr.sweep.cell import run_cell, run_group
from aqrr.sweep.groups import batch_key, default_max_rows, group_cells, row_bytes
from aqrr.sweep.spec import parse_spec

SMALL = dict(learning_starts=64, batch_size=32, buffer_size=1000, max_episode_steps=120, target_sync=15)
SEEDS = [3, 5, 8]
KW = dict(scenario="random", progress=False, trace_seeds=[5], trace_episodes=[0, 7])
WALL = {"wall_time_s", "wall_time_per_training_s"}


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def small(name: str, **fields) -> Config:
    return preset(name).replace(**{**SMALL, "episodes": 8, **fields})


def assert_same_run(a: RunDir, b: RunDir) -> None:
    """Two run directories hold the same training, wall-clock fields aside."""
    assert sorted(p.name for p in a.path.iterdir()) == sorted(p.name for p in b.path.iterdir())
    assert a.read_config() == b.read_config()
    assert a.read_episodes().drop(columns="wall_time").equals(b.read_episodes().drop(columns="wall_time"))
    wa, wb = a.read_weights(), b.read_weights()
    assert {k: v for k, v in wa.items() if k != "params"} == {k: v for k, v in wb.items() if k != "params"}
    assert all(torch.equal(p, q) for p, q in zip(wa["params"], wb["params"], strict=True))
    assert a.read_traces() == b.read_traces() and a.read_traces()
    ma, mb = a.read_metrics(), b.read_metrics()
    assert {k: v for k, v in ma.items() if k not in WALL} == {k: v for k, v in mb.items() if k not in WALL}


# --- the declaration -------------------------------------------------------------------------------------


def test_every_field_is_declared_per_row_or_structural_and_the_issue_list_is_per_row():
    assert set(PER_ROW_FIELDS) | set(STRUCTURAL_FIELDS) == set(Config.__dataclass_fields__)
    assert not set(PER_ROW_FIELDS) & set(STRUCTURAL_FIELDS)
    for name in ("gamma", "lr", "beta", "target_sync", "snapshot_every", "top_h", "expand_c", "eps_start"):
        assert name in PER_ROW_FIELDS
    for name in ("hidden", "batch_size", "buffer_size", "n_step", "avg_k", "redistribution", "selection"):
        assert name in STRUCTURAL_FIELDS


def test_the_learner_doc_lists_exactly_the_per_row_fields():
    from pathlib import Path

    text = (Path(__file__).parents[1] / "docs" / "learner.md").read_text()
    paragraph = text[text.index("Per-row fields:") :].split("\n\n")[0].replace("\n", " ")
    assert [w.strip(" `.") for w in paragraph.split(":", 1)[1].split(",")] == list(PER_ROW_FIELDS)


def test_power_per_row_equals_the_one_setting_form():
    k = np.arange(6)
    gammas = np.array([0.6, 0.9, 0.6, 0.75])
    got = power(gammas[:, None], k[None, :])
    for i, g in enumerate(gammas):
        assert np.array_equal(got[i], float(g) ** k)  # bit for bit, not approximately


def test_rows_group_by_value_and_epsilon_follows_each_rows_schedule():
    a, b = Config(), Config(eps_decay_episodes=10)
    rows = Rows([a, b, a])
    assert [pos.tolist() for _, pos in rows.grouped(("eps_decay_episodes",))] == [[0, 2], [1]]
    eps = rows.epsilon(np.array([5, 5, 20]))
    assert eps[0] == a.epsilon(5) and eps[1] == b.epsilon(5) and eps[2] == a.epsilon(20)
    assert eps[0] > eps[1]


# --- a population equals its settings alone --------------------------------------------------------------


def test_three_settings_differing_in_gamma_lr_and_top_h_equal_each_alone_file_by_file(tmp_path):
    cfgs = [
        small("aqrr"),
        small("aqrr", gamma=0.9, lr=3e-3, top_h=0.3, expand_c=2.0, target_sync=7),
        small("aqrr", lr=3e-4, episodes=5, eps_decay_episodes=4, learning_starts=40, progress_scale=5.0),
    ]
    outs = [tmp_path / "pop" / str(i) for i in range(3)]
    results = train(cfgs, SEEDS, out=outs, **KW)
    assert [r.run_dir for r in results] == outs
    for i, cfg in enumerate(cfgs):
        alone = tmp_path / "alone" / str(i)
        train(cfg, SEEDS, out=alone, **KW)
        assert_same_run(RunDir(outs[i]), RunDir(alone))
    assert len(RunDir(outs[2]).read_episodes()) == 3 * 5  # its own episode count
    assert RunDir(outs[0]).read_episodes()["return"].ne(RunDir(outs[1]).read_episodes()["return"]).any()


@pytest.mark.parametrize(
    "name,changes",
    [
        ("ecms_ddqn", dict(ecms_share_min=0.3, ecms_share_max=0.6, ecms_loss_decay=0.9, gamma=0.8)),
        ("redist_only", dict(gamma=0.75, eps_start=0.5)),
        ("ms_ddqn", dict(gamma=0.95, snapshot_every=13)),
    ],
)
def test_a_setting_does_not_depend_on_its_batch_mates(name, changes):
    """In a population with others, with itself under other seeds, and split over two workers."""
    mine, other = small(name), small(name, **changes)
    alone = train(mine, SEEDS, **KW)
    for pop, workers in (([other, mine], 1), ([(mine, SEEDS), (other, [1, 3]), (mine, [9])], 2)):
        together = train(pop, None if isinstance(pop[0], tuple) else SEEDS, workers=workers, **KW)
        got = together[1] if pop[0] is other else together[0]
        assert got.episodes.drop(columns="wall_time").equals(alone.episodes.drop(columns="wall_time"))
        assert all(torch.equal(p, q) for p, q in zip(got.weights, alone.weights, strict=True))
        assert got.traces == alone.traces


def test_the_mixed_target_per_row_beta_equals_alone():
    cfgs = [
        small("redist_only", redistribution="mixed", beta=b, gamma=g) for b, g in ((0.2, 0.6), (0.8, 0.9))
    ]
    together = train(cfgs, [4, 6], **KW)
    for cfg, got in zip(cfgs, together, strict=True):
        alone = train(cfg, [4, 6], **KW)
        assert got.episodes.drop(columns="wall_time").equals(alone.episodes.drop(columns="wall_time"))
        assert all(torch.equal(p, q) for p, q in zip(got.weights, alone.weights, strict=True))


def test_a_population_resumed_after_a_kill_equals_an_uninterrupted_one(tmp_path):
    cfgs = [small("aqrr", checkpoint_every=2), small("aqrr", checkpoint_every=2, gamma=0.9, episodes=6)]
    cut = [tmp_path / "cut" / n for n in "ab"]
    with pytest.raises(StoppedEarly):
        train(cfgs, SEEDS, out=cut, stop_after_checkpoints=2, **KW)
    assert RunDir(cut[0]).has_checkpoint() and not RunDir(cut[1]).has_checkpoint()  # the first holds it
    train(cfgs, SEEDS, out=cut, resume=True, **KW)
    whole = [tmp_path / "whole" / n for n in "ab"]
    train(cfgs, SEEDS, out=whole, **KW)
    for a, b in zip(cut, whole, strict=True):
        assert_same_run(RunDir(a), RunDir(b))


@pytest.mark.parametrize(
    "call,message",
    [
        (lambda: train([small("ddqn"), small("aqrr")], [1]), "must agree in avg_k"),
        (lambda: train([small("ddqn"), small("ddqn", hidden=(32,))], [1]), "hidden"),
        (lambda: train([small("ddqn")], None), "pass seeds"),
        (lambda: train([(small("ddqn"), [1])], [1]), "pass seeds=None"),
        (lambda: train([small("ddqn"), small("ddqn")], [1], out="x"), "list of 2 directories"),
        (lambda: train([small("ddqn"), small("ddqn")], [1], out=["x", "x"]), "of its own"),
        (lambda: train(small("ddqn"), [1], out=["x"]), "one directory for one config"),
        (lambda: train(["ddqn"], [1]), "a list of (Config, seeds) pairs"),
    ],
)
def test_a_bad_population_is_one_line_and_writes_nothing(tmp_path, monkeypatch, call, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")) as err:
        call()
    assert "\n" not in str(err.value) and not list(tmp_path.iterdir())


def test_the_structural_refusal_names_the_field_and_both_values():
    with pytest.raises(ConfigError) as err:
        train([small("ddqn"), small("ddqn", batch_size=16)], [1])
    assert "batch_size" in str(err.value) and "32 and 16" in str(err.value)


# --- sweep groups ----------------------------------------------------------------------------------------

SET = dict(SMALL)


def cells(*specs):
    base = {"scenario": "random", "seeds": 2, "episodes": 4, "eval": {"maps": 2}}
    return parse_spec({"cells": [base | s for s in specs]})


def test_cells_that_share_structure_group_and_others_do_not():
    cs = cells(
        {"name": "a", "variant": "ddqn", "set": SET},
        {"name": "b", "variant": "ddqn", "set": {**SET, "gamma": 0.9, "lr": 3e-3}},
        {"name": "c", "variant": "aqrr", "set": SET},
        {"name": "d", "variant": "ddqn", "set": {**SET, "batch_size": 16}},
        {"name": "e", "variant": "ddqn", "scenario": "fixed", "set": SET, "eval": {}},
        {"name": "f", "variant": "ddqn", "episodes": 12, "set": {**SET, "gamma": 0.9}},  # 3x as long
    )
    assert batch_key(cs[0]) == batch_key(cs[1]) and batch_key(cs[0]) != batch_key(cs[2])
    groups = [[c.name for c in g] for g in group_cells(cs, max_rows=100, slots=1)]
    assert sorted(groups) == [["a", "b"], ["c"], ["d"], ["e"], ["f"]]


def test_a_group_is_capped_by_rows_and_split_to_give_every_slot_work():
    cs = cells(
        *({"name": f"c{i}", "variant": "ddqn", "set": {**SET, "gamma": 0.5 + i / 20}} for i in range(6))
    )
    assert [len(g) for g in group_cells(cs, max_rows=100, slots=1)] == [6]
    assert [len(g) for g in group_cells(cs, max_rows=4, slots=1)] == [2, 2, 2]
    assert [len(g) for g in group_cells(cs, max_rows=100, slots=2)] == [3, 3]
    with pytest.raises(ConfigError, match="--max-rows 1 is below cell c0's 2 seeds"):
        group_cells(cs, max_rows=1, slots=1)


def test_the_default_row_cap_keeps_the_populations_under_a_third_of_memory():
    (c,) = cells({"name": "a", "variant": "aqrr", "set": {}})
    assert row_bytes(c) > 4 * 20_000 * 40  # replay dominates at the study's buffer size
    rows = default_max_rows([c], slots=2, memory=24 << 30)
    assert 2 * rows * row_bytes(c) <= (24 << 30) / 3 < 2 * (rows + 1) * row_bytes(c)


def test_a_group_writes_each_cell_as_run_cell_alone(tmp_path):
    cs = cells(
        {"name": "a", "variant": "aqrr", "set": SET},
        {"name": "b", "variant": "aqrr", "episodes": 3, "set": {**SET, "gamma": 0.9, "top_h": 0.2}},
    )
    records = run_group(cs, tmp_path / "grouped", threads=1)
    assert [r["status"] for r in records] == ["ran", "ran"] and records[0]["group_size"] == 2
    for c in cs:
        run_cell(c, tmp_path / "alone" / c.name, threads=1)
        a, b = RunDir(tmp_path / "grouped" / c.name), RunDir(tmp_path / "alone" / c.name)
        assert_same_run(a, b)
        (ta, pa), (tb, pb) = a.read_eval(), b.read_eval()
        assert ta.equals(tb) and all(np.array_equal(p, q) for p, q in zip(pa, pb, strict=True))
    assert [r["status"] for r in run_group(cs, tmp_path / "grouped", threads=1)] == ["skipped", "skipped"]


def test_a_diverging_cell_in_a_group_fails_alone(tmp_path):
    cs = cells(
        {"name": "nan", "variant": "ddqn", "episodes": 30, "set": {**SET, "lr": 1e30}},
        {"name": "ok", "variant": "ddqn", "set": SET},
    )
    records = run_group(cs, tmp_path, threads=1)
    assert [r["status"] for r in records] == ["failed", "ran"]
    assert records[0]["error"].startswith("TrainingDiverged: ")
    assert (tmp_path / "nan" / "sweep-error.txt").read_text().startswith("TrainingDiverged: ")
    assert RunDir(tmp_path / "ok").has_eval()


def test_the_sweep_command_checks_the_row_cap_before_anything_runs(tmp_path, capsys):
    spec = tmp_path / "spec.yaml"
    spec.write_text(json.dumps({"cells": [{"name": "a", "variant": "ddqn", "scenario": "fixed", "seeds": 3,
                                           "episodes": 2}]}))  # fmt: skip
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--max-rows", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--max-rows 2 is below cell a's 3 seeds" in err[0]
    assert not (tmp_path / "out").exists()
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--max-rows", "2", "--no-group",
                 "--dry-run"]) == 0  # fmt: skip
    assert "1 task(s) for 1 cell(s), up to 3 rows each" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--repeat", "0"], "--repeat must be at least 1"),
        (["--spec", "/nonexistent.yaml"], "cannot read SPEC"),
    ],
)
def test_the_grouping_benchmark_refuses_bad_input_in_one_line(capsys, argv, message):
    from aqrr.bench.groups import main as groups_main

    with pytest.raises(SystemExit) as stop:
        groups_main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and message in err[-1] and "Traceback" not in "".join(err)


def test_the_grouping_benchmark_reports_the_pairwise_ratio_against_its_target():
    from aqrr.bench.groups import report

    run = {"wall_s": 10.0, "agent_updates_per_s": 1000.0, "tasks": 2, "peak_rss_mb": 500.0}
    result = {
        "setup": {"cells": 12, "spec": "grid-12.yaml"},
        "median": {"grouped": run, "ungrouped": dict(run, wall_s=16.0, tasks=12)},
        "ratio": {"pairs": [1.6, 1.4], "median": 1.5, "target": ">= 1.5x", "met": True},
    }
    text = report(result)
    assert "ungrouped / grouped wall: 1.50x (pairs 1.60, 1.40); >= 1.5x: met" in text
    assert "grouped    wall 10.0 s" in text and "12 task(s)" in text
