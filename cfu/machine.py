"""What machine a number was measured on (for cards, reports and benchmarks)."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

__all__ = ["cpu_name", "describe", "git_commit"]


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


def git_commit() -> dict:
    """The checkout's commit and whether ``cfu/`` has uncommitted changes (provenance of results)."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--", "cfu"], cwd=root, capture_output=True, text=True, timeout=5).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": rev or None, "dirty": dirty}
