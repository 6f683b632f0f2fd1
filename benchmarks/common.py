"""Timing helpers for the benchmark scripts (medians and tails, never assertions)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import numpy as np


def timeit(fn: Callable[[], object], iters: int, warmup: int = 5) -> np.ndarray:
    """Wall times in ms of ``iters`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(iters)
    for i in range(iters):
        t0 = time.perf_counter()
        fn()
        out[i] = (time.perf_counter() - t0) * 1000.0
    return out


def stats(ms: np.ndarray) -> dict:
    return {
        "p50_ms": round(float(np.percentile(ms, 50)), 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
        "p99_ms": round(float(np.percentile(ms, 99)), 3),
        "max_ms": round(float(ms.max()), 3),
        "n": int(len(ms)),
    }


def machine() -> dict:
    from cfu.machine import describe

    return describe()


def dump(result: dict, path: str | None) -> None:
    text = json.dumps(result, indent=1)
    print(text)
    if path:
        with open(path, "w") as f:
            f.write(text)
