"""aqrr: a reproduction of AQRR-DDQN (CMC 2024) for 2D robot path planning.

Importing the package registers the gymnasium environment ``aqrr/PathPlanning-v0``. The learner's API is
re-exported lazily, so that `gymnasium.make("aqrr/PathPlanning-v0")` does not import torch:
``aqrr.PRESETS``, ``aqrr.Config`` and ``aqrr.train``. Greedy evaluation is ``aqrr.evaluate.evaluate``
(``aqrr.evaluate`` is the module ``aqrr.evaluation.greedy``).

The layers, each importing only those before it: ``aqrr.world`` (geometry, maps, scenarios, the env),
``aqrr.learning`` (config, variants, networks, replay, the learner, its loop and workers, the run directory),
``aqrr.evaluation`` (what a stage runs after training: greedy evaluation, recording, summary),
``aqrr.sweep`` (the sweep executor), ``aqrr.study`` (the studies' statistics, tables, figures and reports),
``aqrr.bench`` and ``aqrr.commands``.
"""

import os as _os

# torch's CPU matmuls go through MKL, whose default kernels on some CPUs (an AMD EPYC, for one) round a row
# differently by its place in the call: a seed's results would then depend on its batch-mates, and the
# target cache would not hold what the per-batch target computes. In MKL's reproducible AVX2 branch a row
# rounds alike wherever it sits, at the study's layer shapes (tested; docs/learner.md, "Matmul rounding"). MKL
# reads this at its first matmul, so it must be set before one runs; a value the user set is kept.
_os.environ.setdefault("MKL_CBWR", "AVX2")

from aqrr.world import register_envs as _register_envs  # noqa: E402

_register_envs()

_LAZY = {
    "PRESETS": ("aqrr.learning.variants", "PRESETS"),
    "Config": ("aqrr.learning.config", "Config"),
    "train": ("aqrr.learning.training", "train"),
}


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    if name == "evaluate":  # the module, imported on first use like the rest
        return importlib.import_module("aqrr.evaluation.greedy")
    raise AttributeError(f"module 'aqrr' has no attribute {name!r}")
