"""Run independent work items on local cores, or on a Ray cluster when asked to.

:class:`Parallel` is the one description of how: the local worker count, the backend and the Ray
cluster's address, given once on every command that fans out (``cfu dataset``, ``cfu supervise``,
``cfu eval``: :meth:`Parallel.add_arguments`) and passed on as one value. :meth:`Parallel.map`
takes a picklable module-level function and an iterable of items and yields ``(item, result)``
pairs as they complete; callers make their jobs resumable by skipping items whose results are
already on disk.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from .errors import UserError
from .memory import collector_frozen

__all__ = ["Parallel", "BACKENDS", "map_unordered", "default_workers"]

#: ``local``: processes on this machine (multiprocessing); ``ray``: tasks on a Ray cluster.
BACKENDS = ("local", "ray")


def default_workers() -> int:
    """Cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class Parallel:
    """How a job's independent items run: on this machine's cores, or as tasks on a Ray cluster.

    Ray is the distributed engine. Across machines the items go to Ray as one task each and Ray
    schedules, places, retries and collects them; this module adds no scheduler, queue or wire
    protocol of its own, and a need beyond what Ray offers is met by configuring Ray, not by
    growing one here. On one machine a multiprocessing pool does the same without a cluster.

    Attributes:
        workers: local worker processes (``backend="local"``); 1 runs the items in this process,
            in order (easiest to debug); None: the cores this process may use
            (:func:`default_workers`). Ray sizes its own workers, so ``backend="ray"`` ignores it.
        backend: one of :data:`BACKENDS`.
        ray_address: the Ray cluster (``backend="ray"``): None starts or joins a local Ray
            instance, ``"auto"`` joins the running cluster, or e.g. ``"ray://head:10001"``.
    """

    workers: int | None = None
    backend: str = "local"
    ray_address: str | None = None

    def __post_init__(self) -> None:
        w = self.workers
        if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 1):
            raise UserError(f"Parallel.workers (--workers): must be an integer >= 1 (None: all cores), got {w!r}")
        if self.backend not in BACKENDS:
            raise UserError(f"Parallel.backend (--backend): unknown backend {self.backend!r} (use 'local' or 'ray')")
        address = self.ray_address
        if address is not None and (not isinstance(address, str) or not address):
            raise UserError(f"Parallel.ray_address (--ray-address): must be a Ray address, got {address!r}")

    @property
    def n_workers(self) -> int:
        """The local worker processes this runs with: ``workers``, or the cores available."""
        return default_workers() if self.workers is None else self.workers

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[Any, Any]]:
        """Yield ``(item, fn(item))`` in completion order (``fn`` and the items must pickle)."""
        return _map(fn, list(items), self)

    @staticmethod
    def add_arguments(p: argparse.ArgumentParser) -> None:
        """The options ``--workers``, ``--backend`` and ``--ray-address`` (read with :meth:`from_args`)."""
        p.add_argument("--workers", type=int, default=default_workers(),
                       help="local worker processes, 1 = in this process (default: the cores available, %(default)s)")
        p.add_argument("--backend", choices=BACKENDS, default="local",
                       help="local processes, or Ray tasks on the cluster at --ray-address (default: %(default)s)")
        p.add_argument("--ray-address", default=None,
                       help="Ray cluster address ('auto': the running cluster; default: start or join a local one)")

    @staticmethod
    def from_args(args: argparse.Namespace) -> Parallel:
        """The settings given by :meth:`add_arguments`' options."""
        return Parallel(args.workers, args.backend, args.ray_address)


def map_unordered(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    workers: int | None = None,
    backend: str = "local",
    ray_address: str | None = None,
) -> Iterator[tuple[Any, Any]]:
    """``Parallel(workers, backend, ray_address).map(fn, items)``: the same, from the three settings."""
    return Parallel(workers, backend, ray_address).map(fn, items)


def _map(fn: Callable[[Any], Any], items: list[Any], parallel: Parallel) -> Iterator[tuple[Any, Any]]:
    if parallel.backend == "ray":
        yield from _ray_map(fn, items, parallel.ray_address)
        return
    workers = parallel.n_workers
    if workers <= 1 or len(items) <= 1:
        for item in items:
            yield item, fn(item)
        return
    # Threads inside each worker would fight over the same cores.
    env_backup = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    for k in env_backup:
        os.environ[k] = "1"
    # The parent's objects (modules, maps, models: hundreds of thousands) are never garbage in a
    # worker: frozen before the fork, no collection in a worker walks them or touches their
    # copy-on-write pages (the ``gc.freeze`` docs' advice; a process that had not frozen them spent
    # 3 ms of a 7.8 ms CFU-MPPI cycle in collections).
    try:
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with collector_frozen(), ctx.Pool(workers, maxtasksperchild=200) as pool:
            yield from pool.imap_unordered(_call, [(fn, item) for item in items], chunksize=1)
    finally:
        for k, v in env_backup.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _call(args: tuple[Callable, Any]) -> tuple[Any, Any]:
    fn, item = args
    return item, fn(item)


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
