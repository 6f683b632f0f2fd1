"""The per-cycle local map: the scan's cells, the signed distance field and the costmap, and the
footprint table's box filter, compiled.

Numpy references: :func:`cfu.perception.rasterise_points` (hits marked through
:meth:`cfu.grid.GridGeometry.world_to_index`, dilated by a square), :func:`cfu.grid.signed_distance`
(two of scipy's exact Euclidean distance transforms) with the costmap of
:func:`cfu.perception.build_local_map`, and :class:`cfu.costs.FootprintTable`'s
``scipy.ndimage.uniform_filter`` (mode ``constant``). The callers run these kernels when
:func:`cfu.jit.enabled`.

Why they are exact, not merely close (``tests/test_kernels_perception.py`` asserts equality):

- the cells: the point-to-pixel arithmetic is the reference's, in the points' dtype (float32 for
  scans: numpy 2 computes ``float32 array - python float`` in float32), so a point on a cell edge
  lands where the reference puts it; the dilation marks each hit's square, the same set as the
  reference's shifted ORs;
- the SDF: squared distances between pixel centres are integers, found exactly by Felzenszwalb and
  Huttenlocher's separable lower envelope of parabolas, in integers only (the breakpoints are
  rationals compared by cross-multiplying: no division, no rounding); scipy computes
  ``sqrt`` of the same integer in float64, and ``(outside - inside) * resolution`` has one of the
  two terms 0, so ``float32(sqrt(d2) * resolution)`` (negated inside obstacles) is its value to the
  bit. The costmap compares that float32 SDF with the inflation radius in float32, as numpy does;
- the box filter: scipy's running sum per axis (axis 0, then axis 1; in float64, the window's sum
  divided by the size at each pixel, each pass rounded to float32), in the same order.
  A summed-area table would be cheaper by a few additions but rounds differently (1 ulp), and the
  obstacle critic's thresholds on the table must decide as the reference does.

The SDF's two transforms were ~90% of a cycle's perception at 1600 beams on the robot's
121 x 121 map (scipy's 1.13 ms of 1.26; this pass 0.27 ms, most of it the envelope of the free
space's transform, ~7 ns a pixel); the box filter 0.08 ms, here 0.03 (one core of the benchmark
machine, numba 0.68).
"""

from __future__ import annotations

import math

import numpy as np

from cfu import jit

__all__ = ["mark_cells", "signed_distance_costmap", "box_mean", "warm_up"]

F32 = np.float32
#: A row where fewer than one pixel in this many wants a distance searches outwards from each of
#: them instead of building the row's envelope (~8 ns a pixel): the SDF inside the scan's thin,
#: dilated hits costs a few pixels' search each.
SPARSE_ROW = 8
#: The envelope's end breakpoints (beyond any ``|num / den|`` of a map up to 4001 cells wide, and
#: ``FAR * den`` far inside int64).
FAR = 1 << 40


@jit.njit
def _mark(points, occ, origin_x, origin_y, inv, half, top, dilation):  # pragma: no cover - compiled
    h, w = occ.shape
    for i in range(points.shape[0]):
        # world_to_pixel then world_to_index, operation by operation in the points' dtype.
        col = (points[i, 0] - origin_x) * inv - half
        row = top - ((points[i, 1] - origin_y) * inv - half)
        fr = np.floor(row + half)  # a float: NaN and overflow fail the test below on any CPU
        fc = np.floor(col + half)
        if not (fr >= 0 and fr <= h - 1 and fc >= 0 and fc <= w - 1):
            continue
        r, c = int(fr), int(fc)
        for rr in range(max(r - dilation, 0), min(r + dilation, h - 1) + 1):
            for cc in range(max(c - dilation, 0), min(c + dilation, w - 1) + 1):
                occ[rr, cc] = True


def mark_cells(points: np.ndarray, shape: tuple[int, int], resolution_m: float, origin_xy_m: tuple[float, float], dilation_cells: int) -> np.ndarray:
    """Occupancy ``shape`` (bool) of the cells holding ``points (N, 2)`` (world frame of the grid),
    each hit dilated by a ``(2 d + 1)^2`` square; off-grid and non-finite points are dropped."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be (N, 2), got {pts.shape}")
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)  # what numpy's arithmetic with python floats makes of them
    t = pts.dtype.type
    occ = np.zeros(shape, dtype=bool)
    # A read-only or strided array would compile another signature (warm_up compiles these).
    _mark(np.require(pts, requirements=["C", "W"]), occ, t(origin_xy_m[0]), t(origin_xy_m[1]), t(1.0 / resolution_m), t(0.5), t(shape[0] - 1), int(dilation_cells))
    return occ


@jit.njit
def _envelope(f, out, fp, v, zn, zd):  # pragma: no cover - compiled
    """``out[q] = min_p (q - p)^2 + f[p]`` (int64): the lower envelope of the parabolas, in
    integers. Parabola ``v[k]`` is the lowest from the breakpoint ``zn[k] / zd[k]`` on (compared
    by cross-multiplying, ``zd > 0``; sentinels +-``FAR`` at both ends); ``fp``, ``v`` and the
    breakpoints are scratch of ``>= n + 1`` entries."""
    n = f.shape[0]
    for p in range(n):
        fp[p] = f[p] + p * p
    k = 0
    v[0] = 0
    zn[0], zd[0], zn[1], zd[1] = -FAR, 1, FAR, 1
    for q in range(1, n):
        p = v[k]
        num = fp[q] - fp[p]  # q's parabola lies below p's right of num / den
        den = 2 * (q - p)
        while num * zd[k] <= zn[k] * den:  # ... before p's own start: p is hidden
            k -= 1
            p = v[k]
            num = fp[q] - fp[p]
            den = 2 * (q - p)
        k += 1
        v[k] = q
        zn[k], zd[k], zn[k + 1], zd[k + 1] = num, den, FAR, 1
    k = 0
    for q in range(n):
        while zn[k + 1] < q * zd[k + 1]:  # q lies right of where parabola k + 1 takes over
            k += 1
        p = v[k]
        out[q] = (q - p) * (q - p) + f[p]


@jit.njit
def _squared_distance(occ, site, d2):  # pragma: no cover - compiled
    """``d2``: the squared distance (pixels, int64) from each pixel to the nearest pixel with
    ``occ == site`` (0 on them); at least one site must exist. Separable: the distance along each
    column, squared, then per row the lower envelope of ``(q - p)^2 + g[p]``."""
    h, w = occ.shape
    big = 2 * (h + w)  # a run above any real distance: its square beats no real candidate
    g = np.empty((h, w), np.int64)
    for c in range(w):  # the distance along the column to the nearest site above, then below
        g[0, c] = 0 if occ[0, c] == site else big
    for r in range(1, h):
        for c in range(w):
            g[r, c] = 0 if occ[r, c] == site else g[r - 1, c] + 1
    for r in range(h - 2, -1, -1):
        for c in range(w):
            g[r, c] = min(g[r, c], g[r + 1, c] + 1)
    fp, v, zn, zd = np.empty(w + 1, np.int64), np.empty(w + 1, np.int64), np.empty(w + 1, np.int64), np.empty(w + 1, np.int64)
    for r in range(h):
        row = g[r]
        wanted = 0
        for c in range(w):
            row[c] *= row[c]
            wanted += occ[r, c] != site
        if SPARSE_ROW * wanted < w:
            # Few pixels want a distance (the inside of thin obstacles): search outwards from
            # each, up to the best squared distance found (exact; others get 0).
            for q in range(w):
                if occ[r, q] == site:
                    d2[r, q] = 0
                    continue
                best = row[q]
                d = 1
                while d * d < best and (q >= d or q + d < w):
                    if q >= d:
                        best = min(best, row[q - d] + d * d)
                    if q + d < w:
                        best = min(best, row[q + d] + d * d)
                    d += 1
                d2[r, q] = best
        else:
            _envelope(row, d2[r], fp, v, zn, zd)


@jit.njit
def _sdf_costmap(occ, resolution, inflation, sdf, costmap):  # pragma: no cover - compiled
    h, w = occ.shape
    outside = np.empty((h, w), np.int64)
    inside = np.empty((h, w), np.int64)
    _squared_distance(occ, True, outside)
    _squared_distance(occ, False, inside)
    for r in range(h):
        for c in range(w):
            if occ[r, c]:
                d = np.float32(-(math.sqrt(inside[r, c]) * resolution))
            else:
                d = np.float32(math.sqrt(outside[r, c]) * resolution)
            sdf[r, c] = d
            costmap[r, c] = np.float32(1.0) if d <= inflation else np.float32(0.0)


def signed_distance_costmap(occupancy: np.ndarray, resolution_m: float, inflation_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(sdf, costmap)`` float32 of a 2-D occupancy with free and occupied pixels both present
    (the caller handles the uniform grids, as :func:`cfu.grid.signed_distance` does): the SDF in
    metres, > 0 free; the costmap 1 where the SDF <= ``inflation_m`` (compared in float32)."""
    occ = np.require(occupancy, dtype=bool, requirements=["C", "W"])
    if occ.ndim != 2:
        raise ValueError(f"occupancy must be 2-D, got {occ.shape}")
    if not occ.any() or occ.all():
        raise ValueError("occupancy must hold free and occupied pixels (a uniform grid has no distance field)")
    sdf = np.empty(occ.shape, F32)
    costmap = np.empty(occ.shape, F32)
    _sdf_costmap(occ, float(resolution_m), F32(inflation_m), sdf, costmap)
    return sdf, costmap


@jit.njit
def _box_columns(src, size, dst):  # pragma: no cover - compiled
    """scipy's uniform_filter1d along axis 0 (zeros beyond the ends, origin 0): per column a
    running float64 sum of the window (``+= entering - leaving``, scipy's order), divided by the
    size and rounded to float32. The columns run side by side (the inner loop), so the sums and
    divisions vectorise instead of waiting on one chain."""
    h, w = src.shape
    before = size // 2
    after = size - before - 1
    total = np.zeros(w, np.float64)
    for j in range(min(after + 1, h)):
        for c in range(w):
            total[c] += src[j, c]
    for c in range(w):
        dst[0, c] = np.float32(total[c] / size)
    for r in range(1, h):
        hi = r + after
        lo = r - before - 1
        if hi < h and lo >= 0:
            for c in range(w):
                total[c] += np.float64(src[hi, c]) - np.float64(src[lo, c])
        elif hi < h:
            for c in range(w):
                total[c] += np.float64(src[hi, c]) - 0.0
        elif lo >= 0:
            for c in range(w):
                total[c] += 0.0 - np.float64(src[lo, c])
        else:
            for c in range(w):
                total[c] += 0.0
        for c in range(w):
            dst[r, c] = np.float32(total[c] / size)


@jit.njit
def _box_mean(image, size, out, pad):  # pragma: no cover - compiled
    h, w = image.shape
    first = np.empty((h, w), np.float32)
    _box_columns(image, size, first)  # axis 0 first, as scipy filters axis by axis
    across = np.ascontiguousarray(first.T)
    second = np.empty((w, h), np.float32)
    _box_columns(across, size, second)
    for r in range(h):
        for c in range(w):
            out[r + pad, c + pad] = second[c, r]


def box_mean(image: np.ndarray, size: int, pad: int = 0) -> np.ndarray:
    """``scipy.ndimage.uniform_filter(image, size, mode="constant", cval=0)`` of a 2-D float32
    image (float32, to the bit), inside a border of ``pad`` zeros."""
    img = np.require(image, dtype=F32, requirements=["C", "W"])
    if img.ndim != 2:
        raise ValueError(f"image must be 2-D, got {img.shape}")
    if int(size) < 1 or int(pad) < 0:
        raise ValueError(f"size must be >= 1 and pad >= 0, got {size} and {pad}")
    out = np.zeros((img.shape[0] + 2 * pad, img.shape[1] + 2 * pad), F32)
    _box_mean(img, int(size), out, int(pad))
    return out


def warm_up() -> None:
    """Compile the kernels (or load them from numba's cache) at a tiny size, with the argument
    types the callers pass (float32 and float64 points); a no-op when the compiled path is off."""
    if not jit.enabled():
        return
    for dtype in (np.float32, np.float64):
        mark_cells(np.zeros((1, 2), dtype), (3, 3), 0.1, (-0.15, -0.15), 1)
    occ = np.zeros((3, 3), bool)
    occ[1, 1] = True
    signed_distance_costmap(occ, 0.1, 0.1)
    box_mean(np.zeros((3, 3), F32), 2, 1)
