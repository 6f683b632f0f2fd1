"""What machine a number was measured on (for cards, reports and benchmarks)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

__all__ = ["cpu_name", "describe"]


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def describe() -> dict:
    """CPU, core count, Python and numpy versions, current load."""
    import numpy as np

    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover - not on Linux
        load = None
    return {"cpu": cpu_name(), "cores": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(), "numpy": np.__version__, "load_avg": load}
