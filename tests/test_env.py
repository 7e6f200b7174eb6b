"""The gymnasium env and the native vector env."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import aqrr.world  # importing aqrr registers the env
from aqrr.world import env as E
from aqrr.world import geometry as g
from aqrr.world.maps import MAX_OBSTACLES, ROBOT_RADIUS, Map
from aqrr.world.scenarios import make_map

DIAG = 25.0 * math.sqrt(2.0)
INFO_KEYS = {
    "reward_progress", "reward_turn", "reward_near", "reward_terminal",
    "success", "collision", "near_obstacle", "position", "clearance",
}  # fmt: skip


def make_test_map(obstacles, start, goal, heading=0.0):
    obstacles = np.array(obstacles, dtype=float).reshape(-1, 3)
    return Map(obstacles, np.array(start, dtype=float), np.array(goal, dtype=float), heading)


# A far-away circle keeps every hand-built map non-empty without touching the robot.
FAR = [20.0, 3.0, 1.0]


def one_step(obstacles, action, start=(5.0, 12.5), goal=(20.0, 12.5), heading=0.0, **kwargs):
    env = E.PathPlanningEnv(**kwargs)
    env.reset(seed=0, options={"map": make_test_map(obstacles, start, goal, heading)})
    return env, env.step(action)


# --- gymnasium plumbing ------------------------------------------------------------------------------------


@pytest.mark.parametrize("scenario", ["fixed", "random"])
def test_check_env(scenario):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*alternative render modes.*")
        check_env(gym.make("aqrr/PathPlanning-v0", scenario=scenario, render_mode="rgb_array").unwrapped)
        check_env(E.PathPlanningEnv(scenario=scenario))


def test_make_and_make_vec():
    env = gym.make("aqrr/PathPlanning-v0", scenario="fixed")
    assert env.spec.max_episode_steps == 1000
    obs, info = env.reset(seed=0)
    assert obs.shape == (10,) and obs.dtype == np.float32
    venv = gym.make_vec("aqrr/PathPlanning-v0", num_envs=100, scenario="random")
    assert isinstance(venv, E.PathPlanningVectorEnv)
    assert venv.num_envs == 100 and venv._core.max_episode_steps == 1000
    obs, info = venv.reset(seed=0)
    assert obs.shape == (100, 10) and obs.dtype == np.float32
    assert venv.observation_space.shape == (100, 10) and venv.single_action_space.n == 5
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP


def test_register_is_idempotent():
    aqrr.world.register_envs()
    aqrr.world.register_envs()
    assert gym.spec(aqrr.world.ENV_ID).vector_entry_point == "aqrr.world.env:PathPlanningVectorEnv"


def test_bad_arguments():
    with pytest.raises(ValueError, match="choose one of: fixed, random"):
        E.PathPlanningEnv(scenario="maze")
    with pytest.raises(ValueError, match="choose one of: fixed, random"):
        E.PathPlanningVectorEnv(num_envs=2, scenario="maze")
    env = E.PathPlanningVectorEnv(num_envs=2)
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(np.array([0, 5]))
    with pytest.raises(ValueError):
        env.step(np.array([-1, 0]))


def test_unwrapped_attributes_and_render():
    env = gym.make("aqrr/PathPlanning-v0", scenario="fixed", render_mode="rgb_array")
    env.reset(seed=0)
    u = env.unwrapped
    assert u.obstacles.shape == (5, 3) and u.robot_radius == ROBOT_RADIUS
    np.testing.assert_array_equal(u.start, [2.0, 2.0])
    np.testing.assert_array_equal(u.goal, [23.0, 23.0])
    np.testing.assert_array_equal(u.position, u.start)
    assert u.heading == pytest.approx(math.pi / 4) and u.map_seed == -1
    env.step(2)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 0


def test_vector_attributes():
    env = E.PathPlanningVectorEnv(num_envs=4, scenario="random")
    env.reset(seed=3)
    assert env.positions.shape == (4, 2) and env.headings.shape == (4,)
    assert env.starts.shape == (4, 2) and env.goals.shape == (4, 2)
    assert env.obstacles.shape == (4, MAX_OBSTACLES, 3)
    for i in range(4):
        m = make_map("random", env.map_seeds[i])
        k = env.obstacle_counts[i]
        np.testing.assert_array_equal(env.obstacles[i, :k], m.obstacles)
        assert (env.obstacles[i, k:, 2] == 0).all()
        np.testing.assert_array_equal(env.starts[i], m.start)
    fixed = E.PathPlanningVectorEnv(num_envs=2)
    fixed.reset(seed=0)
    assert (fixed.map_seeds == -1).all()


# --- rewards on hand-built situations ----------------------------------------------------------------------

PROGRESS_STRAIGHT = 10 * 0.4 / DIAG  # straight at the goal: the distance falls by the full step


def test_reward_straight_move_toward_goal():
    env, (obs, r, term, trunc, info) = one_step([FAR], 2)
    assert r == pytest.approx(PROGRESS_STRAIGHT, abs=1e-12)
    assert info["reward_turn"] == 0 and info["reward_near"] == 0 and info["reward_terminal"] == 0
    assert not term and not trunc
    np.testing.assert_allclose(env.position, [5.4, 12.5])


def test_reward_turn():
    env, (obs, r, term, trunc, info) = one_step([FAR], 0)  # left 30 degrees, then 0.4 m
    x, y = 5 + 0.4 * math.cos(math.radians(30)), 12.5 + 0.4 * math.sin(math.radians(30))
    d_now = math.hypot(20 - x, 12.5 - y)
    assert r == pytest.approx(10 * (15 - d_now) / DIAG - 0.01, abs=1e-12)
    assert info["reward_turn"] == -0.01
    assert env.heading == pytest.approx(math.radians(30))
    np.testing.assert_allclose(env.position, [x, y])
    # Right turns are clockwise.
    env, _ = one_step([FAR], 4)
    assert env.heading == pytest.approx(-math.radians(30))


def test_reward_near_obstacle():
    # After the move the robot centre (5.4, 12.5) is 1.5 m from a circle of radius 0.5: clearance 0.7 m.
    env, (obs, r, term, trunc, info) = one_step([[5.4, 14.0, 0.5]], 2)
    assert info["clearance"] == pytest.approx(0.7)
    assert info["near_obstacle"]
    assert r == pytest.approx(PROGRESS_STRAIGHT - 0.1, abs=1e-12)
    assert not term


def test_reward_collision():
    # The move would end 0.4 m from a circle of radius 0.3: overlap. The robot stays at (5, 12.5), where the
    # clearance is 0.8 - 0.3 - 0.3 = 0.2 m, so the near penalty applies too: -1 - 0.1.
    env, (obs, r, term, trunc, info) = one_step([[5.8, 12.5, 0.3]], 2)
    assert info["collision"] and term and not info["success"]
    assert r == pytest.approx(-1.1, abs=1e-12)
    assert info["reward_progress"] == 0 and info["reward_terminal"] == -1.0
    np.testing.assert_allclose(env.position, [5.0, 12.5])
    # Leaving the square: -1, no near penalty (walls are not obstacles).
    env, (obs, r, term, trunc, info) = one_step([FAR], 2, start=(24.5, 12.5), goal=(20.0, 12.5))
    assert info["collision"] and term and r == pytest.approx(-1.0, abs=1e-12)


def test_collision_without_termination_keeps_the_robot_in_place():
    env, (obs, r, term, trunc, info) = one_step([[5.8, 12.5, 0.3]], 2, collision_terminates=False)
    assert info["collision"] and not term and r == pytest.approx(-1.1)
    np.testing.assert_allclose(env.position, [5.0, 12.5])
    # The turn still happened; turning away and moving works.
    obs, r, term, trunc, info = env.step(0)
    obs, r, term, trunc, info = env.step(0)
    assert not info["collision"]
    assert env.heading == pytest.approx(math.radians(60))


def test_no_tunnelling_in_the_env():
    # A thin circle grazes the middle of the move while both end points are clear.
    env, (obs, r, term, trunc, info) = one_step([[5.2, 12.8, 0.05]], 2)
    assert info["collision"] and term
    np.testing.assert_allclose(env.position, [5.0, 12.5])


def test_reward_reaching_the_goal():
    env, (obs, r, term, trunc, info) = one_step([FAR], 2, goal=(5.9, 12.5))
    assert info["success"] and term and not trunc
    assert r == pytest.approx(PROGRESS_STRAIGHT + 10.0, abs=1e-12)
    assert info["reward_terminal"] == 10.0


# --- observation -------------------------------------------------------------------------------------------


def test_observation_layout():
    assert E.OBS_FIELDS[:5] == ("ray_m60", "ray_m30", "ray_0", "ray_p30", "ray_p60")
    assert len(E.OBS_FIELDS) == 10
    assert E.ACTION_TURNS_DEG == (30.0, 15.0, 0.0, -15.0, -30.0)
    env = E.PathPlanningEnv()
    obs, _ = env.reset(options={"map": make_test_map([[10.0, 12.5, 1.0]], (22.0, 12.5), (5.0, 12.5), 0.0)})
    f = dict(zip(E.OBS_FIELDS, obs.tolist(), strict=True))
    assert f["ray_0"] == pytest.approx(3.0 / 5.0)  # wall straight ahead at 3 m
    assert f["ray_p60"] == 1.0 and f["ray_m60"] == 1.0  # nothing within 5 m
    assert f["goal_distance"] == pytest.approx(17.0 / DIAG)
    assert f["bearing_cos"] == pytest.approx(-1.0) and f["bearing_sin"] == pytest.approx(0.0, abs=1e-7)
    assert f["x"] == pytest.approx(22.0 / 25) and f["y"] == pytest.approx(0.5)
    # Facing a circle whose edge is 2 m ahead.
    obs, _ = env.reset(options={"map": make_test_map([[10.0, 12.5, 1.0]], (13.0, 12.5), (5.0, 5.0), math.pi)})
    assert obs[2] == pytest.approx(2.0 / 5.0)
    # Goal on the left (counter-clockwise): positive sine.
    obs, _ = env.reset(options={"map": make_test_map([FAR], (5.0, 5.0), (5.0, 15.0), 0.0)})
    assert obs[6] == pytest.approx(0.0, abs=1e-7) and obs[7] == pytest.approx(1.0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scenario=st.sampled_from(["fixed", "random"]))
def test_rollout_properties(seed, scenario):
    """Over random rollouts: observations stay in the space, rewards equal the sum of their components,
    and no move between two steps passes through an obstacle."""
    rng = np.random.default_rng(seed)
    env = E.PathPlanningVectorEnv(num_envs=8, scenario=scenario, collision_terminates=bool(seed % 2))
    obs, _ = env.reset(seed=int(seed))
    space = env.single_observation_space
    for _ in range(60):
        prev, obstacles = env.positions, env.obstacles
        obs, r, term, trunc, info = env.step(rng.integers(0, 5, 8))
        assert obs.dtype == np.float32 and all(space.contains(o) for o in obs)
        parts = info["reward_progress"] + info["reward_turn"] + info["reward_near"] + info["reward_terminal"]
        np.testing.assert_allclose(parts, r, rtol=0, atol=1e-12)
        moved = ~info["autoreset"]
        # Sample the move densely: the disc never overlaps a circle nor leaves the square.
        for s in np.linspace(0, 1, 11):
            p = prev + s * (info["position"] - prev)
            assert (g.clearance(p[moved], obstacles[moved], ROBOT_RADIUS) >= -1e-9).all()
            assert ((p[moved] >= ROBOT_RADIUS - 1e-9) & (p[moved] <= 25 - ROBOT_RADIUS + 1e-9)).all()
        np.testing.assert_allclose(obs[:, 8:], info["position"] / 25, rtol=1e-6)


# --- vector env against the single env ---------------------------------------------------------------------


def _compare_vector_with_singles(scenario, seeds, steps=400, **kwargs):
    n = len(seeds)
    venv = E.PathPlanningVectorEnv(num_envs=n, scenario=scenario, **kwargs)
    singles = [E.PathPlanningEnv(scenario=scenario, **kwargs) for _ in seeds]
    vobs, vinfo = venv.reset(seed=seeds if n > 1 else seeds[0])
    for i, (env, s) in enumerate(zip(singles, seeds, strict=True)):
        obs, info = env.reset(seed=s)
        np.testing.assert_array_equal(obs, vobs[i])
        assert info["map_seed"] == vinfo["map_seed"][i]
    rng = np.random.default_rng(0)
    done = np.zeros(n, dtype=bool)
    resets = 0
    for _ in range(steps):
        actions = rng.integers(0, 5, n)
        vobs, vr, vterm, vtrunc, vinfo = venv.step(actions)
        for i, env in enumerate(singles):
            if done[i]:
                assert vinfo["autoreset"][i] and vr[i] == 0 and not vterm[i] and not vtrunc[i]
                obs, _ = env.reset()
                np.testing.assert_array_equal(obs, vobs[i])
                resets += 1
                continue
            obs, r, term, trunc, info = env.step(int(actions[i]))
            np.testing.assert_array_equal(obs, vobs[i])
            assert r == vr[i] and term == vterm[i] and trunc == vtrunc[i]
            assert set(info) == INFO_KEYS
            for k in INFO_KEYS:
                np.testing.assert_array_equal(info[k], vinfo[k][i])
            assert env.map_seed == venv.map_seeds[i]
        done = vterm | vtrunc
    assert resets > 0


@pytest.mark.parametrize("scenario", ["fixed", "random"])
def test_vector_with_one_env_matches_the_single_env(scenario):
    _compare_vector_with_singles(scenario, [42])


def test_vector_sub_envs_match_single_envs_seeded_alike():
    _compare_vector_with_singles("random", [7, 1000, 3])
    _compare_vector_with_singles("fixed", [1, 2], steps=200, collision_terminates=False, max_episode_steps=50)


def test_vector_int_seed_means_seed_plus_index():
    a = E.PathPlanningVectorEnv(num_envs=3, scenario="random")
    b = E.PathPlanningVectorEnv(num_envs=3, scenario="random")
    oa, ia = a.reset(seed=10)
    ob, ib = b.reset(seed=[10, 11, 12])
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ia["map_seed"], ib["map_seed"])
    assert len(set(ia["map_seed"].tolist())) == 3
    # Unseeded resets continue each stream: different maps, same across the two envs.
    first = ia["map_seed"].copy()
    oa, ia = a.reset()
    ob, ib = b.reset()
    np.testing.assert_array_equal(ia["map_seed"], ib["map_seed"])
    assert not np.isin(ia["map_seed"], first).any()


def test_forced_map_seeds():
    held_out = np.array([2**31, 2**31 + 1])
    venv = E.PathPlanningVectorEnv(num_envs=2, scenario="random")
    obs, info = venv.reset(seed=0, options={"map_seeds": held_out})
    np.testing.assert_array_equal(venv.map_seeds, held_out)
    np.testing.assert_array_equal(info["map_seed"], held_out)
    np.testing.assert_array_equal(venv.starts[1], make_map("random", 2**31 + 1).start)
    env = E.PathPlanningEnv(scenario="random")
    obs1, _ = env.reset(seed=5, options={"map_seed": 2**31 + 1})
    assert env.map_seed == 2**31 + 1
    np.testing.assert_array_equal(obs1, obs[1])
    # Training draws stay below 2**31.
    env.reset(seed=1)
    assert 0 <= env.map_seed < 2**31


def test_next_step_autoreset_ignores_the_action():
    envs = [E.PathPlanningVectorEnv(num_envs=1, scenario="random") for _ in range(2)]
    outs = []
    for env, action in zip(envs, (0, 4), strict=True):
        env.reset(seed=3)
        while True:
            *_, term, trunc, info = env.step(np.array([2]))
            if term[0] or trunc[0]:
                break
        outs.append(env.step(np.array([action])))
    (o1, r1, t1, u1, i1), (o2, r2, t2, u2, i2) = outs
    np.testing.assert_array_equal(o1, o2)
    assert i1["autoreset"][0] and r1[0] == 0 and not t1[0] and not u1[0]
    assert i1["reward_turn"][0] == 0 and not i1["collision"][0]
    np.testing.assert_array_equal(i1["position"][0], envs[0].starts[0])
    # The autoreset draws the next map from the sub-env's own stream, as a single env's reset() does.
    single = E.PathPlanningEnv(scenario="random")
    single.reset(seed=3)
    obs, _ = single.reset()
    np.testing.assert_array_equal(obs, o1[0])


def test_a_sub_env_that_skips_its_autoreset_draws_no_map_and_changes_no_other():
    """Evaluation skips the autoreset of sub-envs that ended: they keep their map, and the others step as if
    nothing had been skipped."""
    actions = np.random.default_rng(0).integers(0, 5, (300, 3))
    runs = []
    for skip in (False, True):
        env = E.PathPlanningVectorEnv(num_envs=3, scenario="random", max_episode_steps=40)
        env.reset(seed=5)
        first, end, obs_log = env.map_seeds, np.full(3, -1), []
        for t, a in enumerate(actions):
            obs, _, term, trunc, _ = env.step(a)
            obs_log.append(obs)
            end[(end < 0) & (term | trunc)] = t
            if skip:
                env.skip_autoreset(end >= 0)
        runs.append((np.array(obs_log), first, env.map_seeds, end))
    (o_plain, first, maps_plain, end), (o_skip, first_skip, maps_skip, end_skip) = runs
    assert (end >= 0).all() and np.array_equal(end, end_skip) and np.array_equal(first, first_skip)
    assert np.array_equal(maps_skip, first)  # no new map was drawn
    assert not np.array_equal(maps_plain, first)  # without the skip, each ended sub-env drew one
    for i in range(3):  # a sub-env's first episode is the same whether it, or any other, skipped
        np.testing.assert_array_equal(o_plain[: end[i] + 1, i], o_skip[: end[i] + 1, i])


def test_truncation_agrees_between_timelimit_and_vector_env():
    # Circling on the spot never ends an episode, so only the step limit does.
    single = gym.make("aqrr/PathPlanning-v0", scenario="fixed", collision_terminates=False)
    venv = gym.make_vec("aqrr/PathPlanning-v0", num_envs=1, scenario="fixed", collision_terminates=False)
    single.reset(seed=0)
    venv.reset(seed=0)
    for t in range(1, 1001):
        _, _, term, trunc, _ = single.step(0)
        _, _, vterm, vtrunc, _ = venv.step(np.array([0]))
        assert not term and not vterm[0]
        assert trunc == vtrunc[0] == (t == 1000)
    short = E.PathPlanningVectorEnv(num_envs=2, max_episode_steps=5, collision_terminates=False)
    short.reset(seed=0)
    flags = [short.step(np.array([0, 0]))[3].tolist() for _ in range(6)]
    assert flags == [[False, False]] * 4 + [[True, True], [False, False]]


def _same_outputs(a, b):
    """Bit for bit (and dtype, shape) equality of nested step/reset outputs."""
    if isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _same_outputs(a[k], b[k])
    elif isinstance(a, tuple):
        for x, y in zip(a, b, strict=True):
            _same_outputs(x, y)
    else:
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("scenario", ["fixed", "random"])
def test_env_state_as_data_continues_identically(scenario, tmp_path):
    """Checkpoints hold the vector env's state as arrays (saved and loaded as data, weights_only): a fresh env
    given the state mid-run steps (and autoresets, drawing new maps) exactly like the original, and its
    state stays independent of it."""
    from aqrr.learning.rundir import RunDir

    env = E.PathPlanningVectorEnv(num_envs=6, scenario=scenario)
    env.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(30):
        env.step(rng.integers(0, 5, 6))
    RunDir(tmp_path).write_checkpoint({"env": env.state_dict()})
    copy = E.PathPlanningVectorEnv(num_envs=6, scenario=scenario)
    copy.load_state_dict(RunDir(tmp_path).read_checkpoint()["env"])
    for _ in range(80):
        actions = rng.integers(0, 5, 6)
        _same_outputs(env.step(actions), copy.step(actions))
        _same_outputs(env.obstacles, copy.obstacles)
        _same_outputs(env.map_seeds, copy.map_seeds)
    copy.step(np.zeros(6, dtype=int))
    assert not np.array_equal(env.headings, copy.headings)


def test_step_output_types():
    env = E.PathPlanningVectorEnv(num_envs=5, scenario="random")
    env.reset(seed=0)
    obs, r, term, trunc, info = env.step(np.full(5, 2))
    assert obs.shape == (5, 10) and obs.dtype == np.float32
    assert r.shape == (5,) and r.dtype == np.float64
    assert term.dtype == bool and trunc.dtype == bool
    assert set(info) == INFO_KEYS | {"autoreset"}
    assert info["position"].shape == (5, 2)
    for k in INFO_KEYS - {"position"}:
        assert isinstance(info[k], np.ndarray) and info[k].shape == (5,)


def test_plotting_helpers_draw_onto_a_given_axis():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from aqrr.world import render as plotting

    fig = Figure()
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    m = make_map("random", 3)
    plotting.draw_map(ax1, m)
    _, path = g.shortest_path(m.start, m.goal, m.obstacles, ROBOT_RADIUS)
    plotting.draw_paths(ax1, [path, path[::-1]], labels=["oracle", "reversed"], colors=["k", "r"])
    assert len(ax1.lines) == 2 and ax1.get_legend() is not None
    assert len(ax1.patches) >= len(m.obstacles) + 2
    padded = np.vstack([m.obstacles, [[-1000.0, -1000.0, 0.0]]])
    plotting.draw_map(ax2, padded, start=m.start, goal=m.goal)  # padding rows are skipped
    assert ax2.get_xlim() == (0.0, 25.0)
    fig.canvas.draw()
