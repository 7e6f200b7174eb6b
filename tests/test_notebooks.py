"""Every notebook script is paired with an .ipynb in sync with it, and the pipeline passes only parameters
that the notebook declares (papermill merely warns about unknown ones)."""

import re
from pathlib import Path

import jupytext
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
