"""Small shared helpers for the drivers (no project imports)."""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import heapq
import itertools
import logging
import sys
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Generic, Optional, TypeVar

__all__ = ["RateLimitedLogger", "Fanout", "VirtualClock", "name_os_thread", "settle_future"]

T = TypeVar("T")

_PR_SET_NAME = 15
_libc = None


def settle_future(fut: asyncio.Future, result: Any, exc: BaseException | None) -> None:
    """Set ``fut``'s result or exception unless it is already done (cancelled by a waiter that gave
    up): the event loop's end of ``loop.call_soon_threadsafe`` from a worker thread."""
    if fut.done():
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(result)


def name_os_thread() -> None:
    """Give the calling thread's Python name (first 15 bytes) to the OS thread (Linux ``prctl``), so
    that ``top -H``, ``ps -L`` and ``/proc/PID/task/*/comm`` show which thread uses the CPU (and
    ``scripts/slowdown.sh robot-quota`` can tell the simulated world's threads from the robot's).
    Elsewhere, or if it fails, nothing happens."""
    global _libc
    if not sys.platform.startswith("linux"):
        return
    try:
        if _libc is None:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        _libc.prctl(_PR_SET_NAME, threading.current_thread().name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


class RateLimitedLogger:
    """Log a recurring problem at most once per ``interval_s`` (with a count of what was skipped).

    Malformed input is counted in a driver's stats; the log only says that it keeps happening.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0):
        self._logger = logger
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._skipped: dict[str, int] = {}

    def log(self, level: int, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self._interval_s:
            self._skipped[key] = self._skipped.get(key, 0) + 1
            return
        skipped = self._skipped.pop(key, 0)
        self._last[key] = now
        if skipped:
            msg = msg + " (%d similar messages suppressed)"
            args = args + (skipped,)
        self._logger.log(level, msg, *args)


class Fanout(Generic[T]):
    """Hand every published item to each subscriber's queue of ``maxsize``; a slow subscriber
    loses its oldest items, never the newest. :meth:`close` ends every subscription."""

    def __init__(self, maxsize: int):
        self.maxsize = maxsize
        self._queues: set[asyncio.Queue] = set()

    def publish(self, item: Optional[T]) -> int:
        """Offer ``item`` (``None`` = end) to every subscriber; returns how many items were dropped."""
        dropped = 0
        for q in list(self._queues):
            if q.full():
                try:
                    if q.get_nowait() is not None:
                        dropped += 1
                except asyncio.QueueEmpty:
                    pass
            q.put_nowait(item)
        return dropped

    def close(self) -> None:
        self.publish(None)

    async def subscribe(self) -> AsyncIterator[T]:
        q: asyncio.Queue = asyncio.Queue(maxsize=self.maxsize)
        self._queues.add(q)
        try:
            while True:
                item = await q.get()
                if item is None:
                    return
                yield item
        finally:
            self._queues.discard(q)


class VirtualClock:
    """Virtual monotonic time for running asyncio code deterministically, without real waiting.

    Inject it as a driver's clock: ``clock()`` returns the virtual time (s) and ``await
    clock.sleep(delay_s)`` suspends the caller until virtual time reaches now + ``delay_s``. Time moves
    only inside :meth:`run`, :meth:`run_until` and :meth:`advance`, which jump from one sleeper's
    wake-up to the next and let the event loop run the woken tasks in between. All the code under test
    must wait through :meth:`sleep` (or on tasks that do), never on real time.
    """

    _SETTLE_YIELDS = 8  # event-loop turns given to woken tasks before the next jump

    def __init__(self, start_s: float = 1000.0):
        self._now = float(start_s)
        self._sleepers: list[tuple[float, int, asyncio.Future]] = []
        self._seq = itertools.count()

    def __call__(self) -> float:
        return self._now

    async def sleep(self, delay_s: float) -> None:
        fut = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (self._now + max(0.0, float(delay_s)), next(self._seq), fut))
        await fut

    async def _settle(self) -> None:
        for _ in range(self._SETTLE_YIELDS):
            await asyncio.sleep(0)

    def _next_wake(self) -> Optional[float]:
        while self._sleepers and self._sleepers[0][2].done():  # cancelled sleepers
            heapq.heappop(self._sleepers)
        return self._sleepers[0][0] if self._sleepers else None

    def _wake_next(self) -> None:
        wake, _, fut = heapq.heappop(self._sleepers)
        self._now = max(self._now, wake)
        fut.set_result(None)

    async def run_until(self, predicate: Callable[[], bool], timeout_s: float) -> float:
        """Advance until ``predicate()`` holds; returns the virtual seconds that took.

        Raises ``TimeoutError`` after ``timeout_s`` of virtual time, ``RuntimeError`` if nothing waits
        on the clock while the predicate is still false (the code under test is stuck elsewhere).
        """
        t0 = self._now
        deadline = t0 + float(timeout_s)
        while True:
            await self._settle()
            if predicate():
                return self._now - t0
            wake = self._next_wake()
            if wake is None:
                raise RuntimeError("nothing waits on the virtual clock and the condition is not met")
            if wake > deadline:
                self._now = deadline
                raise TimeoutError(f"condition not met within {timeout_s} s of virtual time")
            self._wake_next()

    async def advance(self, duration_s: float) -> None:
        """Let ``duration_s`` of virtual time pass, waking every sleeper due meanwhile."""
        deadline = self._now + float(duration_s)
        while True:
            await self._settle()
            wake = self._next_wake()
            if wake is None or wake > deadline:
                break
            self._wake_next()
        self._now = deadline

    async def run(self, aw: Awaitable[T], timeout_s: float = 60.0) -> T:
        """Await ``aw`` while advancing virtual time (at most ``timeout_s`` of it); returns its result."""
        task: asyncio.Future[Any] = asyncio.ensure_future(aw)
        try:
            await self.run_until(task.done, timeout_s)
        except BaseException:
            task.cancel()
            raise
        return task.result()
