"""Navigation tasks of the evaluation: from the map families, or from a folder of your own maps.

A task is a start pose and a goal on a map. Tasks come from

* the map families (:data:`cfu.evaluation.common.FAMILIES`): each evaluation environment's own
  tasks (polygon: the max-link-diameter pair, both directions; BARN: the data set's start and
  goal; indoor: 4-10 m routes from :func:`cfu.envs.indoor_tasks`);
* a folder of maps (``--maps DIR``): every ROS map_server ``.yaml`` (+ its ``.pgm``), MovingAI
  ``.map`` (with a cell size) and ``.npz`` under it, each with a task file next to it (same stem,
  ``.tasks``: one ``sx sy syaw gx gy`` per line [m, rad, map frame], ``#`` comments), or, without
  one, the tasks the map carries (``.npz`` saved by ``cfu envs``), or else tasks sampled on it by
  :func:`cfu.envs.indoor_tasks`. A map is known by its path relative to the folder (MovingAI
  benchmark folders hold many files called ``map``) and a digest of its grid.

Before any controller runs, a task whose start footprint collides, whose goal is occupied or
closer than the robot radius to an obstacle, or (when routes are followed) that has no route, is
rejected for every controller: it is recorded as rejected, not as a failure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import count
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import EvaluationError
from ..maps import MapTask, OccupancyGrid, load_map
from ..plant import footprint_collides
from .common import EVAL_SEED, ModelInfo, barn_grid_indices, digest, family_environment

__all__ = [
    "MAP_SUFFIXES",
    "MapRef",
    "NavTask",
    "UserMapSettings",
    "read_task_file",
    "write_task_file",
    "find_maps",
    "load_grid",
    "task_rejection",
    "family_maps",
    "user_maps",
]

#: Map formats ``--maps`` picks up (``.npy`` BARN grids come through ``--barn-dir``).
MAP_SUFFIXES = (".yaml", ".yml", ".map", ".npz")


@dataclass(frozen=True)
class MapRef:
    """Where a worker finds a map: a family environment (``family``, ``index``, ``barn_dir``) or a
    file (``path``, with ``cell_size_m`` for MovingAI maps)."""

    family: str | None = None
    index: int = -1
    barn_dir: str | None = None
    path: str | None = None
    cell_size_m: float | None = None


@lru_cache(maxsize=8)
def load_grid(ref: MapRef) -> OccupancyGrid:
    """The occupancy grid of a map reference (cached per process)."""
    if ref.path is not None:
        return load_map(ref.path, ref.cell_size_m)[0]
    return family_environment(ref.family, ref.index, ref.barn_dir).grid


@dataclass(frozen=True)
class NavTask:
    """A task of the evaluation, with the route to follow when routes are on.

    ``suite``: the family label (``polygon``, ``barn``, ``barn-real``, ``indoor``) or ``maps``;
    ``map_id``: the environment's name, or ``<path relative to DIR>@<grid digest>``;
    ``index``: the task's index on its map; ``route``: ``(N, 2)`` waypoints [m] or None.
    """

    suite: str
    map_id: str
    index: int
    task: MapTask
    map_ref: MapRef
    route: np.ndarray | None = field(default=None, compare=False)
    route_length_m: float | None = field(default=None, compare=False)  # the time limit's length when the car plans its own route

    @property
    def task_id(self) -> str:
        """``t<index>@<digest of start and goal>``: a changed task file never reuses old rows."""
        return f"t{self.index}@{digest(np.round(self.task.start, 4).tolist(), np.round(self.task.goal, 4).tolist(), n=6)}"

    @property
    def uid(self) -> str:
        return f"{self.suite}|{self.map_id}|{self.task_id}"

    def seed(self, trial: int) -> int:
        """The episode seed of ``trial``: the same for every controller and budget (paired runs)."""
        return int(digest(self.uid, trial), 16)


# -- task files ------------------------------------------------------------------------------------


def read_task_file(path: str | Path) -> list[MapTask]:
    """Tasks of a ``.tasks`` file: ``sx sy syaw gx gy`` per line (metres, radians); ``#`` starts a
    comment; blank lines are skipped. Errors name the file and line."""
    path = Path(path)
    tasks = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.split()
        try:
            values = [float(v) for v in parts]
        except ValueError:
            values = []
        if len(values) != 5 or not all(math.isfinite(v) for v in values):
            raise EvaluationError(f"{path}:{n}: expected five numbers 'sx sy syaw gx gy', got {text!r}")
        sx, sy, syaw, gx, gy = values
        tasks.append(MapTask((sx, sy, syaw), (gx, gy), f"{path.stem}#{len(tasks)}"))
    if not tasks:
        raise EvaluationError(f"{path}: no task in the file")
    return tasks


def write_task_file(path: str | Path, tasks: list[MapTask], comment: str = "") -> None:
    """Write tasks in the format :func:`read_task_file` reads (full float precision)."""
    lines = [f"# {c}" for c in comment.splitlines()] + ["# sx sy syaw gx gy  [m, m, rad, m, m; map frame]"]
    lines += [" ".join(repr(float(v)) for v in (*t.start, *t.goal)) for t in tasks]
    Path(path).write_text("\n".join(lines) + "\n")


# -- maps ------------------------------------------------------------------------------------------


def find_maps(folder: str | Path, cell_size_m: float | None) -> list[Path]:
    """The map files under ``folder`` (recursively, sorted); an :class:`EvaluationError` for none,
    or for a MovingAI map without a cell size."""
    folder = Path(folder)
    if not folder.is_dir():
        raise EvaluationError(f"--maps {folder}: not a folder")
    maps = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MAP_SUFFIXES)
    if not maps:
        raise EvaluationError(f"--maps {folder}: no map there ({', '.join(MAP_SUFFIXES)})")
    movingai = [p for p in maps if p.suffix.lower() == ".map"]
    if movingai and cell_size_m is None:
        raise EvaluationError(f"{movingai[0]}: a MovingAI map has no cell size; give it with --cell-size METRES")
    return maps


def task_rejection(grid: OccupancyGrid, task: MapTask, footprint_points: np.ndarray, robot_radius_m: float) -> str | None:
    """Why a task cannot be run fairly (None if it can): the start footprint ``(P, 2)`` (body frame)
    collides or leaves the map, or the goal is occupied, off the map or within ``robot_radius_m``
    of an obstacle."""
    sx, sy, syaw = task.start
    if footprint_collides(grid, (sx, sy, syaw), footprint_points):
        return f"start ({sx:.2f}, {sy:.2f}, {syaw:.2f}): the footprint collides"
    goal = np.array([task.goal], dtype=np.float32)
    if bool(grid.occupied_at(goal, outside=True)[0]):
        return f"goal ({task.goal[0]:.2f}, {task.goal[1]:.2f}) is occupied or off the map"
    clearance = float(grid.sdf_at(goal)[0])
    if clearance < robot_radius_m:
        return f"goal ({task.goal[0]:.2f}, {task.goal[1]:.2f}): clearance {clearance:.2f} m < robot radius {robot_radius_m:.2f} m"
    return None


def family_maps(family: str, barn_dir: str | None, model: ModelInfo | None) -> Iterator[tuple[MapRef, str, list[MapTask]]]:
    """The evaluation environments of a family in order: ``(reference, name, tasks)``. Endless for
    a generated family; the held-out grids (:func:`barn_grid_indices`) for the real BARN grids."""
    indices = barn_grid_indices(barn_dir, model) if family == "barn" and barn_dir else count()
    for index in indices:
        env = family_environment(family, index, barn_dir)
        yield MapRef(family, index, barn_dir if family == "barn" else None), env.name, list(env.tasks)


@dataclass(frozen=True)
class UserMapSettings:
    """How ``--maps`` maps are read and, without a task file, given tasks (SI units)."""

    cell_size_m: float | None = None  # MovingAI maps only
    tasks_per_map: int = field(default=8, metadata={"range": (1, 10_000)})
    task_distance_m: tuple[float, float] = (4.0, 10.0)  # route length of a sampled task
    task_max_detour: float = field(default=1.6, metadata={"range": (1.0, 100.0)})  # route / straight line
    task_clearance_m: float = field(default=0.4, metadata={"range": (0.0, 10.0)})


def user_maps(folder: str | Path, settings: UserMapSettings, robot_radius_m: float) -> Iterator[tuple[MapRef, str, list[MapTask], str]]:
    """Every map under ``folder``: ``(reference, map id, tasks, where the tasks came from)``."""
    from ..envs import indoor_tasks, load_environment

    folder = Path(folder)
    for path in find_maps(folder, settings.cell_size_m):
        grid, own = load_map(path, settings.cell_size_m)
        g = grid.geometry
        map_id = f"{path.relative_to(folder).as_posix()}@{digest(grid.occupied, g.shape, g.resolution_m, g.origin_xy_m)}"
        task_file = path.with_suffix(".tasks")
        if task_file.exists():
            tasks, source = read_task_file(task_file), task_file.name
        else:
            tasks = [own] if own is not None else []
            if not tasks and path.suffix.lower() == ".npz":
                tasks = load_environment(path).tasks
            source = "the map file"
            if not tasks:
                rng = np.random.default_rng([EVAL_SEED, int(map_id.rsplit("@", 1)[1], 16)])
                lo, hi = settings.task_distance_m
                tasks = indoor_tasks(grid, rng, settings.tasks_per_map, (lo, hi), settings.task_max_detour, settings.task_clearance_m, robot_radius_m)
                source = f"sampled ({lo:g}-{hi:g} m routes)"
        ref = MapRef(path=str(path), cell_size_m=settings.cell_size_m if path.suffix.lower() == ".map" else None)
        yield ref, map_id, tasks, source

