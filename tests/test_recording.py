"""A recording read back with rerun.chunk.RrdReader holds exactly the trajectories that produced it, and the
blueprint stored in it lays the viewer out as the reader needs: the map first and largest, drawn y-up."""

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from aqrr.evaluation import recording
from aqrr.learning import variants
from aqrr.study.reproduction import greedy_recording
from aqrr.world.geometry import WORLD_SIZE
from aqrr.world.scenarios import SCENARIOS

FIXED_NAME = next(s for s, sc in SCENARIOS.items() if not sc.draws_map_seeds)
DRAWN_NAME = next(s for s, sc in SCENARIOS.items() if sc.draws_map_seeds)
HELD_OUT = SCENARIOS[DRAWN_NAME].held_out_base
STUDY = [s for s, sc in SCENARIOS.items() if getattr(sc, "in_study", True)]


def _fake_map(scenario, map_seed):
    """A still scenario's stand-in map; a moving scenario's own (its circles move in the recording)."""
    if SCENARIOS[scenario].moving:
        return SCENARIOS[scenario].map(None if map_seed == recording.FIXED else map_seed)
    rng = np.random.default_rng(map_seed)
    return SimpleNamespace(
        obstacles=rng.uniform(1, 20, (5, 3)),
        start=np.array([1.0, 1.0]),
        goal=np.array([24.0, 24.0]),
        heading=0.0,
        motion=None,
    )


def _trace(seed, episode, g0, n):
    # A wiggly walk whose points are all distinct, so a reordering or a dropped step would show.
    rng = np.random.default_rng(seed * 1000 + episode)
    pos = np.cumsum(rng.normal(0, 0.3, (n, 2)), axis=0) + 2.0
    return {
        "seed": seed,
        "episode": episode,
        "global_step_start": g0,
        "map_seed": 11 + episode,
        "obstacles": [[5.0, 5.0, 1.0], [10.0, 12.0, 2.0]],
        "start": pos[0].tolist(),
        "goal": [24.0, 24.0],
        "positions": pos.tolist(),
    }


TRACES = [_trace(0, 0, 0, 37), _trace(0, 4, 400, 12), _trace(1, 0, 0, 20)]
EPISODES = pd.DataFrame(
    [{"seed": s, "episode": e, "return": float(s + e), "epsilon": 0.9**e} for s in range(2) for e in range(5)]
)


def _map_seeds(scenario):
    return [recording.FIXED] if scenario == FIXED_NAME else [HELD_OUT, HELD_OUT + 1]


def _write(tmp_path, scenario, variant="aqrr"):
    table = pd.DataFrame([{"seed": s, "map_seed": m} for m in _map_seeds(scenario) for s in range(2)])
    paths = [np.random.default_rng(i).uniform(0, 25, (5 + i, 2)) for i in range(len(table))]
    out = recording.write_recording(
        tmp_path / "r.rrd",
        scenario=scenario,
        variant=variant,
        traces=TRACES,
        episodes=EPISODES,
        eval_table=table,
        eval_paths=paths,
        get_map=_fake_map,
    )
    return out, table, paths


def _packed(rgb):
    """Rerun stores a colour as one uint32, 0xRRGGBBAA."""
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | 0xFF


def _component(chunks, entity, component):
    values = [
        v for b in chunks[entity] if component in b.schema.names for v in b.column(component).to_pylist()
    ]
    assert values, f"{entity} has no {component}"
    return values[0]


class Layout:
    """The blueprint of a recording as a tree: containers and views by their ids."""

    def __init__(self, path):
        self.bp = recording.read_blueprint(path)
        root = self.bp["/viewport"]["ViewportBlueprint:root_container"]
        self.root = self.node(f"container/{_uuid(root)}")

    def node(self, ref):
        return {"ref": ref, **self.bp["/" + ref]}

    def children(self, node):
        return [self.node(r) for r in node["ContainerBlueprint:contents"]]

    def kind(self, node):
        return {1: "tabs", 2: "horizontal", 3: "vertical", 4: "grid"}[
            node["ContainerBlueprint:container_kind"]
        ]

    def views(self, node=None):
        node = node or self.root
        if node["ref"].startswith("view/"):
            return [node]
        return [v for c in self.children(node) for v in self.views(c)]

    def contents(self, view):
        return self.bp[f"/{view['ref']}/ViewContents"]["ViewContents:query"]

    def active(self, tabs):
        return self.node(tabs["ContainerBlueprint:active_tab"])

    def overrides(self, view):
        prefix = f"/{view['ref']}/ViewContents/overrides/"
        return {e[len(prefix) :]: v for e, v in self.bp.items() if e.startswith(prefix)}


def _uuid(raw):
    import uuid

    return str(uuid.UUID(bytes=bytes(raw)))


@pytest.mark.parametrize("scenario", [FIXED_NAME, DRAWN_NAME])
def test_positions_read_back_equal_trajectory(tmp_path, scenario):
    # Two episodes of one seed both start at step 0: they must not collapse onto each other.
    out, table, paths = _write(tmp_path, scenario)
    assert out.exists() and out.stat().st_size > 0

    for t in TRACES:
        group = f"train/seed_{t['seed']:03d}/episode_{t['episode']:03d}"
        want = np.asarray(t["positions"])
        np.testing.assert_allclose(recording.read_positions(out, f"{group}/robot"), want, rtol=1e-6)
        np.testing.assert_allclose(
            recording.read_positions(out, f"{group}/robot", "global_step"), want, rtol=1e-6
        )
        (strip,) = recording.read_strips(out, f"{group}/path")
        np.testing.assert_allclose(strip, want, rtol=1e-6)

    map_seeds = _map_seeds(scenario)
    root = f"eval/map_{scenario}" if scenario == FIXED_NAME else f"eval/map_{HELD_OUT + 1}"
    i = int(np.flatnonzero((table["map_seed"] == map_seeds[-1]) & (table["seed"] == 1))[0])
    (strip,) = recording.read_strips(out, f"{root}/seed_001")
    np.testing.assert_allclose(strip, paths[i], rtol=1e-6)

    chunks = recording.read_chunks(out)
    assert "/curves/return/mean" in chunks and "/curves/epsilon" in chunks
    rets = [r[0] for b in chunks["/curves/return/seeds/seed_001"] if "Scalars:scalars" in b.schema.names
            for r in b.column("Scalars:scalars").to_pylist()]  # fmt: skip
    assert rets == [1.0, 2.0, 3.0, 4.0, 5.0]
    map_root = "/train/map" if scenario == FIXED_NAME else "/train/seed_000/episode_004/map"
    assert _component(chunks, f"{map_root}/obstacles", "Points2D:radii") == [1.0, 2.0]
    # Only the timelines a reader needs: no log_tick / log_time beside them.
    timelines = {n for bs in chunks.values() for b in bs for n in b.schema.names if ":" not in n}
    assert timelines - {"rerun.controls.RowId"} == set(recording.TIMELINES)


@pytest.mark.parametrize("scenario", [FIXED_NAME, DRAWN_NAME])
def test_blueprint_opens_on_the_map_first_and_largest(tmp_path, scenario):
    out, _, _ = _write(tmp_path, scenario)
    lay = Layout(out)
    assert lay.kind(lay.root) == "horizontal"
    maps, side = lay.children(lay.root)
    shares = lay.root["ContainerBlueprint:col_shares"]
    assert shares[0] == max(shares) and shares[0] / sum(shares) >= 0.6  # first and largest
    assert lay.kind(maps) == "tabs"
    first = lay.active(maps)
    assert first == lay.children(maps)[0] and first["ViewBlueprint:class_identifier"] == "2D"
    want = f"/eval/map_{scenario}/**" if scenario == FIXED_NAME else f"/eval/map_{HELD_OUT}/**"
    assert lay.contents(first) == want
    for view in lay.views(maps):  # every map view draws in "/", above the y-up roots, on the world square
        assert view["ViewBlueprint:class_identifier"] == "2D" and view["ViewBlueprint:space_origin"] == "/"
        bounds = lay.bp[f"/{view['ref']}/VisualBounds2D"]["VisualBounds2D:range"]
        assert bounds["x_range"][0] <= 0 and bounds["y_range"][1] >= WORLD_SIZE
    train_views = [v for v in lay.views(maps) if lay.contents(v).startswith("/train/")]
    assert len(train_views) == (1 if scenario == FIXED_NAME else len(TRACES))

    by_origin = {v["ViewBlueprint:space_origin"]: v for v in lay.views(side)}
    assert by_origin["/about"]["ViewBlueprint:class_identifier"] == "TextDocument"
    ret, eps = by_origin["/curves/return"], by_origin["/curves/epsilon"]
    assert ret["ViewBlueprint:class_identifier"] == eps["ViewBlueprint:class_identifier"] == "TimeSeries"
    hidden = lay.overrides(ret)
    assert [
        v["EntityBehavior:visible"] for k, v in hidden.items() if k.startswith("curves/return/seeds")
    ] == [False]
    assert not any(k.startswith("curves/return/mean") for k in hidden)  # the mean stays visible
    assert lay.bp["/time_panel"]["TimePanelBlueprint:timeline"] == "episode"


@pytest.mark.parametrize("scenario", [FIXED_NAME, DRAWN_NAME])
def test_y_up_and_train_and_eval_told_apart(tmp_path, scenario):
    out, _, _ = _write(tmp_path, scenario, variant="ms_ddqn")
    chunks = recording.read_chunks(out)
    for root in ("/train", "/eval"):  # y' = WORLD_SIZE - y on both spatial roots
        assert _component(chunks, root, "Transform3D:scale") == [[1.0, -1.0, 1.0]]
        assert _component(chunks, root, "Transform3D:translation") == [[0.0, WORLD_SIZE, 0.0]]
    rgb = recording.variant_rgb("ms_ddqn")
    from matplotlib.colors import to_rgb

    assert rgb == [round(255 * c) for c in to_rgb(variants.color("ms_ddqn"))]
    eval_entities = [e for e in chunks if e.startswith("/eval/") and "/seed_" in e]
    train_paths = [e for e in chunks if e.startswith("/train/") and e.endswith("/path")]
    assert eval_entities and len(train_paths) == len(TRACES)
    assert {_component(chunks, e, "LineStrips2D:colors")[0] for e in eval_entities} == {_packed(rgb)}
    train_colours = {_component(chunks, e, "LineStrips2D:colors")[0] for e in train_paths}
    assert len(train_colours) == 1 and train_colours != {_packed(rgb)}
    assert _component(chunks, "/curves/return/mean", "SeriesLines:colors") == [_packed(rgb)]
    (text,) = _component(chunks, "/about", "TextDocument:text")
    assert variants.label("ms_ddqn") in text and "`eval/`" in text and "`train/`" in text


def test_misaligned_eval_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="eval_paths"):
        recording.write_recording(
            tmp_path / "r.rrd",
            scenario=FIXED_NAME,
            variant="ddqn",
            traces=[],
            episodes=pd.DataFrame(),
            eval_table=pd.DataFrame({"seed": [0]}),
            eval_paths=[],
            get_map=_fake_map,
        )


def _study_eval(n_seeds=100, n_maps=100, seed=0):
    """An evaluation of the study's size and path lengths: a greedy path has about 100 points on the fixed
    map (35 m at 0.4 m a step, 10% longer), about 65 on a random map (start and goal 13-21 m apart), and 2%
    run into the 1000-step limit (the study's greedy evaluation: 0-2%)."""
    rng = np.random.default_rng(seed)
    runs = {}
    for v in variants.study_variants():
        for s in STUDY:
            maps = SCENARIOS[s].eval_map_seeds(n_maps) or [recording.FIXED]
            table = pd.DataFrame([{"seed": i, "map_seed": m} for m in maps for i in range(n_seeds)])
            table = table.sample(frac=1.0, random_state=seed)  # rows in any order
            typical = (
                rng.integers(80, 121, len(table))
                if maps == [recording.FIXED]
                else rng.integers(40, 91, len(table))
            )
            lengths = np.where(rng.random(len(table)) < 0.02, 1001, typical)
            paths = [np.cumsum(rng.normal(0, 0.4, (n, 2)), axis=0) + 2 for n in lengths]
            runs[(s, v)] = SimpleNamespace(eval=table, eval_paths=paths)
    return runs


def test_greedy_paths_every_variant_on_its_maps(tmp_path):
    runs = _study_eval(n_seeds=3, n_maps=8)
    pairs = {k: (r.eval, r.eval_paths) for k, r in runs.items()}  # a plain mapping works as well
    out = greedy_recording.write_greedy_paths(tmp_path / "g.rrd", pairs, get_map=_fake_map)
    chunks = recording.read_chunks(out)
    held_out = SCENARIOS[DRAWN_NAME].eval_map_seeds(6)
    roots = {FIXED_NAME: [(FIXED_NAME, recording.FIXED)]}
    roots[DRAWN_NAME] = [(f"{DRAWN_NAME}/map_{m}", m) for m in held_out]
    assert f"/{DRAWN_NAME}/map_{HELD_OUT + 6}/map/start" not in chunks  # only the first 6 held-out maps
    for v in variants.study_variants():
        colour = _packed(recording.variant_rgb(v))
        for s, maps in roots.items():
            table, paths = pairs[(s, v)]
            for root, map_seed in maps:
                assert f"/{root}/map/obstacles" in chunks
                assert _component(chunks, f"/{root}/{v}", "LineStrips2D:colors") == [colour]
                on_map = table.reset_index(drop=True)[lambda t, m=map_seed: t["map_seed"] == m]
                rows = on_map.sort_values("seed").index
                strips = recording.read_strips(out, f"{root}/{v}")  # every seed, in seed order
                assert len(strips) == 3
                for strip, i in zip(strips, rows, strict=True):
                    np.testing.assert_allclose(strip, paths[i], rtol=1e-6)
        labels = _component(chunks, f"/{FIXED_NAME}/{v}", "LineStrips2D:labels")
        assert labels == [f"{variants.label(v)}, seed {i}" for i in range(3)]
        assert variants.label(v) in _component(chunks, "/about", "TextDocument:text")[0]
    for s in STUDY:
        assert _component(chunks, f"/{s}", "Transform3D:scale") == [[1.0, -1.0, 1.0]]

    lay = Layout(out)
    maps = lay.children(lay.root)[0]
    assert lay.kind(maps) == "tabs"
    first = lay.active(maps)
    assert first["ViewBlueprint:class_identifier"] == "2D" and lay.contents(first) == f"/{FIXED_NAME}/**"
    # The other one-map scenarios' maps next, then each drawing scenario's first 6 held-out maps.
    one_map = [s for s in STUDY if not SCENARIOS[s].draws_map_seeds and s != FIXED_NAME]
    drawn = [s for s in STUDY if SCENARIOS[s].draws_map_seeds]
    assert [lay.contents(v) for v in lay.views(maps)[1:]] == [f"/{s}/**" for s in one_map] + [
        f"/{s}/map_{m}/**" for s in drawn for m in SCENARIOS[s].eval_map_seeds(6)
    ]


def test_greedy_paths_at_study_size_stay_small(tmp_path):
    out = greedy_recording.write_greedy_paths(tmp_path / "g.rrd", _study_eval(), get_map=_fake_map)
    # Four scenarios, two of them moving (the robots of 10 seeds a variant at every step): the committed
    # recording is about two thirds of this stand-in's size, whose paths are longer random walks.
    assert out.stat().st_size <= 10e6
