"""`aqrr sweep SPEC --out DIR`: the cells of a SPEC (aqrr.sweep.spec), each one Ray task (aqrr.sweep.cell),
on a local Ray or a cluster (docs/sweep.md).

This is the driver's side: it keeps the cells that are complete, submits the others with their retries,
shows progress, writes a failed cell's traceback, and prints the plan (--dry-run) or the summary table.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import sys
import tempfile
import time
import uuid
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from aqrr.errors import ConfigError
from aqrr.sweep.cell import cell_state, cell_task, rd, read_json
from aqrr.sweep.spec import Cell, load_spec

# --- Ray -------------------------------------------------------------------------------------------------


@contextmanager
def ray_session(address: str | None):
    """Connected to the cluster at `address`, or to a local Ray of this machine's cores started here (in a
    fresh temporary directory, so a crashed earlier start cannot be mistaken for a cluster) and shut down at
    the end."""
    import ray

    if address:
        try:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
        except Exception as err:  # Ray's reasons are several lines long
            raise ConfigError(f"cannot connect to the Ray cluster at {address}: {_first_line(err)}") from None
        try:
            yield ray
        finally:
            ray.shutdown()
        return
    tmp = tempfile.mkdtemp(prefix="aqrr-ray-")
    saved = {k: os.environ.get(k) for k in ("RAY_TMPDIR", "RAY_USAGE_STATS_ENABLED")}
    os.environ["RAY_TMPDIR"] = tmp  # where ray.init also looks for a running instance to join
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        try:
            ray.init(
                num_cpus=os.cpu_count() or 1,
                include_dashboard=False,
                _temp_dir=tmp,
                log_to_driver=False,
                logging_level=logging.ERROR,
            )
        except Exception as err:
            raise ConfigError(f"could not start a local Ray: {_first_line(err)}") from None
        yield ray
    finally:
        ray.shutdown()
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
        shutil.rmtree(tmp, ignore_errors=True)


def check_resources(ray, cells: list[Cell], cpus_per_cell: int) -> None:
    """Refuse what no node can run: Ray would keep such a task pending for ever."""
    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    most = max((n.get("CPU", 0) for n in nodes), default=0)
    if most < cpus_per_cell:
        raise ConfigError(
            f"--cpus-per-cell {cpus_per_cell}: no node of the Ray cluster has that many CPUs "
            f"(the most is {most:g})"
        )
    gpu_cells = [c.name for c in cells if c.needs_gpu()]
    if gpu_cells and not any(n.get("GPU", 0) >= 1 for n in nodes):
        raise ConfigError(f"cell(s) {', '.join(gpu_cells)} ask for device cuda, but no node has a GPU")


def _first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


def failure_line(err: BaseException, retries: int) -> str:
    """One line for a failed cell: the cell's own exception, or what happened to its worker."""
    from ray import exceptions as rex

    if isinstance(err, rex.RayTaskError):
        cause = err.cause
        return f"{type(cause).__name__}: {_first_line(cause)}"
    if isinstance(err, rex.WorkerCrashedError):
        return f"its worker process died {retries + 1} time(s) (killed, or out of memory)"
    return f"{type(err).__name__}: {_first_line(err)}"


@dataclass
class SweepResult:
    code: int
    """0: every cell finished; 1: some failed; 130: interrupted."""
    records: dict[str, dict] = field(default_factory=dict)
    wall_s: float = 0.0
    times: dict[str, float] = field(default_factory=dict)
    """Wall-clock moments (time.time(), comparable with the markers' started_at): start, connected,
    submitted, collected (the last result in), end (Ray shut down or disconnected)."""


def dispatch(ray, cells: list[Cell], out: Path, cpus: int, retries: int, quiet: bool, res: SweepResult):
    """Run `cells` as Ray tasks, filling res.records as they end, with a progress bar over cells."""
    from tqdm import tqdm

    token = uuid.uuid4().hex
    shutil.rmtree(out / rd().SWEEP_STARTS, ignore_errors=True)  # a killed sweep's
    (out / rd().SWEEP_STARTS).mkdir()
    rd().atomic_write(out / rd().SWEEP_TOKEN, lambda p: p.write_text(token))
    task = ray.remote(cell_task)
    refs = {}
    for cell in cells:
        options = dict(
            num_cpus=cpus,
            num_gpus=1 if cell.needs_gpu() else 0,
            name=f"aqrr-cell:{cell.name}",
            max_retries=retries,
            retry_exceptions=False,
        )
        refs[task.options(**options).remote(cell, str(out / cell.name), token, cpus)] = cell
    res.times["submitted"] = time.time()
    skipped = len(res.records)
    bar = tqdm(
        total=skipped + len(cells),
        initial=skipped,
        desc="sweep",
        unit="cell",
        disable=quiet,
        file=sys.stderr,
        dynamic_ncols=True,
        miniters=0,  # with update(0) below: a redraw at most every mininterval (TQDM_MININTERVAL in a log)
    )
    try:
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
            for ref in ready:
                cell = refs.pop(ref)
                try:
                    res.records[cell.name] = ray.get(ref)
                except Exception as err:  # the cell's own error or its worker's death: reported, not raised
                    res.records[cell.name] = _failed(cell, out, err, retries)
                    line = f"aqrr sweep: cell {cell.name} failed: {res.records[cell.name]['error']}"
                    bar.write(line, file=sys.stderr)
                bar.update(1)
            started = starts(out)
            failed = sum(r["status"] == "failed" for r in res.records.values())
            running = sum(c.name in started for c in refs.values())
            bar.set_postfix(done=len(res.records) - failed, running=running, failed=failed, refresh=False)
            bar.update(0)
        res.times["collected"] = time.time()
        for name, count in starts(out).items():
            res.records.get(name, {})["tries"] = count
    finally:
        bar.close()
        (out / rd().SWEEP_TOKEN).unlink(missing_ok=True)
        shutil.rmtree(out / rd().SWEEP_STARTS, ignore_errors=True)


def starts(out: Path) -> Counter[str]:
    """How often each cell's task has started, from DIR/.sweep-starts."""
    try:
        return Counter(entry.rpartition("@")[0] for entry in os.listdir(out / rd().SWEEP_STARTS))
    except OSError:
        return Counter()


def _failed(cell: Cell, out: Path, err: BaseException, retries: int) -> dict:
    """The record of a failed cell; its traceback goes to DIR/<name>/sweep-error.txt."""
    line = failure_line(err, retries)
    trace = re.sub(r"\x1b\[[0-9;]*m", "", getattr(err, "traceback_str", None) or str(err))  # Ray's colours
    cell_dir = out / cell.name
    cell_dir.mkdir(parents=True, exist_ok=True)
    rd().atomic_write(cell_dir / rd().SWEEP_ERROR, lambda p: p.write_text(f"{line}\n\n{trace.strip()}\n"))
    return {"name": cell.name, "status": "failed", "error": line}


def run_sweep(cells: list[Cell], out, address=None, cpus_per_cell=1, retries=2, quiet=False) -> SweepResult:
    """Every cell of `cells` that is not complete in `out`, as Ray tasks; complete ones are kept as they are.
    Ray is started (or connected to) only when there is something to run."""
    t0 = time.perf_counter()
    out = Path(out).resolve()
    res = SweepResult(0, times={"start": time.time()})
    todo = []
    for cell in cells:
        rundir = rd().RunDir(out / cell.name)
        if cell_state(cell, rundir) == "complete":
            rundir.clear_checkpoints()
            res.records[cell.name] = dict(read_json(rundir / rd().SWEEP_MARKER), status="skipped")
        else:
            todo.append(cell)
    try:
        if todo:
            with ray_session(address) as ray:
                res.times["connected"] = time.time()
                check_resources(ray, todo, cpus_per_cell)
                out.mkdir(parents=True, exist_ok=True)
                dispatch(ray, todo, out, cpus_per_cell, retries, quiet, res)
    except KeyboardInterrupt:  # Ray is shut down by now; the cells' checkpoints are kept
        res.code = 130
    res.records = {c.name: res.records.get(c.name, {"status": "interrupted"}) for c in cells}
    if res.code == 0 and any(r["status"] == "failed" for r in res.records.values()):
        res.code = 1
    res.wall_s = time.perf_counter() - t0
    res.times["end"] = time.time()
    return res


# --- the command -----------------------------------------------------------------------------------------


def _seeds_text(seeds) -> str:
    seeds = list(seeds)
    if seeds == list(range(len(seeds))):
        return str(len(seeds))
    return ",".join(map(str, seeds)) if len(seeds) <= 4 else f"{len(seeds)} listed"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return "\n".join(lines)


def plan_table(cells: list[Cell], out: Path) -> str:
    """What --dry-run prints: every cell as expanded, its hash, and what a run would do with it in `out`."""
    would = {"complete": "keep", "evaluate": "evaluate", "resume": "resume", "fresh": "run"}
    rows = []
    for c in cells:
        evaluation = f"{c.eval_scenario} x{c.eval_maps}" if c.eval_maps else c.eval_scenario
        overrides = ",".join(f"{k}={v}" for k, v in c.overrides.items()) or "-"
        state = would[cell_state(c, rd().RunDir(out / c.name))]
        rows.append(
            [
                c.name,
                c.variant,
                c.scenario,
                _seeds_text(c.seeds),
                str(c.config.episodes),
                overrides,
                evaluation,
                c.device,
                c.config_hash()[:12],
                state,
            ]
        )
    header = ["cell", "variant", "scenario", "seeds", "episodes", "set", "eval", "device", "hash", "would"]
    return _table(header, rows)


def summary_table(cells: list[Cell], res: SweepResult) -> str:
    def secs(r: dict, key: str) -> str:
        return f"{r[key]:.1f}" if isinstance(r.get(key), (int, float)) else "-"

    rows = []
    for c in cells:
        r = res.records[c.name]
        rows.append(
            [
                c.name,
                r["status"],
                str(r.get("tries", "-")),
                _seeds_text(c.seeds),
                str(c.config.episodes),
                r.get("node", "-"),
                secs(r, "train_s"),
                secs(r, "eval_s"),
                r.get("error", ""),
            ]
        )
    header = ["cell", "status", "tries", "seeds", "episodes", "node", "train s", "eval s", "error"]
    counts: dict[str, int] = {}
    for r in res.records.values():
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    tally = ", ".join(f"{n} {s}" for s, n in counts.items())
    return f"{_table(header, rows)}\n{len(cells)} cells ({tally}) in {res.wall_s:.1f} s"


def sweep_command(args) -> int:
    """`aqrr sweep`: check the SPEC and --out whole, then run (or, with --dry-run, show) the sweep."""
    cells = load_spec(args.spec)
    out = Path(args.out)
    for p in (out, *out.parents):  # the nearest existing of --out must be a directory
        if p.exists():
            if not p.is_dir():
                raise ConfigError(f"--out {out}: {p} is a file, not a directory")
            break
    if args.dry_run:
        print(plan_table(cells, out))
        return 0
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError("aqrr sweep needs Ray: pip install 'aqrr[sweep]'") from None
    address = args.address or os.environ.get("RAY_ADDRESS") or None
    res = run_sweep(cells, out, address, args.cpus_per_cell, args.retries, args.quiet)
    print(summary_table(cells, res))
    if res.code == 130:
        print(
            "aqrr sweep: interrupted; rerun the same command to finish (finished cells are kept, interrupted "
            "ones resume from their checkpoints)",
            file=sys.stderr,
        )
    return res.code
