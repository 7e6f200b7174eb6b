"""Moving obstacles in greedy evaluation and in recordings: the evaluation's time-aware columns (computed
once per map) and the recording's circles on the timeline, read back from what the code returns or logs."""

import math

import numpy as np
import pytest
import torch

from aqrr.evaluation import greedy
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
