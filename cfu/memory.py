"""Keep freed memory in the process: glibc's allocator tuned for a loop that allocates the same
large arrays every cycle.

glibc serves a block above its mmap threshold (128 KiB, rising with the blocks freed, to at most
32 MiB) with a fresh ``mmap`` and returns it with ``munmap`` when freed, and trims the heap's top
above 128 KiB; the next cycle's array of that size then faults every page back in. The MPPI noise
of one cycle (2 x 2048 x 20 float32, 320 KiB) cost 1.08 ms drawn into fresh pages and 0.24 ms into
reused ones (:mod:`cfu.kernels.noise`, AMD EPYC, 2 cores, a VM where a page fault is dear).

:func:`keep_freed_memory` raises both thresholds (``mallopt``), as ``MALLOC_MMAP_THRESHOLD_`` and
``MALLOC_TRIM_THRESHOLD_`` in the environment would, so that freed blocks stay in the heap for
the next cycle: the process keeps its peak heap (a few hundred MiB here) instead of returning it.
:mod:`cfu.jit` applies it on import (every process that runs the kernels); ``CFU_MALLOC_TUNE=0``
leaves the allocator as it is. A no-op where the C library is not glibc.

:func:`collector_frozen` keeps the objects alive at its start out of the garbage collector's
reach for a block of work that never frees them (an evaluation pool's forked workers, a replay's
plans), so no collection in it walks them again.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["keep_freed_memory", "collector_frozen", "MMAP_THRESHOLD", "TRIM_THRESHOLD"]

#: Blocks below this come from the heap (reused when freed): 64 MiB, above any array of a cycle.
MMAP_THRESHOLD = 64 << 20
#: The heap's free top is returned to the system only above this: 512 MiB.
TRIM_THRESHOLD = 512 << 20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Tune glibc's allocator once per process (see the module docstring); whether it applied."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get("CFU_MALLOC_TUNE", "1").strip().lower() in ("0", "off", "false", "no"):
        return False
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or os.environ.get("MALLOC_TRIM_THRESHOLD_"):
        return False  # the environment's own tuning stands
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to tune
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _applied


@contextmanager
def collector_frozen() -> Iterator[None]:
    """Inside the block, every object alive at its start is out of the collector's reach
    (``gc.freeze``: a collection walks only what the block creates); after it, back in
    (``gc.unfreeze``: the caller's garbage is collected again)."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
