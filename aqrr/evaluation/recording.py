"""Rerun recordings (.rrd) of a train stage: one per (scenario, variant). Open one with
``rerun <file>.rrd``; it carries a blueprint, so the viewer opens on a set layout. The report's recording of
every variant's greedy paths (`aqrr.study.reproduction.greedy_recording`) draws with the helpers here.

Entity layout of a train stage's recording (``write_recording``):

    about                                            markdown: what the recording holds, colours, timelines
    train                                            static y-up transform (see Y_UP)
    train/map/{obstacles,start,goal}                 static; a one-map scenario (else under each episode)
    train/seed_000/episode_024/robot                 one point per step, timelines global_step/episode/step
    train/seed_000/episode_024/path                  the finished path, logged once when the episode ends
    eval                                             static y-up transform
    eval/map_fixed/map/...                           static map of each greedy-evaluation map (map_<seed>
    eval/map_fixed/seed_000                          on maps drawn by seed); static final greedy paths
    curves/return/mean                               mean return over seeds, on the episode timeline
    curves/return/seeds/seed_000                     each seed's return (hidden by the blueprint)
    curves/epsilon                                   the exploration rate per episode

On a moving scenario (``Scenario.moving``) the maps' circles are time-varying: ``.../map/obstacles`` holds
their centres at each step (``Map.obstacles_at(step)``; radii and colour static), ``.../map/patrols`` the
static patrol segments, and each evaluation map gains ``eval/map_<seed>/robots``, every seed's greedy robot
at each step (a finished one stays where it ended), so that the paths play in step with the circles. The
evaluation maps' circles and robots are on the ``step`` timeline; a traced episode's circles on its own
map are on all three timelines, as its robot; a one-map scenario's shared ``train/map`` on ``step``. The
time panel then opens on ``step``. A still scenario's recording is as above, unchanged.

Greedy paths are drawn in the variant's colour (``variants.color``, as in the report's figures), training
trajectories in a lighter tint of it. Each traced episode has its own entity path, so a dataframe view
indexed by ``step`` never collapses two episodes onto one row. The point per step plus one strip per
episode keeps the file linear in the number of steps (a strip that grows every step would make it quadratic).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr
import rerun.blueprint as rrb
from matplotlib.colors import to_hex, to_rgb

from aqrr.learning import variants
from aqrr.world.geometry import WORLD_SIZE
from aqrr.world.scenarios import scenario as get_scenario

FIXED = -1  # map_seed of a one-map scenario's map in evaluation tables
OBSTACLE_COLOR = [120, 120, 120]
START_COLOR = [230, 190, 40]  # the paper draws the start yellow and the goal red
GOAL_COLOR = [220, 40, 40]
MAP_BACKGROUND = [255, 255, 255]  # white, as the report's figures
EPSILON_COLOR = [150, 150, 150]
SEED_COLOR = [150, 150, 150]
FALLBACK_COLOR = "0.3"  # a variant the registry does not know
GREEDY_WIDTH = 0.06  # line radii in metres
TRAIN_WIDTH = 0.05
TIMELINES = ("episode", "step", "global_step")
PATROL_COLOR = [200, 200, 200]  # a moving circle's patrol segment
PATROL_WIDTH = 0.04

# 2D views draw +y downward; the report's figures draw it upward. Mirroring y about the world's middle on
# each spatial root keeps the logged coordinates the world's own (what a hover or a read-back shows) and
# puts the view's y in [0, WORLD_SIZE] like the world's, so the views' bounds are the world's square.
Y_UP = rr.Transform3D(translation=[0.0, WORLD_SIZE, 0.0], scale=[1.0, -1.0, 1.0])
BOUNDS = rrb.VisualBounds2D(x_range=[-0.5, WORLD_SIZE + 0.5], y_range=[-0.5, WORLD_SIZE + 0.5])
_COLOUR_NAMES = {  # matplotlib's default cycle, named for the text panels
    "#1f77b4": "blue", "#ff7f0e": "orange", "#2ca02c": "green", "#d62728": "red", "#9467bd": "purple",
    "#8c564b": "brown", "#e377c2": "pink", "#7f7f7f": "grey", "#bcbd22": "olive", "#17becf": "cyan",
}  # fmt: skip


def variant_rgb(name: str) -> list[int]:
    """The variant's colour of the report's figures as 0-255 RGB."""
    return [round(255 * c) for c in to_rgb(variants.color(name) or FALLBACK_COLOR)]


def _tint(rgb: list[int], amount: float = 0.55) -> list[int]:
    return [round(c + (255 - c) * amount) for c in rgb]


def colour_name(name: str) -> str:
    hexa = to_hex(variants.color(name) or FALLBACK_COLOR)
    return f"{_COLOUR_NAMES.get(hexa, 'colour')} {hexa}"


def new_stream(path: Path, app: str, blueprint: rrb.Blueprint) -> rr.RecordingStream:
    # One application id per layout: the viewer keeps a blueprint per application id, so recordings that
    # shared one would open on whichever layout the viewer saw first.
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(app, recording_id=app)
    # Without these every logged row gets log_tick and log_time timelines too, which mean nothing here.
    rec.set_log_tick_enabled(False)
    rec.set_log_time_enabled(False)
    rec.save(path, default_blueprint=blueprint)
    return rec


def log_map(rec: rr.RecordingStream, root: str, obstacles, start, goal) -> None:
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    rec.log(
        f"{root}/obstacles",
        rr.Points2D(obstacles[:, :2], radii=obstacles[:, 2], colors=OBSTACLE_COLOR),
        static=True,
    )
    rec.log(f"{root}/start", rr.Points2D([start], radii=0.4, colors=START_COLOR), static=True)
    rec.log(f"{root}/goal", rr.Points2D([goal], radii=0.4, colors=GOAL_COLOR), static=True)


def log_moving_map(
    rec: rr.RecordingStream, root: str, m, steps: int, indexes: Callable | None = None
) -> None:
    """A moving map ``m``: start, goal and patrol segments static, the circles at steps 0 .. steps - 1 (at
    step k ``m.obstacles_at(k)``) on the timelines ``indexes(np.arange(steps))`` gives (default: step)."""
    obstacles = np.asarray(m.obstacles, dtype=float).reshape(-1, 3)
    n, k = len(obstacles), np.arange(max(int(steps), 1))
    rec.log(f"{root}/start", rr.Points2D([m.start], radii=0.4, colors=START_COLOR), static=True)
    rec.log(f"{root}/goal", rr.Points2D([m.goal], radii=0.4, colors=GOAL_COLOR), static=True)
    ends = list(m.patrols().values())
    if ends:
        rec.log(
            f"{root}/patrols", rr.LineStrips2D(ends, colors=PATROL_COLOR, radii=PATROL_WIDTH), static=True
        )
    rec.log(
        f"{root}/obstacles",
        rr.Points2D.from_fields(radii=obstacles[:, 2], colors=OBSTACLE_COLOR),
        static=True,
    )
    centres = np.stack([np.asarray(m.obstacles_at(int(t)), dtype=float)[:, :2] for t in k])  # [T, n, 2]
    rec.send_columns(
        f"{root}/obstacles",
        indexes=indexes(k) if indexes else [rr.TimeColumn("step", sequence=k)],
        columns=rr.Points2D.columns(positions=centres.reshape(-1, 2)).partition([n] * len(k)),
    )


def _trace_indexes(trace: dict) -> Callable:
    """The timelines of a traced episode's rows at its steps: global_step, episode and step."""
    g0, episode = int(trace["global_step_start"]), int(trace["episode"])
    return lambda steps: [
        rr.TimeColumn("global_step", sequence=g0 + steps),
        rr.TimeColumn("episode", sequence=np.full(len(steps), episode)),
        rr.TimeColumn("step", sequence=steps),
    ]


def _log_trace(rec: rr.RecordingStream, trace: dict, with_map, rgb: list[int]) -> str:
    """One traced episode; ``with_map``: False (the map is logged once elsewhere), True (its still map from
    the trace), or a moving Map (its circles logged on the episode's timelines)."""
    group = f"train/seed_{trace['seed']:03d}/episode_{trace['episode']:03d}"
    pos = np.asarray(trace["positions"], dtype=float).reshape(-1, 2)
    if with_map is True:
        log_map(rec, f"{group}/map", trace["obstacles"], trace["start"], trace["goal"])
    elif with_map is not False:
        log_moving_map(rec, f"{group}/map", with_map, len(pos), _trace_indexes(trace))
    steps = np.arange(len(pos))
    g0 = int(trace["global_step_start"])
    rec.log(f"{group}/robot", rr.Points2D.from_fields(radii=0.3, colors=rgb), static=True)
    rec.send_columns(
        f"{group}/robot", indexes=_trace_indexes(trace)(steps), columns=rr.Points2D.columns(positions=pos)
    )
    rec.set_time("global_step", sequence=g0 + len(pos) - 1)
    rec.set_time("episode", sequence=int(trace["episode"]))
    rec.set_time("step", sequence=len(pos) - 1)
    rec.log(f"{group}/path", rr.LineStrips2D([pos], colors=_tint(rgb), radii=TRAIN_WIDTH))
    rec.reset_time()
    return group


def _log_curves(rec: rr.RecordingStream, episodes: pd.DataFrame, variant: str) -> None:
    if episodes.empty:
        return
    # Return per seed and its mean over seeds; epsilon follows one schedule shared by every seed.
    ret = episodes.pivot(index="episode", columns="seed", values="return").sort_index()
    series = {"curves/return/mean": ret.mean(axis=1)}
    series.update({f"curves/return/seeds/seed_{int(s):03d}": ret[s] for s in ret.columns})
    series["curves/epsilon"] = episodes.groupby("episode")["epsilon"].mean()
    style = {
        "curves/return/mean": rr.SeriesLines(
            colors=variant_rgb(variant), widths=2.5, names="mean over seeds"
        ),
        "curves/epsilon": rr.SeriesLines(colors=EPSILON_COLOR, widths=2.0, names="ε"),
    }
    for entity, values in series.items():
        seed_style = rr.SeriesLines(colors=SEED_COLOR, widths=0.8, names=entity.rsplit("/", 1)[-1])
        rec.log(entity, style.get(entity, seed_style), static=True)
        values = values.dropna()
        rec.send_columns(
            entity,
            indexes=[rr.TimeColumn("episode", sequence=values.index.to_numpy())],
            columns=rr.Scalars.columns(scalars=values.to_numpy(dtype=float)),
        )


def map_view(contents: str | list[str], name: str) -> rrb.Spatial2DView:
    # The origin stays at "/" so that the y-up transform of the spatial root applies (a view draws in its
    # origin's own frame, which that root's transform would otherwise define).
    return rrb.Spatial2DView(
        origin="/", contents=contents, name=name, background=MAP_BACKGROUND, visual_bounds=BOUNDS
    )


def _eval_root(scenario: str, map_seed: int) -> str:
    return f"eval/map_{scenario}" if map_seed == FIXED else f"eval/map_{map_seed}"


def map_title(scenario: str, map_seed: int) -> str:
    return f"{scenario} map" if map_seed == FIXED else f"held-out map {map_seed}"


def _train_blueprint(scenario: str, map_seeds: list[int], traces: Sequence[dict]) -> rrb.Blueprint:
    """Maps large and first (greedy paths on the first map in front), then the text, return and ε."""
    tabs = [
        map_view(f"/{_eval_root(scenario, m)}/**", f"greedy paths · {map_title(scenario, m)}")
        for m in map_seeds
    ]
    if traces and not get_scenario(scenario).draws_map_seeds:
        tabs.append(map_view("/train/**", "training trajectories"))
    elif traces:  # every traced episode ran on its own map
        episodes = [
            map_view(
                f"/train/seed_{t['seed']:03d}/episode_{t['episode']:03d}/**",
                f"seed {t['seed']}, ep. {t['episode']}",
            )
            for t in traces
        ]
        tabs.append(rrb.Grid(*episodes, name="training trajectories"))
    side = rrb.Vertical(
        rrb.TextDocumentView(origin="/about", name="about this recording"),
        rrb.TimeSeriesView(
            origin="/curves/return",
            name="return per episode",
            overrides={"/curves/return/seeds": rrb.EntityBehavior(visible=False)},
        ),
        rrb.TimeSeriesView(origin="/curves/epsilon", name="ε (exploration rate)"),
        row_shares=[2, 3, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Tabs(*tabs, active_tab=0), side, column_shares=[3, 2]),
        rrb.TimePanel(timeline="step" if get_scenario(scenario).moving else "episode", state="collapsed"),
        collapse_panels=True,
    )


def _train_text(scenario: str, variant: str, traces, episodes: pd.DataFrame, eval_table, map_seeds) -> str:
    sc = get_scenario(scenario)
    seeds = int(episodes["seed"].nunique()) if not episodes.empty else int(eval_table["seed"].nunique())
    n_ep = int(episodes["episode"].nunique()) if not episodes.empty else 0
    traced_seeds = ", ".join(str(s) for s in sorted({int(t["seed"]) for t in traces})) or "none"
    traced_eps = ", ".join(str(e) for e in sorted({int(t["episode"]) for t in traces})) or "none"
    maps = "its one map" if map_seeds == [FIXED] else f"the first {len(map_seeds)} held-out maps"
    return f"""# {variants.label(variant)} on {sc.title}

{seeds} trainings (seeds) × {n_ep} episodes. The maps are drawn y-up, as in the report's figures: x right,
y up, metres; start yellow, goal red, obstacles grey.

- **Greedy paths** (`eval/`, {colour_name(variant)}, the variant's colour in the report): every seed's final
  network acting greedily on {maps}, one tab per map.
- **Training trajectories** (`train/`, a lighter tint of that colour; last tab): seeds {traced_seeds} at
  episodes {traced_eps}, the robot one point per step.
- **Return per episode**: the mean over seeds. Each seed's series is under `curves/return/seeds`, hidden:
  show it with its eye icon in the blueprint panel (top left).
- **ε**: the exploration rate of each episode.

Timelines: `episode` (the curves; a traced episode appears at its number), `step` (the step within an
episode: plays a traced episode), `global_step` (steps since the training began).
""" + (_MOVING_TEXT if sc.moving else "")


_MOVING_TEXT = """
**Moving circles.** The circles patrol their light grey segments; they are logged at every step, so play
the `step` timeline (the time panel opens on it): the greedy robots of every seed (`eval/.../robots`, one
dot per seed, which stays where its episode ended) and the traced episodes move in step with them. The
greedy paths are drawn whole, at every step. The curves are on the `episode` timeline.
"""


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
    map_seeds = list(dict.fromkeys(int(m) for m in eval_table["map_seed"]))[:eval_maps_logged]
    blueprint = _train_blueprint(scenario, map_seeds, traces)
    rec = new_stream(path, f"aqrr-{scenario}-{variant}", blueprint)
    rgb = variant_rgb(variant)
    text = _train_text(scenario, variant, traces, episodes, eval_table, map_seeds)
    rec.log("about", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
    rec.log("train", Y_UP, static=True)
    rec.log("eval", Y_UP, static=True)

    sc = get_scenario(scenario)
    fixed = not sc.draws_map_seeds  # one map for every episode: logged once
    if fixed and traces and sc.moving:
        longest = max(len(t["positions"]) for t in traces)
        log_moving_map(rec, "train/map", get_map(scenario, None), longest)
    elif fixed and traces:
        t = traces[0]
        log_map(rec, "train/map", t["obstacles"], t["start"], t["goal"])
    for trace in traces:
        with_map = not fixed and (get_map(scenario, trace["map_seed"]) if sc.moving else True)
        _log_trace(rec, trace, with_map=with_map, rgb=rgb)

    for map_seed in map_seeds:
        root = _eval_root(scenario, map_seed)
        m = get_map(scenario, None if map_seed == FIXED else map_seed)
        rows = np.flatnonzero(eval_table["map_seed"].to_numpy() == map_seed)
        if sc.moving:
            log_moving_map(rec, f"{root}/map", m, max(len(eval_paths[i]) for i in rows))
            log_robots(rec, f"{root}/robots", eval_table, eval_paths, rows, rgb)
        else:
            log_map(rec, f"{root}/map", m.obstacles, m.start, m.goal)
        for i in rows:
            seed = int(eval_table["seed"].iloc[i])
            strip = np.asarray(eval_paths[i], dtype=np.float32)
            rec.log(
                f"{root}/seed_{seed:03d}",
                rr.LineStrips2D([strip], colors=rgb, radii=GREEDY_WIDTH),
                static=True,
            )

    _log_curves(rec, episodes, variant)
    rec.flush()
    rec.disconnect()  # finalises the file (writes its footer)
    return path


def log_robots(rec: rr.RecordingStream, entity: str, table: pd.DataFrame, paths, rows, rgb) -> None:
    """Every seed's greedy robot on one map at each step, in seed order (one that finished stays put)."""
    rows = sorted(rows, key=lambda i: int(table["seed"].iloc[i]))
    seeds = [int(table["seed"].iloc[i]) for i in rows]
    tracks = [np.asarray(paths[i], dtype=float).reshape(-1, 2) for i in rows]
    k = np.arange(max(len(p) for p in tracks))
    at = np.stack([p[np.minimum(k, len(p) - 1)] for p in tracks], axis=1)  # [T, seeds, 2]
    rec.log(
        entity,
        rr.Points2D.from_fields(
            radii=0.3, colors=rgb, labels=[f"seed {s}" for s in seeds], show_labels=False
        ),
        static=True,
    )
    rec.send_columns(
        entity,
        indexes=[rr.TimeColumn("step", sequence=k)],
        columns=rr.Points2D.columns(positions=at.reshape(-1, 2)).partition([len(rows)] * len(k)),
    )


# --- reading back (used by the tests and handy in a notebook) ------------------------------------------


def read_chunks(path: str | Path) -> dict[str, list]:
    """Every chunk of a recording's data as {entity_path: [pyarrow.RecordBatch, ...]}."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for ch in RrdReader(str(path)).stream().collect().stream():
        out.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return out


def read_blueprint(path: str | Path) -> dict[str, dict[str, list]]:
    """The blueprint stored in a recording as {entity_path: {component: value}}, e.g.
    ``/view/<id>`` -> ``{"ViewBlueprint:class_identifier": "2D", "ViewBlueprint:space_origin": "/", ...}``.
    A value is the component's last row as pyarrow gives it; a one-element list is unwrapped."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    (store,) = reader.blueprints()
    out: dict[str, dict[str, list]] = {}
    for ch in reader.stream(store=store).collect().stream():
        batch = ch.to_record_batch()
        fields = out.setdefault(ch.entity_path, {})
        for name in batch.schema.names:
            if ":" in name:  # components; the rest are row ids and timelines
                value = batch.column(name).to_pylist()[-1]
                fields[name] = value[0] if isinstance(value, list) and len(value) == 1 else value
    return out


def read_positions(path: str | Path, entity: str, timeline: str = "step") -> np.ndarray:
    """The Points2D positions logged at ``entity`` as an [N, 2] array, ordered by ``timeline``."""
    entity = "/" + entity.lstrip("/")
    batches = read_chunks(path).get(entity)
    if not batches:
        raise KeyError(f"no entity {entity} in {path}")
    rows = []
    for b in batches:
        if timeline not in b.schema.names:  # the static style (radius, colour)
            continue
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
