"""Algorithm 1 end to end: level sets -> reachability graph -> pruning -> max flow -> policy."""

from __future__ import annotations

import logging
import os
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..grid import GridGeometry
from .collision import SdfChecker
from .config import SupervisionConfig
from .graph import Arcs, build_arcs, prune
from .levelsets import compute_level_sets
from .maxflow import solve_transition
from .policy import PolicyTable

__all__ = ["Supervision", "SupervisionRejected", "supervise", "open_space_table", "default_cache_dir"]

log = logging.getLogger(__name__)
F32 = np.float32


class SupervisionRejected(RuntimeError):
    """The scenario has no safe level set to the horizon (the message says why)."""


@dataclass
class Supervision:
    """Safe level sets and the max-flow policy of one scenario.

    Attributes:
        cells: per level ``t = 0..T``, the live (pruned) cells ``(n_t, 3)``.
        table: the policy of levels ``0..T-1`` (cells with positive outflow).
        flow_ratio: per transition ``t -> t+1``.
        counts_unpruned: cells per level before pruning.
        arcs: live arcs per transition (kept for tests and diagnostics).
        flows: flow on each live arc per transition.
        seconds: wall time per phase.
    """

    config: SupervisionConfig
    cells: list[np.ndarray]
    table: PolicyTable
    flow_ratio: list[float]
    counts_unpruned: list[int]
    arcs: list[Arcs] = field(repr=False, default_factory=list)
    flows: list[np.ndarray] = field(repr=False, default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def counts(self) -> list[int]:
        return [len(c) for c in self.cells]


def supervise(
    config: SupervisionConfig,
    sdf: np.ndarray | None = None,
    geometry: GridGeometry | None = None,
    keep_graph: bool = False,
) -> Supervision:
    """Supervision for a local SDF (robot at the origin facing +x), or for open space.

    Raises :class:`SupervisionRejected` when the start collides or no safe state survives to
    the last level.
    """
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    levels = compute_level_sets(config, sdf, geometry)
    seconds["level_sets"] = time.perf_counter() - t0
    if levels.rejected:
        raise SupervisionRejected(levels.rejected)
    checker = None
    if sdf is not None:
        assert geometry is not None  # compute_level_sets refused an SDF without it
        checker = SdfChecker(sdf, geometry, config.inflation_m, config.segment_points, config.check_segments)
    t1 = time.perf_counter()
    arcs = build_arcs(levels, checker)
    seconds["graph"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    alive, live_arcs = prune(levels, arcs)
    if not alive[0].any():
        raise SupervisionRejected("the start state has no safe continuation to the last level")
    if not alive[-1].any():
        raise SupervisionRejected(f"level {config.steps} is empty after pruning")
    # Compact rows to the live cells.
    new_row = []
    cells = []
    for t, mask in enumerate(alive):
        remap = np.full(len(mask), -1, dtype=np.int64)
        remap[mask] = np.arange(int(mask.sum()))
        new_row.append(remap)
        cells.append(levels.cells[t][mask])
    live_arcs = [Arcs(new_row[t][a.src], new_row[t + 1][a.dst], a.action_bin, a.miss) for t, a in enumerate(live_arcs)]
    seconds["prune"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    n_act = config.n_actions
    rows_cells, rows_level, rows_probs, ratios, flows_all = [], [], [], [], []
    for t, a in enumerate(live_arcs):
        n_t, n_t1 = len(cells[t]), len(cells[t + 1])
        flows, _total, ratio = solve_transition(config.flow, n_t, n_t1, a.src, a.dst, a.miss)
        ratios.append(ratio)
        flows_all.append(flows)
        out = np.bincount(a.src, weights=flows, minlength=n_t)
        probs = np.zeros((n_t, n_act), dtype=np.float64)
        np.add.at(probs, (a.src, a.action_bin.astype(np.int64)), flows)
        has = out > 0
        probs = probs[has] / out[has, None]
        rows_cells.append(cells[t][has])
        rows_level.append(np.full(int(has.sum()), t, dtype=np.int16))
        rows_probs.append(probs.astype(F32))
    seconds["max_flow"] = time.perf_counter() - t3
    table = PolicyTable(config, np.concatenate(rows_cells), np.concatenate(rows_level), np.concatenate(rows_probs))
    seconds["total"] = time.perf_counter() - t0
    return Supervision(
        config,
        cells,
        table,
        ratios,
        levels.counts,
        live_arcs if keep_graph else [],
        flows_all if keep_graph else [],
        seconds,
    )


def default_cache_dir() -> Path:
    """Where computed tables are cached: ``$CFU_CACHE_DIR`` or ``~/.cache/cfu-onboard``."""
    return Path(os.environ.get("CFU_CACHE_DIR", Path.home() / ".cache" / "cfu-onboard"))


def open_space_table(config: SupervisionConfig, cache_dir: str | Path | None = None) -> PolicyTable:
    """The open-space (C-Uniform) policy table for ``config``, computed once and cached on disk
    under a hash of the dynamics configuration."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache / f"cuniform_{config.dynamics_key()}.npz"
    if path.exists():
        try:
            table = PolicyTable.load(path)
            if table.config.dynamics_key() == config.dynamics_key():
                return table
        except (OSError, ValueError, KeyError) as exc:
            log.warning("ignoring unreadable cached table %s (%s)", path, exc)
    t0 = time.perf_counter()
    sup = supervise(config)
    log.info("open-space table for %s: %s cells, %.1f s", config.dynamics_key(), sup.counts, time.perf_counter() - t0)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    sup.table.save(tmp)
    os.replace(tmp, path)
    return sup.table


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
