"""`aqrr train | evaluate | sweep | bench | cartpole`: the command line over the Python API."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from aqrr.errors import ConfigError
from aqrr.learning.variants import PRESETS, preset


class _Parser(argparse.ArgumentParser):
    """Bad input gets one line (what is wrong, what is allowed) and exit code 2, not a usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def _override(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    return key, value


def _parse_overrides(cfg, pairs, given: dict | None = None):
    """`cfg` with --set FIELD=VALUE pairs read by Config.parse_value. A field set twice, by two --set or by
    a --set and a flag (`given`: field -> how the flag spelled it), is refused: neither may win silently."""
    given = dict(given or {})
    values = {}
    for key, value in pairs:
        if key in given:
            raise ConfigError(
                f"{key} is given twice, as {given[key]} and as --set {key}={value}; give it once"
            )
        given[key] = f"--set {key}={value}"
        values[key] = value
    return cfg.with_values(values)


def _scenarios() -> str:
    from aqrr.world.scenarios import SCENARIOS

    return ", ".join(SCENARIOS)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="aqrr",
        description="AQRR-DDQN reproduction: train the DDQN family as a batch of seeds, evaluate greedily, "
        "run grids on Ray, benchmark, solve CartPole-v1. Variants: "
        + ", ".join(PRESETS)
        + f"; scenarios: {_scenarios()}. See README.md.",
    )
    parser.add_argument(
        "--threads",
        type=_positive,
        default=None,
        help="torch CPU threads (default: torch's; 1 is best on a shared 2-core box). cartpole ignores it: "
        "each of its workers runs one thread, as its documented results were measured",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def _add_train(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train one variant on one scenario, all seeds at once",
        description="Train --seeds N seeds of one variant in lockstep into the run directory --out. "
        "--set FIELD=VALUE overrides a config field (once each); --workers splits the seeds over processes "
        "and --resume continues a killed run, with the same result either way. See README.md and "
        "docs/learner.md.",
    )
    p.add_argument("--variant", default="aqrr", help=f"preset: {', '.join(PRESETS)} (default aqrr)")
    p.add_argument("--scenario", default="fixed", help=f"{_scenarios()} (default fixed)")
    p.add_argument(
        "--seeds", type=_positive, default=1, help="number of seeds, from --seed-offset on (default 1)"
    )
    p.add_argument("--seed-offset", type=int, default=0, help="first seed (default 0)")
    p.add_argument(
        "--episodes", type=_positive, default=None, help="episodes per seed (default: the preset's, 100)"
    )
    p.add_argument("--out", required=True, type=Path, help="run directory")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the checkpoint(s) in --out if there are any (same --workers as before)",
    )
    p.add_argument(
        "--keep-checkpoint",
        action="store_true",
        help="keep the checkpoint(s) of a finished run (by default removed: there is nothing left to resume)",
    )
    p.add_argument(
        "--workers",
        type=_positive,
        default=1,
        help="processes to split the seeds over, e.g. one per core (default 1); same result for any N",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        type=_override,
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field, e.g. --set gamma=0.9 (repeatable)",
    )
    p.add_argument(
        "--trace-seeds",
        type=int,
        nargs="*",
        default=[0],
        help="seeds whose trajectories are kept (default 0)",
    )
    p.add_argument(
        "--trace-episodes",
        type=int,
        nargs="*",
        default=None,
        help="episodes whose trajectories are kept (default: first, quarter, half, last)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_train)


def _add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="greedy evaluation of a trained run",
        description="Run every seed's greedy policy of a run on its scenario's map, or on held-out maps "
        "(never training maps) of a scenario that draws them. Prints a summary; --out writes the "
        "per-(seed, map) table as CSV or parquet. See README.md.",
    )
    p.add_argument("run", type=Path, help="run directory written by `aqrr train`")
    p.add_argument("--scenario", default=None, help=f"{_scenarios()} (default: the run's)")
    p.add_argument(
        "--maps",
        type=_positive,
        default=None,
        help="held-out maps, for a scenario that draws maps only (default 100)",
    )
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--out", type=Path, default=None, help="write the table here (.csv or .parquet)")
    p.set_defaults(handler=_evaluate)


def _add_sweep(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="a SPEC's grid of trainings as Ray tasks, on this machine or a cluster",
        description="Run every cell of SPEC (a YAML grid of trainings) as `aqrr train` + `aqrr evaluate` "
        "into DIR/<name>/ on Ray, cells that may share a batch as one population per task. A rerun "
        "keeps finished cells, resumes interrupted ones, retrains changed ones. Exit code 0: all "
        "finished, 1: a cell failed, 2: bad input. "
        "See docs/sweep.md.",
    )
    p.add_argument("spec", type=Path, help="the sweep's YAML file")
    p.add_argument("--out", required=True, type=Path, help="sweep directory, one subdirectory per cell")
    p.add_argument(
        "--address",
        default=None,
        help="a running Ray cluster, host:port of its `ray start --head` (default: RAY_ADDRESS, else a "
        "local Ray)",
    )
    p.add_argument(
        "--cpus-per-cell",
        type=_positive,
        default=1,
        help="CPUs Ray reserves for a cell, and its torch threads (default 1)",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=2,
        help="times a cell is rerun when its worker process or node dies (default 2); a cell that raises "
        "is not retried",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print the cells as expanded, and what a run would do; runs nothing",
    )
    p.add_argument(
        "--max-rows",
        type=_positive,
        default=None,
        help="most (setting, seed) rows one task trains as a population (default: what keeps the running "
        "populations under a third of this machine's memory); must be at least every cell's seeds",
    )
    p.add_argument(
        "--no-group",
        action="store_true",
        help="one task per cell, instead of cells that may share a batch trained as one population",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_sweep)


def _add_bench(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="throughput benchmark (agent-updates/s, FLOP utilisation, env steps/s)",
        description="Agent-updates/s (an env step and a gradient step on a batch) of ddqn and aqrr at "
        "E = 1, 10, 100 seeds, in one process and with --workers; FLOP utilisation against a matmul "
        "reference; the vector env's and SB3 DQN's steps/s; with E = 100, the targets met or missed. "
        "What each figure means, the checks, the targets and the current figures: docs/speed.md.",
    )
    p.add_argument("--quick", action="store_true", help="fewer steps, one timing each: about a minute")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it is on stderr, --json or not)")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument(
        "--seeds", type=_positive, nargs="*", default=[1, 10, 100], help="E values (default 1 10 100)"
    )
    p.add_argument(
        "--workers",
        type=_positive,
        default=os.cpu_count() or 1,
        help="worker processes for the second E > 1 measurement (default: the CPU count)",
    )
    p.set_defaults(handler=_bench)


def _add_cartpole(sub) -> None:
    p = sub.add_parser(
        "cartpole",
        help="show ddqn solving CartPole-v1 (several minutes)",
        description="Train the ddqn preset on CartPole-v1 (gymnasium.make_vec) and judge each seed's final "
        "weights by 10 greedy episodes: solved when the median over the seeds is at least 475. Exit code 0 "
        'when solved, 1 when not. The budget, and why: docs/learner.md, "Beyond path planning".',
    )
    p.add_argument("--seeds", type=_positive, default=8, help="training seeds 0 .. N-1 (default 8)")
    p.add_argument(
        "--episodes",
        type=_positive,
        default=None,
        help="episodes per seed (default: the budget's 500; fewer only checks the plumbing)",
    )
    p.add_argument(
        "--workers", type=_positive, default=2, help="processes to split the seeds over (default 2)"
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_cartpole)


def _train(args) -> None:
    from aqrr.learning.training import train

    cfg, given = preset(args.variant), {}
    if args.episodes is not None:
        cfg, given = cfg.replace(episodes=args.episodes), {"episodes": f"--episodes {args.episodes}"}
    cfg = _parse_overrides(cfg, args.overrides, given)
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    n = cfg.episodes
    trace_episodes = (
        args.trace_episodes if args.trace_episodes is not None else sorted({0, n // 4, n // 2, n - 1})
    )
    result = train(
        cfg,
        seeds,
        scenario=args.scenario,
        out=args.out,
        device=args.device,
        resume=args.resume,
        progress=not args.quiet,
        trace_seeds=args.trace_seeds,
        trace_episodes=trace_episodes,
        workers=args.workers,
        keep_checkpoint=args.keep_checkpoint,
    )
    print(json.dumps(result.metrics, indent=2))


def _evaluate(args) -> None:
    import pandas as pd

    from aqrr.evaluation.greedy import EVAL_MAPS, evaluate, run_scenario
    from aqrr.learning.batch import check_out
    from aqrr.world.scenarios import scenario as get_scenario

    trained_on = run_scenario(args.run)  # also checks that RUN is a run directory
    scenario = args.scenario or trained_on
    if args.out is not None:
        if args.out.suffix not in (".csv", ".parquet"):
            raise ConfigError(f"--out must end in .csv or .parquet, got {args.out.name}")
        if args.out.is_dir():
            raise ConfigError(f"--out {args.out} is a directory; give a file name ending in .csv or .parquet")
        check_out(args.out, "--out", file=True)
    sc = get_scenario(scenario)
    if not sc.draws_map_seeds and args.maps is not None:
        raise ConfigError(f"--maps is for scenarios that draw maps; {scenario!r} has one map")
    maps = sc.eval_map_seeds(EVAL_MAPS if args.maps is None else args.maps)
    result = evaluate(args.run, scenario, maps, device=args.device)
    t = result.table
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        t.to_csv(args.out, index=False) if args.out.suffix == ".csv" else t.to_parquet(args.out, index=False)
    ratio = t["optimality_ratio"].median()  # NaN when no rollout succeeded: null in the JSON
    summary = {
        "rollouts": len(t),
        "success_rate": float(t["success"].mean()),
        "collision_rate": float(t["collision"].mean()),
        "median_optimality_ratio": None if pd.isna(ratio) else float(ratio),
        "mean_steps": float(t["steps"].mean()),
    }
    if "time_aware_ratio" in t:  # a moving scenario: the ratio to the time-aware path as well
        timed = t["time_aware_ratio"].median()
        summary["median_time_aware_ratio"] = None if pd.isna(timed) else float(timed)
    print(json.dumps(summary, indent=2))


def _sweep(args) -> int:
    from aqrr.sweep.executor import sweep_command

    if args.retries < 0:
        raise ConfigError(f"--retries must be >= 0, got {args.retries}")
    return sweep_command(args)


def _bench(args) -> None:
    from aqrr.bench.run import run_bench

    run_bench(
        quick=args.quick,
        as_json=args.json,
        device=args.device,
        seeds=args.seeds,
        workers=args.workers,
        progress=not args.quiet,
    )


def _cartpole(args) -> int:
    from aqrr.commands.cartpole import solve_cartpole

    result = solve_cartpole(args.seeds, args.episodes, args.workers, progress=not args.quiet)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        returns = ", ".join(f"{r:g}" for r in result["greedy_returns"])
        print(
            f"ddqn on CartPole-v1, {result['seeds']} seeds x {result['episodes']} episodes "
            f"({result['env_steps']:,} env steps, {result['train_seconds']:.0f} s of training)\n"
            f"greedy returns: {returns}\n"
            f"median {result['median_greedy_return']:g}: "
            + ("solved" if result["solved"] else f"not solved (needs >= {result['threshold']:g})")
        )
    return 0 if result["solved"] else 1


SUBCOMMANDS = (_add_train, _add_evaluate, _add_sweep, _add_bench, _add_cartpole)
"""Each adds one subcommand to `aqrr`'s parser, in the order --help lists them, and names the function that
runs it (`handler`, which returns the exit code, or None for 0)."""


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    try:
        code = args.handler(args)
    except ConfigError as err:
        print(f"aqrr {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"aqrr {args.command}: interrupted (the last checkpoint is kept; rerun with --resume)",
            file=sys.stderr,
        )
        return 130
    except Exception as err:  # one line for the user, not a traceback, for the errors we expect
        from aqrr.learning.learner import TrainingDiverged

        if isinstance(err, TrainingDiverged):
            print(f"aqrr {args.command}: error: {err}; the last checkpoint is kept", file=sys.stderr)
            return 1
        raise
    return 0 if code is None else code


if __name__ == "__main__":
    sys.exit(main())
