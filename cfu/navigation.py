"""Closed-loop navigation in a global map: perception -> controller -> plant, at the control period.

Used by the end-to-end evaluation (paper Tables IV and V, ``cfu eval navigation``) and by the
controller tests. The robot is :class:`cfu.plant.Plant` (the same plant the simulators drive),
with the ideal actuator model by default (speed and steering follow each command at once, the
paper's kinematic setting). It collides when any point of its footprint lies in an occupied
cell of the map or off it (the LiDAR sees the map's edge as a wall too), and succeeds when its
path passes within the goal tolerance of the goal. With a route (a global path), the controller
gets each cycle's lookahead goal and the route ahead (:class:`cfu.mission.Mission`); without
one, the goal itself ("no global path guidance", as in the paper).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .controllers import Controller
from .maps import MapTask, OccupancyGrid
from .mission import Mission, MissionConfig
from .perception import LidarSpec, LocalMapSpec, local_map_from_scan, oracle_local_map, simulate_scan
from .plant import ActuatorInput, Plant, PlantConfig, footprint_collides

__all__ = ["EpisodeConfig", "EpisodeResult", "run_episode", "footprint_collides", "time_limit_for"]

F32 = np.float32


@dataclass(frozen=True)
class EpisodeConfig:
    perception: str = field(default="lidar", metadata={"choices": ("lidar", "oracle")})
    lidar: LidarSpec = LidarSpec(n_beams=720, max_range_m=4.0)
    local_map: LocalMapSpec = LocalMapSpec()
    # The time limit: max_time_s, or (when 0) min_time_s + the route's (or straight line's) length / time_speed_mps.
    max_time_s: float = field(default=0.0, metadata={"range": (0.0, None)})
    min_time_s: float = field(default=15.0, metadata={"range": (0.0, None)})
    time_speed_mps: float = field(default=0.5, metadata={"range": (0.01, None)})
    start_speed_mps: float = field(default=0.5, metadata={"range": (0.0, None)})
    goal_tolerance_m: float = field(default=0.15, metadata={"range": (0.0, None)})
    plant: PlantConfig = PlantConfig.ideal()
    mission: MissionConfig = MissionConfig()
    record: bool = False


@dataclass
class EpisodeResult:
    outcome: str  # "success" | "collision" | "timeout" | "invalid start"
    time_s: float
    path_length_m: float
    steps: int
    cycle_ms_median: float
    time_limit_s: float = 0.0
    trajectory: np.ndarray | None = None  # (N, 4) world states when recorded

    @property
    def success(self) -> bool:
        return self.outcome == "success"


def time_limit_for(task: MapTask, config: EpisodeConfig, route: np.ndarray | None = None) -> float:
    """The episode's time limit: fixed, or long enough for the route at a slow pace."""
    if config.max_time_s > 0:
        return config.max_time_s
    if route is not None and len(route) > 1:
        length = float(np.hypot(*np.diff(np.asarray(route), axis=0).T).sum())
    else:
        length = math.hypot(task.goal[0] - task.start[0], task.goal[1] - task.start[1])
    return config.min_time_s + length / config.time_speed_mps


def _segment_point_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(a + t * ab - p))


def run_episode(
    grid: OccupancyGrid,
    task: MapTask,
    controller: Controller,
    config: EpisodeConfig = EpisodeConfig(),
    rng: np.random.Generator | None = None,
    route: np.ndarray | None = None,
) -> EpisodeResult:
    """Drive from ``task.start`` to ``task.goal`` (along ``route`` if given) with ``controller``
    until success, collision or the time limit. A start whose footprint collides is not run."""
    rng = rng or np.random.default_rng(0)
    vehicle = controller.config.vehicle
    dt = controller.config.dt_s
    points = controller.config.cost.footprint.points()
    limit = time_limit_for(task, config, route)
    plant = Plant(grid, task.start, vehicle, points, config.plant, config.start_speed_mps, record=config.record)
    if plant.collided:
        return EpisodeResult("invalid start", 0.0, 0.0, 0, 0.0, limit, np.array([[*task.start, config.start_speed_mps]]) if config.record else None)
    mission = Mission(task.goal, route, config.mission)
    goal = np.asarray(task.goal, dtype=np.float64)
    controller.reset()
    cycle = []
    n_steps = int(math.ceil(limit / dt))
    outcome = "timeout"
    steps = 0
    for _ in range(n_steps):
        x, y, th, v = plant.state()
        t0 = time.perf_counter()
        if config.perception == "oracle":
            lm = oracle_local_map(grid, np.array([x, y, th]), config.local_map)
        else:
            scan = simulate_scan(grid, np.array([x, y, th]), config.lidar, rng)
            lm = local_map_from_scan(scan.ranges_m, scan.angles_rad, config.local_map)
        targets = mission.local_targets((x, y, th))
        result = controller.command(float(v), targets.goal_xy, lm, targets.path_xy)
        cycle.append(time.perf_counter() - t0)
        accel = min(max(result.accel_mps2, -vehicle.max_accel_mps2), vehicle.max_accel_mps2)
        speed = min(max(v + accel * dt, vehicle.min_speed_mps), vehicle.max_speed_mps)
        plant.step(dt, ActuatorInput(result.steer_rad, speed_mps=speed, throttle_released=False))
        steps += 1
        if plant.collided:
            outcome = "collision"
            break
        nx, ny, _, _ = plant.state()
        if _segment_point_distance(np.array([x, y]), np.array([nx, ny]), goal) <= config.goal_tolerance_m:
            outcome = "success"
            break
    traj = np.array(plant.trajectory)[:, 1:5] if config.record and plant.trajectory else None
    return EpisodeResult(outcome, steps * dt, plant.distance_m, steps, float(np.median(cycle) * 1000.0) if cycle else 0.0, limit, traj)
