"""Closed-loop navigation in a global map: perception -> controller -> plant, at the control period.

Used by the end-to-end evaluation (paper Tables IV and V, ``cfu eval navigation``) and by the
controller tests. The robot is :class:`cfu.plant.Plant` (the same plant the simulators drive),
with the ideal actuator model by default (speed and steering follow each command at once, the
paper's kinematic setting). It collides when any point of its footprint lies in an occupied
cell of the map or off it (the LiDAR sees the map's edge as a wall too), and succeeds when its
path passes within the goal tolerance of the goal. With a route (a global path), the controller
gets each cycle's lookahead goal and the route ahead (:class:`cfu.mission.Mission`); without
one, the goal itself ("no global path guidance", as in the paper).

The robot's setting (``EpisodeConfig.navigator``) arrives as users mean it: the goal pose within
an xy and yaw tolerance and stopped, with a final approach that stops there, backups and re-plans
when the car makes no progress or leaves its route (:mod:`cfu.navigator`), and a ``stuck``
outcome when the recoveries run out.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .controllers import Controller
from .costs import FootprintTable
from .grid import MapTask, OccupancyGrid
from .mission import Mission, MissionConfig
from .navigator import Navigator, NavigatorConfig, backup_command, plan_car_route, stopping_speed
from .perception import LidarSpec, LocalMapSpec, local_map_from_scan, oracle_local_map, simulate_scan
from .plant import ActuatorInput, Plant, PlantConfig, drivable_vehicle, footprint_collides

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
    #: The robot's setting (goal pose within tolerance and stopped; stop, reverse, recovery); None:
    #: the paper's (forward speeds, success when the path passes the goal point).
    navigator: NavigatorConfig | None = None
    record: bool = False


@dataclass
class EpisodeResult:
    outcome: str  # "success" | "collision" | "timeout" | "stuck" | "invalid start"
    time_s: float
    path_length_m: float
    steps: int
    cycle_ms_median: float
    time_limit_s: float = 0.0
    trajectory: np.ndarray | None = None  # (N, 4) world states when recorded
    recoveries: int = 0  # backups started (the robot's setting)
    replans: int = 0  # routes planned again during the episode
    events: list = field(default_factory=list)  # what the navigator did, "t s what"

    @property
    def success(self) -> bool:
        return self.outcome == "success"


def time_limit_for(task: MapTask, config: EpisodeConfig, route: np.ndarray | None = None, length_m: float | None = None) -> float:
    """The episode's time limit: fixed, or long enough for the route (or ``length_m``) at a slow pace."""
    if config.max_time_s > 0:
        return config.max_time_s
    if length_m is not None:
        length = length_m
    elif route is not None and len(route) > 1:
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
    planner=None,
) -> EpisodeResult:
    """Drive from ``task.start`` to ``task.goal`` (along ``route`` if given) with ``controller``
    until success, collision or the time limit. A start whose footprint collides is not run.

    With ``config.navigator`` (the robot's setting) success is the goal pose within tolerance and
    stopped (:mod:`cfu.navigator`), the car stops, backs up and recovers, and ``planner`` (a
    :class:`cfu.planning.GlobalPlanner` on the robot's prior map) plans the route from the start
    pose when ``route`` is None and re-plans on recoveries and when the car leaves the route. An
    episode that runs out of recoveries ends ``stuck``. Without it, the paper's criterion: the
    path passes within ``goal_tolerance_m`` of the goal point."""
    rng = rng or np.random.default_rng(0)
    vehicle = controller.config.vehicle
    dt = controller.config.dt_s
    points = controller.config.cost.footprint.points()
    nav_cfg = config.navigator
    goal_pose = (*task.goal, task.goal_yaw) if task.goal_yaw is not None else tuple(task.goal)
    plant_vehicle = vehicle
    if nav_cfg is not None:
        route, plan_error = _first_route(planner, task, goal_pose, route)
        # The plant drives what the robot commands: reverse for a backup even if the planner's range stops at 0.
        plant_vehicle = drivable_vehicle(vehicle, nav_cfg.backup_speed_mps)
    limit = time_limit_for(task, config, route)
    plant = Plant(grid, task.start, plant_vehicle, points, config.plant, config.start_speed_mps, record=config.record)
    if plant.collided:
        return EpisodeResult("invalid start", 0.0, 0.0, 0, 0.0, limit, np.array([[*task.start, config.start_speed_mps]]) if config.record else None)
    mission = Mission(task.goal, route, config.mission, task.goal_yaw)
    navigator = None
    if nav_cfg is not None:
        navigator = Navigator(mission, nav_cfg, vehicle)
        if plan_error is not None:
            navigator.ask_recovery(f"no route from the start ({plan_error})")
    goal = np.asarray(task.goal, dtype=np.float64)
    controller.reset()
    cycle = []
    n_steps = int(math.ceil(limit / dt))
    outcome = "timeout"
    steps = 0
    for _ in range(n_steps):
        x, y, th, v = plant.state()
        t_s = steps * dt
        t0 = time.perf_counter()
        if config.perception == "oracle":
            lm = oracle_local_map(grid, np.array([x, y, th]), config.local_map)
        else:
            scan = simulate_scan(grid, np.array([x, y, th]), config.lidar, rng)
            lm = local_map_from_scan(scan.ranges_m, scan.angles_rad, config.local_map)
        if navigator is None:
            targets = mission.local_targets((x, y, th))
            result = controller.command(float(v), targets.goal_xy, lm, targets.path_xy)
            speed, steer = result.speed_command(float(v), vehicle, dt), result.steer_rad
        else:
            step = navigator.begin(t_s, (x, y, th), float(v))
            if step.mode in ("arrived", "stuck"):
                outcome = "success" if step.mode == "arrived" else "stuck"
                break
            if step.replan is not None and planner is not None:
                navigator.replace_route(_replan(planner, (x, y, th), goal_pose), t_s)
                controller.reset()
                step = navigator.begin(t_s, (x, y, th), float(v))
            speed, steer = _robot_command(step, navigator, controller, lm, (x, y, th), float(v), t_s)
        cycle.append(time.perf_counter() - t0)
        plant.step(dt, ActuatorInput(steer, speed_mps=speed, throttle_released=False))
        steps += 1
        if plant.collided:
            outcome = "collision"
            break
        if navigator is None:
            nx, ny, _, _ = plant.state()
            if _segment_point_distance(np.array([x, y]), np.array([nx, ny]), goal) <= config.goal_tolerance_m:
                outcome = "success"
                break
    traj = np.array(plant.trajectory)[:, 1:5] if config.record and plant.trajectory else None
    extra: dict[str, Any] = {} if navigator is None else {"recoveries": navigator.recoveries_total, "replans": navigator.replans,
                                          "events": [f"{t:.1f}s {e}" for t, e in navigator.events]}
    return EpisodeResult(outcome, steps * dt, plant.distance_m, steps, float(np.median(cycle) * 1000.0) if cycle else 0.0, limit, traj,
                         **extra)


def _first_route(planner, task: MapTask, goal_pose: tuple, route: np.ndarray | None) -> tuple[np.ndarray | None, str | None]:
    """The route from the start pose (the given one, or the planner's), and why there is none."""
    if route is not None or planner is None:
        return route, None
    from .planning import PlanningError

    try:
        return plan_car_route(planner, tuple(task.start), goal_pose), None
    except PlanningError as exc:
        return None, str(exc)


def _replan(planner, pose, goal_pose) -> np.ndarray | None:
    from .planning import PlanningError

    try:
        return plan_car_route(planner, tuple(float(v) for v in pose), goal_pose)
    except PlanningError:
        return None


def _robot_command(step, navigator: Navigator, controller: Controller, lm, pose, v: float, t_s: float) -> tuple[float, float]:
    """``(speed_mps, steer_rad)`` for one cycle of the robot's setting (see :func:`run_episode`)."""
    vehicle = controller.config.vehicle
    dt = controller.config.dt_s
    if step.mode == "stopping":
        return 0.0, 0.0
    if step.mode == "backup":
        table = FootprintTable(lm.costmap, lm.geometry, controller.config.cost.footprint)
        speed, steer, blocked = backup_command(step.backup, pose, table.occupancy, vehicle, navigator.config, dt)
        navigator.finish(step, backup_blocked=blocked, now_s=t_s)
        if blocked:
            controller.reset()
        return speed, steer
    targets = step.targets
    result = controller.command(v, targets.goal_xy, lm, targets.path_xy, goal_yaw_rad=targets.goal_yaw_error_rad)
    navigator.finish(step, result.collision_free_fraction, now_s=t_s)
    speed = result.speed_command(v, vehicle, dt)
    cap = step.speed_cap_mps
    cfg = navigator.config
    if result.collision_step is not None and cfg.collision_decel_mps2 > 0:
        # As the robot does: even the best plan collides, so slow to what can stop short of it.
        assert result.collision_ahead_m is not None  # a collision step
        cap = min(cap, stopping_speed(result.collision_ahead_m - cfg.collision_margin_m, cfg.collision_decel_mps2, cfg.collision_reaction_s))
    speed = min(max(speed, -cap), cap)
    return speed, result.steer_rad
