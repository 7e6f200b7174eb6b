"""`aqrr bench`: throughput of the learner, measured, never asserted in a test.

An agent-update is one env step plus one gradient step on a batch of 128, for one seed. The learner is timed
through `aqrr.learning.learner.train` itself (fixed scenario, from a fresh start), so the figure includes the env,
replay, acting and the masked lockstep; the warm-up steps before `learning_starts` are excluded by timing
only the steps after every seed has started learning.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from aqrr.learning.nets import flops_per_forward
from aqrr.learning.variants import preset


def machine_info() -> dict:
    """The machine a stage ran on, without naming the host."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        # MKL's code branch for torch's CPU matmuls: `import aqrr` sets AVX2 (docs/learner.md).
        "mkl_cbwr": os.environ.get("MKL_CBWR") or "MKL's default",
    }


def machine() -> str:
    m = machine_info()
    return (
        f"{m['cpu']}, {m['cores']} cores, torch {m['torch']} ({m['torch_threads']} threads, "
        f"MKL_CBWR={m['mkl_cbwr']})"
    )


def update_flops(
    cfg, obs_dim: int = 10, n_actions: int = 5, acting: bool = True, cache_rows: float | None = None
) -> int:
    """FLOPs of one agent-update for one seed: act (1 row; left out with acting=False, for the gradient step
    alone), online forward on s with its backward, online forward on s' (the double-Q argmax), and the K
    target snapshots' passes. The backward counts the weight gradients and the input gradients of every
    layer but the first (obs needs none).

    Without the target cache the snapshots run on the batch's s' (K passes of B rows). With it they run on
    what the cache evaluated instead, `cache_rows` net-rows per update as the learner counted them
    (Learner.cache_rows): how many depends on how full replay was, so it is measured, not assumed."""
    sizes = (obs_dim, *cfg.hidden, n_actions)
    B = cfg.batch_size
    fwd = flops_per_forward(sizes, B)
    backward = 2 * fwd - 2 * B * sizes[0] * sizes[1]
    if cfg.target_cache:
        if cache_rows is None:
            raise ValueError("with the target cache, pass the measured cache_rows per update")
        targets = flops_per_forward(sizes, 1) * cache_rows
    else:
        targets = cfg.avg_k * fwd
    return round(flops_per_forward(sizes, 1) * acting + fwd + backward + fwd + targets)


def matmul_reference(
    E: int = 100, B: int = 128, width: int = 64, repeats: int = 200, threads: int | None = None
) -> float:
    """FLOP/s of torch.bmm at the learner's own shape ([E, B, 64] @ [E, 64, 64]) with `threads` torch threads
    (None: as set): the attainable rate, so the fastest of five timings (other load on a shared machine only
    ever slows a timing down)."""
    if threads is not None:
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return matmul_reference(E, B, width, repeats)
        finally:
            torch.set_num_threads(before)
    a, b = torch.randn(E, B, width), torch.randn(E, width, width)
    times = _timings(lambda: torch.bmm(a, b), warm=20, repeats=repeats)
    return 2 * E * B * width * width * repeats / min(times)


def _timings(step, warm: int, repeats: int) -> list[float]:
    """Seconds for `repeats` calls of `step`, timed five times, after `warm` untimed calls."""
    for _ in range(warm):
        step()
    times = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(repeats):
            out = step()
        if torch.is_tensor(out):
            float(out.sum())  # waits for the device
        times.append(time.perf_counter() - t)
    return times


def learner_timer(
    name: str,
    E: int,
    steps: int,
    device: str = "cpu",
    learning_starts: int | None = None,
    settle: int = 200,
    workers: int = 1,
):
    """A function that times `train` once for preset `name` with E seeds, over `steps` lockstep steps after
    warm-up, and returns (agent-updates/s, target-cache net-rows per update): two runs from the same start,
    one `steps` longer; their difference is timed (runs are deterministic), so start-up and warm-up
    cancel."""
    from aqrr.learning.learner import train

    cfg = preset(name)
    if learning_starts is not None:
        cfg = cfg.replace(learning_starts=learning_starts)
    # `settle` steps past learning_starts: every seed is learning (redistribution stores at episode end).
    warm = cfg.learning_starts + settle
    seeds = list(range(E))
    # A throwaway run first. In one process it pays the once-per-process costs (loading the compiled env
    # kernels, torch's first calls), which would otherwise fall in the shorter run only and flatter the
    # difference (by about 40% for a fresh process at E = 50). With workers it starts the worker server;
    # both timed runs then start fresh workers, whose start-up costs cancel.
    train(cfg, seeds, "fixed", device=device, progress=False, max_steps=20, workers=workers)

    def time_once() -> tuple[float, float]:
        t = time.perf_counter()
        r_warm = train(cfg, seeds, "fixed", device=device, progress=False, max_steps=warm, workers=workers)
        t_warm = time.perf_counter() - t
        t = time.perf_counter()
        r_all = train(
            cfg, seeds, "fixed", device=device, progress=False, max_steps=warm + steps, workers=workers
        )
        t_all = time.perf_counter() - t
        updates = r_all.metrics["gradient_steps"] - r_warm.metrics["gradient_steps"]
        cache_rows = r_all.metrics["target_cache_rows"] - r_warm.metrics["target_cache_rows"]
        return updates / max(t_all - t_warm, 1e-9), cache_rows / max(updates, 1)

    return time_once


def _fixed_batch_learner(name: str, E: int, device: str, replay_fill: int):
    """A Learner for preset `name` with E seeds, all K snapshots in use and replay holding `replay_fill`
    transitions per seed (for the target cache's refresh to cover), and one fixed batch as sampling would
    give it; for timing `Learner.learn` alone."""
    from aqrr.learning.learner import Learner
    from aqrr.learning.replay import with_states

    cfg = preset(name)
    learner = Learner(cfg, list(range(E)), obs_dim=10, n_actions=5, device=device)
    learner.snap_count.fill_(cfg.avg_k)
    for ring in learner.replay.pools:
        ring.size[:] = min(replay_fill, ring.capacity)
    g = torch.Generator().manual_seed(0)
    B = cfg.batch_size
    batch = {
        "obs": torch.rand(E, B, 10, generator=g),
        "next_obs": torch.rand(E, B, 10, generator=g),
        "action": torch.randint(0, 5, (E, B), generator=g),
        "reward": torch.rand(E, B, generator=g),
        "discount": torch.full((E, B), cfg.gamma),
    }
    if cfg.selection == "classified":  # half of each batch from the obstacle pool
        batch["from_obstacle_pool"] = (torch.arange(B) < B // 2).expand(E, B)
    if cfg.target_cache:  # as sampled from the cache
        batch["next_q"] = learner.snapshot_q(batch["next_obs"]).transpose(1, 2)
    batch = {k: v.to(device) for k, v in with_states(batch).items()}  # states: as Ring.gather makes them
    return learner, batch, torch.ones(E, dtype=torch.bool, device=device)


def gradient_step_rate(
    name: str, E: int, steps: int, device: str = "cpu", replay_fill: int = 1000
) -> tuple[float, float]:
    """(gradient steps/s summed over seeds, target-cache net-rows per step) of `Learner.learn` alone for
    preset `name` with E seeds (target passes, loss, gradient, Adam, target sync and the cache's refresh at
    a sync) on one fixed batch, with all K snapshots in use: what `learner_timer` would time if the env,
    acting, storing and replay sampling cost nothing. Replay holds `replay_fill` transitions per seed, for
    the cache's refresh to cover: about what it holds during learner_timer's timed steps. The median of
    five timings of `steps` steps each."""
    learner, batch, active = _fixed_batch_learner(name, E, device, replay_fill)
    times = _timings(lambda: learner.learn(active, batch), warm=3, repeats=steps)
    return E * steps / sorted(times)[2], learner.cache_rows / (E * (3 + 5 * steps))


@contextlib.contextmanager
def _quiet_native_stderr():
    """Send file descriptor 2 to /dev/null: torch's profiler (kineto) writes "USDT: profiler_start" lines to
    stderr from C++ on every window, with no setting to turn them off. An error raised inside still reaches
    the caller, and is printed after stderr is back."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def matmul_profile(name: str, E: int, steps: int, replay_fill: int = 1000) -> dict:
    """Where `Learner.learn`'s time goes, on the CPU, by torch's profiler on the fixed batch of
    `gradient_step_rate`: the seconds per step spent in its batched matmuls (aten::bmm and aten::baddbmm)
    and in all of its ops, each the median of five windows of `steps` steps, and the FLOPs per step of those
    matmuls as their shapes say (2·n·m·k·p each; the first layer's ones column included, since bmm computes
    it). The profiler adds a little to every op, so the matmuls' share of the step is a slight
    underestimate; their rate is what they ran at inside the step, caches and all."""
    from torch.profiler import ProfilerActivity, profile

    learner, batch, active = _fixed_batch_learner(name, E, "cpu", replay_fill)
    for _ in range(3):
        learner.learn(active, batch)
    windows, profiles = [], []
    with _quiet_native_stderr():
        with profile(activities=[ProfilerActivity.CPU]):  # a process's first profile runs slow: discarded
            learner.learn(active, batch)
        for _ in range(5):
            with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
                for _ in range(steps):
                    learner.learn(active, batch)
            profiles.append(prof)
    for prof in profiles:
        bmm_s = bmm_flops = 0.0
        for ev in prof.key_averages(group_by_input_shape=True):
            if ev.key in ("aten::bmm", "aten::baddbmm"):  # baddbmm's first input is the added term
                (n, m, k), (_, _, p) = ev.input_shapes[ev.key == "aten::baddbmm" :][:2]
                bmm_s += ev.self_cpu_time_total / 1e6
                bmm_flops += 2 * n * m * k * p * ev.count
        all_s = sum(ev.self_cpu_time_total for ev in prof.key_averages()) / 1e6
        windows.append((bmm_s / steps, all_s / steps, bmm_flops / steps))
    bmm_s, all_s, flops = (sorted(column)[2] for column in zip(*windows, strict=True))
    return {"bmm_s_per_step": bmm_s, "ops_s_per_step": all_s, "bmm_flops_per_step": flops}


def sb3_timer(steps: int):
    """A function that times `steps` more env-steps of one SB3 DQN, single seed, on the same env, net, batch
    and update frequency, and returns its env-steps/s; None if stable-baselines3 is absent."""
    try:
        import gymnasium as gym
        from stable_baselines3 import DQN
        from stable_baselines3.common.logger import Logger
    except ImportError:
        return None
    cfg = preset("ddqn")
    env = gym.make("aqrr/PathPlanning-v0", scenario="fixed")
    model = DQN(
        "MlpPolicy",
        env,
        learning_rate=cfg.lr,
        buffer_size=cfg.buffer_size,
        learning_starts=cfg.learning_starts,
        batch_size=cfg.batch_size,
        gamma=cfg.gamma,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=cfg.target_sync,
        policy_kwargs={"net_arch": list(cfg.hidden)},
        device="cpu",
        seed=0,
        verbose=0,
    )
    # SB3's default logger makes an empty SB3-<time> folder in the temp dir at every learn(); log nowhere.
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(total_timesteps=cfg.learning_starts + 100)

    def time_once() -> float:
        t = time.perf_counter()
        model.learn(total_timesteps=steps, reset_num_timesteps=False)
        return steps / (time.perf_counter() - t)

    return time_once


SHARED_CORES_SCALING = 0.8
"""Below this fraction of its extra threads (1.6× for two threads over one), the multi-thread matmul reference
says the cores were not all ours: clean runs on the development VM read 1.76–2.26× with two threads, runs
with the host's second core shared 1.30× (docs/speed.md)."""


def shared_cores_warning(reference: dict[int, float], threads: dict[int, int]) -> str | None:
    """A one-line warning when the matmul reference with more threads ran less than SHARED_CORES_SCALING of
    the threads' ratio faster than with the fewest (`reference` and `threads` keyed by worker count, as in
    run_bench), else None. Then the workers' rates are unreliable, and their FLOP utilisation, against a
    reference slowed the same way, flatters them."""
    lo = min(threads)
    for w in sorted(threads):
        ratio, expected = reference[w] / reference[lo], threads[w] / threads[lo]
        if expected > 1 and ratio < SHARED_CORES_SCALING * expected:
            return (
                f"warning: with {threads[w]} threads the matmul reference ran {ratio:.2f}x as fast as with "
                f"{threads[lo]} (below {SHARED_CORES_SCALING * expected:.2f}x): the cores "
                f"look shared with other work, so the {w}-worker figures are unreliable and their FLOP "
                "utilisation reads high"
            )
    return None


HOST_DRIFT_LIMIT = 0.8
"""Below this ratio of the lower to the higher of a reference's start and end measurements, the host's speed
changed during the run: 0.98 and 0.99 in a clean run on the development VM, 0.66 in the run of 18:32 on
2026-12-17, whose host slowed by a third with both cores still scaling (docs/speed.md)."""


def host_drift_warning(start: dict[int, float], end: dict[int, float], threads: dict[int, int]) -> str | None:
    """A one-line warning when a matmul reference read less than HOST_DRIFT_LIMIT at one end of the run of
    what it read at the other (`start`, `end` and `threads` keyed by worker count, as in run_bench), else
    None. Then rows timed at different points of the run do not compare, nor do the ratios between them."""
    for w in sorted(threads):
        ratio = end[w] / start[w]
        if min(ratio, 1 / ratio) < HOST_DRIFT_LIMIT:
            return (
                f"warning: with {threads[w]} thread{'s' * (threads[w] > 1)} the matmul reference ran "
                f"{ratio:.2f}x as fast at the end of the run as at its start (outside "
                f"{HOST_DRIFT_LIMIT:.2f}x to {1 / HOST_DRIFT_LIMIT:.2f}x): the host's speed changed during "
                "the run, so its rows and the ratios between them are unreliable"
            )
    return None


TARGETS = (("over_e1", 15.0), ("over_sb3", 15.0), ("flop_utilization", 0.40))
"""Issue 3's targets for `aqrr` at E = 100: at least 15x its own E = 1 loop, at least 15x SB3 DQN single-seed,
at least 40% FLOP utilisation."""


def target_verdicts(report: dict, workers: int, quick: bool = False) -> list[dict]:
    """Each of TARGETS read off a finished `report` for `aqrr` at E = 100 with `workers` processes: the value
    (the medians' ratio, or the row's FLOP utilisation), for the ratios also the median of the rounds' ratios,
    and whether each reaches the threshold (None where it was not measured, e.g. SB3 not installed). A --quick
    run, or one with `cores_look_shared` or `host_speed_changed` set, is marked not `counted`: the first is a
    sanity check, not a measurement, and the others' rows do not compare."""
    suffix = "" if workers == 1 else f"_workers{workers}"
    row = next(
        (r for r in report["results"] if (r["preset"], r["seeds"], r["workers"]) == ("aqrr", 100, workers)),
        None,
    )
    counted = not (quick or report["cores_look_shared"] or report["host_speed_changed"])
    verdicts = []
    for name, at_least in TARGETS:
        if name == "flop_utilization":
            value, of_rounds = (row["flop_utilization"] if row else None), None
        else:
            value = report.get(f"aqrr_e100{suffix}_{name}")
            of_rounds = report.get(f"aqrr_e100{suffix}_{name}_median_of_rounds")
        verdicts.append(
            {
                "target": name,
                "workers": workers,
                "at_least": at_least,
                "value": value,
                "met": None if value is None else value >= at_least,
                "median_of_rounds": of_rounds,
                "met_by_median_of_rounds": None if of_rounds is None else of_rounds >= at_least,
                "counted": counted,
            }
        )
    return verdicts


def _verdict_line(v: dict) -> str:
    if v["target"] == "flop_utilization":
        what, fmt = f">= {v['at_least']:.0%} FLOP utilisation", "{:.1%}"
    else:
        other = "its own E = 1 loop" if v["target"] == "over_e1" else "SB3 DQN single-seed"
        what, fmt = f">= {v['at_least']:g}x {other}", "{:.2f}x"
    if v["value"] is None:
        return f"  {what}: not measured"
    text = f"  {what}: {fmt.format(v['value'])} {'met' if v['met'] else 'MISSED'}"
    if v["median_of_rounds"] is not None:
        text += (
            f"; by the rounds' median {fmt.format(v['median_of_rounds'])} "
            f"{'met' if v['met_by_median_of_rounds'] else 'MISSED'}"
        )
    return text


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

    from aqrr.commands.envbench import benchmark_env
    from aqrr.learning.config import check_device

    check_device(device)
    steps = {1: 200, 10: 100, 100: 30} if quick else {1: 3000, 10: 1500, 100: 400}
    counts = sorted({1, workers})
    # The reference gets as many threads as the measured processes use together: train gives each of w
    # workers torch.get_num_threads() // w threads, at least one.
    threads = {w: w * max(1, torch.get_num_threads() // w) for w in counts}
    # --quick: 40 calls per timing, not 200, about a second per reference instead of five (four of them).
    ref_repeats = 40 if quick else 200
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
    measurements = (
        2 * len(counts)  # the references, at the start and the end
        + len(rows)  # each row's setup, with its one timing for E other than 1 and 100
        + rounds * (sum(E in (1, 100) for _, E, _ in rows) + 1)  # the rounds, SB3 included
        + (2 * len(counts) + 2 * (device == "cpu") if 100 in seeds else 0)  # gradient step alone, profiles
        + 1  # the vector env
    )
    bar = tqdm(total=measurements, desc="aqrr bench", unit="timing", disable=not progress, file=sys.stderr)
    measuring = bar.set_postfix_str  # names the measurement under way; bar.update() ticks when it is done

    def references() -> dict[int, float]:
        refs = {}
        for w in counts:
            measuring(f"matmul reference, {threads[w]} thread(s)")
            refs[w] = matmul_reference(threads=threads[w], repeats=ref_repeats)
            bar.update()
        return refs

    start = references()
    timers, timings = {}, {}  # both keyed by (preset, E, workers); timings in the results' order
    for name, E, w in rows:
        measuring(f"{name} E={E} workers={w}")
        timings[name, E, w] = []
        timer = learner_timer(
            name,
            E,
            steps.get(E, 200 if quick else 1000),
            device,
            learning_starts=150 if quick else None,
            settle=20 if quick else 200,  # each settle step is paid twice: warm and timed runs
            workers=w,
        )
        if E in (1, 100):
            timers[name, E, w] = timer
        else:
            timings[name, E, w].append(timer())
        bar.update()
    measuring("SB3 DQN setup")
    time_sb3 = sb3_timer(200 if quick else 2000)
    if time_sb3 is None:
        bar.total -= rounds
    sb3_rates = []
    for i in range(rounds):
        for (name, E, w), timer in timers.items():
            measuring(f"round {i + 1}/{rounds}: {name} E={E} workers={w}")
            timings[name, E, w].append(timer())
            bar.update()
        if time_sb3 is not None:
            measuring(f"round {i + 1}/{rounds}: SB3 DQN")
            sb3_rates.append(time_sb3())
            bar.update()
    results = []
    for (name, E, w), runs in timings.items():
        results.append(
            {
                "preset": name,
                "seeds": E,
                "workers": w,
                "agent_updates_per_s": statistics.median(r for r, _ in runs),
                "agent_updates_per_s_all": [r for r, _ in runs],
                "target_cache_rows_per_update": runs[-1][1],
            }
        )
    # The gradient step alone, as a bound on the loop: with w processes, w × its rate on E / w seeds each
    # (two cores scaling perfectly).
    step_only = []
    if 100 in seeds:
        for name in ("ddqn", "aqrr"):
            for w in counts:
                measuring(f"{name} gradient step alone, E={100 // w}")
                rate, cache_rows = gradient_step_rate(name, 100 // w, 3 if quick else 20, device)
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
    measuring("vector env")
    env = benchmark_env(num_envs=100, scenario="random", steps=200 if quick else 2000, repeats=5)
    bar.update()
    # Measured again at the end, keeping the higher: a reference slowed by load would flatter the utilisation.
    end = references()
    reference = {w: max(start[w], end[w]) for w in counts}
    for c in step_only:
        flops = update_flops(preset(c["preset"]), acting=False, cache_rows=c["target_cache_rows_per_update"])
        c["flop_utilization"] = c["gradient_steps_per_s"] * flops / reference[c["workers"]]
        if device == "cpu" and c["workers"] == 1:
            # Where the step's time goes: its batched matmuls' share, and their rate inside it.
            measuring(f"{c['preset']} gradient step's matmul profile")
            prof = matmul_profile(c["preset"], c["seeds"], 2 if quick else 20)
            bar.update()
            c["matmul_share_of_step"] = prof["bmm_s_per_step"] / prof["ops_s_per_step"]
            c["matmul_flop_utilization"] = prof["bmm_flops_per_step"] / prof["bmm_s_per_step"] / reference[1]
    bar.close()  # before anything is printed
    for r in results:
        r["flops_per_update"] = update_flops(
            preset(r["preset"]), cache_rows=r["target_cache_rows_per_update"]
        )
        r["flop_utilization"] = r["agent_updates_per_s"] * r["flops_per_update"] / reference[r["workers"]]
        if not as_json:
            print(
                f"{r['preset']:5s} E={r['seeds']:<4d} workers={r['workers']}  "
                f"{r['agent_updates_per_s']:12,.0f} agent-updates/s   "
                f"FLOP utilisation {r['flop_utilization']:.1%}"
            )
    sb3 = statistics.median(sb3_rates) if sb3_rates else None
    # Either measurement scaling poorly says the cores were shared for part of the run.
    shared = shared_cores_warning(start, threads) or shared_cores_warning(end, threads)
    drift = host_drift_warning(start, end, threads)
    report = {
        "machine": machine(),
        "device": device,
        "matmul_reference_flops": reference[1],
        "matmul_reference_flops_by_threads": {str(threads[w]): v for w, v in reference.items()},
        "matmul_reference_flops_at_start_and_end": {
            when: {str(threads[w]): v for w, v in refs.items()}
            for when, refs in (("start", start), ("end", end))
        },
        "cores_look_shared": shared is not None,
        "host_speed_changed": drift is not None,
        "results": results,
        "gradient_step_only": step_only,
        "env_steps_per_s": env,
        "sb3_env_steps_per_s": sb3,
        "sb3_env_steps_per_s_all": sb3_rates,
    }
    by = {(r["preset"], r["seeds"], r["workers"]): r["agent_updates_per_s"] for r in results}
    step_by = {(c["preset"], c["workers"]): c["gradient_steps_per_s"] for c in step_only}
    rounds_by = {(r["preset"], r["seeds"], r["workers"]): r["agent_updates_per_s_all"] for r in results}
    e1, e1_rounds = by.get(("aqrr", 1, 1)), rounds_by.get(("aqrr", 1, 1))
    for w in counts:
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
        for other, other_rounds in (("e1", e1_rounds), ("sb3", sb3_rates)):
            if e100_rounds and other_rounds:
                ratios = [a / b for a, b in zip(e100_rounds, other_rounds, strict=True)]
                report[f"aqrr_e100{suffix}_over_{other}_by_round"] = ratios
                report[f"aqrr_e100{suffix}_over_{other}_median_of_rounds"] = statistics.median(ratios)
    if 100 in seeds:
        report["targets"] = target_verdicts(report, max(counts), quick)
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        sb3_text = "not installed" if sb3 is None else f"{sb3:,.0f} env-steps/s"
        refs = ", ".join(
            f"{reference[w] / 1e9:.1f} GFLOP/s ({n} thread{'s' * (n > 1)})" for w, n in threads.items()
        )
        print(
            f"matmul reference: {refs}; vector env (N=100, random): "
            f"{env['env_steps_per_s']:,.0f} env-steps/s; SB3 DQN: {sb3_text}"
        )
        for c in step_only:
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
            if k.startswith("aqrr_e100"):  # two decimals: with one, 14.97x printed as 15.0x, the target met
                print(f"{k}: {', '.join(f'{x:.2f}x' for x in v) if isinstance(v, list) else f'{v:.2f}x'}")
        if "targets" in report:
            w = max(counts)
            print(f"issue 3's targets, aqrr at E = 100 with {w} worker{'s' * (w > 1)}:")
            for v in report["targets"]:
                print(_verdict_line(v))
            if quick:
                print("  (not to be counted: --quick is a sanity check, not a measurement)")
            elif not report["targets"][0]["counted"]:
                print("  (not to be counted: see the warning below)")
        print(f"machine: {report['machine']}")
    for warning in (shared, drift):
        if warning is not None:
            print(warning, file=sys.stderr)  # stderr: --json's stdout stays one JSON document
    return report
