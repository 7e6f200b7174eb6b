"""A recording read back with rerun.chunk.RrdReader holds exactly the trajectories that produced it."""

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from aqrr.study import recording


def _fake_map(scenario, map_seed):
    rng = np.random.default_rng(map_seed)
    return SimpleNamespace(
        obstacles=rng.uniform(1, 20, (5, 3)),
        start=np.array([1.0, 1.0]),
        goal=np.array([24.0, 24.0]),
        heading=0.0,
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


@pytest.mark.parametrize("scenario", ["fixed", "random"])
def test_positions_read_back_equal_trajectory(tmp_path, scenario):
    # Two episodes of one seed both start at step 0: they must not collapse onto each other.
    traces = [_trace(0, 0, 0, 37), _trace(0, 4, 400, 12), _trace(1, 0, 0, 20)]
    episodes = pd.DataFrame(
        [
            {"seed": s, "episode": e, "return": float(s + e), "epsilon": 0.9**e}
            for s in range(2)
            for e in range(5)
        ]
    )
    map_seeds = [-1] if scenario == "fixed" else [2**31, 2**31 + 1]
    table = pd.DataFrame([{"seed": s, "map_seed": m} for m in map_seeds for s in range(2)])
    paths = [np.random.default_rng(i).uniform(0, 25, (5 + i, 2)) for i in range(len(table))]

    out = recording.write_recording(
        tmp_path / "r.rrd",
        scenario=scenario,
        variant="aqrr",
        traces=traces,
        episodes=episodes,
        eval_table=table,
        eval_paths=paths,
        get_map=_fake_map,
    )
    assert out.exists() and out.stat().st_size > 0

    for t in traces:
        group = f"train/seed_{t['seed']:03d}/episode_{t['episode']:03d}"
        want = np.asarray(t["positions"])
        np.testing.assert_allclose(recording.read_positions(out, f"{group}/robot"), want, rtol=1e-6)
        np.testing.assert_allclose(
            recording.read_positions(out, f"{group}/robot", "global_step"), want, rtol=1e-6
        )
        (strip,) = recording.read_strips(out, f"{group}/path")
        np.testing.assert_allclose(strip, want, rtol=1e-6)

    root = "eval/map_fixed" if scenario == "fixed" else f"eval/map_{2**31 + 1}"
    i = int(np.flatnonzero((table["map_seed"] == map_seeds[-1]) & (table["seed"] == 1))[0])
    (strip,) = recording.read_strips(out, f"{root}/seed_001")
    np.testing.assert_allclose(strip, paths[i], rtol=1e-6)

    chunks = recording.read_chunks(out)
    assert "/curves/return/mean" in chunks and "/curves/epsilon" in chunks
    rets = chunks["/curves/return/seed_001"][0].column("Scalars:scalars").to_pylist()
    assert [r[0] for r in rets] == [1.0, 2.0, 3.0, 4.0, 5.0]
    map_root = "/train/map" if scenario == "fixed" else "/train/seed_000/episode_004/map"
    obst = chunks[f"{map_root}/obstacles"][0].column("Points2D:radii").to_pylist()[0]
    assert obst == [1.0, 2.0]


def test_misaligned_eval_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="eval_paths"):
        recording.write_recording(
            tmp_path / "r.rrd",
            scenario="fixed",
            variant="ddqn",
            traces=[],
            episodes=pd.DataFrame(),
            eval_table=pd.DataFrame({"seed": [0]}),
            eval_paths=[],
            get_map=_fake_map,
        )
