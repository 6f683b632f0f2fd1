"""The simulated LiDAR's ray march as one compiled loop per ray.

Numpy references: :func:`cfu.perception._first_hits_dense` (every sample) and
:func:`cfu.perception._first_hits_traced` (sphere tracing over the samples the map's clearance
proves free; the same first hits). :func:`first_hits` visits the samples the traced march visits,
each computed with the same float32 operations in the same order (``cos * k + col0``, clipped to
the padded grid, truncated), so the first occupied sample of every ray is the reference's exactly:
the tests compare them bit for bit. The directions (``cos``, ``-sin``) come from numpy, outside.

The simulator and the evaluation's sweeps ray-cast every cycle (720-1600 beams): in numpy this was
a third of a navigation episode's time, the array passes re-gathering the active rays per step.
"""

from __future__ import annotations

import numpy as np

from cfu import jit

__all__ = ["first_hits", "warm_up"]

F32 = np.float32


@jit.njit(error_model="numpy")
def _first_hits(occupied, skips, cos, msin, k, col0, row0, h, w):  # pragma: no cover - compiled
    n, m = cos.shape[0], k.shape[0]
    first = np.full(n, -1, np.int64)
    wp = w + 2
    hi_c, hi_r = np.float32(w + 1.0), np.float32(h + 1.0)
    zero = np.float32(0.0)
    for r in range(n):
        at = 0
        while at < m:
            col = cos[r] * k[at] + col0
            row = msin[r] * k[at] + row0
            col = min(max(col, zero), hi_c)
            row = min(max(row, zero), hi_r)
            pix = np.intp(row) * wp + np.intp(col)
            if occupied[pix]:
                first[r] = at
                break
            at += skips[pix]
    return first


def first_hits(occupied: np.ndarray, skips: np.ndarray, phi: np.ndarray, k: np.ndarray, col0, row0, h: int, w: int) -> np.ndarray:
    """Index of each ray's first sample in an occupied pixel (-1: none): ``occupied`` and ``skips``
    the padded grid's flat occupancy and per-pixel skips (all ones: the dense march), ``phi`` the
    rays' world angles (float32), ``k`` the samples' distances in pixels (float32)."""
    cos = np.cos(phi).astype(F32, copy=False)
    msin = (-np.sin(phi)).astype(F32, copy=False)
    return _first_hits(occupied, np.asarray(skips, np.int32), cos, msin, np.asarray(k, F32), F32(col0), F32(row0), int(h), int(w))


def warm_up() -> None:
    """Compile the kernel (at a few rays in a 4 x 4 grid)."""
    occ = np.pad(np.zeros((4, 4), bool), 1, constant_values=True).reshape(-1)
    first_hits(occ, np.ones(occ.size, np.int32), np.zeros(3, F32), np.arange(1, 9, dtype=F32), 2.5, 2.5, 4, 4)
