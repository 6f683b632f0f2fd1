"""Seeded environment generators: BARN-style cellular-automata maps and concave polygons.

* :func:`generate_barn_grid` re-implements the BARN generator from its description
  (``data/barn/README.md`` of the shared material): random fill with walls on the first and last
  row, synchronous smoothing, then acceptance by left-right connectivity and an A* path on the
  Jackal C-space (every path cell keeps a free 5 x 5 window).
* :func:`generate_polygon_env` builds VisDiff-like concave polygons: random vertices untangled
  into a simple polygon by 2-opt, scaled to about 5 m, rasterised with the interior free; the
  start/goal pair maximises the link diameter over a visibility graph of clear points and the
  start heading follows the A* path.
"""

from __future__ import annotations

import heapq
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from .maps import BarnConversion, GridGeometry, MapTask, OccupancyGrid, barn_grid_to_map, bilinear, load_npz, save_npz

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

        def find(i: int) -> int:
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
