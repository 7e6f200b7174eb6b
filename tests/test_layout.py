"""What a train stage or a sweep cell runs imports nothing of a study, a bench or the commands: the DVC
train and sweep stages depend on these folders and the train notebook only, so editing a report never
retrains."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STAGE = [ROOT / "notebooks" / "train.py"] + sorted(
    p
    for folder in ("evaluation", "learning", "world", "sweep")
    for p in (ROOT / "aqrr" / folder).rglob("*.py")
)
FORBIDDEN = ("aqrr.study", "aqrr.bench", "aqrr.commands")


def _imports(path: Path, package: str = "") -> set[str]:
    """Every module an import statement in ``path`` names, at module level or inside a function; a relative
    import is resolved against ``package``, the package ``path`` lies in."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            names.add(module)
            names |= {f"{module}.{a.name}" for a in node.names}  # `from aqrr import study`
    return names


def _package(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).parent.parts)


def test_the_stage_modules_are_found():
    assert len(STAGE) > 20 and {p.parent.name for p in STAGE} >= {"evaluation", "learning", "world", "sweep"}


@pytest.mark.parametrize("path", STAGE, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_stage_module_imports_no_study_bench_or_command(path):
    bad = sorted(
        n for n in _imports(path, _package(path)) if any(n == f or n.startswith(f + ".") for f in FORBIDDEN)
    )
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_the_check_sees_an_import_inside_a_function(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("def f():\n    from aqrr.study import stats\n\n\ndef g():\n    import aqrr.bench.run\n")
    assert {"aqrr.study.stats", "aqrr.bench.run"} <= _imports(p)
    p.write_text("from ..commands import cli\nfrom . import maps\n")
    assert {"aqrr.commands.cli", "aqrr.world.maps"} <= _imports(p, "aqrr.world")


def test_no_module_is_longer_than_450_lines():
    long = {
        p.relative_to(ROOT).as_posix(): n
        for p in (ROOT / "aqrr").rglob("*.py")
        if (n := len(p.read_text().splitlines())) > 450
    }
    assert not long, f"over 450 lines: {long}"
