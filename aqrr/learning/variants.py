"""The study's variants, declared once: a preset of the one Config, its display label and colour, and its
role. Training, the CLI, the figures, the report and the pipeline (params.yaml's `study.variants`, checked
by a test) all take them from `VARIANTS`.

Adding a variant is adding one `Variant` here.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from aqrr.errors import ConfigError
from aqrr.learning.config import Config

ROLES = ("paper baseline", "paper method", "ablation", "sensitivity")
"""The paper's comparison is its baselines and its method (Tables 2 and 3); the ablation switches AQRR's
improvements on one at a time; sensitivity variants belong to the sensitivity study alone."""

BASELINE = "ddqn"
"""The variant every improvement is measured against."""


@dataclass(frozen=True)
class Variant:
    name: str
    config: Config
    label: str
    """The name figures and tables show (the paper's, for the variants it has)."""
    color: str
    """A matplotlib colour; the paper's Figs. 7 and 10 draw DDQN, MS-DDQN, ECMS-DDQN, AQRR-DDQN in C0-C3."""
    role: str

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ConfigError(
                f"variant {self.name!r}: role must be one of {', '.join(ROLES)}, got {self.role!r}"
            )


_BASE = Config()

VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("ddqn", _BASE, "DDQN", "C0", "paper baseline"),
        # The paper does not give n for MS-DDQN; 3 is our choice.
        Variant("ms_ddqn", _BASE.replace(n_step=3), "MS-DDQN", "C1", "paper baseline"),
        Variant(
            "ecms_ddqn", _BASE.replace(n_step=3, selection="classified"), "ECMS-DDQN", "C2", "paper baseline"
        ),
        Variant("avg_only", _BASE.replace(avg_k=5), "avg only (K=5)", "C4", "ablation"),
        Variant(
            "redist_only", _BASE.replace(redistribution="paper"), "redistribution only", "C5", "ablation"
        ),
        Variant(
            "prio_only", _BASE.replace(selection="reward_prioritized"), "prioritized only", "C6", "ablation"
        ),
        Variant(
            "aqrr",
            _BASE.replace(avg_k=5, redistribution="paper", selection="reward_prioritized", n_step=1),
            "AQRR-DDQN",
            "C3",
            "paper method",
        ),
        # AQRR with one improvement left out each, for the sensitivity study's leave-one-out question.
        Variant(
            "redist_select",
            _BASE.replace(redistribution="paper", selection="reward_prioritized"),
            "redistribution + selection",
            "C7",
            "sensitivity",
        ),
        Variant(
            "redist_avg",
            _BASE.replace(avg_k=5, redistribution="paper"),
            "redistribution + averaging",
            "C8",
            "sensitivity",
        ),
    )
}


def variant(name: str) -> Variant:
    if name not in VARIANTS:
        raise ConfigError(f"unknown variant {name!r}; choose one of: {', '.join(VARIANTS)}")
    return VARIANTS[name]


def preset(name: str) -> Config:
    return variant(name).config


def names(*roles: str) -> tuple[str, ...]:
    """The variants of the given roles, in registry order (all roles when none is given)."""
    return tuple(n for n, v in VARIANTS.items() if not roles or v.role in roles)


def study_variants() -> tuple[str, ...]:
    """What the main study trains: every variant but the sensitivity study's own."""
    return names("paper baseline", "paper method", "ablation")


def paper_variants() -> tuple[str, ...]:
    """The paper's comparison (Tables 2 and 3)."""
    return names("paper baseline", "paper method")


def method() -> str:
    """The paper's method (AQRR-DDQN)."""
    return names("paper method")[0]


def ablation_variants() -> tuple[str, ...]:
    """DDQN, each single switch, and the method with all of them."""
    return (BASELINE, *names("ablation"), method())


def label(name: str) -> str:
    return VARIANTS[name].label if name in VARIANTS else name


def color(name: str) -> str | None:
    return VARIANTS[name].color if name in VARIANTS else None


class _Presets(Mapping):
    """name -> Config, read live from VARIANTS (so a variant registered later is a preset too)."""

    def __getitem__(self, name: str) -> Config:
        return VARIANTS[name].config

    def __iter__(self) -> Iterator[str]:
        return iter(VARIANTS)

    def __len__(self) -> int:
        return len(VARIANTS)

    def __repr__(self) -> str:
        return repr(dict(self))


PRESETS: Mapping[str, Config] = _Presets()
"""The variants' configs by name (aqrr.PRESETS)."""
