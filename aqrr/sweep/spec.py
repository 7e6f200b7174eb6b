"""A sweep's SPEC: the YAML file `aqrr sweep` reads, checked whole before anything runs (docs/sweep.md).

    defaults:              # optional: keys every cell and grid starts from
      set: {learning_starts: 64}
    cells:                 # cells named one by one
      - name: ddqn-fixed
        variant: ddqn      # aqrr.learning.variants
        scenario: fixed    # aqrr.world.scenarios
        seeds: 10          # seeds 0..9, or a list: [3, 7, 11]
        episodes: 50
        set: {gamma: 0.9}  # config fields over the variant's preset
        eval: {maps: 20}   # greedy evaluation: scenario (default the cell's), held-out maps (default 100)
        device: cpu        # or cuda (the cell then asks Ray for a GPU)
    grid:                  # one grid or a list of them: the product of `axes`, one cell per combination
      - name: "{variant}-lr{lr}"    # optional; default: the values joined by '-'
        axes: {variant: [ddqn, aqrr], lr: [0.001, 0.0005]}   # cell keys or config fields
        scenario: random
        seeds: 30
        episodes: 20

Every problem is a ConfigError of one line naming the SPEC and the cell. A cell's hash covers everything that
decides its files (config, seeds, scenario, env, device, traces, evaluation), never its name or the CPUs it
ran on: `aqrr sweep` keeps a finished cell whose hash is unchanged.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path

from aqrr.errors import ConfigError
from aqrr.learning.config import Config
from aqrr.learning.variants import VARIANTS, preset
from aqrr.world import ENV_ID
from aqrr.world.scenarios import SCENARIOS

HASH_FORMAT = 1  # bumped when what a cell's files hold changes meaning, so old cells are not kept
CELL_KEYS = ("name", "variant", "scenario", "seeds", "episodes", "set", "eval", "device")
REQUIRED = ("name", "variant", "scenario", "seeds", "episodes")
EVAL_KEYS = ("scenario", "maps")
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._=+-]{0,99}")
"""A cell's directory name: no slashes, no leading dot (DIR's own files start with one)."""
_FIELDS = {f.name for f in dataclasses.fields(Config)}


@dataclass(frozen=True)
class Cell:
    """One batched training of all its seeds plus its greedy evaluation, written to DIR/<name>/."""

    name: str
    variant: str
    scenario: str
    seeds: tuple[int, ...]
    config: Config
    overrides: dict
    """The `set:` fields, as given (for display; `config` holds them)."""
    eval_scenario: str
    eval_maps: int | None
    """Held-out maps for a scenario that draws them; None for a scenario with one map."""
    device: str = "cpu"

    @property
    def trace_seeds(self) -> list[int]:
        return [0]  # `aqrr train`'s defaults, so a cell's traces.json is the command's

    @property
    def trace_episodes(self) -> list[int]:
        n = self.config.episodes
        return sorted({0, n // 4, n // 2, n - 1})

    def run_record(self) -> dict:
        """The cell's config.json, as aqrr.learning.batch.run_record writes it."""
        return {
            "config": self.config.to_dict(),
            "seeds": list(self.seeds),
            "scenario": self.scenario,
            "env_id": ENV_ID,
            "device": self.device,
        }

    def map_seeds(self) -> list[int] | None:
        return SCENARIOS[self.eval_scenario].eval_map_seeds(self.eval_maps) if self.eval_maps else None

    def definition(self) -> dict:
        # Float fields as floats: `set: {lr: 1}` and `{lr: 1.0}` train the same and are one cell.
        run = dict(self.run_record(), config=self.config.canonical_dict())
        return {
            "format": HASH_FORMAT,
            "run": run,
            "trace_seeds": self.trace_seeds,
            "trace_episodes": self.trace_episodes,
            "eval": {"scenario": self.eval_scenario, "maps": self.eval_maps},
        }

    def config_hash(self) -> str:
        canonical = json.dumps(self.definition(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(canonical.encode()).hexdigest()

    def needs_gpu(self) -> bool:
        return self.device != "cpu"


# --- reading the file ------------------------------------------------------------------------------------


def load_spec(path: str | Path) -> list[Cell]:
    """The cells of the SPEC at `path`, explicit cells first, then each grid's in product order."""
    import yaml

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as err:
        raise ConfigError(f"cannot read SPEC {path}: {err.strerror or err}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or type(err).__name__
        raise ConfigError(f"{path} is not valid YAML ({problem}{where})") from None
    return parse_spec(raw, str(path))


def parse_spec(raw, where: str = "SPEC") -> list[Cell]:
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a mapping with `cells:` and/or `grid:`, got {_kind(raw)}")
    unknown = sorted(set(raw) - {"defaults", "cells", "grid"})
    if unknown:
        raise ConfigError(
            f"{where}: unknown top-level key(s) {', '.join(map(str, unknown))}; "
            "allowed: defaults, cells, grid"
        )
    defaults = raw.get("defaults") or {}
    _check_mapping(defaults, f"{where}: defaults")
    _check_keys(defaults, set(CELL_KEYS) - {"name"}, f"{where}: defaults")
    entries = []
    for i, cell in enumerate(_as_list(raw.get("cells"), f"{where}: cells")):
        _check_mapping(cell, f"{where}: cells[{i}]")
        entries.append((f"{where}: cells[{i}]", _merge(defaults, cell)))
    for g, grid in enumerate(_as_list(raw.get("grid"), f"{where}: grid", single_ok=True)):
        _check_mapping(grid, f"{where}: grid[{g}]")
        entries += expand_grid(_merge(defaults, grid), f"{where}: grid[{g}]")
    if not entries:
        raise ConfigError(f"{where}: no cells (give a `cells:` list or a `grid:`)")
    cells, seen = [], {}
    for label, entry in entries:
        cell = build_cell(entry, label)
        if cell.name in seen:
            raise ConfigError(f"{label}: duplicate cell name {cell.name!r} (also {seen[cell.name]})")
        seen[cell.name] = label
        cells.append(cell)
    return cells


def expand_grid(grid: dict, where: str) -> list[tuple[str, dict]]:
    """One cell entry per combination of the axes' values (the first axis outermost)."""
    axes = grid.get("axes")
    if not isinstance(axes, dict) or not axes:
        raise ConfigError(f"{where}: a grid needs `axes:`, a mapping of key -> list of values")
    for key, values in axes.items():
        if key in ("name", "set", "eval") or (key not in CELL_KEYS and key not in _FIELDS):
            raise ConfigError(
                f"{where}: axis {key!r} is neither a cell key (variant, scenario, seeds, "
                "episodes, device) nor a config field"
            )
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}: axis {key!r} needs a non-empty list of values, got {_kind(values)}")
    template = grid.get("name")
    if template is not None and not isinstance(template, str):
        raise ConfigError(f"{where}: name must be a template string such as '{{variant}}-lr{{lr}}'")
    base = {k: v for k, v in grid.items() if k not in ("axes", "name")}
    _check_keys(base, set(CELL_KEYS), where)
    out = []
    for combo in itertools.product(*axes.values()):
        values = dict(zip(axes, combo, strict=True))
        entry = dict(base, set=dict(base.get("set") or {}))
        for key, value in values.items():
            if key in CELL_KEYS:
                entry[key] = value
            else:
                entry["set"][key] = value
        entry["name"] = _grid_name(template, values, entry, where)
        shown = ", ".join(f"{k}={v}" for k, v in values.items())
        out.append((f"{where} ({shown})", entry))
    return out


def _grid_name(template: str | None, values: dict, entry: dict, where: str) -> str:
    if template is None:
        plain = ("variant", "scenario", "device")
        return "-".join(str(v) if k in plain else f"{k}{v}" for k, v in values.items())
    fields = {k: entry.get(k) for k in ("variant", "scenario", "episodes", "device")} | values
    try:
        return template.format(**fields)
    except (KeyError, IndexError, ValueError) as err:
        raise ConfigError(
            f"{where}: name template {template!r}: {err!r} is not an axis or cell key"
        ) from None


# --- one cell --------------------------------------------------------------------------------------------


def build_cell(entry: dict, where: str) -> Cell:
    _check_keys(entry, set(CELL_KEYS), where)
    missing = [k for k in REQUIRED if entry.get(k) is None]
    if missing:
        raise ConfigError(f"{where}: missing {', '.join(missing)}")
    name = entry["name"]
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise ConfigError(
            f"{where}: cell name {name!r} must be 1-100 of A-Z a-z 0-9 . _ = + - (not starting "
            "with . _ = + -)"
        )
    where = f"{where} ({name})" if name not in where else where
    variant, scenario = entry["variant"], entry["scenario"]
    if variant not in VARIANTS:
        raise ConfigError(f"{where}: unknown variant {variant!r}; choose one of: {', '.join(VARIANTS)}")
    if scenario not in SCENARIOS:
        raise ConfigError(f"{where}: unknown scenario {scenario!r}; choose one of: {', '.join(SCENARIOS)}")
    episodes = entry["episodes"]
    if not _is_int(episodes) or episodes < 1:
        raise ConfigError(f"{where}: episodes must be an integer >= 1, got {episodes!r}")
    overrides = entry.get("set") or {}
    _check_mapping(overrides, f"{where}: set")
    if "episodes" in overrides:
        raise ConfigError(f"{where}: give episodes as the cell's `episodes:`, not under `set:`")
    try:
        config = preset(variant).replace(episodes=episodes).with_values(overrides)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None
    device = entry.get("device", "cpu")
    if device not in ("cpu", "cuda"):
        raise ConfigError(f"{where}: device must be cpu or cuda (Ray picks the GPU), got {device!r}")
    eval_scenario, maps = _eval(entry.get("eval") or {}, scenario, where)
    seeds = _seeds(entry["seeds"], where)
    return Cell(name, variant, scenario, seeds, config, dict(overrides), eval_scenario, maps, device)


def _seeds(value, where: str) -> tuple[int, ...]:
    if _is_int(value):
        if value < 1:
            raise ConfigError(f"{where}: seeds must be a count >= 1 or a list of seeds, got {value}")
        return tuple(range(value))
    if not isinstance(value, list) or not value or not all(_is_int(s) for s in value):
        raise ConfigError(f"{where}: seeds must be a count >= 1 or a non-empty list of integers")
    if len(set(value)) != len(value):
        raise ConfigError(f"{where}: seeds must be distinct")
    if min(value) < 0 or max(value) >= 2**32:
        raise ConfigError(f"{where}: seeds must be in [0, 2**32)")
    return tuple(value)


def _eval(spec, scenario: str, where: str) -> tuple[str, int | None]:
    """The evaluation `aqrr evaluate RUN [--scenario S] [--maps N]` would run."""
    _check_mapping(spec, f"{where}: eval")
    _check_keys(spec, set(EVAL_KEYS), f"{where}: eval")
    name = spec.get("scenario", scenario)
    if name not in SCENARIOS:
        raise ConfigError(f"{where}: eval: unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}")
    maps = spec.get("maps")
    if not SCENARIOS[name].draws_map_seeds:
        if maps is not None:
            raise ConfigError(f"{where}: eval: maps is for scenarios that draw maps; {name!r} has one map")
        return name, None
    if maps is None:
        return name, 100
    if not _is_int(maps) or maps < 1:
        raise ConfigError(f"{where}: eval: maps must be an integer >= 1, got {maps!r}")
    return name, maps


# --- small checks ----------------------------------------------------------------------------------------


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _kind(v) -> str:
    return "nothing" if v is None else type(v).__name__


def _check_mapping(v, where: str) -> None:
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: expected a mapping, got {_kind(v)}")


def _check_keys(d: dict, allowed: set, where: str) -> None:
    unknown = sorted(map(str, set(d) - allowed))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}"
        )


def _as_list(v, where: str, single_ok: bool = False) -> list:
    if v is None:
        return []
    if single_ok and isinstance(v, dict):
        return [v]
    if not isinstance(v, list):
        raise ConfigError(f"{where}: expected a list, got {_kind(v)}")
    return v


def _merge(defaults: dict, entry: dict) -> dict:
    """`entry` over `defaults`; `set:` and `eval:` merge key by key."""
    out = dict(defaults, **entry)
    for key in ("set", "eval"):
        if isinstance(defaults.get(key), dict) and isinstance(entry.get(key), dict):
            out[key] = dict(defaults[key], **entry[key])
    return out
