"""The options a report is written with (both reports read them; the notebooks' parameters set them)."""

from __future__ import annotations

from dataclasses import dataclass, field

from aqrr.study import stats
from aqrr.study.verdicts import Rules


@dataclass
class Options:
    last: int = 10
    """A training's measures are taken over its last ``last`` episodes."""
    n_resamples: int = stats.N_RESAMPLES
    """Bootstrap resamples per interval."""
    seed: int = 0
    """The bootstrap's seed."""
    random_maps_shown: int = 6
    """Held-out maps that the reproduction report's paths figure and recording show."""
    rules: Rules = field(default_factory=Rules)
    """How a test becomes a verdict (params.yaml's `verdicts`)."""

    @property
    def boot(self) -> dict:
        return {"n_resamples": self.n_resamples, "seed": self.seed}

    @property
    def test_boot(self) -> dict:
        """The bootstrap of a test in a declared family: enough resamples for its p to carry Holm."""
        return {"n_resamples": self.rules.resamples, "seed": self.seed}
