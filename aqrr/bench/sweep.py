"""The sweep benchmark: `aqrr sweep`'s runner on 8 like cells on a simulated Ray cluster of 1 and of 2
one-CPU nodes: cells/hour, the speed-up and Ray's overhead share, each against its target. On this machine
Ray needs a loopback-only network namespace (`unshare -n`, docs/sweep.md). What each figure means, the
targets and the current figures: docs/speed.md.

A cell's own time is what its task spends in our code: importing torch and the learner (a worker's first
cell only), training and evaluating. A node's idle time is the sweep's wall time W less its cells' own
times. Ray's overhead is the least idle time of any node, the busiest node's: connecting, scheduling,
starting its worker process, moving results, disconnecting. The mean idle time beyond it is packing: cells
of unequal times that do not fill the nodes evenly. Ray's floor is what a driver with one task that returns
at once costs on the same cluster: the least overhead any sweep can have. W is timed in a process that has
imported aqrr already; the cluster's own start is timed apart (on a real cluster the nodes are up before a
sweep).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from aqrr.bench.targets import target
from aqrr.errors import ConfigError
from aqrr.sweep.executor import run_sweep
from aqrr.sweep.spec import Cell, parse_spec


def bench_cells(
    n_cells: int, seeds: int, episodes: int, variant: str, scenario: str, maps: int
) -> list[Cell]:
    """`n_cells` cells alike but for their seeds (blocks of `seeds`): cells of one cost, so that two nodes can
    share them evenly and what is measured is the runner, not how the cells pack."""
    cells = [
        {
            "name": f"{variant}-seeds{k * seeds}",
            "variant": variant,
            "scenario": scenario,
            "episodes": episodes,
            "seeds": list(range(k * seeds, (k + 1) * seeds)),
            "eval": {"maps": maps},
        }
        for k in range(n_cells)
    ]
    return parse_spec({"cells": cells}, "bench")


def own_s(marker: dict) -> float:
    """A cell's own time, from its marker."""
    return marker["import_s"] + marker["train_s"] + marker["eval_s"]


def idle_times(wall_s: float, markers: list[dict], nodes: int) -> list[float]:
    """Each node's time outside its cells' own in a sweep of `wall_s` (a node no cell ran on: all of it)."""
    busy: dict[str, float] = {}
    for m in markers:
        busy[m["node"]] = busy.get(m["node"], 0.0) + own_s(m)
    return [wall_s - b for b in busy.values()] + [wall_s] * (nodes - len(busy))


def ray_floor(address: str) -> float:
    """The least any sweep pays Ray, timed on the same cluster after the sweep: a driver connecting, one task
    that returns at once (a worker process started for it, as for every new driver), its result back,
    disconnecting. The task is a closure, sent by value, so its worker imports nothing of aqrr."""
    import ray

    def noop() -> None:
        return None

    t0 = time.perf_counter()
    ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    try:
        ray.get(ray.remote(num_cpus=1)(noop).remote())
    finally:
        ray.shutdown()
    return time.perf_counter() - t0


def run_once(cells: list[Cell], nodes: int, root: Path) -> dict:
    """One sweep of `cells` on a fresh cluster of `nodes` nodes with one CPU each."""
    tmp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's socket paths stay < 108 chars
    os.environ["RAY_TMPDIR"] = str(tmp)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    from ray.cluster_utils import Cluster

    t0 = time.perf_counter()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    for _ in range(nodes - 1):
        cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    start_s = time.perf_counter() - t0
    out = root / f"{nodes}-node"
    try:
        res = run_sweep(cells, out, address=cluster.address, quiet=True, group=False)  # the per-cell runner
        floor_s = ray_floor(cluster.address)
    finally:
        cluster.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
    if res.code != 0:
        raise RuntimeError(f"the {nodes}-node sweep failed: {res.records}")
    records = list(res.records.values())
    own = [own_s(r) for r in records]
    idle = idle_times(res.wall_s, records, nodes)
    shutil.rmtree(out, ignore_errors=True)
    t = res.times
    return {
        "parts_s": {  # where the overhead goes, as the driver and the markers saw it
            "connect": t["connected"] - t["start"],
            "to_first_task": min(r["started_at"] for r in records) - t["submitted"],
            "after_last_cell": t["collected"] - max(r["finished_at"] for r in records),
            "disconnect": t["end"] - t["collected"],
        },
        "nodes": nodes,
        "cluster_start_s": start_s,
        "sweep_wall_s": res.wall_s,
        "cells_per_hour": len(cells) * 3600 / res.wall_s,
        "cell_own_s": own,
        "imports_s": sum(r["import_s"] for r in records),
        "nodes_used": len({r["node"] for r in records}),
        "ray_overhead_s": min(idle),
        "ray_overhead_share": min(idle) / res.wall_s,
        "packing_s": sum(idle) / nodes - min(idle),
        "ray_floor_s": floor_s,
    }


def target_verdicts(median: dict[int, dict], speedup: float) -> list[dict]:
    """The speed-up and each node count's Ray overhead share against their targets."""
    checks = [("speedup", 2, speedup)] + [
        ("ray_overhead_share", n, m["ray_overhead_share"]) for n, m in median.items()
    ]
    return [
        {"target": name, "nodes": n, "bound": target(name).bound, "value": v, "met": target(name).met(v)}
        for name, n, v in checks
    ]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aqrr.bench.sweep", description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", type=int, default=8, help="cells in the sweep (default 8)")
    p.add_argument("--seeds", type=int, default=30, help="seeds a cell (default 30)")
    p.add_argument("--episodes", type=int, default=20, help="episodes a cell (default 20)")
    p.add_argument("--variant", default="aqrr", help="every cell's variant (default aqrr)")
    p.add_argument("--scenario", default="random", help="every cell's scenario (default random)")
    p.add_argument("--maps", type=int, default=10, help="held-out evaluation maps per cell (default 10)")
    p.add_argument("--repeat", type=int, default=1, help="rounds of (1 node, 2 nodes); medians are reported")
    p.add_argument("--json", action="store_true", help="print every round's figures as JSON")
    args = p.parse_args(argv)
    for flag in ("cells", "seeds", "episodes", "repeat"):
        if getattr(args, flag) < 1:
            p.error(f"--{flag} must be at least 1, got {getattr(args, flag)}")
    try:  # a bad variant, scenario or --maps: the SPEC's own one-line error
        cells = bench_cells(args.cells, args.seeds, args.episodes, args.variant, args.scenario, args.maps)
    except ConfigError as err:
        p.error(str(err))
    from aqrr.learning import rundir  # noqa: F401  (the runner imports torch: not part of what is timed)
    from aqrr.study.machine import machine_info

    load_before = os.getloadavg()
    runs: dict[int, list[dict]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory(prefix="aqrr-sweep-bench-") as root:
        for _ in range(args.repeat):  # interleaved, so that a change of the machine's speed hits both
            for nodes in (1, 2):
                runs[nodes].append(run_once(cells, nodes, Path(root)))
    median: dict[int, dict] = {
        n: {k: statistics.median(r[k] for r in rs) for k in rs[0] if k not in ("cell_own_s", "parts_s")}
        for n, rs in runs.items()
    }
    result = {
        "machine": machine_info() | {"load_before": load_before, "load_after": os.getloadavg()},
        "setup": {k: getattr(args, k) for k in ("cells", "seeds", "episodes", "variant", "scenario", "maps")},
        "runs": runs,
        "median": median,
    }
    result["speedup"] = median[2]["cells_per_hour"] / median[1]["cells_per_hour"]
    result["targets"] = target_verdicts(median, result["speedup"])
    print(json.dumps(result, indent=2) if args.json else report(result))
    return 0


def report(result: dict) -> str:
    s, m = result["setup"], result["machine"]
    lines = [
        f"{s['cells']} cells of {s['seeds']} seeds x {s['episodes']} episodes ({s['variant']} on "
        f"{s['scenario']}, {s['maps']} evaluation maps) on {m['cpu']}, {m['cores']} cores",
        f"load average {m['load_before'][0]:.2f} before, {m['load_after'][0]:.2f} after",
        "nodes  cluster start s  sweep s  cells/hour  cells' own s  Ray overhead s  share  packing s  "
        "floor s",
    ]
    for n, med in result["median"].items():
        own = statistics.median(sum(r["cell_own_s"]) for r in result["runs"][n])
        lines.append(
            f"{n:<5}  {med['cluster_start_s']:>15.1f}  {med['sweep_wall_s']:>7.1f}  "
            f"{med['cells_per_hour']:>10.0f}  {own:>12.1f}  {med['ray_overhead_s']:>14.1f}  "
            f"{med['ray_overhead_share']:>5.1%}  {med['packing_s']:>9.1f}  {med['ray_floor_s']:>7.1f}"
        )
    for n, runs in result["runs"].items():
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in runs[0]["parts_s"].items())
        lines.append(f"{n} node(s), first run: {parts}")
    lines.append(f"speed-up with 2 nodes: {result['speedup']:.2f}x")
    lines.append("targets (docs/speed.md):")
    for v in result["targets"]:
        t = target(v["target"])
        verdict = "met" if v["met"] else "MISSED"
        nodes = f"{v['nodes']} node{'s' * (v['nodes'] > 1)}"
        lines.append(f"  {t.name} {t.bound}, {nodes}: {t.show(v['value'])} {verdict}")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
