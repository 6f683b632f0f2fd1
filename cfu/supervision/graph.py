"""Reachability graph between consecutive level sets, and pruning of inevitable-collision states.

Arcs (``docs/method.md`` section 4): from each cell centre of ``L[t]`` take 27 points at
``+-threshold/2.01`` per axis, propagate each with every action, and add one arc per distinct
cell of ``L[t+1]`` reached by a collision-free step.

Cell centres sit on integer multiples of the thresholds, so the cell reached from a cell
depends only on its heading index, never on its position: ``round((c + d)/h) = c/h +
round(d/h)``. The successors of every heading are therefore tabulated once per dynamics
configuration (:class:`TransitionTable`), and building the graph reduces to adding offsets and
looking cells up in a dense volume. Only steps near obstacles need collision tests, and those
reuse the tabulated end points.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..dynamics import inverse_steering, wrap_angle
from .collision import SdfChecker
from .config import Discretisation, SupervisionConfig
from .levelsets import LevelSets

__all__ = ["TransitionTable", "transition_table", "Arcs", "build_arcs", "prune"]

F32 = np.float32


@dataclass(frozen=True)
class TransitionTable:
    """Successors of a cell per heading index (index ``k + n/2 - 1`` for heading index ``k``).

    Attributes:
        pert: ``(P, 3)`` perturbations of the cell centre (27 points).
        end_xy: ``(H, P, A, 2)`` end points relative to the cell centre.
        offset_id: ``(H, P, A)`` which successor offset each (point, action) reaches.
        offsets: ``(H, J, 3)`` successor offsets ``(dix, diy, ith)`` (``ith`` absolute), padded.
        n_offsets: ``(H,)`` valid offsets per heading.
        offset_bin: ``(H, J)`` action bin of the inverse dynamics between the two cell centres.
        offset_miss: ``(H, J)`` how far the cell centre, stepped with that bin, lands from the
            successor's centre, in cells (the largest of x, y and heading; <= 0.5 is inside):
            how faithfully a state that follows the arc's action reaches its cell.
        first_pair: ``(H, J)`` flat ``(point, action)`` index of the step that lands closest to
            each successor's centre (tried first in collision checks).
        reach_m: farthest distance from the centre of any point a step passes through.
    """

    pert: np.ndarray
    end_xy: np.ndarray
    offset_id: np.ndarray
    offsets: np.ndarray
    n_offsets: np.ndarray
    offset_bin: np.ndarray
    offset_miss: np.ndarray
    first_pair: np.ndarray
    reach_m: float


@lru_cache(maxsize=8)
def transition_table(config: SupervisionConfig) -> TransitionTable:
    disc = Discretisation.for_config(config)
    h = config.n_headings
    half = h // 2
    thr = np.array(config.thresholds) / config.perturbation_divisor
    pert = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.float64) * thr
    dth = config.heading_increments_rad
    bins = config.actions_rad.astype(np.float64)
    vdt = config.step_m
    n_p, n_a = len(pert), config.n_actions
    end_xy = np.empty((h, n_p, n_a, 2), dtype=F32)
    offset_id = np.empty((h, n_p, n_a), dtype=np.int16)
    per_heading = []
    for slot in range(h):
        k = slot - (half - 1)
        theta_c = k * config.cell_theta_rad
        th = wrap_angle(theta_c + pert[:, 2:3] + dth[None, :])
        x = pert[:, 0:1] + vdt * np.cos(th)
        y = pert[:, 1:2] + vdt * np.sin(th)
        end_xy[slot, ..., 0] = x
        end_xy[slot, ..., 1] = y
        tgt = np.stack([np.rint(x / config.cell_xy_m), np.rint(y / config.cell_xy_m), disc.heading_index(th)], -1)
        tgt = tgt.astype(np.int64).reshape(-1, 3)
        uniq, inverse = np.unique(tgt, axis=0, return_inverse=True)
        offset_id[slot] = inverse.reshape(n_p, n_a)
        centre_from = np.array([0.0, 0.0, theta_c])
        centre_to = np.stack([uniq[:, 0] * config.cell_xy_m, uniq[:, 1] * config.cell_xy_m, uniq[:, 2] * config.cell_theta_rad], -1)
        _, steer = inverse_steering(centre_from, centre_to, config.dt_s, config.wheelbase_m)
        bin_idx = np.abs(steer.astype(np.float64)[:, None] - bins[None, :]).argmin(axis=1)
        th_c = wrap_angle(theta_c + dth[bin_idx])
        miss_c = np.maximum.reduce([
            np.abs(vdt * np.cos(th_c) - centre_to[:, 0]) / config.cell_xy_m,
            np.abs(vdt * np.sin(th_c) - centre_to[:, 1]) / config.cell_xy_m,
            np.abs(wrap_angle(th_c - centre_to[:, 2])) / config.cell_theta_rad,
        ])
        miss = np.hypot(x.reshape(-1) - centre_to[inverse, 0], y.reshape(-1) - centre_to[inverse, 1])
        first = np.zeros(len(uniq), dtype=np.int64)
        order = np.lexsort((miss, inverse))
        starts_of = np.r_[0, np.flatnonzero(np.diff(inverse[order])) + 1]
        first[inverse[order][starts_of]] = order[starts_of]
        per_heading.append((uniq, bin_idx, first, miss_c))
    j_max = max(len(u) for u, _, _, _ in per_heading)
    offsets = np.zeros((h, j_max, 3), dtype=np.int64)
    offset_bin = np.zeros((h, j_max), dtype=np.int16)
    offset_miss = np.zeros((h, j_max), dtype=F32)
    first_pair = np.zeros((h, j_max), dtype=np.int32)
    n_offsets = np.zeros(h, dtype=np.int64)
    for slot, (uniq, bin_idx, first, miss_c) in enumerate(per_heading):
        offsets[slot, : len(uniq)] = uniq
        offset_bin[slot, : len(uniq)] = bin_idx
        offset_miss[slot, : len(uniq)] = miss_c
        first_pair[slot, : len(uniq)] = first
        n_offsets[slot] = len(uniq)
    reach = float(max(np.hypot(*end_xy.reshape(-1, 2).T).max(), np.hypot(pert[:, 0], pert[:, 1]).max()))
    return TransitionTable(pert.astype(F32), end_xy, offset_id, offsets, n_offsets, offset_bin, offset_miss, first_pair, reach)


@dataclass
class Arcs:
    """Arcs of one transition ``t -> t+1``: rows into ``L[t]`` and ``L[t+1]``, the action bin, and
    how far the source's centre lands from the destination's centre under it (in cells)."""

    src: np.ndarray
    dst: np.ndarray
    action_bin: np.ndarray
    miss: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.src)

    def select(self, keep: np.ndarray) -> Arcs:
        return Arcs(self.src[keep], self.dst[keep], self.action_bin[keep], None if self.miss is None else self.miss[keep])


def build_arcs(
    levels: LevelSets, checker: SdfChecker | None, chunk_cells: int = 2048
) -> list[Arcs]:
    """Arcs of every transition of ``levels`` (collision-checked when ``checker`` is given)."""
    config, disc = levels.config, levels.disc
    table = transition_table(config)
    half = config.n_headings // 2
    row_of = np.full(disc.volume_size, -1, dtype=np.int32)
    arcs: list[Arcs] = []
    check = checker is not None and config.check_edges
    for t in range(config.steps):
        src_cells, dst_cells = levels.cells[t], levels.cells[t + 1]
        if len(src_cells) == 0 or len(dst_cells) == 0:
            arcs.append(Arcs(np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.int16), np.zeros(0, F32)))
            continue
        dst_flat, _ = disc.flat(dst_cells)
        row_of[dst_flat] = np.arange(len(dst_cells), dtype=np.int32)
        slot = src_cells[:, 2] + (half - 1)
        valid = np.arange(table.offsets.shape[1])[None, :] < table.n_offsets[slot][:, None]
        if check:
            assert checker is not None  # check needs one
            centres = disc.centre(src_cells)
            d_centre = checker.at(centres[:, :2])
            near = np.flatnonzero(~checker.clear_radius(d_centre, table.reach_m))
            for s in range(0, len(near), chunk_cells):
                rows = near[s : s + chunk_cells]
                valid[rows] = _collision_free_offsets(centres[rows], slot[rows], table, checker, valid.shape[1])
        tgt = src_cells[:, None, :2] + table.offsets[slot][:, :, :2]
        tgt_cells = np.concatenate([tgt, table.offsets[slot][:, :, 2:3]], axis=-1)
        flat, inside = disc.flat(tgt_cells)
        dst = np.where(inside & valid, row_of[flat], -1)
        u, j = np.nonzero(dst >= 0)
        arcs.append(Arcs(u.astype(np.int32), dst[u, j].astype(np.int32), table.offset_bin[slot[u], j], table.offset_miss[slot[u], j]))
        row_of[dst_flat] = -1
    return arcs


def _collision_free_offsets(
    centres: np.ndarray, slot: np.ndarray, table: TransitionTable, checker: SdfChecker, j_max: int
) -> np.ndarray:
    """``(n, J)``: successor offsets reached by at least one collision-free step.

    An offset needs ONE free step, so each is first tried with its most central step
    (``table.first_pair``); only offsets whose first try collides test their other steps.
    """
    n = len(centres)
    n_p, n_a = table.offset_id.shape[1:]
    starts = centres[:, None, :2] + table.pert[None, :, :2]  # (n, P, 2)
    d_start = checker.at(starts).reshape(n, n_p)
    out = np.zeros((n, j_max), dtype=bool)

    def try_pairs(cell: np.ndarray, pair: np.ndarray) -> np.ndarray:
        p_idx, a_idx = pair // n_a, pair % n_a
        s = slot[cell]
        p0 = starts[cell, p_idx]
        d0 = d_start[cell, p_idx]
        p1 = centres[cell, :2] + table.end_xy[s, p_idx, a_idx]
        hit, _ = checker.steps_collide(p0, d0, p1)
        free = ~hit & (d0 > checker.inflation_m)
        out[cell[free], table.offset_id[s[free], p_idx[free], a_idx[free]]] = True
        return free

    # Round 1: the first pair of every valid offset.
    cell, j = np.nonzero(np.arange(j_max)[None, :] < table.n_offsets[slot][:, None])
    try_pairs(cell, table.first_pair[slot[cell], j].astype(np.int64))
    # Round 2: every other pair of the offsets still unreached.
    pair_cell = np.repeat(np.arange(n), n_p * n_a)
    pair = np.tile(np.arange(n_p * n_a), n)
    ids = table.offset_id[slot].reshape(-1)
    todo = ~out[pair_cell, ids] & (pair != table.first_pair[slot[pair_cell], ids])
    if todo.any():
        try_pairs(pair_cell[todo], pair[todo])
    return out


def prune(levels: LevelSets, arcs: list[Arcs]) -> tuple[list[np.ndarray], list[Arcs]]:
    """Remove inevitable-collision states: backward pass (no outgoing arc to a live node), then
    forward pass (no incoming arc from a live node). Returns live masks per level and live arcs."""
    steps = len(arcs)
    alive = [np.ones(len(c), dtype=bool) for c in levels.cells]
    for t in range(steps - 1, -1, -1):
        a = arcs[t]
        ok = alive[t + 1][a.dst]
        has_out = np.bincount(a.src[ok], minlength=len(alive[t])) > 0
        alive[t] &= has_out
    for t in range(1, steps + 1):
        a = arcs[t - 1]
        ok = alive[t - 1][a.src]
        has_in = np.bincount(a.dst[ok], minlength=len(alive[t])) > 0
        alive[t] &= has_in
    live = [a.select(alive[t][a.src] & alive[t + 1][a.dst]) for t, a in enumerate(arcs)]
    return alive, live
