"""Moving obstacles in the controller: tracked people predicted over the horizon, in the local frame.

The tracker (:mod:`cfu.tracking`) gives the moving tracks in the map frame, one row each (its
``TRACK_FIELDS``: position, velocity, their standard deviations, radius). A plan predicts each
with its constant velocity over the rollouts' horizon, state ``t`` at ``t * dt`` after the plan's
time, and inflates each predicted disc by ``sigma`` standard deviations of its position, which
grows with the velocity's uncertainty: ``std(t) = sqrt(pos_std^2 + (vel_std t)^2)``. The
``dynamic_obstacle`` critic (:class:`cfu.critics.DynamicObstacleCritic`) checks rollout state ``t``
against the predictions at ``t``; :func:`swept_occupancy` stamps the near future into a local map
(``ControllerConfig.moving_in_map``: what the C-Uniform and CFU samplers, which are conditioned
on a static map, see of moving people).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .perception import LocalMap, LocalMapSpec, build_local_map

__all__ = ["PredictionConfig", "MovingObstacles", "predict_local", "swept_occupancy", "TRACK_COLUMNS"]

F32 = np.float32

#: Columns of a track row (as :data:`cfu.tracking.TRACK_FIELDS`): x, y [m, map frame], vx, vy [m/s],
#: position and velocity standard deviations [m, m/s], radius [m].
TRACK_COLUMNS = ("x_m", "y_m", "vx_mps", "vy_mps", "pos_std_m", "vel_std_mps", "radius_m")


@dataclass(frozen=True)
class PredictionConfig:
    """How tracks become predicted discs for one plan."""

    sigma: float = field(default=1.0, metadata={"range": (0.0, 5.0)})  # inflation in standard deviations of the position
    max_std_m: float = field(default=0.5, metadata={"range": (0.0, 5.0)})  # the inflation's cap (an old track is not a wall)
    max_tracks: int = field(default=12, metadata={"range": (0, 256)})  # the nearest ones
    max_distance_m: float = field(default=8.0, metadata={"range": (0.0, 100.0)})  # farther tracks are left out
    swept_horizon_s: float = field(default=1.0, metadata={"range": (0.0, 10.0)})  # swept_occupancy: how far ahead


@dataclass
class MovingObstacles:
    """Predicted discs in the robot frame: ``centres (M, T + 1, 2)`` and ``radii (M, T + 1)``
    (the person's radius plus the inflation), state ``t`` at ``t * dt_s`` after the plan's time."""

    centres: np.ndarray
    radii: np.ndarray
    dt_s: float

    def __len__(self) -> int:
        return int(self.centres.shape[0])


def predict_local(tracks: np.ndarray | None, pose, steps: int, dt_s: float, config: PredictionConfig = PredictionConfig(),
                  lead_s: float = 0.0) -> MovingObstacles | None:
    """The tracks ``(M, 7)`` (map frame, at the plan's time) as discs in the frame of the robot at
    ``pose = (x, y, yaw)``, predicted for states ``0..steps`` (``lead_s`` later: the plan's own
    latency). None when there is nothing to predict."""
    if tracks is None or len(tracks) == 0 or config.max_tracks == 0:
        return None
    tr = np.asarray(tracks, np.float64)
    tr = tr[np.all(np.isfinite(tr), axis=1)]
    x0, y0, yaw = (float(v) for v in pose[:3])
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = tr[:, 0] - x0, tr[:, 1] - y0
    # The map frame -> the robot frame: rotate by -yaw.
    px, py = c * dx + s * dy, -s * dx + c * dy
    vx, vy = c * tr[:, 2] + s * tr[:, 3], -s * tr[:, 2] + c * tr[:, 3]
    dist = np.hypot(px, py)
    keep = np.flatnonzero(dist <= config.max_distance_m)
    keep = keep[np.argsort(dist[keep])][: config.max_tracks]
    if keep.size == 0:
        return None
    t = lead_s + dt_s * np.arange(steps + 1)
    centres = np.stack([px[keep, None] + vx[keep, None] * t, py[keep, None] + vy[keep, None] * t], axis=-1)
    std = np.sqrt(tr[keep, 4, None] ** 2 + (tr[keep, 5, None] * t) ** 2)
    radii = tr[keep, 6, None] + config.sigma * np.minimum(std, config.max_std_m)
    return MovingObstacles(centres.astype(F32), radii.astype(F32), dt_s)


def swept_occupancy(local_map: LocalMap, moving: MovingObstacles | None, spec: LocalMapSpec, horizon_s: float) -> LocalMap:
    """``local_map`` with the predicted discs of the next ``horizon_s`` marked occupied (SDF and
    costmap rebuilt): the space people will walk through soon, as a static-map sampler can see it."""
    if moving is None or len(moving) == 0 or horizon_s <= 0.0:
        return local_map
    geom = local_map.geometry
    n = min(moving.centres.shape[1], int(math.floor(horizon_s / moving.dt_s)) + 1)
    centres = moving.centres[:, :n].reshape(-1, 2)
    radii = moving.radii[:, :n].reshape(-1)
    h, w = geom.shape
    # Cell centres along each axis (a row's y, a column's x), then every disc against every cell at
    # once: (discs, rows, 1) + (discs, 1, cols) squared distances, separable.
    xs = (geom.origin_xy_m[0] + (np.arange(w) + 0.5) * geom.resolution_m).astype(F32)
    ys = (geom.origin_xy_m[1] + ((h - 1 - np.arange(h)) + 0.5) * geom.resolution_m).astype(F32)
    dx2 = (xs[None, :] - centres[:, :1]) ** 2
    dy2 = (ys[None, :] - centres[:, 1:]) ** 2
    near = (dx2.min(axis=1) <= radii**2) & (dy2.min(axis=1) <= radii**2)  # discs that touch the map at all
    if not near.any():
        return local_map
    inside = (dy2[near, :, None] + dx2[near, None, :] <= (radii[near] ** 2)[:, None, None]).any(axis=0)
    return build_local_map(local_map.occupancy | inside, spec)
