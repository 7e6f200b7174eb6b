"""The report's recording (recordings/greedy_paths.rrd): every variant's final greedy paths, all seeds, on
each scenario's maps. Open it with ``rerun <file>.rrd``.

It holds, per scenario, ``<scenario>/map/...`` and ``<scenario>/<variant>`` for a one-map scenario,
``<scenario>/map_<seed>/{map/...,<variant>}`` for the first held-out maps of one that draws maps; a variant's
entity holds one strip per seed, in seed order, labelled with the seed (shown on hover). One entity per seed
would cost a chunk each: four times the file's size. Maps, colours and the y-up view are drawn as in a train
stage's recording (`aqrr.evaluation.recording`). On a moving scenario the map's circles are logged at every
step (``log_moving_map``) and each variant's robots at each step under ``<map>/<variant>/robots`` (one dot
per seed, in seed order, for the first `MOVING_ROBOTS` seeds), on the ``step`` timeline, which the time panel
then shows.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr
import rerun.blueprint as rrb

from aqrr.evaluation.recording import (
    FIXED,
    GREEDY_WIDTH,
    Y_UP,
    colour_name,
    log_map,
    log_moving_map,
    log_robots,
    map_title,
    map_view,
    new_stream,
    variant_rgb,
)
from aqrr.learning import variants
from aqrr.world.scenarios import SCENARIOS
from aqrr.world.scenarios import scenario as get_scenario

MOVING_ROBOTS = 10
"""Seeds per variant whose robots move in step with the circles (every seed's path is drawn): a dot per seed
and step for all 100 would triple the file, to about 13 MB at the study's size."""


def _eval_of(run) -> tuple[pd.DataFrame, Sequence[np.ndarray]]:
    """(eval_table, eval_paths) of a pair or of a run as the report loads it (``.eval``, ``.eval_paths``)."""
    return tuple(run) if isinstance(run, tuple | list) else (run.eval, run.eval_paths)


def _maps(runs: Mapping, maps_per_scenario: int) -> dict[str, list[int]]:
    """Per scenario in registry order, the map seeds to draw: its one map, or its first held-out maps."""
    out: dict[str, list[int]] = {}
    for scenario in [s for s in SCENARIOS if any(k[0] == s for k in runs)]:
        seen = [_eval_of(r)[0]["map_seed"] for (s, _), r in runs.items() if s == scenario]
        seeds = list(dict.fromkeys(int(m) for col in seen for m in col))
        out[scenario] = [FIXED] if FIXED in seeds else sorted(seeds)[:maps_per_scenario]
    return out


def _longest(runs: Mapping, scenario: str, map_seed: int) -> int:
    """Points in the longest greedy path of any variant on a map."""
    lengths = [
        len(paths[i])
        for (s, _), run in runs.items()
        if s == scenario
        for table, paths in [_eval_of(run)]
        for i in np.flatnonzero(table["map_seed"].to_numpy() == map_seed)
    ]
    return max(lengths, default=1)


def map_root(scenario: str, map_seed: int) -> str:
    """The entity under which a map and every variant's paths on it lie."""
    return scenario if map_seed == FIXED else f"{scenario}/map_{map_seed}"


def _blueprint(maps: dict[str, list[int]]) -> rrb.Blueprint:
    """One tab per scenario, the one-map scenarios first (the fixed map opens), then the text."""
    tabs = []
    for scenario, seeds in sorted(maps.items(), key=lambda kv: kv[1] != [FIXED]):
        views = [map_view(f"/{map_root(scenario, m)}/**", map_title(scenario, m)) for m in seeds]
        tabs.append(views[0] if len(views) == 1 else rrb.Grid(*views, name=f"{scenario}: held-out maps"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(*tabs, active_tab=0),
            rrb.TextDocumentView(origin="/about", name="about this recording"),
            column_shares=[3, 1],
        ),
        # Static paths only (no timeline to show), unless circles move.
        rrb.TimePanel(timeline="step", state="collapsed")
        if any(get_scenario(s).moving for s in maps)
        else rrb.TimePanel(state="hidden"),
        collapse_panels=True,
    )


def _text(runs: Mapping, maps: dict[str, list[int]]) -> str:
    shown = [v for v in variants.VARIANTS if any(k[1] == v for k in runs)]
    shown += sorted({k[1] for k in runs} - set(shown))
    lines = [f"- **{variants.label(v)}** (`{v}`): {colour_name(v)}" for v in shown]
    where = [
        f"- `{s}/`: {get_scenario(s).title}, "
        + ("its one map" if seeds == [FIXED] else f"the first {len(seeds)} held-out maps (one per view)")
        for s, seeds in maps.items()
    ]
    return "\n".join(
        [
            "# Final greedy paths of every variant",
            "",
            "Every seed's final network acting greedily (no exploration), one line per seed, drawn y-up",
            "as in the report's figures (start yellow, goal red, obstacles grey). Each variant has its own",
            "entity (`<map>/<variant>`, one line per seed; hover a line for its seed): hide or show a",
            "variant with its eye icon in the blueprint panel (top left).",
            "",
            *where,
            "",
            "Colours, as in the report's figures:",
            "",
            *lines,
        ]
    )


def write_greedy_paths(
    path: str | Path,
    runs: Mapping[tuple[str, str], object],
    *,
    maps_per_scenario: int = 6,
    get_map: Callable | None = None,
) -> Path:
    """Write every variant's final greedy paths, all seeds, on each scenario's maps; return the path.

    ``runs`` maps (scenario, variant) to ``(eval_table, eval_paths)`` (rows aligned) or to a run with
    ``.eval`` and ``.eval_paths`` (``aqrr.study.reproduction.report.load_study``). A one-map scenario is
    drawn on its map,
    one that draws maps on its first ``maps_per_scenario`` held-out maps. Paths are float32 and static, so
    the study's 7 variants x 100 seeds x 7 maps stay a few MB, small enough for git.
    """
    if get_map is None:
        from aqrr.world.scenarios import make_map as get_map
    path = Path(path)
    maps = _maps(runs, maps_per_scenario)
    rec = new_stream(path, "aqrr-greedy-paths", _blueprint(maps))
    rec.log("about", rr.TextDocument(_text(runs, maps), media_type=rr.MediaType.MARKDOWN), static=True)
    for scenario, seeds in maps.items():
        rec.log(scenario, Y_UP, static=True)
        for map_seed in seeds:
            root = map_root(scenario, map_seed)
            m = get_map(scenario, None if map_seed == FIXED else map_seed)
            if get_scenario(scenario).moving:  # the circles for as long as the longest path on the map
                log_moving_map(rec, f"{root}/map", m, _longest(runs, scenario, map_seed))
            else:
                log_map(rec, f"{root}/map", m.obstacles, m.start, m.goal)
        for (s, variant), run in runs.items():
            if s != scenario:
                continue
            table, paths = _eval_of(run)
            if len(table) != len(paths):
                raise ValueError(f"{s}/{variant}: {len(table)} eval rows but {len(paths)} paths")
            on_map, seed_of = table["map_seed"].to_numpy(), table["seed"].to_numpy()
            for map_seed in seeds:
                rows = sorted(np.flatnonzero(on_map == map_seed), key=lambda i: seed_of[i])
                strips = [np.asarray(paths[i], dtype=np.float32) for i in rows]
                rec.log(
                    f"{map_root(scenario, map_seed)}/{variant}",
                    rr.LineStrips2D(
                        strips,
                        colors=variant_rgb(variant),
                        radii=GREEDY_WIDTH,
                        labels=[f"{variants.label(variant)}, seed {seed_of[i]}" for i in rows],
                        show_labels=False,
                    ),
                    static=True,
                )
                if get_scenario(scenario).moving and rows:
                    rgb = variant_rgb(variant)
                    entity = f"{map_root(scenario, map_seed)}/{variant}/robots"
                    log_robots(rec, entity, table, paths, rows[:MOVING_ROBOTS], rgb)
    rec.flush()
    rec.disconnect()
    return path
