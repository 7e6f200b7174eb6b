"""A config field's value reads the same from `aqrr train --set`, a sweep's SPEC and params.yaml
(Config.parse_value); a field given twice on the command line is refused; `aqrr evaluate`'s defaults are the
run's scenario and its held-out maps; the --help texts are short and name every scenario."""

import os
import re
from pathlib import Path

import pandas as pd
import pytest
import yaml

from aqrr.commands.cli import _parse_overrides, build_parser, main
from aqrr.errors import ConfigError
from aqrr.evaluation.greedy import EVAL_MAPS, evaluate
from aqrr.learning.config import Config
from aqrr.learning.training import train
from aqrr.learning.variants import preset
from aqrr.sweep.spec import parse_spec
from aqrr.world.scenarios import SCENARIOS, Scenario

REPO = Path(__file__).resolve().parent.parent
SMALL = dict(learning_starts=16, batch_size=8, buffer_size=64, max_episode_steps=30, target_sync=5)


def _cli_config(base, *sets: str) -> Config:
    """The config `aqrr train --set ...` builds over `base`, through the command's own argument parsing."""
    args = build_parser().parse_args(["train", "--out", "unused", *(x for s in sets for x in ("--set", s))])
    return _parse_overrides(base, args.overrides)


def _spec_config(variant: str, set_yaml: str) -> Config:
    raw = yaml.safe_load(
        f"cells: [{{name: a, variant: {variant}, scenario: fixed, seeds: 1, episodes: 100, set: {set_yaml}}}]"
    )
    return parse_spec(raw)[0].config


def test_the_command_line_and_a_spec_read_the_same_values_alike():
    sets = ("snapshot_every=null", "hidden=32,16", "lr=1e-3", "target_cache=false", "gamma=0.9", "n_step=3")
    yaml_set = (
        "{snapshot_every: null, hidden: [32, 16], lr: 1e-3, target_cache: false, gamma: 0.9, n_step: 3}"
    )
    assert yaml.safe_load(yaml_set)["lr"] == "1e-3"  # PyYAML leaves 1e-3 a string: the parser reads it
    cli, spec = _cli_config(preset("ddqn"), *sets), _spec_config("ddqn", yaml_set)
    assert cli == spec and cli.to_dict() == spec.to_dict()
    assert (cli.snapshot_every, cli.hidden, cli.lr, cli.target_cache, cli.gamma, cli.n_step) == (
        None,
        (32, 16),
        0.001,
        False,
        0.9,
        3,
    )
    assert type(cli.lr) is float and type(cli.n_step) is int and type(cli.target_cache) is bool


def test_null_is_read_for_optional_fields_only():
    base = Config(snapshot_every=5)
    for text in ("null", "none", "NULL", None):
        assert base.with_values({"snapshot_every": text}).snapshot_every is None
    assert _cli_config(base, "snapshot_every=null").snapshot_every is None
    assert base.with_values({"snapshot_every": "7"}).snapshot_every == 7
    for field in ("gamma", "n_step", "hidden", "target_cache"):
        with pytest.raises(ConfigError, match=f"^{field}: cannot read null as "):
            Config.parse_value(field, None)


def test_bools_floats_and_tuples_from_text_and_yaml():
    for text, want in (("true", True), ("FALSE", False), ("1", True), ("0", False), (True, True), (0, False)):
        assert Config.parse_value("target_cache", text) is want
    assert Config.parse_value("lr", "1e-3") == 0.001 and Config.parse_value("lr", 5e-4) == 5e-4
    # A float field keeps an int an int, as the dataclass's own default (eps_decay_episodes = 90) is.
    assert Config.parse_value("eps_decay_episodes", 90) == 90 and type(Config.parse_value("lr", "2")) is int
    assert Config.parse_value("hidden", "64, 64") == (64, 64) == Config.parse_value("hidden", [64, 64])


BAD = [
    ("gamma=fast", "{gamma: fast}", "gamma: cannot read 'fast' as a number"),
    ("gamma=null", "{gamma: null}", "gamma: cannot read "),
    ("n_step=2.5", "{n_step: 2.5}", "n_step: cannot read "),
    ("hidden=64,x", "{hidden: [64, x]}", "hidden: cannot read "),
    ("target_cache=yes", "{target_cache: maybe}", "target_cache: cannot read "),
    ("snapshot_every=x", "{snapshot_every: x}", "snapshot_every: cannot read 'x' as an int or none"),
    ("selection=fast", "{selection: fast}", "selection must be one of"),  # read as text, refused by validate
]


@pytest.mark.parametrize("text,set_yaml,message", BAD)
def test_a_bad_value_is_one_line_through_either_path(tmp_path, capsys, text, set_yaml, message):
    assert main(["train", "--out", str(tmp_path / "run"), "--quiet", "--set", text]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    with pytest.raises(ConfigError, match=re.escape(message.split(":")[0])) as caught:
        _spec_config("ddqn", set_yaml)
    assert len(str(caught.value).splitlines()) == 1
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "argv,spellings",
    [
        (["--set", "episodes=4", "--episodes", "3"], ("--episodes 3", "--set episodes=4")),
        (["--set", "gamma=0.9", "--set", "gamma=0.8"], ("--set gamma=0.9", "--set gamma=0.8")),
    ],
)
def test_a_field_given_twice_is_refused(tmp_path, capsys, argv, spellings):
    assert main(["train", "--out", str(tmp_path / "run"), "--quiet", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "given twice" in err and all(s in err for s in spellings), err
    assert not (tmp_path / "run").exists()


def test_a_spec_cells_hash_does_not_tell_an_int_from_the_same_float():
    one, other = (
        parse_spec(yaml.safe_load(_CELL % v))[0] for v in ("{lr: 1, eps_decay_episodes: 90}", "{lr: 1.0}")
    )
    assert one.config_hash() == other.config_hash()
    changed = parse_spec(yaml.safe_load(_CELL % "{lr: 0.5}"))[0]
    assert changed.config_hash() != one.config_hash()


_CELL = "cells: [{name: a, variant: ddqn, scenario: fixed, seeds: 1, episodes: 3, set: %s}]"


def test_params_yaml_config_reads_through_the_parser():
    config = yaml.safe_load((REPO / "params.yaml").read_text())["config"]
    # What notebooks/train.py builds: the values exactly as given (eps_decay_episodes stays the int 90).
    cfg = preset("aqrr").with_values(config)
    assert cfg.to_dict() == preset("aqrr").replace(**config).to_dict()
    with pytest.raises(ConfigError, match="^lr: cannot read 'fast'"):
        preset("aqrr").with_values(dict(config, lr="fast"))


# --- `aqrr evaluate`'s defaults ------------------------------------------------------------------------


def test_evaluate_defaults_to_the_runs_scenario_and_its_held_out_maps(tmp_path):
    train(preset("ddqn").replace(episodes=1, **SMALL), [0], scenario="random", out=tmp_path, progress=False)
    held_out = SCENARIOS["random"].eval_map_seeds(EVAL_MAPS)
    plain = evaluate(tmp_path).table
    assert list(plain["map_seed"]) == held_out and min(held_out) >= 2**31
    pd.testing.assert_frame_equal(plain, evaluate(tmp_path, "random", held_out).table)
    with pytest.raises(ConfigError, match=r"map seed 3 is in the training range .*training_maps=True"):
        evaluate(tmp_path, map_seeds=[2**31, 3])
    assert list(evaluate(tmp_path, map_seeds=[3, 4], training_maps=True).table["map_seed"]) == [3, 4]


def test_evaluate_of_a_fixed_map_run_runs_its_one_map(tmp_path):
    train(preset("ddqn").replace(episodes=1, **SMALL), [0, 1], scenario="fixed", out=tmp_path, progress=False)
    assert list(evaluate(tmp_path).table["map_seed"]) == [-1, -1]


# --- --help ---------------------------------------------------------------------------------------------


def _help(monkeypatch, capsys, *argv: str) -> str:
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    return capsys.readouterr().out


def test_scenario_help_lists_every_registered_scenario(monkeypatch, capsys):
    monkeypatch.setitem(SCENARIOS, "maze", Scenario("maze", "a test maze", lambda _s: None, False, None))
    for command in ("train", "evaluate"):
        text = " ".join(_help(monkeypatch, capsys, command).split())
        assert all(name in text for name in SCENARIOS), text


@pytest.mark.parametrize("command", [(), ("train",), ("evaluate",), ("sweep",)])
def test_each_description_is_four_lines_and_a_pointer_to_its_doc(monkeypatch, capsys, command):
    text = _help(monkeypatch, capsys, *command)
    description = text.split("\n\n")[1].splitlines()
    pointer = " ".join(description)[" ".join(description).rindex("See ") :]
    before_pointer = " ".join(description).removesuffix(pointer)
    assert len(description) <= 5 and len(before_pointer) <= 4 * 80, description
    docs = re.findall(r"[\w/]+\.md", pointer)
    assert docs and all((REPO / d).is_file() for d in docs), pointer
    assert os.environ["COLUMNS"] == "80"
