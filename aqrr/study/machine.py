"""The machine a stage ran on, as the report and the bench describe it."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def machine_info() -> dict:
    """The machine a stage ran on, without naming the host."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        # MKL's code branch for torch's CPU matmuls: `import aqrr` sets AVX2 (docs/learner.md).
        "mkl_cbwr": os.environ.get("MKL_CBWR") or "MKL's default",
    }
