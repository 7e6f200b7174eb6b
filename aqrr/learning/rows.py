"""The rows of one batch: one config per row, read as arrays of the per-row fields.

A batch's rows are (setting, seed) pairs. Rows may differ in the per-row fields (Config's `per_row`), which
change values only, and must agree in every structural field (`check_same_structure`). The learner, the
stager and the loop read a per-row field from here as an array [E], never from one config.

Why a row's result is what its setting alone gives: every per-row value enters elementwise arithmetic
(exact in IEEE, whatever the batch), and the powers, the one transcendental use, are computed per distinct
base value as a number raised to an array, the form a batch of one setting uses (`grouped`, `power`): numpy
may take vectorised pow kernels for two arrays that round differently from its scalar-base loop.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from aqrr.learning.config import PER_ROW_FIELDS, Config, check_same_structure


class Rows:
    """Per-row values of the per-row fields, as numpy arrays [E]; `base`, the first row's config, for the
    structural fields every row shares."""

    def __init__(self, cfgs: Sequence[Config]):
        cfgs = list(cfgs)
        check_same_structure(cfgs)
        self.cfgs, self.base = cfgs, cfgs[0]
        for name in PER_ROW_FIELDS:
            if name != "snapshot_every":  # None has no array form: snapshot_period stands for it
                setattr(self, name, np.array([getattr(c, name) for c in cfgs]))
        self.snapshot_period = np.array([c.snapshot_period for c in cfgs], np.int64)
        self._schedules = self.grouped(("eps_start", "eps_end", "eps_decay_episodes"))  # asked every step

    def __len__(self) -> int:
        return len(self.cfgs)

    def uniform(self, *names: str) -> bool:
        """Whether every row has the same value of each of `names`."""
        return all(len(set(np.asarray(getattr(self, n)).tolist())) == 1 for n in names)

    def grouped(self, names: Sequence[str], idx: np.ndarray | None = None) -> list[tuple[Config, np.ndarray]]:
        """The rows `idx` (None: all; positions into it are returned) grouped by their values of `names`:
        [(a config of the group, positions)], in order of first appearance."""
        idx = np.arange(len(self)) if idx is None else np.asarray(idx)
        groups: dict[tuple, list[int]] = {}
        for pos, e in enumerate(idx.tolist()):
            groups.setdefault(tuple(getattr(self.cfgs[e], n) for n in names), []).append(pos)
        return [(self.cfgs[idx[p[0]]], np.array(p, np.int64)) for p in groups.values()]

    def epsilon(self, episode: np.ndarray) -> np.ndarray:
        """ε of each row at its episode index [E], by its own schedule (Config.epsilon)."""
        episode = np.asarray(episode)
        out = np.empty(len(self))
        for cfg, pos in self._schedules:
            out[pos] = cfg.epsilon(episode[pos])
        return out


def power(base: np.ndarray, exponent: np.ndarray) -> np.ndarray:
    """base ** exponent elementwise (float64), computed per distinct base as a number ** an array, the way
    one setting's batch computes it (see the module's docstring)."""
    base = np.asarray(base, np.float64)
    exponent = np.asarray(exponent)
    out = np.empty(np.broadcast_shapes(base.shape, exponent.shape))
    base_b = np.broadcast_to(base, out.shape)
    exp_b = np.broadcast_to(exponent, out.shape)
    for value in np.unique(base):
        sel = base_b == value
        out[sel] = float(value) ** exp_b[sel]
    return out
