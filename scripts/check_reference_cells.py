"""Check that the sensitivity study's reference cells are the main study's seeds 0..n-1.

    .venv/bin/python scripts/check_reference_cells.py [--runs runs/sensitivity/reference]
        [--recording reports/recordings/greedy_paths.rrd]

The main study's runs live in DVC's cache, but its report's recording (in git) holds every seed's final
greedy path of every study variant, on the fixed map and on the first held-out random maps. A reference
cell (a variant at the protocol, seeds 0..n-1) trained by `aqrr sweep` must give, seed for seed, the same
paths: the same final network acting greedily on the same maps. This compares them as the recording
stores them (float32), and prints one line per cell: paths compared, paths equal (a variant the main study
does not train is said so). Exit code 0 when every path is equal, 1 otherwise, 2 when a file is missing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from aqrr.evaluation import recording
from aqrr.learning.rundir import SWEEP_MARKER, RunDir
from aqrr.study.reproduction import greedy_recording


def _strips(chunks: dict, entity: str) -> list[np.ndarray]:
    return [
        np.array(s, dtype=np.float32).reshape(-1, 2)
        for b in chunks.get(entity, [])
        for row in b.column("LineStrips2D:strips").to_pylist()
        for s in row
    ]


def check(runs: Path, rrd: Path) -> list[tuple[str, int, int]]:
    chunks = recording.read_chunks(rrd)
    out = []
    for cell in sorted(p for p in runs.iterdir() if (p / SWEEP_MARKER).is_file()):
        scenario, variant = cell.name.split("-", 1)
        table, paths = RunDir(cell).read_eval()
        compared = equal = 0
        for map_seed in sorted(set(table["map_seed"])):
            root = greedy_recording.map_root(scenario, int(map_seed))
            theirs = _strips(chunks, f"/{root}/{variant}")
            if not theirs:
                continue  # a held-out map the recording does not show
            on_map = np.flatnonzero(table["map_seed"].to_numpy() == map_seed)
            for i in on_map:
                seed = int(table["seed"][i])
                mine = np.asarray(paths[i], dtype=np.float32)
                compared += 1
                equal += int(seed < len(theirs) and np.array_equal(mine, theirs[seed]))
        out.append((cell.name, compared, equal))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default="runs/sensitivity/reference", help="the reference sweep's folder")
    ap.add_argument("--recording", default="reports/recordings/greedy_paths.rrd", help="the main report's")
    args = ap.parse_args(argv)
    runs, rrd = Path(args.runs), Path(args.recording)
    for p in (runs, rrd):
        if not p.exists():
            print(f"error: {p} does not exist", file=sys.stderr)
            return 2
    rows = check(runs, rrd)
    for name, compared, equal in rows:
        said = f"{equal:4d} of {compared:4d} greedy paths equal" if compared else "not in the main study"
        print(f"{name:24s} {said}")
    total, same = sum(r[1] for r in rows), sum(r[2] for r in rows)
    print(f"{sum(1 for r in rows if r[1])} cells of the main study's variants: {same} of {total} paths equal")
    return 0 if total and same == total else 1


if __name__ == "__main__":
    sys.exit(main())
