"""What runs inside one cell's Ray task: check that DIR is this sweep's, train and evaluate the cell into
DIR/<name>/ as `aqrr train` + `aqrr evaluate` would (or finish what an interrupted run left there), then
write its marker, holding the cell's hash: last and atomically, so a directory without it, or with another
hash, is never taken for a finished cell. `run_cell` is all of that without Ray.

Every file name comes from aqrr.learning.rundir, imported where used: it imports torch, which a Ray worker
then loads inside its first cell, where the time counts as the cell's (the marker's import_s) rather than as
Ray's. Nothing here imports aqrr.study: a sweep stage depends on aqrr/world, learning, evaluation and sweep.
"""

from __future__ import annotations

import json
import socket
import time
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

    from aqrr.evaluation.greedy import evaluate
    from aqrr.learning.training import train

    if threads:
        torch.set_num_threads(threads)
    imported = time.time()
    rundir = rd().RunDir(cell_dir)
    state = cell_state(cell, rundir)
    if state == "complete":
        rundir.clear_checkpoints()  # left by a run killed between its marker and this cleanup
        return dict(read_json(rundir / rd().SWEEP_MARKER), status="skipped")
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
    t1 = time.perf_counter()
    ev = evaluate(rundir.path, cell.eval_scenario, cell.map_seeds(), device=cell.device)
    rundir.write_eval(ev.table, ev.paths)
    t2 = time.perf_counter()
    marker = {
        "hash": cell.config_hash(),
        "name": cell.name,
        "status": STATUS[state],
        "train_s": t1 - t0,
        "eval_s": t2 - t1,
        "import_s": imported - entered,
        "started_at": entered,
        "finished_at": time.time(),
        "host": socket.gethostname(),
        **(extra or {}),
        "definition": cell.definition(),
    }
    rd().atomic_write(rundir / rd().SWEEP_MARKER, lambda p: p.write_text(json.dumps(marker, indent=2)))
    rundir.clear_checkpoints()  # only a run cut short needs them, and they dwarf the results
    return marker


def cell_task(cell: Cell, cell_dir: str, token: str, threads: int) -> dict:
    """A cell as a Ray task, on whichever node Ray picks."""
    import ray

    out = Path(cell_dir).parent
    if read_text(out / rd().SWEEP_TOKEN) != token:
        raise ConfigError(
            f"{out} is not this sweep's directory on node {socket.gethostname()}: on a cluster, "
            "--out must be on a filesystem every node shares, at the same path"
        )
    with suppress(OSError):  # progress is best effort: it must not fail the cell
        (out / rd().SWEEP_STARTS / f"{cell.name}@{uuid.uuid4().hex}").touch()
    return run_cell(
        cell, cell_dir, threads=threads, extra={"node": ray.get_runtime_context().get_node_id()[:8]}
    )


def read_text(path: Path) -> str | None:
    try:
        return path.read_text()
    except OSError:
        return None
