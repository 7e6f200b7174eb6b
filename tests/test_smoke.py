"""The pipeline at smoke size: `python -m aqrr.commands.smoke` runs every train stage and the report, every
sensitivity sweep and its report, and the tuning study's stages (dvc repro)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from aqrr.commands import smoke
from aqrr.study.sensitivity.questions import QUESTIONS


def test_smoke_params_merge_sizes_only():
    params = {
        "study": {"seeds": 100, "episodes": 100, "device": "cpu"},
        "config": {"max_episode_steps": 1000},
        "smoke": {"study": {"seeds": 2, "episodes": 3}},
    }
    got = smoke.smoke_params(params)
    assert got == {
        "study": {"seeds": 2, "episodes": 3, "device": "cpu"},
        "config": {"max_episode_steps": 1000},
    }


@pytest.mark.slow
def test_smoke_end_to_end(tmp_path):
    env = dict(os.environ, SMOKE_DIR=str(tmp_path))
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    proc = subprocess.run(
        [sys.executable, "-m", "aqrr.commands.smoke"], env=env, capture_output=True, text=True, timeout=1200
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    work = tmp_path / "repo"
    readme = (work / "reports" / "README.md").read_text()
    assert "Table 2" in readme and "Which of the paper's claims" in readme
    assert list((work / "runs").glob("*/*.rrd")), "no rerun recording"
    assert (work / "reports" / "notebooks" / "train-fixed-aqrr.html").exists()
    report = (work / "reports" / "sensitivity.md").read_text()
    assert "## What explains AQRR's gain" in report and "## Horizon" in report
    assert len(list((work / "reports" / "sensitivity" / "figures").glob("*.png"))) == len(QUESTIONS)
    tuning = (work / "reports" / "tuning.md").read_text()
    assert "## The answer" in tuning and "## The budget arm" in tuning
    headline = (work / "reports" / "tuning" / "headline.md").read_text().strip()
    assert headline in readme, "the main report quotes the tuning study's line"
