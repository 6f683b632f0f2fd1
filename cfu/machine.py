"""What machine a number was measured on (for cards, reports and benchmarks)."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

__all__ = ["cpu_name", "describe", "git_commit", "in_fresh_process"]


def cpu_name() -> str:
    """The CPU's model name, with its family/model/stepping and vector extensions where
    ``/proc/cpuinfo`` has them (a VM often reports only "Intel(R) Xeon(R) Processor")."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not line.strip():
                break  # the first processor is enough
            key, _, value = line.partition(":")
            fields[key.strip()] = value.strip()
    except OSError:
        pass
    name = fields.get("model name") or platform.processor() or platform.machine() or "unknown CPU"
    detail = []
    if "cpu family" in fields:
        detail.append(f"family {fields['cpu family']} model {fields.get('model', '?')} stepping {fields.get('stepping', '?')}")
    flags = set(fields.get("flags", "").split())
    ext = [f for f in ("avx2", "avx512f", "amx_tile") if f in flags]
    if ext:
        detail.append("/".join(ext))
    return f"{name} ({'; '.join(detail)})" if detail else name


THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "ORT_NUM_THREADS")


def describe() -> dict:
    """CPU, core count, Python and numpy versions, current load and the thread variables set."""
    import numpy as np

    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover - not on Linux
        load = None
    threads = {k: os.environ[k] for k in THREAD_VARIABLES if k in os.environ}
    return {"cpu": cpu_name(), "cores": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(),
            "numpy": np.__version__, "load_avg": load, "thread_env": threads}


def git_commit() -> dict:
    """The checkout's commit and whether ``cfu/`` has uncommitted changes (provenance of results)."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--", "cfu"], cwd=root, capture_output=True, text=True, timeout=5).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": rev or None, "dirty": dirty}


def _call_into(queue, fn, args: tuple) -> None:
    try:
        queue.put(fn(*args))
    except BaseException as exc:  # noqa: BLE001 - reported by the parent
        queue.put({"error": f"{type(exc).__name__}: {exc}"})


def in_fresh_process(fn, *args):
    """``fn(*args)`` in a newly spawned process, so that thread pools (onnxruntime, OpenMP) of one
    measurement never spin against another's; its result, or ``{"error": ...}`` if it raised."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_call_into, args=(queue, fn, args))
    proc.start()
    result = queue.get()
    proc.join()
    return result
