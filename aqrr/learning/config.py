"""One flat config for the whole DDQN family; the variants (aqrr.learning.variants) are named presets of it.

Defaults are the paper's Table 1 (and §3.2 for the network). Every field the paper leaves open says so.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from dataclasses import dataclass, fields

import numpy as np

from aqrr.errors import ConfigError

__all__ = ["Config", "PER_ROW_FIELDS", "STRUCTURAL_FIELDS", "check_device", "check_same_structure"]

REDISTRIBUTION_MODES = ("off", "paper", "consistent", "mixed")
PRIO_KEYS = ("stored", "reward")
SELECTION_MODES = ("uniform", "reward_prioritized", "classified")


def per_row(default):
    """A field that may differ between the rows of one batch (aqrr.learning.rows): it changes no tensor's
    shape and no code path, only values. Every other field is structural: one batch's rows agree in it."""
    return dataclasses.field(default=default, metadata={"per_row": True})


@dataclass(frozen=True)
class Config:
    # --- the target ---------------------------------------------------------------------------------
    gamma: float = per_row(0.6)
    """Discount factor γ (paper Table 1: 'reward attenuation factor' 0.6)."""
    n_step: int = 1
    """Steps n of the n-step return (MS-DDQN). 1 is one-step DDQN. The paper does not give n for MS-DDQN;
    its presets use 3 (our choice)."""
    avg_k: int = 1
    """K of the averaged target Q (§3.2.1): mean over the K most recent target snapshots. 1 is plain DDQN;
    the paper's AQRR uses 5."""
    redistribution: str = "off"
    """'off'; 'paper': Formula 8 r'_t = r_t + Σ_k γ^k r_{t+k} replaces the stored reward at episode end,
    used literally in Formula 9, y = r'_t + γ Q̂(s_{t+1}) (it double-counts the future: see
    docs/learner.md); or 'consistent', the corrected variant: y = r'_t alone, the discounted return to the
    episode's end, plus γ^{L-t} Q̂(s_L) when the episode was truncated at step L (a Monte-Carlo target); or
    'mixed': β · (the consistent target) + (1 − β) · (the one-step DDQN target), β = `beta`."""
    beta: float = per_row(0.5)
    """β in [0, 1], the consistent target's weight under redistribution='mixed' (ignored otherwise): 0 is
    one-step DDQN's target, 1 the consistent one. Our switch, for the sensitivity study."""
    target_sync: int = per_row(100)
    """C: gradient steps between copies of the online net into the target (Table 1: 100). Every copy is also
    a snapshot for the averaged target."""
    snapshot_every: int | None = per_row(None)
    """Gradient steps between the averaged target's snapshots; None: every target sync (C), as the paper
    does. With K = 1 the one snapshot is the target net, so this is then its sync period. Our switch, for
    the sensitivity study: K snapshots span K · snapshot_every gradient steps."""

    # --- experience selection ----------------------------------------------------------------------
    selection: str = "uniform"
    """'uniform'; 'reward_prioritized' (§3.2.3, AQRR); or 'classified' (ECMS-DDQN's two pools)."""
    expand_c: float = per_row(1.5)
    """Expansion factor c ≥ 1: reward-prioritized selection draws ⌈l·c⌉ candidates (Table 1: 1.5)."""
    top_h: float = per_row(0.5)
    """Selection probability h in [0, 1]: the share of the batch taken from the top rewards (Table 1: 0.5)."""
    prio_key: str = "stored"
    """What reward-prioritized selection ranks by: 'stored', the stored reward (r' under redistribution,
    the n-step return with n > 1), as the paper's AQRR stores it; or 'reward', the immediate reward r_t
    always (our switch, for the sensitivity study)."""
    ecms_share_min: float = per_row(0.1)
    """Lower clip of the obstacle pool's share of a batch under 'classified' (our assumption)."""
    ecms_share_max: float = per_row(0.9)
    """Upper clip of the obstacle pool's share of a batch under 'classified' (our assumption)."""
    ecms_loss_decay: float = per_row(0.99)
    """Decay of the running (exponential) mean of each pool's TD loss under 'classified' (our assumption)."""

    # --- optimisation ------------------------------------------------------------------------------
    lr: float = per_row(1e-3)
    """Adam learning rate (Table 1: 0.001)."""
    batch_size: int = 128
    """l: transitions per gradient step (Table 1: 128)."""
    buffer_size: int = 20_000
    """Replay capacity per seed (Table 1: 20,000); FIFO once full."""
    learning_starts: int = per_row(500)
    """Stored transitions a seed needs before its first gradient step (Table 1: 'minimum exploration
    number' 500)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the ReLU MLP (§3.2: 10-64-64-5)."""

    # --- exploration and episodes ------------------------------------------------------------------
    episodes: int = per_row(100)
    """Episodes per training (Table 1: 100)."""
    max_episode_steps: int = 1000
    """Time limit: an episode is truncated (not terminated) after this many steps (Table 1: 1000)."""
    eps_start: float = per_row(0.99)
    """ε of episode 0 (Table 1: 0.99)."""
    eps_end: float = per_row(0.01)
    """Floor of ε (Table 1: 0.01)."""
    eps_decay_episodes: float = per_row(90)
    """ε decays exponentially per episode, ε_e = max(ε_end, ε_start·(ε_end/ε_start)^(e/this)), reaching the
    floor at this episode. The paper gives no schedule (our choice)."""

    # --- environment and plumbing ------------------------------------------------------------------
    collision_terminates: bool = True
    """Whether a collision ends the episode (the issue's default; the paper implies it)."""
    progress_scale: float = per_row(10.0)
    """The shaping coefficient of the progress reward, scale · (d_prev − d_now) / diagonal (paper: 10)."""
    checkpoint_every: int = 10
    """Write a resumable checkpoint each time every seed has finished another this many episodes."""
    target_cache: bool = True
    """Keep each stored next state's Q-values under the K target snapshots in replay, computed when the
    transition is stored or the snapshot taken, instead of running the K snapshots on every batch. Snapshots
    are frozen, so the values are the same: bitwise for the study's 10-64-64-5 net on the CPU (tested); for
    toy sizes they may differ in the last bit. Only the speed differs. False computes them per batch, as
    the paper describes."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        self.validate()

    def validate(self) -> None:
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ConfigError(message)

        need(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        need(self.n_step >= 1, f"n_step must be >= 1, got {self.n_step}")
        need(self.avg_k >= 1, f"avg_k (K) must be >= 1, got {self.avg_k}")
        need(
            self.redistribution in REDISTRIBUTION_MODES,
            f"redistribution must be one of {', '.join(REDISTRIBUTION_MODES)}, got {self.redistribution!r}",
        )
        # r' is already the discounted return to the episode's end: an n-step sum of r' would count the
        # future n times over (and the paper defines r' for one-step transitions only).
        need(
            self.redistribution == "off" or self.n_step == 1,
            f"redistribution={self.redistribution!r} takes n_step=1 (r' is already the return to the "
            f"episode's end), got n_step={self.n_step}",
        )
        need(0.0 <= self.beta <= 1.0, f"beta must be in [0, 1], got {self.beta}")
        need(
            self.prio_key in PRIO_KEYS,
            f"prio_key must be one of {', '.join(PRIO_KEYS)}, got {self.prio_key!r}",
        )
        need(
            self.snapshot_every is None
            or (isinstance(self.snapshot_every, int) and self.snapshot_every >= 1),
            f"snapshot_every must be None or an integer >= 1, got {self.snapshot_every!r}",
        )
        need(
            math.isfinite(self.progress_scale) and self.progress_scale >= 0,
            f"progress_scale must be a finite number >= 0, got {self.progress_scale}",
        )
        need(
            self.selection in SELECTION_MODES,
            f"selection must be one of {', '.join(SELECTION_MODES)}, got {self.selection!r}",
        )
        need(self.target_sync >= 1, f"target_sync (C) must be >= 1, got {self.target_sync}")
        need(
            math.isfinite(self.expand_c) and self.expand_c >= 1.0,
            f"expand_c (c) must be a finite number >= 1, got {self.expand_c}",
        )
        need(0.0 <= self.top_h <= 1.0, f"top_h (h) must be in [0, 1], got {self.top_h}")
        need(
            0.0 <= self.ecms_share_min <= self.ecms_share_max <= 1.0,
            "ecms_share_min and ecms_share_max must satisfy 0 <= min <= max <= 1",
        )
        need(
            0.0 <= self.ecms_loss_decay < 1.0,
            f"ecms_loss_decay must be in [0, 1), got {self.ecms_loss_decay}",
        )
        need(math.isfinite(self.lr) and self.lr > 0, f"lr must be a finite number > 0, got {self.lr}")
        need(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        need(self.buffer_size >= 1, f"buffer_size must be >= 1, got {self.buffer_size}")
        need(
            self.batch_size <= self.buffer_size,
            f"batch_size ({self.batch_size}) must not exceed buffer_size ({self.buffer_size})",
        )
        need(
            math.ceil(self.batch_size * self.expand_c) <= self.buffer_size
            or self.selection != "reward_prioritized",
            f"the expanded batch ceil(batch_size*expand_c) must not exceed buffer_size ({self.buffer_size})",
        )
        need(
            1 <= self.learning_starts <= self.buffer_size,
            f"learning_starts must be in [1, buffer_size], got {self.learning_starts}",
        )
        need(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), "hidden must be positive widths")
        need(self.episodes >= 1, f"episodes must be >= 1, got {self.episodes}")
        need(self.max_episode_steps >= 1, f"max_episode_steps must be >= 1, got {self.max_episode_steps}")
        need(
            0.0 <= self.eps_end <= self.eps_start <= 1.0,
            "epsilon must satisfy 0 <= eps_end <= eps_start <= 1",
        )
        need(
            self.eps_end > 0 or self.eps_start == 0,
            "eps_end must be > 0 for the exponential decay (or set eps_start = eps_end = 0 for greedy)",
        )
        need(self.eps_decay_episodes > 0, f"eps_decay_episodes must be > 0, got {self.eps_decay_episodes}")
        need(self.checkpoint_every >= 1, f"checkpoint_every must be >= 1, got {self.checkpoint_every}")

    @property
    def snapshot_period(self) -> int:
        """Gradient steps between averaged-target snapshots."""
        return self.target_sync if self.snapshot_every is None else self.snapshot_every

    def replace(self, **overrides) -> Config:
        unknown = set(overrides) - {f.name for f in fields(self)}
        if unknown:
            raise ConfigError(f"unknown config field(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **overrides)

    def with_values(self, values: dict) -> Config:
        """This config with `values` (field -> text or YAML value) read by `parse_value`."""
        return self.replace(**{name: self.parse_value(name, v) for name, v in values.items()})

    @classmethod
    def parse_value(cls, name: str, value):
        """The value of field `name` from text (`aqrr train --set`) or a YAML value (a SPEC, params.yaml).

        One rule for both: a field typed `X | None` takes null (text null or none); a bool takes true,
        false, 1 or 0; a float takes any number (an int stays an int, as the dataclass's own defaults do)
        and text such as 1e-3, which PyYAML leaves a string; a tuple takes a list or comma-separated text.
        """
        types = _field_types()
        if name not in types:
            raise ConfigError(f"unknown config field {name!r}; fields: {', '.join(types)}")
        kind, optional = types[name]
        if value is None or (optional and isinstance(value, str) and value.lower() in ("null", "none")):
            if optional:
                return None
            raise ConfigError(f"{name}: cannot read null as {_ALLOWED[kind]}")
        try:
            if kind == "tuple":
                items = value.split(",") if isinstance(value, str) else value
                if not isinstance(items, (list, tuple)) or not items:
                    raise ValueError
                return tuple(_read("int", v) for v in items)
            return _read(kind, value)
        except ValueError:
            allowed = _ALLOWED[kind] + (" or none (null)" if optional else "")
            raise ConfigError(f"{name}: cannot read {value!r} as {allowed}") from None

    def epsilon(self, episode) -> np.ndarray:
        """ε for a (numpy array of) episode index(es): per-episode exponential decay to the floor."""
        episode = np.asarray(episode, dtype=np.float64)
        if self.eps_end == self.eps_start:
            return np.full_like(episode, self.eps_start)
        decay = (self.eps_end / self.eps_start) ** (episode / self.eps_decay_episodes)
        return np.maximum(self.eps_end, self.eps_start * decay)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    def canonical_dict(self) -> dict:
        """`to_dict` with every float field a float: 90 and 90.0 are the same config (a sweep cell's hash)."""
        d = self.to_dict()
        for name, (kind, _) in _field_types().items():
            if kind == "float" and d[name] is not None:
                d[name] = float(d[name])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Config:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


PER_ROW_FIELDS = tuple(f.name for f in fields(Config) if f.metadata.get("per_row"))
"""The fields a population's settings may differ in (see `per_row`)."""
STRUCTURAL_FIELDS = tuple(f.name for f in fields(Config) if not f.metadata.get("per_row"))
"""The fields every row of one batch shares."""


def check_same_structure(cfgs) -> None:
    """Refuse configs that cannot share one batch: one line naming the first structural field they differ in
    and two of its values."""
    first = cfgs[0]
    for cfg in cfgs[1:]:
        for name in STRUCTURAL_FIELDS:
            a, b = getattr(first, name), getattr(cfg, name)
            if a != b:
                raise ConfigError(
                    f"settings of one batch must agree in {name} (it changes shapes or code paths), got "
                    f"{a!r} and {b!r}; per-row fields: {', '.join(PER_ROW_FIELDS)}"
                )


_ALLOWED = {
    "bool": "true or false (or 1, 0)",
    "int": "an int",
    "float": "a number (such as 0.5 or 1e-3)",
    "str": "text",
    "tuple": "comma-separated ints (a list of ints in YAML)",
}


def _field_types() -> dict[str, tuple[str, bool]]:
    """Each field's kind (a key of _ALLOWED) and whether it takes None, from its declared type."""
    out = {}
    for f in fields(Config):
        parts = [p.strip() for p in str(f.type).split("|")]
        optional = "None" in parts
        (base,) = [p for p in parts if p != "None"]
        out[f.name] = ("tuple" if base.startswith("tuple") else base, optional)
    return out


def _read(kind: str, value):
    """`value` (text or a YAML scalar) as a `kind`; ValueError when it is not one."""
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if kind == "bool":
        if isinstance(value, bool):
            return value
        if is_int and value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
    elif kind == "int":
        if is_int:
            return value
        if isinstance(value, str):
            return int(value)
    elif kind == "float":
        if is_int or isinstance(value, float):
            return value
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                return float(value)
    elif kind == "str" and isinstance(value, str):
        return value
    raise ValueError(value)


def check_device(device: str) -> None:
    """The devices the learner runs on: "cpu", and "cuda" or "cuda:N" where CUDA is available."""
    if device != "cpu" and not re.fullmatch(r"cuda(:\d+)?", device):
        raise ConfigError(f"unknown device {device!r}; use cpu or cuda (cuda:N)")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"device {device!r} requested but CUDA is not available; use --device cpu")
