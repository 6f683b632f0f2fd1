"""Navigation tasks of the evaluation: from the map families, or from a folder of your own maps.

A task is a start pose and a goal on a map. Tasks come from

* the map families (:data:`cfu.evaluation.common.FAMILIES`): each evaluation environment's own
  tasks (polygon: the max-link-diameter pair, both directions; BARN: the data set's start and
  goal; indoor: 4-10 m routes from :func:`cfu.envs.indoor_tasks`);
* a folder of maps (``--maps DIR``): every ROS map_server ``.yaml`` (+ its image), MovingAI
  ``.map`` and ``.npz`` under it, each with, in this order of preference, a task file next to it
  (``<stem>.tasks``), a MovingAI scenario (``<name>.map.scen`` or ``<stem>.scen``), the tasks the
  map carries (``.npz`` saved by ``cfu envs``), or else tasks sampled on it by
  :func:`cfu.envs.indoor_tasks`. A settings file beside a map (``<stem>.settings.yaml``,
  :class:`cfu.maps.MapSettings`) gives its cell size, what unknown cells are, and the prior map the
  robot's planner routes on; ``docs/tasks.md`` describes the files. A map is known by its path
  relative to the folder (MovingAI benchmark folders hold many files called ``map``) and a digest
  of its grids. A map that cannot be read is skipped, with the reason, and the run goes on.

Before any controller runs, a task whose start footprint collides, whose goal is occupied or
closer than the robot radius to an obstacle's edge, or (when routes are followed) that has no
route on the planner's map, is rejected for every controller: it is recorded as rejected, not as
a failure.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import count
from pathlib import Path

import numpy as np

from ..errors import EvaluationError
from ..grid import MapLayers, MapTask, OccupancyGrid
from ..map_files import (
    SETTINGS_SUFFIX,
    MapFormatError,
    MapSettings,
    map_settings_path,
    read_map,
    read_map_settings,
    read_movingai_scenario,
    read_tasks,
    write_tasks,
)
from ..plant import footprint_collides
from .common import EVAL_SEED, ModelInfo, barn_grid_indices, digest, family_environment

__all__ = [
    "MAP_SUFFIXES",
    "GOAL_YAW_MODES",
    "MapRef",
    "NavTask",
    "UserMap",
    "UserMapSettings",
    "read_task_file",
    "write_task_file",
    "find_maps",
    "load_grid",
    "planner_grid",
    "task_rejection",
    "family_maps",
    "user_maps",
]

#: Map formats ``--maps`` picks up (``.npy`` BARN grids come through ``--barn-dir``).
MAP_SUFFIXES = (".yaml", ".yml", ".map", ".npz")
#: Goal headings of sampled tasks: none (any heading arrives), or the route's final heading.
GOAL_YAW_MODES = ("none", "route")

# The task file format lives with the map formats (cfu.maps; docs/tasks.md).
read_task_file = read_tasks
write_task_file = write_tasks


@dataclass(frozen=True)
class MapRef:
    """Where a worker finds a map: a family environment (``family``, ``index``, ``barn_dir``) or a
    file (``path``, read as its ``settings`` say: cell size, unknown cells, prior map)."""

    family: str | None = None
    index: int = -1
    barn_dir: str | None = None
    path: str | None = None
    settings: MapSettings = MapSettings()


@lru_cache(maxsize=8)
def _map_file(path: str, cell_size_m: float | None) -> tuple[MapLayers, MapTask | None]:
    return read_map(path, cell_size_m)


@lru_cache(maxsize=8)
def load_grid(ref: MapRef) -> OccupancyGrid:
    """The world of a map reference: what the car collides with and its LiDAR sees (cached per
    process). A map file's unknown cells are obstacles unless its settings say ``unknown: free``."""
    if ref.path is not None:
        return _map_file(ref.path, ref.settings.cell_size_m)[0].grid(ref.settings.unknown == "occupied")
    return family_environment(ref.family, ref.index, ref.barn_dir).grid


@lru_cache(maxsize=8)
def planner_grid(ref: MapRef) -> OccupancyGrid:
    """The map the robot's global planner routes on: the settings' ``prior`` (default: the map
    itself), its unknown cells as ``planner_unknown`` says (default: free). The world's own grid
    (the same object) where the two do not differ, as for every family map."""
    s = ref.settings
    if ref.path is None:
        return load_grid(ref)
    layers = _map_file(s.prior or ref.path, s.cell_size_m)[0]
    if s.prior is None and (s.planner_unknown == s.unknown or not layers.has_unknown):
        return load_grid(ref)
    return layers.grid(s.planner_unknown == "occupied")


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
        parts = [np.round(self.task.start, 4).tolist(), np.round(self.task.goal, 4).tolist()]
        if self.task.goal_yaw is not None:  # tasks without a goal heading keep the ids they had
            parts.append(round(float(self.task.goal_yaw), 4))
        return f"t{self.index}@{digest(*parts, n=6)}"

    @property
    def uid(self) -> str:
        return f"{self.suite}|{self.map_id}|{self.task_id}"

    def seed(self, trial: int) -> int:
        """The episode seed of ``trial``: the same for every controller and budget (paired runs)."""
        return int(digest(self.uid, trial), 16)


# -- maps ------------------------------------------------------------------------------------------


def find_maps(folder: str | Path) -> list[Path]:
    """The map files under ``folder`` (recursively, sorted), less settings files and the maps that
    a settings file names as a ``prior`` (the planner's map is not a world to drive in); an
    :class:`EvaluationError` for no map at all."""
    folder = Path(folder)
    if not folder.is_dir():
        raise EvaluationError(f"--maps {folder}: not a folder")
    maps = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MAP_SUFFIXES and not p.name.endswith(SETTINGS_SUFFIX))
    priors = set()
    for p in maps:
        if map_settings_path(p).exists():
            try:
                prior = read_map_settings(p).prior
            except MapFormatError:
                continue  # the map itself is skipped, with this error, when it is read
            if prior is not None:
                priors.add(Path(prior).resolve())
    maps = [p for p in maps if p.resolve() not in priors]
    if not maps:
        raise EvaluationError(f"--maps {folder}: no map there ({', '.join(MAP_SUFFIXES)})")
    return maps


def task_rejection(grid: OccupancyGrid, task: MapTask, footprint_points: np.ndarray, robot_radius_m: float) -> str | None:
    """Why a task cannot be run fairly (None if it can): the start footprint ``(P, 2)`` (body frame)
    collides or leaves the map, or the goal is occupied, off the map or within ``robot_radius_m``
    of an obstacle's edge (:attr:`cfu.maps.OccupancyGrid.clearance_m`)."""
    sx, sy, syaw = task.start
    if footprint_collides(grid, (sx, sy, syaw), footprint_points):
        return f"start ({sx:.2f}, {sy:.2f}, {syaw:.2f}): the footprint collides"
    goal = np.array([task.goal], dtype=np.float32)
    if bool(grid.occupied_at(goal, outside=True)[0]):
        return f"goal ({task.goal[0]:.2f}, {task.goal[1]:.2f}) is occupied or off the map"
    clearance = float(grid.clearance_at(goal)[0])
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

    cell_size_m: float | None = None  # MovingAI maps without a settings file that gives one
    tasks_per_map: int = field(default=8, metadata={"range": (1, 10_000)})  # sampled, or at most from a scenario
    task_distance_m: tuple[float, float] = (4.0, 10.0)  # route length of a sampled task
    task_max_detour: float = field(default=3.0, metadata={"range": (1.0, 100.0)})  # route / straight line
    task_clearance_m: float = field(default=0.4, metadata={"range": (0.0, 10.0)})  # to the nearest obstacle edge
    goal_yaw: str = field(default="none", metadata={"choices": GOAL_YAW_MODES})  # of sampled tasks


@dataclass(frozen=True)
class UserMap:
    """One map of a ``--maps`` folder: its reference, id and tasks, or why it was skipped.

    ``relpath``: the file relative to the folder; ``source``: where the tasks came from;
    ``asked``: the tasks sampling was asked for (0 when they came from a file), so that a map
    with fewer (``len(tasks) < asked``) is reported; ``skipped``: the reason, for a map that
    could not be read (no reference, no tasks).
    """

    relpath: str
    ref: MapRef | None = None
    map_id: str = ""
    tasks: tuple[MapTask, ...] = ()
    source: str = ""
    asked: int = 0
    skipped: str | None = None

    @property
    def world(self) -> OccupancyGrid:
        """What the car collides with and its LiDAR sees (:func:`load_grid`)."""
        return load_grid(self.ref)

    @property
    def planner(self) -> OccupancyGrid:
        """What the robot's global planner routes on (:func:`planner_grid`)."""
        return planner_grid(self.ref)


def _scenario_file(path: Path) -> Path | None:
    """A MovingAI scenario beside the map: ``<name>.scen`` (their naming: ``arena.map.scen``) or ``<stem>.scen``."""
    for scen in (path.with_name(path.name + ".scen"), path.with_suffix(".scen")):
        if scen.exists():
            return scen
    return None


def _spread(tasks: list[MapTask], n: int) -> list[MapTask]:
    """At most ``n`` of ``tasks``, evenly over the list (a scenario's lines go from short to long)."""
    if len(tasks) <= n:
        return tasks
    return [tasks[i] for i in np.unique(np.linspace(0, len(tasks) - 1, n).round().astype(int))]


def _map_tasks(path: Path, ref: MapRef, map_id: str, settings: UserMapSettings, robot_radius_m: float) -> tuple[list[MapTask], str, int]:
    """``(tasks, where they came from, how many were asked of sampling)`` of a map file."""
    from ..envs import indoor_tasks, load_environment

    task_file = path.with_suffix(".tasks")
    if task_file.exists():
        return read_tasks(task_file), task_file.name, 0
    scen = _scenario_file(path)
    if scen is not None:
        every = read_movingai_scenario(scen, load_grid(ref))
        tasks = _spread(every, settings.tasks_per_map)
        return tasks, f"{scen.name} ({len(tasks)} of its {len(every)} tasks, spread over the file)", 0
    own = _map_file(ref.path, ref.settings.cell_size_m)[1]
    tasks = [own] if own is not None else (load_environment(path).tasks if path.suffix.lower() == ".npz" else [])
    if tasks:
        return tasks, "the map file", 0
    rng = np.random.default_rng([EVAL_SEED, int(map_id.rsplit("@", 1)[1], 16)])
    lo, hi = settings.task_distance_m
    n = settings.tasks_per_map
    tasks = indoor_tasks(load_grid(ref), rng, n, (lo, hi), settings.task_max_detour, settings.task_clearance_m, robot_radius_m,
                         max_tries=max(400, 40 * n), goal_heading=settings.goal_yaw == "route")
    source = f"sampled ({lo:g}-{hi:g} m routes, detour <= {settings.task_max_detour:g}, clearance {settings.task_clearance_m:g} m)"
    return tasks, source, n


def _reason(exc: Exception, folder: Path) -> str:
    """An error's message with the folder left out of the paths it names."""
    return str(exc).replace(f"{folder}/", "")


def user_maps(folder: str | Path, settings: UserMapSettings, robot_radius_m: float) -> Iterator[UserMap]:
    """Every map under ``folder`` (:func:`find_maps`), read as its settings file says, with its
    tasks; a map that cannot be read (or whose settings, task or scenario file is wrong) comes
    as a :class:`UserMap` with ``skipped`` set, and the others still come."""
    folder = Path(folder)
    for path in find_maps(folder):
        relpath = path.relative_to(folder).as_posix()
        try:
            ref = MapRef(path=str(path), settings=read_map_settings(path, settings.cell_size_m))
            world, planner = load_grid(ref), planner_grid(ref)
            g = world.geometry
            parts = [world.occupied, g.shape, g.resolution_m, g.origin_xy_m]
            if planner is not world:  # a prior, or unknown cells the planner sees otherwise
                parts += [planner.occupied, planner.geometry]
            map_id = f"{relpath}@{digest(*parts)}"
            tasks, source, asked = _map_tasks(path, ref, map_id, settings, robot_radius_m)
        except (MapFormatError, OSError) as exc:
            yield UserMap(relpath, skipped=_reason(exc, folder).removeprefix(f"{relpath}: "))
            continue
        yield UserMap(relpath, ref, map_id, tuple(tasks), source, asked)
