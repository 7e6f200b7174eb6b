"""Every code dependency of a DVC stage is a folder (or the package root's own files), and it covers every
module of aqrr that the stage's code imports, at module level or inside a function (docs/study.md, "What a
stage depends on"). So moving a function inside a folder never touches a stage, and no stage misses a module
it runs."""

import ast
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
ROOT_FILES = {"aqrr/__init__.py", "aqrr/errors.py"}


def _module_file(name: str) -> Path | None:
    base = REPO / Path(*name.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.exists():
            return p
    return None


def _imports(path: Path) -> set[str]:
    """The aqrr modules one file imports (`from aqrr.x import y` counts aqrr.x.y where y is a module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            named = {f"{node.module}.{a.name}" for a in node.names}
            found |= {n for n in named if _module_file(n)}
    return {n for n in found if n == "aqrr" or n.startswith("aqrr.")}


def _closure(entries: list[Path]) -> set[Path]:
    """Every file of aqrr that importing the entries runs, the packages' __init__.py files included."""
    seen, todo = set(), list(entries)
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        for name in _imports(path):
            parts = name.split(".")
            for i in range(1, len(parts) + 1):
                f = _module_file(".".join(parts[:i]))
                if f is not None and f not in seen:
                    todo.append(f)
    return {p for p in seen if p.is_relative_to(REPO / "aqrr")}


def _stages() -> dict:
    return yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]


def _code_deps(stage: dict) -> list[str]:
    return [d for d in stage["deps"] if d == "aqrr" or d.startswith("aqrr/")]


def _uncovered(files: set[Path], deps: list[str]) -> set[str]:
    rel = {p.relative_to(REPO).as_posix() for p in files}
    return {f for f in rel if not any(f == d or f.startswith(d.rstrip("/") + "/") for d in deps)}


def test_every_code_dependency_is_a_folder_or_a_root_file():
    for name, stage in _stages().items():
        for dep in _code_deps(stage):
            assert dep in ROOT_FILES or (REPO / dep).is_dir(), f"stage {name}: {dep} is a file in a folder"


def test_the_train_stage_depends_on_every_module_its_notebook_runs():
    stage = _stages()["train"]
    missing = _uncovered(_closure([REPO / "notebooks" / "train.py"]), _code_deps(stage))
    assert not missing, f"the train stage runs {sorted(missing)} without depending on them"
    assert "aqrr" not in _code_deps(stage), "the train stage must not depend on all of aqrr/"


def test_the_sweep_stage_depends_on_every_module_a_cell_runs():
    """`aqrr sweep` enters through aqrr/commands/cli.py, which only parses arguments: cells run aqrr.sweep."""
    stage = _stages()["sweep"]
    missing = _uncovered(_closure(sorted((REPO / "aqrr" / "sweep").glob("*.py"))), _code_deps(stage))
    assert not missing, f"the sweep stage runs {sorted(missing)} without depending on them"
    assert "aqrr" not in _code_deps(stage), "the sweep stage must not depend on all of aqrr/"
    assert any(d.endswith(".yaml") for d in stage["deps"]), "the sweep stage depends on its SPEC"


def test_every_sweep_stage_depends_on_what_a_cell_runs():
    stages = _stages()
    for name in ("tuning_sweep", "judging_sweep"):
        assert _code_deps(stages[name]) == _code_deps(stages["sweep"]), name


def test_the_closure_follows_function_level_imports(tmp_path):
    """The checks above are only as good as the import reader: a lazy import inside a function counts."""
    entry = tmp_path / "entry.py"
    entry.write_text("def f():\n    from aqrr.world import scenarios\n    return scenarios\n")
    files = {p.relative_to(REPO).as_posix() for p in _closure([entry])}
    assert {"aqrr/__init__.py", "aqrr/world/__init__.py", "aqrr/world/scenarios.py"} <= files
