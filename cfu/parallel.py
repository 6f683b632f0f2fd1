"""Run independent work items on local cores, or on a Ray cluster when asked to.

Both backends take a picklable module-level function and an iterable of items and yield
``(item, result)`` pairs as they complete; callers make their jobs resumable by skipping items
whose results are already on disk.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from typing import Any, Callable, Iterable, Iterator

__all__ = ["map_unordered", "default_workers"]


def default_workers() -> int:
    """Cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def _call(args: tuple[Callable, Any]) -> tuple[Any, Any]:
    fn, item = args
    return item, fn(item)


def map_unordered(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    workers: int | None = None,
    backend: str = "local",
    ray_address: str | None = None,
) -> Iterator[tuple[Any, Any]]:
    """Yield ``(item, fn(item))`` in completion order.

    ``backend="local"`` runs ``workers`` processes (1 = in this process, easiest to debug);
    ``backend="ray"`` submits one Ray task per item to ``ray_address`` (``None`` = start or join a
    local Ray instance; ``"auto"`` = the running cluster).
    """
    items = list(items)
    if backend == "ray":
        yield from _ray_map(fn, items, ray_address)
        return
    if backend != "local":
        raise ValueError(f"unknown backend {backend!r} (use 'local' or 'ray')")
    workers = default_workers() if workers is None else workers
    if workers <= 1 or len(items) <= 1:
        for item in items:
            yield item, fn(item)
        return
    # Threads inside each worker would fight over the same cores.
    env_backup = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    for k in env_backup:
        os.environ[k] = "1"
    try:
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ctx.Pool(workers, maxtasksperchild=200) as pool:
            yield from pool.imap_unordered(_call, [(fn, item) for item in items], chunksize=1)
    finally:
        for k, v in env_backup.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _ray_map(fn: Callable[[Any], Any], items: list[Any], address: str | None) -> Iterator[tuple[Any, Any]]:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - optional
        raise RuntimeError("the ray backend needs Ray: pip install 'cfu-onboard[distributed]'") from exc
    if not ray.is_initialized():
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(_call)
    pending = {remote.remote((fn, item)): item for item in items}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            pending.pop(ref)
            yield ray.get(ref)
