"""One rerun recording (.rrd) per (scenario, variant): open it with ``rerun <file>.rrd``.

Entity layout (each root gets its own 2D view in the viewer):

    train/map/{obstacles,start,goal}                 static; a one-map scenario (else under each episode)
    train/seed_000/episode_024/robot                 one point per step, timelines global_step/episode/step
    train/seed_000/episode_024/path                  the finished path, logged once when the episode ends
    eval/map_fixed/map/...                           static map of each greedy-evaluation map (map_<seed>
    eval/map_fixed/seed_000                          on maps drawn by seed); static final greedy paths
    curves/return/{mean,seed_000,...}, curves/epsilon scalars on the episode timeline

Each traced episode has its own entity path, so a dataframe view indexed by ``step`` never collapses two
episodes onto one row. The point per step plus one strip per episode keeps the file linear in the number
of steps (a strip that grows every step would make it quadratic).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr

FIXED = -1  # map_seed of a one-map scenario's map in evaluation tables
OBSTACLE_COLOR = [120, 120, 120]
START_COLOR = [230, 190, 40]  # the paper draws the start yellow and the goal red
GOAL_COLOR = [220, 40, 40]


def _log_map(rec: rr.RecordingStream, root: str, obstacles, start, goal) -> None:
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    rec.log(
        f"{root}/obstacles",
        rr.Points2D(obstacles[:, :2], radii=obstacles[:, 2], colors=OBSTACLE_COLOR),
        static=True,
    )
    rec.log(f"{root}/start", rr.Points2D([start], radii=0.4, colors=START_COLOR), static=True)
    rec.log(f"{root}/goal", rr.Points2D([goal], radii=0.4, colors=GOAL_COLOR), static=True)


def _log_trace(rec: rr.RecordingStream, trace: dict, with_map: bool) -> str:
    group = f"train/seed_{trace['seed']:03d}/episode_{trace['episode']:03d}"
    if with_map:
        _log_map(rec, f"{group}/map", trace["obstacles"], trace["start"], trace["goal"])
    pos = np.asarray(trace["positions"], dtype=float).reshape(-1, 2)
    steps = np.arange(len(pos))
    g0 = int(trace["global_step_start"])
    rec.send_columns(
        f"{group}/robot",
        indexes=[
            rr.TimeColumn("global_step", sequence=g0 + steps),
            rr.TimeColumn("episode", sequence=np.full(len(pos), int(trace["episode"]))),
            rr.TimeColumn("step", sequence=steps),
        ],
        columns=rr.Points2D.columns(positions=pos),
    )
    rec.set_time("global_step", sequence=g0 + len(pos) - 1)
    rec.set_time("episode", sequence=int(trace["episode"]))
    rec.set_time("step", sequence=len(pos) - 1)
    rec.log(f"{group}/path", rr.LineStrips2D([pos]))
    rec.reset_time()
    return group


def _log_curves(rec: rr.RecordingStream, episodes: pd.DataFrame) -> None:
    # Return per seed and its mean over seeds; epsilon follows one schedule shared by every seed.
    ret = episodes.pivot(index="episode", columns="seed", values="return").sort_index()
    series = {"curves/return/mean": ret.mean(axis=1)}
    series.update({f"curves/return/seed_{int(s):03d}": ret[s] for s in ret.columns})
    series["curves/epsilon"] = episodes.groupby("episode")["epsilon"].mean()
    for entity, values in series.items():
        values = values.dropna()
        rec.send_columns(
            entity,
            indexes=[rr.TimeColumn("episode", sequence=values.index.to_numpy())],
            columns=rr.Scalars.columns(scalars=values.to_numpy(dtype=float)),
        )


def write_recording(
    path: str | Path,
    *,
    scenario: str,
    variant: str,
    traces: Sequence[dict],
    episodes: pd.DataFrame,
    eval_table: pd.DataFrame,
    eval_paths: Sequence[np.ndarray],
    get_map: Callable | None = None,
    eval_maps_logged: int | None = 6,
) -> Path:
    """Write the recording of one (scenario, variant) run and return its path.

    ``traces`` is the learner's traces.json, ``episodes`` its per-episode table, ``eval_table``/``eval_paths``
    the greedy evaluation (rows aligned). ``get_map(scenario, map_seed)`` gives an evaluation map (default:
    ``aqrr.world.scenarios.make_map``). Only the first ``eval_maps_logged`` evaluation maps are logged (None:
    all): a hundred maps of a hundred overlaid paths each is more than a viewer can show usefully.
    """
    if len(eval_table) != len(eval_paths):
        raise ValueError(f"eval_table has {len(eval_table)} rows but eval_paths has {len(eval_paths)} paths")
    if get_map is None:
        from aqrr.world.scenarios import make_map as get_map
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("aqrr", recording_id=f"aqrr-{scenario}-{variant}")
    rec.save(path)
    from aqrr.world.scenarios import scenario as get_scenario

    fixed = not get_scenario(scenario).draws_map_seeds  # one map for every episode: logged once

    if fixed and traces:
        t = traces[0]
        _log_map(rec, "train/map", t["obstacles"], t["start"], t["goal"])
    for trace in traces:
        _log_trace(rec, trace, with_map=not fixed)

    map_seeds = list(dict.fromkeys(int(m) for m in eval_table["map_seed"]))
    if eval_maps_logged is not None:
        map_seeds = map_seeds[:eval_maps_logged]
    for map_seed in map_seeds:
        root = f"eval/map_{scenario}" if map_seed == FIXED else f"eval/map_{map_seed}"
        m = get_map(scenario, None if map_seed == FIXED else map_seed)
        _log_map(rec, f"{root}/map", m.obstacles, m.start, m.goal)
        rows = np.flatnonzero(eval_table["map_seed"].to_numpy() == map_seed)
        for i in rows:
            seed = int(eval_table["seed"].iloc[i])
            rec.log(
                f"{root}/seed_{seed:03d}",
                rr.LineStrips2D([np.asarray(eval_paths[i], dtype=float)]),
                static=True,
            )

    _log_curves(rec, episodes)
    rec.flush()
    rec.disconnect()  # finalises the file (writes its footer)
    return path


# --- reading back (used by the tests and handy in a notebook) ------------------------------------------


def read_chunks(path: str | Path) -> dict[str, list]:
    """Every chunk of a recording as {entity_path: [pyarrow.RecordBatch, ...]}."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for ch in RrdReader(str(path)).stream().collect().stream():
        out.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return out


def read_positions(path: str | Path, entity: str, timeline: str = "step") -> np.ndarray:
    """The Points2D positions logged at ``entity`` as an [N, 2] array, ordered by ``timeline``."""
    entity = "/" + entity.lstrip("/")
    batches = read_chunks(path).get(entity)
    if not batches:
        raise KeyError(f"no entity {entity} in {path}")
    rows = []
    for b in batches:
        times = b.column(timeline).to_pylist()
        for t, pts in zip(times, b.column("Points2D:positions").to_pylist(), strict=True):
            rows.extend((t, p) for p in pts)
    rows.sort(key=lambda r: r[0])
    return np.array([p for _, p in rows], dtype=float).reshape(-1, 2)


def read_strips(path: str | Path, entity: str) -> list[np.ndarray]:
    """The LineStrips2D logged at ``entity``, each as an [N, 2] array, in logging order."""
    entity = "/" + entity.lstrip("/")
    batches = read_chunks(path).get(entity)
    if not batches:
        raise KeyError(f"no entity {entity} in {path}")
    return [
        np.array(s, dtype=float).reshape(-1, 2)
        for b in batches
        for row in b.column("LineStrips2D:strips").to_pylist()
        for s in row
    ]
