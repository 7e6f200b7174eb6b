"""Run the whole pipeline at smoke size: ``python -m aqrr.commands.smoke`` (``make smoke``).

Copies the repository (without .venv, runs, caches or the DVC cache) to $SMOKE_DIR or a temporary folder,
merges the ``smoke:`` section of params.yaml over the study protocol there, runs ``dvc repro`` (every train
stage and the report, every sensitivity sweep and its report, the tuning study's stages) and checks that the
reports, the tables, the figures and the recordings exist. The sweeps start a local Ray, so the whole run
goes inside a loopback-only network namespace (`NETNS`) where one can be made (root, ``unshare`` and ``ip``);
elsewhere Ray binds to the machine's address as it does by default. Nothing outside the copy is touched.
With $SMOKE_DIR set, the copy and its outputs stay there.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
# Not copied: the environment, every output, and caches (a stale run would hide a broken stage).
IGNORE = shutil.ignore_patterns(
    ".venv",
    "venv",
    ".git",
    "runs",
    "metrics",
    "reports",
    "dvc.lock",
    "cache",
    "tmp",
    "__pycache__",
    ".pytest_cache",
    ".ruff_cache",
    ".hypothesis",
    "*.egg-info",
    "*.rrd",
    ".ipynb_checkpoints",
)


def merge(base: dict, over: dict) -> dict:
    """Recursive dict merge: values of ``over`` win, nested sections are merged key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def smoke_params(params: dict) -> dict:
    if "smoke" not in params:
        raise SystemExit("params.yaml has no `smoke:` section")
    return merge({k: v for k, v in params.items() if k != "smoke"}, params["smoke"])


def prepare(dest: Path) -> Path:
    """Copy the repository to ``dest``/repo with smoke-size params and a fresh git + DVC state."""
    work = dest / "repo"
    if work.exists():
        shutil.rmtree(work)

    def ignore(folder, names):
        # $SMOKE_DIR may lie inside the repository: never copy the copy into itself.
        return set(IGNORE(folder, names)) | {
            n for n in names if (Path(folder) / n).resolve() == dest.resolve()
        }

    shutil.copytree(REPO, work, ignore=ignore)
    params = yaml.safe_load((work / "params.yaml").read_text())
    (work / "params.yaml").write_text(yaml.safe_dump(smoke_params(params), sort_keys=False))
    # DVC needs a git repository to write its .gitignore files; no commit is needed for `dvc repro`.
    subprocess.run(["git", "init", "-q"], cwd=work, check=True)
    return work


NETNS = ["unshare", "-n", "sh", "-c", 'ip link set lo up; exec "$0" "$@"']
"""A fresh network namespace with only loopback up, so that Ray binds to nothing outside the machine."""
SWEEP_FILES = (
    "reports/sensitivity.md",
    "reports/sensitivity/figures/horizon.png",
    "reports/tuning.md",
    "reports/tuning/chosen.yaml",
    "reports/tuning/headline.md",
    "reports/tuning/figures/heatmaps.png",
    "reports/tuning/figures/forest.png",
)
TUNING_STAGES = 6
"""tuning_spec, tuning_sweep, tuning_choice, judging_spec, judging_sweep, tuning."""


def can_isolate() -> bool:
    return os.geteuid() == 0 and all(shutil.which(t) for t in ("unshare", "ip"))


def expected_stages(sweeps_too: bool = True) -> int:
    """A train stage per study scenario and variant, and the report; a spec and a sweep stage per
    sensitivity sweep, and its report; the tuning study's stages."""
    from aqrr.learning.variants import study_variants
    from aqrr.study.sensitivity.questions import sweeps
    from aqrr.world.scenarios import study_scenarios

    study = len(study_scenarios()) * len(study_variants()) + 1
    return study + (2 * len(sweeps()) + 1 + TUNING_STAGES if sweeps_too else 0)


def check(work: Path) -> list[str]:
    """What is missing from a finished smoke run (empty when all is there)."""
    missing, stages = [], expected_stages()
    trains = expected_stages(False) - 1
    for rel in (
        "reports/README.md",
        "reports/tables/table2_fixed.md",
        "reports/tables/table3_random.csv",
        "reports/tables/ablation.md",
        "reports/tables/greedy_evaluation.csv",
        "reports/tables/claims.md",
        "reports/tables/table_moving_random.csv",
        "reports/tables/moving_leads.md",
        "reports/figures/learning_curves_fixed.png",
        "reports/figures/paths_fixed.png",
        "reports/figures/paths_random.png",
        "reports/figures/optimality_ratio.png",
        "reports/notebooks/report.html",
        "reports/recordings/greedy_paths.rrd",
        "dvc.lock",
        *SWEEP_FILES,
    ):
        if not (work / rel).is_file():
            missing.append(rel)
    if len(list((work / "runs").glob("*/*.rrd"))) != trains:
        missing.append("runs/<scenario>/<variant>.rrd for every train stage")
    if len(list((work / "metrics").glob("*.json"))) != trains:
        missing.append("metrics/<scenario>-<variant>.json for every train stage")
    if len(list((work / "reports" / "notebooks").glob("train-*.html"))) != trains:
        missing.append("reports/notebooks/train-<scenario>-<variant>.html for every train stage")
    lock = yaml.safe_load((work / "dvc.lock").read_text()) if (work / "dvc.lock").exists() else {}
    if len(lock.get("stages", {})) != stages:
        missing.append(f"dvc.lock with {stages} stages")
    return missing


def main(argv: list[str] | None = None) -> int:
    import argparse

    argparse.ArgumentParser(
        prog="python -m aqrr.commands.smoke",
        description="Run every pipeline stage at smoke size (params.yaml's `smoke:`) in a copy of the "
        "repository and check that every output is there. SMOKE_DIR=DIR keeps the copy and its outputs "
        "in DIR. See docs/study.md.",
    ).parse_args(argv)
    dest = Path(os.environ["SMOKE_DIR"]).resolve() if os.environ.get("SMOKE_DIR") else None
    keep = dest is not None
    dest = dest or Path(tempfile.mkdtemp(prefix="aqrr-smoke-"))
    dest.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    work = prepare(dest)
    # The stages call jupytext, papermill, jupyter and python through PATH: put this interpreter's first.
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    env.pop("SMOKE_DIR", None)
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    # The sweeps' Ray binds to this machine's address unless a loopback-only namespace holds it.
    cmd = [*NETNS, "dvc", "repro"] if can_isolate() else ["dvc", "repro"]
    print(f"smoke: dvc repro in {work}", flush=True)
    proc = subprocess.run(cmd, cwd=work, env=env)
    missing = check(work) if proc.returncode == 0 else ["dvc repro failed"]
    elapsed = time.time() - t0
    try:
        if missing:
            print(f"smoke FAILED after {elapsed:.0f} s: " + "; ".join(missing), file=sys.stderr)
            print(f"smoke: outputs left in {work}", file=sys.stderr)
            keep = True
            return 1
        print(f"smoke OK in {elapsed:.0f} s: {work / 'reports' / 'README.md'}")
        return 0
    finally:
        if not keep:
            shutil.rmtree(dest, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
