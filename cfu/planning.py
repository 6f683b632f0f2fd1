"""Global path planning on a static map: the route a local planner (CFU-MPPI) then follows.

:class:`GlobalPlanner` has two methods (``PlannerConfig.method``):

* ``"hybrid"`` (used when the start has a heading): Hybrid A* (:mod:`cfu.hybrid_astar`), a forward
  route of arcs no tighter than ``turn_radius_m``, with headings, that the car can drive.
* ``"grid"`` (and any start without a heading): searches the map inflated by the robot's radius
  with a clearance cost (cells near walls cost more, so routes keep to the middle of corridors and
  doorways), using scikit-image's minimum-cost-path search (Dijkstra over the 8-connected grid,
  compiled), then smooths the pixel path: waypoints every ``waypoint_spacing_m``, a few passes of
  elastic smoothing that never move a waypoint into the inflated obstacles. Its turns are as sharp
  as the map's corners; the environment generators use it to pick tasks.

Both use the same clearance cost. Errors name what is wrong: a start or goal inside an obstacle
(or off the map), no path between them, or none for the turning radius.

:func:`geodesic_distance` gives the same search's distances from a set of points, which the
environment generators use to pick tasks.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .grid import OccupancyGrid, bilinear
from .hybrid_astar import HybridAStar, HybridAStarError, HybridAStarSettings, clearance_cost

__all__ = ["PlannerConfig", "PlanningError", "GlobalPlanner", "Route", "geodesic_distance", "path_length"]

F32 = np.float32


class PlanningError(ValueError):
    """No route: the message says whether the start, the goal or the connectivity is the problem."""


@dataclass(frozen=True)
class PlannerConfig:
    """How routes are searched and smoothed (SI units)."""

    inflation_m: float = field(default=0.3, metadata={"range": (0.0, 10.0)})  # the footprint's half diagonal (0.29 m) + margin
    clearance_m: float = field(default=0.6, metadata={"range": (0.0, 10.0)})  # beyond the inflation, cost falls to 1
    clearance_weight: float = field(default=3.0, metadata={"range": (0.0, 1000.0)})  # cost per metre 1 + w (1 - c / clearance_m)^2 at clearance c (higher: routes keep farther from walls)
    unknown_is_occupied: bool = True  # map cells of unknown occupancy count as obstacles
    waypoint_spacing_m: float = field(default=0.25, metadata={"range": (0.01, 10.0)})  # the route's waypoints this far apart
    smoothing_passes: int = field(default=30, metadata={"range": (0, 10_000)})  # passes of the route smoother
    smoothing_gain: float = field(default=0.3, metadata={"range": (0.0, 0.5)})  # each pass moves a waypoint this fraction of its Laplacian (where it stays clear)
    # "hybrid": Hybrid A* when the start has a heading; "grid": always the grid search.
    method: str = field(default="hybrid", metadata={"choices": ("hybrid", "grid")})
    # The tightest arc of a hybrid route: the car's 0.561 m (0.324 m wheelbase, 30 deg) + a tracking margin.
    turn_radius_m: float = field(default=0.65, metadata={"range": (0.05, 100.0)})
    hybrid_cell_m: float = field(default=0.15, metadata={"range": (0.01, 10.0)})  # closed-set cell side
    hybrid_step_m: float = field(default=0.3, metadata={"range": (0.01, 20.0)})  # arc length of one expansion
    heading_bins: int = field(default=72, metadata={"range": (8, 1440)})  # closed-set headings (5 deg)
    steering_samples: int = field(default=7, metadata={"range": (3, 61)})  # arcs per expansion, -1/R..+1/R
    steer_weight: float = field(default=0.1, metadata={"range": (0.0, 100.0)})  # extra cost per m at full lock
    steer_change_weight: float = field(default=0.3, metadata={"range": (0.0, 100.0)})  # cost [m] of a lock-to-centre change
    heuristic_cell_m: float = field(default=0.2, metadata={"range": (0.01, 10.0)})  # the cost-to-go field's cell
    # Weighted A*: the cost-to-go underestimates a drivable route's cost by ~10 %, and plain A* (1.0)
    # searches every pose in that band (seconds on a 50 m floor); 1.5 is ~10x faster, routes ~1 % longer.
    heuristic_weight: float = field(default=1.5, metadata={"range": (1.0, 10.0)})
    expansion_batch: int = field(default=8, metadata={"range": (1, 256)})  # best open nodes expanded per numpy pass
    # Within this distance of a goal with a heading, the heuristic is at least the obstacle-free Dubins
    # length (Dolgov); 0: off, as it made such plans 10-30x slower on office floors (cfu.hybrid_astar).
    dubins_heuristic_m: float = field(default=0.0, metadata={"range": (0.0, 1e6)})
    goal_tolerance_m: float = field(default=0.1, metadata={"range": (0.001, 10.0)})  # a goal without heading
    max_expansions: int = field(default=40_000, metadata={"range": (1, 100_000_000)})
    max_plan_s: float = field(default=2.0, metadata={"range": (0.01, 3600.0)})  # a hybrid search's time bound

    def __post_init__(self) -> None:
        if self.hybrid_step_m <= math.sqrt(2.0) * self.hybrid_cell_m:
            raise ValueError(f"hybrid_step_m ({self.hybrid_step_m}) must exceed the diagonal of hybrid_cell_m "
                             f"({self.hybrid_cell_m}), or an expansion can stay in its own cell")
        if self.hybrid_settings().max_turn_bins() < 1:
            raise ValueError(f"hybrid_step_m ({self.hybrid_step_m}) at turn_radius_m ({self.turn_radius_m}) turns "
                             f"less than one of the {self.heading_bins} heading_bins: lengthen the step or add bins")

    def hybrid_settings(self) -> HybridAStarSettings:
        """The Hybrid A* parameters of this configuration."""
        return HybridAStarSettings(
            turn_radius_m=self.turn_radius_m, inflation_m=self.inflation_m, cell_m=self.hybrid_cell_m,
            step_m=self.hybrid_step_m, heading_bins=self.heading_bins, steering_samples=self.steering_samples,
            steer_weight=self.steer_weight, steer_change_weight=self.steer_change_weight,
            clearance_m=self.clearance_m, clearance_weight=self.clearance_weight,
            heuristic_cell_m=self.heuristic_cell_m, heuristic_weight=self.heuristic_weight,
            dubins_heuristic_m=self.dubins_heuristic_m,
            goal_tolerance_m=self.goal_tolerance_m, max_expansions=self.max_expansions,
            max_seconds=self.max_plan_s, waypoint_spacing_m=self.waypoint_spacing_m, batch=self.expansion_batch)


@dataclass
class Route:
    """A route ``waypoints (N, 2)`` [m, map frame] from start to goal, and how it was found.

    ``headings (N,)`` [rad, map frame]: the car's heading at each waypoint (hybrid routes; None for
    grid routes). ``cells_searched``: grid pixels reached, or Hybrid A* expansions."""

    waypoints: np.ndarray
    length_m: float
    seconds: float
    cells_searched: int
    headings: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.waypoints)


def path_length(xy: np.ndarray) -> float:
    xy = np.asarray(xy, dtype=np.float64)
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0


def _costs(grid: OccupancyGrid, config: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel step cost (inf inside the inflated obstacles) and the clearance beyond inflation."""
    free_beyond = grid.sdf - config.inflation_m
    return clearance_cost(free_beyond, config.clearance_m, config.clearance_weight), free_beyond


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
    """Routes on one static map (the costs are computed once, grid routes are then ~a second at
    4 M cells). The Hybrid A* search is built on first use and keeps the cost-to-go field of the
    last goals (see :class:`cfu.hybrid_astar.HybridAStar`), so re-plans to a goal are cheaper."""

    def __init__(self, grid: OccupancyGrid, config: PlannerConfig = PlannerConfig()):
        self.grid = grid
        self.config = config
        self.cost, self._clear = _costs(grid, config)
        self._hybrid: HybridAStar | None = None

    @property
    def hybrid(self) -> HybridAStar:
        """The Hybrid A* search on this map (built on first use)."""
        if self._hybrid is None:
            self._hybrid = HybridAStar(self.grid.geometry, self._clear, self.config.hybrid_settings())
        return self._hybrid

    def check_inside(self, xy: Sequence[float], what: str) -> None:
        """A :class:`PlanningError` if ``xy`` is off the map."""
        _, _, inside = self.grid.geometry.world_to_index(np.array([xy], dtype=np.float64))
        if not inside[0]:
            raise PlanningError(f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is outside the map")

    def check_free(self, xy: Sequence[float], what: str) -> tuple[int, int]:
        """The pixel of a start or goal, or a :class:`PlanningError` naming the problem."""
        rows, cols, inside = self.grid.geometry.world_to_index(np.array([xy], dtype=np.float64))
        if not inside[0]:
            raise PlanningError(f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is outside the map")
        r, c = int(rows[0]), int(cols[0])
        if self.grid.occupied[r, c]:
            raise PlanningError(f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is inside an obstacle")
        if not np.isfinite(self.cost[r, c]):
            raise PlanningError(
                f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is within {self.config.inflation_m:.2f} m of an obstacle "
                f"(clearance {self.grid.sdf[r, c]:.2f} m): the robot does not fit there"
            )
        return r, c

    def plan(self, start: tuple[float, ...], goal: tuple[float, ...], blocked_xy: np.ndarray | None = None) -> Route:
        """A route from ``start`` to ``goal``: each ``(x_m, y_m)`` or ``(x_m, y_m, yaw_rad)``, map frame.

        With method ``"hybrid"`` and a start heading: a Hybrid A* route the car can drive forward
        (arcs no tighter than ``turn_radius_m``, with ``headings``), ending at the goal's heading if
        it has one. Otherwise the grid route (headings ignored). ``blocked_xy (N, 2)`` [m]: obstacle
        points seen since the map was made (the local map's hits), inflated like the map's own.
        """
        start_xy, start_yaw = _split_pose(start, "start")
        goal_xy, goal_yaw = _split_pose(goal, "goal")
        if self.config.method == "hybrid" and start_yaw is not None:
            return self._plan_hybrid(start_xy, start_yaw, goal_xy, goal_yaw, blocked_xy)
        return self._plan_grid(start_xy, goal_xy, blocked_xy)

    def _plan_hybrid(self, start_xy: tuple[float, float], start_yaw: float, goal_xy: tuple[float, float],
                     goal_yaw: float | None, blocked_xy: np.ndarray | None) -> Route:
        self.check_free(start_xy, "start")
        self.check_free(goal_xy, "goal")
        try:
            path = self.hybrid.plan((start_xy[0], start_xy[1], start_yaw), goal_xy, goal_yaw, blocked_xy)
        except HybridAStarError as exc:
            raise PlanningError(str(exc)) from exc
        return Route(path.poses[:, :2].copy(), path.length_m, path.seconds, path.expansions, path.poses[:, 2].copy())

    def _plan_grid(self, start_xy: tuple[float, float], goal_xy: tuple[float, float], blocked_xy: np.ndarray | None) -> Route:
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

    def replan(self, start: tuple[float, ...], goal: tuple[float, ...], seen_xy: np.ndarray) -> Route | None:
        """A new route (as :meth:`plan`: poses or points) around the obstacles in ``seen_xy`` that
        the map does not know, or None when there are none (the route is not blocked by anything new)."""
        new = self.unknown_obstacles(seen_xy)
        if len(new) == 0:
            return None
        return self.plan(start, goal, new)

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


def _split_pose(pose: tuple[float, ...], what: str) -> tuple[tuple[float, float], float | None]:
    """``((x, y), yaw or None)`` of a point ``(x, y)`` or pose ``(x, y, yaw)``."""
    values = np.asarray(pose, dtype=np.float64).ravel()
    if len(values) not in (2, 3) or not np.all(np.isfinite(values)):
        raise PlanningError(f"{what} must be finite (x, y) or (x, y, yaw), got {tuple(pose)!r}")
    return (float(values[0]), float(values[1])), (float(values[2]) if len(values) == 3 else None)


def _resample(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points every ``spacing_m`` along a polyline (both ends kept)."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return xy[:1].copy()
    n = max(2, int(math.ceil(s[-1] / spacing_m)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=-1)
