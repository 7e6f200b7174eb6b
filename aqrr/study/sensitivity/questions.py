"""The sensitivity study's questions, declared once (docs/sensitivity.md).

Each question tests one explanation of AQRR's gain by training *arms*: a variant, config fields over its
preset, and a training budget. An arm of the fixed and random scenarios with nothing changed is a
*reference* arm: the variant at the study's protocol, trained once in the `reference` sweep and shared by
every question that shows it (`is_reference`). The pipeline
writes each sweep's SPEC from here (``python -m aqrr.study.sensitivity.questions SWEEP``), `aqrr sweep`
runs it, and `cells` reads the cells back through the same declarations, so a cell's name, its
directory and its place in a figure cannot disagree.

Every arm of every scenario trains the same seeds 0..n-1, so two arms of a scenario pair by seed.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field

from aqrr.errors import ConfigError
from aqrr.learning import variants
from aqrr.learning.config import Config
from aqrr.study.specfile import read_yaml, write_spec
from aqrr.world import scenarios as world

REFERENCE = "reference"
"""The sweep of the reference arms: every variant a question shows at the study's protocol."""
SCENARIOS = world.paper_scenarios()
"""A question's scenarios unless it names its own (any of the registry's, by name): the paper's two."""


@dataclass(frozen=True)
class Arm:
    series: str
    """The figure's line this arm belongs to (one colour, one legend entry)."""
    level: str
    """Its x tick: the swept value, e.g. 'γ = 0.75'."""
    variant: str
    set: dict = field(default_factory=dict)
    """Config fields over the variant's preset (and over params.yaml's `config`)."""
    budget: int = 1
    """Episodes as a multiple of the study's; the ε schedule stretches in proportion."""
    only: tuple[str, ...] = ()
    """The question's scenarios this arm trains on (empty: all of them)."""

    def on(self, scenario: str) -> bool:
        return not self.only or scenario in self.only

    @property
    def slug(self) -> str:
        parts = [self.variant, *(f"{k}={_value(v)}" for k, v in self.set.items())]
        if self.budget != 1:
            parts.append(f"budget={self.budget}x")
        return "-".join(parts)


@dataclass(frozen=True)
class Question:
    name: str
    title: str
    explanation: str
    """The explanation of AQRR's gain it tests, as a claim the data can support or not."""
    arms: tuple[Arm, ...]
    scenarios: tuple[str, ...] = SCENARIOS
    seeds: str = "seeds"
    """Which of params.yaml's `sensitivity` sizes gives its seed count."""
    metric: str = "average_reward_per_step"
    """The per-training measure its figure and answer rest on."""
    tested: tuple[str, ...] = ()
    """The scenarios its primary test is made on (empty: all of its scenarios)."""
    margin: str = ""
    """The declared margin (params.yaml's `verdicts.margins`) its primary test is judged at, where its
    estimate is not in the metric's own unit ('pp' for a change of a % lead); empty: the metric's."""
    claim: str = "direction"
    """What its explanation predicts of its primary test: a sign ('direction') or equality ('equality')
    (`aqrr.study.verdicts`)."""


def _value(v) -> str:
    return "-".join(map(str, v)) if isinstance(v, list | tuple) else str(v)


def _ref(series: str, level: str, variant: str) -> Arm:
    return Arm(series, level, variant)


GAMMAS = (0.6, 0.75, 0.84, 0.9, 0.95)
MATCHED_GAMMAS = (0.6, 0.84, 0.9)
"""The consistency question's discounts: the paper's, and the two at which DDQN comes closest to
redistribution in the horizon question (the horizon DDQN needs)."""
CONSISTENCY_TARGETS = (
    ("paper target", "redist_only", {}),
    ("consistent target", "redist_only", {"redistribution": "consistent"}),
    ("mixed target β = 0.5", "redist_only", {"redistribution": "mixed", "beta": 0.5}),
    ("n-step, n = 3 (MS-DDQN)", "ms_ddqn", {}),
    ("n-step, n = 10", "ms_ddqn", {"n_step": 10}),
)
"""(series, variant, fields): the targets the consistency question compares at every discount."""
BLOCKED_AGAINST = ("ddqn", "aqrr")
"""The variants the blocked question also trains on random maps at its seed count, to pair with."""
HEADLINE = (("ddqn", "DDQN"), ("redist_only", "redistribution only"), ("aqrr", "AQRR-DDQN"))
"""The series of the questions that ask whether AQRR's lead over DDQN moves: the baseline, the part that
carries the gain, the whole."""

QUESTIONS: dict[str, Question] = {
    q.name: q
    for q in (
        Question(
            "horizon",
            "Horizon: is redistribution a longer discount horizon?",
            "Formula 9 weights a reward m steps ahead by (m+1)γ^m, so redistribution at γ = 0.6 acts like "
            "DDQN at a longer horizon: DDQN at a larger γ matches redistribution's gain",
            tuple(
                Arm(label, f"γ = {g}", v, {} if g == 0.6 else {"gamma": g})
                for v, label in (("ddqn", "DDQN"), ("redist_only", "redistribution only"))
                for g in GAMMAS
            ),
            claim="equality",
        ),
        Question(
            "consistency",
            "Consistency: does the double counting help?",
            "The double counting helps: the paper's target, which counts the future twice (r′ and "
            "γQ̂(s′)), beats a consistent Monte-Carlo target, each at its own best discount",
            tuple(
                Arm(label, f"γ = {g}", v, ({} if g == 0.6 else {"gamma": g}) | fields)
                for label, v, fields in CONSISTENCY_TARGETS
                for g in MATCHED_GAMMAS
            ),
        ),
        Question(
            "leave_one_out",
            "Leave one out: what does each improvement add inside AQRR?",
            "Inside AQRR, selection helps because it ranks by the stored r′ (return to go), which "
            "`prio_only`'s ranking by immediate reward cannot: ranking AQRR by reward loses that gain",
            (
                _ref("AQRR parts", "redistribution only", "redist_only"),
                _ref("AQRR parts", "+ selection", "redist_select"),
                _ref("AQRR parts", "+ averaging", "redist_avg"),
                _ref("AQRR parts", "AQRR (all three)", "aqrr"),
                Arm("AQRR parts", "AQRR, ranked by reward", "aqrr", {"prio_key": "reward"}),
            ),
        ),
        Question(
            "averaging",
            "Averaging: is the snapshot lag too long?",
            "K = 5 snapshots at C = 100 average over 500 gradient steps, a long lag in a 100-episode "
            "training: a shorter window makes averaging help",
            (
                Arm("averaging", "K = 2", "avg_only", {"avg_k": 2}),
                _ref("averaging", "K = 5, C = 100", "avg_only"),
                Arm("averaging", "K = 10", "avg_only", {"avg_k": 10}),
                Arm("averaging", "C = 25", "avg_only", {"target_sync": 25}),
                Arm("DDQN", "C = 25", "ddqn", {"target_sync": 25}),
                Arm("averaging", "C = 400", "avg_only", {"target_sync": 400}),
                Arm("averaging", "snapshot every C/K = 20", "avg_only", {"snapshot_every": 20}),
            ),
        ),
        Question(
            "selection",
            "Selection: does another h or c help prioritized selection?",
            "Reward-prioritized selection alone is no better than DDQN only at h = 0.5, c = 1.5: another "
            "setting makes it help",
            (
                Arm("selection", "h = 0.25", "prio_only", {"top_h": 0.25}),
                _ref("selection", "h = 0.5, c = 1.5", "prio_only"),
                Arm("selection", "h = 0.75", "prio_only", {"top_h": 0.75}),
                Arm("selection", "h = 1", "prio_only", {"top_h": 1.0}),
                Arm("selection", "c = 3", "prio_only", {"expand_c": 3.0}),
            ),
        ),
        Question(
            "blocked",
            "Scenario: maps where the straight line is blocked",
            "The random maps barely block the straight line, so they test reactive avoidance: on maps that "
            "force a detour AQRR's lead over DDQN grows",
            (
                *(
                    Arm("blocked maps", variants.label(v), v, only=("blocked",))
                    for v in variants.study_variants()
                ),
                *(Arm("random maps", variants.label(v), v, only=("random",)) for v in BLOCKED_AGAINST),
            ),
            scenarios=("blocked", "random"),
            tested=("blocked",),
            margin="pp",
            seeds="blocked_seeds",
        ),
        Question(
            "budget",
            "Budget: 300 episodes instead of 100",
            "100 episodes favour whatever learns fastest: with three times the episodes AQRR's lead over "
            "DDQN shrinks",
            tuple(
                arm
                for v, label in HEADLINE
                for arm in (_ref(label, "100 episodes", v), Arm(label, "300 episodes", v, budget=3))
            ),
        ),
        Question(
            "shaping",
            "Shaping: the progress term at a tenth of its weight",
            "AQRR's gain needs the dense rewards of the shaping term 10·Δd/diagonal: with a tenth of it "
            "(progress_scale = 1) its lead over DDQN shrinks",
            tuple(
                arm
                for v, label in HEADLINE
                for arm in (
                    _ref(label, "progress_scale = 10", v),
                    Arm(label, "progress_scale = 1", v, {"progress_scale": 1.0}),
                )
            ),
            # Return and reward per step change unit with the shaping weight; success does not.
            metric="success",
        ),
    )
}


def primary_scenarios(q: Question) -> tuple[str, ...]:
    """The scenarios of a question's primary tests: one test each, in the declared family."""
    return q.tested or q.scenarios


def sweeps() -> tuple[str, ...]:
    """The sweeps of the pipeline, one DVC stage each: the reference arms, then each question's own."""
    return (REFERENCE, *QUESTIONS)


def is_reference(q: Question, arm: Arm) -> bool:
    """Whether an arm is the variant at the study's protocol on a reference scenario and seed count."""
    return not arm.set and arm.budget == 1 and q.seeds == "seeds" and set(q.scenarios) <= set(SCENARIOS)


def _training(q: Question, arm: Arm, scenario: str) -> tuple:
    return (
        arm.variant,
        tuple(sorted((k, _value(v)) for k, v in arm.set.items())),
        arm.budget,
        q.seeds,
        scenario,
    )


def cell_of(q: Question, arm: Arm, scenario: str) -> tuple[str, str]:
    """(sweep, cell name) of an arm on a scenario: its directory is runs/sensitivity/<sweep>/<name>/. A
    training two questions declare (the same variant, fields, budget, seeds and scenario) is trained once,
    in the sweep of the first question that declares it."""
    if is_reference(q, arm):
        return REFERENCE, f"{scenario}-{arm.variant}"
    key = _training(q, arm, scenario)
    for first in QUESTIONS.values():
        for a in first.arms:
            if a.on(scenario) and scenario in first.scenarios and _training(first, a, scenario) == key:
                return first.name, f"{scenario}-{a.slug}"
    return q.name, f"{scenario}-{arm.slug}"


def question(name: str) -> Question:
    if name not in QUESTIONS:
        raise ConfigError(f"unknown question {name!r}; choose one of: {', '.join(QUESTIONS)}")
    return QUESTIONS[name]


def spec(sweep: str, params: dict) -> dict:
    """The SPEC of one sweep (docs/sweep.md) at the sizes of params.yaml's `sensitivity`, every cell over
    params.yaml's `config` (Table 1) as the main study's trainings are."""
    if sweep not in sweeps():
        raise ConfigError(f"unknown sweep {sweep!r}; choose one of: {', '.join(sweeps())}")
    try:
        size, config, maps = params["sensitivity"], dict(params["config"]), int(params["eval"]["maps"])
        seeds = {k: int(size[k]) for k in ("seeds", "blocked_seeds")}
        episodes = int(size["episodes"])
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(
            f"params: sensitivity.seeds, .blocked_seeds, .episodes, config, eval.maps: {err}"
        ) from None
    try:  # read as the sweep will read the SPEC's `set:`, so a bad value is refused here already
        parsed = {k: Config.parse_value(k, v) for k, v in config.items()}
    except ConfigError as err:
        raise ConfigError(f"params: config: {err}") from None
    cells = {}
    for q in QUESTIONS.values():
        for arm in q.arms:
            for s in q.scenarios:
                if not arm.on(s):
                    continue
                where, name = cell_of(q, arm, s)
                if where != sweep or name in cells:
                    continue
                fields = dict(arm.set)
                if arm.budget != 1:
                    fields["eps_decay_episodes"] = parsed["eps_decay_episodes"] * arm.budget
                cell = {"name": name, "variant": arm.variant, "scenario": s, "seeds": seeds[q.seeds]}
                cell["episodes"] = episodes * arm.budget
                if fields:
                    cell["set"] = fields
                if world.SCENARIOS[s].draws_map_seeds:
                    cell["eval"] = {"maps": maps}
                cells[name] = cell
    return {"defaults": {"set": config}, "cells": list(cells.values())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m aqrr.study.sensitivity.questions",
        description="Write the SPEC of one sensitivity sweep (for `aqrr sweep`) from the questions declared "
        "in aqrr/study/sensitivity/questions.py and the sizes in params.yaml's `sensitivity`. "
        "See docs/sensitivity.md.",
    )
    ap.add_argument("sweep", help=f"one of: {', '.join(sweeps())}")
    ap.add_argument("--params", default="params.yaml", help="the study's params file (default: params.yaml)")
    ap.add_argument("--out", help="write the SPEC here (default: stdout)")
    args = ap.parse_args(argv)
    return write_spec(lambda: spec(args.sweep, read_yaml(args.params)), args.out)


if __name__ == "__main__":
    sys.exit(main())
