"""`aqrr bench`: throughput of the learner, measured, never asserted in a test.

An agent-update is one env step plus one gradient step on a batch of 128, for one seed. The learner is timed
through `aqrr.learning.training.train` itself (fixed scenario, from a fresh start), so the figure includes the
env, replay, acting and the masked lockstep; the warm-up steps before `learning_starts` are excluded by timing
only the steps after every seed has started learning.

This module runs the measurements in their order and prints what they give; the timings themselves are in
`timers`, the FLOP count in `flops`, the host checks and the verdicts in `verdicts`, the targets in `targets`.
The steps call the timers by the names imported here, so a test that fakes a timer replaces it in this module.
"""

from __future__ import annotations

import json
import statistics
import sys
from dataclasses import dataclass

import torch

from aqrr.bench.flops import update_flops
from aqrr.bench.targets import target
from aqrr.bench.timers import (
    gradient_step_rate,
    learner_timer,
    matmul_profile,
    matmul_reference,
    sb3_timer,
)
from aqrr.bench.verdicts import host_drift_warning, shared_cores_warning, target_verdicts
from aqrr.learning.variants import preset
from aqrr.study.machine import machine_info

Row = tuple[str, int, int]
"""A learner row's key: (preset, E seeds, worker processes)."""


def machine() -> str:
    m = machine_info()
    return (
        f"{m['cpu']}, {m['cores']} cores, torch {m['torch']} ({m['torch_threads']} threads, "
        f"MKL_CBWR={m['mkl_cbwr']})"
    )


@dataclass(frozen=True)
class _Plan:
    """What one run measures, fixed before the first timing."""

    quick: bool
    device: str
    seeds: tuple[int, ...]
    counts: list[int]  # worker counts: 1, and --workers
    threads: dict[int, int]  # the matmul reference's threads for each worker count
    rounds: int
    rows: list[Row]

    @property
    def has_e100(self) -> bool:
        return 100 in self.seeds

    def row_steps(self, E: int) -> int:
        steps = {1: 200, 10: 100, 100: 30} if self.quick else {1: 3000, 10: 1500, 100: 400}
        return steps.get(E, 200 if self.quick else 1000)

    @property
    def reference_repeats(self) -> int:
        # --quick: 40 calls per timing, not 200, about a second per reference instead of five (four of them).
        return 40 if self.quick else 200

    def measurements(self) -> int:
        """How many timings the progress bar ticks for, SB3's rounds included."""
        # E = 100: the gradient step alone, each preset at each worker count; on the CPU a profile per preset.
        step_alone = 2 * len(self.counts) + 2 * (self.device == "cpu") if self.has_e100 else 0
        return (
            2 * len(self.counts)  # the references, at the start and the end
            + len(self.rows)  # each row's setup, with its one timing for E other than 1 and 100
            + self.rounds * (sum(E in (1, 100) for _, E, _ in self.rows) + 1)  # the rounds, SB3 included
            + step_alone
            + 1  # the vector env
        )


def _plan(quick: bool, device: str, seeds, workers: int) -> _Plan:
    counts = sorted({1, workers})
    # The reference gets as many threads as the measured processes use together: train gives each of w
    # workers torch.get_num_threads() // w threads, at least one.
    threads = {w: w * max(1, torch.get_num_threads() // w) for w in counts}
    # The targets' rows (E = 1 and 100) and SB3 are timed three times each, in interleaved rounds, and
    # their medians kept: a host that slows down or speeds up during the run then moves the numerator and
    # the denominator of each target's ratio alike. The other rows are timed once.
    rounds = 1 if quick else 3
    rows = [  # an E given twice is measured once
        (name, E, w)
        for name in ("ddqn", "aqrr")
        for E in dict.fromkeys(seeds)
        for w in sorted({min(w, E) for w in counts})
    ]
    return _Plan(quick, device, seeds, counts, threads, rounds, rows)


@dataclass
class _Measured:
    """Everything timed, before the ratios and the verdicts are read off it."""

    start: dict[int, float]  # the matmul references at the start, by worker count
    end: dict[int, float]  # and at the end
    results: list[dict]  # the learner rows
    step_only: list[dict]  # the gradient step alone
    env: dict
    sb3_rates: list[float]  # one per round; empty without stable-baselines3

    @property
    def reference(self) -> dict[int, float]:
        # The higher of the two: a reference slowed by load would flatter the utilisation.
        return {w: max(self.start[w], self.end[w]) for w in self.start}

    @property
    def sb3(self) -> float | None:
        return statistics.median(self.sb3_rates) if self.sb3_rates else None


def _references(plan: _Plan, bar) -> dict[int, float]:
    refs = {}
    for w in plan.counts:
        bar.set_postfix_str(f"matmul reference, {plan.threads[w]} thread(s)")
        refs[w] = matmul_reference(threads=plan.threads[w], repeats=plan.reference_repeats)
        bar.update()
    return refs


def _set_up_rows(plan: _Plan, bar) -> tuple[dict, dict[Row, list]]:
    """Each row's timer, set up in the rows' order. The rows the rounds time are kept for them; the others
    are timed once, right away. Returns (the rounds' timers, the timings so far), both keyed by row, the
    timings in the results' order."""
    timers, timings = {}, {}
    for name, E, w in plan.rows:
        bar.set_postfix_str(f"{name} E={E} workers={w}")
        timings[name, E, w] = []
        timer = learner_timer(
            name,
            E,
            plan.row_steps(E),
            plan.device,
            learning_starts=150 if plan.quick else None,
            settle=20 if plan.quick else 200,  # each settle step is paid twice: warm and timed runs
            workers=w,
        )
        if E in (1, 100):
            timers[name, E, w] = timer
        else:
            timings[name, E, w].append(timer())
        bar.update()
    return timers, timings


def _time_rounds(plan: _Plan, bar, timers: dict, timings: dict[Row, list]) -> list[float]:
    """The interleaved rounds: each of `timers` once per round, then SB3. Appends to `timings`; returns SB3's
    rates, none when it is not installed."""
    bar.set_postfix_str("SB3 DQN setup")
    time_sb3 = sb3_timer(200 if plan.quick else 2000)
    if time_sb3 is None:
        bar.total -= plan.rounds
    sb3_rates = []
    for i in range(plan.rounds):
        for (name, E, w), timer in timers.items():
            bar.set_postfix_str(f"round {i + 1}/{plan.rounds}: {name} E={E} workers={w}")
            timings[name, E, w].append(timer())
            bar.update()
        if time_sb3 is not None:
            bar.set_postfix_str(f"round {i + 1}/{plan.rounds}: SB3 DQN")
            sb3_rates.append(time_sb3())
            bar.update()
    return sb3_rates


def _row_results(timings: dict[Row, list]) -> list[dict]:
    return [
        {
            "preset": name,
            "seeds": E,
            "workers": w,
            "agent_updates_per_s": statistics.median(r for r, _ in runs),
            "agent_updates_per_s_all": [r for r, _ in runs],
            "target_cache_rows_per_update": runs[-1][1],
        }
        for (name, E, w), runs in timings.items()
    ]


def _time_gradient_step_alone(plan: _Plan, bar) -> list[dict]:
    """The gradient step alone at E = 100, as a bound on the loop: with w processes, w × its rate on E / w
    seeds each (two cores scaling perfectly)."""
    step_only = []
    if not plan.has_e100:
        return step_only
    for name in ("ddqn", "aqrr"):
        for w in plan.counts:
            bar.set_postfix_str(f"{name} gradient step alone, E={100 // w}")
            rate, cache_rows = gradient_step_rate(name, 100 // w, 3 if plan.quick else 20, plan.device)
            bar.update()
            step_only.append(
                {
                    "preset": name,
                    "seeds": 100,
                    "workers": w,
                    "gradient_steps_per_s": w * rate,
                    "target_cache_rows_per_update": cache_rows,
                }
            )
    return step_only


def _time_env(plan: _Plan, bar) -> dict:
    from aqrr.bench.env import benchmark_env

    bar.set_postfix_str("vector env")
    env = benchmark_env(num_envs=100, scenario="random", steps=200 if plan.quick else 2000, repeats=5)
    bar.update()
    return env


def _gradient_step_utilisation(plan: _Plan, bar, step_only: list[dict], reference: dict[int, float]) -> None:
    """Each gradient-step row's FLOP utilisation and, on the CPU in one process, where its time goes: its
    batched matmuls' share, and their rate inside it (a profile each, so this ticks the bar)."""
    for c in step_only:
        flops = update_flops(preset(c["preset"]), acting=False, cache_rows=c["target_cache_rows_per_update"])
        c["flop_utilization"] = c["gradient_steps_per_s"] * flops / reference[c["workers"]]
        if plan.device == "cpu" and c["workers"] == 1:
            bar.set_postfix_str(f"{c['preset']} gradient step's matmul profile")
            prof = matmul_profile(c["preset"], c["seeds"], 2 if plan.quick else 20)
            bar.update()
            c["matmul_share_of_step"] = prof["bmm_s_per_step"] / prof["ops_s_per_step"]
            c["matmul_flop_utilization"] = prof["bmm_flops_per_step"] / prof["bmm_s_per_step"] / reference[1]


def _measure(plan: _Plan, bar) -> _Measured:
    """Every timing, in the order the progress bar counts them."""
    start = _references(plan, bar)
    timers, timings = _set_up_rows(plan, bar)
    sb3_rates = _time_rounds(plan, bar, timers, timings)
    step_only = _time_gradient_step_alone(plan, bar)
    env = _time_env(plan, bar)
    end = _references(plan, bar)
    measured = _Measured(start, end, _row_results(timings), step_only, env, sb3_rates)
    _gradient_step_utilisation(plan, bar, step_only, measured.reference)
    return measured


def _row_utilisation(results: list[dict], reference: dict[int, float]) -> None:
    for r in results:
        r["flops_per_update"] = update_flops(
            preset(r["preset"]), cache_rows=r["target_cache_rows_per_update"]
        )
        r["flop_utilization"] = r["agent_updates_per_s"] * r["flops_per_update"] / reference[r["workers"]]


def _report(plan: _Plan, m: _Measured, shared: bool, drift: bool) -> dict:
    threads, reference = plan.threads, m.reference
    return {
        "machine": machine(),
        "device": plan.device,
        "matmul_reference_flops": reference[1],
        "matmul_reference_flops_by_threads": {str(threads[w]): v for w, v in reference.items()},
        "matmul_reference_flops_at_start_and_end": {
            when: {str(threads[w]): v for w, v in refs.items()}
            for when, refs in (("start", m.start), ("end", m.end))
        },
        "cores_look_shared": shared,
        "host_speed_changed": drift,
        "results": m.results,
        "gradient_step_only": m.step_only,
        "env_steps_per_s": m.env,
        "sb3_env_steps_per_s": m.sb3,
        "sb3_env_steps_per_s_all": m.sb3_rates,
    }


def _add_ratios(report: dict, plan: _Plan, m: _Measured) -> None:
    """aqrr at E = 100 over its own E = 1 loop and over SB3, for each worker count: the medians' ratio, for
    the loop and for the gradient step alone, and each round's own ratio with their median."""
    by = {(r["preset"], r["seeds"], r["workers"]): r["agent_updates_per_s"] for r in m.results}
    step_by = {(c["preset"], c["workers"]): c["gradient_steps_per_s"] for c in m.step_only}
    rounds_by = {(r["preset"], r["seeds"], r["workers"]): r["agent_updates_per_s_all"] for r in m.results}
    e1, e1_rounds, sb3 = by.get(("aqrr", 1, 1)), rounds_by.get(("aqrr", 1, 1)), m.sb3
    for w in plan.counts:
        suffix = "" if w == 1 else f"_workers{w}"
        for kind, rate in (("", by.get(("aqrr", 100, w))), ("_gradient_step_only", step_by.get(("aqrr", w)))):
            if rate is not None and e1:
                report[f"aqrr_e100{suffix}{kind}_over_e1"] = rate / e1
            if rate is not None and sb3:
                report[f"aqrr_e100{suffix}{kind}_over_sb3"] = rate / sb3
        # Each round's own ratios: its two rows (and SB3) were timed minutes apart, not a whole run apart,
        # so their spread shows how far the host moved the medians' ratio. Their median keeps that pairing,
        # which the medians' ratio loses when the two medians come from different rounds.
        e100_rounds = rounds_by.get(("aqrr", 100, w))
        for other, other_rounds in (("e1", e1_rounds), ("sb3", m.sb3_rates)):
            if e100_rounds and other_rounds:
                ratios = [a / b for a, b in zip(e100_rounds, other_rounds, strict=True)]
                report[f"aqrr_e100{suffix}_over_{other}_by_round"] = ratios
                report[f"aqrr_e100{suffix}_over_{other}_median_of_rounds"] = statistics.median(ratios)


def run_bench(
    quick: bool = False,
    as_json: bool = False,
    device: str = "cpu",
    seeds=(1, 10, 100),
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """The whole benchmark. E > 1 is measured in one process, then with `workers` processes; each FLOP
    utilisation is against the matmul reference with as many threads as the measured processes use
    together (with --threads 1: one, and one per worker). `progress`: a bar on stderr, one tick per
    measurement, updated only between them."""
    from tqdm import tqdm

    from aqrr.learning.config import check_device

    check_device(device)
    plan = _plan(quick, device, seeds, workers)
    bar = tqdm(
        total=plan.measurements(), desc="aqrr bench", unit="timing", disable=not progress, file=sys.stderr
    )
    m = _measure(plan, bar)
    bar.close()  # before anything is printed
    _row_utilisation(m.results, m.reference)
    # Either measurement scaling poorly says the cores were shared for part of the run.
    shared = shared_cores_warning(m.start, plan.threads) or shared_cores_warning(m.end, plan.threads)
    drift = host_drift_warning(m.start, m.end, plan.threads)
    report = _report(plan, m, shared is not None, drift is not None)
    _add_ratios(report, plan, m)
    if plan.has_e100:
        report["targets"] = target_verdicts(report, max(plan.counts), quick)
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        _print_text(report, plan, m)
    for warning in (shared, drift):
        if warning is not None:
            print(warning, file=sys.stderr)  # stderr: --json's stdout stays one JSON document
    return report


def _print_text(report: dict, plan: _Plan, m: _Measured) -> None:
    for r in m.results:
        print(
            f"{r['preset']:5s} E={r['seeds']:<4d} workers={r['workers']}  "
            f"{r['agent_updates_per_s']:12,.0f} agent-updates/s   "
            f"FLOP utilisation {r['flop_utilization']:.1%}"
        )
    sb3_text = "not installed" if m.sb3 is None else f"{m.sb3:,.0f} env-steps/s"
    refs = ", ".join(
        f"{m.reference[w] / 1e9:.1f} GFLOP/s ({n} thread{'s' * (n > 1)})" for w, n in plan.threads.items()
    )
    env, env_target = m.env["env_steps_per_s"], target("env_steps_per_s")
    print(
        f"matmul reference: {refs}; vector env (N=100, random): {env_target.show(env)} "
        f"({env_target.name} {env_target.bound}: {'met' if env_target.met(env) else 'MISSED'}); "
        f"SB3 DQN: {sb3_text}"
    )
    for c in m.step_only:
        print(
            f"{c['preset']:5s} E={c['seeds']:<4d} workers={c['workers']}  "
            f"{c['gradient_steps_per_s']:12,.0f} gradient steps/s alone   "
            f"FLOP utilisation {c['flop_utilization']:.1%}"
        )
        if "matmul_share_of_step" in c:
            print(
                f"      its batched matmuls: {c['matmul_share_of_step']:.0%} of its time, at "
                f"{c['matmul_flop_utilization']:.0%} of the matmul reference"
            )
    for k, v in report.items():
        if k.startswith("aqrr_e100"):  # two decimals: with one, 14.97x would print as 15.0x, the target met
            print(f"{k}: {', '.join(f'{x:.2f}x' for x in v) if isinstance(v, list) else f'{v:.2f}x'}")
    if "targets" in report:
        _print_targets(report["targets"], max(plan.counts), plan.quick)
    print(f"machine: {report['machine']}")


def _print_targets(verdicts: list[dict], workers: int, quick: bool) -> None:
    print(f"targets (docs/speed.md), aqrr at E = 100 with {workers} worker{'s' * (workers > 1)}:")
    for v in verdicts:
        print(_verdict_line(v))
    if quick:
        print("  (not to be counted: --quick is a sanity check, not a measurement)")
    elif not verdicts[0]["counted"]:
        print("  (not to be counted: see the warning below)")


def _verdict_line(v: dict) -> str:
    t = target(v["target"])
    if v["value"] is None:
        return f"  {t.name} {t.bound}: not measured"
    text = f"  {t.name} {t.bound}: {t.show(v['value'])} {'met' if v['met'] else 'MISSED'}"
    if v["median_of_rounds"] is not None:
        text += (
            f"; by the rounds' median {t.show(v['median_of_rounds'])} "
            f"{'met' if v['met_by_median_of_rounds'] else 'MISSED'}"
        )
    return text
