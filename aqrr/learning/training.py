"""`train`, the entry point of a training: it checks the inputs, gathers them in one `Training`
(aqrr.learning.loop) and trains it in this process (aqrr.learning.loop.train_batch) or with its seeds split
over worker processes (aqrr.learning.workers.train_sharded).

Imports go one way: training -> workers -> loop, and training -> loop; the loop imports neither.
"""

from __future__ import annotations

from pathlib import Path

from aqrr.errors import ConfigError
from aqrr.learning.config import Config, check_device
from aqrr.learning.loop import Training, TrainResult, check_out, train_batch
from aqrr.learning.rundir import RunDir
from aqrr.learning.workers import exit_if_importing_main, train_sharded
from aqrr.world import ENV_ID


def check_seeds(seeds) -> list[int]:
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("seeds must be a non-empty list of integers")
    if len(set(seeds)) != len(seeds):
        raise ConfigError("seeds must be distinct")
    if min(seeds) < 0 or max(seeds) >= 2**32:
        raise ConfigError("seeds must be in [0, 2**32)")
    return seeds


def check_resume_layout(rundir: RunDir, workers: int) -> None:
    """--resume must use the worker count the checkpoints were written with: each worker's checkpoint holds
    only its own group of seeds."""
    if not rundir.path.exists():
        return
    shards = rundir.checkpointed_shards()
    found = len(shards) if shards else (1 if rundir.has_checkpoint() else None)
    if found is not None and found != workers:
        raise ConfigError(
            f"--resume: {rundir.path} was checkpointed by {found} worker(s); resume it with --workers {found}"
        )


def train(
    cfg: Config,
    seeds,
    scenario: str = "fixed",
    out: str | Path | None = None,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    trace_seeds=(),
    trace_episodes=(),
    env_id: str = ENV_ID,
    stop_after_checkpoints: int | None = None,
    max_steps: int | None = None,
    workers: int = 1,
    keep_checkpoint: bool = False,
) -> TrainResult:
    """Train every seed in `seeds` for cfg.episodes episodes of `scenario`, all at once.

    Writes, when `out` is given, the run directory's training files (aqrr.learning.rundir) and a checkpoint
    every `cfg.checkpoint_every` episodes. With resume=True a checkpoint in `out` is continued, and the
    result is identical to an uninterrupted run. A run that finishes removes its checkpoints, since it has
    nothing left to resume, unless `keep_checkpoint`; one that fails or is stopped keeps its last.
    `stop_after_checkpoints` stops early after that many checkpoints (to test resuming); `max_steps` stops
    after that many lockstep steps (benchmarks; the result then covers only the finished episodes, and the
    checkpoint stays). Only the path-planning env checkpoints: others write no checkpoint and cannot resume.

    `workers` > 1 splits the seeds into that many contiguous groups, each trained as its own batch in its
    own process (aqrr.learning.workers); since every seed's training is independent of its batch-mates, the
    result is the same as with one worker, only the wall-clock fields differ. A script that asks for
    workers must call train under `if __name__ == "__main__":`, as with any use of multiprocessing.
    """
    exit_if_importing_main()
    seeds = check_seeds(seeds)
    check_device(device)
    if not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be an integer >= 1, got {workers!r}")
    workers = min(workers, len(seeds))
    job = Training(
        cfg=cfg,
        seeds=seeds,
        scenario=scenario,
        out=None if out is None else Path(out),
        device=device,
        resume=resume,
        trace_seeds=tuple(trace_seeds),
        trace_episodes=tuple(trace_episodes),
        env_id=env_id,
        stop_after_checkpoints=stop_after_checkpoints,
        max_steps=max_steps,
        keep_checkpoint=keep_checkpoint,
    )
    check_out(job.out)
    if resume and job.rundir is not None:
        check_resume_layout(job.rundir, workers)
    if workers > 1:
        return train_sharded(job, workers, progress)
    return train_batch(job, progress)
