"""Collision tests of fixed-speed steps against a local SDF, as the reference does them, only cheaper.

A step moves the position along a straight chord (heading is updated first), so the reference's
test is: the end point and ``segment_points`` evenly spaced interior points must all have
``sdf > inflation`` under bilinear lookup. Two bounds let most steps skip the interior points
without changing a single answer:

* The bilinear interpolant of an EDT grid is sqrt(2)-Lipschitz over cells whose four corners
  are free, and is at most ``sqrt(2) * res`` in any cell that touches an occupied pixel. Hence
  a point ``q`` within ``r`` of ``c`` is safe whenever ``sdf(c) > sqrt(2) * (r + res) + inflation``.
* Applied from both ends of a segment of length ``l``: the segment is safe whenever
  ``sdf(p0) + sdf(p1) > sqrt(2) * (l + 2 * res) + 2 * inflation``.
"""

from __future__ import annotations

import math

import numpy as np

from ..grid import GridGeometry, bilinear

SQRT2 = math.sqrt(2.0)
F32 = np.float32


class SdfChecker:
    """Bilinear SDF lookups and step collision tests for one local map."""

    def __init__(self, sdf: np.ndarray, geometry: GridGeometry, inflation_m: float, segment_points: int, check_segments: bool):
        self.sdf = np.ascontiguousarray(sdf, dtype=F32)
        self.geometry = geometry
        self.inflation_m = float(inflation_m)
        self.segment_points = int(segment_points) if check_segments else 0
        self.res = float(geometry.resolution_m)

    def at(self, xy: np.ndarray) -> np.ndarray:
        return bilinear(self.sdf, self.geometry, xy)

    def clear_radius(self, centres_sdf: np.ndarray, radius_m: float) -> np.ndarray:
        """Whether every point within ``radius_m`` of each centre is safe (from the centre's SDF)."""
        return centres_sdf > SQRT2 * (radius_m + self.res) + self.inflation_m

    def steps_collide(self, p0: np.ndarray, d0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Collision of steps ``p0 -> p1`` (``(N, 2)``) given ``d0 = sdf(p0)``; returns ``(hit, sdf(p1))``.

        Interior points are looked up only where neither end point's distance certifies them:
        point ``q`` at fraction ``f`` is safe if ``sdf(p0) > sqrt(2) (f l + res) + inflation`` or
        ``sdf(p1) > sqrt(2) ((1 - f) l + res) + inflation``.
        """
        d1 = self.at(p1)
        hit = d1 <= self.inflation_m
        n = self.segment_points
        if n > 0:
            length = np.sqrt(((p1 - p0) ** 2).sum(axis=-1))
            unsure = ~hit & (d0 + d1 <= SQRT2 * (length + 2.0 * self.res) + 2.0 * self.inflation_m)
            if unsure.any():
                idx = np.flatnonzero(unsure)
                frac = np.arange(1, n + 1, dtype=F32) / F32(n + 1)
                seg_len = length[idx, None]
                margin = F32(SQRT2 * self.res + self.inflation_m)
                need = (d0[idx, None] <= SQRT2 * frac * seg_len + margin) & (d1[idx, None] <= SQRT2 * (1 - frac) * seg_len + margin)
                seg, k = np.nonzero(need)
                if len(seg):
                    a = p0[idx[seg]]
                    pts = a + (p1[idx[seg]] - a) * frac[k, None]
                    bad = self.at(pts) <= self.inflation_m
                    hit[idx[seg[bad]]] = True
        return hit, d1
