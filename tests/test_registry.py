"""The study's axes are declared once: the pipeline's lists equal the registries', and a scenario or a variant
added to the registries alone trains, evaluates and records with no other edit. (That it appears in the
report's tables is tests/test_report.py's.) Run directories load as data only."""

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from aqrr.commands.cli import main
from aqrr.errors import ConfigError
from aqrr.evaluation import recording
from aqrr.evaluation.greedy import evaluate
from aqrr.learning import variants
from aqrr.learning.rundir import RunDir
from aqrr.learning.training import train
from aqrr.learning.variants import VARIANTS, Variant
from aqrr.world import maps
from aqrr.world.scenarios import SCENARIOS, Scenario, moving_scenarios, paper_scenarios, study_scenarios

REPO = Path(__file__).resolve().parent.parent
SMALL = dict(learning_starts=16, batch_size=8, buffer_size=64, max_episode_steps=40, target_sync=5)

# A one-map scenario of our own: two circles on the straight line from start to goal.
MAZE = maps.Map(
    obstacles=np.array([[8.0, 8.0, 2.0], [16.0, 16.0, 2.0]]),
    start=np.array([3.0, 3.0]),
    goal=np.array([22.0, 22.0]),
    heading=0.0,
)


def test_params_lists_are_the_registries():
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    assert params["study"]["scenarios"] == list(study_scenarios())
    assert params["study"]["variants"] == list(variants.study_variants())


def test_the_report_stage_depends_on_every_train_stage():
    report = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]["report"]
    deps = set(report["deps"])
    want = {
        f"runs/{s}/{v}{ext}"
        for s in study_scenarios()
        for v in variants.study_variants()
        for ext in ("", ".ipynb")
    }
    assert want <= deps, f"dvc.yaml's report stage misses {sorted(want - deps)}"


def test_roles_and_lookups():
    assert variants.paper_variants() == ("ddqn", "ms_ddqn", "ecms_ddqn", "aqrr")
    assert variants.ablation_variants() == ("ddqn", "avg_only", "redist_only", "prio_only", "aqrr")
    assert variants.method() == "aqrr" and variants.BASELINE == "ddqn"
    assert variants.label("aqrr") == "AQRR-DDQN" and variants.label("unknown") == "unknown"
    with pytest.raises(ConfigError, match="unknown variant 'x'; choose one of: ddqn"):
        variants.variant("x")
    with pytest.raises(ConfigError, match="role must be one of"):
        Variant("x", VARIANTS["ddqn"].config, "X", "C0", "favourite")
    assert SCENARIOS["random"].eval_map_seeds(2) == [2**31, 2**31 + 1]
    assert SCENARIOS["fixed"].eval_map_seeds(2) is None
    assert [SCENARIOS[s].table_name for s in SCENARIOS] == [
        "table2_fixed", "table3_random", "table_blocked", "table_moving_fixed", "table_moving_random"
    ]  # fmt: skip
    # blocked is the sensitivity study's alone; the moving ones are the main study's, without a paper table.
    assert study_scenarios() == ("fixed", "random", "moving_fixed", "moving_random")
    assert paper_scenarios() == ("fixed", "random")
    assert moving_scenarios() == ("moving_fixed", "moving_random")
    assert all(SCENARIOS[SCENARIOS[s].still_twin].motion is None for s in moving_scenarios())
    assert SCENARIOS["blocked"].eval_map_seeds(1) == [2**32]


def test_a_registered_scenario_and_variant_train_evaluate_and_record(tmp_path, monkeypatch):
    monkeypatch.setitem(SCENARIOS, "maze", Scenario("maze", "a test maze", lambda _s: MAZE, False, None))
    wide = Variant("wide", VARIANTS["ddqn"].config.replace(hidden=(16,)), "wide", "C7", "ablation")
    monkeypatch.setitem(VARIANTS, "wide", wide)
    assert "wide" in variants.ablation_variants() and variants.PRESETS["wide"] is wide.config

    cfg = variants.preset("wide").replace(episodes=3, **SMALL)
    res = train(
        cfg,
        [0, 1],
        scenario="maze",
        out=tmp_path / "run",
        progress=False,
        trace_seeds=[0],
        trace_episodes=[2],
    )
    assert len(res.episodes) == 6
    # Every episode ran on the maze: its start, and the traced episode's obstacles.
    assert res.traces[0]["obstacles"] == MAZE.obstacles.tolist() and res.traces[0]["start"] == [3.0, 3.0]

    ev = evaluate(tmp_path / "run", scenario="maze", map_seeds=SCENARIOS["maze"].eval_map_seeds(5))
    assert list(ev.table["map_seed"]) == [-1, -1]  # one map, one rollout per seed
    assert ev.table["shortest_path"].iloc[0] > np.linalg.norm(MAZE.goal - MAZE.start)  # the circles block it
    rrd = recording.write_recording(
        tmp_path / "maze.rrd",
        scenario="maze",
        variant="wide",
        traces=res.traces,
        episodes=res.episodes,
        eval_table=ev.table,
        eval_paths=ev.paths,
    )
    assert rrd.stat().st_size > 0


class _Touch:
    """Unpickling this would create `marker`: the code a malicious weights file could run."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_weights_file_carrying_code_is_refused_in_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    cfg = variants.preset("ddqn").replace(episodes=1, **SMALL)
    train(cfg, [0], out=run, progress=False)
    marker = tmp_path / "pwned"
    w = torch.load(run / "weights.pt", weights_only=True)
    torch.save({**w, "extra": _Touch(marker)}, run / "weights.pt")

    assert main(["evaluate", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert "weights.pt is not a weights file of aqrr train" in err and "refused" in err
    assert len(err.splitlines()) == 1
    assert not marker.exists()


def test_a_checkpoint_carrying_code_is_refused(tmp_path):
    run = RunDir(tmp_path / "run")
    marker = tmp_path / "pwned"
    cfg = variants.preset("ddqn").replace(episodes=2, checkpoint_every=1, **SMALL)
    train(cfg, [0], out=run.path, progress=False)
    torch.save({"format": 4, "env": _Touch(marker)}, run / "checkpoint.pt")
    with pytest.raises(ConfigError, match="checkpoint.pt is not a checkpoint of aqrr train"):
        train(cfg, [0], out=run.path, progress=False, resume=True)
    assert not marker.exists()


def test_a_fresh_interpreter_sees_the_registries():
    """`import aqrr` alone gives the presets and registers the env, as before the package had layers."""
    code = (
        "import aqrr, gymnasium; assert set(aqrr.PRESETS) >= {'ddqn', 'aqrr'}; "
        "gymnasium.make('aqrr/PathPlanning-v0', scenario='random')"
    )
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


# --- names and errors declared once ----------------------------------------------------------------------


def _python_files():
    return sorted((REPO / "aqrr").rglob("*.py"))


def test_run_directory_file_names_are_spelled_only_in_rundir():
    from aqrr.learning import rundir

    names = {
        v for k, v in vars(rundir).items() if k.isupper() and isinstance(v, str) and not k.startswith("_")
    }
    assert {"sweep.json", ".sweep-starts", "checkpoint.pt", "metrics.json"} <= names
    found = []
    for path in _python_files():
        if path.name == "rundir.py" and path.parent.name == "learning":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and node.value in names:
                found.append(f"{path.relative_to(REPO)}:{node.lineno} {node.value!r}")
    assert not found, found


def test_config_error_is_imported_from_aqrr_errors_only():
    elsewhere = [
        f"{path.relative_to(REPO)}:{node.lineno} from {node.module}"
        for path in [
            *_python_files(),
            *sorted((REPO / "tests").glob("*.py")),
            REPO / "notebooks" / "train.py",
        ]
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.ImportFrom)
        and node.module != "aqrr.errors"
        and any(a.name == "ConfigError" for a in node.names)
    ]
    assert not elsewhere, elsewhere
