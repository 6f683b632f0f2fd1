"""Where the robot is going: a goal, or a route to it, turned into each cycle's local targets.

A :class:`Mission` holds a goal point and optionally a route (waypoints in the same frame as the
poses, ending at the goal). Each control cycle, :meth:`Mission.local_targets` gives the local
planner, in the robot frame:

* the *lookahead goal*: the route point ``lookahead_m`` past the robot's projection onto the route
  (the goal itself once it is that close), for the goal-distance and terminal critics, so that a
  far goal behind walls never pulls the robot into them;
* the *path ahead*: the route from the robot's projection on, cropped to ``horizon_m`` of arc
  length, for the path critics (:mod:`cfu.critics`).

Progress along the route only moves forward (the projection is searched in a window ahead of the
last one), so a route that passes the same place twice is followed in order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .perception import relative_pose

__all__ = ["MissionConfig", "Mission", "LocalTargets", "route_blocked"]

F32 = np.float32


@dataclass(frozen=True)
class MissionConfig:
    """How a route is followed (SI units)."""

    lookahead_m: float = field(default=2.0, metadata={"range": (0.1, 100.0)})  # the goal the controller gets: this far along the route ahead
    horizon_m: float = field(default=4.0, metadata={"range": (0.1, 100.0)})  # the route ahead given to the path critics
    search_window_m: float = field(default=3.0, metadata={"range": (0.1, 1000.0)})  # the robot's place on the route is searched at most this far ahead of the last one
    # The route counts as blocked when the robot's footprint, placed on it within block_check_m
    # ahead, overlaps the local costmap by more than block_occupancy; a new route is planned
    # around what the local map shows, at most every replan_interval_s.
    block_check_m: float = field(default=2.0, metadata={"range": (0.0, 100.0)})
    block_occupancy: float = field(default=0.5, metadata={"range": (0.0, 1.0)})
    replan_interval_s: float = field(default=2.0, metadata={"range": (0.1, 3600.0)})
    # A goal with a heading: the lookahead point runs on this far past the goal along it (0: off).
    lead_out_m: float = field(default=0.0, metadata={"range": (0.0, 100.0)})


@dataclass
class LocalTargets:
    goal_xy: np.ndarray  # (2,) lookahead goal in the robot frame
    path_xy: np.ndarray | None  # (N, 2) route ahead in the robot frame
    final_goal_xy: np.ndarray  # (2,) the mission's goal in the robot frame
    distance_to_goal_m: float  # straight line
    remaining_m: float  # along the route (straight line without one)
    route_distance_m: float = 0.0  # how far the robot is from its route (0 without one)
    goal_yaw_error_rad: float | None = None  # wrap(goal yaw - robot yaw); None: the goal has no heading


class Mission:
    """A goal ``(x, y)`` and optionally a route ``(N, 2)`` ending at it (see the module docstring).

    ``goal_yaw``: the heading [rad, mission frame] the robot should arrive with, or None (any);
    ``xy_tolerance_m`` / ``yaw_tolerance_rad``: this goal's own tolerances (None: the configured
    ones, :class:`cfu.navigator.NavigatorConfig`)."""

    def __init__(self, goal_xy, route_xy=None, config: MissionConfig = MissionConfig(), goal_yaw: float | None = None,
                 xy_tolerance_m: float | None = None, yaw_tolerance_rad: float | None = None):
        self.goal = np.asarray(goal_xy, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(self.goal)):
            raise ValueError(f"goal {goal_xy} is not finite")
        if goal_yaw is not None and not math.isfinite(goal_yaw):
            raise ValueError(f"goal yaw {goal_yaw} is not finite")
        self.goal_yaw = None if goal_yaw is None else float(goal_yaw)
        for name, tol in (("xy tolerance", xy_tolerance_m), ("yaw tolerance", yaw_tolerance_rad)):
            if tol is not None and not (math.isfinite(tol) and tol > 0):
                raise ValueError(f"goal {name} {tol} must be a positive number")
        self.xy_tolerance_m, self.yaw_tolerance_rad = xy_tolerance_m, yaw_tolerance_rad
        self.config = config
        self.route: np.ndarray | None = None
        if route_xy is not None:
            route = np.asarray(route_xy, dtype=np.float64).reshape(-1, 2)
            if len(route) == 0 or not np.all(np.isfinite(route)):
                raise ValueError("a route needs finite waypoints")
            if np.hypot(*(route[-1] - self.goal)) > 1e-6:
                route = np.vstack([route, self.goal])
            self.route = route
            self._goal_s = _arc_lengths(route)[-1]
            if self.goal_yaw is not None and len(route) > 1 and config.lead_out_m > 0:
                # A lead-out along the goal's heading: the lookahead point runs on through the goal,
                # so the car arrives along that heading instead of turning to the goal point.
                heading = np.array([math.cos(self.goal_yaw), math.sin(self.goal_yaw)])
                steps = np.arange(1, int(math.ceil(config.lead_out_m / 0.25)) + 1) * (config.lead_out_m / math.ceil(config.lead_out_m / 0.25))
                route = np.vstack([route, self.goal + steps[:, None] * heading])
            self._follow = route  # the route, and its lead-out
            self._cum = _arc_lengths(route)
        self._s = 0.0  # progress along the route [m]

    @property
    def length_m(self) -> float:
        return float(self._goal_s) if self.route is not None else 0.0

    def replace_route(self, route_xy) -> None:
        """A new route to the same goal (a re-plan): progress starts again from its beginning."""
        fresh = Mission(self.goal, route_xy, self.config, self.goal_yaw, self.xy_tolerance_m, self.yaw_tolerance_rad)
        self.route, self._follow, self._cum, self._goal_s, self._s = fresh.route, fresh._follow, fresh._cum, fresh._goal_s, 0.0

    def _project(self, xy: np.ndarray) -> float:
        """Arc length of the nearest route point within the search window ahead of the progress."""
        r, cum = self._follow, self._cum
        if len(r) == 1:
            return 0.0
        # At the route's end (progress == its length) the search still holds the last segment.
        lo = min(max(0, int(np.searchsorted(cum, self._s, side="right")) - 1), len(r) - 2)
        hi = int(np.searchsorted(cum, self._s + self.config.search_window_m, side="right"))
        hi = min(max(hi, lo + 1), len(r) - 1)
        a, b = r[lo:hi], r[lo + 1 : hi + 1]
        ab = b - a
        l2 = np.maximum((ab**2).sum(-1), 1e-12)
        t = np.clip(((xy - a) * ab).sum(-1) / l2, 0.0, 1.0)
        d2 = ((a + t[:, None] * ab - xy) ** 2).sum(-1)
        j = int(d2.argmin())
        return float(cum[lo + j] + t[j] * math.sqrt(l2[j]))

    def _point_at(self, s: np.ndarray) -> np.ndarray:
        r, cum = self._follow, self._cum
        return np.stack([np.interp(s, cum, r[:, 0]), np.interp(s, cum, r[:, 1])], axis=-1)

    def local_targets(self, pose) -> LocalTargets:
        """This cycle's targets for the robot at ``pose = (x, y, yaw)`` (the mission's frame)."""
        pose = np.asarray(pose, dtype=np.float64)
        final = relative_pose(pose, np.array([self.goal[0], self.goal[1], 0.0]))[:2]
        dist = float(np.hypot(*final))
        yaw_err = None if self.goal_yaw is None else float((self.goal_yaw - pose[2] + math.pi) % (2 * math.pi) - math.pi)
        if self.route is None or len(self.route) < 2:
            return LocalTargets(final.astype(F32), None, final.astype(F32), dist, dist, 0.0, yaw_err)
        s_near = self._project(pose[:2])
        off = float(np.hypot(*(self._point_at(np.array([s_near]))[0] - pose[:2])))
        self._s = max(self._s, s_near)
        cfg = self.config
        total = float(self._cum[-1])  # with the lead-out
        carrot = self._point_at(np.array([min(self._s + cfg.lookahead_m, total)]))[0]
        goal_local = relative_pose(pose, np.array([carrot[0], carrot[1], 0.0]))[:2]
        goal_s = self._goal_s
        s_end = min(max(self._s, goal_s), self._s + cfg.horizon_m)  # the path ahead ends at the goal
        inner = self._cum[(self._cum > self._s) & (self._cum < s_end)]
        s_pts = np.concatenate([[self._s], inner, [s_end]])
        pts = self._point_at(s_pts)
        path_local = relative_pose(pose, np.c_[pts, np.zeros(len(pts))])[:, :2]
        return LocalTargets(goal_local.astype(F32), path_local.astype(F32), final.astype(F32), dist, max(goal_s - self._s, 0.0), off, yaw_err)


def _arc_lengths(xy: np.ndarray) -> np.ndarray:
    seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(seg)])


def route_blocked(path_xy: np.ndarray | None, occupancy, config: MissionConfig) -> bool:
    """Whether the route ahead ``path_xy (N, 2)`` (robot frame) is blocked within
    ``config.block_check_m``: the footprint occupancy ``occupancy(poses (M, 3)) -> (M,)`` of the
    robot placed on it, facing along it, exceeds ``config.block_occupancy`` somewhere."""
    if path_xy is None or len(path_xy) < 2 or config.block_check_m <= 0:
        return False
    seg = np.hypot(*np.diff(path_xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.2, min(s[-1], config.block_check_m), 0.05)  # ahead of the robot's own footprint
    if len(t) == 0:
        return False
    x, y = np.interp(t, s, path_xy[:, 0]), np.interp(t, s, path_xy[:, 1])
    heading = np.arctan2(np.gradient(y), np.gradient(x)) if len(t) > 1 else np.zeros(1)
    poses = np.stack([x, y, heading], axis=-1).astype(F32)[None]
    return bool((occupancy(poses)[0] > config.block_occupancy).any())
