"""How a test becomes a verdict, for both reports: the rules declared in params.yaml's `verdicts` (the
significance level, the equivalence margins per measure, the resamples a p-value needs) and the words each
kind of claim may end in.

Two kinds of claim:
- A *direction* ("A beats B"): **supported** where the paired 95% CI lies on the predicted side of 0,
  **contradicted** where it lies on the other; where it contains 0, **equivalent** if a TOST at the declared
  margin says so, else **inconclusive** (the data neither confirm nor rule it out).
- An *equality* ("A matches B"): **equivalent** where the TOST at the declared margin rejects both
  "θ ≤ -margin" and "θ ≥ +margin" at α (the 90% interval lies inside the margin), **different** where the
  95% CI excludes 0 and the TOST does not pass, else **inconclusive**. A CI that merely contains 0 is never
  called equality.

A p-value that carries a Holm correction must rest on enough resamples: at the smallest Holm threshold of a
family of m tests (α / m, two-sided), at least ``min_tail`` resamples must lie in the tail, so the test's
resamples are at least 2 · min_tail · m / α (`Rules.check_family`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from aqrr.errors import ConfigError
from aqrr.study import paired

DIRECTION = ("supported", "contradicted", "equivalent", "inconclusive", "not testable here")
EQUALITY = ("equivalent", "different", "inconclusive", "not testable here")
EXPLORATORY = "exploratory"
"""The label of an interval outside the declared family of tests: no correction covers it."""


@dataclass(frozen=True)
class Rules:
    alpha: float = paired.ALPHA
    """Family-wise level of the Holm correction, and each TOST's level."""
    min_tail: int = 100
    """Resamples a p at its Holm threshold rests on, at least."""
    resamples: int = 200_000
    """Bootstrap resamples of every test in a declared family (intervals in tables use the reports' own)."""
    margins: Mapping[str, float] = field(default_factory=dict)
    """Equivalence margin per measure (a per-training column, or `pct` for a % lead, `pp` for a change of
    a % lead in percentage points), in its own unit."""

    @classmethod
    def from_params(cls, section) -> Rules:
        """From params.yaml's `verdicts` section; one line naming the field for a bad value."""
        if not isinstance(section, Mapping):
            raise ConfigError("params: verdicts must be a mapping with alpha, min_tail, resamples, margins")
        try:
            alpha = float(section.get("alpha", paired.ALPHA))
            min_tail = int(section.get("min_tail", 100))
            resamples = int(section.get("resamples", 200_000))
            margins = {str(k): float(v) for k, v in dict(section.get("margins", {})).items()}
        except (TypeError, ValueError) as err:
            raise ConfigError(f"params: verdicts: {err}") from None
        if not 0 < alpha < 0.5:
            raise ConfigError(f"params: verdicts.alpha must be in (0, 0.5), got {alpha}")
        if min_tail < 1 or resamples < 1000:
            raise ConfigError(
                f"params: verdicts.min_tail must be >= 1 and .resamples >= 1000, got {min_tail}, {resamples}"
            )
        bad = [k for k, v in margins.items() if not v > 0]
        if bad:
            raise ConfigError(f"params: verdicts.margins.{bad[0]} must be > 0, got {margins[bad[0]]}")
        return cls(alpha, min_tail, resamples, margins)

    @classmethod
    def from_params_file(cls, path, **override) -> Rules:
        """From a params file's `verdicts` section, with fields overridden (tests make them quick)."""
        import yaml

        rules = cls.from_params(yaml.safe_load(Path(path).read_text()).get("verdicts"))
        return dataclasses.replace(rules, **override)

    def margin(self, measure: str) -> float:
        if measure not in self.margins:
            raise ConfigError(
                f"no equivalence margin declared for {measure!r}; params.yaml verdicts.margins has: "
                + ", ".join(self.margins)
            )
        return self.margins[measure]

    def resamples_for(self, m: int) -> int:
        """The fewest resamples that put ``min_tail`` of them in the tail at the threshold α / m."""
        return math.ceil(2 * self.min_tail * max(m, 1) / self.alpha)

    def tail_at_threshold(self, m: int) -> int:
        """Resamples in one tail at a two-sided p of α / m, with this family's resamples."""
        return int(self.alpha / max(m, 1) * (self.resamples + 1) / 2) - 1

    def check_family(self, m: int) -> None:
        if self.resamples < self.resamples_for(m):
            raise ConfigError(
                f"params: verdicts.resamples = {self.resamples} is too few for a family of {m} tests: "
                f"at least {self.resamples_for(m)} put {self.min_tail} resamples in the tail at α/m"
            )


def direction(pair: paired.Paired, sign: int, margin: float, alpha: float) -> str:
    """The verdict of 'θ has the sign ``sign``' (+1 or -1)."""
    if not pair.ok:
        return "not testable here"
    side = pair.side(0.0) * sign
    if side:
        return "supported" if side > 0 else "contradicted"
    return "equivalent" if pair.tost_p(margin) < alpha else "inconclusive"


def equality(pair: paired.Paired, margin: float, alpha: float) -> str:
    """The verdict of 'θ = 0' at the margin ±``margin``."""
    if not pair.ok:
        return "not testable here"
    if pair.tost_p(margin) < alpha:
        return "equivalent"
    return "different" if pair.side(0.0) else "inconclusive"


def p_value(pair: paired.Paired, verdict: str, margin: float, claim: str = "direction") -> float:
    """The p a verdict rests on: the TOST's for an equality claim or an 'equivalent' verdict, else the
    two-sided p of θ = 0."""
    return pair.tost_p(margin) if claim == "equality" or verdict == "equivalent" else pair.p(0.0)


def fmt_p(p: float) -> str:
    if math.isnan(p):
        return "n/a"
    return f"{p:.2g}" if p < 0.001 else f"{p:.4f}"
