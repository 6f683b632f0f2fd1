"""Closed-loop navigation in a global map: perception -> controller -> bicycle plant.

Used by the end-to-end evaluation (paper Tables IV and V) and by the controller tests. The plant
integrates the same kinematic single-track model at the control period; the robot collides when
any point of its footprint lies in an occupied cell of the global map; it succeeds when its
path passes within the goal tolerance of the goal.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .controllers import Controller
from .dynamics import step
from .maps import MapTask, OccupancyGrid
from .perception import LidarSpec, LocalMapSpec, local_map_from_scan, oracle_local_map, relative_pose, simulate_scan

__all__ = ["EpisodeConfig", "EpisodeResult", "run_episode", "footprint_collides"]

F32 = np.float32


@dataclass(frozen=True)
class EpisodeConfig:
    perception: str = field(default="lidar", metadata={"choices": ("lidar", "oracle")})
    lidar: LidarSpec = LidarSpec(n_beams=720, max_range_m=4.0)
    local_map: LocalMapSpec = LocalMapSpec()
    max_time_s: float = field(default=40.0, metadata={"range": (0.1, None)})
    start_speed_mps: float = field(default=0.5, metadata={"range": (0.0, None)})
    goal_tolerance_m: float = field(default=0.15, metadata={"range": (0.0, None)})
    record: bool = False


@dataclass
class EpisodeResult:
    outcome: str  # "success" | "collision" | "timeout"
    time_s: float
    path_length_m: float
    steps: int
    cycle_ms_median: float
    trajectory: np.ndarray | None = None  # (N, 4) world states when recorded

    @property
    def success(self) -> bool:
        return self.outcome == "success"


def footprint_collides(grid: OccupancyGrid, pose: np.ndarray, points: np.ndarray) -> bool:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    xy = np.stack([pose[0] + c * points[:, 0] - s * points[:, 1], pose[1] + s * points[:, 0] + c * points[:, 1]], axis=-1)
    return bool(grid.occupied_at(xy, outside=True).any())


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
) -> EpisodeResult:
    """Drive from ``task.start`` to ``task.goal`` with ``controller`` until success, collision or timeout."""
    rng = rng or np.random.default_rng(0)
    vehicle = controller.config.vehicle
    dt = controller.config.dt_s
    points = controller.config.cost.footprint.points()
    state = np.array([*task.start, config.start_speed_mps], dtype=np.float64)
    goal = np.asarray(task.goal, dtype=np.float64)
    controller.reset()
    traj = [state.copy()]
    length = 0.0
    cycle = []
    n_steps = int(math.ceil(config.max_time_s / dt))
    outcome = "timeout"
    if footprint_collides(grid, state, points):
        return EpisodeResult("collision", 0.0, 0.0, 0, 0.0, np.array(traj) if config.record else None)
    for k in range(n_steps):
        t0 = time.perf_counter()
        if config.perception == "oracle":
            lm = oracle_local_map(grid, state[:3], config.local_map)
        else:
            scan = simulate_scan(grid, state[:3], config.lidar, rng)
            lm = local_map_from_scan(scan.ranges_m, scan.angles_rad, config.local_map)
        goal_local = relative_pose(state[:3], np.array([goal[0], goal[1], 0.0]))[:2]
        result = controller.command(float(state[3]), goal_local.astype(F32), lm)
        cycle.append(time.perf_counter() - t0)
        nxt = step(state[None].astype(F32), np.array([[result.accel_mps2, result.steer_rad]], F32), dt, vehicle)[0].astype(np.float64)
        length += float(np.hypot(*(nxt[:2] - state[:2])))
        reached = _segment_point_distance(state[:2], nxt[:2], goal) <= config.goal_tolerance_m
        state = nxt
        traj.append(state.copy())
        if footprint_collides(grid, state, points):
            outcome = "collision"
            break
        if reached:
            outcome = "success"
            break
    steps = len(traj) - 1
    return EpisodeResult(
        outcome,
        steps * dt,
        length,
        steps,
        float(np.median(cycle) * 1000.0) if cycle else 0.0,
        np.array(traj) if config.record else None,
    )
