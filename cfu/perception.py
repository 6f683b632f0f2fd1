"""Simulated 2-D LiDAR and robot-centred local maps (occupancy, SDF, costmap).

The same functions take real scans: :func:`scan_points` turns ``(ranges, angles)`` of any
source (the simulated LiDAR here, the RPLIDAR driver on the robot) into points, and
:func:`build_local_map` turns points in the robot frame into the local map the sampler and the
controller use: ``121 x 121`` cells at 0.05 m, robot at the centre facing +x, hits rasterised
and dilated by one cell, SDF by Euclidean distance transform, costmap by inflation. The local map
is built every control cycle: :mod:`cfu.kernels.perception` compiles it (the same values), and
:func:`warm_up` compiles those kernels at start-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from . import jit
from .grid import GridGeometry, OccupancyGrid, signed_distance

__all__ = [
    "LidarSpec",
    "LocalMapSpec",
    "Scan",
    "LocalMap",
    "simulate_scan",
    "scan_points",
    "transform_points",
    "relative_pose",
    "compose_pose",
    "rasterise_points",
    "rasterise_points_numpy",
    "build_local_map",
    "build_local_map_numpy",
    "local_map_from_scan",
    "oracle_local_map",
    "warm_up",
]

F32 = np.float32


@dataclass(frozen=True)
class LidarSpec:
    """A 360-degree 2-D LiDAR (paper: 720 beams / 4 m; training set-up: 180 beams / 3 m)."""

    n_beams: int = field(default=720, metadata={"range": (1, 100_000)})
    max_range_m: float = field(default=4.0, metadata={"range": (0.01, None)})
    min_range_m: float = field(default=0.05, metadata={"range": (0.0, None)})
    range_noise_std_m: float = field(default=0.0, metadata={"range": (0.0, None)})
    angle_offset_rad: float = 0.0

    @property
    def angles_rad(self) -> np.ndarray:
        return (self.angle_offset_rad + np.arange(self.n_beams) * (2.0 * np.pi / self.n_beams)).astype(F32)


@dataclass(frozen=True)
class LocalMapSpec:
    """The robot-centred local map (``docs/method.md`` sections 2 and 7)."""

    size_cells: int = field(default=121, metadata={"range": (3, 4001)})
    resolution_m: float = field(default=0.05, metadata={"range": (1e-3, 1.0)})
    hit_dilation_cells: int = field(default=1, metadata={"range": (0, 20)})
    inflation_radius_cells: int = field(default=3, metadata={"range": (0, 50)})

    @property
    def geometry(self) -> GridGeometry:
        return GridGeometry.centred(self.size_cells, self.resolution_m)


class Scan(NamedTuple):
    """One revolution: ranges (``inf`` or 0 = no return), angles counter-clockwise in the sensor frame."""

    ranges_m: np.ndarray
    angles_rad: np.ndarray
    stamp_s: float = 0.0


@dataclass
class LocalMap:
    """Robot-centred local map: occupancy (bool), SDF (m, > 0 free) and costmap (0..1)."""

    occupancy: np.ndarray
    sdf: np.ndarray
    costmap: np.ndarray
    geometry: GridGeometry


# ----------------------------------------------------------------------------------------------
# Frames
# ----------------------------------------------------------------------------------------------


def transform_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` in a frame at ``pose = (x, y, theta)`` -> the parent frame."""
    x, y, th = (float(v) for v in pose[:3])
    c, s = math.cos(th), math.sin(th)
    out = np.empty_like(points, dtype=F32)
    out[:, 0] = x + c * points[:, 0] - s * points[:, 1]
    out[:, 1] = y + s * points[:, 0] + c * points[:, 1]
    return out


def relative_pose(reference: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``pose`` expressed in the frame of ``reference`` (both ``(x, y, theta)``; batched)."""
    reference = np.asarray(reference, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    dx = pose[..., 0] - reference[..., 0]
    dy = pose[..., 1] - reference[..., 1]
    c, s = np.cos(reference[..., 2]), np.sin(reference[..., 2])
    dth = (pose[..., 2] - reference[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return np.stack([c * dx + s * dy, -s * dx + c * dy, dth], axis=-1)


def compose_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a (+) b``: the pose ``b`` given in frame ``a``, expressed in ``a``'s parent frame."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    th = (a[..., 2] + b[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return np.stack([a[..., 0] + c * b[..., 0] - s * b[..., 1], a[..., 1] + s * b[..., 0] + c * b[..., 1], th], axis=-1)


# ----------------------------------------------------------------------------------------------
# LiDAR
# ----------------------------------------------------------------------------------------------


def _padded_occupancy(grid: OccupancyGrid) -> np.ndarray:
    """The grid's occupancy with a one-pixel occupied border, flattened (cached on the grid): the
    world ends at the map's edge, a wall for the LiDAR as for the collision checks."""
    cached = getattr(grid, "_padded_flat", None)
    if cached is None or cached.size != (grid.occupied.shape[0] + 2) * (grid.occupied.shape[1] + 2):
        cached = np.pad(grid.occupied, 1, constant_values=True).reshape(-1)
        # Caches kept on the grid itself (the grid is immutable in use): not part of its type.
        grid._padded_flat = cached  # type: ignore[attr-defined]
        grid._ray_skips = {}  # type: ignore[attr-defined]
    return cached


def _ray_skips(grid: OccupancyGrid, step_px: float) -> np.ndarray:
    """Per pixel of the padded grid, how many ray samples (``step_px`` apart) a ray may advance
    from a sample in it without passing one in an occupied pixel (at least 1; cached on the grid).

    A sample q in the pixel with centre c, at distance e from the nearest occupied pixel centre,
    has no occupied pixel (a square within sqrt(2)/2 of its centre) within e - sqrt(2) of it,
    so the samples before ``floor((e - sqrt(2)) / step_px)`` steps ahead are all free. The
    border ring is occupied, so this holds for samples beyond the map too."""
    padded = _padded_occupancy(grid)
    cache = grid._ray_skips  # type: ignore[attr-defined]  # set by _padded_occupancy
    if step_px not in cache:
        from scipy.ndimage import distance_transform_edt

        h, w = grid.occupied.shape
        e = distance_transform_edt(~padded.reshape(h + 2, w + 2)).reshape(-1)
        cache[step_px] = np.maximum(np.floor((e - math.sqrt(2.0)) / step_px - 1e-6), 1.0).astype(np.int32)
    return cache[step_px]


@lru_cache(maxsize=16)
def _march_steps(max_range_m: float, step_m: float) -> np.ndarray:
    return (np.arange(1, int(math.ceil(max_range_m / step_m)) + 1) * step_m).astype(F32)


#: Scans of up to this many samples (beams x steps) march densely; larger ones trace (the same
#: ranges: below it, numpy's per-call cost makes the dense march the faster).
DENSE_MAX_SAMPLES = 50_000


def _sample_pixels(cos, msin, kk, col0, row0, h, w) -> np.ndarray:
    """Flat indices into the padded grid of the samples ``kk`` steps along rays of direction
    ``(cos, -sin)`` from ``(col0, row0)`` (broadcast shapes), clamped to the border ring."""
    col = cos * kk
    col += col0
    row = msin * kk
    row += row0
    np.clip(col, 0.0, w + 1.0, out=col)
    np.clip(row, 0.0, h + 1.0, out=row)
    idx = row.astype(np.intp)
    idx *= w + 2
    idx += col.astype(np.intp)
    return idx


def _first_hits_dense(occupied, phi, k, col0, row0, h, w) -> np.ndarray:
    """Index of each ray's first sample in an occupied pixel (-1: none), visiting every sample."""
    hit = occupied.take(_sample_pixels(np.cos(phi)[:, None], -np.sin(phi)[:, None], k[None, :], col0, row0, h, w))
    first = hit.argmax(axis=1)
    return np.where(hit[np.arange(len(first)), first], first, -1)


def _first_hits_traced(occupied, skips, phi, k, col0, row0, h, w) -> np.ndarray:
    """:func:`_first_hits_dense` by sphere tracing on the same samples: each ray jumps over the
    samples its pixel's clearance proves free (:func:`_ray_skips`), a few dozen visits instead
    of hundreds; the first occupied sample is the dense march's exactly."""
    cos, msin = np.cos(phi), -np.sin(phi)
    first = np.full(len(phi), -1, np.int64)
    rays = np.arange(len(phi))
    at = np.zeros(len(phi), np.int64)  # each active ray's sample index
    while rays.size:
        pix = _sample_pixels(cos[rays], msin[rays], k[at], col0, row0, h, w)
        hit = occupied[pix]
        first[rays[hit]] = at[hit]
        at = at + skips[pix]
        go = ~hit & (at < len(k))
        rays, at = rays[go], at[go]
    return first


def simulate_scan(
    grid: OccupancyGrid,
    pose: np.ndarray,
    spec: LidarSpec = LidarSpec(),
    rng: np.random.Generator | None = None,
    stamp_s: float = 0.0,
) -> Scan:
    """Ray-cast a scan from ``pose = (x, y, theta)`` of the sensor in ``grid``'s frame.

    Rays march at half the grid resolution and stop at the first occupied pixel; the range is
    the midpoint of the last step (error <= res/4). The map's edge is a wall (outside the map
    is no free space: the collision checks count it as occupied too). Large scans (the S2's
    1600 beams at 8 m: 16x faster) skip the samples the map's clearance proves free, with the
    same result.
    """
    geom = grid.geometry
    step_m = 0.5 * geom.resolution_m
    t = _march_steps(spec.max_range_m, step_m)
    angles = spec.angles_rad
    phi = angles + F32(pose[2])
    h, w = geom.shape
    inv = F32(1.0 / geom.resolution_m)
    # Continuous pixel coordinates (+1 for a one-pixel occupied border, so that every sample
    # outside the grid reads "wall" after clipping, without a mask) advance linearly along each ray.
    col0 = F32((pose[0] - geom.origin_xy_m[0]) / geom.resolution_m + 1.0)
    row0 = F32(h - (pose[1] - geom.origin_xy_m[1]) / geom.resolution_m + 1.0)
    k = t * inv
    occupied = _padded_occupancy(grid)
    if jit.enabled():  # the traced march compiled (cfu.kernels.raycast): the same first hits
        from .kernels.raycast import first_hits

        first = first_hits(occupied, _ray_skips(grid, float(step_m * inv)), phi, k, col0, row0, h, w)
    elif len(phi) * len(t) <= DENSE_MAX_SAMPLES:
        first = _first_hits_dense(occupied, phi, k, col0, row0, h, w)
    else:
        first = _first_hits_traced(occupied, _ray_skips(grid, float(step_m * inv)), phi, k, col0, row0, h, w)
    ranges = np.where(first >= 0, t[np.maximum(first, 0)] - F32(0.5 * step_m), F32(np.inf)).astype(F32)
    if spec.range_noise_std_m > 0 and rng is not None:
        noisy = ranges + rng.normal(0.0, spec.range_noise_std_m, size=ranges.shape).astype(F32)
        ranges = np.where(np.isfinite(ranges), np.maximum(noisy, F32(0.0)), ranges)
    ranges = np.where(ranges < spec.min_range_m, F32(np.inf), ranges)
    return Scan(ranges, angles, stamp_s)


def scan_points(ranges_m: np.ndarray, angles_rad: np.ndarray, min_range_m: float = 0.0, max_range_m: float = np.inf) -> np.ndarray:
    """Valid returns as points ``(M, 2)`` in the sensor frame.

    A return is valid if it is finite and in ``(min_range, max_range]``; 0 (the RPLIDAR's "no
    return"), ``inf`` and NaN are dropped.
    """
    r = np.asarray(ranges_m, dtype=F32)
    a = np.asarray(angles_rad, dtype=F32)
    if r.shape != a.shape:
        raise ValueError(f"ranges {r.shape} and angles {a.shape} differ in shape")
    ok = np.isfinite(r) & np.isfinite(a) & (r > max(min_range_m, 0.0)) & (r <= max_range_m)
    r, a = r[ok], a[ok]
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1).astype(F32)


# ----------------------------------------------------------------------------------------------
# Local maps
# ----------------------------------------------------------------------------------------------


def rasterise_points(points: np.ndarray, spec: LocalMapSpec) -> np.ndarray:
    """Occupancy of the local map from robot-frame points ``(N, 2)``, dilated by
    ``hit_dilation_cells``: :func:`cfu.kernels.perception.mark_cells` when :func:`cfu.jit.enabled`,
    else :func:`rasterise_points_numpy` (the same cells)."""
    if not jit.enabled():
        return rasterise_points_numpy(points, spec)
    from .kernels.perception import mark_cells

    geom = spec.geometry
    return mark_cells(points, geom.shape, geom.resolution_m, geom.origin_xy_m, spec.hit_dilation_cells)


def rasterise_points_numpy(points: np.ndarray, spec: LocalMapSpec) -> np.ndarray:
    """:func:`rasterise_points` in numpy: the compiled pass's reference."""
    geom = spec.geometry
    occ = np.zeros(geom.shape, dtype=bool)
    if len(points):
        r, c, inside = geom.world_to_index(points)
        occ[r[inside], c[inside]] = True
    d = spec.hit_dilation_cells
    if d > 0 and occ.any():
        occ = _dilate_square(occ, d)
    return occ


def _dilate_square(occ: np.ndarray, d: int) -> np.ndarray:
    """Dilation by a (2d+1)^2 square as two separable passes of shifted ORs (cheaper than ndimage)."""
    rows = occ.copy()
    for k in range(1, d + 1):
        rows[k:] |= occ[:-k]
        rows[:-k] |= occ[k:]
    out = rows.copy()
    for k in range(1, d + 1):
        out[:, k:] |= rows[:, :-k]
        out[:, :-k] |= rows[:, k:]
    return out


def build_local_map(occupancy: np.ndarray, spec: LocalMapSpec) -> LocalMap:
    """SDF and costmap (pixels within the inflation radius of an obstacle cost 1) of a local
    occupancy: :func:`cfu.kernels.perception.signed_distance_costmap` when :func:`cfu.jit.enabled`
    (and the map has free and occupied pixels), else :func:`build_local_map_numpy` (the same
    values to the bit: scipy's distance transform is exact, and so is the kernel's)."""
    occupancy = np.asarray(occupancy, dtype=bool)
    if occupancy.ndim != 2:
        raise ValueError(f"occupancy must be 2-D, got {occupancy.shape}")
    if not jit.enabled() or not occupancy.any() or occupancy.all():
        return build_local_map_numpy(occupancy, spec)
    from .kernels.perception import signed_distance_costmap

    sdf, costmap = signed_distance_costmap(occupancy, spec.resolution_m, _inflation_m(spec))
    return LocalMap(occupancy, sdf, costmap, spec.geometry)


def _inflation_m(spec: LocalMapSpec) -> float:
    return spec.inflation_radius_cells * spec.resolution_m + 1e-6


def build_local_map_numpy(occupancy: np.ndarray, spec: LocalMapSpec) -> LocalMap:
    """:func:`build_local_map` in numpy and scipy: the compiled pass's reference."""
    sdf = signed_distance(occupancy, spec.resolution_m)
    costmap = (sdf <= _inflation_m(spec)).astype(F32)
    return LocalMap(occupancy, sdf, costmap, spec.geometry)


def local_map_from_scan(
    ranges_m: np.ndarray,
    angles_rad: np.ndarray,
    spec: LocalMapSpec = LocalMapSpec(),
    sensor_pose_in_robot: np.ndarray | None = None,
    min_range_m: float = 0.0,
    max_range_m: float = np.inf,
) -> LocalMap:
    """Scan -> robot-frame points (through the mounting transform, none by default) -> local map."""
    pts = scan_points(ranges_m, angles_rad, min_range_m, max_range_m)
    if sensor_pose_in_robot is not None and np.any(np.asarray(sensor_pose_in_robot) != 0):
        pts = transform_points(pts, np.asarray(sensor_pose_in_robot))
    return build_local_map(rasterise_points(pts, spec), spec)


@lru_cache(maxsize=8)
def _local_pixel_centres(spec: LocalMapSpec) -> np.ndarray:
    geom = spec.geometry
    rr, cc = np.mgrid[0 : geom.shape[0], 0 : geom.shape[1]]
    return geom.pixel_to_world(rr, cc).reshape(-1, 2).astype(F32)


def oracle_local_map(grid: OccupancyGrid, pose: np.ndarray, spec: LocalMapSpec = LocalMapSpec()) -> LocalMap:
    """Ground-truth local map: the global map resampled into the robot frame at ``pose``.

    Space outside the global map counts as occupied (maps are closed worlds).
    """
    world = transform_points(_local_pixel_centres(spec), np.asarray(pose))
    occ = grid.occupied_at(world, outside=True).reshape(spec.geometry.shape)
    return build_local_map(occ, spec)


def warm_up() -> None:
    """Compile the local map's kernels (:mod:`cfu.kernels.perception`, also the footprint table's
    box filter) at a tiny size, so that no control cycle compiles; a no-op on the numpy path.
    Call it once at start-up, where the controller's kernels are warmed up."""
    if jit.enabled():
        from .kernels import perception

        perception.warm_up()
