"""Moving obstacles: the patrol motion, the continuous collision test in the circle's frame, the moving
scenarios' maps, the env on them (gymnasium, vector env, checkpoints, obs_stack) and the time-aware oracle."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import aqrr.world  # noqa: F401  (registers the env)
from aqrr.errors import ConfigError
from aqrr.world import dynamics as D
from aqrr.world import env as E
from aqrr.world import geometry as g
from aqrr.world import maps
from aqrr.world import motion as mo
from aqrr.world.maps import ROBOT_RADIUS, Map
from aqrr.world.scenarios import SCENARIOS, make_map
from aqrr.world.timed import time_aware_path

START, GOAL = (5.0, 12.5), (20.0, 12.5)


def moving_map(circles, motion, start=START, goal=GOAL, heading=0.0):
    circles, motion = np.array(circles, float).reshape(-1, 3), np.array(motion, float).reshape(-1, 5)
    return Map(circles, np.array(start, float), np.array(goal, float), heading, motion)


def env_on(m, **kwargs):
    env = E.PathPlanningEnv(**kwargs)
    env.reset(seed=0, options={"map": m})
    return env


FAR = ([20.0, 3.0, 1.0], [0.0, 0.0, 0.0, 0.0, 0.0])  # a still circle out of the way


# --- the continuous collision test -------------------------------------------------------------------------


def test_a_circle_that_crosses_the_robots_path_mid_step_collides():
    # Robot (5, 12.5) -> (5.4, 12.5); a circle of r 0.1 (reach 0.4) at (5.2, 12.95) moves down 0.3 m a step.
    # Relative to it the robot goes from (-0.2, -0.45) by (0.4, 0.3): closest at tau = 0.86, 0.24 m < 0.4.
    circle, patrol = [5.2, 12.95, 0.1], [0.0, -1.0, 5.0, 0.3, 0.0]
    assert math.hypot(0.2, 0.45) > 0.4  # clear at the step's start ...
    p0, p1 = np.array([START]), np.array([[5.4, 12.5]])
    assert not g.swept_collision(p0, p1, np.array([[circle]]), ROBOT_RADIUS)[0]  # ... and frozen there
    assert mo.moving_hit(5.0, 12.5, 0.4, 0.0, 5.2, 12.95, *patrol, 0.0, 0.4**2)
    env = env_on(moving_map([circle, FAR[0]], [patrol, FAR[1]]))
    _, r, term, _, info = env.step(2)
    assert info["collision"] and term and r == pytest.approx(-1.1)
    np.testing.assert_array_equal(env.position, START)  # the move is cancelled
    np.testing.assert_allclose(env.obstacles[0], [5.2, 12.65, 0.1])  # the circle moved on


def test_a_circle_that_passes_behind_the_robot_does_not_collide():
    # The circle crosses the robot's line at x = 4.5, behind it, at tau = 2/3. Relative to it the robot goes
    # from (0.5, -0.2) by (0.4, 0.3), moving away all step: closest at the start, 0.539 m > 0.4.
    circle, patrol = [4.5, 12.7, 0.1], [0.0, -1.0, 5.0, 0.3, 0.0]
    assert not mo.moving_hit(5.0, 12.5, 0.4, 0.0, 4.5, 12.7, *patrol, 0.0, 0.4**2)
    env = env_on(moving_map([circle, FAR[0]], [patrol, FAR[1]]))
    _, _, term, _, info = env.step(2)
    assert not info["collision"] and not term
    np.testing.assert_allclose(env.position, [5.4, 12.5])
    np.testing.assert_allclose(env.obstacles[0], [4.5, 12.4, 0.1])


def test_a_reversal_within_the_step_is_followed():
    # The circle reaches its segment's end mid-step and comes back: at tau = 0.5 it is 0.05 m further than
    # at either end of the step, which is what makes it touch.
    reach2 = 0.5**2
    # Circle 0.05 from its end, speed 0.1: it goes out 0.05 and back 0.05. Robot still (a zero move).
    hit = mo.moving_hit(10.0, 10.0, 0.0, 0.0, 10.0, 9.46, 0.0, 1.0, 2.0, 0.1, 1.95, 0.0, reach2)
    assert hit  # at tau = 0.5 the circle is at y 9.51, 0.49 m away
    assert not mo.moving_hit(10.0, 10.0, 0.0, 0.0, 10.0, 9.44, 0.0, 1.0, 2.0, 0.1, 1.95, 0.0, reach2)
    assert mo.patrol_offset(2.0, 0.1, 1.95, 1.0) == pytest.approx(0.0, abs=1e-12)  # back where it began


# --- the patrol ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("phase", [0.0, 3.0])
def test_a_patrolling_circles_position_after_n_steps(phase):
    # Patrol along +x, length 2, 0.3 m a step: the distance from the segment's start is a triangle wave of
    # period 4 m in s = phase + 0.3 n.
    c0 = (10.0, 20.0, 0.5)
    m = moving_map([c0], [[1.0, 0.0, 2.0, 0.3, phase]], start=(3.0, 3.0), goal=(3.0, 10.0))
    env = env_on(m, collision_terminates=False)
    start_offset = 2.0 - abs(2.0 - phase)  # where on the segment it begins
    for n in range(1, 31):
        env.step(0)  # the robot circles far away
        s = (phase + 0.3 * n) % 4.0
        expected = c0[0] + (2.0 - abs(2.0 - s)) - start_offset
        assert env.obstacles[0, 0] == pytest.approx(expected, abs=1e-12)
        assert env.obstacles[0, 1] == 20.0
        assert env.obstacles.tobytes() == m.obstacles_at(n).tobytes()  # the env and the Map agree


def test_rays_see_a_circle_where_it_is_now():
    # Straight ahead on the robot's line, a circle of r 1 moves away at 0.1 m a step while the robot comes at
    # 0.4: after n steps the gap is 15 + 0.1 n - 1 - (5 + 0.4 n) = 9 - 0.3 n.
    env = env_on(moving_map([[15.0, 12.5, 1.0]], [[1.0, 0.0, 5.0, 0.1, 0.0]], goal=(23.0, 20.0)))
    for n in range(1, 21):
        obs, *_ = env.step(2)
        assert obs[2] == pytest.approx(min(9.0 - 0.3 * n, 5.0) / 5.0, abs=1e-6)
    assert obs[2] == pytest.approx(0.6, abs=1e-6)  # a still circle would read (10 - 8 - 1) / 5 = 0.2


# --- the scenarios' maps ------------------------------------------------------------------------------------


def test_the_same_map_seed_gives_the_same_motion_and_different_seeds_differ():
    a, b = maps._moving_random_map.__wrapped__(7, maps.MOVING_RANDOM_MOTION), make_map("moving_random", 7)
    assert a.motion.tolist() == b.motion.tolist() and a.obstacles.tolist() == b.obstacles.tolist()
    seen = {make_map("moving_random", s).motion.tobytes() for s in range(20)}
    assert len(seen) == 20
    # Two envs on the same seeds move their circles alike step by step; another seed moves them otherwise.
    runs = []
    for seed in (3, 3, 4):
        env = E.PathPlanningVectorEnv(num_envs=2, scenario="moving_random", collision_terminates=False)
        env.reset(seed=seed)
        runs.append(np.array([env.step(np.zeros(2, int)) and env.obstacles for _ in range(40)]))
    assert runs[0].tobytes() == runs[1].tobytes()
    assert not np.array_equal(runs[0], runs[2])
    assert (np.abs(np.diff(runs[0], axis=0)) > 0).any()  # they do move


def _sweeps(m, t_max=200):
    """The circles at every step of a cycle long enough for any patrol (>= 2 length / speed steps)."""
    return np.array([m.obstacles_at(t) for t in range(t_max)])


@pytest.mark.parametrize("seed", list(range(30)) + [2**33 + 1])
def test_moving_random_maps_follow_the_rules(seed):
    m = make_map("moving_random", seed)
    n = len(m.obstacles)
    on = m.motion[:, 3] > 0
    assert 5 <= n <= 7 and on.sum() == max(1, round(0.5 * n + 1e-9))
    lo, hi = maps.MOVING_RANDOM_MOTION.speed
    assert ((m.motion[on, 3] >= lo) & (m.motion[on, 3] <= hi)).all()
    assert maps.motion_fits(m.obstacles, m.motion, m.start, m.goal)
    # Sampled over a cycle: no circle comes within POINT_CLEARANCE of the start or the goal, or within
    # MIN_GAP of another circle or a wall.
    for c in _sweeps(m, 2 * int(5.0 / 0.05) + 1):
        for p in (m.start, m.goal):
            assert (np.hypot(*(c[:, :2] - p).T) - c[:, 2] >= maps.POINT_CLEARANCE - 1e-9).all()
        d = np.hypot(*(c[:, None, :2] - c[None, :, :2]).transpose(2, 0, 1)) - c[:, 2] - c[:, None, 2]
        assert (d[~np.eye(n, dtype=bool)] >= maps.MIN_GAP - 1e-9).all()
        assert (c[:, :2] - c[:, 2:] >= maps.MIN_GAP - 1e-9).all()
        assert (c[:, :2] + c[:, 2:] <= 25 - maps.MIN_GAP + 1e-9).all()


def test_a_map_whose_start_or_goal_would_be_swept_is_redrawn():
    # By hand: a circle patrolling over the start does not fit; turned away, it does.
    circles = np.array([[10.0, 10.0, 1.0]])
    start, goal = np.array([10.0, 14.0]), np.array([20.0, 3.0])
    toward = np.array([[0.0, 1.0, 3.0, 0.1, 0.0]])  # comes within 13 - 1 - 10 ... = 0 m of the start
    away = np.array([[1.0, 0.0, 3.0, 0.1, 0.0]])
    assert not maps.motion_fits(circles, toward, start, goal)
    assert maps.motion_fits(circles, away, start, goal)
    # In the generator: a seed's first candidate is the random map of that seed; where its motion did not fit
    # (here with a motion switch that makes that common), the map is a later candidate of the stream.
    long = maps.Motion(share=1.0, length=(6.0, 8.0))
    redrawn = 0
    for seed in range(40):
        first, m = maps.random_map(seed), maps.moving_random_map(seed, long)
        assert maps.motion_fits(m.obstacles, m.motion, m.start, m.goal)
        if not np.array_equal(first.obstacles, m.obstacles):
            redrawn += 1
            # The first candidate's motion, as the generator drew it, sweeps too close: it was rejected.
            u = np.random.default_rng(seed).random(2000)
            n, after = maps._candidate(u, 0, np.empty(maps._OUT))
            draws, rows = u[after : after + maps.MOTION_DRAWS], np.empty((n, 5))
            args = (first.obstacles, first.start, first.goal, long.share, long.speed, long.length, rows)
            assert not maps._motion_candidate(draws, *args)
    assert redrawn > 10


def test_the_moving_fixed_map():
    m = make_map("moving_fixed")
    assert m is maps.MOVING_FIXED_MAP and m.obstacles.tolist() == maps.FIXED_MAP.obstacles.tolist()
    assert maps.motion_fits(m.obstacles, m.motion, m.start, m.goal)
    rules, on = SCENARIOS["moving_fixed"].motion, m.motion[:, 3] > 0
    assert on.sum() == round(rules.share * len(on))
    assert ((m.motion[on, 3] >= rules.speed[0]) & (m.motion[on, 3] <= rules.speed[1])).all()
    assert ((m.motion[on, 2] >= rules.length[0]) & (m.motion[on, 2] <= rules.length[1])).all()
    # Circle 2 patrols across the straight line: it blocks it at one end of its segment, not at the other.
    line = np.array(maps.FIXED_GOAL) - maps.FIXED_START

    def off_line(c):
        return abs(line[0] * (c[1] - 2.0) - line[1] * (c[0] - 2.0)) / np.hypot(*line) - c[2] - ROBOT_RADIUS

    assert off_line(m.obstacles_at(0)[2]) > 0 and off_line(m.obstacles_at(25)[2]) < 0


def test_scenario_entries_and_held_out_seeds():
    for name in ("moving_fixed", "moving_random"):
        sc = SCENARIOS[name]
        assert sc.moving and sc.in_study and not SCENARIOS[sc.still_twin].moving
    assert not SCENARIOS["random"].moving
    held = {name: SCENARIOS[name].eval_map_seeds(10**6) for name in ("random", "blocked", "moving_random")}
    ranges = sorted((s[0], s[-1]) for s in held.values())
    assert all(a[1] < b[0] for a, b in zip(ranges, ranges[1:], strict=False))  # disjoint
    assert held["moving_random"][0] == 2**33 and min(held["moving_random"]) >= 2**31  # not a training draw
    with pytest.raises(ConfigError, match="unknown motion"):
        maps.Motion(model="bounce")
    with pytest.raises(ConfigError, match="motion speed"):
        maps.Motion(speed=(0.0, 0.3))
    with pytest.raises(ConfigError, match="motion length"):
        maps.Motion(length=(0.1, 1.0))
    with pytest.raises(ValueError, match="patrol needs"):
        env_on(moving_map([[10.0, 10.0, 1.0]], [[1.0, 0.0, 0.1, 0.3, 0.0]]))


# --- the env ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scenario", ["moving_fixed", "moving_random"])
def test_gymnasium(scenario):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*alternative render modes.*")
        check_env(gym.make("aqrr/PathPlanning-v0", scenario=scenario, render_mode="rgb_array").unwrapped)
        check_env(E.PathPlanningEnv(scenario=scenario, obs_stack=3))
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3's checker reports by warnings: clean means none
        sb3.check_env(E.PathPlanningEnv(scenario=scenario), warn=True)
        sb3.check_env(E.PathPlanningEnv(scenario=scenario, obs_stack=3), warn=True)
    env = gym.make("aqrr/PathPlanning-v0", scenario=scenario)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (10,) and env.unwrapped.obstacles.shape[1] == 3
    venv = gym.make_vec("aqrr/PathPlanning-v0", num_envs=8, scenario=scenario)
    assert isinstance(venv, E.PathPlanningVectorEnv)
    assert venv.reset(seed=0)[0].shape == (8, 10)


def _vector_equals_singles(scenario, seeds, steps=300, **kwargs):
    venv = E.PathPlanningVectorEnv(num_envs=len(seeds), scenario=scenario, **kwargs)
    singles = [E.PathPlanningEnv(scenario=scenario, **kwargs) for _ in seeds]
    vobs, _ = venv.reset(seed=seeds)
    for i, (env, s) in enumerate(zip(singles, seeds, strict=True)):
        np.testing.assert_array_equal(env.reset(seed=s)[0], vobs[i])
    rng, done, resets = np.random.default_rng(0), np.zeros(len(seeds), bool), 0
    for _ in range(steps):
        actions = rng.integers(0, 5, len(seeds))
        vobs, vr, vterm, vtrunc, vinfo = venv.step(actions)
        for i, env in enumerate(singles):
            if done[i]:
                obs, resets = env.reset()[0], resets + 1
            else:
                obs, r, term, trunc, info = env.step(int(actions[i]))
                assert (r, term, trunc) == (vr[i], vterm[i], vtrunc[i])
                np.testing.assert_array_equal(info["clearance"], vinfo["clearance"][i])
            np.testing.assert_array_equal(obs, vobs[i])
            np.testing.assert_array_equal(env.obstacles, venv.obstacles[i, : venv.obstacle_counts[i]])
        done = vterm | vtrunc
    assert resets > 0


def test_the_vector_env_equals_single_envs_seeded_alike():
    _vector_equals_singles("moving_random", [7, 1000, 3])
    _vector_equals_singles("moving_fixed", [1, 2], collision_terminates=False, max_episode_steps=60)
    _vector_equals_singles("moving_random", [5, 6], obs_stack=3)


@pytest.mark.parametrize("obs_stack", [1, 4])
def test_env_state_as_data_continues_identically(obs_stack):
    env = E.PathPlanningVectorEnv(num_envs=6, scenario="moving_random", obs_stack=obs_stack)
    env.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(30):
        env.step(rng.integers(0, 5, 6))
    copy = E.PathPlanningVectorEnv(num_envs=6, scenario="moving_random", obs_stack=obs_stack)
    copy.load_state_dict(env.state_dict())
    for _ in range(80):
        actions = rng.integers(0, 5, 6)
        a, b = env.step(actions), copy.step(actions)
        assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
        assert env.obstacles.tobytes() == copy.obstacles.tobytes()
    # A still scenario's env takes a moving one's state (it grows the motion rows); its own has none.
    still = E.PathPlanningVectorEnv(num_envs=6, scenario="random", obs_stack=obs_stack)
    assert still.state_dict()["table"].shape[0] == D._ROWS
    still.load_state_dict(env.state_dict())
    assert still.step(np.zeros(6, int))[0].tobytes() == env.step(np.zeros(6, int))[0].tobytes()


def test_still_circles_step_alike_with_and_without_motion_rows():
    """The moving step on a map whose circles are still is the still step, bit for bit (so a still
    scenario is unchanged whichever kernel ran it)."""
    outs = []
    for moving in (False, True):
        env = E.PathPlanningVectorEnv(num_envs=5, scenario="random")
        if moving:
            env._core._add_motion_rows()
        env.reset(seed=11)
        rng = np.random.default_rng(2)
        outs.append([env.step(rng.integers(0, 5, 5))[:4] for _ in range(200)])
    for a, b in zip(*outs, strict=True):
        for x, y in zip(a, b, strict=True):
            assert x.tobytes() == y.tobytes()


def test_obs_stack():
    env = E.PathPlanningEnv(scenario="moving_random", obs_stack=3)
    plain = E.PathPlanningEnv(scenario="moving_random")
    assert env.observation_space.shape == (30,)
    obs, _ = env.reset(seed=4)
    first, _ = plain.reset(seed=4)
    np.testing.assert_array_equal(obs, np.tile(first, 3))  # an episode starts with copies of its first
    history = [first, first, first]
    for _ in range(5):
        obs, *_ = env.step(2)
        history = history[1:] + [plain.step(2)[0]]
        np.testing.assert_array_equal(obs, np.concatenate(history))  # oldest first
    with pytest.raises(ValueError, match="obs_stack"):
        E.PathPlanningEnv(obs_stack=0)


# --- the time-aware oracle ----------------------------------------------------------------------------------


def test_the_time_aware_path_waits_or_detours_for_a_crossing_circle():
    # A circle of r 1 starts 3 m below the straight line and crosses it at 0.25 m a step, at x = 7: it is on
    # the line at step 12, when a robot driving straight from (2, 12.5) would be at x = 6.8.
    circle, patrol = [7.0, 9.5, 1.0], [0.0, 1.0, 6.0, 0.25, 0.0]
    crossing = moving_map([circle], [patrol], start=(2.0, 12.5), goal=(12.0, 12.5))
    still = Map(crossing.obstacles, crossing.start, crossing.goal, 0.0)
    static_length, _ = g.shortest_path(still.start, still.goal, still.obstacles, ROBOT_RADIUS)
    assert static_length == pytest.approx(10.0)  # at step 0 the straight line is free
    straight_steps = math.ceil((10.0 - D.GOAL_RADIUS) / D.STEP_LENGTH)  # 24
    assert time_aware_path(still)[0] == straight_steps
    # Driving straight collides.
    env = env_on(crossing)
    assert any(env.step(2)[4]["collision"] for _ in range(straight_steps))
    steps, path = time_aware_path(crossing)
    assert steps > straight_steps and D.STEP_LENGTH * steps > static_length
    np.testing.assert_array_equal(path[0], crossing.start)
    assert np.hypot(*(path[-1] - crossing.goal)) <= D.GOAL_RADIUS and len(path) == steps + 1
    moves = np.diff(path, axis=0)
    assert np.allclose(np.hypot(*moves.T)[np.hypot(*moves.T) > 0], D.STEP_LENGTH)
    # Every move clears the circle as the env tests it.
    r, patrol = crossing.obstacles[0, 2], crossing.motion[0]
    for t, (p, v) in enumerate(zip(path[:-1], moves, strict=True)):
        c = crossing.obstacles_at(t)[0]
        assert not mo.moving_hit(*p, *v, c[0], c[1], *patrol, float(t), (r + ROBOT_RADIUS) ** 2)
