"""The tuning study's protocol, read from params.yaml's `tuning` (declared there before anything runs), and
the SPECs of its sweeps (docs/sweep.md):

- a **tuning** sweep per scenario: every method at every (γ, lr) of the grid on the tuning seeds; `aqrr
  sweep` groups a method's settings into one population;
- the **choice** (`choose`): per method and scenario, the grid cell with the highest mean of the criterion
  over the tuning seeds (ties go to the earlier cell in grid order, γ first), written to a small YAML;
- a **judging** sweep per scenario: each method at its chosen setting and at the protocol's, retrained on the
  test seeds (a protocol setting that is also the chosen one is one cell), and the budget arm: the budget
  methods at their chosen settings with a multiple of the episodes on the first of the test seeds.

Cell names say the setting, `<scenario>-<method>-gamma=<γ>-lr=<lr>[-budget=<k>x]`, so a cell is found from
its setting and the chosen YAML alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from aqrr.errors import ConfigError
from aqrr.learning import variants
from aqrr.learning.config import Config
from aqrr.study.specfile import read_yaml, write_spec
from aqrr.world import scenarios as world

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
    return Protocol(
        methods, scen, gammas, lrs, tuning, test, episodes, criterion, b_methods, multiple, b_seeds, protocol
    )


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


def tuning_spec(params: Mapping, scenario: str) -> dict:
    """Every method at every grid cell on the tuning seeds, over params.yaml's `config`."""
    p = from_params(params)
    if scenario not in p.scenarios:
        raise ConfigError(f"unknown tuning scenario {scenario!r}; choose one of: {', '.join(p.scenarios)}")
    cells = [_cell(p, params, scenario, m, s, p.tuning_seeds) for m in p.methods for s in p.grid()]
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


def judging_spec(params: Mapping, scenario: str, chosen: Mapping) -> dict:
    """Each method at its chosen and its protocol setting on the test seeds (one cell where they are the
    same), and the budget arm, over params.yaml's `config`."""
    p = from_params(params)
    try:
        picks = {
            m: (float(chosen[scenario][m]["gamma"]), float(chosen[scenario][m]["lr"])) for m in p.methods
        }
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"chosen settings: no gamma and lr of every method on {scenario}: {err}") from None
    cells: dict[str, dict] = {}
    for m in p.methods:
        for setting in dict.fromkeys((picks[m], p.protocol)):
            c = _cell(p, params, scenario, m, setting, p.test_seeds)
            cells[c["name"]] = c
    for m in p.budget_methods:
        c = _cell(p, params, scenario, m, picks[m], p.test_seeds[: p.budget_seeds], budget=p.budget_multiple)
        cells[c["name"]] = c
    return {"defaults": {"set": dict(params["config"])}, "cells": list(cells.values())}


def scores(runs, p: Protocol, scenario: str, last: int) -> dict:
    """{(scenario, method, setting): the criterion's mean over the tuning seeds} of a finished tuning sweep
    under ``runs`` (its cells as `aqrr sweep` wrote them)."""
    from pathlib import Path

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


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m aqrr.study.tuning.protocol",
        description="Write the SPEC of one tuning-study sweep (for `aqrr sweep`) from params.yaml's tuning: "
        "'tuning' (every method at every grid cell on the tuning seeds) or 'judging' (each method's chosen "
        "and protocol settings on the test seeds, and the budget arm; needs --chosen). See docs/tuning.md.",
    )
    ap.add_argument("sweep", choices=("tuning", "judging"))
    ap.add_argument("scenario", help="one of params.yaml's tuning.scenarios")
    ap.add_argument("--params", default="params.yaml", help="the study's params file (default: params.yaml)")
    ap.add_argument("--chosen", help="the chosen settings (YAML of `choose`), for 'judging'")
    ap.add_argument("--out", help="write the SPEC here (default: stdout)")
    args = ap.parse_args(argv)

    def make() -> dict:
        params = read_yaml(args.params)
        if args.sweep == "tuning":
            return tuning_spec(params, args.scenario)
        if not args.chosen:
            raise ConfigError("the judging sweep needs --chosen FILE (the chosen settings)")
        return judging_spec(params, args.scenario, read_yaml(args.chosen))

    return write_spec(make, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
