"""Every notebook script is paired with an .ipynb in sync with it, the pipeline passes only parameters that
the notebook declares (papermill merely warns about unknown ones), and the train notebook trains with worker
processes forked from its kernel."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jupytext
import pandas as pd
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = sorted((ROOT / "notebooks").glob("*.py"))


def _cells(nb):
    return [(c.cell_type, c.source.strip(), sorted(c.metadata.get("tags", []))) for c in nb.cells]


def test_there_are_notebooks():
    assert {p.stem for p in SCRIPTS} >= {"train", "report"}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_pair_in_sync(script):
    ipynb = script.with_suffix(".ipynb")
    assert ipynb.exists(), f"{ipynb.name} missing: run `jupytext --sync {script.relative_to(ROOT)}`"
    py_nb, ipynb_nb = jupytext.read(script), jupytext.read(ipynb)
    assert _cells(py_nb) == _cells(ipynb_nb), (
        f"{script.name} and {ipynb.name} differ: run `jupytext --sync {script.relative_to(ROOT)}`"
    )
    assert all(not c.get("outputs") for c in ipynb_nb.cells if c.cell_type == "code"), (
        "commit it without outputs"
    )


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_kernel_and_parameters_cell(script):
    nb = jupytext.read(script)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    tagged = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1, "exactly one cell tagged `parameters`"


def _declared(script: Path) -> set[str]:
    (cell,) = [c for c in jupytext.read(script).cells if "parameters" in c.metadata.get("tags", [])]
    return set(re.findall(r"^(\w+)\s*=", cell.source, flags=re.M))


def test_dvc_passes_only_declared_parameters():
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    for name, script in (("train", "train.py"), ("report", "report.py")):
        passed = set(re.findall(r"-p (\w+) ", stages[name]["cmd"]))
        assert passed, name
        assert passed <= _declared(ROOT / "notebooks" / script), passed - _declared(
            ROOT / "notebooks" / script
        )


@pytest.mark.slow
def test_train_notebook_trains_with_two_workers_from_its_kernel(tmp_path):
    """The smoke pipeline trains with one worker (a worker server costs each stage ~15 s on a slow host), so
    this runs the train notebook once as a stage does, with two worker processes forked from its kernel."""
    tmp = tmp_path / "tmp"  # the kernel's temp dir, to see what it leaves in it
    tmp.mkdir()
    nb = tmp_path / "train.ipynb"
    jupytext.write(jupytext.read(ROOT / "notebooks" / "train.py"), nb)
    bin_dir = Path(sys.executable).parent
    env = dict(os.environ, TMPDIR=str(tmp))  # papermill by its path: its kernel runs this interpreter
    args = dict(scenario="fixed", variant="aqrr", seeds=2, episodes=1, threads=1, workers=2, out="run",
                metrics="m.json", trace_seeds=1, trace_episodes=1)  # fmt: skip
    cmd = [str(bin_dir / "papermill"), "--no-progress-bar", str(nb), str(tmp_path / "out.ipynb")]
    for k, v in args.items():
        cmd += ["-p", k, str(v)]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    run = tmp_path / "run"
    assert "train fixed (2 workers)" in (tmp_path / "out.ipynb").read_text()  # the progress bar's name
    assert sorted(pd.read_parquet(run / "episodes.parquet")["seed"].unique()) == [0, 1]
    assert set(json.loads((tmp_path / "m.json").read_text())) >= {"last10_return", "eval_success_rate"}
    assert (tmp_path / "run.rrd").is_file()
    assert not (run / "shards").exists() and not (run / "checkpoint.pt").exists()
    # A kernel that still ran its worker server at shutdown left one of these behind.
    assert not list(tmp.glob("pymp-*")), sorted(p.name for p in tmp.iterdir())
