"""Occupancy grids and their fields: the signed distance field, edge clearance, lookups and
footprint checks (in memory; the map files are read and written by :mod:`cfu.map_files`).

This is what the controller, the critics, the perception and the planner use in every cycle, so it
holds only the raster, its geometry and the vectorised fields and lookups over it; the file formats
(ROS map_server, MovingAI, BARN, ``.npz``, task and settings files) are read once, at start, and grow
with every format a user brings, so they live apart, as nav2_map_server keeps ``map_io`` apart from
the map it serves. :mod:`cfu.maps` re-exports both.

Conventions (REP-103, and the local map of ``docs/method.md`` section 2):

* ``data[row, col]`` with row 0 at the TOP (largest y), as images and ROS map images are stored.
* ``origin_xy_m`` is the world position of the lower-left CORNER of the grid (ROS map_server).
* Pixel centres sit at integer continuous coordinates: ``col = (x - ox)/res - 0.5`` and
  ``row = (H - 1) - ((y - oy)/res - 0.5)``. For a robot-centred 121 x 121 map at 0.05 m this
  gives ``col = 60 + x/res`` and ``row = 60 - y/res`` with the robot at pixel (60, 60).
* SDF in metres, > 0 in free space: ``(edt(free) - edt(occupied)) * res``. Its zero crossing
  lies on the boundary between a free and an occupied pixel. It measures between pixel CENTRES;
  :func:`edge_clearance` measures to the nearest obstacle pixel's EDGE (about half a pixel less),
  the clearance a robot really has (task checks, the planner's inflation).
* A map file may leave cells unknown (ROS map images): :class:`MapLayers` keeps them apart, and
  the reader of the map decides what they are (:meth:`MapLayers.grid`; :class:`cfu.map_files.MapSettings`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import ndimage

__all__ = [
    "GridGeometry",
    "OccupancyGrid",
    "MapTask",
    "MapLayers",
    "signed_distance",
    "edge_clearance",
    "bilinear",
    "nearest",
    "footprint_points",
    "footprint_occupancy",
]

F32 = np.float32


@dataclass(frozen=True)
class GridGeometry:
    """Where a raster lies in the world."""

    shape: tuple[int, int]
    resolution_m: float
    origin_xy_m: tuple[float, float] = (0.0, 0.0)

    @staticmethod
    def centred(size_cells: int, resolution_m: float) -> GridGeometry:
        """Square grid whose centre pixel's centre is the world origin (robot-centred map)."""
        if size_cells % 2 != 1:
            raise ValueError(f"a centred grid needs an odd size, got {size_cells}")
        half = (size_cells / 2.0) * resolution_m
        return GridGeometry((size_cells, size_cells), resolution_m, (-half, -half))

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the grid's outer boundary."""
        ox, oy = self.origin_xy_m
        h, w = self.shape
        return (ox, ox + w * self.resolution_m, oy, oy + h * self.resolution_m)

    def world_to_pixel(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous ``(row, col)`` of world points ``(..., 2)``; pixel centres are integers."""
        xy = np.asarray(xy)
        inv = 1.0 / self.resolution_m
        col = (xy[..., 0] - self.origin_xy_m[0]) * inv - 0.5
        row = (self.shape[0] - 1) - ((xy[..., 1] - self.origin_xy_m[1]) * inv - 0.5)
        return row, col

    def pixel_to_world(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """World ``(..., 2)`` of (continuous) pixel coordinates."""
        row = np.asarray(row, dtype=np.float64)
        col = np.asarray(col, dtype=np.float64)
        x = self.origin_xy_m[0] + (col + 0.5) * self.resolution_m
        y = self.origin_xy_m[1] + ((self.shape[0] - 1 - row) + 0.5) * self.resolution_m
        return np.stack([x, y], axis=-1)

    def world_to_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integer ``(row, col)`` of the pixel containing each point, and an inside-grid mask."""
        row, col = self.world_to_pixel(xy)
        r = np.floor(row + 0.5).astype(np.int64)
        c = np.floor(col + 0.5).astype(np.int64)
        inside = (r >= 0) & (r < self.shape[0]) & (c >= 0) & (c < self.shape[1])
        return r, c, inside


def signed_distance(occupied: np.ndarray, resolution_m: float) -> np.ndarray:
    """Euclidean signed distance in metres (float32), positive in free space.

    A grid with no obstacle gets a large positive constant (its diagonal length) so that
    lookups in open space never report a collision.
    """
    occupied = np.asarray(occupied, dtype=bool)
    if not occupied.any():
        return np.full(occupied.shape, math.hypot(*occupied.shape) * resolution_m, dtype=F32)
    if occupied.all():
        return np.full(occupied.shape, -math.hypot(*occupied.shape) * resolution_m, dtype=F32)
    outside = ndimage.distance_transform_edt(~occupied)
    inside = ndimage.distance_transform_edt(occupied)
    return ((outside - inside) * resolution_m).astype(F32)


def _distance_to_cells(target: np.ndarray) -> np.ndarray:
    """Distance [cells] from each pixel centre to the nearest ``target`` pixel's square (0 on them).

    Candidates are the nearest target by centre (the EDT's feature transform) at the pixel and at
    its 8 neighbours; the distance to a square is ``|max(|d| - 1/2, 0)|`` per axis. Never below
    the exact distance, and within 0.05 cell of it (measured against a brute force over all
    targets), where the nearest centre alone errs by up to 0.2 cell.
    """
    h, w = target.shape
    near_r, near_c = ndimage.distance_transform_edt(~target, return_distances=False, return_indices=True)
    rows = np.arange(h, dtype=np.int32)[:, None]
    cols = np.arange(w, dtype=np.int32)[None, :]
    pad_r = np.pad(near_r.astype(np.int32), 1, mode="edge")
    pad_c = np.pad(near_c.astype(np.int32), 1, mode="edge")
    best = np.full((h, w), np.inf, dtype=np.float32)
    for dr in (0, 1, 2):
        for dc in (0, 1, 2):
            dy = np.maximum(np.abs(pad_r[dr : dr + h, dc : dc + w] - rows) - F32(0.5), F32(0.0))
            dx = np.maximum(np.abs(pad_c[dr : dr + h, dc : dc + w] - cols) - F32(0.5), F32(0.0))
            np.minimum(best, np.hypot(dx, dy, dtype=np.float32), out=best)
    best[target] = 0.0
    return best


def edge_clearance(occupied: np.ndarray, resolution_m: float) -> np.ndarray:
    """Signed clearance in metres (float32) from each pixel CENTRE to the nearest obstacle pixel's
    EDGE: positive in free space, minus the distance to the nearest free pixel's edge inside
    obstacles, so that it crosses zero on the pixel boundary as :func:`signed_distance` does.

    A free pixel next to a wall has ``resolution_m / 2`` (its centre is half a pixel from the wall),
    where :func:`signed_distance` says one pixel: centre to centre overstates a gap by up to half a
    pixel (a 0.5 m door would pass a 0.25 m inflation). The robot fits at a pixel when this is at
    least its radius. No obstacle (or no free pixel): a large constant, as :func:`signed_distance`.
    """
    occupied = np.asarray(occupied, dtype=bool)
    if not occupied.any() or occupied.all():
        return signed_distance(occupied, resolution_m)
    outside = _distance_to_cells(occupied)
    inside = _distance_to_cells(~occupied)
    return ((outside - inside) * F32(resolution_m)).astype(F32)


def bilinear(values: np.ndarray, geometry: GridGeometry, xy: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a 2-D float field at world points ``(..., 2)``, clamped at the border.

    Written for speed (it is the inner loop of supervision): float32 arithmetic, flat ``take``
    gathers, no float64 temporaries.
    """
    h, w = values.shape
    if h < 2 or w < 2:
        return nearest(values, geometry, xy, outside=float(values.ravel()[0]))
    xy = np.asarray(xy, dtype=F32)
    inv = F32(1.0 / geometry.resolution_m)
    col = xy[..., 0] * inv + F32(-geometry.origin_xy_m[0] / geometry.resolution_m - 0.5)
    row = F32((h - 1) + geometry.origin_xy_m[1] / geometry.resolution_m + 0.5) - xy[..., 1] * inv
    np.clip(col, 0, w - 1, out=col)
    np.clip(row, 0, h - 1, out=row)
    c0 = np.minimum(col.astype(np.int32), w - 2)
    r0 = np.minimum(row.astype(np.int32), h - 2)
    col -= c0
    row -= r0
    idx = r0 * w + c0
    flat = np.ascontiguousarray(values, dtype=F32).ravel()
    v00 = flat.take(idx)
    v01 = flat.take(idx + 1)
    idx += w
    v10 = flat.take(idx)
    v11 = flat.take(idx + 1)
    v01 -= v00
    v01 *= col
    v00 += v01
    v11 -= v10
    v11 *= col
    v10 += v11
    v10 -= v00
    v10 *= row
    v00 += v10
    return v00


def nearest(values: np.ndarray, geometry: GridGeometry, xy: np.ndarray, outside: float = 0.0) -> np.ndarray:
    """Nearest-pixel lookup at world points ``(..., 2)``; ``outside`` for points off the grid."""
    r, c, inside = geometry.world_to_index(xy)
    out = np.full(r.shape, outside, dtype=values.dtype)
    out[inside] = values[r[inside], c[inside]]
    return out


def footprint_points(length_m: float, width_m: float, rear_offset_m: float, spacing_m: float) -> np.ndarray:
    """Points ``(P, 2)`` covering a rectangular footprint in the body frame.

    The body frame has its origin at the reference point (rear axle for the bicycle model); the
    rectangle spans ``x in [-rear_offset, length - rear_offset]`` and ``y in [-width/2, width/2]``.
    """
    nx = max(1, int(math.ceil(length_m / spacing_m)))
    ny = max(1, int(math.ceil(width_m / spacing_m)))
    xs = (np.arange(nx) + 0.5) * (length_m / nx) - rear_offset_m
    ys = (np.arange(ny) + 0.5) * (width_m / ny) - width_m / 2.0
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=-1).astype(F32)


def footprint_occupancy(
    costmap: np.ndarray, geometry: GridGeometry, poses: np.ndarray, points: np.ndarray, outside: float = 0.0
) -> np.ndarray:
    """Mean costmap value over the footprint at each pose (``(..., 3)`` -> ``(...)``).

    The fraction of the footprint area that is occupied when ``costmap`` is binary; the paper's
    ``O(x_t)`` compared against the collision threshold.
    """
    poses = np.asarray(poses, dtype=F32)
    c = np.cos(poses[..., 2])[..., None]
    s = np.sin(poses[..., 2])[..., None]
    px = poses[..., 0:1] + c * points[:, 0] - s * points[:, 1]
    py = poses[..., 1:2] + s * points[:, 0] + c * points[:, 1]
    vals = nearest(costmap, geometry, np.stack([px, py], axis=-1), outside=outside)
    return vals.mean(axis=-1)


@dataclass
class OccupancyGrid:
    """A boolean occupancy grid with its geometry; the SDF is computed once, on first use."""

    occupied: np.ndarray
    geometry: GridGeometry

    def __post_init__(self) -> None:
        self.occupied = np.ascontiguousarray(self.occupied, dtype=bool)
        if self.occupied.ndim != 2:
            raise ValueError(f"occupancy must be 2-D, got shape {self.occupied.shape}")
        if tuple(self.occupied.shape) != tuple(self.geometry.shape):
            raise ValueError(f"occupancy shape {self.occupied.shape} != geometry {self.geometry.shape}")

    @property
    def resolution_m(self) -> float:
        return self.geometry.resolution_m

    @cached_property
    def sdf(self) -> np.ndarray:
        return signed_distance(self.occupied, self.geometry.resolution_m)

    def sdf_at(self, xy: np.ndarray) -> np.ndarray:
        return bilinear(self.sdf, self.geometry, xy)

    @cached_property
    def clearance_m(self) -> np.ndarray:
        """:func:`edge_clearance` per pixel ``(H, W)`` [m]: distance to the nearest obstacle's edge."""
        return edge_clearance(self.occupied, self.geometry.resolution_m)

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """Clearance [m] at world points ``(..., 2)``: bilinear in :attr:`clearance_m`, exact beside a
        straight wall (the field is linear there, zero on the pixel boundary), below the truth on
        the ridge between two walls (a point between two pixel centres gets their value)."""
        return bilinear(self.clearance_m, self.geometry, xy)

    def occupied_at(self, xy: np.ndarray, outside: bool = True) -> np.ndarray:
        return nearest(self.occupied, self.geometry, xy, outside=outside)


@dataclass(frozen=True)
class MapTask:
    """A navigation task on a map: start pose ``(x, y, theta)`` and goal ``(x, y)`` in metres, with
    an optional goal heading ``goal_yaw`` [rad] (None: any heading is an arrival)."""

    start: tuple[float, float, float]
    goal: tuple[float, float]
    name: str = ""
    goal_yaw: float | None = None


@dataclass(frozen=True)
class MapLayers:
    """A map as its file says it: ``occupied`` and ``unknown`` cells ``(H, W)`` bool (disjoint;
    the rest is free) and the geometry. Only ROS map images have unknown cells."""

    occupied: np.ndarray
    unknown: np.ndarray
    geometry: GridGeometry

    @staticmethod
    def known(grid: OccupancyGrid) -> MapLayers:
        """A grid without unknown cells (MovingAI, BARN and ``.npz`` maps)."""
        return MapLayers(grid.occupied, np.zeros(grid.occupied.shape, dtype=bool), grid.geometry)

    @property
    def has_unknown(self) -> bool:
        return bool(self.unknown.any())

    def grid(self, unknown_is_occupied: bool) -> OccupancyGrid:
        """The occupancy grid with the unknown cells taken as obstacles, or as free space."""
        return OccupancyGrid(self.occupied | self.unknown if unknown_is_occupied else self.occupied, self.geometry)
