"""The tuning study's protocol, read from params.yaml's `tuning` (declared there before anything runs), and
the SPECs of its sweeps (docs/sweep.md):

- the **tuning** sweep: every method at every (γ, lr) of the grid on the tuning seeds, on every scenario;
  `aqrr sweep` groups a method's settings on a scenario into one population;
- the **choice** (`choose`): per method and scenario, the grid cell with the highest mean of the criterion
  over the tuning seeds (ties go to the earlier cell in grid order, γ first), written to a small YAML
  (reports/tuning/chosen.yaml, committed);
- the **judging** sweep: on every scenario, each method at its chosen setting and at the protocol's,
  retrained on the test seeds (a protocol setting that is also the chosen one is one cell), and the budget
  arm: the budget methods at their chosen settings with a multiple of the episodes on the first test seeds.

Cell names say the setting, `<scenario>-<method>-gamma=<γ>-lr=<lr>[-budget=<k>x]`, so a cell is found from
its setting and the chosen YAML alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aqrr.errors import ConfigError
from aqrr.learning import variants
from aqrr.learning.config import Config
from aqrr.study.specfile import read_yaml, write_spec
from aqrr.world import scenarios as world

REDISTRIBUTION = "redist_only"
"""The method AQRR-DDQN is judged against for what averaging and selection add, both tuned."""
GRID_FIELDS = ("gamma", "lr")
"""The fields the grid sweeps, in the order a tie is broken and a cell is named."""


@dataclass(frozen=True)
class Protocol:
    methods: tuple[str, ...]
    scenarios: tuple[str, ...]
    gammas: tuple[float, ...]
    lrs: tuple[float, ...]
    tuning_seeds: tuple[int, ...]
    test_seeds: tuple[int, ...]
    episodes: int
    criterion: str
    """The per-training column (`aqrr.study.trainings.per_training`) a setting is chosen by."""
    budget_methods: tuple[str, ...]
    budget_multiple: int
    budget_seeds: int
    protocol: tuple[float, float]
    """(γ, lr) of params.yaml's `config`: every method's setting before tuning."""
    family: tuple[str, ...] = ("average_return",)
    """The measures of the declared family of tests (per-training columns)."""

    def grid(self) -> list[tuple[float, float]]:
        return [(g, lr) for g in self.gammas for lr in self.lrs]


def _floats(x, what: str) -> tuple[float, ...]:
    if not isinstance(x, list | tuple) or not x:
        raise ConfigError(f"params: tuning.{what} must be a non-empty list, got {x!r}")
    try:
        return tuple(float(v) for v in x)
    except (TypeError, ValueError):
        raise ConfigError(f"params: tuning.{what} must hold numbers, got {x!r}") from None


def _seeds(x, what: str) -> tuple[int, ...]:
    try:
        first, count = int(x["first"]), int(x["count"])
    except (KeyError, TypeError, ValueError):
        raise ConfigError(f"params: tuning.{what} must be {{first: N, count: M}}, got {x!r}") from None
    if first < 0 or count < 2:
        raise ConfigError(f"params: tuning.{what} needs first >= 0 and count >= 2, got {first}, {count}")
    return tuple(range(first, first + count))


def from_params(params: Mapping) -> Protocol:
    """The protocol of params.yaml; one line naming the field for a bad value."""
    try:
        t, config = params["tuning"], params["config"]
        main_seeds = range(int(params["study"]["seeds"]))
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"params: tuning, config and study.seeds are needed: {err}") from None
    methods = tuple(t.get("methods") or ())
    unknown = [m for m in methods if m not in variants.VARIANTS]
    if not methods or unknown:
        raise ConfigError(
            f"params: tuning.methods: unknown {unknown or methods}; known: {', '.join(variants.VARIANTS)}"
        )
    scen = tuple(t.get("scenarios") or ())
    bad = [s for s in scen if s not in world.SCENARIOS]
    if not scen or bad:
        raise ConfigError(
            f"params: tuning.scenarios: unknown {bad or scen}; known: {', '.join(world.SCENARIOS)}"
        )
    grid = t.get("grid") or {}
    gammas, lrs = _floats(grid.get("gamma"), "grid.gamma"), _floats(grid.get("lr"), "grid.lr")
    for k, vals in (("gamma", gammas), ("lr", lrs)):
        for v in vals:  # the Config's own range checks, one line each
            try:
                Config(**{k: v})
            except ConfigError as err:
                raise ConfigError(f"params: tuning.grid.{k}: {err}") from None
    tuning, test = _seeds(t.get("tuning_seeds"), "tuning_seeds"), _seeds(t.get("test_seeds"), "test_seeds")
    overlap = (set(tuning) & set(test)) or (set(tuning) & set(main_seeds)) or (set(test) & set(main_seeds))
    if overlap:
        raise ConfigError(
            "params: tuning seeds, test seeds and the main study's "
            f"0..{len(main_seeds) - 1} must be disjoint; {min(overlap)} is in two of them"
        )
    budget = t.get("budget") or {}
    b_methods = tuple(budget.get("methods") or ())
    if not set(b_methods) <= set(methods):
        raise ConfigError(
            f"params: tuning.budget.methods must be among tuning.methods, got {list(b_methods)}"
        )
    try:
        episodes, multiple, b_seeds = int(t["episodes"]), int(budget["multiple"]), int(budget["seeds"])
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(
            f"params: tuning.episodes, .budget.multiple and .budget.seeds are needed: {err}"
        ) from None
    if not 2 <= b_seeds <= len(test) or multiple < 1 or episodes < 1:
        raise ConfigError(
            f"params: tuning.budget.seeds must be in 2..{len(test)} (the test seeds), "
            "budget.multiple and episodes >= 1"
        )
    criterion = str(t.get("criterion", ""))
    if criterion not in CRITERIA:
        raise ConfigError(f"params: tuning.criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    protocol = (float(config["gamma"]), float(config["lr"]))
    if protocol not in [(g, lr) for g in gammas for lr in lrs]:
        raise ConfigError(f"params: the protocol's (gamma, lr) = {protocol} must be a cell of tuning.grid")
    family = tuple(t.get("family") or ())
    if not family or not set(family) <= set(MEASURES):
        raise ConfigError(
            f"params: tuning.family must be a non-empty list of {', '.join(MEASURES)}, got {list(family)}"
        )
    for needed in (variants.BASELINE, variants.method(), REDISTRIBUTION):
        if needed not in methods:
            raise ConfigError(f"params: tuning.methods must hold {needed}: comparisons are made against it")
    return Protocol(
        methods,
        scen,
        gammas,
        lrs,
        tuning,
        test,
        episodes,
        criterion,
        b_methods,
        multiple,
        b_seeds,
        protocol,
        family,
    )


MEASURES = {
    "average_return": +1,
    "average_reward_per_step": +1,
    "reward_per_step_pooled": +1,
    "success": +1,
    "success_steps": -1,
    "greedy_success": +1,
    "greedy_optimality": -1,
}
"""The measures every comparison is made on (per-training columns), with the sign of 'better'."""
CRITERIA = ("average_return",)
"""What a setting may be chosen by: a measure every method shares (reward redistribution changes what a
method optimises, not the return an episode earns)."""


def _num(v: float) -> str:
    return f"{v:g}"


def cell_name(scenario: str, method: str, setting: tuple[float, float], budget: int = 1) -> str:
    g, lr = setting
    name = f"{scenario}-{method}-gamma={_num(g)}-lr={_num(lr)}"
    return name + (f"-budget={budget}x" if budget != 1 else "")


def _cell(p: Protocol, params: Mapping, scenario: str, method: str, setting, seeds, budget: int = 1) -> dict:
    g, lr = setting
    fields = {"gamma": g, "lr": lr}
    if budget != 1:
        fields["eps_decay_episodes"] = int(params["config"]["eps_decay_episodes"]) * budget
    cell = {
        "name": cell_name(scenario, method, setting, budget),
        "variant": method,
        "scenario": scenario,
        "seeds": list(seeds),
        "episodes": p.episodes * budget,
        "set": fields,
    }
    if world.SCENARIOS[scenario].draws_map_seeds:
        cell["eval"] = {"maps": int(params["eval"]["maps"])}
    return cell


def tuning_spec(params: Mapping) -> dict:
    """Every method at every grid cell on the tuning seeds on every scenario, over params.yaml's `config`.

    One SPEC for all scenarios: its populations (a method on a scenario) share the machine's cores, so none
    waits for another scenario's sweep to start."""
    p = from_params(params)
    cells = [
        _cell(p, params, sc, m, s, p.tuning_seeds) for sc in p.scenarios for m in p.methods for s in p.grid()
    ]
    return {"defaults": {"set": dict(params["config"])}, "cells": cells}


def choose(p: Protocol, scores: Mapping[tuple[str, str, tuple[float, float]], float]) -> dict:
    """Per scenario and method, the grid cell with the highest score (the criterion's mean over the tuning
    seeds; NaN never wins), ties to the earlier cell in grid order.

    Returns {scenario: {method: {gamma, lr, score}}}."""
    out: dict = {}
    for s in p.scenarios:
        for m in p.methods:
            best, top = None, -np.inf
            for setting in p.grid():
                v = scores[(s, m, setting)]
                if not np.isnan(v) and v > top:
                    best, top = setting, float(v)
            if best is None:
                raise ConfigError(f"tuning: no finite {p.criterion} for {m} on {s}: nothing to choose")
            out.setdefault(s, {})[m] = {"gamma": best[0], "lr": best[1], "score": top}
    return out


def picks(p: Protocol, chosen: Mapping, scenario: str) -> dict[str, tuple[float, float]]:
    """{method: (γ, lr)} of the chosen settings on a scenario; one line if any is missing."""
    try:
        return {m: (float(chosen[scenario][m]["gamma"]), float(chosen[scenario][m]["lr"])) for m in p.methods}
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"chosen settings: no gamma and lr of every method on {scenario}: {err}") from None


def judging_spec(params: Mapping, chosen: Mapping) -> dict:
    """On every scenario, each method at its chosen and its protocol setting on the test seeds (one cell where
    they are the same), and the budget arm, over params.yaml's `config`."""
    p = from_params(params)
    cells: dict[str, dict] = {}
    for sc in p.scenarios:
        pick = picks(p, chosen, sc)
        for m in p.methods:
            for setting in dict.fromkeys((pick[m], p.protocol)):
                c = _cell(p, params, sc, m, setting, p.test_seeds)
                cells[c["name"]] = c
        for m in p.budget_methods:
            c = _cell(p, params, sc, m, pick[m], p.test_seeds[: p.budget_seeds], budget=p.budget_multiple)
            cells[c["name"]] = c
    return {"defaults": {"set": dict(params["config"])}, "cells": list(cells.values())}


def scores(runs, p: Protocol, scenario: str, last: int) -> dict:
    """{(scenario, method, setting): the criterion's mean over the tuning seeds} of a finished tuning sweep
    under ``runs`` (its cells as `aqrr sweep` wrote them)."""
    from aqrr.learning.rundir import SWEEP_MARKER, RunDir
    from aqrr.study.trainings import per_training

    out = {}
    for m in p.methods:
        for setting in p.grid():
            path = Path(runs) / cell_name(scenario, m, setting)
            if not (path / SWEEP_MARKER).is_file():
                raise ConfigError(f"tuning: no finished cell at {path}; run its sweep first")
            frame = per_training(RunDir(path).read_episodes(), last)
            out[(scenario, m, setting)] = float(frame[p.criterion].mean())
    return out


def write_chosen(chosen: Mapping, out: str | Path, p: Protocol) -> None:
    """The chosen settings as YAML, with a header saying what they are."""
    import yaml

    head = (
        "# Written by the tuning_choice stage (python -m aqrr.study.tuning.protocol choose): per scenario\n"
        f"# and method, the grid cell with the highest mean {p.criterion} over the tuning seeds\n"
        f"# {p.tuning_seeds[0]}..{p.tuning_seeds[-1]} (score). The judging sweep retrains them on the test "
        "seeds. Do not edit: rerun the stage.\n"
    )
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(head + yaml.safe_dump(chosen, sort_keys=False))


def main(argv: list[str] | None = None) -> int:
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        prog="python -m aqrr.study.tuning.protocol",
        description="The tuning study's steps, from params.yaml's tuning, over every scenario of "
        "tuning.scenarios: 'tuning' writes the SPEC (for `aqrr sweep`) of every method at every grid cell on "
        "the tuning seeds; 'choose' reads that finished sweep (--runs) and writes each method's chosen "
        "setting; 'judging' writes the SPEC of each method's chosen and protocol settings on the test seeds "
        "and the budget arm (--chosen). See docs/tuning.md.",
    )
    ap.add_argument("step", choices=("tuning", "choose", "judging"))
    ap.add_argument("--params", default="params.yaml", help="the study's params file (default: params.yaml)")
    ap.add_argument("--chosen", help="'judging': the chosen settings (the YAML 'choose' wrote)")
    ap.add_argument("--runs", help="'choose': the finished tuning sweep's directory")
    ap.add_argument("--out", help="write the SPEC or the chosen settings here (default: stdout for a SPEC)")
    args = ap.parse_args(argv)

    if args.step == "choose":
        try:
            if not args.runs or not args.out:
                raise ConfigError("choose needs --runs DIR (the tuning sweep) and --out FILE")
            params = read_yaml(args.params)
            p = from_params(params)
            last = int(params.get("report", {}).get("last_episodes", 10))
            found = {}
            for sc in p.scenarios:
                found |= scores(args.runs, p, sc, last)
            write_chosen(choose(p, found), args.out, p)
        except ConfigError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        return 0

    def make() -> dict:
        params = read_yaml(args.params)
        if args.step == "tuning":
            return tuning_spec(params)
        if not args.chosen:
            raise ConfigError("the judging sweep needs --chosen FILE (the chosen settings)")
        return judging_spec(params, read_yaml(args.chosen))

    return write_spec(make, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
