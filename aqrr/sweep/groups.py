"""Which cells of a sweep train as one population (docs/sweep.md, "Groups").

Cells that may share a batch (the same scenario and device, every structural config field equal:
aqrr.learning.config.STRUCTURAL_FIELDS, and the same number of episodes) are grouped, each group one Ray
task that trains its cells as one population of (setting, seed) rows. A group holds at most `max_rows` rows;
and since a group runs on one task's CPUs, a structural group whose work is more than one task slot's share
of the sweep is split, so that every slot has work: the pieces are balanced by work (rows x episodes),
largest first.
"""

from __future__ import annotations

import math
import os

from aqrr.errors import ConfigError
from aqrr.learning.config import STRUCTURAL_FIELDS
from aqrr.sweep.spec import Cell

MEMORY_SHARE = 3
"""The default row cap keeps the sweep's populations under 1 / MEMORY_SHARE of the machine's memory."""

PER_ROW_OVERHEAD = 1 << 20
"""Bytes per row beyond replay, stager and nets: the batch's temporaries and Python's bookkeeping (a
margin: a 300-row population's measured peak RSS is in docs/sweep.md)."""


def batch_key(cell: Cell) -> tuple:
    """What cells must share to train as one task's batch. A population may mix episode counts, but its rows
    that finish first keep stepping, masked, until the longest has finished: a 30-row cell of 300 episodes
    would keep 200 rows of 100 stepping for 200 more, so cells of different lengths go to different tasks."""
    structure = tuple((name, repr(getattr(cell.config, name))) for name in STRUCTURAL_FIELDS)
    return (cell.scenario, cell.device, cell.config.episodes, structure)


def cost(cells: list[Cell]) -> int:
    """A group's work: rows times episodes."""
    return sum(len(c.seeds) * c.config.episodes for c in cells)


def row_bytes(cell: Cell, obs_dim: int = 10, n_actions: int = 5) -> int:
    """About how many bytes one row of `cell` holds while it trains: replay (with the target cache), the
    episode stager, the nets (online, K snapshots, Adam's two moments) and PER_ROW_OVERHEAD."""
    from aqrr.learning.replay import extra_fields  # imports torch: late, as aqrr.sweep.cell explains

    cfg = cell.config
    widths = {"immediate": 1, "discount2": 1, "next_obs2": obs_dim}
    record = 3 + 2 * (obs_dim + 1) + (cfg.avg_k * n_actions if cfg.target_cache else 0)
    record += sum(widths[name] for name in extra_fields(cfg))
    replay = 4 * record * cfg.buffer_size
    stager = cfg.max_episode_steps * (2 * 4 * obs_dim + 8 + 8 + 1)
    sizes = (obs_dim, *cfg.hidden, n_actions)
    params = sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    return replay + stager + 4 * params * (cfg.avg_k + 3) + PER_ROW_OVERHEAD


def machine_memory() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def default_max_rows(cells: list[Cell], slots: int, memory: int | None = None) -> int:
    """The row cap that keeps `slots` populations running at once under a third of the memory."""
    memory = machine_memory() if memory is None else memory
    per_row = max((row_bytes(c) for c in cells), default=PER_ROW_OVERHEAD)
    return max(1, memory // MEMORY_SHARE // max(slots, 1) // per_row)


def group_cells(cells: list[Cell], max_rows: int, slots: int) -> list[list[Cell]]:
    """`cells` in groups (see the module's docstring), the most work first; within a group, SPEC order."""
    for c in cells:
        if len(c.seeds) > max_rows:
            raise ConfigError(
                f"--max-rows {max_rows} is below cell {c.name}'s {len(c.seeds)} seeds: a cell's seeds train "
                "in one batch"
            )
    order = {c.name: i for i, c in enumerate(cells)}
    share = max(cost(cells) / max(slots, 1), 1)
    by_key: dict[tuple, list[Cell]] = {}
    for c in cells:
        by_key.setdefault(batch_key(c), []).append(c)
    groups = []
    for members in by_key.values():
        rows = sum(len(c.seeds) for c in members)
        pieces = max(math.ceil(rows / max_rows), math.ceil(cost(members) / share))
        groups += _balance(members, min(pieces, len(members)), max_rows)
    groups = [sorted(g, key=lambda c: order[c.name]) for g in groups]
    return sorted(groups, key=lambda g: (-cost(g), order[g[0].name]))


def _balance(members: list[Cell], pieces: int, max_rows: int) -> list[list[Cell]]:
    """`members` in `pieces` bins of about equal work, most work first into the lightest bin that has room
    (a new bin when none has)."""
    bins: list[list[Cell]] = [[] for _ in range(pieces)]
    for c in sorted(members, key=lambda c: -cost([c])):
        fits = [b for b in bins if sum(len(x.seeds) for x in b) + len(c.seeds) <= max_rows]
        if not fits:
            bins.append([])
            fits = bins[-1:]
        min(fits, key=cost).append(c)
    return [b for b in bins if b]
