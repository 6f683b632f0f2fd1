"""Hybrid A* (Dolgov, Thrun, Montemerlo, Diebel 2010) for a forward-driving car on an occupancy grid.

The state ``(x_m, y_m, yaw_rad)`` is continuous (map frame, REP-103: x forward, y left, yaw
counter-clockwise); the closed set is a discretisation of it into ``cell_m`` squares and
``heading_bins`` headings. A node is expanded into ``steering_samples`` circular arcs of length
``step_m`` whose curvatures lie in ``[-1/R, +1/R]`` (R = ``turn_radius_m``), so every route is
drivable by a car whose minimum turning radius is at most R.

Heading lattice: each arc turns the heading by a whole number of heading bins, so a node's heading
is exactly ``start_yaw + b * 2 pi / heading_bins``. The arcs' sample points are therefore
precomputed per heading bin once per plan (``(heading_bins, P, S, 2)`` offsets) and a node is
expanded with one table lookup, one add and one bilinear clearance lookup for all of its arcs.

Defaults and why: 0.15 m cells (3 pixels of a 0.05 m map; a 0.9 m door leaves 0.3 m for the
centre of a 0.3 m disc, two cells, so a door is not one cell that the first arrival closes) and
72 headings (5 deg); 0.3 m arcs (longer than a cell's 0.21 m diagonal, so every expansion leaves
its cell; at R = 0.65 m a full-lock arc turns 5 bins, 25 deg) at 7 curvatures (0, +-2, +-3, +-5
bins: small ones to line up with a corridor, whatever the start heading's offset to the lattice).

Cost of an arc: its length times the clearance cost of the grid planner (``1 + w * near^2``,
:func:`clearance_cost`, averaged over the arc's samples), plus a steering penalty (fraction of
full lock times the length) and a steering-change penalty (fraction of full lock changed).

Collision check: every sample point of an arc (at most one grid cell apart) must have a clearance
(the map's SDF minus the robot's inflation radius, bilinear) of at least half the sample spacing,
so the disc of radius ``inflation_m`` stays off the obstacles between samples too (the SDF is
1-Lipschitz).

Heuristic: ``heuristic_weight`` times the cost-to-go of the grid planner's 8-connected
minimum-cost search from the goal (:class:`skimage.graph.MCP_Geometric` on the clearance cost
coarsened to ``heuristic_cell_m`` by taking each block's cheapest cell, so narrow doors stay open),
and, for a goal with a heading and nodes within ``dubins_heuristic_m`` of it, at least the
obstacle-free Dubins distance (Dolgov's max of the two). The Dubins term is off by default: on a
50 m office floor it made plans to a goal with a heading 10-30 times slower (3-10 s instead of
0.2-0.5 s): it ranks poses by a shortcut the walls forbid, and the search floods every pose near
the goal before it takes the door; the Dubins shots already finish the approach in open space.
The cost-to-go field is what costs time on a big map; it is CACHED per goal (its coarse cell) and
per set of new obstacle cells, so re-plans to the same goal as the car drives only run the search.

Analytic expansion: every few expansions (every one when close) a Dubins curve from the node to the
goal is tried and accepted when collision-free. A goal without a heading accepts any final heading
(Dubins curves to the goal point with a few final headings, shortest first), or a node within
``goal_tolerance_m``.

The search is bounded by ``max_expansions`` and ``max_seconds``; a failure says why (no collision-
free arc from the start, the search space exhausted for this turning radius, or the bound reached).
"""

from __future__ import annotations

import heapq
import math
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .dynamics import wrap_angle
from .grid import GridGeometry, bilinear

__all__ = [
    "DUBINS_WORDS",
    "HybridAStarError",
    "HybridAStarSettings",
    "HybridPath",
    "HybridAStar",
    "arc_poses",
    "clearance_cost",
    "dubins_words",
    "dubins_shortest",
]

TWO_PI = 2.0 * math.pi

DUBINS_WORDS = ("LSL", "RSR", "LSR", "RSL", "RLR", "LRL")
# Turn direction of each word's three segments (+1 left, -1 right, 0 straight): curvature = sign / R.
DUBINS_SIGNS = np.array([[1, 0, 1], [-1, 0, -1], [1, 0, -1], [-1, 0, 1], [-1, 1, -1], [1, -1, 1]], dtype=np.float64)


class HybridAStarError(ValueError):
    """No route: the message says why (start boxed in, search exhausted for the turning radius, bound hit)."""


def clearance_cost(clearance_m: np.ndarray, clearance_band_m: float, weight: float) -> np.ndarray:
    """Cost per metre of travel at a clearance ``(H, W)`` [m beyond the inflation]: ``inf`` where
    the clearance is not positive, ``1 + weight * (1 - c / band)^2`` within ``clearance_band_m`` of
    the inflated obstacles, 1 beyond (float64, same shape)."""
    cost = np.full(clearance_m.shape, np.inf)
    ok = clearance_m > 0
    if clearance_band_m > 0:
        near = np.clip(1.0 - clearance_m[ok] / clearance_band_m, 0.0, 1.0)
        cost[ok] = 1.0 + weight * near**2
    else:
        cost[ok] = 1.0
    return cost


# ----------------------------------------------------------------------------------------------
# Arcs and Dubins curves
# ----------------------------------------------------------------------------------------------


def _chord(theta: np.ndarray, curvature: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Displacement ``(dx, dy)`` [m] after ``s`` [m] on an arc of ``curvature`` [1/m] from heading
    ``theta`` (exact, and stable at zero curvature: the chord is ``s * sinc(k s / 2)`` long)."""
    half = 0.5 * curvature * s
    length = s * np.sinc(half / math.pi)
    return length * np.cos(theta + half), length * np.sin(theta + half)


def arc_poses(start: tuple[float, float, float], curvatures: np.ndarray, lengths: np.ndarray, spacing_m: float) -> np.ndarray:
    """Poses ``(N, 3)`` ``(x_m, y_m, yaw_rad)`` every ``spacing_m`` or less along a chain of arcs
    (curvature ``(K,)`` [1/m], length ``(K,)`` [m]) from ``start``; both ends included, yaw wrapped
    to [-pi, pi)."""
    k = np.asarray(curvatures, dtype=np.float64).ravel()
    s = np.asarray(lengths, dtype=np.float64).ravel()
    x0, y0, yaw0 = (float(v) for v in start)
    if len(s) == 0 or s.sum() <= 0:
        return np.array([[x0, y0, float(wrap_angle(np.float64(yaw0)))]])
    yaw_start = yaw0 + np.concatenate([[0.0], np.cumsum(k * s)[:-1]])
    dx, dy = _chord(yaw_start, k, s)
    x_start = x0 + np.concatenate([[0.0], np.cumsum(dx)[:-1]])
    y_start = y0 + np.concatenate([[0.0], np.cumsum(dy)[:-1]])
    end = np.cumsum(s)
    n = max(1, int(math.ceil(end[-1] / spacing_m - 1e-9)))
    u = np.linspace(0.0, end[-1], n + 1)
    idx = np.minimum(np.searchsorted(end, u, side="left"), len(s) - 1)
    local = u - (end[idx] - s[idx])
    dx, dy = _chord(yaw_start[idx], k[idx], local)
    return np.stack([x_start[idx] + dx, y_start[idx] + dy, wrap_angle(yaw_start[idx] + k[idx] * local)], axis=-1)


def _mod2pi(a: np.ndarray) -> np.ndarray:
    return np.mod(a, TWO_PI)


def dubins_words(start: np.ndarray, goal: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """All six Dubins words between poses (forward driving, turning radius ``radius_m``).

    Args:
        start, goal: ``(..., 3)`` ``(x_m, y_m, yaw_rad)``, broadcast against each other.
    Returns:
        ``segments (..., 6, 3)``: each word's three segment lengths [m] (order of
        :data:`DUBINS_WORDS`; arcs turn by ``length / radius_m`` rad), and ``lengths (..., 6)``
        [m], ``inf`` where the word does not exist.

    The normalised form of Shkel and Lumelsky: with ``d`` the distance over R and ``a``, ``b`` the
    start and goal headings relative to the start-goal line, each word's lengths are closed-form.
    """
    start = np.asarray(start, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    dx = goal[..., 0] - start[..., 0]
    dy = goal[..., 1] - start[..., 1]
    d = np.hypot(dx, dy) / radius_m
    phi = np.arctan2(dy, dx)
    a = _mod2pi(start[..., 2] - phi)
    b = _mod2pi(goal[..., 2] - phi)
    sa, ca, sb, cb = np.sin(a), np.cos(a), np.sin(b), np.cos(b)
    cab = np.cos(a - b)
    d2 = d * d
    nan = np.nan
    with np.errstate(invalid="ignore"):
        # LSL
        p2 = 2.0 + d2 - 2.0 * cab + 2.0 * d * (sa - sb)
        tmp = np.arctan2(cb - ca, d + sa - sb)
        lsl = (_mod2pi(tmp - a), np.sqrt(np.where(p2 >= 0, p2, nan)), _mod2pi(b - tmp))
        # RSR
        p2 = 2.0 + d2 - 2.0 * cab + 2.0 * d * (sb - sa)
        tmp = np.arctan2(ca - cb, d - sa + sb)
        rsr = (_mod2pi(a - tmp), np.sqrt(np.where(p2 >= 0, p2, nan)), _mod2pi(tmp - b))
        # LSR
        p2 = -2.0 + d2 + 2.0 * cab + 2.0 * d * (sa + sb)
        p = np.sqrt(np.where(p2 >= 0, p2, nan))
        tmp = np.arctan2(-ca - cb, d + sa + sb) - np.arctan2(-2.0, p)
        lsr = (_mod2pi(tmp - a), p, _mod2pi(tmp - b))
        # RSL
        p2 = -2.0 + d2 + 2.0 * cab - 2.0 * d * (sa + sb)
        p = np.sqrt(np.where(p2 >= 0, p2, nan))
        tmp = np.arctan2(ca + cb, d - sa - sb) - np.arctan2(2.0, p)
        rsl = (_mod2pi(a - tmp), p, _mod2pi(b - tmp))
        # RLR
        c = (6.0 - d2 + 2.0 * cab + 2.0 * d * (sa - sb)) / 8.0
        p = _mod2pi(TWO_PI - np.arccos(np.where(np.abs(c) <= 1.0, c, nan)))
        t = _mod2pi(a - np.arctan2(ca - cb, d - sa + sb) + 0.5 * p)
        rlr = (t, p, _mod2pi(a - b - t + p))
        # LRL
        c = (6.0 - d2 + 2.0 * cab + 2.0 * d * (sb - sa)) / 8.0
        p = _mod2pi(TWO_PI - np.arccos(np.where(np.abs(c) <= 1.0, c, nan)))
        t = _mod2pi(-a - np.arctan2(ca - cb, d + sa - sb) + 0.5 * p)
        lrl = (t, p, _mod2pi(b - a - t + p))
    seg = np.stack([np.stack(w, axis=-1) for w in (lsl, rsr, lsr, rsl, rlr, lrl)], axis=-2) * radius_m
    total = seg.sum(axis=-1)
    total = np.where(np.isfinite(total), total, np.inf)
    return seg, total


def dubins_shortest(start: tuple[float, float, float], goal: tuple[float, float, float], radius_m: float) -> tuple[str, np.ndarray, float]:
    """The shortest Dubins curve between two poses: ``(word, segment lengths (3,) [m], length [m])``."""
    seg, total = dubins_words(np.asarray(start, np.float64), np.asarray(goal, np.float64), radius_m)
    w = int(np.argmin(total))
    return DUBINS_WORDS[w], seg[w], float(total[w])


# ----------------------------------------------------------------------------------------------
# Search
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HybridAStarSettings:
    """Search parameters (SI units); :class:`cfu.planning.PlannerConfig` documents each one."""

    turn_radius_m: float = 0.65
    inflation_m: float = 0.3
    cell_m: float = 0.15
    step_m: float = 0.3
    heading_bins: int = 72
    steering_samples: int = 7
    steer_weight: float = 0.1
    steer_change_weight: float = 0.3
    clearance_m: float = 0.6
    clearance_weight: float = 3.0
    heuristic_cell_m: float = 0.2
    heuristic_weight: float = 1.5
    dubins_heuristic_m: float = 0.0
    goal_tolerance_m: float = 0.1
    max_expansions: int = 40_000
    max_seconds: float = 2.0
    waypoint_spacing_m: float = 0.25
    batch: int = 8

    def max_turn_bins(self) -> int:
        """Heading bins turned by a full-lock arc (the largest whole number within 1/R)."""
        return int(math.floor(self.step_m / self.turn_radius_m / (TWO_PI / self.heading_bins) + 1e-9))


@dataclass
class HybridPath:
    """A drivable route: ``poses (N, 3)`` ``(x_m, y_m, yaw_rad)`` in the map frame, at most
    ``waypoint_spacing_m`` apart along the arcs, and how it was found."""

    poses: np.ndarray
    length_m: float
    expansions: int
    seconds: float
    heuristic_s: float  # building the cost-to-go field (0 when it came from the cache)
    analytic: bool  # ended with a Dubins curve (else at a node within the goal tolerance)


class HybridAStar:
    """Hybrid A* on one static map.

    Args:
        geometry: the map's geometry.
        clearance: ``(H, W)`` float32 [m], the map's SDF minus ``settings.inflation_m`` (> 0 where
            the robot's disc fits).
        settings: the search parameters.

    Cached: the per-metre clearance cost of the map (once), and the coarse cost-to-go field per goal
    cell and set of new obstacle cells (the last ``cache_size``). ``last_nodes``: the ``(x, y)`` lists
    [m] of every node the last search generated, to look at when a search is slow or fails.
    """

    cache_size = 8

    def __init__(self, geometry: GridGeometry, clearance: np.ndarray, settings: HybridAStarSettings = HybridAStarSettings()):
        if settings.max_turn_bins() < 1:
            raise ValueError(f"step_m {settings.step_m} turns less than one heading bin at the turning radius "
                             f"{settings.turn_radius_m} m: lengthen the step or use more heading bins")
        self.geometry = geometry
        self.settings = settings
        self.clearance = self._with_border(np.asarray(clearance, dtype=np.float32))
        self._cost = clearance_cost(self.clearance, settings.clearance_m, settings.clearance_weight)
        self._heuristics: OrderedDict[tuple, np.ndarray] = OrderedDict()
        s = settings
        res = geometry.resolution_m
        self.factor = max(1, int(round(s.heuristic_cell_m / res)))
        m_max = s.max_turn_bins()
        self.turn_bins = np.unique(np.round(np.linspace(-m_max, m_max, s.steering_samples)).astype(int))
        self.curvatures = self.turn_bins * (TWO_PI / s.heading_bins) / s.step_m  # (P,) [1/m], |k| <= 1/R
        self.samples = max(2, int(math.ceil(s.step_m / min(res, 0.05))))
        self.sample_spacing_m = s.step_m / self.samples
        self.margin_m = 0.5 * self.sample_spacing_m  # the disc stays clear between samples (SDF is 1-Lipschitz)
        lock = self.turn_bins / m_max
        self.arc_cost = s.step_m * (1.0 + s.steer_weight * np.abs(lock))  # (P,)
        self.change_cost = s.steer_change_weight * np.abs(lock[:, None] - lock[None, :])  # (P_prev, P)
        self.straight = int(np.flatnonzero(self.turn_bins == 0)[0]) if (self.turn_bins == 0).any() else len(lock) // 2
        # Final headings tried by a Dubins shot to a goal without a heading (relative to the bearing).
        self.shot_yaws = np.radians(np.arange(-180, 180, 30.0))

    @staticmethod
    def _with_border(clearance: np.ndarray) -> np.ndarray:
        """The clearance with its outer ring negative, so that lookups off the map (clamped to the
        border by :func:`bilinear`) count as collisions."""
        out = clearance.copy()
        ring = min(-0.5, float(out.min()))
        out[0, :] = out[-1, :] = ring
        out[:, 0] = out[:, -1] = ring
        return out

    def clear_cache(self) -> None:
        """Forget the cached cost-to-go fields (the next plan to any goal builds its own)."""
        self._heuristics.clear()

    # -- obstacles and heuristic ---------------------------------------------------------------

    def with_obstacles(self, points_xy: np.ndarray) -> np.ndarray:
        """The clearance field with new obstacle points ``(N, 2)`` [m] added (an exact distance
        transform in their padded bounding box)."""
        s = self.settings
        geom = self.geometry
        r, c, inside = geom.world_to_index(np.asarray(points_xy, np.float64).reshape(-1, 2))
        r, c = r[inside], c[inside]
        out = self.clearance.copy()
        if len(r) == 0:
            return out
        pad = int(math.ceil((s.inflation_m + s.clearance_m) / geom.resolution_m)) + 2
        h, w = out.shape
        r0, r1 = max(0, int(r.min()) - pad), min(h, int(r.max()) + pad + 1)
        c0, c1 = max(0, int(c.min()) - pad), min(w, int(c.max()) + pad + 1)
        hit = np.ones((r1 - r0, c1 - c0), dtype=bool)
        hit[r - r0, c - c0] = False
        dist = ndimage.distance_transform_edt(hit) * geom.resolution_m - s.inflation_m
        np.minimum(out[r0:r1, c0:c1], dist.astype(np.float32), out=out[r0:r1, c0:c1])
        return out

    def heuristic(self, goal_xy: tuple[float, float], clearance: np.ndarray | None = None, key: bytes = b"") -> tuple[np.ndarray, float]:
        """The coarse cost-to-go field ``(Hc, Wc)`` [m of travel at clearance cost 1] to ``goal_xy``,
        and the seconds spent building it (0 from the cache). ``clearance``: a field with new
        obstacles (``key`` names them for the cache); None: the map's."""
        from skimage.graph import MCP_Geometric

        f = self.factor
        geom = self.geometry
        r, c, _ = geom.world_to_index(np.array([goal_xy], np.float64))
        goal_rc = (int(r[0]) // f, int(c[0]) // f)
        cache_key = (goal_rc, key)
        if cache_key in self._heuristics:
            self._heuristics.move_to_end(cache_key)
            return self._heuristics[cache_key], 0.0
        t0 = time.perf_counter()
        cost = self._cost if clearance is None else clearance_cost(clearance, self.settings.clearance_m, self.settings.clearance_weight)
        h, w = cost.shape
        hc, wc = -(-h // f), -(-w // f)
        if f > 1:  # each coarse cell costs its cheapest fine cell: optimistic, and a door stays open
            padded = np.full((hc * f, wc * f), np.inf)
            padded[:h, :w] = cost
            cost = padded.reshape(hc, f, wc, f).min(axis=(1, 3))
        if not np.isfinite(cost[goal_rc]):
            field = np.full(cost.shape, np.inf)
        else:
            dist, _ = MCP_Geometric(cost, fully_connected=True).find_costs([goal_rc])
            field = dist * (geom.resolution_m * f)
            # A node can sit in a coarse cell the inflation just covers: give it its neighbours' value.
            gaps = ~np.isfinite(field)
            field[gaps] = (ndimage.grey_erosion(np.where(gaps, np.inf, field), size=3) + geom.resolution_m * f * 1.5)[gaps]
        self._heuristics[cache_key] = field
        while len(self._heuristics) > self.cache_size:
            self._heuristics.popitem(last=False)
        return field, time.perf_counter() - t0

    # -- the search ----------------------------------------------------------------------------

    def _table(self, yaw0: float) -> np.ndarray:
        """Sample offsets ``(heading_bins, P, S, 2)`` [m] of every arc from every lattice heading."""
        s = self.settings
        yaw = yaw0 + np.arange(s.heading_bins) * (TWO_PI / s.heading_bins)
        dist = np.arange(1, self.samples + 1) * self.sample_spacing_m
        dx, dy = _chord(yaw[:, None, None], self.curvatures[None, :, None], dist[None, None, :])
        return np.stack([dx, dy], axis=-1)

    def collision_free(self, poses: np.ndarray, clearance: np.ndarray) -> bool:
        """Whether the disc fits at every point ``(N, >=2)`` (sampled at most ``sample_spacing_m`` apart)."""
        return bool(bilinear(clearance, self.geometry, poses[:, :2]).min() >= self.margin_m)

    def _shot(self, pose: tuple[float, float, float], goal_xy: tuple[float, float], goal_yaw: float | None,
              clearance: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """A collision-free Dubins curve ``(curvatures (3,), lengths (3,))`` from ``pose`` to the goal, or None."""
        R = self.settings.turn_radius_m
        # Far from the goal, a wall across the straight line (away from both ends, where a Dubins curve
        # leaves it) rules the curve out in practice; the line costs ~1/20 of sampling the candidates.
        dist = math.hypot(goal_xy[0] - pose[0], goal_xy[1] - pose[1])
        if dist > 6.0 * R:
            u = np.linspace(2.0 * R / dist, 1.0 - 2.0 * R / dist, max(2, int(dist / (2.0 * self.geometry.resolution_m))))
            line = np.stack([pose[0] + u * (goal_xy[0] - pose[0]), pose[1] + u * (goal_xy[1] - pose[1])], axis=-1)
            if bilinear(clearance, self.geometry, line).min() < 0:
                return None
        if goal_yaw is None:
            bearing = math.atan2(goal_xy[1] - pose[1], goal_xy[0] - pose[0])
            yaws = bearing + self.shot_yaws
            goals = np.stack([np.full_like(yaws, goal_xy[0]), np.full_like(yaws, goal_xy[1]), yaws], axis=-1)
        else:
            goals = np.array([[goal_xy[0], goal_xy[1], goal_yaw]])
        seg, total = dubins_words(np.asarray(pose, np.float64)[None, :], goals, R)
        seg, total = seg.reshape(-1, 3), total.ravel()
        signs = np.tile(DUBINS_SIGNS, (len(goals), 1))
        for j in np.argsort(total)[:3]:
            if not np.isfinite(total[j]):
                break
            curv = signs[j] / R
            pts = arc_poses(pose, curv, seg[j], self.sample_spacing_m)
            if self.collision_free(pts, clearance):
                return curv, seg[j]
        return None

    def plan(self, start: tuple[float, float, float], goal_xy: tuple[float, float], goal_yaw: float | None = None,
             blocked_xy: np.ndarray | None = None) -> HybridPath:
        """A forward route from the pose ``start`` to ``goal_xy`` [m] (with ``goal_yaw`` [rad]: ending
        at that heading), around the map's obstacles and the points ``blocked_xy (N, 2)`` [m].

        New obstacle points within ``inflation_m`` of the start are ignored (the robot is there: they
        are its own body or noise), as the grid planner never blocks its start cell.
        """
        t0 = time.perf_counter()
        s = self.settings
        geom = self.geometry
        sx, sy, syaw = (float(v) for v in start)
        gx, gy = (float(v) for v in goal_xy)
        key = b""
        clearance = self.clearance
        if blocked_xy is not None and len(blocked_xy):
            pts = np.asarray(blocked_xy, np.float64).reshape(-1, 2)
            pts = pts[np.hypot(pts[:, 0] - sx, pts[:, 1] - sy) > s.inflation_m]
            if len(pts):
                r, c, inside = geom.world_to_index(pts)
                key = np.unique(r[inside] * geom.shape[1] + c[inside]).tobytes()
                clearance = self.with_obstacles(pts)
        if float(bilinear(clearance, geom, np.array([[gx, gy]]))[0]) <= 0:
            raise HybridAStarError(f"goal ({gx:.2f}, {gy:.2f}) is within {s.inflation_m:.2f} m of an obstacle (new ones included)")
        h_field, heuristic_s = self.heuristic((gx, gy), clearance if key else None, key)
        f = self.factor
        ox, oy = geom.origin_xy_m
        inv_res = 1.0 / geom.resolution_m
        top = geom.shape[0] - 1
        hc, wc = h_field.shape
        h_flat = h_field.ravel()

        def h_index(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            # Ends of colliding arcs may lie off the map: clamp (ufuncs; np.clip is slower on small arrays).
            col = np.minimum(np.maximum(((x - ox) * inv_res).astype(np.int64) // f, 0), wc - 1)
            row = np.minimum(np.maximum((top - ((y - oy) * inv_res).astype(np.int64)) // f, 0), hc - 1)
            return row * wc + col

        h_start = float(h_flat[h_index(np.array([sx]), np.array([sy]))[0]])
        if not np.isfinite(h_start):
            raise HybridAStarError(f"no path from ({sx:.2f}, {sy:.2f}) to ({gx:.2f}, {gy:.2f}) with "
                                   f"{s.inflation_m:.2f} m of clearance{' around the new obstacles' if key else ''} "
                                   f"(even for a robot turning on the spot)")

        nb = s.heading_bins
        table = self._table(syaw)  # (nb, P, S, 2)
        next_bin = (np.arange(nb)[:, None] + self.turn_bins[None, :]) % nb  # (nb, P)
        dyaw = TWO_PI / nb
        inv_cell = 1.0 / s.cell_m
        ncx = int(math.ceil(geom.shape[1] * geom.resolution_m * inv_cell)) + 1
        band_inv = 1.0 / s.clearance_m if s.clearance_m > 0 else 0.0
        w_clear = s.clearance_weight * s.step_m
        w_h = s.heuristic_weight
        R = s.turn_radius_m
        dubins_near_m = s.dubins_heuristic_m
        margin = self.margin_m
        goal_pose = None if goal_yaw is None else np.array([gx, gy, goal_yaw])

        def cell_key(x: float, y: float, b: int) -> int:
            return (int((y - oy) * inv_cell) * ncx + int((x - ox) * inv_cell)) * nb + b

        # Nodes as parallel lists: pose, lattice heading bin, arc taken to it, cost so far, parent, key.
        X, Y, B, A, G, PARENT = [sx], [sy], [0], [self.straight], [0.0], [-1]
        KEY = [cell_key(sx, sy, 0)]
        heap: list[tuple[float, int]] = [(w_h * h_start, 0)]
        best: dict[int, float] = {}
        closed: set[int] = set()
        expansions = 0
        since_shot = 10**9
        shot: tuple[np.ndarray, np.ndarray] | None = None
        end_node = -1
        any_arc = False
        reason = ""
        batch: list[int] = []
        while heap and end_node < 0 and not reason:
            # Pop the best few open nodes and expand them together: one numpy pass for all their arcs.
            batch.clear()
            while heap and len(batch) < s.batch:
                i = heapq.heappop(heap)[1]
                if KEY[i] in closed:
                    continue
                closed.add(KEY[i])
                expansions += 1
                x, y = X[i], Y[i]
                d_goal = math.hypot(gx - x, gy - y)
                if goal_yaw is None and d_goal <= s.goal_tolerance_m:
                    end_node = i
                    break
                since_shot += 1
                if d_goal < 15.0 and since_shot >= min(10.0, max(1.0, d_goal)):  # more often when close
                    since_shot = 0
                    shot = self._shot((x, y, syaw + B[i] * dyaw), (gx, gy), goal_yaw, clearance)
                    if shot is not None:
                        end_node = i
                        break
                batch.append(i)
            if end_node >= 0 or not batch:
                break
            if expansions >= s.max_expansions:
                reason = f"the search reached max_expansions ({s.max_expansions})"
            elif time.perf_counter() - t0 > s.max_seconds:
                reason = f"the search reached max_seconds ({s.max_seconds:.2f} s)"
            bins = np.array([B[i] for i in batch])
            pts = table[bins] + np.array([[X[i], Y[i]] for i in batch])[:, None, None, :]  # (K, P, S, 2)
            clr = bilinear(clearance, geom, pts)  # (K, P, S)
            ok = clr.min(axis=-1) >= margin  # (K, P)
            cand = np.flatnonzero(ok).tolist()
            if not cand:
                continue
            any_arc = True
            near = np.clip(1.0 - clr * band_inv, 0.0, 1.0)
            g_new = (np.array([G[i] for i in batch])[:, None] + self.arc_cost + self.change_cost[[A[i] for i in batch]]
                     + w_clear * (near * near).mean(axis=-1))
            ex = pts[:, :, -1, 0]
            ey = pts[:, :, -1, 1]
            nbins = next_bin[bins]
            h = h_flat[h_index(ex, ey)]
            if goal_pose is not None and min(math.hypot(gx - X[i], gy - Y[i]) for i in batch) < dubins_near_m:
                ends = np.stack([ex, ey, syaw + nbins * dyaw], axis=-1)
                h = np.maximum(h, dubins_words(ends, goal_pose, R)[1].min(axis=-1))
            f_list = (g_new + w_h * h).ravel().tolist()
            keys = ((((ey - oy) * inv_cell).astype(np.int64) * ncx + ((ex - ox) * inv_cell).astype(np.int64)) * nb
                    + nbins).ravel().tolist()
            g_list = g_new.ravel().tolist()
            ex_l, ey_l, nb_l = ex.ravel().tolist(), ey.ravel().tolist(), nbins.ravel().tolist()
            p_count = ok.shape[1]
            for j in cand:
                kj = keys[j]
                gj = g_list[j]
                if kj in closed or gj >= best.get(kj, math.inf):
                    continue
                best[kj] = gj
                heapq.heappush(heap, (f_list[j], len(X)))
                X.append(ex_l[j])
                Y.append(ey_l[j])
                B.append(nb_l[j])
                A.append(j % p_count)
                G.append(gj)
                PARENT.append(batch[j // p_count])
                KEY.append(kj)
        seconds = time.perf_counter() - t0
        self.last_nodes = (X, Y)
        if end_node < 0:
            R_txt = f"turning radius {R:.2f} m"
            if not any_arc:
                raise HybridAStarError(
                    f"no forward arc with the {R_txt} fits from the start pose ({sx:.2f}, {sy:.2f}, {math.degrees(syaw):.0f} deg): "
                    f"it faces an obstacle too closely to turn (back up and re-plan)")
            if not reason:
                reason = f"every pose reachable driving forward was searched ({expansions} expansions, {seconds:.2f} s)"
            else:
                reason += f" after {expansions} expansions in {seconds:.2f} s"
            raise HybridAStarError(
                f"no feasible path for the {R_txt} from ({sx:.2f}, {sy:.2f}, {math.degrees(syaw):.0f} deg) to "
                f"({gx:.2f}, {gy:.2f}): {reason}; a robot turning on the spot would have one "
                f"(if the start is close to an obstacle: back up and re-plan)")
        arcs = []
        i = end_node
        while PARENT[i] >= 0:
            arcs.append(A[i])
            i = PARENT[i]
        arcs.reverse()
        curv = self.curvatures[arcs]
        lens = np.full(len(arcs), s.step_m)
        if shot is not None:
            curv = np.concatenate([curv, shot[0]])
            lens = np.concatenate([lens, shot[1]])
        poses = arc_poses((sx, sy, syaw), curv, lens, s.waypoint_spacing_m)
        return HybridPath(poses, float(lens.sum()), expansions, time.perf_counter() - t0, heuristic_s, shot is not None)
