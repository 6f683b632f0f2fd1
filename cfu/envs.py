"""Seeded environment generators: BARN-style cellular-automata maps and concave polygons.

* :func:`generate_barn_grid` re-implements the BARN generator from its description
  (``data/barn/README.md`` of the shared material): random fill with walls on the first and last
  row, synchronous smoothing, then acceptance by left-right connectivity and an A* path on the
  Jackal C-space (every path cell keeps a free 5 x 5 window).
* :func:`generate_polygon_env` builds VisDiff-like concave polygons: random vertices untangled
  into a simple polygon by 2-opt, scaled to about 5 m, rasterised with the interior free; the
  start/goal pair maximises the link diameter over a visibility graph of clear points and the
  start heading follows the A* path.
* :func:`generate_office_env` builds office floors on a cell grid: parallel corridors joined by
  connectors, dead-end stubs, rooms of 2-4 m (some opening only into a neighbour), doors of
  0.8-1.0 m that the car drives through both ways (:func:`door_crossable`), furniture clear of
  the doors, and routed tasks from :func:`indoor_tasks`.
"""

from __future__ import annotations

import functools
import heapq
import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from .grid import GridGeometry, MapTask, OccupancyGrid, bilinear, signed_distance
from .map_files import BarnConversion, barn_grid_to_map, load_npz, save_npz

__all__ = [
    "BarnSettings",
    "barn_setting_for_world",
    "generate_barn_grid",
    "PolygonSettings",
    "Environment",
    "generate_polygon_env",
    "IndoorSettings",
    "generate_indoor_env",
    "indoor_tasks",
    "OfficeSettings",
    "generate_office_env",
    "door_crossable",
    "generate_barn_env",
    "barn_env_from_grid",
    "astar",
    "save_environment",
    "load_environment",
]


# ----------------------------------------------------------------------------------------------
# Grid search
# ----------------------------------------------------------------------------------------------

_MOVES = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0)] + [
    (dr, dc, math.sqrt(2.0)) for dr in (-1, 1) for dc in (-1, 1)
]


def astar(free: np.ndarray, start: tuple[int, int], goals: set[tuple[int, int]] | tuple[int, int]) -> list[tuple[int, int]] | None:
    """8-connected A* (octile costs, no corner cutting) on a boolean grid; ``None`` if unreachable.

    ``goals`` may be a single cell or a set of cells; the heuristic is the octile distance to
    the nearest goal column/row box, which stays admissible for a set.
    """
    if isinstance(goals, tuple):
        goals = {goals}
    goals = {g for g in goals if free[g]}
    if not free[start] or not goals:
        return None
    h, w = free.shape
    g_rows = np.array([g[0] for g in goals])
    g_cols = np.array([g[1] for g in goals])
    r_lo, r_hi, c_lo, c_hi = g_rows.min(), g_rows.max(), g_cols.min(), g_cols.max()

    def heuristic(r: int, c: int) -> float:
        dr = max(r_lo - r, 0, r - r_hi)
        dc = max(c_lo - c, 0, c - c_hi)
        return max(dr, dc) + (math.sqrt(2.0) - 1.0) * min(dr, dc)

    best = {start: 0.0}
    parent: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(heuristic(*start), 0.0, start)]
    while heap:
        _, cost, cell = heapq.heappop(heap)
        if cell in goals:
            path = [cell]
            while cell in parent:
                cell = parent[cell]
                path.append(cell)
            return path[::-1]
        if cost > best.get(cell, math.inf):
            continue
        r, c = cell
        for dr, dc, step in _MOVES:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < h and 0 <= nc < w) or not free[nr, nc]:
                continue
            if dr and dc and not (free[r + dr, c] and free[r, c + dc]):
                continue
            new = cost + step
            if new < best.get((nr, nc), math.inf):
                best[(nr, nc)] = new
                parent[(nr, nc)] = cell
                heapq.heappush(heap, (new + heuristic(nr, nc), new, (nr, nc)))
    return None


# ----------------------------------------------------------------------------------------------
# BARN-style cellular automata
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BarnSettings:
    """Parameters of the BARN generator (the data set uses fill in {.15,.2,.25,.3} x smooth in {2,3,4})."""

    fill_pct: float = field(default=0.25, metadata={"range": (0.0, 1.0)})
    smooth_iter: int = field(default=3, metadata={"range": (0, 20)})
    rows: int = field(default=30, metadata={"range": (5, None)})
    cols: int = field(default=30, metadata={"range": (5, None)})
    cspace_radius_cells: int = field(default=2, metadata={"range": (0, 10)})  # 5 x 5 free window
    max_tries: int = field(default=2000, metadata={"range": (1, None)})


def barn_setting_for_world(i: int) -> BarnSettings:
    """The setting world ``i`` of the 300-world BARN data set appears to use."""
    return BarnSettings(fill_pct=0.15 + 0.05 * (i // 75), smooth_iter=2 + (i // 25) % 3)


def _smooth(grid: np.ndarray) -> np.ndarray:
    """One synchronous smoothing pass: >= 5 of 8 filled neighbours -> 1, <= 1 -> 0.

    Out-of-map cells above and below count as filled, left and right as free.
    """
    padded = np.pad(grid.astype(np.int16), ((1, 1), (0, 0)), constant_values=1)
    padded = np.pad(padded, ((0, 0), (1, 1)), constant_values=0)
    counts = sum(
        padded[1 + dr : 1 + dr + grid.shape[0], 1 + dc : 1 + dc + grid.shape[1]]
        for dr in (-1, 0, 1)
        for dc in (-1, 0, 1)
        if dr or dc
    )
    out = grid.copy()
    out[counts >= 5] = 1
    out[counts <= 1] = 0
    return out


def _cspace_free(grid: np.ndarray, radius: int) -> np.ndarray:
    """Cells whose (2r+1)^2 window is free; out-of-map columns count as free, rows as walls."""
    if radius == 0:
        return grid == 0
    padded = np.pad(grid.astype(bool), ((radius, radius), (0, 0)), constant_values=True)
    padded = np.pad(padded, ((0, 0), (radius, radius)), constant_values=False)
    size = 2 * radius + 1
    blocked = ndimage.maximum_filter(padded, size=size, mode="constant", cval=0)
    return ~blocked[radius:-radius, radius:-radius]


def _largest_region_touching(free: np.ndarray, col: int) -> np.ndarray:
    """Mask of the largest 4-connected free region with a cell in column ``col``."""
    labels, _ = ndimage.label(free)
    ids = np.unique(labels[:, col])
    ids = ids[ids > 0]
    if ids.size == 0:
        return np.zeros_like(free)
    sizes = ndimage.sum(free, labels, index=ids)
    return labels == ids[int(np.argmax(sizes))]


def _connect_regions(grid: np.ndarray, left: np.ndarray, right: np.ndarray, radius: int) -> np.ndarray:
    """Carve an L-shaped C-space corridor from the left region's rightmost cell along its row,
    then along the column of the right region's leftmost cell; clear the obstacles under it."""
    ra, ca = max(zip(*np.nonzero(left)), key=lambda rc: (rc[1], -rc[0]))
    rb, cb = min(zip(*np.nonzero(right)), key=lambda rc: (rc[1], rc[0]))
    corridor = [(ra, c) for c in range(min(ca, cb), max(ca, cb) + 1)]
    corridor += [(r, cb) for r in range(min(ra, rb), max(ra, rb) + 1)]
    out = grid.copy()
    rows, cols = grid.shape
    for r, c in corridor:
        out[max(1, r - radius) : min(rows - 1, r + radius + 1), max(0, c - radius) : min(cols, c + radius + 1)] = 0
    return out


def generate_barn_grid(rng: np.random.Generator, settings: BarnSettings = BarnSettings()) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """One BARN-style grid (``int64``, 1 = obstacle) and its A* path ``[(row, col), ...]``.

    Like the original generator, a map whose largest left and right C-space regions do not
    meet is repaired by clearing a corridor between them rather than thrown away (rejecting
    would bias the data set towards sparse maps and cannot reproduce BARN's statistics); draws
    with no C-space cell in the first or last column, or no A* path, are redrawn.
    """
    rows, cols = settings.rows, settings.cols
    radius = settings.cspace_radius_cells
    for _ in range(settings.max_tries):
        grid = (rng.random((rows, cols)) < settings.fill_pct).astype(np.int64)
        grid[0] = grid[-1] = 1
        for _ in range(settings.smooth_iter):
            grid = _smooth(grid)
        grid[0] = grid[-1] = 1
        cfree = _cspace_free(grid, radius)
        left = _largest_region_touching(cfree, 0)
        right = _largest_region_touching(cfree, cols - 1)
        if not left.any() or not right.any():
            continue
        if not (left & right).any():
            grid = _connect_regions(grid, left, right, radius)
            cfree = _cspace_free(grid, radius)
            left = _largest_region_touching(cfree, 0)
        starts = np.flatnonzero(left[:, 0])
        ends = np.flatnonzero(left[:, -1])
        if starts.size == 0 or ends.size == 0:
            continue
        start = (int(rng.choice(starts)), 0)
        goal = (int(rng.choice(ends)), cols - 1)
        path = astar(cfree, start, goal)
        if path is None:
            continue
        return grid, path
    raise RuntimeError(f"no acceptable BARN grid in {settings.max_tries} tries with {settings}")


# ----------------------------------------------------------------------------------------------
# Environments
# ----------------------------------------------------------------------------------------------


@dataclass
class Environment:
    """A global map with its navigation tasks and how it was made."""

    name: str
    kind: str
    grid: OccupancyGrid
    tasks: list[MapTask]
    meta: dict = field(default_factory=dict)


def barn_env_from_grid(grid: np.ndarray, name: str) -> Environment:
    """An environment from a BARN grid (e.g. a real ``grid_*.npy``), converted as the authors did."""
    occ, task = barn_grid_to_map(grid)
    return Environment(
        name, "barn", occ, [MapTask(task.start, task.goal, name)], {"field_bounds_m": list(BarnConversion().field_bounds_m(grid.shape))}
    )


def generate_barn_env(rng: np.random.Generator, settings: BarnSettings, name: str = "barn") -> Environment:
    grid, path = generate_barn_grid(rng, settings)
    env = barn_env_from_grid(grid, name)
    env.meta.update(settings=asdict(settings), barn_grid=grid.tolist(), barn_path=[list(p) for p in path])
    return env


@dataclass(frozen=True)
class PolygonSettings:
    """VisDiff-like concave polygon environments."""

    n_vertices: int = field(default=25, metadata={"range": (3, 200)})
    size_m: float = field(default=5.0, metadata={"range": (0.5, None)})
    resolution_m: float = field(default=0.05, metadata={"range": (0.005, 1.0)})
    margin_m: float = field(default=0.5, metadata={"range": (0.0, None)})
    clearance_m: float = field(default=0.25, metadata={"range": (0.0, None)})
    candidate_spacing_m: float = field(default=0.25, metadata={"range": (0.01, None)})
    min_link_distance: int = field(default=2, metadata={"range": (1, None)})
    heading_lookahead_m: float = field(default=0.5, metadata={"range": (0.0, None)})
    max_tries: int = field(default=200, metadata={"range": (1, None)})


def _segments_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Proper intersection of segments ab and cd (broadcast over leading axes)."""

    def orient(p, q, r):
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    return (orient(a, b, c) * orient(a, b, d) < 0) & (orient(c, d, a) * orient(c, d, b) < 0)


def untangle_2opt(points: np.ndarray, max_passes: int = 10_000) -> np.ndarray:
    """Reorder a closed tour of points until no two edges cross (2-opt; each move shortens it)."""
    order = np.arange(len(points))
    for _ in range(max_passes):
        p = points[order]
        a, b = p, np.roll(p, -1, axis=0)
        cross = _segments_cross(a[:, None], b[:, None], a[None, :], b[None, :])
        idx = np.argwhere(np.triu(cross, k=2))
        if idx.size == 0:
            return points[order]
        i, j = idx[0]
        order[i + 1 : j + 1] = order[i + 1 : j + 1][::-1]
    raise RuntimeError("2-opt did not converge")


def _points_in_polygon(px: np.ndarray, py: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule for points (any shape) against a simple polygon ``(V, 2)``."""
    inside = np.zeros(px.shape, dtype=bool)
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    for a, b, c, d in zip(x0, y0, x1, y1):
        straddle = (b > py) != (d > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = a + (py - b) * (c - a) / (d - b)
        inside ^= straddle & (px < xc)
    return inside


def _visibility_links(points: np.ndarray, sdf: np.ndarray, geometry: GridGeometry, clearance: float) -> np.ndarray:
    """Boolean adjacency: the straight segment between two points keeps ``clearance``."""
    n = len(points)
    i, j = np.triu_indices(n, k=1)
    length = np.hypot(*(points[j] - points[i]).T)
    steps = np.maximum(2, np.ceil(length / (0.5 * geometry.resolution_m)).astype(int))
    max_steps = int(steps.max()) if steps.size else 2
    adj = np.zeros((n, n), dtype=bool)
    chunk = max(1, 2_000_000 // max_steps)
    t = np.linspace(0.0, 1.0, max_steps, dtype=np.float32)
    for s in range(0, len(i), chunk):
        ii, jj = i[s : s + chunk], j[s : s + chunk]
        pts = points[ii, None, :] + (points[jj, None, :] - points[ii, None, :]) * t[None, :, None]
        clear = (bilinear(sdf, geometry, pts) > clearance).all(axis=1)
        adj[ii[clear], jj[clear]] = True
    return adj | adj.T


def generate_polygon_env(rng: np.random.Generator, settings: PolygonSettings = PolygonSettings(), name: str = "polygon") -> Environment:
    """A concave polygon map with the two max-link-diameter tasks (both directions)."""
    for _ in range(settings.max_tries):
        pts = rng.random((settings.n_vertices, 2))
        poly = untangle_2opt(pts)
        poly = poly - poly.min(axis=0)
        poly = poly * (settings.size_m / poly.max())
        res = settings.resolution_m
        margin = settings.margin_m
        w = int(math.ceil((poly[:, 0].max() + 2 * margin) / res))
        h = int(math.ceil((poly[:, 1].max() + 2 * margin) / res))
        poly = poly + margin
        geometry = GridGeometry((h, w), res, (0.0, 0.0))
        rr, cc = np.mgrid[0:h, 0:w]
        xy = geometry.pixel_to_world(rr, cc)
        occupied = ~_points_in_polygon(xy[..., 0], xy[..., 1], poly)
        grid = OccupancyGrid(occupied, geometry)
        clear = grid.sdf > settings.clearance_m
        labels, n = ndimage.label(clear)
        if n == 0:
            continue
        sizes = ndimage.sum(clear, labels, index=np.arange(1, n + 1))
        main = labels == (1 + int(np.argmax(sizes)))
        step = max(1, int(round(settings.candidate_spacing_m / res)))
        cand_r, cand_c = np.nonzero(main[::step, ::step])
        cand_r, cand_c = cand_r * step, cand_c * step
        if cand_r.size < 2:
            continue
        cand = geometry.pixel_to_world(cand_r, cand_c).astype(np.float32)
        adj = _visibility_links(cand, grid.sdf, geometry, settings.clearance_m)
        links = shortest_path(csr_matrix(adj.astype(np.float64)), unweighted=True, directed=False)
        links[~np.isfinite(links)] = -1
        best = links.max()
        if best < settings.min_link_distance:
            continue
        # Among the pairs at the link diameter take the one farthest apart.
        pairs = np.argwhere(links == best)
        dist = np.hypot(*(cand[pairs[:, 0]] - cand[pairs[:, 1]]).T)
        a, b = pairs[int(np.argmax(dist))]
        path = astar(main, (int(cand_r[a]), int(cand_c[a])), (int(cand_r[b]), int(cand_c[b])))
        if path is None:  # pragma: no cover - visibility implies grid connectivity
            continue
        path_xy = geometry.pixel_to_world(np.array([p[0] for p in path]), np.array([p[1] for p in path]))
        tasks = []
        for p_xy in (path_xy, path_xy[::-1]):
            heading = _path_heading(p_xy, settings.heading_lookahead_m)
            tasks.append(
                MapTask((float(p_xy[0, 0]), float(p_xy[0, 1]), heading), (float(p_xy[-1, 0]), float(p_xy[-1, 1])), name)
            )
        meta = {
            "settings": asdict(settings),
            "polygon": poly.tolist(),
            "link_diameter": int(best),
            "astar_length_m": float(np.hypot(*np.diff(path_xy, axis=0).T).sum()),
        }
        return Environment(name, "polygon", grid, tasks, meta)
    raise RuntimeError(f"no acceptable polygon environment in {settings.max_tries} tries")


@dataclass(frozen=True)
class IndoorSettings:
    """Procedural indoor floors: rooms from a binary space partition, an optional corridor,
    doors between adjacent rooms (a random spanning tree plus a few loops), furniture."""

    min_size_m: float = field(default=12.0, metadata={"range": (3.0, 500.0)})
    max_size_m: float = field(default=22.0, metadata={"range": (3.0, 500.0)})
    resolution_m: float = field(default=0.05, metadata={"range": (0.005, 1.0)})
    wall_m: float = field(default=0.15, metadata={"range": (0.01, 2.0)})
    min_room_m: float = field(default=2.6, metadata={"range": (0.5, 100.0)})
    max_room_m: float = field(default=7.0, metadata={"range": (0.5, 200.0)})
    corridor_probability: float = field(default=0.6, metadata={"range": (0.0, 1.0)})
    corridor_m: tuple[float, float] = (1.3, 2.0)
    door_m: tuple[float, float] = (0.9, 1.3)
    loop_probability: float = field(default=0.25, metadata={"range": (0.0, 1.0)})  # extra doors beyond the tree
    furniture_per_m2: float = field(default=0.04, metadata={"range": (0.0, 10.0)})
    furniture_m: tuple[float, float] = (0.3, 1.2)
    door_keepout_m: float = field(default=0.9, metadata={"range": (0.0, 10.0)})
    robot_radius_m: float = field(default=0.25, metadata={"range": (0.0, 10.0)})
    tasks: int = field(default=8, metadata={"range": (0, 1000)})
    task_distance_m: tuple[float, float] = (4.0, 10.0)  # geodesic length of a task
    task_max_detour: float = field(default=1.6, metadata={"range": (1.0, 100.0)})  # geodesic / straight line
    task_min_separation_m: float = field(default=0.0, metadata={"range": (0.0, 1000.0)})  # straight-line start-goal distance
    task_clearance_m: float = field(default=0.4, metadata={"range": (0.0, 10.0)})


def _bsp_rooms(rng: np.random.Generator, rect: tuple[float, float, float, float], s: IndoorSettings, corridor: bool) -> list[tuple]:
    """Leaves of a binary space partition of ``rect = (x0, y0, x1, y1)`` (the first cut may be a corridor)."""
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    axis = 0 if w >= h else 1  # cut across the longer side
    length = w if axis == 0 else h
    if corridor:
        cw = float(rng.uniform(*s.corridor_m))
        if length >= 2 * s.min_room_m + cw:
            a = float(rng.uniform(s.min_room_m, length - s.min_room_m - cw))
            if axis == 0:
                parts = [(x0, y0, x0 + a, y1), (x0 + a + cw, y0, x1, y1)]
                hall = (x0 + a, y0, x0 + a + cw, y1)
            else:
                parts = [(x0, y0, x1, y0 + a), (x0, y0 + a + cw, x1, y1)]
                hall = (x0, y0 + a, x1, y0 + a + cw)
            return [hall] + [leaf for part in parts for leaf in _bsp_rooms(rng, part, s, False)]
    if length < 2 * s.min_room_m or (max(w, h) <= s.max_room_m and rng.random() < 0.35):
        return [rect]
    a = float(rng.uniform(s.min_room_m, length - s.min_room_m))
    if axis == 0:
        parts = [(x0, y0, x0 + a, y1), (x0 + a, y0, x1, y1)]
    else:
        parts = [(x0, y0, x1, y0 + a), (x0, y0 + a, x1, y1)]
    return [leaf for part in parts for leaf in _bsp_rooms(rng, part, s, False)]


def _shared_walls(rooms: list[tuple], min_len: float) -> list[tuple[int, int, int, float, float, float]]:
    """Pairs of rooms sharing a wall of at least ``min_len``: ``(i, j, axis, at, lo, hi)``
    (axis 0: a vertical wall at x = at spanning y in [lo, hi]; axis 1: horizontal)."""
    out = []
    eps = 1e-6
    for i, a in enumerate(rooms):
        for j in range(i + 1, len(rooms)):
            b = rooms[j]
            for axis in (0, 1):
                o = 1 - axis
                if abs(a[axis + 2] - b[axis]) < eps or abs(b[axis + 2] - a[axis]) < eps:
                    at = a[axis + 2] if abs(a[axis + 2] - b[axis]) < eps else a[axis]
                    lo, hi = max(a[o], b[o]), min(a[o + 2], b[o + 2])
                    if hi - lo >= min_len:
                        out.append((i, j, axis, at, lo, hi))
    return out


def _box(occ: np.ndarray, geometry: GridGeometry, x0: float, y0: float, x1: float, y1: float, value: bool) -> None:
    r0, c0, _ = geometry.world_to_index(np.array([[x0, y1]]))
    r1, c1, _ = geometry.world_to_index(np.array([[x1, y0]]))
    h, w = occ.shape
    occ[max(0, int(r0[0])) : min(h, int(r1[0]) + 1), max(0, int(c0[0])) : min(w, int(c1[0]) + 1)] = value


def indoor_tasks(grid: OccupancyGrid, rng: np.random.Generator, n: int, distance_m: tuple[float, float], max_detour: float,
                 clearance_m: float, robot_radius_m: float, max_tries: int = 400, min_separation_m: float = 0.0,
                 goal_heading: bool = False) -> list[MapTask]:
    """Start/goal pairs whose route (geodesic, robot-inflated) is ``distance_m`` long and at most
    ``max_detour`` times the straight line, at least ``min_separation_m`` apart, both at least
    ``clearance_m`` from the nearest obstacle's edge (:attr:`OccupancyGrid.clearance_m`); the start
    heading follows the route, and so does the goal heading (its last 0.5 m) when ``goal_heading``."""
    from .planning import GlobalPlanner, PlannerConfig, PlanningError

    clear = np.argwhere(grid.clearance_m >= clearance_m)
    if len(clear) < 2 or n == 0:
        return []
    planner = GlobalPlanner(grid, PlannerConfig(inflation_m=robot_radius_m))
    tasks: list[MapTask] = []
    for _ in range(max_tries):
        if len(tasks) >= n:
            break
        a, b = clear[rng.integers(len(clear), size=2)]
        pa, pb = grid.geometry.pixel_to_world(np.array([a[0], b[0]]), np.array([a[1], b[1]]))
        straight = float(np.hypot(*(pb - pa)))
        if not max(distance_m[0] / max_detour, min_separation_m) <= straight <= distance_m[1]:
            continue
        try:
            route = planner.plan(tuple(pa), tuple(pb))
        except PlanningError:
            continue
        if not distance_m[0] <= route.length_m <= distance_m[1] or route.length_m > max_detour * straight:
            continue
        heading = _path_heading(route.waypoints, 0.5)
        goal_yaw = math.remainder(_path_heading(route.waypoints[::-1], 0.5) + math.pi, 2 * math.pi) if goal_heading else None
        tasks.append(MapTask((float(pa[0]), float(pa[1]), heading), (float(pb[0]), float(pb[1])), "", goal_yaw))
    return tasks


def generate_indoor_env(rng: np.random.Generator, settings: IndoorSettings = IndoorSettings(), name: str = "indoor") -> Environment:
    """An indoor floor (rooms, corridors, doors, furniture) and tasks through it."""
    s = settings
    res = s.resolution_m
    for _ in range(50):
        w_m, h_m = (float(v) for v in rng.uniform(s.min_size_m, s.max_size_m, size=2))
        pad = s.wall_m
        geometry = GridGeometry((int(math.ceil((h_m + 2 * pad) / res)), int(math.ceil((w_m + 2 * pad) / res))), res, (-pad, -pad))
        rooms = _bsp_rooms(rng, (0.0, 0.0, w_m, h_m), s, bool(rng.random() < s.corridor_probability))
        occ = np.zeros(geometry.shape, dtype=bool)
        half = s.wall_m / 2.0
        for x0, y0, x1, y1 in rooms:  # every room's outline (shared walls are drawn twice)
            for bx in ((x0 - half, y0 - half, x1 + half, y0 + half), (x0 - half, y1 - half, x1 + half, y1 + half),
                       (x0 - half, y0 - half, x0 + half, y1 + half), (x1 - half, y0 - half, x1 + half, y1 + half)):
                _box(occ, geometry, *bx, True)
        # Doors: a random spanning tree of the room adjacency, plus loops.
        door_w = s.door_m[1] + 2 * s.wall_m
        walls = _shared_walls(rooms, door_w)
        parent = list(range(len(rooms)))

        def find(i: int, parent: list[int] = parent) -> int:  # this attempt's forest (B023)
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        doors = []
        for k in rng.permutation(len(walls)):
            i, j, axis, at, lo, hi = walls[k]
            joined = find(i) != find(j)
            if joined or rng.random() < s.loop_probability:
                parent[find(i)] = find(j)
                dw = float(rng.uniform(*s.door_m))
                c = float(rng.uniform(lo + s.wall_m + dw / 2, hi - s.wall_m - dw / 2))
                doors.append((axis, at, c))
                if axis == 0:
                    _box(occ, geometry, at - s.wall_m, c - dw / 2, at + s.wall_m, c + dw / 2, False)
                else:
                    _box(occ, geometry, c - dw / 2, at - s.wall_m, c + dw / 2, at + s.wall_m, False)
        if len({find(i) for i in range(len(rooms))}) != 1:
            continue
        door_xy = np.array([(at, c) if axis == 0 else (c, at) for axis, at, c in doors]).reshape(-1, 2)
        # Furniture: boxes inside rooms, away from the doors.
        for x0, y0, x1, y1 in rooms:
            area = (x1 - x0) * (y1 - y0)
            for _f in range(rng.poisson(s.furniture_per_m2 * area)):
                fw, fh = rng.uniform(*s.furniture_m, size=2)
                if x1 - x0 - fw < 2 * half or y1 - y0 - fh < 2 * half:
                    continue
                fx = float(rng.uniform(x0 + half, x1 - half - fw))
                fy = float(rng.uniform(y0 + half, y1 - half - fh))
                centre = np.array([fx + fw / 2, fy + fh / 2])
                if len(door_xy) and np.hypot(*(door_xy - centre).T).min() < s.door_keepout_m + max(fw, fh) / 2:
                    continue
                trial = occ.copy()
                _box(trial, geometry, fx, fy, fx + fw, fy + fh, True)
                if _connected(trial, res, s.robot_radius_m, door_xy, geometry):
                    occ = trial
        grid = OccupancyGrid(occ, geometry)
        tasks = indoor_tasks(grid, rng, s.tasks, s.task_distance_m, s.task_max_detour, s.task_clearance_m, s.robot_radius_m,
                             max_tries=max(400, 40 * s.tasks), min_separation_m=s.task_min_separation_m)
        for i, t in enumerate(tasks):
            tasks[i] = MapTask(t.start, t.goal, name)
        meta = {"settings": asdict(s), "rooms": [list(r) for r in rooms], "doors": door_xy.tolist(), "size_m": [w_m, h_m]}
        return Environment(name, "indoor", grid, tasks, meta)
    raise RuntimeError("no connected indoor layout in 50 tries")


def _connected(occ: np.ndarray, res: float, radius_m: float, points: np.ndarray, geometry: GridGeometry) -> bool:
    """Whether the free space, shrunk by the robot radius, is one region (the doors all in it)."""
    free = ndimage.distance_transform_edt(~occ) * res > radius_m
    labels, n = ndimage.label(free)
    if n == 0:
        return False
    sizes = np.bincount(labels.ravel())[1:]
    main = 1 + int(np.argmax(sizes))
    if len(points) == 0:
        return True
    r, c, inside = geometry.world_to_index(points)
    return bool(np.all(labels[r[inside], c[inside]] == main))


def _path_heading(path_xy: np.ndarray, lookahead_m: float) -> float:
    """Heading from the first path point to the first point at least ``lookahead_m`` away."""
    d = np.hypot(*(path_xy - path_xy[0]).T)
    far = np.flatnonzero(d >= lookahead_m)
    target = path_xy[far[0]] if far.size else path_xy[-1]
    return float(math.atan2(target[1] - path_xy[0, 1], target[0] - path_xy[0, 0]))


# ----------------------------------------------------------------------------------------------
# Office floors
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OfficeSettings:
    """Office floors: parallel corridors ("spines", one per ~8 m of floor depth) joined by connector
    branches, dead-end stub branches, rooms on both sides of every corridor (some opening only into
    a neighbouring room), doors a car with ``turning_radius_m`` can drive through both ways, and
    furniture clear of the doors' aprons. Corridor, door and room sizes are clear (face to face)."""

    min_size_m: float = field(default=15.0, metadata={"range": (8.0, 500.0)})
    max_size_m: float = field(default=30.0, metadata={"range": (8.0, 500.0)})
    resolution_m: float = field(default=0.05, metadata={"range": (0.01, 0.2)})
    wall_m: float = field(default=0.15, metadata={"range": (0.02, 1.0)})
    corridor_m: tuple[float, float] = (1.0, 2.0)
    door_m: tuple[float, float] = (0.8, 1.0)
    room_m: tuple[float, float] = (2.0, 4.0)
    branches_per_m: float = field(default=0.09, metadata={"range": (0.0, 1.0)})  # per metre of band, Poisson mean
    # An inner branch is a dead-end stub rather than a connector with this probability.
    stub_probability: float = field(default=0.4, metadata={"range": (0.0, 1.0)})
    min_dead_ends: int = field(default=1, metadata={"range": (0, 100)})
    dead_end_blind_m: float = field(default=1.0, metadata={"range": (0.0, 10.0)})  # a stub's last stretch has no door
    # A room beside a corridor opens into a neighbouring room instead with this probability.
    inner_room_probability: float = field(default=0.15, metadata={"range": (0.0, 1.0)})
    loop_door_probability: float = field(default=0.15, metadata={"range": (0.0, 1.0)})  # extra room-to-room doors
    door_margin_m: float = field(default=0.15, metadata={"range": (0.0, 2.0)})  # door edge to the wall's corner
    # Crossing a door ends with the car's rear axle this far past the wall.
    door_through_m: float = field(default=0.6, metadata={"range": (0.0, 5.0)})
    door_apron_m: float = field(default=1.1, metadata={"range": (0.0, 5.0)})  # in front of a door: no furniture
    furniture_per_m2: float = field(default=0.1, metadata={"range": (0.0, 10.0)})
    furniture_m: tuple[float, float] = (0.4, 1.2)
    robot_radius_m: float = field(default=0.25, metadata={"range": (0.0, 5.0)})
    turning_radius_m: float = field(default=0.56, metadata={"range": (0.05, 10.0)})  # rear axle
    footprint_m: tuple[float, float, float] = (0.50, 0.30, 0.10)  # length, width, rear overhang behind the rear axle
    car_margin_m: float = field(default=0.03, metadata={"range": (0.0, 1.0)})
    tasks: int = field(default=16, metadata={"range": (0, 1000)})
    task_distance_m: tuple[float, float] = (8.0, 40.0)  # geodesic length of a task
    task_max_detour: float = field(default=3.0, metadata={"range": (1.0, 100.0)})  # geodesic / straight line
    task_min_separation_m: float = field(default=0.0, metadata={"range": (0.0, 1000.0)})
    task_clearance_m: float = field(default=0.4, metadata={"range": (0.0, 10.0)})
    # Tasks into or out of a dead end, when the candidates hold enough.
    dead_end_task_fraction: float = field(default=0.25, metadata={"range": (0.0, 1.0)})
    max_tries: int = field(default=30, metadata={"range": (1, 10_000)})

    def __post_init__(self) -> None:
        for name in ("corridor_m", "door_m", "room_m", "furniture_m", "task_distance_m"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ValueError(f"OfficeSettings.{name}: expected 0 < min <= max, got ({lo}, {hi})")
        if self.min_size_m > self.max_size_m:
            raise ValueError(f"OfficeSettings.min_size_m ({self.min_size_m}) exceeds max_size_m ({self.max_size_m})")
        if self.door_m[1] + 2 * self.door_margin_m > self.room_m[0]:
            raise ValueError(f"OfficeSettings.door_m: a {self.door_m[1]} m door with {self.door_margin_m} m margins "
                             f"does not fit a {self.room_m[0]} m room")


@dataclass
class _Corridor:
    """A corridor on the canonical cell grid (``i`` along the floor's long side, ``j`` across).

    ``pitch`` and ``interior`` are ``(i0, i1, j0, j1)`` half-open cell ranges; the interior of a
    branch runs through the walls of the corridors it joins. ``tip``: for a stub, +1 when it is
    closed at its high end, -1 at its low end."""

    kind: str  # "spine", "connector" or "stub"
    axis: int  # 0: runs along i, 1: along j
    pitch: tuple[int, int, int, int]
    interior: tuple[int, int, int, int]
    width: int
    tip: int = 0
    joins: tuple[int, ...] = ()  # spine indices it opens into


@dataclass
class _Door:
    """A door through the wall cells ``[p, p + wall)`` along ``normal`` (0: i, 1: j), cells
    ``[s, s + d)`` along the wall, between region ``a`` (low side) and ``b`` (high side)."""

    normal: int
    p: int
    s: int
    d: int
    a: int
    b: int


def _split_cells(rng: np.random.Generator, total: int, lo: int, hi: int, n: int | None = None,
                 fewest: bool = False) -> list[int] | None:
    """``total`` cells as random consecutive pieces in ``[lo, hi]`` (``n`` of them, the fewest
    possible, or a random feasible count); None when impossible."""
    counts = [k for k in range(max(1, -(-total // hi)), total // lo + 1) if k * lo <= total <= k * hi]
    if n is not None:
        counts = [k for k in counts if k == n]
    if not counts:
        return None
    k = counts[0] if fewest else int(rng.choice(counts))
    pieces, rest = [], total
    for left in range(k, 0, -1):
        a, b = max(lo, rest - hi * (left - 1)), min(hi, rest - lo * (left - 1))
        piece = int(rng.integers(a, b + 1))
        pieces.append(piece)
        rest -= piece
    return pieces


def _splittable(total: int, lo: int, hi: int) -> bool:
    return any(k * lo <= total <= k * hi for k in range(1, total // lo + 1))


def _office_layout(rng: np.random.Generator, s: OfficeSettings
                   ) -> tuple[int, int, list[_Corridor], list[tuple[int, int, int, int]]] | None:
    """Floor pitch ``(long_cells, short_cells)``, corridors and room pitches ``(i0, i1, j0, j1)``
    on the canonical grid (walls on each pitch's low sides, the outer wall on the high sides)."""
    res = s.resolution_m
    W = int(round(s.wall_m / res))
    cells = lambda m: int(round(m / res))  # noqa: E731
    room_lo, room_hi = cells(s.room_m[0]) + W, cells(s.room_m[1]) + W
    sides = sorted(float(v) for v in rng.uniform(s.min_size_m, s.max_size_m, size=2))
    long_c, short_c = cells(sides[1]), cells(sides[0])
    # Bands of at most two rows of rooms between the spines: about 7.5 m or less on average.
    n_spines = int(np.clip(math.ceil((sides[0] - 7.5) / (7.5 + np.mean(s.corridor_m))), 1, 4))
    widths = [cells(rng.uniform(*s.corridor_m)) for _ in range(n_spines)]
    bands = _split_cells(rng, short_c - sum(w + W for w in widths), room_lo, 2 * room_hi, n_spines + 1)
    if bands is None or not all(_splittable(b, room_lo, room_hi) for b in bands):
        return None
    corridors: list[_Corridor] = []
    band_ranges = []
    j = 0
    for k in range(n_spines + 1):
        band_ranges.append((j, j + bands[k]))
        j += bands[k]
        if k < n_spines:
            pitch, interior = (0, long_c, j, j + widths[k] + W), (W, long_c, j + W, j + W + widths[k])
            corridors.append(_Corridor("spine", 0, pitch, interior, widths[k]))
            j += widths[k] + W
    rooms: list[tuple[int, int, int, int]] = []
    blind = cells(s.dead_end_blind_m)
    for k, (b0, b1) in enumerate(band_ranges):
        below, above = (k - 1 if k > 0 else None), (k if k < n_spines else None)
        inner = below is not None and above is not None
        stub_from_below = below is not None and (not inner or rng.random() < 0.5)
        height = b1 - b0
        near = None  # depth of the slab that short stubs cross, from their spine
        for _ in range(20):
            d = int(rng.integers(room_lo, height - room_lo + 1)) if height >= 2 * room_lo else 0
            if d > blind + room_lo and _splittable(d, room_lo, room_hi) and _splittable(height - d, room_lo, room_hi):
                near = d
                break
        for _ in range(20):
            branches = []  # (i0, width, kind, full)
            for _b in range(rng.poisson(s.branches_per_m * long_c * res)):
                w = cells(rng.uniform(*s.corridor_m))
                i0 = int(rng.integers(room_lo, max(room_lo + 1, long_c - room_lo - w - W)))
                if any(i0 < j0 + wj + W + room_lo and j0 < i0 + w + W + room_lo for j0, wj, _, _ in branches):
                    continue
                if inner and rng.random() >= s.stub_probability or near is None and inner:
                    branches.append((i0, w, "connector", True))
                else:
                    full = not inner and (near is None or rng.random() < 0.5)
                    branches.append((i0, w, "stub", full))
            if inner and not any(kind == "connector" for _, _, kind, _ in branches):
                continue  # every inner band joins its two spines
            slabs = [(b0, b1, branches)]
            if any(not full for _, _, _, full in branches):
                t = b0 + near if stub_from_below else b1 - near
                crossing = [br for br in branches if br[3]]
                low, high = (branches, crossing) if stub_from_below else (crossing, branches)
                slabs = [(b0, t, low), (t, b1, high)]
            blocks = []
            for y0, y1, crossing in slabs:
                edge = 0
                for i0, w, _, _ in sorted(crossing) + [(long_c, 0, "", True)]:
                    blocks.append((edge, i0, y0, y1))
                    edge = i0 + w + W
            if all(_splittable(i1 - i0, room_lo, room_hi) and _splittable(y1 - y0, room_lo, room_hi)
                   for i0, i1, y0, y1 in blocks):
                break
        else:
            return None
        for i0, w, kind, full in branches:
            if kind == "connector":
                lo, hi, joins, tip = b0, b1 + W, (below, above), 0
            elif stub_from_below:
                lo, hi, joins, tip = b0, (b1 if full else b0 + near), (below,), 1
            else:
                lo, hi, joins, tip = ((W if b0 == 0 else b0 + W) if full else b1 - near + W), b1 + W, (above,), -1
            corridors.append(_Corridor(kind, 1, (i0, i0 + w + W, lo, hi), (i0 + W, i0 + W + w, lo, hi), w, tip, joins))
        for i0, i1, y0, y1 in blocks:
            rows = _split_cells(rng, y1 - y0, room_lo, room_hi, fewest=True)  # deep rooms: few behind others
            y = y0
            for h in rows:
                x = i0
                for w in _split_cells(rng, i1 - i0, room_lo, room_hi):
                    rooms.append((x, x + w, y, y + h))
                    x += w
                y += h
    if sum(c.kind == "stub" for c in corridors) < s.min_dead_ends:
        return None
    return long_c, short_c, corridors, rooms


def _room_interior(room: tuple[int, int, int, int], W: int) -> tuple[int, int, int, int]:
    return (room[0] + W, room[1], room[2] + W, room[3])


def _adjacent_walls(a: tuple[int, int, int, int], b: tuple[int, int, int, int], a_in: tuple[int, int, int, int],
                    b_in: tuple[int, int, int, int], normals: tuple[int, ...] = (0, 1)
                    ) -> list[tuple[int, int, int, int, bool]]:
    """Walls between two pitch rectangles: ``(normal, p, o0, o1, a_low)``, the wall cells
    ``[p, p + W)`` along ``normal`` and the interiors' overlap ``[o0, o1)`` along it."""
    out = []
    for n in normals:
        o = 1 - n
        o0, o1 = max(a_in[2 * o], b_in[2 * o]), min(a_in[2 * o + 1], b_in[2 * o + 1])
        if o1 <= o0:
            continue
        if a[2 * n + 1] == b[2 * n]:
            out.append((n, b[2 * n], o0, o1, True))
        elif b[2 * n + 1] == a[2 * n]:
            out.append((n, a[2 * n], o0, o1, False))
    return out


def _car_perimeter(s: OfficeSettings, spacing_m: float = 0.05) -> np.ndarray:
    """Points ``(P, 2)`` on the footprint's outline [m, body frame, origin at the rear axle]."""
    length, width, rear = s.footprint_m
    xs = np.linspace(-rear, length - rear, max(2, int(math.ceil(length / spacing_m)) + 1))
    ys = np.linspace(-width / 2, width / 2, max(2, int(math.ceil(width / spacing_m)) + 1))
    pts = [np.stack([xs, np.full_like(xs, y)], -1) for y in (ys[0], ys[-1])]
    pts += [np.stack([np.full_like(ys, x), ys], -1) for x in (xs[0], xs[-1])]
    return np.concatenate(pts)


def _door_turns(s: OfficeSettings) -> np.ndarray:
    """Poses ``(C, T, 3)`` of 90-degree turns into a door, in the door frame (t along the wall,
    n through it, the wall's centre line at n = 0): along the wall at ``n = -(e + R)``, an arc of
    radius R ending at lateral offset u heading +n, then straight until the rear axle is
    ``door_through_m`` past the wall; over R in (1, 1.25, 1.6) x ``turning_radius_m``, both
    approach directions, a few arc ends e and offsets u."""
    R0 = s.turning_radius_m
    approach = np.linspace(-0.3, 0.0, 7)
    alpha = np.linspace(0.0, math.pi / 2, 28)
    out = []
    for R in (R0, 1.25 * R0, 1.6 * R0):
        for sigma in (1.0, -1.0):
            for e in (-0.05, 0.05, 0.15, 0.25, 0.35, 0.5):
                for u in (-0.1, 0.0, 0.1):
                    a_t = u - sigma * R + sigma * approach
                    a_h = np.full_like(a_t, 0.0 if sigma > 0 else math.pi)
                    app = np.stack([a_t, np.full_like(a_t, -e - R), a_h], -1)
                    arc_t = u - sigma * R + sigma * R * np.sin(alpha)
                    arc_n = -e - R * np.cos(alpha)
                    arc_h = np.arctan2(np.sin(alpha), sigma * np.cos(alpha))
                    arc = np.stack([arc_t, arc_n, arc_h], -1)
                    ex_n = np.linspace(-e, s.wall_m / 2 + s.door_through_m, 30)
                    ex = np.stack([np.full_like(ex_n, u), ex_n, np.full_like(ex_n, math.pi / 2)], -1)
                    out.append(np.concatenate([app, arc, ex]))
    return np.array(out)


@functools.lru_cache(maxsize=8)
def _door_sweeps(s: OfficeSettings) -> dict[tuple[int, float, bool], np.ndarray]:
    """The car's outline along every turn of :func:`_door_turns`: ``(C, T * P, 2)`` offsets [m,
    canonical (i, j)] from the door's centre, per ``(normal, side, reverse)``: the wall's normal
    axis, the side the turn is on (-1 low, +1 high) and whether the car drives it backwards
    along the path (out through the door, then the turn), heading still forward."""
    turns, outline = _door_turns(s), _car_perimeter(s)
    out = {}
    for side in (-1.0, 1.0):
        for reverse in (False, True):
            t, n = turns[..., 0], -side * turns[..., 1]
            h = np.arctan2(-side * np.sin(turns[..., 2]), np.cos(turns[..., 2])) + (math.pi if reverse else 0.0)
            dt, dn = np.cos(h), np.sin(h)  # heading in the door frame (t, n)
            pt = t[..., None] + dt[..., None] * outline[:, 0] - dn[..., None] * outline[:, 1]
            pn = n[..., None] + dn[..., None] * outline[:, 0] + dt[..., None] * outline[:, 1]
            pt, pn = pt.reshape(len(turns), -1), pn.reshape(len(turns), -1)
            out[(0, side, reverse)] = np.stack([pn, pt], -1)
            out[(1, side, reverse)] = np.stack([pt, pn], -1)
    return out


def door_crossable(grid: OccupancyGrid, centre_xy_m: tuple[float, float], width_m: float, wall_along: str,
                   settings: OfficeSettings = OfficeSettings()) -> bool:
    """Whether the car of ``settings`` (footprint, ``turning_radius_m``, ``car_margin_m``) drives
    through a door of ``grid`` both ways, turning 90 degrees on one side of the wall or the other.

    ``centre_xy_m``: the door's centre on the wall's centre line [m, map frame]; ``wall_along``:
    "x" or "y", the wall's direction; the wall is ``settings.wall_m`` thick (an office
    environment's ``meta["doors"]`` give all three)."""
    res = grid.resolution_m
    s = replace(settings, resolution_m=res) if settings.resolution_m != res else settings
    W = int(round(s.wall_m / res))
    occ = np.ascontiguousarray(grid.occupied[::-1].T)  # [x cell, y cell], like the canonical grid
    ci = (centre_xy_m[0] - grid.geometry.origin_xy_m[0]) / res
    cj = (centre_xy_m[1] - grid.geometry.origin_xy_m[1]) / res
    d = int(round(width_m / res))
    if wall_along == "x":
        door = _Door(1, int(round(cj - W / 2)), int(round(ci - d / 2)), d, -1, -1)
    elif wall_along == "y":
        door = _Door(0, int(round(ci - W / 2)), int(round(cj - d / 2)), d, -1, -1)
    else:
        raise ValueError(f"wall_along must be 'x' or 'y', got {wall_along!r}")
    return _door_crossable(occ, door, s, _door_sweeps(s))


def _door_crossable(occ: np.ndarray, door: _Door, s: OfficeSettings,
                    sweeps: dict[tuple[int, float, bool], np.ndarray]) -> bool:
    """Whether the car crosses ``door`` both ways (low side to high and back), each way along a
    turn of :func:`_door_sweeps` on either side with its outline ``car_margin_m`` clear of the
    walls of ``occ[i, j]`` (canonical grid, True = wall)."""
    res = s.resolution_m
    W = int(round(s.wall_m / res))
    half = int(math.ceil(2.8 / res))
    n_c, t_c = door.p + W / 2.0, door.s + door.d / 2.0  # the door's centre [cells] along the normal and the wall
    centre = np.array([n_c, t_c] if door.normal == 0 else [t_c, n_c])
    i0, j0 = (max(0, int(v) - half) for v in centre)
    window = occ[i0 : int(centre[0]) + half, j0 : int(centre[1]) + half]
    clear = signed_distance(window, res) > s.car_margin_m + res  # a cell's distance is from its centre
    ok = {True: False, False: False}
    for (normal, side, reverse), offsets in sweeps.items():
        crossing_up = (side < 0) != reverse
        if normal != door.normal or ok[crossing_up]:
            continue
        idx = np.floor(centre + offsets / res).astype(np.int64) - (i0, j0)
        inside = ((idx >= 0) & (idx < clear.shape)).all(axis=-1)
        hit = inside & clear[np.clip(idx[..., 0], 0, clear.shape[0] - 1), np.clip(idx[..., 1], 0, clear.shape[1] - 1)]
        ok[crossing_up] = bool(hit.all(axis=1).any())
    return ok[True] and ok[False]


def _carve(cells: np.ndarray, box: tuple[int, int, int, int], value: bool | int = False) -> None:
    """Set the half-open cell box ``(i0, i1, j0, j1)`` of ``cells[i, j]`` to ``value``."""
    cells[box[0] : box[1], box[2] : box[3]] = value


def _door_box(door: _Door, W: int) -> tuple[int, int, int, int]:
    if door.normal == 0:
        return (door.p, door.p + W, door.s, door.s + door.d)
    return (door.s, door.s + door.d, door.p, door.p + W)


def _apron(door: _Door, room_low_side: bool, W: int, depth: int, side: int) -> tuple[int, int, int, int]:
    """The cells in front of a door on one side that furniture keeps out of."""
    n0, n1 = (door.p - depth, door.p) if room_low_side else (door.p + W, door.p + W + depth)
    t0, t1 = door.s - side, door.s + door.d + side
    return (n0, n1, t0, t1) if door.normal == 0 else (t0, t1, n0, n1)


def _room_connected(occ: np.ndarray, interior: tuple[int, int, int, int], doors: list[_Door],
                    s: OfficeSettings) -> bool:
    """Whether a room's free space, shrunk by the robot radius, is one region holding its doors."""
    res = s.resolution_m
    W = int(round(s.wall_m / res))
    m = W + 2
    i0, j0 = max(0, interior[0] - m), max(0, interior[2] - m)
    window = occ[i0 : interior[1] + m, j0 : interior[3] + m]
    labels, _ = ndimage.label(ndimage.distance_transform_edt(~window) * res > s.robot_radius_m)
    inside = labels[interior[0] - i0 : interior[1] - i0, interior[2] - j0 : interior[3] - j0]
    at_doors = set()
    for door in doors:
        b = _door_box(door, W)
        at_doors.add(int(labels[(b[0] + b[1]) // 2 - i0, (b[2] + b[3]) // 2 - j0]))
    present = set(np.unique(inside[inside > 0]).tolist())
    return len(at_doors) == 1 and 0 not in at_doors and present <= at_doors


def generate_office_env(rng: np.random.Generator, settings: OfficeSettings = OfficeSettings(),
                        name: str = "office") -> Environment:
    """An office floor and routed tasks through it.

    ``meta`` holds, in world metres: ``corridors`` (``kind`` spine/connector/stub, ``rect_m``
    ``[x0, y0, x1, y1]`` of the clear interior, ``width_m``, ``along`` "x" or "y", ``centre_m``
    the centre line's two ends), ``doors`` (``xy_m`` centre on the wall's centre line,
    ``width_m``, ``wall`` "x" or "y" for the wall's direction, ``regions`` the two sides),
    ``rooms`` (``[x0, y0, x1, y1]`` clear), ``dead_ends`` (``corridor`` index, ``tip_m`` the
    centre of the closed end's face, ``inward`` unit vector towards it, ``blind_m``, ``width_m``),
    ``inner_rooms`` (rooms with no corridor door), ``task_regions`` (where each task starts and
    ends, and whether it goes into or out of a dead end) and ``size_m``.
    """
    s = settings
    res = s.resolution_m
    W = int(round(s.wall_m / res))
    cells = lambda m: int(round(m / res))  # noqa: E731
    sweeps = _door_sweeps(s)
    margin, blind = cells(s.door_margin_m), cells(s.dead_end_blind_m)
    for _ in range(s.max_tries):
        layout = _office_layout(rng, s)
        if layout is None:
            continue
        long_c, short_c, corridors, rooms = layout
        n_rooms = len(rooms)
        occ = np.ones((long_c + W, short_c + W), dtype=bool)  # canonical: occ[i, j], i along the long side
        for room in rooms:
            _carve(occ, _room_interior(room, W))
        for c in corridors:
            _carve(occ, c.interior)
        # Candidate walls for doors: rooms beside corridors (not a stub's closed end or blind
        # stretch), rooms beside rooms.
        corridor_walls: dict[int, list[tuple]] = {r: [] for r in range(n_rooms)}
        for k, c in enumerate(corridors):
            for r, room in enumerate(rooms):
                sides = _adjacent_walls(room, c.pitch, _room_interior(room, W), c.interior, (1 - c.axis,))
                for n, p, o0, o1, room_low in sides:
                    if c.tip > 0:
                        o1 = min(o1, c.interior[3] - blind)
                    elif c.tip < 0:
                        o0 = max(o0, c.interior[2] + blind)
                    corridor_walls[r].append((n, p, o0, o1, (r, n_rooms + k) if room_low else (n_rooms + k, r)))
        room_walls = []
        for a in range(n_rooms):
            for b in range(a + 1, n_rooms):
                sides = _adjacent_walls(rooms[a], rooms[b], _room_interior(rooms[a], W), _room_interior(rooms[b], W))
                for n, p, o0, o1, a_low in sides:
                    room_walls.append((n, p, o0, o1, (a, b) if a_low else (b, a)))
        doors: list[_Door] = []

        def place(wall: tuple, occ: np.ndarray = occ, doors: list[_Door] = doors) -> bool:  # this attempt's (B023)
            n, p, o0, o1, (lo_side, hi_side) = wall
            for _try in range(4):
                d = cells(rng.uniform(*s.door_m))
                if o1 - o0 < d + 2 * margin:
                    return False
                door = _Door(n, p, int(rng.integers(o0 + margin, o1 - margin - d + 1)), d, lo_side, hi_side)
                box = _door_box(door, W)
                _carve(occ, box)
                if _door_crossable(occ, door, s, sweeps):
                    doors.append(door)
                    return True
                _carve(occ, box, True)  # door cells were wall
            return False

        parent = list(range(n_rooms + 1))  # node n_rooms: the corridor network

        def find(i: int, parent: list[int] = parent) -> int:  # this attempt's forest (B023)
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for r in rng.permutation(n_rooms):
            walls = corridor_walls[int(r)]
            if walls and rng.random() >= s.inner_room_probability:
                if place(walls[int(rng.integers(len(walls)))]):
                    parent[find(int(r))] = find(n_rooms)
        unused = []
        for k in rng.permutation(len(room_walls)):
            wall = room_walls[int(k)]
            a, b = wall[4]
            if find(a) != find(b) and place(wall):
                parent[find(a)] = find(b)
            else:
                unused.append(wall)
        for r in rng.permutation(n_rooms):  # groups still cut off: a corridor door on any of their rooms
            if find(int(r)) != find(n_rooms):
                for wall in rng.permutation(len(corridor_walls[int(r)])):
                    if place(corridor_walls[int(r)][int(wall)]):
                        parent[find(int(r))] = find(n_rooms)
                        break
        if any(find(r) != find(n_rooms) for r in range(n_rooms)):
            continue
        for wall in unused:
            a, b = wall[4]
            if not any({door.a, door.b} == {a, b} for door in doors) and rng.random() < s.loop_door_probability:
                place(wall)
        # Furniture: boxes in rooms, mostly against a wall, never in a door's apron nor cutting a room in two.
        apron_depth, apron_side = cells(s.door_apron_m), cells(0.3)
        room_doors = {r: [d for d in doors if r in (d.a, d.b)] for r in range(n_rooms)}
        for r, room in enumerate(rooms):
            ri = _room_interior(room, W)
            aprons = [_apron(d, d.a == r, W, apron_depth, apron_side) for d in room_doors[r]]
            area = (ri[1] - ri[0]) * (ri[3] - ri[2]) * res * res
            for _f in range(rng.poisson(s.furniture_per_m2 * area)):
                fw, fh = (cells(v) for v in rng.uniform(*s.furniture_m, size=2))
                if fw >= ri[1] - ri[0] or fh >= ri[3] - ri[2]:
                    continue
                fi = int(rng.integers(ri[0], ri[1] - fw + 1))
                fj = int(rng.integers(ri[2], ri[3] - fh + 1))
                if rng.random() < 0.7:  # against one of the four walls
                    side = int(rng.integers(4))
                    fi = ri[0] if side == 0 else ri[1] - fw if side == 1 else fi
                    fj = ri[2] if side == 2 else ri[3] - fh if side == 3 else fj
                box = (fi, fi + fw, fj, fj + fh)
                if any(box[0] < a[1] and a[0] < box[1] and box[2] < a[3] and a[2] < box[3] for a in aprons):
                    continue
                _carve(occ, box, True)
                crossable = all(_door_crossable(occ, d, s, sweeps) for d in room_doors[r])
                if not (_room_connected(occ, ri, room_doors[r], s) and crossable):
                    _carve(occ, box, False)
        cspace = ndimage.distance_transform_edt(~occ) * res > s.robot_radius_m
        if ndimage.label(cspace)[1] != 1:
            continue
        return _office_environment(rng, s, name, occ, long_c, short_c, corridors, rooms, doors)
    raise RuntimeError(f"no acceptable office layout in {s.max_tries} tries with {s}")


def _office_environment(rng: np.random.Generator, s: OfficeSettings, name: str, occ: np.ndarray, long_c: int,
                        short_c: int, corridors: list[_Corridor], rooms: list[tuple[int, int, int, int]],
                        doors: list[_Door]) -> Environment:
    """The environment of a finished canonical layout: its world grid (the long side along x or
    y at random), metadata in world metres and routed tasks."""
    res = s.resolution_m
    W = int(round(s.wall_m / res))
    n_rooms = len(rooms)
    swap = bool(rng.random() < 0.5)  # canonical i -> world y (a mirror image of the floor)

    def xy(i: float, j: float) -> list[float]:
        return [float(j * res), float(i * res)] if swap else [float(i * res), float(j * res)]

    def rect(b: tuple[int, int, int, int]) -> list[float]:
        (x0, y0), (x1, y1) = xy(b[0], b[2]), xy(b[1], b[3])
        return [min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1)]

    region = np.full(occ.shape, -1, dtype=np.int32)
    for r, room in enumerate(rooms):
        _carve(region, _room_interior(room, W), r)
    for k, c in enumerate(corridors):
        _carve(region, c.interior, n_rooms + k)
    world = (lambda a: a[::-1, :]) if swap else (lambda a: a.T[::-1, :])  # rows from the top, columns along x
    geometry = GridGeometry((occ.shape[0], occ.shape[1]) if swap else (occ.shape[1], occ.shape[0]), res, (0.0, 0.0))
    grid = OccupancyGrid(world(occ), geometry)
    region_world = world(region)
    axis_name = lambda a: ("y" if a == 0 else "x") if swap else ("x" if a == 0 else "y")  # noqa: E731

    corridor_meta, dead_ends = [], []
    for k, c in enumerate(corridors):
        b = c.interior
        mid = (b[2 * (1 - c.axis)] + b[2 * (1 - c.axis) + 1]) / 2.0
        ends = [(b[2 * c.axis] + 0.5, mid), (b[2 * c.axis + 1] - 0.5, mid)]
        centre = [xy(*e) if c.axis == 0 else xy(e[1], e[0]) for e in ends]
        corridor_meta.append({"kind": c.kind, "rect_m": rect(b), "width_m": c.width * res, "along": axis_name(c.axis),
                              "centre_m": centre})
        if c.kind == "stub":
            tip_j = b[3] if c.tip > 0 else b[2]
            step = xy(0, c.tip) if c.axis == 1 else xy(c.tip, 0)
            dead_ends.append({"corridor": k, "tip_m": xy(mid, tip_j), "inward": [v / res for v in step],
                              "blind_m": s.dead_end_blind_m, "width_m": c.width * res})
    door_meta = []
    for d in doors:
        box = _door_box(d, W)
        wall_along = 1 - d.normal
        door_meta.append({"xy_m": xy((box[0] + box[1]) / 2.0, (box[2] + box[3]) / 2.0), "width_m": d.d * res,
                          "wall": axis_name(wall_along), "regions": [int(d.a), int(d.b)]})
    # Dead-end regions: stubs, and rooms that only a stub leads to.
    spines = [n_rooms + k for k, c in enumerate(corridors) if c.kind == "spine"]
    stubs = {n_rooms + k for k, c in enumerate(corridors) if c.kind == "stub"}
    links: dict[int, set[int]] = {}
    for d in doors:
        links.setdefault(d.a, set()).add(d.b)
        links.setdefault(d.b, set()).add(d.a)
    for k, c in enumerate(corridors):
        for sp in c.joins:
            links.setdefault(n_rooms + k, set()).add(n_rooms + sp)
            links.setdefault(n_rooms + sp, set()).add(n_rooms + k)
    reached, todo = set(spines), list(spines)
    while todo:
        for m in links.get(todo.pop(), ()):
            if m not in reached and m not in stubs:
                reached.add(m)
                todo.append(m)
    dead_end_regions = stubs | {r for r in range(n_rooms) if r not in reached}

    def describe(p: tuple[float, float]) -> int:
        r, c, _ = geometry.world_to_index(np.array([p[:2]]))
        return int(region_world[r[0], c[0]])

    def label(reg: int) -> str:
        if reg < 0:
            return "door"
        return f"room {reg}" if reg < n_rooms else f"{corridors[reg - n_rooms].kind} {reg - n_rooms}"

    n_candidates = int(math.ceil(1.5 * s.tasks))
    candidates = indoor_tasks(grid, rng, n_candidates, s.task_distance_m, s.task_max_detour, s.task_clearance_m,
                              s.robot_radius_m, max_tries=max(400, 40 * n_candidates),
                              min_separation_m=s.task_min_separation_m)
    ends = [(describe(t.start), describe(t.goal)) for t in candidates]
    into_dead_end = [a in dead_end_regions or b in dead_end_regions for a, b in ends]
    room_to_room = [0 <= a < n_rooms and 0 <= b < n_rooms for a, b in ends]
    # Of the candidates: a quota into or out of dead ends, then room to room, then the rest.
    quota = int(math.ceil(s.dead_end_task_fraction * s.tasks))
    picked = [i for i, de in enumerate(into_dead_end) if de][:quota]
    rest = sorted((i for i in range(len(candidates)) if i not in picked),
                  key=lambda i: (not room_to_room[i], into_dead_end[i]))
    picked = sorted(picked + rest[: s.tasks - len(picked)])
    tasks = [MapTask(candidates[i].start, candidates[i].goal, name) for i in picked]
    corridor_doors = {d.a for d in doors if d.b >= n_rooms} | {d.b for d in doors if d.a >= n_rooms}
    meta = {
        "settings": asdict(s),
        "size_m": xy(long_c, short_c),
        "corridors": corridor_meta,
        "doors": door_meta,
        "rooms": [rect(_room_interior(room, W)) for room in rooms],
        "inner_rooms": sorted(r for r in range(n_rooms) if r not in corridor_doors),
        "dead_ends": dead_ends,
        "task_regions": [{"start": label(ends[i][0]), "goal": label(ends[i][1]), "dead_end": into_dead_end[i]}
                         for i in picked],
    }
    return Environment(name, "office", grid, tasks, meta)


# ----------------------------------------------------------------------------------------------
# Storage
# ----------------------------------------------------------------------------------------------


def save_environment(env: Environment, path: str | Path) -> None:
    """Save an environment as ``.npz`` (grid, tasks, JSON metadata)."""
    starts = np.array([t.start for t in env.tasks], dtype=np.float64).reshape(-1, 3)
    goals = np.array([t.goal for t in env.tasks], dtype=np.float64).reshape(-1, 2)
    save_npz(
        path,
        env.grid,
        starts=starts,
        goals=goals,
        name=np.array(env.name),
        kind=np.array(env.kind),
        meta=np.array(json.dumps(env.meta)),
    )


def load_environment(path: str | Path) -> Environment:
    grid, extra = load_npz(path)
    starts = extra.get("starts", np.zeros((0, 3)))
    goals = extra.get("goals", np.zeros((0, 2)))
    name = str(extra.get("name", Path(path).stem))
    tasks = [MapTask(tuple(map(float, s)), tuple(map(float, g)), name) for s, g in zip(starts, goals)]
    meta = json.loads(str(extra["meta"])) if "meta" in extra else {}
    return Environment(name, str(extra.get("kind", "map")), grid, tasks, meta)
