"""The training loop end to end on the path-planning env: presets, seeds, resume, bad input, divergence,
worker processes, and the entry point's module layout."""

import ast
import collections
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from aqrr.commands.cli import main
from aqrr.errors import ConfigError
from aqrr.evaluation.greedy import evaluate
from aqrr.learning.learner import TrainingDiverged
from aqrr.learning.loop import StoppedEarly
from aqrr.learning.rundir import RunDir
from aqrr.learning.training import train
from aqrr.learning.variants import PRESETS, preset
from aqrr.learning.workers import UNGUARDED_MAIN, stop_worker_server
from aqrr.world.scenarios import SCENARIOS

SMALL = {"learning_starts": 64, "batch_size": 32, "buffer_size": 2000, "target_sync": 20}


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_trains_a_few_hundred_steps(name):
    cfg = PRESETS[name].replace(episodes=1000, **SMALL)
    result = train(cfg, [0, 1], scenario="random", progress=False, max_steps=300)
    assert result.metrics["lockstep_steps"] == 300
    assert result.metrics["gradient_steps"] > 0
    assert np.isfinite(result.episodes["mean_loss"].dropna()).all()
    ep = result.episodes
    assert (ep["steps"] >= 1).all() and (ep["steps"] <= cfg.max_episode_steps).all()
    assert ((ep["success"] | ep["collision"] | ep["truncated"]) == 1).all()  # every episode ended one way
    assert np.allclose(
        ep["path_length"], ep["steps"] * 0.4, atol=0.4 + 1e-6
    )  # at most the collision step lost


@pytest.mark.parametrize("name", ["ddqn", "ms_ddqn", "redist_only"])
def test_each_step_is_stored_once_and_the_reset_step_never(monkeypatch, name):
    """Under NEXT_STEP autoreset the step after an episode's end only resets the env: it must not be stored.
    Over a whole run, each seed stores one transition per step of its episodes, and nothing else."""
    from aqrr.learning.learner import Learner

    stored = collections.Counter()
    real_store = Learner.store

    def counting_store(self, e_idx, batch):
        stored.update(e_idx.tolist())
        return real_store(self, e_idx, batch)

    monkeypatch.setattr(Learner, "store", counting_store)
    cfg = preset(name).replace(episodes=3, **SMALL)
    result = train(cfg, [5, 6, 7], scenario="random", progress=False)
    steps = result.episodes.groupby("seed")["steps"].sum()
    assert [stored[i] for i in range(3)] == [int(steps[s]) for s in (5, 6, 7)]


def _no_wall(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=["wall_time"])


def test_same_seeds_same_run_different_seeds_differ():
    cfg = preset("aqrr").replace(episodes=4, **SMALL)
    a = train(cfg, [0, 1], scenario="random", progress=False)
    b = train(cfg, [0, 1], scenario="random", progress=False)
    c = train(cfg, [5, 6], scenario="random", progress=False)
    assert _no_wall(a.episodes).equals(_no_wall(b.episodes))
    assert all(torch.equal(p, q) for p, q in zip(a.weights, b.weights, strict=True))
    assert not np.array_equal(a.episodes["return"], c.episodes["return"])
    assert not torch.equal(a.weights[0], c.weights[0])


@pytest.mark.parametrize("name", ["aqrr", "ecms_ddqn", "ms_ddqn"])
def test_a_seed_trains_the_same_alone_as_in_a_batch(name):
    """Every random choice comes from the seed's own stream (aqrr.learning.streams), so seed 3's whole
    training, learning included, must not depend on which seeds share its batch, nor on where it sits in
    it."""
    cfg = preset(name).replace(episodes=25, **SMALL)
    alone = train(cfg, [3], scenario="random", progress=False)
    batch = train(cfg, [4, 3, 0], scenario="random", progress=False)
    mine = batch.episodes[batch.episodes["seed"] == 3].reset_index(drop=True)
    assert _no_wall(alone.episodes).equals(_no_wall(mine))
    assert alone.metrics["gradient_steps"] > 100  # it did learn
    assert all(torch.equal(p[0], q[1]) for p, q in zip(alone.weights, batch.weights, strict=True))


@pytest.mark.parametrize(
    "name, scenario",
    [("ddqn", "random"), ("aqrr", "random"), ("ecms_ddqn", "random"), ("aqrr", "moving_random")],
)
def test_resume_after_a_kill_is_identical(tmp_path, name, scenario):
    cfg = preset(name).replace(episodes=6, checkpoint_every=2, **SMALL)
    full = train(cfg, [0, 1, 2], scenario=scenario, out=tmp_path / "full", progress=False)
    with pytest.raises(StoppedEarly):
        train(
            cfg, [0, 1, 2], scenario=scenario, out=tmp_path / "cut", progress=False, stop_after_checkpoints=1
        )
    assert (tmp_path / "cut" / "checkpoint.pt").exists() and not (tmp_path / "cut" / "metrics.json").exists()
    resumed = train(cfg, [0, 1, 2], scenario=scenario, out=tmp_path / "cut", progress=False, resume=True)
    assert _no_wall(full.episodes).equals(_no_wall(resumed.episodes))
    assert all(torch.equal(p, q) for p, q in zip(full.weights, resumed.weights, strict=True))
    m_full = json.loads((tmp_path / "full" / "metrics.json").read_text())
    m_cut = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    for key in m_full:
        if "wall_time" not in key:
            assert m_full[key] == m_cut[key], key


_KILLABLE_RUN = """
import sys
import torch
torch.set_num_threads(1)
from aqrr.learning.variants import preset
from aqrr.learning.training import train
cfg = preset("aqrr").replace(episodes=20, checkpoint_every=2, **{small!r})
train(cfg, [0, 1, 2], scenario="random", out=sys.argv[1], progress=False, resume=sys.argv[2] == "1")
"""


def test_resume_after_sigkill_between_checkpoints_is_identical(tmp_path):
    """A real kill, at a moment the run does not choose (possibly mid-write of a checkpoint), then --resume:
    the outputs equal an uninterrupted run's. Every run is a fresh process with one thread."""
    script = _KILLABLE_RUN.format(small=SMALL)

    def run(out: Path, resume: bool) -> None:
        subprocess.run([sys.executable, "-c", script, str(out), str(int(resume))], check=True, timeout=300)

    run(tmp_path / "full", False)
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-c", script, str(cut), "0"])
    try:
        while not (cut / "checkpoint.pt").exists():
            assert proc.poll() is None, "the run ended before its first checkpoint"
            time.sleep(0.01)
        time.sleep(0.3)  # into the episodes after the first checkpoint
        proc.kill()
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not (cut / "metrics.json").exists(), "the run finished before it was killed"
    run(cut, True)
    full_ep, cut_ep = (pd.read_parquet(d / "episodes.parquet") for d in (tmp_path / "full", cut))
    assert len(full_ep) == 60 and _no_wall(full_ep).equals(_no_wall(cut_ep))
    w_full, w_cut = (torch.load(d / "weights.pt", weights_only=False) for d in (tmp_path / "full", cut))
    assert all(torch.equal(p, q) for p, q in zip(w_full["params"], w_cut["params"], strict=True))
    m_full, m_cut = (json.loads((d / "metrics.json").read_text()) for d in (tmp_path / "full", cut))
    assert {k: v for k, v in m_full.items() if "wall_time" not in k} == {
        k: v for k, v in m_cut.items() if "wall_time" not in k
    }


def test_resume_refuses_a_different_config(tmp_path):
    cfg = preset("ddqn").replace(episodes=4, checkpoint_every=1, **SMALL)
    with pytest.raises(StoppedEarly):
        train(cfg, [0], out=tmp_path, progress=False, stop_after_checkpoints=1)
    with pytest.raises(ConfigError, match="gamma"):
        train(cfg.replace(gamma=0.9), [0], out=tmp_path, progress=False, resume=True)


def test_resume_refuses_a_checkpoint_of_another_format(tmp_path):
    cfg = preset("ddqn").replace(episodes=4, checkpoint_every=1, **SMALL)
    with pytest.raises(StoppedEarly):
        train(cfg, [0], out=tmp_path, progress=False, stop_after_checkpoints=1)
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    del ckpt["format"]  # as written before the format was recorded
    torch.save(ckpt, tmp_path / "checkpoint.pt")
    with pytest.raises(ConfigError, match="another version of aqrr"):
        train(cfg, [0], out=tmp_path, progress=False, resume=True)
    assert not (tmp_path / "metrics.json").exists()


def test_divergence_stops_with_a_clear_error_and_keeps_the_checkpoint(tmp_path):
    cfg = preset("ddqn").replace(episodes=50, checkpoint_every=1, lr=1e30, **SMALL)
    with pytest.raises(TrainingDiverged, match=r"NaN or inf for seed\(s\) \[3\]"):  # the seed, not its index
        train(cfg, [3], scenario="random", out=tmp_path, progress=False)
    assert (tmp_path / "checkpoint.pt").exists()
    assert not (tmp_path / "weights.pt").exists()


def test_evaluate_runs_every_seed_on_every_map(tmp_path):
    cfg = preset("ddqn").replace(episodes=2, **SMALL)
    train(cfg, [0, 1], scenario="random", out=tmp_path, progress=False)
    maps = SCENARIOS["random"].eval_map_seeds(3)
    ev = evaluate(tmp_path, "random", maps)
    t = ev.table
    assert len(t) == 6 and sorted(set(t["map_seed"])) == maps and sorted(set(t["seed"])) == [0, 1]
    assert len(ev.paths) == 6
    for row, path in zip(t.itertuples(), ev.paths, strict=True):
        assert len(path) == row.steps + 1
        assert np.isclose(np.linalg.norm(np.diff(path, axis=0), axis=1).sum(), row.path_length)
    assert (t["shortest_path"] > 10).all()  # start in the upper band, goal in the lower one
    fixed = evaluate(tmp_path, "fixed")
    assert list(fixed.table["map_seed"]) == [-1, -1]


BAD = [
    (["--variant", "nope"], "unknown variant"),
    (["--scenario", "maze"], "unknown scenario"),
    (["--seeds", "0"], "must be > 0"),
    (["--workers", "0"], "must be > 0"),
    (["--episodes", "-3"], "must be > 0"),
    (["--set", "top_h=1.5"], "top_h"),
    (["--set", "expand_c=0.5"], "expand_c"),
    (["--set", "avg_k=0"], "avg_k"),
    (["--set", "batch_size=30000"], "batch_size"),
    (["--set", "colour=red"], "unknown config field"),
    (["--variant", "redist_only", "--set", "n_step=3"], "takes n_step=1"),
    (["--set", "expand_c=inf"], "expand_c"),
    (["--set", "hidden=64,x"], "comma-separated ints"),
    (["--device", "foo"], "unknown device"),
    (["--seed-offset", str(2**64)], "seeds must be in"),
]


@pytest.mark.parametrize("args,message", BAD)
def test_cli_rejects_bad_input_in_one_line(tmp_path, capsys, args, message):
    out = tmp_path / "run"
    try:
        code = main(["train", "--out", str(out), "--quiet", *args])
    except SystemExit as exit_:  # argparse's own checks (--seeds, --episodes, --workers) exit
        code = exit_.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()  # nothing half-written


def test_cli_resume_with_a_different_config_exits_2(tmp_path, capsys):
    out = tmp_path / "run"
    cfg = preset("ddqn").replace(episodes=3, checkpoint_every=1, **SMALL)
    with pytest.raises(StoppedEarly):
        train(cfg, [0], out=out, progress=False, stop_after_checkpoints=1)
    sets = [x for k, v in SMALL.items() for x in ("--set", f"{k}={v}")]
    code = main(
        [
            "train",
            "--variant",
            "ddqn",
            "--episodes",
            "3",
            "--out",
            str(out),
            "--resume",
            "--quiet",
            "--set",
            "gamma=0.9",
            "--set",
            "checkpoint_every=1",
            *sets,
        ]
    )
    assert code == 2
    assert "different setup" in capsys.readouterr().err


def test_workers_split_the_seeds_and_change_no_result(tmp_path):
    cfg = preset("aqrr").replace(episodes=8, **SMALL)
    seeds = [0, 1, 2, 5, 7]
    kw = dict(scenario="random", progress=False, trace_seeds=[1, 7], trace_episodes=[0, 7])
    one = train(cfg, seeds, out=tmp_path / "one", **kw)
    two = train(cfg, seeds, out=tmp_path / "two", workers=2, keep_checkpoint=True, **kw)
    assert _no_wall(one.episodes).equals(_no_wall(two.episodes))
    assert all(torch.equal(p, q) for p, q in zip(one.weights, two.weights, strict=True))
    assert one.traces == two.traces and len(two.traces) == 4
    for key in one.metrics:
        if "wall_time" not in key:
            assert one.metrics[key] == two.metrics[key], key
    for name in ("config.json", "traces.json"):
        assert (tmp_path / "one" / name).read_text() == (tmp_path / "two" / name).read_text()
    saved = torch.load(tmp_path / "two" / "weights.pt", weights_only=False)
    assert saved["seeds"] == seeds and saved["params"][0].shape == (5, 10, cfg.hidden[0])
    assert sorted(p.name for p in (tmp_path / "two" / "shards").iterdir()) == ["0", "1"]


def test_resume_with_workers_is_identical_and_needs_the_same_count(tmp_path):
    cfg = preset("ecms_ddqn").replace(episodes=6, checkpoint_every=2, **SMALL)
    kw = dict(scenario="random", progress=False, workers=2)
    full = train(cfg, [0, 1, 2], **kw)
    with pytest.raises(StoppedEarly):
        train(cfg, [0, 1, 2], out=tmp_path, stop_after_checkpoints=1, **kw)
    with pytest.raises(ConfigError, match="checkpointed by 2 worker"):
        train(cfg, [0, 1, 2], scenario="random", out=tmp_path, progress=False, resume=True)
    resumed = train(cfg, [0, 1, 2], out=tmp_path, resume=True, **kw)
    assert _no_wall(full.episodes).equals(_no_wall(resumed.episodes))
    assert all(torch.equal(p, q) for p, q in zip(full.weights, resumed.weights, strict=True))


def test_a_failing_worker_fails_the_run_with_its_error(tmp_path):
    cfg = preset("ddqn").replace(episodes=50, checkpoint_every=1, lr=1e30, **SMALL)
    with pytest.raises(TrainingDiverged, match="NaN or inf"):
        train(cfg, [0, 1], scenario="fixed", out=tmp_path, progress=False, workers=2)
    with pytest.raises(ConfigError, match="workers"):
        train(cfg, [0, 1], progress=False, workers=0)


def _two_workers_on_a_failing_env(env_id: str, timeout: int) -> subprocess.CompletedProcess:
    """Seeds 0 and 1 of `ddqn` with 100,000 episodes each on one of tests/crashing_env.py's envs, in a fresh
    process with two workers; its stdout is the RuntimeError's message."""
    code = (
        "from aqrr.learning.variants import preset\n"
        "from aqrr.learning.training import train\n"
        "try:\n"
        "    train(preset('ddqn').replace(episodes=100_000), [0, 1],"
        f" env_id='crashing_env:{env_id}', progress=False, workers=2)\n"
        "except RuntimeError as e:\n"
        "    print(e)\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env
    )


def test_a_worker_that_raises_stops_the_healthy_one_and_fails_the_run_with_its_error():
    """Worker 0's env raises partway; worker 1 has 100,000 episodes to go: the run must fail at once with
    worker 0's error, not wait for worker 1 (the timeout would catch that)."""
    out = _two_workers_on_a_failing_env("RaisingCartPole-v0", timeout=300)
    lines = out.stdout.strip().splitlines()
    assert lines[0] == "a training worker failed:", out.stderr
    assert lines[-1] == "RuntimeError: boom: seed 0's env failed", out.stderr


def test_a_failing_worker_leaves_no_leaked_semaphore_behind():
    """When one worker diverges the other is terminated; Python's resource tracker used to warn at exit of
    the semaphore tqdm had made in it."""
    code = (
        "from aqrr.learning.variants import preset\n"
        "from aqrr.learning.learner import TrainingDiverged\nfrom aqrr.learning.training import train\n"
        "cfg = preset('ddqn').replace(lr=1e12, episodes=50, learning_starts=32, batch_size=32,"
        " max_episode_steps=100)\n"
        "try:\n"
        "    train(cfg, [0, 1, 2, 3], 'fixed', progress=False, workers=2)\n"
        "except TrainingDiverged:\n"
        "    print('diverged')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.stdout.strip() == "diverged", out.stderr
    assert "leaked" not in out.stderr and "resource_tracker" not in out.stderr, out.stderr


def test_a_dead_worker_fails_the_run_at_once():
    """Worker 0 dies partway (its env calls os._exit); worker 1 would train for hours. The run must fail,
    naming the dead worker, without waiting for worker 1 (the subprocess's timeout guards against a hang):
    the other worker's progress messages used to keep the parent from ever checking, and it was not
    stopped."""
    out = _two_workers_on_a_failing_env("CrashingCartPole-v0", timeout=120)
    assert out.stdout.strip() == "training worker(s) [0] died (exit code 3)", out.stderr
    assert "leaked" not in out.stderr, out.stderr


def test_cli_parses_a_field_by_its_declared_type():
    from aqrr.commands.cli import _parse_overrides

    cfg = _parse_overrides(preset("ddqn"), [("eps_decay_episodes", "45.5"), ("hidden", "8,4")])
    assert cfg.eps_decay_episodes == 45.5 and cfg.hidden == (8, 4)  # a float field whose default is 90


def test_cli_rejects_an_out_that_is_a_file(tmp_path, capsys):
    (tmp_path / "f").write_text("")
    for out in (tmp_path / "f", tmp_path / "f" / "run"):
        assert main(["train", "--out", str(out), "--quiet", "--episodes", "1"]) == 2
        assert "is a file, not a directory" in capsys.readouterr().err


def test_evaluate_cli_on_a_broken_run_or_out_exits_2_in_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    for config, weights, message in [
        ("{", None, "not a run record"),
        ("{}", None, "not a run record"),
        ('{"scenario": "fixed"}', b"junk", "not a weights file"),
    ]:
        (run / "config.json").write_text(config)
        if weights is not None:
            (run / "weights.pt").write_bytes(weights)
        assert main(["evaluate", str(run)]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
    (tmp_path / "table.csv").mkdir()
    assert main(["evaluate", str(run), "--out", str(tmp_path / "table.csv")]) == 2
    assert "is a directory" in capsys.readouterr().err
    # --maps has no meaning on the one fixed map: refused, not ignored (the run's scenario is fixed here).
    assert main(["evaluate", str(run), "--maps", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--maps is for scenarios that draw maps" in err and len(err.splitlines()) == 1


def test_evaluate_cli_writes_null_for_an_undefined_ratio(tmp_path, capsys):
    cfg = preset("ddqn").replace(episodes=1, **SMALL)
    train(cfg, [0], out=tmp_path / "run", progress=False)  # one untrained seed on the fixed map
    assert main(["evaluate", str(tmp_path / "run"), "--out", str(tmp_path / "t.csv")]) == 0
    summary = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    ratio = pd.read_csv(tmp_path / "t.csv")["optimality_ratio"].median()
    assert np.isnan(ratio)  # the untrained seed fails, so there is no ratio to take the median of
    assert summary["median_optimality_ratio"] is None


def test_a_rejected_resume_with_workers_leaves_the_run_as_it_was(tmp_path):
    cfg = preset("ddqn").replace(episodes=1, **SMALL)
    train(cfg, [0, 1], out=tmp_path, progress=False, workers=2)
    before = (tmp_path / "config.json").read_text()
    with pytest.raises(ConfigError, match="different setup"):
        train(cfg.replace(gamma=0.9), [0, 1], out=tmp_path, progress=False, workers=2, resume=True)
    assert (tmp_path / "config.json").read_text() == before


def test_a_fresh_run_replaces_the_checkpoints_an_earlier_run_left(tmp_path):
    cfg = preset("ddqn").replace(episodes=1, **SMALL)
    train(cfg, [0, 1], out=tmp_path, progress=False, workers=2, keep_checkpoint=True)
    assert (tmp_path / "shards").exists()
    fresh = train(cfg, [0, 1], out=tmp_path, progress=False, keep_checkpoint=True)  # the shards are stale
    assert not (tmp_path / "shards").exists()
    resumed = train(cfg, [0, 1], out=tmp_path, progress=False, resume=True)  # this run's, with one worker
    assert _no_wall(resumed.episodes).equals(_no_wall(fresh.episodes))
    assert all(torch.equal(p, q) for p, q in zip(fresh.weights, resumed.weights, strict=True))


def test_stop_worker_server_stops_both_helpers_and_workers_start_again():
    """The train notebook stops the forkserver and the resource tracker once it has trained (a Jupyter kernel
    with them running is killed at shutdown, leaving its temp dir); a later training must start them anew."""
    from multiprocessing import forkserver, resource_tracker

    cfg = preset("ddqn").replace(episodes=1, **SMALL)
    first = train(cfg, [0, 1], progress=False, workers=2)
    assert forkserver._forkserver._forkserver_pid is not None
    stop_worker_server()
    assert forkserver._forkserver._forkserver_pid is None and resource_tracker._resource_tracker._pid is None
    again = train(cfg, [0, 1], progress=False, workers=2)
    assert _no_wall(first.episodes).equals(_no_wall(again.episodes))
    stop_worker_server()


def test_a_finished_run_removes_its_checkpoints_unless_asked_to_keep_them(tmp_path, capsys):
    sets = [x for k, v in {**SMALL, "checkpoint_every": 1}.items() for x in ("--set", f"{k}={v}")]
    for workers in (1, 2):
        for keep in (False, True):
            out = tmp_path / f"{workers}-{keep}"
            args = ["train", "--variant", "ddqn", "--episodes", "2", "--seeds", "2", "--out", str(out)]
            args += ["--workers", str(workers), "--quiet", *sets, *(["--keep-checkpoint"] if keep else [])]
            assert main(args) == 0
            assert RunDir(out).is_trained()
            shards = len(RunDir(out).checkpointed_shards())
            assert (out / "checkpoint.pt").exists() == (keep and workers == 1), (workers, keep)
            assert shards == (2 if keep and workers == 2 else 0), (workers, keep)
    capsys.readouterr()
    # Cut short by max_steps, a run has episodes left to resume: its checkpoint stays.
    cfg = preset("ddqn").replace(episodes=1000, **SMALL)
    train(cfg, [0], out=tmp_path / "cut", progress=False, max_steps=50)
    assert (tmp_path / "cut" / "checkpoint.pt").exists()


def _imports(path: Path, package: str) -> set[str]:
    """The modules of `package` that the file imports, at module level or inside functions alike."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package itself
                base = ".".join([package, *filter(None, [base])])
            found |= {base} | {f"{base}.{a.name}" for a in node.names}
    return {m.removeprefix(package + ".") for m in found if m.startswith(package + ".")}


def test_the_learning_modules_import_one_way():
    """No cycle among aqrr/learning's modules: the entry point (training) dispatches to the loop and to the
    workers, the workers run the loop, and the loop imports neither."""
    pkg = Path(__file__).resolve().parent.parent / "aqrr" / "learning"
    names = {p.stem for p in pkg.glob("*.py")} - {"__init__"}
    graph = {n: (_imports(pkg / f"{n}.py", "aqrr.learning") & names) - {n} for n in names}

    def reach(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for m in graph[todo.pop()] - seen:
                seen.add(m)
                todo.append(m)
        return seen

    assert [n for n in sorted(graph) if n in reach(n)] == []
    assert {"loop", "workers"} <= graph["training"] and "loop" in graph["workers"]
    assert not {"training", "workers"} & reach("loop")


def _session(sid: int) -> list[int]:
    """The living processes of session `sid` (zombies are dead: they only wait to be reaped)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # ended meanwhile
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_killing_the_parent_ends_its_workers_and_their_helpers(tmp_path):
    """`aqrr train --workers 2` killed with SIGKILL mid-training: its workers, the forkserver and the
    resource tracker must end too (they used to train on, then block for good), and multiprocessing's temp
    dir must go."""
    tmp, out = tmp_path / "tmp", tmp_path / "run"
    tmp.mkdir()
    cmd = [sys.executable, "-m", "aqrr.commands.cli", "train", "--seeds", "4", "--episodes", "1000"]
    cmd += ["--workers", "2", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, start_new_session=True, env={**os.environ, "TMPDIR": str(tmp)})
    try:
        deadline = time.monotonic() + 240
        # The parent, two workers, the forkserver and the resource tracker (a worker writes no file before its
        # first checkpoint).
        while len(_session(proc.pid)) < 5:
            assert proc.poll() is None and time.monotonic() < deadline, "the workers never started"
            time.sleep(0.1)
        time.sleep(3.0)  # into the training
        assert list(tmp.glob("pymp-*"))
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10
        while _session(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _session(proc.pid) == []
        assert list(tmp.glob("pymp-*")) == []
        assert not (out / "metrics.json").exists()
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=10)


_UNGUARDED_SCRIPT = """
import aqrr
from aqrr.learning.variants import preset
print("top level", flush=True)
aqrr.train(preset("ddqn").replace(episodes=1, **{small!r}), [0, 1], progress=False, workers=2)
print("trained", flush=True)
"""


def test_workers_asked_for_by_a_script_without_a_main_guard_fail_in_one_line(tmp_path):
    """Each worker imports the script again; without the guard it used to train too, then fail to start
    workers of its own, and the parent said only that its workers had died."""
    script = tmp_path / "unguarded.py"
    script.write_text(_UNGUARDED_SCRIPT.format(small=SMALL))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 1
    assert out.stderr.strip().splitlines()[-1] == f"aqrr.errors.ConfigError: {UNGUARDED_MAIN}", out.stderr
    assert "died" not in out.stderr and "RuntimeError" not in out.stderr and "leaked" not in out.stderr
    assert "trained" not in out.stdout
    guarded = script.read_text().replace("\naqrr.train(", '\nif __name__ == "__main__":\n    aqrr.train(')
    script.write_text(guarded.replace('print("trained"', '    print("trained"'))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.count("trained") == 1, out.stderr
