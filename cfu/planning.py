"""Global path planning on a static map: the route a local planner (CFU-MPPI) then follows.

:class:`GlobalPlanner` searches the map inflated by the robot's radius with a clearance cost
(cells near walls cost more, so routes keep to the middle of corridors and doorways), using
scikit-image's minimum-cost-path search (Dijkstra over the 8-connected grid, compiled), then
smooths the pixel path: waypoints every ``waypoint_spacing_m``, a few passes of elastic
smoothing that never move a waypoint into the inflated obstacles. Errors name what is wrong: a
start or goal inside an obstacle (or off the map), or no path between them.

:func:`geodesic_distance` gives the same search's distances from a set of points, which the
environment generators use to pick tasks.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .maps import OccupancyGrid, bilinear

__all__ = ["PlannerConfig", "PlanningError", "GlobalPlanner", "Route", "geodesic_distance", "path_length"]

F32 = np.float32


class PlanningError(ValueError):
    """No route: the message says whether the start, the goal or the connectivity is the problem."""


@dataclass(frozen=True)
class PlannerConfig:
    """How routes are searched and smoothed (SI units)."""

    inflation_m: float = field(default=0.3, metadata={"range": (0.0, 10.0)})  # the footprint's half diagonal (0.29 m) + margin
    clearance_m: float = field(default=0.6, metadata={"range": (0.0, 10.0)})  # beyond the inflation, cost falls to 1
    clearance_weight: float = field(default=3.0, metadata={"range": (0.0, 1000.0)})
    unknown_is_occupied: bool = True
    waypoint_spacing_m: float = field(default=0.25, metadata={"range": (0.01, 10.0)})
    smoothing_passes: int = field(default=30, metadata={"range": (0, 10_000)})
    smoothing_gain: float = field(default=0.3, metadata={"range": (0.0, 0.5)})


@dataclass
class Route:
    """A smoothed route ``(N, 2)`` [m, map frame] from start to goal, and how it was found."""

    waypoints: np.ndarray
    length_m: float
    seconds: float
    cells_searched: int

    def __len__(self) -> int:
        return len(self.waypoints)


def path_length(xy: np.ndarray) -> float:
    xy = np.asarray(xy, dtype=np.float64)
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0


def _costs(grid: OccupancyGrid, config: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel step cost (inf inside the inflated obstacles) and the clearance beyond inflation."""
    free_beyond = grid.sdf - config.inflation_m
    cost = np.full(free_beyond.shape, np.inf)
    ok = free_beyond > 0
    if config.clearance_m > 0:
        near = np.clip(1.0 - free_beyond / config.clearance_m, 0.0, 1.0)
        cost[ok] = 1.0 + config.clearance_weight * near[ok] ** 2
    else:
        cost[ok] = 1.0
    return cost, free_beyond


def geodesic_distance(grid: OccupancyGrid, sources_xy: np.ndarray, inflation_m: float = 0.25) -> np.ndarray:
    """Shortest 8-connected path length [m] from the nearest source to every pixel (inf where
    unreachable or inside the inflated obstacles)."""
    from skimage.graph import MCP_Geometric

    cost = np.where(grid.sdf > inflation_m, 1.0, np.inf)
    r, c, inside = grid.geometry.world_to_index(np.atleast_2d(np.asarray(sources_xy, dtype=np.float64)))
    starts = [(int(a), int(b)) for a, b, i in zip(r, c, inside) if i and np.isfinite(cost[a, b])]
    if not starts:
        return np.full(cost.shape, np.inf)
    dist, _ = MCP_Geometric(cost, fully_connected=True).find_costs(starts)
    return dist * grid.resolution_m


class GlobalPlanner:
    """Routes on one static map (the costs are computed once, routes are then ~a second at
    4 M cells)."""

    def __init__(self, grid: OccupancyGrid, config: PlannerConfig = PlannerConfig()):
        self.grid = grid
        self.config = config
        self.cost, self._clear = _costs(grid, config)

    def check_inside(self, xy: tuple[float, float], what: str) -> None:
        """A :class:`PlanningError` if ``xy`` is off the map."""
        _, _, inside = self.grid.geometry.world_to_index(np.array([xy], dtype=np.float64))
        if not inside[0]:
            raise PlanningError(f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is outside the map")

    def check_free(self, xy: tuple[float, float], what: str) -> tuple[int, int]:
        """The pixel of a start or goal, or a :class:`PlanningError` naming the problem."""
        r, c, inside = self.grid.geometry.world_to_index(np.array([xy], dtype=np.float64))
        if not inside[0]:
            raise PlanningError(f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is outside the map")
        r, c = int(r[0]), int(c[0])
        if self.grid.occupied[r, c]:
            raise PlanningError(f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is inside an obstacle")
        if not np.isfinite(self.cost[r, c]):
            raise PlanningError(
                f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is within {self.config.inflation_m:.2f} m of an obstacle "
                f"(clearance {self.grid.sdf[r, c]:.2f} m): the robot does not fit there"
            )
        return r, c

    def plan(self, start_xy: tuple[float, float], goal_xy: tuple[float, float], blocked_xy: np.ndarray | None = None) -> Route:
        """A route from ``start_xy`` to ``goal_xy`` [m]; ``blocked_xy (N, 2)``: obstacle points
        seen since the map was made (the local map's hits), inflated like the map's own."""
        from skimage.graph import MCP_Geometric

        t0 = time.perf_counter()
        s = self.check_free(start_xy, "start")
        g = self.check_free(goal_xy, "goal")
        cost = self.cost if blocked_xy is None or len(blocked_xy) == 0 else self._with_obstacles(np.asarray(blocked_xy, np.float64), s)
        mcp = MCP_Geometric(cost, fully_connected=True)
        costs, _ = mcp.find_costs([s], [g])
        if not np.isfinite(costs[g]):
            raise PlanningError(f"no path from ({start_xy[0]:.2f}, {start_xy[1]:.2f}) to ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) "
                                f"with {self.config.inflation_m:.2f} m of clearance")
        pixels = np.array(mcp.traceback(g))  # (a goal behind new obstacles: no path, as above)
        xy = self.grid.geometry.pixel_to_world(pixels[:, 0], pixels[:, 1]).astype(np.float64)
        xy[0], xy[-1] = start_xy, goal_xy
        waypoints = self.smooth(xy)
        return Route(waypoints, path_length(waypoints), time.perf_counter() - t0, int(np.isfinite(costs).sum()))

    def unknown_obstacles(self, points: np.ndarray, margin_m: float = 0.15) -> np.ndarray:
        """The points ``(N, 2)`` the map does not explain: farther than ``margin_m`` from its
        obstacles (a LiDAR hit on a known wall is no reason to re-plan)."""
        points = np.asarray(points, np.float32).reshape(-1, 2)
        if len(points) == 0:
            return points
        return points[bilinear(self.grid.sdf, self.grid.geometry, points) > margin_m]

    def replan(self, start_xy: tuple[float, float], goal_xy: tuple[float, float], seen_xy: np.ndarray) -> Route | None:
        """A new route around the obstacles in ``seen_xy`` that the map does not know, or None
        when there are none (the route is not blocked by anything new)."""
        new = self.unknown_obstacles(seen_xy)
        if len(new) == 0:
            return None
        return self.plan(start_xy, goal_xy, new)

    def _with_obstacles(self, points: np.ndarray, start_rc: tuple[int, int]) -> np.ndarray:
        """The cost array with new obstacle points inflated by the robot radius (never the start)."""
        geom = self.grid.geometry
        r, c, inside = geom.world_to_index(points)
        r, c = r[inside], c[inside]
        cost = self.cost.copy()
        rad = int(math.ceil(self.config.inflation_m / geom.resolution_m))
        dr, dc = np.mgrid[-rad : rad + 1, -rad : rad + 1]
        disc = dr**2 + dc**2 <= rad**2
        rr = (r[:, None] + dr[disc][None, :]).ravel()
        cc = (c[:, None] + dc[disc][None, :]).ravel()
        ok = (rr >= 0) & (rr < cost.shape[0]) & (cc >= 0) & (cc < cost.shape[1])
        cost[rr[ok], cc[ok]] = np.inf
        cost[start_rc] = self.cost[start_rc]
        return cost

    def smooth(self, xy: np.ndarray) -> np.ndarray:
        """Resample a pixel path and smooth it without entering the inflated obstacles."""
        cfg = self.config
        pts = _resample(xy, cfg.waypoint_spacing_m)
        if len(pts) < 3:
            return pts
        geom = self.grid.geometry
        for _ in range(cfg.smoothing_passes):
            lap = pts[:-2] + pts[2:] - 2.0 * pts[1:-1]
            cand = pts[1:-1] + cfg.smoothing_gain * lap
            ok = bilinear(self._clear, geom, cand.astype(F32)) > 0.0
            pts[1:-1][ok] = cand[ok]
        return pts


def _resample(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points every ``spacing_m`` along a polyline (both ends kept)."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return xy[:1].copy()
    n = max(2, int(math.ceil(s[-1] / spacing_m)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=-1)
