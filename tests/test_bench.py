"""The benchmark's FLOP count, by hand, and its timings running (the benchmark itself is a command, never a
timed test)."""

import json
import math

import numpy as np
import pytest
import torch

from aqrr.bench import targets
from aqrr.bench.flops import update_flops
from aqrr.bench.run import run_bench
from aqrr.bench.targets import TARGETS, Target, target
from aqrr.bench.timers import gradient_step_rate, learner_timer, matmul_profile
from aqrr.bench.verdicts import host_drift_warning, shared_cores_warning, target_verdicts
from aqrr.learning.variants import PRESETS, preset


def test_update_flops_by_hand():
    forward = 2 * 128 * (10 * 64 + 64 * 64 + 64 * 5)  # one pass over a batch of 128
    backward = 2 * forward - 2 * 128 * 10 * 64  # weight and input gradients, none for the observations
    act = 2 * 1 * (10 * 64 + 64 * 64 + 64 * 5)  # = one row through one net
    ddqn, aqrr = (preset(n).replace(target_cache=False) for n in ("ddqn", "aqrr"))
    # ddqn: act + online forward + backward + online on s' (argmax) + one target pass
    assert update_flops(ddqn) == act + forward + backward + forward + forward
    # aqrr averages K = 5 target snapshots: four more passes
    assert update_flops(aqrr) == update_flops(ddqn) + 4 * forward
    # the gradient step alone: the same without acting's one-row forward
    assert update_flops(aqrr, acting=False) == update_flops(aqrr) - act
    # with the target cache, the K passes over the batch become the rows the cache evaluated
    assert update_flops(preset("aqrr"), cache_rows=30) == update_flops(aqrr) - 5 * forward + 30 * act
    with pytest.raises(ValueError, match="cache_rows"):
        update_flops(preset("aqrr"))


def test_cache_rows_counted_per_stored_transition_and_snapshot_refresh():
    """The count behind the cached FLOPs: K rows per stored transition, and a seed's whole fill per sync."""
    from aqrr.learning.learner import Learner

    cfg = preset("aqrr").replace(avg_k=3, batch_size=4, buffer_size=50, learning_starts=4, target_sync=2)
    learner = Learner(cfg, [0, 1], obs_dim=10, n_actions=5)
    n = 7  # transitions per seed
    e_idx = np.repeat([0, 1], n)
    learner.store(
        e_idx,
        {
            "obs": np.zeros((2 * n, 10), np.float32),
            "action": np.zeros(2 * n, np.int64),
            "reward": np.zeros(2 * n, np.float32),
            "next_obs": np.ones((2 * n, 10), np.float32),
            "discount": np.zeros(2 * n, np.float32),
            "obstacle": np.zeros(2 * n, bool),
        },
    )
    assert learner.cache_rows.tolist() == [3 * n, 3 * n]  # counted per seed
    active = torch.tensor([True, False])
    learner.learn(active)
    assert learner.cache_rows.tolist() == [3 * n, 3 * n]  # no sync yet
    learner.learn(active)  # seed 0's second step: a sync, which refreshes its 7 stored rows only
    assert learner.cache_rows.tolist() == [3 * n + n, 3 * n]


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_gradient_step_timing_runs_every_preset(name):
    # A smoke check (a rate is never asserted): the fixed batch must carry what each selection's learn reads,
    # e.g. the classified pools' routing.
    rate, cache_rows = gradient_step_rate(name, E=2, steps=1)
    assert math.isfinite(rate) and cache_rows == 0  # 8 steps, no sync yet


def test_matmul_profile_counts_every_matmul_of_a_step_by_hand(capfd):
    # One step with the target cache: the online net on s and s' (2B rows, ones-extended input), then the
    # written-out backward on the B rows of s (weight gradients of all three layers, input gradients of the
    # top two). No sync falls in the profiled steps, so no cache refresh. The forward's output layer is a
    # baddbmm (computed transposed, nets._output_layer), the rest are bmm; both are counted.
    E, B = 3, 128
    per_row = 2 * (11 * 64 + 64 * 64 + 64 * 5)  # one row through the net, the ones column included
    backward = B * per_row + 2 * B * (5 * 64 + 64 * 64)  # weight gradients, then the two input gradients
    prof = matmul_profile("ddqn", E=E, steps=2)
    assert prof["bmm_flops_per_step"] == E * (2 * B * per_row + backward)
    assert 0 < prof["bmm_s_per_step"] < prof["ops_s_per_step"]
    # torch's profiler writes "USDT: profiler_start" lines from C++ on every window; the bench hides them.
    assert "USDT" not in capfd.readouterr().err


def test_learner_timer_times_the_same_deterministic_runs_again():
    time_once = learner_timer("aqrr", 2, 30, learning_starts=40, settle=10)
    timings = [time_once() for _ in range(3)]
    assert all(rate > 0 for rate, _ in timings)
    assert len({cache_rows for _, cache_rows in timings}) == 1  # the same runs each time, only timed anew


def test_sb3_timer_leaves_no_log_folder(tmp_path, monkeypatch):
    """SB3's default logger makes an SB3-<time> folder in the temp dir at every learn(); ours, none."""
    pytest.importorskip("stable_baselines3")
    import tempfile

    from aqrr.bench.timers import sb3_timer

    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    time_once = sb3_timer(50)
    assert time_once() > 0 and time_once() > 0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("SB3-")] == []


def test_shared_cores_warning_flags_a_reference_that_does_not_scale():
    one_and_two = {1: 1, 2: 2}  # --threads 1: one thread, then one per worker
    # The development VM's clean runs (1.76x) and its runs with the second core shared (1.30x).
    assert shared_cores_warning({1: 25.2e9, 2: 44.4e9}, one_and_two) is None
    warning = shared_cores_warning({1: 24.1e9, 2: 31.3e9}, one_and_two)
    assert warning is not None and "1.30x as fast" in warning and "(below 1.60x)" in warning
    assert "2-worker" in warning
    assert "\n" not in warning
    # The boundary: 0.8 of the thread ratio passes, just under it warns.
    assert shared_cores_warning({1: 10.0, 2: 16.0}, one_and_two) is None
    assert shared_cores_warning({1: 10.0, 2: 15.9}, one_and_two) is not None
    # Equal thread counts (torch's default threads split over the workers) say nothing about sharing.
    assert shared_cores_warning({1: 10.0, 2: 5.0}, {1: 2, 2: 2}) is None
    assert shared_cores_warning({1: 10.0}, {1: 1}) is None


def test_host_drift_warning_flags_a_reference_that_changed_during_the_run():
    one_and_two = {1: 1, 2: 2}
    # A clean quick run on the development VM (0.98x and 0.99x), then the full run of 18:32 on 2026-12-17,
    # whose host slowed by a third while two threads still scaled (so shared_cores_warning said nothing).
    assert host_drift_warning({1: 26.1e9, 2: 49.2e9}, {1: 25.6e9, 2: 49.0e9}, one_and_two) is None
    start, end = {1: 25.0e9, 2: 46.3e9}, {1: 16.4e9, 2: 30.5e9}
    assert shared_cores_warning(start, one_and_two) is None and shared_cores_warning(end, one_and_two) is None
    warning = host_drift_warning(start, end, one_and_two)
    assert warning is not None and "with 1 thread the matmul reference ran 0.66x as fast" in warning
    assert "(outside 0.80x to 1.25x)" in warning and "\n" not in warning
    # Either direction, either thread count, and the boundary: 0.8 passes, just under it warns.
    assert host_drift_warning({1: 10.0, 2: 20.0}, {1: 10.0, 2: 26.0}, one_and_two) is not None
    assert host_drift_warning({1: 10.0, 2: 20.0}, {1: 8.0, 2: 25.0}, one_and_two) is None
    assert host_drift_warning({1: 10.0, 2: 20.0}, {1: 7.9, 2: 20.0}, one_and_two) is not None
    assert host_drift_warning({1: 10.0}, {1: 10.0}, {1: 1}) is None


@pytest.mark.slow
def test_bench_json_is_one_document_in_the_documented_shape(capsys):
    # --quick at E = 1 only (no E = 100, so no gradient-step rows): references, both presets, env and SB3.
    report = run_bench(quick=True, as_json=True, seeds=(1,), workers=1)
    out, err = capsys.readouterr()
    assert json.loads(out) == json.loads(
        json.dumps(report)
    )  # stdout is the JSON alone; warnings go to stderr
    assert {"machine", "results", "sb3_env_steps_per_s"} <= report.keys()
    assert [(r["preset"], r["seeds"], r["workers"]) for r in report["results"]] == [
        ("ddqn", 1, 1),
        ("aqrr", 1, 1),
    ]
    for r in report["results"]:
        assert r["agent_updates_per_s"] > 0 and 0 < r["flop_utilization"] < 1
    assert report["sb3_env_steps_per_s"] is None or report["sb3_env_steps_per_s"] > 0
    assert len(report["sb3_env_steps_per_s_all"]) == (report["sb3_env_steps_per_s"] is not None)  # one round
    assert report["gradient_step_only"] == []
    for flag, text in (("cores_look_shared", "cores look shared"), ("host_speed_changed", "speed changed")):
        assert report[flag] is (text in err)


def _fake_timings(monkeypatch, rate):
    """Replace every timing in aqrr.bench.run by a fake: each call is logged; the k-th timing of a row
    reads rate(preset, E, workers, k), SB3's k-th reads 10 k."""
    import aqrr.bench.env
    import aqrr.bench.run as bench

    log, counts = [], {}

    def fake_learner_timer(name, E, steps, device, learning_starts, settle, workers):
        log.append(("setup", name, E, workers))

        def time_once():
            counts[name, E, workers] = counts.get((name, E, workers), 0) + 1
            log.append((name, E, workers))
            return rate(name, E, workers, counts[name, E, workers]), 0.0

        return time_once

    def fake_sb3_timer(steps):
        def time_once():
            log.append("sb3")
            return 10.0 * log.count("sb3")

        return time_once

    monkeypatch.setattr(bench, "learner_timer", fake_learner_timer)
    monkeypatch.setattr(bench, "sb3_timer", fake_sb3_timer)
    monkeypatch.setattr(bench, "matmul_reference", lambda threads, repeats: 1e9 * threads)
    monkeypatch.setattr(bench, "gradient_step_rate", lambda name, E, steps, device: (1.0, 0.0))
    profile = {"bmm_s_per_step": 1.0, "ops_s_per_step": 2.0, "bmm_flops_per_step": 1.0}
    monkeypatch.setattr(bench, "matmul_profile", lambda name, E, steps: profile)
    monkeypatch.setattr(aqrr.bench.env, "benchmark_env", lambda **kw: {"env_steps_per_s": 1.0})
    return log


def test_bench_times_the_targets_rows_and_sb3_in_interleaved_rounds(monkeypatch):
    import aqrr.bench.run as bench

    log = _fake_timings(monkeypatch, lambda name, E, workers, k: float(k))
    report = bench.run_bench(as_json=True, seeds=(1, 10), workers=2)
    setups = [e for e in log if e[0] == "setup"]
    assert setups == [("setup", p, E, w) for p in ("ddqn", "aqrr") for E, w in ((1, 1), (10, 1), (10, 2))]
    # E = 10 is timed once, right after its setup; then three rounds of the E = 1 rows and SB3.
    timed = [e for e in log if e[0] != "setup"]
    assert timed == [("ddqn", 10, 1), ("ddqn", 10, 2), ("aqrr", 10, 1), ("aqrr", 10, 2)] + 3 * [
        ("ddqn", 1, 1),
        ("aqrr", 1, 1),
        "sb3",
    ]
    rows = {(r["preset"], r["seeds"], r["workers"]): r for r in report["results"]}
    assert list(rows) == [("ddqn", 1, 1), ("ddqn", 10, 1), ("ddqn", 10, 2)] + [
        ("aqrr", 1, 1),
        ("aqrr", 10, 1),
        ("aqrr", 10, 2),
    ]
    assert rows["aqrr", 1, 1]["agent_updates_per_s_all"] == [1.0, 2.0, 3.0]
    assert (
        rows["aqrr", 1, 1]["agent_updates_per_s"] == 2.0 and rows["aqrr", 10, 2]["agent_updates_per_s"] == 1.0
    )
    assert report["sb3_env_steps_per_s_all"] == [10.0, 20.0, 30.0] and report["sb3_env_steps_per_s"] == 20.0


def test_bench_gives_each_rounds_own_ratios_beside_the_ratio_of_medians(monkeypatch, capsys):
    import aqrr.bench.run as bench

    # aqrr at E = 1 reads 1, 2, 4 in rounds 1-3; at E = 100, 300, 200, 100 (two workers: twice that).
    def rate(name, E, workers, k):
        return float(2 ** (k - 1)) if E == 1 else (400.0 - 100 * k) * workers

    _fake_timings(monkeypatch, rate)
    report = bench.run_bench(as_json=False, seeds=(1, 100), workers=2)
    assert "aqrr_e100_workers2_over_e1_by_round: 600.00x, 200.00x, 50.00x\n" in capsys.readouterr().out
    assert report["aqrr_e100_over_e1"] == 200 / 2  # medians' ratio
    assert report["aqrr_e100_over_e1_by_round"] == [300 / 1, 200 / 2, 100 / 4]
    assert report["aqrr_e100_workers2_over_e1_by_round"] == [600 / 1, 400 / 2, 200 / 4]
    assert report["aqrr_e100_workers2_over_sb3_by_round"] == [600 / 10, 400 / 20, 200 / 30]
    assert report["aqrr_e100_workers2_over_sb3"] == 400 / 20
    assert "aqrr_e100_gradient_step_only_over_e1_by_round" not in report  # timed once, no rounds


def test_bench_gives_the_median_of_the_rounds_ratios_which_keeps_each_rounds_pairing(monkeypatch):
    import aqrr.bench.run as bench

    # aqrr at E = 1 reads 1, 4, 2 in rounds 1-3 and at E = 100 300, 200, 100: the medians (2 and 200) come
    # from different rounds, so the medians' ratio (100) is not the median of the rounds' ratios (50).
    def rate(name, E, workers, k):
        return float((1, 4, 2)[k - 1]) if E == 1 else (400.0 - 100 * k) * workers

    _fake_timings(monkeypatch, rate)
    report = bench.run_bench(as_json=True, seeds=(1, 100), workers=2)
    assert report["aqrr_e100_over_e1"] == 100.0
    assert report["aqrr_e100_over_e1_by_round"] == [300.0, 50.0, 50.0]
    assert report["aqrr_e100_over_e1_median_of_rounds"] == 50.0
    assert report["aqrr_e100_workers2_over_e1_median_of_rounds"] == 100.0  # [600, 100, 100]
    assert report["aqrr_e100_workers2_over_sb3_median_of_rounds"] == 20.0  # [60, 20, 6.67]


# Each target's threshold, and figures just above and just below it.
E1, SB3, FLOP = (target(n).threshold for n in ("over_e1", "over_sb3", "flop_utilization"))
ABOVE, BELOW = 1.01, 0.99


def _report_for_targets(**flags):
    rows = [
        {"preset": "aqrr", "seeds": 100, "workers": 1, "flop_utilization": FLOP * ABOVE},
        {"preset": "aqrr", "seeds": 100, "workers": 2, "flop_utilization": FLOP * BELOW},
        {"preset": "ddqn", "seeds": 100, "workers": 2, "flop_utilization": FLOP * 2},
    ]
    report = {"results": rows, "cores_look_shared": False, "host_speed_changed": False}
    report |= {
        "aqrr_e100_workers2_over_e1": E1 * ABOVE,
        "aqrr_e100_workers2_over_e1_median_of_rounds": E1 * BELOW,
        "aqrr_e100_workers2_over_sb3": SB3 * 1.2,
        "aqrr_e100_workers2_over_sb3_median_of_rounds": SB3 * 1.3,
        "aqrr_e100_over_e1": E1 * 0.6,  # one process: no SB3 ratio, no rounds
    }
    return report | flags


def test_target_verdicts_read_each_target_off_the_report_for_the_workers_asked():
    v = {t["target"]: t for t in target_verdicts(_report_for_targets(), 2)}
    assert list(v) == ["over_e1", "over_sb3", "flop_utilization"]
    assert (v["over_e1"]["value"], v["over_e1"]["met"]) == (E1 * ABOVE, True)
    assert (v["over_e1"]["median_of_rounds"], v["over_e1"]["met_by_median_of_rounds"]) == (E1 * BELOW, False)
    assert v["over_e1"]["at_least"] == E1
    assert v["over_sb3"]["met"] is True and v["over_sb3"]["met_by_median_of_rounds"] is True
    # aqrr's own two-worker row, not ddqn's nor the one-process one.
    assert (v["flop_utilization"]["value"], v["flop_utilization"]["met"]) == (FLOP * BELOW, False)
    assert v["flop_utilization"]["met_by_median_of_rounds"] is None
    assert all(t["counted"] and t["workers"] == 2 for t in v.values())

    one = {t["target"]: t for t in target_verdicts(_report_for_targets(), 1)}
    assert (one["over_e1"]["value"], one["over_e1"]["met"], one["over_e1"]["median_of_rounds"]) == (
        E1 * 0.6,
        False,
        None,
    )
    assert one["over_sb3"]["value"] is None and one["over_sb3"]["met"] is None  # SB3 not measured
    assert (one["flop_utilization"]["value"], one["flop_utilization"]["met"]) == (FLOP * ABOVE, True)


@pytest.mark.parametrize(
    "flags, quick", [({"host_speed_changed": True}, False), ({"cores_look_shared": True}, False), ({}, True)]
)
def test_target_verdicts_are_not_counted_for_a_quick_or_warned_run(flags, quick):
    verdicts = target_verdicts(_report_for_targets(**flags), 2, quick)
    assert not any(t["counted"] for t in verdicts)
    assert [t["met"] for t in verdicts] == [True, True, False]  # still read, only not counted


def test_bench_ends_with_the_targets_met_or_missed_by_the_medians_and_the_rounds_median(monkeypatch, capsys):
    import aqrr.bench.run as bench

    # aqrr at E = 1 reads 1, 2, 4 in rounds 1-3, at E = 100 with two workers 14, 30, 40 (x E1 / 15): the
    # medians' ratio is 30 / 2 = 15 (x E1 / 15), met, and the rounds' ratios 14, 15, 10 (the same) have
    # median 14, missed. SB3 reads 10, 20, 30.
    def rate(name, E, workers, k):
        return float((1, 2, 4)[k - 1]) if E == 1 else (14, 30, 40)[k - 1] * E1 / 15

    _fake_timings(monkeypatch, rate)
    report = bench.run_bench(as_json=False, seeds=(1, 100), workers=2)
    out = capsys.readouterr().out
    v = {t["target"]: t for t in report["targets"]}
    assert (v["over_e1"]["value"], v["over_e1"]["median_of_rounds"]) == pytest.approx((E1, E1 * 14 / 15))
    assert v["over_e1"]["met"] is True and v["over_e1"]["met_by_median_of_rounds"] is False
    assert v["over_sb3"]["value"] == pytest.approx(1.5 * E1 / 15) and v["over_sb3"]["met"] is False
    rows = {(r["preset"], r["seeds"], r["workers"]): r for r in report["results"]}
    assert v["flop_utilization"]["value"] == rows["aqrr", 100, 2]["flop_utilization"]
    assert "targets (docs/speed.md), aqrr at E = 100 with 2 workers:\n" in out
    assert f"  over_e1 >= {E1:g}x: {E1:.2f}x met; by the rounds' median {E1 * 14 / 15:.2f}x MISSED\n" in out
    assert f"  over_sb3 >= {SB3:g}x: {1.5 * E1 / 15:.2f}x MISSED" in out
    assert "not to be counted" not in out
    # The fake env reads 1 env-step/s, which no threshold meets.
    assert "(env_steps_per_s >= 500,000 env-steps/s: MISSED)" in out


def test_bench_without_e100_has_no_targets(monkeypatch):
    import aqrr.bench.run as bench

    _fake_timings(monkeypatch, lambda name, E, workers, k: 1.0)
    assert "targets" not in bench.run_bench(as_json=True, seeds=(1, 10), workers=2)


@pytest.mark.parametrize("sb3", [True, False])
@pytest.mark.parametrize("seeds", [(1, 100), (1, 10)])
def test_bench_progress_bar_ticks_once_per_measurement_and_ends_full(monkeypatch, capsys, seeds, sb3):
    import aqrr.bench.run as bench

    log = _fake_timings(monkeypatch, lambda name, E, workers, k: 1.0)
    if not sb3:
        monkeypatch.setattr(bench, "sb3_timer", lambda steps: None)
    bench.run_bench(as_json=True, seeds=seeds, workers=2)
    # By hand, per preset: rows E = 1 (one process) and E = 10 or 100 (one process and two workers);
    # three rounds time the E = 1 and E = 100 rows (and SB3); E = 100 adds the gradient step alone with
    # one and two workers, and a profile; then the env, and the references at the start and the end.
    timed_in_rounds = 2 * (1 + 2 * (seeds[1] == 100))
    total = 4 + 2 * 3 + 3 * (timed_in_rounds + sb3) + (6 if seeds[1] == 100 else 0) + 1
    assert sum(e[0] != "setup" and e != "sb3" for e in log) == 3 * timed_in_rounds + 4 * (seeds[1] == 10)
    err = capsys.readouterr().err
    assert f"{total}/{total}" in err and f"{total + 1}/" not in err
    bench.run_bench(as_json=True, seeds=seeds, workers=2, progress=False)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("quiet", [True, False])
def test_bench_cli_quiet_drops_the_progress_bar(monkeypatch, capsys, quiet):
    from aqrr.commands.cli import main

    _fake_timings(monkeypatch, lambda name, E, workers, k: 1.0)
    assert main(["bench", "--seeds", "1", "--workers", "1", "--json", *(["--quiet"] if quiet else [])]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["results"]  # stdout stays the JSON alone either way
    assert ("aqrr bench:" in err) is not quiet


def test_bench_measures_an_e_given_twice_once(monkeypatch, capsys):
    import aqrr.bench.run as bench

    log = _fake_timings(monkeypatch, lambda name, E, workers, k: 1.0)
    report = bench.run_bench(as_json=True, seeds=(1, 10, 10), workers=2)
    assert [(r["preset"], r["seeds"], r["workers"]) for r in report["results"]] == [
        (p, E, w) for p in ("ddqn", "aqrr") for E, w in ((1, 1), (10, 1), (10, 2))
    ]
    assert sum(e[0] == "setup" for e in log) == 6
    assert "20/20" in capsys.readouterr().err  # the bar ends full, as for seeds (1, 10)


def test_a_target_reads_its_bound_either_way_and_nothing_unmeasured():
    at_least = Target("a", "aqrr bench", "a ratio", 2.0, "x")
    at_most = Target("b", "aqrr bench", "a share", 0.05, "%", at_most=True)
    assert [at_least.met(v) for v in (1.99, 2.0, 2.01, None)] == [False, True, True, None]
    assert [at_most.met(v) for v in (0.049, 0.05, 0.051, None)] == [True, True, False, None]
    assert (at_least.bound, at_most.bound) == (">= 2x", "<= 5%")
    assert (at_least.show(14.968), at_most.show(0.0743)) == ("14.97x", "7.4%")
    assert target("env_steps_per_s").bound == ">= 500,000 env-steps/s"


def test_the_targets_have_one_name_each_and_the_verdicts_read_them():
    from aqrr.bench.verdicts import LEARNER_TARGETS

    assert len({t.name for t in TARGETS}) == len(TARGETS)
    assert set(LEARNER_TARGETS) <= set(TARGETS)
    assert [t["target"] for t in target_verdicts(_report_for_targets(), 2)] == [
        t.name for t in LEARNER_TARGETS
    ]


def test_docs_speed_md_shows_the_targets_table():
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "speed.md").read_text()
    table = targets.markdown_table()
    assert table.count("\n") == len(TARGETS) + 1
    assert f"\n{table}\n\n" in page


def test_the_sweep_benchmark_judges_the_speedup_and_each_node_counts_overhead():
    from aqrr.bench.sweep import report, target_verdicts

    share, speedup = target("ray_overhead_share").threshold, target("speedup").threshold
    median = {n: {"ray_overhead_share": share * f} for n, f in ((1, BELOW), (2, ABOVE))}
    verdicts = target_verdicts(median, speedup * BELOW)
    assert [(v["target"], v["nodes"], v["met"]) for v in verdicts] == [
        ("speedup", 2, False),
        ("ray_overhead_share", 1, True),
        ("ray_overhead_share", 2, False),
    ]
    run = {"cell_own_s": [1.0], "parts_s": {"connect": 0.5}}
    stats = {
        k: 1.0 for k in ("cluster_start_s", "sweep_wall_s", "cells_per_hour", "ray_overhead_s", "packing_s")
    }
    result = {
        "setup": {"cells": 1, "seeds": 1, "episodes": 1, "variant": "aqrr", "scenario": "random", "maps": 1},
        "machine": {"cpu": "cpu", "cores": 2, "load_before": [0.0], "load_after": [0.0]},
        "median": {
            n: stats | {"ray_overhead_share": m["ray_overhead_share"], "ray_floor_s": 1.0}
            for n, m in median.items()
        },
        "runs": {1: [run], 2: [run]},
        "speedup": speedup * BELOW,
        "targets": verdicts,
    }
    text = report(result)
    assert f"  speedup >= {speedup:g}x, 2 nodes: {speedup * BELOW:.2f}x MISSED" in text
    assert f"  ray_overhead_share <= {share:.0%}, 1 node: {share * BELOW:.1%} met" in text
