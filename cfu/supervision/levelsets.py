"""Reachable level sets (open space: C-Uniform) and safe level sets (with a local SDF: CFU).

For t = 1..T every continuous representative of level t-1 is propagated with every action;
steps that collide (end point or swept chord) are discarded; ``L[t]`` holds the cells reached
for the first time (minimum arrival time: levels are disjoint) whose
centre is collision-free. Every collision-free state propagates, also one whose cell was
reached earlier or whose cell centre collides: it is a distinct safe continuous state with its
own successors; only its cell is not a new node.
The number of continuous states grows as ``A^t``; it is bounded by
keeping, per cell, at most ``reps_per_cell`` representatives from distinct sub-cells of a grid
``rep_subdivisions`` times finer than the cells. Every cell that a survivor reaches keeps at
least one representative, so no cell of a level is lost; the bound only thins states inside a
cell (``tests/test_supervision.py`` measures what that costs against finer settings).

Thinning picks different representatives when obstacles remove some candidates, so a handful
of cells (about 0.02 % in cluttered scenes) could be reached with obstacles that the thinned
open-space construction never reaches. Safe level sets are therefore restricted to the
open-space domain (the cells of the open-space level sets, the C-Uniform reachable set), which
makes them a subset of it by construction, as the definition requires.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..dynamics import wrap_angle
from ..grid import GridGeometry
from .collision import SdfChecker
from .config import Discretisation, SupervisionConfig

__all__ = ["LevelSets", "compute_level_sets", "open_space_level_sets", "bound_representatives"]

F32 = np.float32


@dataclass
class LevelSets:
    """Cells of each level ``t = 0..T`` (``(n_t, 3)`` int64 ``(ix, iy, ith)``), disjoint across levels."""

    config: SupervisionConfig
    disc: Discretisation
    cells: list[np.ndarray]
    representatives: list[int] = field(default_factory=list)
    seconds: float = 0.0
    rejected: str | None = None

    @property
    def counts(self) -> list[int]:
        return [len(c) for c in self.cells]

    def level_volume(self) -> np.ndarray:
        """Dense int8 volume: the level of each cell, -1 where none."""
        vol = np.full(self.disc.volume_size, -1, dtype=np.int8)
        for t, cells in enumerate(self.cells):
            flat, _ = self.disc.flat(cells)
            vol[flat] = t
        return vol


def _hash_order(keys: np.ndarray) -> np.ndarray:
    """A deterministic pseudo-random tie-break (splitmix-style) for choosing among sub-cells."""
    z = keys.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    z ^= z >> np.uint64(31)
    z *= np.uint64(0xBF58476D1CE4E5B9)
    return z ^ (z >> np.uint64(27))


def bound_representatives(
    states: np.ndarray, cell_flat: np.ndarray, config: SupervisionConfig
) -> np.ndarray:
    """Indices of the states kept as representatives: one per occupied sub-cell, at most
    ``reps_per_cell`` per cell, chosen deterministically at random among its sub-cells."""
    s = config.rep_subdivisions
    q = np.empty((len(states), 3), dtype=np.int64)
    q[:, 0] = np.floor(states[:, 0] * (s / config.cell_xy_m))
    q[:, 1] = np.floor(states[:, 1] * (s / config.cell_xy_m))
    q[:, 2] = np.floor((states[:, 2] + np.pi) * (s / config.cell_theta_rad))
    sub = (q[:, 0] * 1_000_003 + q[:, 1]) * 100_003 + q[:, 2]
    _, first = np.unique(sub, return_index=True)
    if config.reps_per_cell >= s**3:
        return first
    order = np.lexsort((_hash_order(sub[first]), cell_flat[first]))
    idx = first[order]
    cells_sorted = cell_flat[idx]
    start = np.r_[0, np.flatnonzero(np.diff(cells_sorted)) + 1]
    rank = np.arange(len(idx)) - np.repeat(start, np.diff(np.r_[start, len(idx)]))
    return idx[rank < config.reps_per_cell]


def compute_level_sets(
    config: SupervisionConfig,
    sdf: np.ndarray | None = None,
    geometry: GridGeometry | None = None,
    chunk_states: int = 1 << 20,
) -> LevelSets:
    """Level sets from the origin facing +x: open space when ``sdf`` is None, else safe level
    sets restricted to the open-space domain."""
    t0 = time.perf_counter()
    disc = Discretisation.for_config(config)
    checker = None
    level_of = np.full(disc.volume_size, -1, dtype=np.int8)
    if sdf is not None:
        if geometry is None:
            raise ValueError("an SDF needs its geometry")
        checker = SdfChecker(sdf, geometry, config.inflation_m, config.segment_points, config.check_segments)
        # Cells outside the open-space domain are marked as visited at level -2: never new.
        level_of[open_space_level_sets(config).level_volume() < 0] = -2
    dth = config.heading_increments_rad.astype(F32)
    vdt = F32(config.step_m)
    n_act = config.n_actions

    x0 = np.zeros((1, 3), dtype=F32)
    c0 = disc.index(x0)
    if checker is not None:
        d_start = checker.at(x0[:, :2])
        if d_start[0] <= config.inflation_m:
            return LevelSets(config, disc, [c0[:0]], [], time.perf_counter() - t0, "start state collides")
    else:
        d_start = np.full(1, np.inf, dtype=F32)
    flat0, _ = disc.flat(c0)
    level_of[flat0] = 0
    cells = [c0]
    reps, reps_sdf = x0, d_start.astype(F32)
    n_reps = [1]

    for t in range(1, config.steps + 1):
        kept_states, kept_flat, kept_sdf = [], [], []
        per_chunk = max(1, chunk_states // n_act)
        for s in range(0, len(reps), per_chunk):
            r = reps[s : s + per_chunk]
            th = wrap_angle(r[:, 2:3] + dth[None, :])
            nxt: np.ndarray = np.empty((len(r), n_act, 3), dtype=F32)
            nxt[..., 0] = r[:, 0:1] + vdt * np.cos(th)
            nxt[..., 1] = r[:, 1:2] + vdt * np.sin(th)
            nxt[..., 2] = th
            nxt = nxt.reshape(-1, 3)
            ok = np.ones(len(nxt), dtype=bool)
            d1 = np.full(len(nxt), np.inf, dtype=F32)
            if checker is not None:
                p0 = np.repeat(r[:, :2], n_act, axis=0)
                d0 = np.repeat(reps_sdf[s : s + per_chunk], n_act)
                hit, d1 = checker.steps_collide(p0, d0, nxt[:, :2])
                ok = ~hit
            idx = disc.index(nxt)
            flat, inside = disc.flat(idx)
            ok &= inside
            kept_states.append(nxt[ok])
            kept_flat.append(flat[ok])
            kept_sdf.append(d1[ok])
        states = np.concatenate(kept_states) if kept_states else np.zeros((0, 3), F32)
        flat = np.concatenate(kept_flat) if kept_flat else np.zeros(0, np.int64)
        dist = np.concatenate(kept_sdf) if kept_sdf else np.zeros(0, F32)
        # New cells form L[t]; a cell reached earlier keeps its (minimum) level, but its states
        # still propagate: they are distinct continuous states whose successors may be new.
        mark = np.zeros(disc.volume_size, dtype=bool)
        mark[flat[level_of[flat] == -1]] = True
        level_flat = np.flatnonzero(mark)
        level_cells = disc.unflat(level_flat)
        if checker is not None and config.check_cell_centre and len(level_cells):
            centre_ok = checker.at(disc.centre(level_cells)[:, :2]) > config.inflation_m
            level_flat, level_cells = level_flat[centre_ok], level_cells[centre_ok]
        level_of[level_flat] = t
        cells.append(level_cells)
        # Every collision-free state continues, also one in a cell whose centre collides (the
        # cell is no node, but the state is safe); only states outside the domain stop.
        keep = level_of[flat] != -2
        states, flat, dist = states[keep], flat[keep], dist[keep]
        if len(level_cells) == 0:
            n_reps.extend([0] * (config.steps + 1 - t))
            cells.extend([level_cells] * (config.steps - t))
            return LevelSets(config, disc, cells, n_reps, time.perf_counter() - t0, f"level {t} is empty")
        if t < config.steps:
            keep = bound_representatives(states, flat, config)
            reps, reps_sdf = states[keep], dist[keep]
            n_reps.append(len(keep))
        else:
            n_reps.append(0)
    return LevelSets(config, disc, cells, n_reps, time.perf_counter() - t0)


@lru_cache(maxsize=4)
def open_space_level_sets(config: SupervisionConfig) -> LevelSets:
    """The open-space level sets of a configuration, computed once per process."""
    return compute_level_sets(config)
