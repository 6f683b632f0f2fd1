"""The compiled path: numba kernels for the hot loops, numpy as their reference and fallback.

Every kernel in this project has a numpy twin that tests compare it with (the same numbers to a
stated tolerance). Which one runs is decided once per process:

- numba imports (a core dependency: wheels for x86-64 and aarch64, Python 3.10+, no compiler on the
  machine) and ``CFU_JIT`` is not ``0``: the kernels, compiled on first use and cached on disk;
- otherwise the numpy path, with one log line that says why and that the cycle is slower.

The cache lives in ``NUMBA_CACHE_DIR`` when set, else under systemd's ``$CACHE_DIRECTORY`` (the
service's ``CacheDirectory=``), else ``~/.cache/cfu-onboard/numba``: a read-only site-packages (the
robot's install) cannot hold it. It must be chosen before numba is imported, which is why every
module imports numba through this one.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from .memory import keep_freed_memory

__all__ = ["AVAILABLE", "REASON", "enabled", "njit", "prange", "set_enabled", "describe", "threads"]

log = logging.getLogger(__name__)
F = TypeVar("F", bound=Callable[..., Any])


def _cache_dir() -> str:
    if os.environ.get("CACHE_DIRECTORY"):  # systemd's CacheDirectory= (may list several, ':'-separated)
        return str(Path(os.environ["CACHE_DIRECTORY"].split(":")[0]) / "numba")
    return str(Path.home() / ".cache" / "cfu-onboard" / "numba")


os.environ.setdefault("NUMBA_CACHE_DIR", _cache_dir())
keep_freed_memory()  # the kernels' loops allocate the same large arrays every cycle (cfu.memory)

REASON = ""
if os.environ.get("CFU_JIT", "1").strip().lower() in ("0", "off", "false", "no"):
    AVAILABLE = False
    REASON = "CFU_JIT=0"
else:
    try:
        import numba as _numba

        AVAILABLE = True
    except Exception as exc:  # an ImportError, or a numba that does not match the installed numpy
        AVAILABLE = False
        REASON = f"numba does not import ({type(exc).__name__}: {exc})"

_enabled = AVAILABLE
_warned = False


def enabled() -> bool:
    """Whether the compiled kernels run (numba imported and not switched off)."""
    global _warned
    if not _enabled and not _warned:
        _warned = True
        log.warning("compiled kernels off (%s): the numpy path runs, the control cycle is slower", REASON or "set_enabled(False)")
    return _enabled


def set_enabled(flag: bool) -> bool:
    """Switch the compiled path on or off (tests compare both); returns the previous setting.
    Switching on without numba raises RuntimeError."""
    global _enabled
    if flag and not AVAILABLE:
        raise RuntimeError(f"the compiled path is unavailable: {REASON}")
    previous, _enabled = _enabled, bool(flag)
    return previous


@contextmanager
def use(flag: bool) -> Iterator[None]:
    """The compiled path on (True) or off (False) inside the block, the previous setting after it
    (tests and benchmarks compare both paths)."""
    previous = set_enabled(flag)
    try:
        yield
    finally:
        set_enabled(previous)


def describe() -> str:
    """One line for benchmarks and logs: which path runs, and numba's version and threads."""
    if not _enabled:
        return f"numpy path ({REASON or 'switched off'})"
    layer = getattr(_numba.config, "THREADING_LAYER", "default")
    return f"numba {_numba.__version__} (threading layer {layer}, {_numba.get_num_threads()} threads)"


def njit(*args: Any, **kwargs: Any) -> Any:
    """``numba.njit`` with ``cache=True`` and ``nogil=True`` by default; without numba, the
    function itself (never called: callers check :func:`enabled` first)."""
    kwargs.setdefault("cache", True)
    kwargs.setdefault("nogil", True)
    if AVAILABLE:
        return _numba.njit(*args, **kwargs)
    if len(args) == 1 and callable(args[0]) and not kwargs.get("_signature"):
        return args[0]
    return lambda f: f


@contextmanager
def threads(n: int) -> Iterator[int]:
    """Run the ``parallel=True`` kernels called inside on up to ``n`` threads (numba's pool is
    started at most once, with ``NUMBA_NUM_THREADS`` threads); yields the count used."""
    if not AVAILABLE:
        yield 1
        return
    previous = _numba.get_num_threads()
    used = max(1, min(int(n), _numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]  # numba has no stubs
    _numba.set_num_threads(used)
    try:
        yield used
    finally:
        _numba.set_num_threads(previous)


prange: Any = _numba.prange if AVAILABLE else range  # without numba: the same loop, serial
