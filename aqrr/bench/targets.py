"""The speed targets, one table: the benchmarks judge their figures by it and docs/speed.md shows it
(`python -m aqrr.bench.targets` prints it as markdown; a test keeps the page's copy equal to it)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Target:
    """A figure of one benchmark and the bound it must reach."""

    name: str  # the verdicts' `target`
    bench: str  # the command that measures it
    figure: str  # what is compared, in a few words
    threshold: float
    unit: str  # "x" (a ratio), "%" (a fraction, shown in per cent) or "env-steps/s"
    at_most: bool = False  # the figure must stay at or under the threshold, not reach it

    def met(self, value: float | None) -> bool | None:
        """Whether `value` meets the bound; None when it was not measured."""
        if value is None:
            return None
        return value <= self.threshold if self.at_most else value >= self.threshold

    def show(self, value: float) -> str:
        """`value` in the target's unit, as the benchmarks print it."""
        if self.unit == "%":
            return f"{value:.1%}"
        if self.unit == "x":  # two decimals: with one, 14.97x would read 15.0x, the target met
            return f"{value:.2f}x"
        return f"{value:,.0f} {self.unit}"

    @property
    def bound(self) -> str:
        """The bound in words, e.g. ">= 15x"."""
        if self.unit == "%":
            number = f"{self.threshold:.0%}"
        elif self.unit == "x":
            number = f"{self.threshold:g}x"
        else:
            number = f"{self.threshold:,.0f} {self.unit}"
        return f"{'<=' if self.at_most else '>='} {number}"


LEARNER = "aqrr bench"
SWEEP = "python -m aqrr.bench.sweep"
GROUPS = "python -m aqrr.bench.groups"

TARGETS = (
    Target(
        "over_e1", LEARNER, "aqrr at E = 100, most workers, over its own E = 1 loop in one process", 15.0, "x"
    ),
    Target("over_sb3", LEARNER, "aqrr at E = 100, most workers, over SB3 DQN single-seed", 15.0, "x"),
    Target("flop_utilization", LEARNER, "aqrr at E = 100, most workers: FLOP utilisation", 0.40, "%"),
    Target("env_steps_per_s", LEARNER, "the vector env, 100 sub-envs of random", 500_000.0, "env-steps/s"),
    Target("speedup", SWEEP, "cells/hour on 2 nodes over 1 node", 1.8, "x"),
    Target(
        "ray_overhead_share",
        SWEEP,
        "Ray's overhead share of the sweep's wall time, each node count",
        0.05,
        "%",
        at_most=True,
    ),
    Target("grouping", GROUPS, "12 settings x 20 seeds: --no-group's wall time over grouped", 1.5, "x"),
)


def target(name: str) -> Target:
    return next(t for t in TARGETS if t.name == name)


def markdown_table() -> str:
    """TARGETS as docs/speed.md shows them."""
    lines = ["| target | benchmark | figure | bound |", "|---|---|---|---|"]
    lines += [f"| `{t.name}` | `{t.bench}` | {t.figure} | {t.bound} |" for t in TARGETS]
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown_table())
