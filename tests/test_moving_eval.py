"""Moving obstacles in greedy evaluation and in recordings: the evaluation's time-aware columns (computed
once per map) and the recording's circles on the timeline, read back from what the code returns or logs."""

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch

from aqrr.evaluation import greedy, recording
from aqrr.world import timed
from aqrr.world.dynamics import ACTION_TURNS_DEG, GOAL_RADIUS, OBS_DIM, STEP_LENGTH
from aqrr.world.geometry import shortest_path
from aqrr.world.maps import ROBOT_RADIUS, Map, Motion
from aqrr.world.scenarios import SCENARIOS, Scenario, make_map

START, GOAL = np.array([5.0, 12.5]), np.array([20.1, 12.5])
# A circle on the straight line at step 0 that patrols upwards at 0.3 m a step: it has left the line long
# before the robot, going straight at 0.4 m a step, gets there (at step t the robot is at x = 5 + 0.4 t; the
# circle is 1.3 m of reach at (12, y >= 16.3) while the robot's x is within 1.3 of 12, steps 14 to 21).
AWAY = Map(
    np.array([[12.0, 12.5, 1.0], [20.0, 3.0, 1.0]]),
    START,
    GOAL,
    0.0,
    np.array([[0.0, 1.0, 5.0, 0.3, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]]),
)
STRAIGHT_STEPS = math.ceil((GOAL[0] - START[0] - GOAL_RADIUS) / STEP_LENGTH)  # 36.25 -> 37


def straight_weights(seeds=(0, 1), max_steps=200):
    """A one-layer network whose greedy action is always 'straight' for every seed."""
    E, A = len(seeds), len(ACTION_TURNS_DEG)
    b = torch.zeros(E, 1, A)
    b[..., ACTION_TURNS_DEG.index(0.0)] = 1.0
    cfg = {"max_episode_steps": max_steps, "collision_terminates": True}
    return {"params": [torch.zeros(E, OBS_DIM, A), b], "seeds": list(seeds), "config": cfg}


@pytest.fixture
def hand_scenario(monkeypatch):
    sc = Scenario("hand", "a hand-made moving map", lambda _s: AWAY, False, None, in_study=False,
                  motion=Motion(share=0.5, speed=(0.3, 0.3), length=(5.0, 5.0)))  # fmt: skip
    monkeypatch.setitem(SCENARIOS, "hand", sc)
    return "hand"


def test_time_aware_ratio_on_a_hand_made_map(hand_scenario):
    ev = greedy.evaluate(None, hand_scenario, weights=straight_weights())
    t = ev.table
    assert len(t) == 2 and t["success"].all() and (t["steps"] == STRAIGHT_STEPS).all()
    # The straight line is free in time, so the time-aware path is as long as it: 37 steps of 0.4 m.
    assert t["time_aware_path"].tolist() == [STEP_LENGTH * STRAIGHT_STEPS] * 2
    np.testing.assert_allclose(t["path_length"], STEP_LENGTH * STRAIGHT_STEPS)
    np.testing.assert_allclose(t["time_aware_ratio"], 1.0)
    # The static oracle detours round the circle where it was at step 0: no lower bound on a moving map.
    static = shortest_path(START, GOAL, AWAY.obstacles, ROBOT_RADIUS)[0]
    assert static > GOAL[0] - START[0] and (t["shortest_path"] == static).all()
    np.testing.assert_allclose(t["optimality_ratio"], STEP_LENGTH * STRAIGHT_STEPS / static)
    assert (t["optimality_ratio"] < 1.0).all()
    assert list(t.columns[-2:]) == ["time_aware_path", "time_aware_ratio"]


def test_time_aware_path_is_computed_once_per_map(monkeypatch):
    calls = []
    search = timed.time_aware_path
    monkeypatch.setattr(timed, "time_aware_path", lambda m, **kw: calls.append(m) or search(m, **kw))
    maps = SCENARIOS["moving_random"].eval_map_seeds(2)
    ev = greedy.evaluate(None, "moving_random", maps, weights=straight_weights(max_steps=30))
    assert len(calls) == 2 and len(ev.table) == 4  # 2 seeds x 2 maps, one search a map
    for m, group in ev.table.groupby("map_seed"):
        steps, _ = search(make_map("moving_random", int(m)), max_steps=30)
        want = STEP_LENGTH * steps if steps >= 0 else math.nan
        np.testing.assert_array_equal(group["time_aware_path"], want)
    failed = ~ev.table["success"]
    assert ev.table.loc[failed, "time_aware_ratio"].isna().all()


def test_still_scenarios_keep_their_columns():
    ev = greedy.evaluate(None, "fixed", weights=straight_weights(max_steps=5))
    assert list(ev.table.columns) == [
        "seed", "map_seed", "success", "collision", "truncated", "steps", "return", "path_length",
        "shortest_path", "optimality_ratio",
    ]  # fmt: skip


@pytest.mark.parametrize("scenario", ["moving_fixed", "fixed"])
def test_evaluate_cli_prints_the_time_aware_ratio_on_a_moving_scenario_only(tmp_path, capsys, scenario):
    from aqrr.commands.cli import main
    from aqrr.learning.training import train
    from aqrr.learning.variants import preset

    small = dict(learning_starts=16, batch_size=8, buffer_size=64, max_episode_steps=30, target_sync=5)
    train(preset("ddqn").replace(episodes=1, **small), [0], scenario=scenario, out=tmp_path / "run",
          progress=False)  # fmt: skip
    assert main(["evaluate", str(tmp_path / "run"), "--out", str(tmp_path / "t.parquet")]) == 0
    summary = json.loads(capsys.readouterr().out)
    table = pd.read_parquet(tmp_path / "t.parquet")
    if scenario == "fixed":
        assert "median_time_aware_ratio" not in summary and "time_aware_path" not in table
        return
    # 30 steps are too few for the time-aware path (77 steps) and for a success: NaN, null in the JSON.
    assert table["time_aware_path"].isna().all() and summary["median_time_aware_ratio"] is None


# --- recordings ---------------------------------------------------------------------------------------------


def _walk(seed, n, start):
    rng = np.random.default_rng(seed)
    return (np.cumsum(rng.normal(0, 0.3, (n, 2)), axis=0) + np.asarray(start)).tolist()


def _traces(scenario):
    maps = [-1, -1] if scenario == "moving_fixed" else [7, 8]
    out = []
    for (seed, episode, g0, n), m in zip([(0, 0, 0, 30), (0, 2, 90, 12)], maps, strict=True):
        the_map = make_map(scenario, None if m < 0 else m)
        start, goal = the_map.start.tolist(), the_map.goal.tolist()
        out.append({"seed": seed, "episode": episode, "global_step_start": g0, "map_seed": m, "start": start,
                    "obstacles": the_map.obstacles_at(1).tolist(), "goal": goal,
                    "positions": _walk(episode, n, start)})  # fmt: skip
    return out


def _write(tmp_path, scenario, lengths=(10, 25)):
    maps = [recording.FIXED] if scenario == "moving_fixed" else SCENARIOS[scenario].eval_map_seeds(2)
    table = pd.DataFrame([{"seed": s, "map_seed": m} for m in maps for s in (1, 0)])  # seeds not in order
    paths = [np.array(_walk(i, lengths[i % 2], (3, 3))) for i in range(len(table))]
    traces = _traces(scenario)
    episodes = pd.DataFrame([{"seed": 0, "episode": e, "return": 1.0, "epsilon": 0.5} for e in range(3)])
    out = recording.write_recording(tmp_path / "m.rrd", scenario=scenario, variant="aqrr", traces=traces,
                                    episodes=episodes, eval_table=table, eval_paths=paths)  # fmt: skip
    return out, table, paths, traces


def _circles(m, steps):
    return np.stack([m.obstacles_at(k)[:, :2] for k in range(steps)])


@pytest.mark.parametrize("scenario", ["moving_fixed", "moving_random"])
def test_eval_maps_circles_move_in_step_with_the_greedy_robots(tmp_path, scenario):
    out, table, paths, _ = _write(tmp_path, scenario)
    chunks = recording.read_chunks(out)
    for map_seed in dict.fromkeys(table["map_seed"]):
        root = recording._eval_root(scenario, map_seed)
        m = make_map(scenario, None if map_seed == recording.FIXED else map_seed)
        n, moving = len(m.obstacles), int((m.motion[:, 3] > 0).sum())
        # The circles at step k are Map.obstacles_at(k), for every step of the longest path on the map.
        got = recording.read_positions(out, f"{root}/map/obstacles").reshape(-1, n, 2)
        np.testing.assert_allclose(got, _circles(m, 25), rtol=1e-6)
        assert not np.allclose(got[0], got[-1])  # they do move
        radii = [r for b in chunks[f"/{root}/map/obstacles"] if "Points2D:radii" in b.schema.names
                 for r in b.column("Points2D:radii").to_pylist()]  # fmt: skip
        np.testing.assert_allclose(radii, [m.obstacles[:, 2]], rtol=1e-6)  # static, once
        assert len(recording.read_strips(out, f"{root}/map/patrols")) == moving > 0
        # Every seed's robot at step k, in seed order; the one whose path ended stays at its end.
        rows = table.index[table["map_seed"] == map_seed]
        by_seed = {int(table["seed"][i]): paths[i] for i in rows}
        robots = recording.read_positions(out, f"{root}/robots").reshape(-1, 2, 2)
        k = np.arange(25)
        for s in (0, 1):
            p = by_seed[s]
            np.testing.assert_allclose(robots[:, s], p[np.minimum(k, len(p) - 1)], rtol=1e-6)
            (strip,) = recording.read_strips(out, f"{root}/seed_{s:03d}")  # the whole path, as before
            np.testing.assert_allclose(strip, p, rtol=1e-6)


@pytest.mark.parametrize("scenario", ["moving_fixed", "moving_random"])
def test_traced_episodes_circles_on_the_timeline(tmp_path, scenario):
    out, _, _, traces = _write(tmp_path, scenario)
    if scenario == "moving_fixed":  # one shared map, on the step timeline, for the longest traced episode
        m = make_map(scenario)
        got = recording.read_positions(out, "train/map/obstacles").reshape(-1, len(m.obstacles), 2)
        np.testing.assert_allclose(got, _circles(m, 30), rtol=1e-6)
        return
    for t in traces:  # each episode's own map, at its steps on all three timelines, as its robot
        m = make_map(scenario, t["map_seed"])
        entity = f"train/seed_{t['seed']:03d}/episode_{t['episode']:03d}/map/obstacles"
        want = _circles(m, len(t["positions"]))
        for timeline in recording.TIMELINES:
            got = recording.read_positions(out, entity, timeline).reshape(want.shape)
            np.testing.assert_allclose(got, want, rtol=1e-6)
        chunks = recording.read_chunks(out)
        (steps,) = [
            b.column("global_step").to_pylist()
            for b in chunks["/" + entity]
            if "global_step" in b.schema.names
        ]
        assert steps == list(t["global_step_start"] + np.arange(len(t["positions"])))


def test_moving_blueprint_is_the_still_one_on_the_step_timeline(tmp_path):
    from tests.test_recording import Layout

    out, _, _, _ = _write(tmp_path, "moving_random")
    lay = Layout(out)
    maps, _ = lay.children(lay.root)
    assert lay.kind(lay.root) == "horizontal" and lay.kind(maps) == "tabs"
    held_out = SCENARIOS["moving_random"].eval_map_seeds(2)
    views = [lay.contents(v) for v in lay.views(maps)]
    assert views[:2] == [f"/eval/map_{m}/**" for m in held_out] and len(views) == 4  # + 2 traced episodes
    assert lay.bp["/time_panel"]["TimePanelBlueprint:timeline"] == "step"
    (text,) = recording.read_chunks(out)["/about"][0].column("TextDocument:text").to_pylist()[0]
    assert "Moving circles" in text and "`step`" in text


def test_a_still_recording_has_no_moving_entities(tmp_path):
    m = make_map("fixed")
    table = pd.DataFrame([{"seed": 0, "map_seed": recording.FIXED}])
    out = recording.write_recording(tmp_path / "s.rrd", scenario="fixed", variant="aqrr", traces=[],
                                    episodes=pd.DataFrame(), eval_table=table,
                                    eval_paths=[np.array([m.start, m.start + 0.4])])  # fmt: skip
    chunks = recording.read_chunks(out)
    assert "/eval/map_fixed/robots" not in chunks and "/eval/map_fixed/map/patrols" not in chunks
    assert all("step" not in b.schema.names for b in chunks["/eval/map_fixed/map/obstacles"])  # static
    assert recording.read_blueprint(out)["/time_panel"]["TimePanelBlueprint:timeline"] == "episode"


def test_report_recording_moves_the_circles_of_a_moving_scenario(tmp_path):
    from aqrr.study.reproduction import greedy_recording

    maps = SCENARIOS["moving_random"].eval_map_seeds(2)
    table = pd.DataFrame([{"seed": s, "map_seed": m} for m in maps for s in (1, 0)])
    runs = {}
    for v, n in (("ddqn", 12), ("aqrr", 20)):
        paths = [np.array(_walk(i, n - i % 2, (3, 3))) for i in range(len(table))]
        runs[("moving_random", v)] = (table, paths)
    runs[("fixed", "aqrr")] = (
        pd.DataFrame([{"seed": 0, "map_seed": -1}]),
        [np.array([[2.0, 2.0], [2.4, 2]])],
    )
    out = greedy_recording.write_greedy_paths(tmp_path / "g.rrd", runs)
    chunks = recording.read_chunks(out)
    for m in maps:
        the_map, root = make_map("moving_random", m), f"moving_random/map_{m}"
        got = recording.read_positions(out, f"{root}/map/obstacles").reshape(-1, len(the_map.obstacles), 2)
        np.testing.assert_allclose(got, _circles(the_map, 20), rtol=1e-6)  # as long as the longest path
        for v in ("ddqn", "aqrr"):
            table_v, paths = runs[("moving_random", v)]
            by_seed = {int(table_v["seed"][i]): paths[i] for i in table_v.index[table_v["map_seed"] == m]}
            robots = recording.read_positions(out, f"{root}/{v}/robots").reshape(-1, 2, 2)
            for s in (0, 1):
                p = by_seed[s]
                np.testing.assert_allclose(robots[:, s], p[np.minimum(np.arange(len(robots)), len(p) - 1)])
    assert all("step" not in b.schema.names for b in chunks["/fixed/map/obstacles"])  # still: static
    assert "/fixed/aqrr/robots" not in chunks
    assert recording.read_blueprint(out)["/time_panel"]["TimePanelBlueprint:timeline"] == "step"
