"""What runs inside one cell's Ray task: check that DIR is this sweep's, train and evaluate the cell into
DIR/<name>/ as `aqrr train` + `aqrr evaluate` would (or finish what an interrupted run left there), then
write its marker, holding the cell's hash: last and atomically, so a directory without it, or with another
hash, is never taken for a finished cell. `run_cell` is all of that without Ray.

Every file name comes from aqrr.learning.rundir, imported where used: it imports torch, which a Ray worker
then loads inside its first cell, where the time counts as the cell's (the marker's import_s) rather than as
Ray's. Nothing here imports aqrr.study: a sweep stage depends on aqrr/world, learning, evaluation and sweep.
"""

from __future__ import annotations

import dataclasses
import json
import socket
import time
import traceback
import uuid
from contextlib import suppress
from pathlib import Path
from typing import TYPE_CHECKING

from aqrr.errors import ConfigError
from aqrr.sweep.spec import Cell

if TYPE_CHECKING:
    from aqrr.learning.rundir import RunDir

STATUS = {"fresh": "ran", "resume": "resumed", "evaluate": "evaluated"}


def rd():
    """aqrr.learning.rundir, imported late (see above)."""
    from aqrr.learning import rundir

    return rundir


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def cell_state(cell: Cell, rundir: RunDir) -> str:
    """What a run must do for `cell` in `rundir`: 'complete' (nothing), 'evaluate' (its training is there),
    'resume' (from the checkpoint of the same run) or 'fresh'."""
    marker = read_json(rundir / rd().SWEEP_MARKER)
    if (
        isinstance(marker, dict)
        and marker.get("hash") == cell.config_hash()
        and rundir.is_trained()
        and rundir.has_eval()
    ):
        return "complete"
    if read_json(rundir / rd().CONFIG) != cell.run_record():
        return "fresh"
    # A fresh cell clears the old files before it trains, and training writes its files only once it has
    # finished: all of them beside this run's config.json are this run's finished training.
    if rundir.is_trained():
        return "evaluate"
    return "resume" if rundir.has_checkpoint() else "fresh"


def clear_outputs(rundir: RunDir) -> None:
    """Remove every file a cell writes (nothing else), so no file of an older run survives beside new ones."""
    r = rd()
    for name in (*r.TRAINING_FILES, r.EVAL, r.EVAL_PATHS, r.STAGE, r.SWEEP_MARKER, r.SWEEP_ERROR):
        (rundir / name).unlink(missing_ok=True)
    rundir.clear_checkpoints()


def run_cell(cell: Cell, cell_dir: str | Path, threads: int | None = None, extra: dict | None = None) -> dict:
    """Train and evaluate `cell` into `cell_dir` as `aqrr train` + `aqrr evaluate` would, or finish what an
    interrupted run left there; the marker last, with `extra` in it. Returns the marker (status 'skipped'
    when the cell was complete already)."""
    entered = time.time()
    import torch  # imports timed as the cell's own: a worker's first cell pays them, as `aqrr train` does

    from aqrr.learning.training import train

    if threads:
        torch.set_num_threads(threads)
    imported = time.time()
    rundir = rd().RunDir(cell_dir)
    state = cell_state(cell, rundir)
    if state == "complete":
        return _skipped(rundir)
    # While it is reworked the directory must not look complete.
    (rundir / rd().SWEEP_MARKER).unlink(missing_ok=True)

    def train_cell(resume: bool) -> None:
        train(
            cell.config,
            list(cell.seeds),
            scenario=cell.scenario,
            out=rundir.path,
            device=cell.device,
            resume=resume,
            progress=False,
            trace_seeds=cell.trace_seeds,
            trace_episodes=cell.trace_episodes,
            workers=1,
        )

    t0 = time.perf_counter()
    if state == "resume":
        try:
            train_cell(resume=True)
        except ConfigError:  # a checkpoint of another run or format: --resume refuses it, so train afresh
            state = "fresh"
    if state == "fresh":
        clear_outputs(rundir)
        train_cell(resume=False)
    timing = {"train_s": time.perf_counter() - t0, "import_s": imported - entered, "started_at": entered}
    return _evaluate_and_mark(cell, rundir, state, timing, extra)


def peak_rss_mb() -> float | None:
    """This process's peak resident memory so far (a Ray worker's spans the tasks it ran), in MB; None where
    the OS does not say."""
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KB on Linux
    except (ImportError, OSError):
        return None


def _skipped(rundir: RunDir) -> dict:
    rundir.clear_checkpoints()  # left by a run killed between its marker and this cleanup
    return dict(read_json(rundir / rd().SWEEP_MARKER), status="skipped")


def _evaluate_and_mark(cell: Cell, rundir: RunDir, state: str, timing: dict, extra: dict | None) -> dict:
    """The cell's greedy evaluation, then its marker (last, atomically); returns the marker."""
    from aqrr.evaluation.greedy import evaluate

    t1 = time.perf_counter()
    ev = evaluate(rundir.path, cell.eval_scenario, cell.map_seeds(), device=cell.device)
    rundir.write_eval(ev.table, ev.paths)
    marker = {
        "hash": cell.config_hash(),
        "name": cell.name,
        "status": STATUS[state],
        "train_s": timing["train_s"],
        "eval_s": time.perf_counter() - t1,
        "import_s": timing["import_s"],
        "started_at": timing["started_at"],
        "finished_at": time.time(),
        "peak_rss_mb": peak_rss_mb(),
        "host": socket.gethostname(),
        **(extra or {}),
        "definition": cell.definition(),
    }
    rd().atomic_write(rundir / rd().SWEEP_MARKER, lambda p: p.write_text(json.dumps(marker, indent=2)))
    rundir.clear_checkpoints()  # only a run cut short needs them, and they dwarf the results
    return marker


def run_group(cells: list[Cell], out: str | Path, threads: int | None = None, extra: dict | None = None):
    """`cells` (which may share a batch: aqrr.sweep.groups) into out/<name>/ as `run_cell` would each: the
    ones to train as one population, then each one's evaluation and marker. Returns each cell's record, in
    order; a cell that fails gets a record with status 'failed' and its traceback in sweep-error.txt.

    A population that fails (a row diverged, say) is trained again cell by cell, so that only the cells
    that fail alone fail. The population's checkpoint lives in its first cell's directory: an interrupted
    group resumes when it is the same group again, and trains afresh otherwise."""
    if len(cells) == 1:
        cell_dir = Path(out) / cells[0].name
        extra = dict(extra or {}, group_size=1)
        return [_guarded(cells[0], cell_dir, lambda: run_cell(cells[0], cell_dir, threads, extra))]
    entered = time.time()
    import torch

    from aqrr.learning.batch import Setting, Training
    from aqrr.learning.training import run_training

    if threads:
        torch.set_num_threads(threads)
    imported = time.time()
    dirs = {c.name: rd().RunDir(Path(out) / c.name) for c in cells}
    states = {c.name: cell_state(c, dirs[c.name]) for c in cells}
    records: dict[str, dict] = {}
    for c in cells:
        if states[c.name] == "complete":
            records[c.name] = _skipped(dirs[c.name])
        else:
            (dirs[c.name] / rd().SWEEP_MARKER).unlink(missing_ok=True)
    to_train = [c for c in cells if states[c.name] in ("fresh", "resume")]
    extra = dict(extra or {}, group_size=len(to_train))
    t0 = time.perf_counter()
    if to_train:
        settings = tuple(
            Setting(c.config, c.seeds, dirs[c.name].path, tuple(c.trace_seeds), tuple(c.trace_episodes))
            for c in to_train
        )
        job = Training(settings, to_train[0].scenario, state=settings[0].out, device=to_train[0].device)
        try:
            resumed = states[to_train[0].name] == "resume"
            if resumed:
                try:
                    run_training(dataclasses.replace(job, resume=True), progress=False)
                except ConfigError:  # another group's checkpoint, or another format: train afresh
                    resumed = False
            if not resumed:
                for c in to_train:
                    clear_outputs(dirs[c.name])
                run_training(job, progress=False)
            for c in to_train:
                states[c.name] = "resume" if resumed else "fresh"
        except Exception:  # noqa: BLE001 - each cell alone then fails or succeeds on its own
            for c in to_train:
                path = dirs[c.name].path
                records[c.name] = _guarded(c, path, lambda c=c, path=path: run_cell(c, path, threads, extra))
    timing = {"train_s": time.perf_counter() - t0, "import_s": imported - entered, "started_at": entered}
    for c in cells:
        if c.name not in records:
            rundir = dirs[c.name]
            if states[c.name] == "evaluate":  # trained before: it trained with no one this time
                mine, own = dict(timing, train_s=0.0), dict(extra, group_size=1)
            else:
                mine, own = timing, extra
            records[c.name] = _guarded(
                c,
                rundir.path,
                lambda c=c, r=rundir, t=mine, x=own: _evaluate_and_mark(c, r, states[c.name], t, x),
            )
    return [records[c.name] for c in cells]


def _guarded(cell: Cell, cell_dir: Path, work) -> dict:
    """work()'s record, or the record of its failure, its traceback written to the cell's sweep-error.txt."""
    try:
        return work()
    except Exception as err:  # noqa: BLE001 - reported as the cell's failure, as a failed Ray task is
        line = f"{type(err).__name__}: {first_line(err)}"
        write_failure(cell_dir, line, traceback.format_exc())
        return {"name": cell.name, "status": "failed", "error": line}


def first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


def write_failure(cell_dir: Path, line: str, trace: str) -> None:
    """A failed cell's line and traceback, in its directory's sweep-error.txt."""
    cell_dir.mkdir(parents=True, exist_ok=True)
    rd().atomic_write(cell_dir / rd().SWEEP_ERROR, lambda p: p.write_text(f"{line}\n\n{trace.strip()}\n"))


def group_task(cells: list[Cell], out: str, token: str, threads: int) -> list[dict]:
    """A group of cells (one cell, or a population) as a Ray task, on whichever node Ray picks."""
    import ray

    out = Path(out)
    if read_text(out / rd().SWEEP_TOKEN) != token:
        raise ConfigError(
            f"{out} is not this sweep's directory on node {socket.gethostname()}: on a cluster, "
            "--out must be on a filesystem every node shares, at the same path"
        )
    with suppress(OSError):  # progress is best effort: it must not fail the cells
        for cell in cells:
            (out / rd().SWEEP_STARTS / f"{cell.name}@{uuid.uuid4().hex}").touch()
    extra = {"node": ray.get_runtime_context().get_node_id()[:8]}
    return run_group(cells, out, threads=threads, extra=extra)


def read_text(path: Path) -> str | None:
    try:
        return path.read_text()
    except OSError:
        return None
