"""A run directory: every file one training (and its greedy evaluation) writes, named here and nowhere else.

    config.json        what defines the run (config, seeds, scenario, env, device); --resume checks it
    episodes.parquet   one row per (seed, episode)
    weights.pt         every seed's final online network (tensors and plain values only)
    traces.json        positions of the traced (seed, episode) pairs
    metrics.json       the run's summary figures
    checkpoint.pt      the resumable state (tensors, arrays, plain values); a finished stage removes it
    shards/<k>/        worker k's own run directory, when the seeds were split over processes
    eval.parquet       greedy evaluation, one row per (seed, map)
    eval_paths.npz     the evaluation's paths, rows aligned with eval.parquet
    stage.json         a pipeline stage's wall times (train, eval, recording)
    sweep.json         `aqrr sweep`'s marker of a finished cell, written last (aqrr.sweep.cell)
    sweep-error.txt    the traceback of a sweep cell that failed

and in a sweep's directory, beside its cells: .sweep-token (the running sweep's name, which a cell checks)
and .sweep-starts/ (an empty file per start of a cell's task, for the progress bar).

Every write is atomic (a temporary file, then a rename), so a killed process leaves the previous version or
none, never half a file. Everything loads as data: torch files with ``weights_only=True``, so a run
directory someone sent cannot execute code when opened.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from aqrr.errors import ConfigError

CONFIG = "config.json"
EPISODES = "episodes.parquet"
WEIGHTS = "weights.pt"
TRACES = "traces.json"
METRICS = "metrics.json"
CHECKPOINT = "checkpoint.pt"
SHARDS = "shards"
EVAL = "eval.parquet"
EVAL_PATHS = "eval_paths.npz"
STAGE = "stage.json"
SWEEP_MARKER = "sweep.json"
SWEEP_ERROR = "sweep-error.txt"
SWEEP_TOKEN = ".sweep-token"
SWEEP_STARTS = ".sweep-starts"

TRAINING_FILES = (CONFIG, EPISODES, WEIGHTS, TRACES, METRICS)
"""What a finished training leaves (the checkpoint aside)."""


def atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """write(tmp) a temporary file beside `path`, then rename it into place."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _load_torch(path: Path, what: str, device) -> object:
    try:
        return torch.load(path, weights_only=True, map_location=device)
    except Exception as err:  # a foreign, truncated or code-carrying file: one line, not a traceback
        reason = (
            "it holds objects other than tensors and plain values"
            if "Weights only" in str(err)
            else (type(err).__name__)
        )
        raise ConfigError(f"{path} is not {what} of aqrr train ({reason}); refused") from None


# numpy arrays travel through torch files as tensors: torch's safe loader reads tensors, not numpy objects.
_ARRAY = "__ndarray__"


def encode_arrays(obj):
    """`obj` with every numpy array (in dicts, lists and tuples) replaced by a tensor record that
    `decode_arrays` turns back into the same array, dtype included."""
    if isinstance(obj, np.ndarray):
        unsigned = obj.dtype.kind == "u"  # torch lacks most unsigned types: stored as the signed same width
        data = obj.view(obj.dtype.str.replace("u", "i")) if unsigned else obj
        return {_ARRAY: torch.from_numpy(np.ascontiguousarray(data).copy()), "dtype": obj.dtype.str}
    if isinstance(obj, dict):
        return {k: encode_arrays(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(encode_arrays(v) for v in obj)
    return obj


def decode_arrays(obj):
    if isinstance(obj, dict):
        if _ARRAY in obj:
            return obj[_ARRAY].numpy().view(np.dtype(obj["dtype"])).copy()
        return {k: decode_arrays(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(decode_arrays(v) for v in obj)
    return obj


class RunDir:
    """The files of one run directory. Creating the object touches nothing on disk."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def exists(self, name: str) -> bool:
        return (self.path / name).exists()

    def _write(self, name: str, write: Callable[[Path], object]) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        atomic_write(self.path / name, write)

    def _write_json(self, name: str, value, indent: int | None = 2) -> None:
        self._write(name, lambda p: p.write_text(json.dumps(value, indent=indent)))

    def _read_json(self, name: str, default=None):
        path = self.path / name
        if not path.exists():
            if default is not None:
                return default
            raise ConfigError(f"no {name} in {self.path}")
        try:
            return json.loads(path.read_text())
        except ValueError:
            raise ConfigError(f"{path} is not valid JSON") from None

    # --- the training's files -------------------------------------------------------------------------
    def write_config(self, run: dict) -> None:
        self._write_json(CONFIG, run)

    def read_config(self) -> dict:
        return self._read_json(CONFIG)

    def write_episodes(self, episodes: pd.DataFrame) -> None:
        self._write(EPISODES, lambda p: episodes.to_parquet(p, index=False))

    def read_episodes(self) -> pd.DataFrame:
        if not self.exists(EPISODES):
            raise ConfigError(f"no {EPISODES} in {self.path}: train first (aqrr train --out {self.path})")
        return pd.read_parquet(self.path / EPISODES)

    def write_weights(self, seeds, config: dict, obs_dim: int, n_actions: int, params) -> None:
        weights = {
            "seeds": seeds,
            "config": config,
            "obs_dim": obs_dim,
            "n_actions": n_actions,
            "params": params,
        }
        self._write(WEIGHTS, lambda p: torch.save(weights, p))

    def read_weights(self, device="cpu") -> dict:
        path = self.path / WEIGHTS
        if not path.exists():
            raise ConfigError(f"no {WEIGHTS} in {self.path}: train first (aqrr train --out {self.path})")
        w = _load_torch(path, "a weights file", device)
        if not isinstance(w, dict) or not {"params", "seeds", "config"} <= set(w):
            raise ConfigError(f"{path} is not a weights file of aqrr train (no params, seeds and config)")
        return w

    def write_traces(self, traces: list[dict]) -> None:
        self._write_json(TRACES, traces, indent=None)

    def read_traces(self) -> list[dict]:
        return self._read_json(TRACES, default=[])

    def write_metrics(self, metrics: dict) -> None:
        self._write_json(METRICS, metrics)

    def read_metrics(self) -> dict:
        return self._read_json(METRICS, default={})

    def is_trained(self) -> bool:
        return all(self.exists(name) for name in TRAINING_FILES)

    # --- checkpoints ----------------------------------------------------------------------------------
    def write_checkpoint(self, state: dict) -> None:
        """`state`: tensors, numpy arrays and plain values (dicts, lists, numbers, strings) only."""
        encoded = encode_arrays(state)
        self._write(CHECKPOINT, lambda p: torch.save(encoded, p))

    def read_checkpoint(self, device="cpu") -> dict:
        return decode_arrays(_load_torch(self.path / CHECKPOINT, "a checkpoint", device))

    def has_checkpoint(self) -> bool:
        return self.exists(CHECKPOINT)

    def shard(self, k: int) -> RunDir:
        return RunDir(self.path / SHARDS / str(k))

    def checkpointed_shards(self) -> list[RunDir]:
        return [RunDir(p) for p in sorted((self.path / SHARDS).glob("*")) if (p / CHECKPOINT).exists()]

    def clear_checkpoints(self) -> None:
        """Remove the checkpoint and every worker's shard: a fresh run must not resume an old one, and a
        finished stage needs neither (replay buffers make them hundreds of MB)."""
        (self.path / CHECKPOINT).unlink(missing_ok=True)
        shutil.rmtree(self.path / SHARDS, ignore_errors=True)

    # --- greedy evaluation ----------------------------------------------------------------------------
    def write_eval(self, table: pd.DataFrame, paths) -> None:
        if len(table) != len(paths):
            raise ValueError(f"{len(table)} evaluation rows but {len(paths)} paths")
        paths = [np.asarray(p, dtype=np.float32).reshape(-1, 2) for p in paths]
        # One flat array plus offsets: loads in one read, whatever the number of paths.
        offsets = np.cumsum([0] + [len(p) for p in paths])
        flat = np.concatenate(paths) if paths else np.zeros((0, 2), np.float32)
        self._write(EVAL, lambda p: table.reset_index(drop=True).to_parquet(p))

        def save_npz(p: Path) -> None:
            with open(p, "wb") as f:  # a file object: savez would append .npz to the temporary name
                np.savez_compressed(f, positions=flat, offsets=offsets)

        self._write(EVAL_PATHS, save_npz)

    def has_eval(self) -> bool:
        return self.exists(EVAL) and self.exists(EVAL_PATHS)

    def read_eval(self) -> tuple[pd.DataFrame, list[np.ndarray]]:
        table = pd.read_parquet(self.path / EVAL)
        with np.load(self.path / EVAL_PATHS, allow_pickle=False) as z:
            flat, off = z["positions"], z["offsets"]
        return table, [flat[a:b] for a, b in zip(off[:-1], off[1:], strict=True)]

    # --- the pipeline stage ---------------------------------------------------------------------------
    def write_stage(self, stage: dict) -> None:
        self._write_json(STAGE, stage)

    def read_stage(self) -> dict:
        return self._read_json(STAGE, default={})
