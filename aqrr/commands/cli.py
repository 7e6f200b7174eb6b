"""`aqrr train | evaluate | sweep | bench | cartpole`: the command line over the Python API."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from aqrr.learning.config import ConfigError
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


def _parse_overrides(cfg, pairs):
    """--set gamma=0.9 --set hidden=64,64: values are parsed by the declared type of the config field."""
    import dataclasses

    types = {f.name: str(f.type) for f in dataclasses.fields(cfg)}
    out = {}
    for key, value in pairs:
        if key not in types:
            raise ConfigError(f"unknown config field {key!r}; fields: {', '.join(types)}")
        kind = types[key]
        try:
            if kind == "bool":
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                out[key] = value.lower() in ("true", "1")
            elif kind == "int":
                out[key] = int(value)
            elif kind == "int | None":
                out[key] = None if value.lower() == "none" else int(value)
            elif kind == "float":
                out[key] = float(value)
            elif kind.startswith("tuple"):
                out[key] = tuple(int(v) for v in value.split(","))
            else:
                out[key] = value
        except ValueError:
            shown = {"int | None": "an int or none"}.get(
                kind, "comma-separated ints" if kind.startswith("tuple") else kind
            )
            raise ConfigError(f"{key}: cannot read {value!r} as {shown}") from None
    return cfg.replace(**out)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="aqrr",
        description="AQRR-DDQN reproduction: train the DDQN family as a batch of seeds, evaluate greedily, "
        "run grids of trainings on Ray, benchmark, show ddqn solving CartPole-v1. Variants: "
        + ", ".join(PRESETS)
        + ".",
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
        description="Train --seeds N seeds (--seed-offset .. --seed-offset + N - 1) of one variant in "
        "lockstep. Writes config.json, episodes.parquet, weights.pt, checkpoint.pt, traces.json and "
        "metrics.json into --out; a fresh run (no --resume) replaces the checkpoints an earlier run left "
        "there. With --workers N the seeds are split over N processes, each with its run directory and "
        "checkpoint under --out/shards/; the result is the same for any N.",
    )
    p.add_argument("--variant", default="aqrr", help=f"preset: {', '.join(PRESETS)} (default aqrr)")
    p.add_argument("--scenario", default="fixed", help="fixed or random (default fixed)")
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
        description="Run every seed's greedy policy of a run on the fixed map or on held-out "
        "random maps (seeds 2**31 + i, disjoint from training maps). Prints a summary; "
        "--out writes the per-(seed, map) table as CSV or parquet.",
    )
    p.add_argument("run", type=Path, help="run directory written by `aqrr train`")
    p.add_argument("--scenario", default=None, help="fixed or random (default: the run's)")
    p.add_argument(
        "--maps",
        type=_positive,
        default=None,
        help="held-out random maps, for the random scenario only (default 100)",
    )
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--out", type=Path, default=None, help="write the table here (.csv or .parquet)")
    p.set_defaults(handler=_evaluate)


def _add_sweep(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="a SPEC's grid of trainings as Ray tasks, on this machine or a cluster",
        description="Run every cell of SPEC (a YAML file: docs/sweep.md) as one Ray task: `aqrr train` of "
        "all its seeds at once plus `aqrr evaluate`, written to DIR/<name>/ with the files those write (the "
        "checkpoints removed once done), then DIR/<name>/sweep.json, the marker of a finished cell. The SPEC "
        "is checked whole before anything starts. A rerun keeps finished cells whose config hash is "
        "unchanged, finishes interrupted ones from their checkpoint and retrains changed ones; the results "
        "are the same whatever the nodes or the order. Without --address or RAY_ADDRESS it starts a local "
        "Ray with this machine's cores and stops it at the end. On this development machine Ray must run in "
        "a loopback-only network namespace: unshare -n sh -c 'ip link set lo up; aqrr sweep SPEC --out DIR' "
        "(on a real cluster no namespace is needed). Exit code 0 when every cell finished, 1 when a cell "
        "failed, 2 on bad input.",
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
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_sweep)


def _add_bench(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="throughput benchmark (agent-updates/s, FLOP utilisation, env steps/s)",
        description="Measures agent-updates/s (one env step + one gradient step on a batch) "
        "for ddqn and aqrr at E = 1, 10, 100 seeds, a batched-matmul reference for FLOP "
        "utilisation, the env's steps/s, and SB3 DQN when installed. E > 1 is measured with one "
        "process and again with --workers processes (the matmul reference then uses as many threads). "
        "At E = 100 it also times the gradient step alone, without env, acting or replay sampling: "
        "what the loop would reach if those cost nothing. FLOPs are those actually done: with the target "
        "cache, the rows it evaluated, as the learner counted them. The rows at E = 1 and E = 100, which "
        "the targets compare, and SB3 are each the median of three timings, taken in three interleaved "
        "rounds (one with --quick); each round's own ratios are given too, and their median. It warns on "
        "stderr when the reference with more threads scales so poorly that the cores look shared (a check "
        "that needs fewer threads per process than workers use together, as with `aqrr --threads 1 bench`), "
        "and when the reference changed during the run. With E = 100 measured, it ends with issue 3's "
        "targets for aqrr at E = 100 with the most workers (>= 15x its own E = 1 loop, >= 15x SB3, >= 40% "
        "FLOP utilisation), met or missed, by the medians and by the rounds' median; a --quick run or one "
        "that warned is marked not to be counted.",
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
        description="Train the ddqn preset on CartPole-v1 through gymnasium.make_vec with the budget of "
        "docs/learner.md (gamma 0.99, lr 5e-4, 500 episodes per seed, a buffer of a whole training, ...) "
        "and judge each seed's final weights by its mean return over 10 greedy episodes. Solved when the "
        "median over the seeds is at least 475 (gymnasium's threshold). Exit code 0 when solved, 1 when not. "
        "One torch thread per worker, as the documented results were measured.",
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
    from aqrr.learning.loop import train

    cfg = preset(args.variant)
    if args.episodes is not None:
        cfg = cfg.replace(episodes=args.episodes)
    cfg = _parse_overrides(cfg, args.overrides)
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
    )
    print(json.dumps(result.metrics, indent=2))


def _evaluate(args) -> None:
    import pandas as pd

    from aqrr.learning.loop import check_out
    from aqrr.study.evaluate import evaluate
    from aqrr.world.scenarios import scenario as get_scenario

    run_config = args.run / "config.json"
    if not run_config.exists():
        raise ConfigError(f"{args.run} is not a run directory (no config.json)")
    try:
        scenario = args.scenario or json.loads(run_config.read_text())["scenario"]
    except (ValueError, KeyError, TypeError):
        raise ConfigError(f"{run_config} is not a run record of aqrr train (no scenario in it)") from None
    if args.out is not None:
        if args.out.suffix not in (".csv", ".parquet"):
            raise ConfigError(f"--out must end in .csv or .parquet, got {args.out.name}")
        if args.out.is_dir():
            raise ConfigError(f"--out {args.out} is a directory; give a file name ending in .csv or .parquet")
        check_out(args.out, "--out", file=True)
    sc = get_scenario(scenario)
    if not sc.draws_map_seeds and args.maps is not None:
        raise ConfigError(f"--maps is for scenarios that draw maps; {scenario!r} has one map")
    maps = sc.eval_map_seeds(100 if args.maps is None else args.maps)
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
    print(json.dumps(summary, indent=2))


def _sweep(args) -> int:
    from aqrr.commands.sweep import sweep_command

    if args.retries < 0:
        raise ConfigError(f"--retries must be >= 0, got {args.retries}")
    return sweep_command(args)


def _bench(args) -> None:
    from aqrr.commands.bench import run_bench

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
