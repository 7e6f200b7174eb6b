"""`train`, the entry point of a training: it checks the inputs, gathers them in one `Training`
(aqrr.learning.batch) and trains it in this process (aqrr.learning.loop.train_batch) or with its rows split
over worker processes (aqrr.learning.workers.train_sharded). One setting's rows are its seeds; a population
of settings trains as one batch of (setting, seed) rows.

Imports go one way: training -> workers -> loop -> batch, and training -> loop, batch; the loop imports
neither training nor workers.
"""

from __future__ import annotations

from pathlib import Path

from aqrr.errors import ConfigError
from aqrr.learning.batch import Setting, Training, TrainResult, check_out, settle
from aqrr.learning.config import Config, check_device, check_same_structure
from aqrr.learning.loop import train_batch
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


def settings_of(cfg, seeds, out, traces=((), ())) -> tuple[tuple[Setting, ...], bool]:
    """The settings `train` was given, and whether it was given a population (several settings)."""
    if isinstance(cfg, Config):
        if isinstance(out, (list, tuple)):
            raise ConfigError("out must be one directory for one config (a list is for a list of settings)")
        return (Setting(cfg, tuple(check_seeds(seeds)), None if out is None else Path(out), *traces),), False
    if not isinstance(cfg, (list, tuple)) or not cfg:
        raise ConfigError("train takes a Config, a list of Configs, or a list of (Config, seeds) pairs")
    pairs = []
    for item in cfg:
        if isinstance(item, Config):
            if seeds is None:
                raise ConfigError("a list of Configs trains them all over `seeds`: pass seeds")
            pairs.append((item, seeds))
        elif isinstance(item, (list, tuple)) and len(item) == 2 and isinstance(item[0], Config):
            if seeds is not None:
                raise ConfigError("(Config, seeds) pairs carry their own seeds: pass seeds=None")
            pairs.append(item)
        else:
            raise ConfigError("train takes a Config, a list of Configs, or a list of (Config, seeds) pairs")
    if out is None:
        outs = [None] * len(pairs)
    elif isinstance(out, (list, tuple)) and len(out) == len(pairs):
        outs = [Path(o) for o in out]
        if len({o.resolve() for o in outs}) != len(outs):
            raise ConfigError("out: every setting needs a run directory of its own")
    else:
        raise ConfigError(f"out must be None or a list of {len(pairs)} directories, one per setting")
    check_same_structure([c for c, _ in pairs])
    settings = (Setting(c, tuple(check_seeds(s)), o, *traces) for (c, s), o in zip(pairs, outs, strict=True))
    return tuple(settings), True


def train(
    cfg,
    seeds=None,
    scenario: str = "fixed",
    out=None,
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
) -> TrainResult | list[TrainResult]:
    """Train every seed in `seeds` for cfg.episodes episodes of `scenario`, all at once.

    Writes, when `out` is given, the run directory's training files (aqrr.learning.rundir) and a checkpoint
    every `cfg.checkpoint_every` episodes. With resume=True a checkpoint in `out` is continued, and the
    result is identical to an uninterrupted run. A run that finishes removes its checkpoints, since it has
    nothing left to resume, unless `keep_checkpoint`; one that fails or is stopped keeps its last.
    `stop_after_checkpoints` stops early after that many checkpoints (to test resuming); `max_steps` stops
    after that many lockstep steps (benchmarks; the result then covers only the finished episodes, and the
    checkpoint stays). Only the path-planning env checkpoints: others write no checkpoint and cannot resume.

    A population: `cfg` a list of Configs (each trained over `seeds`) or of (Config, seeds) pairs, and `out`
    None or a list of run directories, one per setting. Its settings may differ in the per-row fields
    (aqrr.learning.config.PER_ROW_FIELDS) and train as one batch of rows (setting, seed); each setting's
    result and files are those it gives trained alone (the wall-clock fields aside). The population's
    checkpoint lives in the first setting's directory. Returns one TrainResult per setting, in order.

    `workers` > 1 splits the rows into that many contiguous groups, each trained as its own batch in its
    own process (aqrr.learning.workers); since every row's training is independent of its batch-mates, the
    result is the same as with one worker, only the wall-clock fields differ. A script that asks for
    workers must call train under `if __name__ == "__main__":`, as with any use of multiprocessing.
    """
    exit_if_importing_main()
    traces = (tuple(int(s) for s in trace_seeds), tuple(int(e) for e in trace_episodes))
    settings, population = settings_of(cfg, seeds, out, traces)
    job = Training(
        settings=settings,
        scenario=scenario,
        state=settings[0].out,
        device=device,
        resume=resume,
        env_id=env_id,
        stop_after_checkpoints=stop_after_checkpoints,
        max_steps=max_steps,
        keep_checkpoint=keep_checkpoint,
    )
    results = run_training(job, workers, progress)
    return results if population else results[0]


def run_training(job: Training, workers: int = 1, progress: bool = True) -> list[TrainResult]:
    """`job` trained here or over `workers` processes: each setting's result, in order (see `train`). For
    callers that build the settings themselves (a sweep's group of cells, each with its own traces)."""
    exit_if_importing_main()
    check_device(job.device)
    check_same_structure([s.cfg for s in job.settings])
    if not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be an integer >= 1, got {workers!r}")
    workers = min(workers, len(job.seeds))
    for s in job.settings:
        check_out(s.out)
    if job.resume and job.rundir is not None:
        check_resume_layout(job.rundir, workers)
    if workers > 1:
        return train_sharded(job, workers, progress)
    return settle(job, train_batch(job, progress))
