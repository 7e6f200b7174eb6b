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
from aqrr.sweep.cell import cell_state, first_line, group_task, rd, read_json, write_failure
from aqrr.sweep.groups import default_max_rows, group_cells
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
            raise ConfigError(f"cannot connect to the Ray cluster at {address}: {first_line(err)}") from None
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
            raise ConfigError(f"could not start a local Ray: {first_line(err)}") from None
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


def failure_line(err: BaseException, retries: int) -> str:
    """One line for a failed cell: the cell's own exception, or what happened to its worker."""
    from ray import exceptions as rex

    if isinstance(err, rex.RayTaskError):
        cause = err.cause
        return f"{type(cause).__name__}: {first_line(cause)}"
    if isinstance(err, rex.WorkerCrashedError):
        return f"its worker process died {retries + 1} time(s) (killed, or out of memory)"
    return f"{type(err).__name__}: {first_line(err)}"


@dataclass
class SweepResult:
    code: int
    """0: every cell finished; 1: some failed; 130: interrupted."""
    records: dict[str, dict] = field(default_factory=dict)
    wall_s: float = 0.0
    times: dict[str, float] = field(default_factory=dict)
    """Wall-clock moments (time.time(), comparable with the markers' started_at): start, connected,
    submitted, collected (the last result in), end (Ray shut down or disconnected)."""


def dispatch(
    ray, groups: list[list[Cell]], out: Path, cpus: int, retries: int, quiet: bool, res: SweepResult
):
    """Run each group of cells as one Ray task, the most work first, filling res.records as they end, with a
    progress bar over cells."""
    from tqdm import tqdm

    token = uuid.uuid4().hex
    shutil.rmtree(out / rd().SWEEP_STARTS, ignore_errors=True)  # a killed sweep's
    (out / rd().SWEEP_STARTS).mkdir()
    rd().atomic_write(out / rd().SWEEP_TOKEN, lambda p: p.write_text(token))
    task = ray.remote(group_task)
    refs = {}
    for group in groups:
        options = dict(
            num_cpus=cpus,
            num_gpus=1 if group[0].needs_gpu() else 0,
            name=f"aqrr-cell:{group[0].name}" + (f"+{len(group) - 1}" if len(group) > 1 else ""),
            max_retries=retries,
            retry_exceptions=False,
        )
        refs[task.options(**options).remote(group, str(out), token, cpus)] = group
    res.times["submitted"] = time.time()
    skipped = len(res.records)
    bar = tqdm(
        total=skipped + sum(len(g) for g in groups),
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
                group = refs.pop(ref)
                try:
                    records = ray.get(ref)
                except Exception as err:  # the task's own error or its worker's death: reported, not raised
                    records = [_failed(cell, out, err, retries) for cell in group]
                for cell, record in zip(group, records, strict=True):
                    res.records[cell.name] = record
                    if record["status"] == "failed":
                        bar.write(f"aqrr sweep: cell {cell.name} failed: {record['error']}", file=sys.stderr)
                bar.update(len(group))
            started = starts(out)
            failed = sum(r["status"] == "failed" for r in res.records.values())
            running = sum(c.name in started for g in refs.values() for c in g)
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
    write_failure(out / cell.name, line, trace)
    return {"name": cell.name, "status": "failed", "error": line}


def plan_groups(cells: list[Cell], slots: int, max_rows: int | None = None, group: bool = True):
    """The Ray tasks for `cells`: groups that train as one population each (aqrr.sweep.groups), capped at
    `max_rows` rows (default: by memory), or one task per cell without `group`."""
    if not group:
        return [[c] for c in cells]
    return group_cells(cells, max_rows or default_max_rows(cells, slots), slots)


def cluster_slots(ray, cpus_per_cell: int) -> int:
    """How many tasks of `cpus_per_cell` CPUs the connected cluster runs at once."""
    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    return max(1, sum(int(n.get("CPU", 0)) // cpus_per_cell for n in nodes))


def run_sweep(
    cells: list[Cell],
    out,
    address=None,
    cpus_per_cell=1,
    retries=2,
    quiet=False,
    max_rows: int | None = None,
    group: bool = True,
) -> SweepResult:
    """Every cell of `cells` that is not complete in `out`, as Ray tasks (groups of cells that train as one
    population each, or with group=False one task per cell); complete ones are kept as they are. Ray is
    started (or connected to) only when there is something to run."""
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
                groups = plan_groups(todo, cluster_slots(ray, cpus_per_cell), max_rows, group)
                out.mkdir(parents=True, exist_ok=True)
                dispatch(ray, groups, out, cpus_per_cell, retries, quiet, res)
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


def plan_table(cells: list[Cell], out: Path, groups: list[list[Cell]] | None = None) -> str:
    """What --dry-run prints: every cell as expanded, its hash, what a run would do with it in `out`, and
    the task (group) that would run it: g1 first, the most work."""
    would = {"complete": "keep", "evaluate": "evaluate", "resume": "resume", "fresh": "run"}
    task_of = {c.name: f"g{i + 1}" for i, g in enumerate(groups or []) for c in g}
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
                task_of.get(c.name, "-"),
            ]
        )
    header = ["cell", "variant", "scenario", "seeds", "episodes", "set", "eval", "device", "hash", "would"]
    table = _table([*header, "task"], rows)
    if groups:
        n_rows = [sum(len(c.seeds) for c in g) for g in groups]
        n_cells = sum(len(g) for g in groups)
        table += f"\n{len(groups)} task(s) for {n_cells} cell(s), up to {max(n_rows)} rows each"
    return table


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
    max_rows, group = getattr(args, "max_rows", None), not getattr(args, "no_group", False)
    slots = max(1, (os.cpu_count() or 1) // args.cpus_per_cell)
    if max_rows is not None and group:
        group_cells(cells, max_rows, slots)  # a cap below a cell's seeds: the one-line error, before Ray
    if args.dry_run:
        todo = [c for c in cells if cell_state(c, rd().RunDir(out / c.name)) != "complete"]
        print(plan_table(cells, out, plan_groups(todo, slots, max_rows, group)))
        return 0
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError("aqrr sweep needs Ray: pip install 'aqrr[sweep]'") from None
    address = args.address or os.environ.get("RAY_ADDRESS") or None
    res = run_sweep(cells, out, address, args.cpus_per_cell, args.retries, args.quiet, max_rows, group)
    print(summary_table(cells, res))
    if res.code == 130:
        print(
            "aqrr sweep: interrupted; rerun the same command to finish (finished cells are kept, interrupted "
            "ones resume from their checkpoints)",
            file=sys.stderr,
        )
    return res.code
