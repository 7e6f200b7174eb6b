"""`aqrr sweep`: the SPEC's checks, the cell's resume rules without Ray, and on Ray (two nodes of one CPU, and
the local default) the same files as `aqrr train` + `aqrr evaluate` alone, resume after the driver's SIGKILL,
a killed worker retried, a failing cell reported alone.

Ray binds to the machine's own address unless it runs in a network namespace with only loopback, so every
Ray test runs its driver inside the namespace of one session-wide cluster (tests/sweep_cluster.py, started
under `unshare -n`), through `nsenter --net`. Both need root, as CI has."""

import contextlib
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import psutil
import pytest
import torch
import yaml

from aqrr.bench.sweep import idle_times
from aqrr.bench.sweep import main as bench_main
from aqrr.commands.cli import main
from aqrr.evaluation.greedy import evaluate
from aqrr.learning import batch
from aqrr.learning.loop import StoppedEarly
from aqrr.learning.rundir import EVAL, EVAL_PATHS, TRAINING_FILES, RunDir
from aqrr.learning.rundir import SWEEP_MARKER as MARKER
from aqrr.learning.training import train
from aqrr.sweep.cell import cell_state, run_cell
from aqrr.sweep.spec import load_spec, parse_spec
from aqrr.world import ENV_ID
from aqrr.world.scenarios import SCENARIOS

SMALL = {"learning_starts": 64, "batch_size": 32, "buffer_size": 2000, "target_sync": 20}
A = {"name": "ddqn-fixed", "variant": "ddqn", "scenario": "fixed", "seeds": 2, "episodes": 4, "set": SMALL}
B = {
    "name": "aqrr-random",
    "variant": "aqrr",
    "scenario": "random",
    "seeds": [3, 4],
    "episodes": 5,
    "set": {**SMALL, "gamma": 0.9},
    "eval": {"maps": 3},
}
GRID = {  # one cell, ms_ddqn-lr0.001, trained on random maps and evaluated on the fixed one
    "name": "{variant}-lr{lr}",
    "axes": {"variant": ["ms_ddqn"], "lr": [0.001]},
    "scenario": "random",
    "seeds": 2,
    "episodes": 5,
    "set": SMALL,
    "eval": {"scenario": "fixed"},
}
C = {k: v for k, v in GRID.items() if k not in ("axes", "name")} | {
    "name": "ms_ddqn-lr0.001",
    "variant": "ms_ddqn",
    "set": {**SMALL, "lr": 0.001},
}
LONG = {  # long enough to be caught between two of its checkpoints
    "name": "aqrr-long",
    "variant": "aqrr",
    "scenario": "random",
    "seeds": 3,
    "episodes": 20,
    "set": {**SMALL, "checkpoint_every": 2},
    "eval": {"maps": 2},
}
CELL_FILES = {*TRAINING_FILES, EVAL, EVAL_PATHS, MARKER}


@pytest.fixture(autouse=True)
def one_thread():
    """The references train in this process: with one torch thread, as a shared 2-core machine runs small
    nets far faster than with two. Results do not depend on it (the local-Ray test's cells use two)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def write_spec(path: Path, cells=(), grid=None) -> Path:
    spec = {"cells": list(cells)} | ({"grid": grid} if grid else {})
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


# --- references: each cell by `aqrr train` + `aqrr evaluate`, alone, in this process ---------------------


@pytest.fixture(scope="session")
def reference(tmp_path_factory):
    root, made = tmp_path_factory.mktemp("reference"), {}

    def get(cell: dict) -> Path:
        key = json.dumps(cell, sort_keys=True)
        if key not in made:
            made[key] = _reference(cell, root / str(len(made)))
        return made[key]

    return get


def _reference(cell: dict, out: Path) -> Path:
    seeds = cell["seeds"]
    n, offset = (seeds, 0) if isinstance(seeds, int) else (len(seeds), seeds[0])
    assert isinstance(seeds, int) or seeds == list(range(offset, offset + n))  # what --seed-offset can say
    sets = [x for k, v in cell["set"].items() for x in ("--set", f"{k}={v}")]
    argv = ["train", "--variant", cell["variant"], "--scenario", cell["scenario"], "--seeds", str(n)]
    argv += ["--seed-offset", str(offset), "--episodes", str(cell["episodes"]), "--out", str(out), "--quiet"]
    assert main(argv + sets) == 0
    ev = cell.get("eval", {})
    scenario = ev.get("scenario", cell["scenario"])
    argv = ["evaluate", str(out), "--scenario", scenario, "--out", str(out / "eval_cli.parquet")]
    assert main(argv + (["--maps", str(ev["maps"])] if "maps" in ev else [])) == 0
    # `aqrr evaluate` writes the table; the paths come from the same evaluation through the API.
    maps = SCENARIOS[scenario].eval_map_seeds(ev.get("maps", 100))
    result = evaluate(out, scenario, maps)
    RunDir(out).write_eval(result.table, result.paths)
    return out


def assert_same_cell(cell_dir: Path, ref_dir: Path) -> None:
    """The cell's files hold what `aqrr train` + `aqrr evaluate` of it alone wrote, wall times aside."""
    a, b = RunDir(cell_dir), RunDir(ref_dir)
    assert {p.name for p in cell_dir.iterdir()} == CELL_FILES  # no checkpoint, nothing half-written
    assert a.read_config() == b.read_config()
    assert a.read_episodes().drop(columns="wall_time").equals(b.read_episodes().drop(columns="wall_time"))
    wa, wb = a.read_weights(), b.read_weights()
    assert (wa["seeds"], wa["config"]) == (wb["seeds"], wb["config"])
    assert all(torch.equal(p, q) for p, q in zip(wa["params"], wb["params"], strict=True))
    assert a.read_traces() == b.read_traces()
    drop = {"wall_time_s", "wall_time_per_training_s"}
    assert {k: v for k, v in a.read_metrics().items() if k not in drop} == {
        k: v for k, v in b.read_metrics().items() if k not in drop
    }
    (ta, pa), (tb, pb) = a.read_eval(), b.read_eval()
    assert ta.equals(tb) and ta.equals(pd.read_parquet(ref_dir / "eval_cli.parquet"))
    assert all(np.array_equal(p, q) for p, q in zip(pa, pb, strict=True))


def marker(cell_dir: Path) -> dict:
    return json.loads((cell_dir / MARKER).read_text())


# --- the SPEC, checked before anything starts ------------------------------------------------------------

CELL = "cells: [{name: a, variant: ddqn, scenario: fixed, seeds: 2, episodes: 3%s}]"
BAD_SPECS = [
    (CELL.replace("ddqn", "dqn") % "", "unknown variant 'dqn'"),
    (CELL.replace("fixed", "maze") % "", "unknown scenario 'maze'"),
    (CELL % ", set: {colour: red}", "unknown config field 'colour'"),
    (CELL % ", set: {top_h: 1.5}", "top_h"),
    (CELL % ", set: {gamma: fast}", "gamma: cannot read 'fast' as a number"),
    (CELL % ", set: {hidden: [64, x]}", "hidden: cannot read [64, 'x'] as comma-separated ints"),
    (CELL % ", set: {gamma: null}", "gamma: cannot read null as a number"),
    (CELL % ", set: {target_cache: maybe}", "target_cache: cannot read 'maybe' as true or false"),
    (CELL % ", set: {episodes: 5}", "not under `set:`"),
    (CELL % ", colour: red", "unknown key(s) colour"),
    (CELL % ", eval: {maps: 5}", "has one map"),
    (CELL % ", device: tpu", "device must be cpu or cuda"),
    (CELL.replace("seeds: 2", "seeds: 0") % "", "seeds must be a count >= 1"),
    (CELL.replace("seeds: 2", "seeds: [1, 1]") % "", "seeds must be distinct"),
    (CELL.replace("episodes: 3", "episodes: -1") % "", "episodes must be an integer >= 1"),
    (CELL.replace(", episodes: 3", "") % "", "missing episodes"),
    (CELL.replace("name: a", "name: ../a") % "", "cell name '../a'"),
    (
        "cells: [{name: a, variant: ddqn, scenario: fixed, seeds: 1, episodes: 1}, "
        "{name: a, variant: aqrr, scenario: fixed, seeds: 1, episodes: 1}]",
        "duplicate cell name 'a'",
    ),
    ("grid: {axes: {varient: [ddqn]}, scenario: fixed, seeds: 1, episodes: 1}", "axis 'varient'"),
    ("grid: {name: '{x}', axes: {variant: [ddqn]}, scenario: fixed, seeds: 1, episodes: 1}", "name template"),
    ("cells: [{name: a", "is not valid YAML"),
    ("- a\n- b\n", "expected a mapping"),
    ("cells: []", "no cells"),
    (None, "cannot read SPEC"),
]


@pytest.mark.parametrize("text,message", BAD_SPECS)
def test_a_bad_spec_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, text, message):
    spec, out = tmp_path / "spec.yaml", tmp_path / "out"
    if text is not None:
        spec.write_text(text)
    assert main(["sweep", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_dry_run_prints_the_grid_expanded_and_runs_nothing(tmp_path, capsys):
    grid = {"axes": {"variant": ["ddqn", "aqrr"], "gamma": [0.6, 0.9]}, "scenario": "fixed"}
    spec = write_spec(tmp_path / "spec.yaml", [A], grid | {"seeds": 2, "episodes": 3})
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    rows = capsys.readouterr().out.splitlines()
    names = ["ddqn-fixed", "ddqn-gamma0.6", "ddqn-gamma0.9", "aqrr-gamma0.6", "aqrr-gamma0.9"]
    assert [r.split()[0] for r in rows[1:-1]] == names  # explicit cells first, then the product, in order
    assert all(r.split()[-2] == "run" for r in rows[1:-1])
    tasks = {r.split()[0]: r.split()[-1] for r in rows[1:-1]}
    assert tasks["ddqn-gamma0.6"] == tasks["ddqn-gamma0.9"] != tasks["ddqn-fixed"]  # A's SMALL set differs
    assert tasks["aqrr-gamma0.6"] == tasks["aqrr-gamma0.9"] != tasks["ddqn-gamma0.6"]
    assert rows[-1] == "3 task(s) for 5 cell(s), up to 4 rows each"
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--dry-run", "--no-group"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "5 task(s) for 5 cell(s), up to 2 rows each"
    assert not (tmp_path / "out").exists()


def test_the_benchmarks_ray_overhead_is_the_busiest_nodes_idle_time():
    def cell(node, own_s):
        return {"node": node, "import_s": 0.5, "train_s": own_s - 1.0, "eval_s": 0.5}

    idle = idle_times(10.0, [cell("a", 4.0), cell("a", 5.0), cell("b", 6.0)], nodes=3)
    assert sorted(idle) == [1.0, 4.0, 10.0]  # the third node ran nothing


@pytest.mark.parametrize(
    "argv, message",
    [(["--repeat", "0"], "--repeat must be at least 1"), (["--variant", "nope"], "unknown variant 'nope'")],
)
def test_the_benchmark_refuses_bad_sizes_in_one_line(capsys, argv, message):
    with pytest.raises(SystemExit) as stop:
        bench_main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and message in err[-1] and "Traceback" not in "".join(err)


def test_load_spec_reads_a_file(tmp_path):
    cells = load_spec(write_spec(tmp_path / "spec.yaml", [A, B], GRID))
    assert [c.name for c in cells] == [A["name"], B["name"], C["name"]]
    assert cells[1].seeds == (3, 4) and cells[1].map_seeds() == SCENARIOS["random"].eval_map_seeds(3)
    assert cells[2].eval_scenario == "fixed" and cells[2].eval_maps is None


def test_the_hash_covers_what_decides_the_files_and_nothing_else():
    def cell(**changes):
        return parse_spec({"cells": [dict(B, **changes)]})[0]

    c = cell()
    assert c.run_record() == batch.run_record(c.config, list(c.seeds), c.scenario, ENV_ID, "cpu")
    base = c.config_hash()
    assert cell().config_hash() == base and cell(name="other").config_hash() == base
    for changed in (cell(seeds=[3, 5]), cell(episodes=6), cell(eval={"maps": 4}), cell(set={"gamma": 0.9})):
        assert changed.config_hash() != base
    assert cell(set={**SMALL, "gamma": "0.9"}).config_hash() == base  # a string is read as --set reads it


# --- a cell's life without Ray ---------------------------------------------------------------------------


def test_a_cell_is_written_kept_reevaluated_and_retrained_as_its_spec_changes(tmp_path, reference):
    cell_dir = tmp_path / "a"
    (cell,) = parse_spec({"cells": [A]})
    assert run_cell(cell, cell_dir)["status"] == "ran"
    assert_same_cell(cell_dir, reference(A))
    stamp = {n: (cell_dir / n).stat().st_mtime_ns for n in (*TRAINING_FILES, EVAL)}

    assert run_cell(cell, cell_dir)["status"] == "skipped"
    assert stamp == {n: (cell_dir / n).stat().st_mtime_ns for n in stamp}

    (other_eval,) = parse_spec({"cells": [A | {"eval": {"scenario": "random", "maps": 2}}]})
    assert cell_state(other_eval, RunDir(cell_dir)) == "evaluate"
    assert run_cell(other_eval, cell_dir)["status"] == "evaluated"  # the training is kept
    assert all((cell_dir / n).stat().st_mtime_ns == stamp[n] for n in TRAINING_FILES)
    assert len(RunDir(cell_dir).read_eval()[0]) == 4 and marker(cell_dir)["hash"] == other_eval.config_hash()

    changed = A | {"set": {**SMALL, "gamma": 0.8}}
    assert run_cell(parse_spec({"cells": [changed]})[0], cell_dir)["status"] == "ran"
    assert_same_cell(cell_dir, reference(changed))


def test_an_interrupted_cell_resumes_from_its_checkpoint_and_another_runs_checkpoint_is_cleared(
    tmp_path, reference
):
    spec = A | {"set": {**SMALL, "checkpoint_every": 1}}
    (cell,) = parse_spec({"cells": [spec]})
    cell_dir = tmp_path / "a"

    def cut(c) -> None:
        with pytest.raises(StoppedEarly):
            kwargs = dict(trace_seeds=c.trace_seeds, trace_episodes=c.trace_episodes, progress=False)
            train(c.config, list(c.seeds), c.scenario, out=cell_dir, stop_after_checkpoints=1, **kwargs)

    cut(cell)
    assert cell_state(cell, RunDir(cell_dir)) == "resume"
    assert run_cell(cell, cell_dir)["status"] == "resumed"
    assert_same_cell(cell_dir, reference(spec))

    (plain,) = parse_spec({"cells": [A]})
    (cell_dir / MARKER).unlink()
    cut(cell)  # a checkpoint of another config where `plain` is to go: trained afresh
    assert cell_state(plain, RunDir(cell_dir)) == "fresh"
    assert run_cell(plain, cell_dir)["status"] == "ran"
    assert_same_cell(cell_dir, reference(A))


def test_a_cell_on_a_moving_scenario_is_named_and_is_what_train_and_evaluate_give_alone(tmp_path, reference):
    spec = A | {"name": "ddqn-moving", "scenario": "moving_random", "eval": {"maps": 2}}
    (cell,) = parse_spec({"cells": [spec]})
    assert run_cell(cell, tmp_path / "m")["status"] == "ran"
    assert_same_cell(tmp_path / "m", reference(spec))
    assert RunDir(tmp_path / "m").read_eval()[0]["time_aware_path"].notna().all()


def test_a_cells_files_do_not_depend_on_its_torch_threads(tmp_path, reference):
    """--cpus-per-cell N trains with N threads; the references train with one."""
    (cell,) = parse_spec({"cells": [B]})
    run_cell(cell, tmp_path / "b", threads=2)
    assert_same_cell(tmp_path / "b", reference(B))


def test_a_cell_imports_nothing_of_aqrr_study(tmp_path):
    """A sweep stage depends on aqrr/world, learning, evaluation and sweep only: a cell run, imports and all,
    must not reach aqrr.study (else editing the reports would not rerun a stage whose code it ran)."""
    cell = {"name": "c", "variant": "ddqn", "scenario": "random", "seeds": 1, "episodes": 1, "set": SMALL}
    code = (
        "import sys, aqrr.sweep.executor\n"
        "from aqrr.sweep.cell import run_cell\n"
        "from aqrr.sweep.spec import parse_spec\n"
        f"cell = dict({cell!r}, eval={{'maps': 2}})\n"
        f"run_cell(parse_spec({{'cells': [cell]}})[0], {str(tmp_path / 'c')!r}, threads=1)\n"
        "print(sorted(m for m in sys.modules if m.startswith('aqrr.study')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
    assert (tmp_path / "c" / MARKER).is_file()


# --- on Ray ----------------------------------------------------------------------------------------------

HELPER = Path(__file__).with_name("sweep_cluster.py")
RAY = pytest.mark.slow  # together about two minutes, and they need root: not in the edit-test loop


@dataclass
class Cluster:
    pid: int
    """The helper process: its network namespace is where every driver runs; its descendants are Ray's."""
    address: str
    tmp: Path

    def command(self, spec: Path, out: Path, *args: str, local: bool = False) -> list[str]:
        argv = ["nsenter", f"--net=/proc/{self.pid}/ns/net", "--", sys.executable, "-m", "aqrr.commands.cli"]
        argv += ["sweep", str(spec), "--out", str(out), "--quiet", *args]
        return argv + ([] if local else ["--address", self.address])

    def env(self) -> dict:
        # TMPDIR: the local Ray's directory, short and removed with the cluster's. HOME: the local Ray writes
        # its token under ~/.ray, which is not the test's to touch.
        env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", TMPDIR=str(self.tmp), HOME=str(self.tmp))
        env.pop("RAY_ADDRESS", None)
        return env

    def sweep(self, spec: Path, out: Path, *args: str, local: bool = False) -> subprocess.CompletedProcess:
        cmd = self.command(spec, out, *args, local=local)
        return subprocess.run(cmd, capture_output=True, text=True, env=self.env(), timeout=600)

    def popen(self, spec: Path, out: Path, *args: str, local: bool = False) -> subprocess.Popen:
        cmd = self.command(spec, out, *args, local=local)
        return subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=self.env()
        )


@pytest.fixture(scope="session")
def cluster():
    if os.geteuid() != 0 or not all(shutil.which(tool) for tool in ("unshare", "nsenter", "ip")):
        pytest.skip("the Ray tests need root, unshare, nsenter and ip (a loopback-only network namespace)")
    tmp = Path(tempfile.mkdtemp(prefix="aqrr-ray-test-", dir="/tmp"))
    netns = ["unshare", "-n", "sh", "-c", 'ip link set lo up; exec "$0" "$@"']
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", HOME=str(tmp))
    argv = netns + [sys.executable, str(HELPER), str(tmp)]
    proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    try:
        if not select.select([proc.stdout], [], [], 180)[0]:
            pytest.fail("the two-node Ray cluster did not start within 180 s")
        address = proc.stdout.readline().strip()
        assert address, f"the Ray cluster did not start (exit code {proc.poll()})"
        yield Cluster(proc.pid, address, tmp)
    finally:
        proc.stdin.close()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(tmp, ignore_errors=True)


def summary(stdout: str) -> dict[str, list[str]]:
    """cell -> its row of the summary table (Ray may print its own lines before it, e.g. a worker's death)."""
    lines = stdout.splitlines()
    start = max(i for i, line in enumerate(lines) if line.startswith("cell "))
    rows = [line.split() for line in lines[start + 1 :] if line.strip()]
    assert rows[-1][1] == "cells"  # the tally ends the table
    return {row[0]: row[1:] for row in rows[:-1]}


def statuses(stdout: str) -> dict[str, str]:
    return {name: row[0] for name, row in summary(stdout).items()}


@pytest.fixture(scope="session")
def two_node_sweep(cluster, tmp_path_factory):
    root = tmp_path_factory.mktemp("two-nodes")
    spec, out = write_spec(root / "spec.yaml", [A, B], GRID), root / "out"
    return spec, out, cluster.sweep(spec, out)


@RAY
def test_on_two_nodes_each_cell_is_what_aqrr_train_and_evaluate_give_alone(two_node_sweep, reference):
    spec, out, run = two_node_sweep
    assert run.returncode == 0, run.stderr
    assert statuses(run.stdout) == dict.fromkeys([A["name"], B["name"], C["name"]], "ran")
    for cell in (A, B, C):
        assert_same_cell(out / cell["name"], reference(cell))
    assert len({marker(out / c["name"])["node"] for c in (A, B, C)}) == 2  # both nodes worked
    assert {row[1] for row in summary(run.stdout).values()} == {"1"}  # tries: each started once
    assert not (out / ".sweep-token").exists() and not (out / ".sweep-starts").exists()


@RAY
def test_a_rerun_keeps_finished_cells_and_reruns_a_changed_one(cluster, two_node_sweep, reference, tmp_path):
    spec, first, run = two_node_sweep
    assert run.returncode == 0, run.stderr
    out = tmp_path / "out"
    shutil.copytree(first, out)
    stamp = {c: (out / c / "weights.pt").stat().st_mtime_ns for c in (A["name"], C["name"])}
    again = cluster.sweep(spec, out)
    assert again.returncode == 0 and set(statuses(again.stdout).values()) == {"skipped"}, again.stderr

    changed = B | {"set": {**SMALL, "gamma": 0.8}}
    rerun = cluster.sweep(write_spec(tmp_path / "changed.yaml", [A, changed], GRID), out)
    assert rerun.returncode == 0, rerun.stderr
    assert statuses(rerun.stdout) == {A["name"]: "skipped", B["name"]: "ran", C["name"]: "skipped"}
    assert_same_cell(out / B["name"], reference(changed))
    assert stamp == {c: (out / c / "weights.pt").stat().st_mtime_ns for c in stamp}


@RAY
def test_a_diverging_cell_fails_alone_in_one_line(cluster, reference, tmp_path):
    nan = {"name": "nan", "variant": "ddqn", "scenario": "random", "seeds": [3], "episodes": 50}
    nan["set"] = {**SMALL, "lr": 1e30}
    out = tmp_path / "out"
    run = cluster.sweep(write_spec(tmp_path / "spec.yaml", [nan, A]), out)
    assert run.returncode == 1
    failures = [line for line in run.stderr.splitlines() if "failed" in line]
    assert len(failures) == 1 and failures[0].startswith("aqrr sweep: cell nan failed: TrainingDiverged: ")
    assert statuses(run.stdout) == {"nan": "failed", A["name"]: "ran"}
    assert not (out / "nan" / MARKER).exists()
    trace = (out / "nan" / "sweep-error.txt").read_text()
    assert trace.startswith("TrainingDiverged: ") and "learner.py" in trace
    assert_same_cell(out / A["name"], reference(A))


@RAY
def test_cells_that_share_a_batch_run_as_one_task_each_as_alone(cluster, reference, tmp_path):
    # Two episodes each: their group's work (8 row-episodes) is no more than one node's share of the sweep's
    # (16), so the group is not split to give both nodes work.
    twins = [
        B | {"name": f"aqrr-random-{g}", "episodes": 2, "set": {**SMALL, "gamma": g}} for g in (0.6, 0.9)
    ]
    out = tmp_path / "out"
    run = cluster.sweep(write_spec(tmp_path / "spec.yaml", [A, *twins]), out, "--max-rows", "4")
    assert run.returncode == 0, run.stderr
    assert statuses(run.stdout) == dict.fromkeys([A["name"], *(t["name"] for t in twins)], "ran")
    for cell in (A, *twins):
        assert_same_cell(out / cell["name"], reference(cell))
    assert [marker(out / t["name"])["group_size"] for t in twins] == [2, 2]
    assert marker(out / A["name"])["group_size"] == 1
    assert marker(out / twins[0]["name"])["started_at"] == marker(out / twins[1]["name"])["started_at"]


@RAY
def test_more_cpus_per_cell_than_a_node_has_is_refused_before_anything_is_written(cluster, tmp_path):
    run = cluster.sweep(write_spec(tmp_path / "spec.yaml", [A]), tmp_path / "out", "--cpus-per-cell", "2")
    assert run.returncode == 2 and not (tmp_path / "out").exists()
    assert run.stderr.strip().splitlines()[-1].startswith("aqrr sweep: error: --cpus-per-cell 2: no node")


def wait_for(condition, proc: subprocess.Popen, what: str, timeout: float = 300) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert proc.poll() is None, f"the sweep ended before {what}: {proc.communicate()}"
        assert time.monotonic() < end, f"no {what} within {timeout} s"
        time.sleep(0.02)


@RAY
def test_a_worker_killed_mid_cell_is_retried_with_the_same_result(cluster, reference, tmp_path):
    out = tmp_path / "out"
    cell_dir = out / LONG["name"]
    proc = cluster.popen(write_spec(tmp_path / "spec.yaml", [LONG]), out)
    try:
        wait_for(lambda: (cell_dir / "checkpoint.pt").exists(), proc, "a checkpoint")
        title = f"ray::aqrr-cell:{LONG['name']}"
        workers = [p for p in psutil.Process(cluster.pid).children(recursive=True) if _title(p) == title]
        assert len(workers) == 1 and not (cell_dir / MARKER).exists()
        workers[0].send_signal(signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert summary(stdout)[LONG["name"]][:2] == ["resumed", "2"]  # the second try went on from the checkpoint
    assert_same_cell(cell_dir, reference(LONG))


def _title(p: psutil.Process) -> str:
    try:
        return (p.cmdline() or [""])[0]
    except psutil.Error:  # gone meanwhile, or not ours to read
        return ""


@RAY
def test_a_sweep_killed_and_rerun_ends_as_an_uninterrupted_one(cluster, reference, tmp_path):
    """The local Ray (no --address), cells in another order than the two-node sweep's: SIGKILL the driver
    once a cell is done and another has a checkpoint, then rerun."""
    spec, out = write_spec(tmp_path / "spec.yaml", [LONG, A, B]), tmp_path / "out"
    proc = cluster.popen(spec, out, local=True)
    try:

        def done_and_cut() -> bool:
            done = [d for d in out.glob("*") if (d / MARKER).exists()]
            return bool(done) and any((d / "checkpoint.pt").exists() and d not in done for d in out.glob("*"))

        wait_for(done_and_cut, proc, "one cell done and another checkpointed")
        # Its own workers only: another sweep on the machine (a study run beside the tests) is not ours.
        mine = psutil.Process(proc.pid).children(recursive=True)
        workers = [p for p in mine if _title(p).startswith("ray::aqrr-cell:")]
        assert workers, "the sweep's cell workers are not among its descendants"
        proc.send_signal(signal.SIGKILL)
        # Its local Ray dies with it, but a cell's worker can take seconds to notice and may finish its cell
        # meanwhile, leaving nothing to resume: kill the cells' workers at once too, as a crash of the
        # machine would.
        for worker in workers:
            with contextlib.suppress(psutil.Error):
                worker.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        # Wait until every worker is gone, so that the rerun's are the only ones writing.
        _, alive = psutil.wait_procs(workers, timeout=60)
        assert not alive, "the killed sweep's worker outlived it by 60 s"
    finally:
        proc.kill()
    cut = {d.name for d in out.glob("*") if (d / "checkpoint.pt").exists() and not (d / MARKER).exists()}
    assert cut, "the cut cell finished before its worker was killed"
    rerun = cluster.sweep(spec, out, local=True)
    assert rerun.returncode == 0, rerun.stderr
    status = statuses(rerun.stdout)
    assert "skipped" in status.values()  # the cell that was done
    # The cut cell goes on from its checkpoint, or only evaluates where the kill came after its training.
    assert all(status[name] in ("resumed", "evaluated") for name in cut)
    for cell in (A, LONG, B):
        assert_same_cell(out / cell["name"], reference(cell))
