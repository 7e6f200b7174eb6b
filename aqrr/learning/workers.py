"""Training on several worker processes: the rows split into contiguous groups, one batch per process.

Python's own overhead (dispatching small tensor ops, the loop) is a large part of a lockstep step and holds
the GIL, so threads cannot use the second core; processes can. Each worker trains its group as one batch,
checkpoints it under <state>/shards/<k>/, and sends its rows' result back; the parent merges them in row
order and writes each setting's run directory. Every row's training is independent of its batch-mates, so
the result equals one process's, bit for bit.

A worker ends when its parent does, however the parent ends (killed, too): `_exit_with_parent`.
"""

from __future__ import annotations

import os
import pickle
import shutil
import threading
import time
import traceback

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from aqrr.errors import ConfigError
from aqrr.learning.batch import RowsResult, Training, TrainResult, refuse_other_run, settle
from aqrr.learning.learner import TrainingDiverged
from aqrr.learning.loop import StoppedEarly, make_env, train_batch
from aqrr.learning.rundir import CONFIG, RunDir

# A worker's exit code when it found itself importing a script that calls train() at its top level.
UNGUARDED_MAIN_EXIT = 86

UNGUARDED_MAIN = (
    "train(..., workers > 1) was called at the top level of a script: each worker process imports the "
    'script again; put the call under `if __name__ == "__main__":`'
)


def exit_if_importing_main() -> None:
    """End this process quietly if it is a worker importing the script that started it, and that script
    called train() at its top level: the worker would train too, then fail to start workers of its own.
    The parent then fails with UNGUARDED_MAIN. `_inheriting` is the flag multiprocessing itself checks to
    refuse starting a process at that point (CPython since 3.4)."""
    import multiprocessing as mp

    if getattr(mp.current_process(), "_inheriting", False):
        os._exit(UNGUARDED_MAIN_EXIT)


def _exit_with_parent(parent_tmp: str) -> None:
    """End this worker as soon as its parent is gone.

    Otherwise a killed parent left its workers training, then blocked for good on the full queue no one
    reads, and with them the forkserver and the resource tracker (each ends once every process holding its
    pipe has). The parent's sentinel, a pipe whose other end only the parent holds, becomes readable when the
    parent ends, however it ends. The parent's multiprocessing temp dir (its forkserver's socket) is removed
    here too: a killed parent never runs the finalizer that would have."""
    from multiprocessing import connection, parent_process

    parent = parent_process()
    if parent is None:
        return

    def watch() -> None:
        connection.wait([parent.sentinel])
        shutil.rmtree(parent_tmp, ignore_errors=True)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _shard_main(k: int, queue, threads: int, job: Training, parent_tmp: str) -> None:
    _exit_with_parent(parent_tmp)
    torch.set_num_threads(threads)
    # tqdm otherwise makes a multiprocessing lock (a named semaphore) even for a disabled bar; a worker that
    # is terminated, when another one fails, would leave it behind, and Python warns of it at exit.
    tqdm.set_lock(threading.RLock())
    try:
        result = train_batch(job, progress=False, on_episodes=lambda n: queue.put(("episodes", k, n)))
        # As bytes: a queue would pass tensors as shared-memory handles, which die with this process. The
        # bytes come from this process's own training, never from a file.
        queue.put(("done", k, pickle.dumps(result)))
    except BaseException as exc:  # sent to the parent, which re-raises it
        queue.put(("error", k, (exc, traceback.format_exc())))


def stop_worker_server() -> None:
    """Stop the processes that `train(..., workers > 1)` leaves running in this process for the next such
    call: multiprocessing's forkserver and its resource tracker (which the queue's locks registered with).

    A Jupyter kernel (papermill's too) with either still running is killed at shutdown before multiprocessing
    removes its temp dir, which left a /tmp/pymp-* folder per train stage; the train notebook calls this once
    it has trained. A script needs nothing: its exit stops them. A later `train(..., workers > 1)` starts them
    anew. Both stops are private methods, present in CPython since 3.8."""
    from multiprocessing import forkserver, resource_tracker

    for server in (forkserver._forkserver, resource_tracker._resource_tracker):
        stop = getattr(server, "_stop", None)
        if stop is not None:
            stop()


def _context():
    import multiprocessing as mp

    # forkserver: workers fork from a clean server that imported aqrr once (fast, and safe with torch's
    # OpenMP pool, which a plain fork of a busy parent is not).
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["aqrr.learning.workers"])
        return ctx
    return mp.get_context("spawn")


def _start_run_records(job: Training) -> None:
    """Each setting's config.json, the checkpoint's run checked against the saved one on --resume first."""
    rundir = job.rundir
    if rundir is not None:
        if job.resume and len(job.settings) == 1 and rundir.exists(CONFIG):
            refuse_other_run(rundir.read_config(), job.run_record(), rundir.path)
        elif not job.resume:
            rundir.clear_checkpoints()
    for i, setting in enumerate(job.settings):
        if setting.out is not None:
            RunDir(setting.out).write_config(job.setting_record(i))


def _collect(queue, procs, workers: int, bar) -> tuple[dict, list]:
    """Wait for every worker's result, or for the first real failure; terminate the others on a failure."""
    import queue as queue_module

    results, errors = {}, []
    try:
        while len(results) + len(errors) < workers:
            try:
                kind, k, payload = queue.get(timeout=1.0)
            except queue_module.Empty:
                kind = None
            if kind == "episodes":
                bar.update(payload)
            elif kind == "done":
                results[k] = pickle.loads(payload)
            elif kind == "error":
                errors.append(payload)
                if not isinstance(payload[0], StoppedEarly):
                    break  # a real failure: stop the other workers (their checkpoints stay as written)
            # Checked after every message, not only when none came for a second: the other workers' progress
            # messages would otherwise keep a dead worker from ever being noticed.
            dead = [k for k, p in enumerate(procs) if p.exitcode not in (None, 0) and k not in results]
            if dead and queue.empty():
                if any(procs[k].exitcode == UNGUARDED_MAIN_EXIT for k in dead):
                    raise ConfigError(UNGUARDED_MAIN)
                raise RuntimeError(f"training worker(s) {dead} died (exit code {procs[dead[0]].exitcode})")
    finally:
        bar.close()
        # Unless every worker has reported (done, or stopped early as asked), the others are stopped: after a
        # failure, a dead worker, or an interrupt, waiting for them would mean waiting for their whole run.
        reported = len(results) + len(errors) == workers
        for p in procs:
            if p.is_alive() and not reported:
                p.terminate()
            p.join()
    return results, errors


def train_sharded(job: Training, workers: int, progress: bool) -> list[TrainResult]:
    """`job` trained with its rows split over `workers` processes, in contiguous groups."""
    import multiprocessing.util

    E = len(job.seeds)
    make_env(job.env_id, 1, job.scenario, job.cfg)  # bad input fails here, before any worker
    bounds = np.cumsum([0] + [len(g) for g in np.array_split(np.arange(E), workers)])
    threads = max(1, torch.get_num_threads() // workers)
    t0 = time.perf_counter()
    _start_run_records(job)
    ctx = _context()
    queue = ctx.Queue()
    parent_tmp = multiprocessing.util.get_temp_dir()
    procs = []
    for k in range(workers):
        # A worker keeps its checkpoint: until every worker has finished, a --resume needs all of them.
        state = None if job.rundir is None else job.rundir.shard(k).path
        shard = job.take_rows(int(bounds[k]), int(bounds[k + 1]), state)
        procs.append(
            ctx.Process(target=_shard_main, args=(k, queue, threads, shard, parent_tmp), daemon=True)
        )
        procs[-1].start()
    bar = tqdm(
        total=sum(s.cfg.episodes * len(s.seeds) for s in job.settings),
        disable=not progress,
        desc=f"train {job.label} ({workers} workers)",
        unit="ep",
        smoothing=0.05,
    )
    results, errors = _collect(queue, procs, workers, bar)
    if errors:
        exc, tb = errors[0]
        if isinstance(exc, (ConfigError, TrainingDiverged, StoppedEarly)):
            raise exc
        raise RuntimeError(f"a training worker failed:\n{tb}")
    merged = merge_rows([results[k] for k in range(workers)], bounds)
    elapsed = time.perf_counter() - t0
    # As with one worker, a resumed run's wall time includes the interrupted part.
    merged.elapsed = max(elapsed, merged.elapsed) if job.resume else elapsed
    return settle(job, merged)


def merge_rows(parts: list[RowsResult], bounds) -> RowsResult:
    """The workers' results as one batch's: part k holds rows bounds[k]..bounds[k+1]-1."""
    episodes = []
    for part, lo in zip(parts, bounds, strict=False):
        episodes.append(part.episodes.assign(row=part.episodes["row"] + int(lo)))
    traces = [
        {**t, "row": t["row"] + int(lo)} for part, lo in zip(parts, bounds, strict=False) for t in part.traces
    ]
    return RowsResult(
        episodes=pd.concat(episodes, ignore_index=True),
        flat=torch.cat([p.flat for p in parts]),
        traces=traces,
        lockstep=np.concatenate([p.lockstep for p in parts]),
        grad_steps=np.concatenate([p.grad_steps for p in parts]),
        cache_rows=np.concatenate([p.cache_rows for p in parts]),
        elapsed=max(p.elapsed for p in parts),
        finished=all(p.finished for p in parts),
        dims=parts[0].dims,
    )
