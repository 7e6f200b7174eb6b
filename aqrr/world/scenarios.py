"""The study's scenarios, declared once. The env, training, evaluation, recordings, the report, the CLI
and the pipeline (params.yaml's `study.scenarios`, checked by a test) all take them from `SCENARIOS`.

Adding a scenario is adding one `Scenario` here: a map factory, whether episodes draw map seeds, where its
held-out evaluation maps start, and the paper table it reproduces, if any.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from aqrr.errors import ConfigError
from aqrr.world import maps

HELD_OUT_BASE = 2**31
"""Training maps are drawn from [0, 2**31); held-out evaluation maps are named by seeds from here on."""
BLOCKED_HELD_OUT_BASE = 2**32
"""The blocked scenario's own held-out map seeds (disjoint from the random scenario's)."""
MOVING_HELD_OUT_BASE = 2**33
"""The moving random scenario's own held-out map seeds (disjoint from the random and blocked ones')."""


@dataclass(frozen=True)
class Scenario:
    name: str
    title: str
    """What the report calls it, e.g. 'the fixed map (paper Fig. 5)'."""
    make_map: Callable[[int | None], maps.Map]
    """The map of a map seed; a scenario that draws no map seeds ignores it."""
    draws_map_seeds: bool
    """Every episode draws a map seed from the sub-env's generator (a new map), or runs the one map."""
    held_out_base: int | None
    """First seed of the held-out evaluation maps (seed base + i for map i); None: evaluated on its map."""
    paper_table: int | None = None
    """The paper table this scenario reproduces (2 or 3), or None."""
    in_study: bool = True
    """Part of the main study (dvc.yaml's train stages, the report); False: the sensitivity study's only."""
    motion: maps.Motion | None = None
    """How its circles move (the switches of aqrr.world.maps.Motion, which make_map draws from); None: they
    are still. On a one-map scenario it describes the map's own patrols (tests hold them to it)."""
    still_twin: str | None = None
    """A moving scenario's still counterpart: the scenario of the same map rules with every circle still,
    which the report sets its results against."""

    @property
    def moving(self) -> bool:
        return self.motion is not None

    def map(self, map_seed: int | None = None) -> maps.Map:
        if self.draws_map_seeds and (map_seed is None or map_seed < 0):
            raise ValueError(f"scenario {self.name!r} needs an integer map_seed >= 0")
        return self.make_map(map_seed if self.draws_map_seeds else None)

    def eval_map_seeds(self, count: int) -> list[int] | None:
        """The held-out map seeds greedy evaluation uses; None where the scenario has its one map."""
        if self.held_out_base is None:
            return None
        return [self.held_out_base + i for i in range(int(count))]

    @property
    def table_name(self) -> str:
        """The stem of its results table in reports/tables: table2_fixed, or <name> with no paper table."""
        return f"table{self.paper_table}_{self.name}" if self.paper_table else f"table_{self.name}"


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "fixed",
            "the fixed map (paper Fig. 5)",
            lambda _seed: maps.FIXED_MAP,
            draws_map_seeds=False,
            held_out_base=None,
            paper_table=2,
        ),
        Scenario(
            "random",
            "random maps (paper Fig. 8), a new map every episode",
            maps.random_map,
            draws_map_seeds=True,
            held_out_base=HELD_OUT_BASE,
            paper_table=3,
        ),
        Scenario(
            "blocked",
            f"random maps whose shortest path is at least {maps.BLOCKED_MIN_DETOUR} x the straight line",
            maps.blocked_map,
            draws_map_seeds=True,
            held_out_base=BLOCKED_HELD_OUT_BASE,
            in_study=False,
        ),
        Scenario(
            "moving_fixed",
            "the fixed map with three of its circles patrolling",
            lambda _seed: maps.MOVING_FIXED_MAP,
            draws_map_seeds=False,
            held_out_base=None,
            motion=maps.MOVING_FIXED_MOTION_RULES,
            still_twin="fixed",
        ),
        Scenario(
            "moving_random",
            "random maps where about half of the circles patrol, a new map every episode",
            maps.moving_random_map,
            draws_map_seeds=True,
            held_out_base=MOVING_HELD_OUT_BASE,
            motion=maps.MOVING_RANDOM_MOTION,
            still_twin="random",
        ),
    )
}


def study_scenarios() -> tuple[str, ...]:
    """The main study's scenarios (params.yaml's study.scenarios, the report)."""
    return tuple(n for n, s in SCENARIOS.items() if s.in_study)


def paper_scenarios() -> tuple[str, ...]:
    """The main study's scenarios that reproduce a paper table: the paper's claims are checked on these."""
    return tuple(n for n in study_scenarios() if SCENARIOS[n].paper_table)


def moving_scenarios() -> tuple[str, ...]:
    """The main study's scenarios whose circles move (the report's moving-obstacles section)."""
    return tuple(n for n in study_scenarios() if SCENARIOS[n].moving)


def scenario(name: str) -> Scenario:
    if name not in SCENARIOS:
        raise ConfigError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}")
    return SCENARIOS[name]


def make_map(name: str, map_seed: int | None = None) -> maps.Map:
    """The map of scenario `name` for `map_seed` (ignored by a scenario with one map)."""
    return scenario(name).map(map_seed)
