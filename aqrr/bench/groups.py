"""The grouping benchmark: one SPEC run by `aqrr sweep`'s runner grouped (cells that may share a batch trained
as one population per task) and with one task per cell, in turn, on a local Ray with this machine's cores:
each one's wall time, agent-updates/s and peak RSS per task, and the ratio pair by pair, against its
target. On this machine Ray needs a loopback-only network namespace (`unshare -n`, docs/sweep.md). What the
figures mean and where they stand: docs/speed.md, "Settings as a batch axis".
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
from pathlib import Path

from aqrr.bench.targets import target
from aqrr.errors import ConfigError
from aqrr.sweep.executor import run_sweep
from aqrr.sweep.spec import load_spec

DEFAULT_SPEC = Path(__file__).with_name("specs") / "grid-12.yaml"


def run_once(cells, out: Path, group: bool, cpus: int, max_rows: int | None) -> dict:
    """One sweep of `cells` into a fresh `out`: its wall time, agent-updates/s and tasks' peak RSS."""
    from aqrr.learning.rundir import RunDir

    res = run_sweep(cells, out, cpus_per_cell=cpus, quiet=True, max_rows=max_rows, group=group)
    if res.code != 0:
        raise RuntimeError(f"the {'grouped' if group else 'ungrouped'} sweep failed: {res.records}")
    updates = sum(RunDir(out / c.name).read_metrics()["gradient_steps"] for c in cells)
    return {
        "wall_s": res.wall_s,
        "agent_updates_per_s": updates / res.wall_s,
        "gradient_steps": updates,
        "tasks": len({r.get("started_at") for r in res.records.values()}),
        "peak_rss_mb": max(r.get("peak_rss_mb") or 0 for r in res.records.values()),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aqrr.bench.groups", description=__doc__.split("\n\n")[0])
    p.add_argument("--spec", type=Path, default=DEFAULT_SPEC, help="the SPEC (default: the 12-setting grid)")
    p.add_argument("--repeat", type=int, default=2, help="pairs (grouped, ungrouped); medians reported")
    p.add_argument("--cpus-per-cell", type=int, default=1, help="as aqrr sweep's (default 1)")
    p.add_argument("--max-rows", type=int, default=None, help="as aqrr sweep's (default: by memory)")
    p.add_argument("--grouped-only", action="store_true", help="time the grouped sweep alone (RSS runs)")
    p.add_argument("--json", action="store_true", help="print every run's figures as JSON")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error(f"--repeat must be at least 1, got {args.repeat}")
    try:
        cells = load_spec(args.spec)
    except ConfigError as err:
        p.error(str(err))
    from aqrr.learning import rundir  # noqa: F401  (the runner imports torch: not part of what is timed)
    from aqrr.study.machine import machine_info

    load_before = os.getloadavg()
    runs: dict[str, list[dict]] = {"grouped": [], "ungrouped": []}
    with tempfile.TemporaryDirectory(prefix="aqrr-groups-bench-") as root:
        for k in range(args.repeat):  # in turn, so that a drift of the machine's speed hits both
            for mode in ("grouped",) if args.grouped_only else ("grouped", "ungrouped"):
                out = Path(root) / f"{mode}-{k}"
                runs[mode].append(run_once(cells, out, mode == "grouped", args.cpus_per_cell, args.max_rows))
    result = {
        "machine": machine_info() | {"load_before": load_before, "load_after": os.getloadavg()},
        "setup": {"spec": str(args.spec), "cells": len(cells), "cpus_per_cell": args.cpus_per_cell},
        "runs": runs,
        "median": {
            m: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for m, rs in runs.items() if rs
        },
    }
    if runs["ungrouped"]:
        ratios = [u["wall_s"] / g["wall_s"] for g, u in zip(runs["grouped"], runs["ungrouped"], strict=True)]
        bound = target("grouping")
        result["ratio"] = {"pairs": ratios, "median": statistics.median(ratios), "target": bound.bound}
        result["ratio"]["met"] = bound.met(result["ratio"]["median"])
    print(json.dumps(result, indent=2) if args.json else report(result))
    return 0


def report(result: dict) -> str:
    lines = [f"{result['setup']['cells']} cells of {result['setup']['spec']}"]
    for mode, m in result["median"].items():
        lines.append(
            f"{mode:9}  wall {m['wall_s']:.1f} s  {m['agent_updates_per_s']:,.0f} agent-updates/s  "
            f"{m['tasks']:.0f} task(s)  peak RSS per task {m['peak_rss_mb']:.0f} MB"
        )
    if "ratio" in result:
        r = result["ratio"]
        pairs = ", ".join(f"{x:.2f}" for x in r["pairs"])
        verdict = "met" if r["met"] else "NOT met"
        lines.append(
            f"ungrouped / grouped wall: {r['median']:.2f}x (pairs {pairs}); {r['target']}: {verdict}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
