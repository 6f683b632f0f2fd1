"""One control cycle's computation, free of I/O: scan + poses -> local map -> controller -> command.

The scan is put into the robot frame through the LiDAR mounting transform, using the robot's
pose at the scan's mid time (interpolated between pose samples), and then into the current
robot frame, so the robot's motion during the revolution and since does not smear the map.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from cfu.controllers import Controller, ControllerConfig, ControlResult, controller_spec, make_controller, warm_up
from cfu.costs import FootprintTable
from cfu.inference import OnnxSampler, SessionInfo, load_sampler
from cfu.mission import route_blocked
from cfu.moving import MovingObstacles, predict_local
from cfu.navigator import approach_speed, backup_command, stopping_speed
from cfu.perception import LocalMap, build_local_map, rasterise_points, relative_pose, scan_points, transform_points
from cfu.samplers import cuniform_sampler

from .channels import ROLLOUTS_SHOWN
from .config import RobotConfig
from .estimation import StampedPose

__all__ = ["Planner", "PlanResult", "load_robot_sampler", "planning_mpc", "build_controller"]

log = logging.getLogger(__name__)
F32 = np.float32


def load_robot_sampler(config: RobotConfig, mpc: ControllerConfig | None = None) -> OnnxSampler:
    """The CFU sampler the configuration names (``model.path``, else the shipped graph for the
    horizon), checked against its horizon, vehicle and local map (:func:`cfu.inference.load_sampler`)."""
    mpc = mpc or config.control.mpc
    spec = config.control.local_map
    return load_sampler(mpc.steps, mpc.vehicle, config.model.session, path=config.model.path or None,
                        map_size=spec.size_cells, map_resolution_m=spec.resolution_m)


def plugin_sampler(name: str, vehicle):
    """The initialiser sampler ``name`` from a ``cfu.samplers`` entry point (``f(vehicle) -> sampler``)."""
    from cfu.plugins import PluginError, plugins

    factory = plugins("cfu.samplers").get(name)
    if factory is None:
        raise ValueError(f"no sampler {name!r}: built-in are 'cfu' and 'c-uniform'; others come from cfu.samplers entry points")
    if isinstance(factory, PluginError):
        raise ValueError(str(factory))
    return cast(Callable[[Any], Any], factory)(vehicle)  # an entry point's object: a sampler factory


def planning_mpc(config: RobotConfig) -> ControllerConfig:
    """The controller's settings as the robot plans with them: within the safety layer's steering
    rate when ``control.plan_steer_rate`` (the lower of it and ``mpc.max_steer_rate_radps``)."""
    mpc = config.control.mpc
    if not config.control.plan_steer_rate:
        return mpc
    rate = config.safety.max_steer_rate_radps
    if mpc.max_steer_rate_radps is not None:
        rate = min(rate, mpc.max_steer_rate_radps)
    return dataclasses.replace(mpc, max_steer_rate_radps=rate)


def build_controller(config: RobotConfig) -> tuple[Controller, SessionInfo | None]:
    """The configured controller with the sampler it needs. The CFU sampler's model is checked
    against the configuration (metadata, inputs and outputs): a mismatch raises
    :class:`cfu.inference.ModelMismatch` naming what differs; a missing file FileNotFoundError
    (listing the graphs that are shipped)."""
    name = config.control.controller
    mpc = planning_mpc(config)
    spec = controller_spec(name)
    session: SessionInfo | None = None
    samplers: dict[str, Any] = {}  # an OnnxSampler, a PolicySampler or a plugin's
    if spec.initialiser == "cfu":
        samplers["cfu"] = load_robot_sampler(config, mpc)
        session = samplers["cfu"].info
    elif spec.initialiser == "c-uniform":
        samplers["c-uniform"] = cuniform_sampler(mpc.vehicle)
    elif spec.initialiser is not None:
        samplers[spec.initialiser] = plugin_sampler(spec.initialiser, mpc.vehicle)
    # Compile (or load from numba's cache) the rollout, cost and update kernels now, not in the first cycle.
    log.info("control kernels: %s", warm_up(mpc))
    return make_controller(name, mpc, samplers, seed=config.control.seed), session


#: The speed floor's margin above the actuator's slowest drivable speed (so that rounding in the
#: ERPM conversion never lands just below the VESC's minimum ERPM).
DRIVE_FLOOR_MARGIN = 1.02
#: Where ``v + a dt`` falls below the actuator's slowest speed, the plan over this lookahead [s]
#: tells "keep moving slowly" (drive at the floor) from "stop" (brake): its rollout's speeds where
#: they may fall below the floor, else its accelerations.
FLOOR_LOOKAHEAD_S = 1.0
#: The hysteresis of that decision, as fractions of the floor: a stopped robot drives off when the
#: rollout's mean speed over the lookahead reaches ``FLOOR_START``; a moving one (|v| at least
#: half the floor) keeps going at the floor until that mean falls below ``FLOOR_KEEP``.
FLOOR_START = 1.0
FLOOR_KEEP = 0.5


def floor_command(target_mps: float, speed_mps: float, planned_mps: np.ndarray, floor_mps: float,
                  drive_mps: float) -> float:
    """The speed to command to an actuator that brakes any |speed| below ``floor_mps`` (the VESC's
    minimum ERPM): ``target_mps`` (the plan's ``v + a dt``) where |target| reaches ``drive_mps``
    (the floor with its margin); otherwise ``drive_mps``, in the rollout's direction, where the
    plan's rollout keeps moving (``planned_mps``: its speeds over :data:`FLOOR_LOOKAHEAD_S`), and 0
    (a brake) where it stops. ``speed_mps``, the measured speed, picks the threshold
    (:data:`FLOOR_START` stopped, :data:`FLOOR_KEEP` moving), so neither a slow plan nor MPPI's
    noise in ``a`` alternates a brake and the floor."""
    if abs(target_mps) >= drive_mps:
        return target_mps
    need = (FLOOR_KEEP if abs(speed_mps) >= 0.5 * floor_mps else FLOOR_START) * floor_mps
    mean = float(np.mean(planned_mps)) if len(planned_mps) else 0.0
    if mean >= need:
        return drive_mps
    if mean <= -need:
        return -drive_mps
    return 0.0


@dataclass
class PlanResult:
    steer_rad: float
    speed_mps: float  # target speed for the actuator: v + a * dt (speeding up: at least what it drives), capped for the goal and a collision ahead
    accel_mps2: float
    local_map: LocalMap | None
    control: ControlResult | None
    seconds: dict
    critics: dict
    route_blocked: bool = False
    collision_ahead_m: float | None = None  # the executed plan collides this far ahead (None: it does not)
    stop_speed_mps: float | None = None  # the highest speed that can still stop short of it
    collision_free_fraction: float | None = None  # of the refinement's samples (None: a backup, no samples)
    backup_blocked: bool = False  # a backup cycle found the reverse path occupied (speed 0)
    # For the viewers (onboard.channels), small enough to come back from a plan process: the
    # thinned sampled rollouts (n, T + 1, 2) [m] and their costs (n,), cheapest first
    # (ControlResult.thinned), and the executed plan's states (T + 1, 4); robot frame. Replay never reads them.
    rollouts_xy: np.ndarray | None = None
    rollout_costs: np.ndarray | None = None
    plan_states: np.ndarray | None = None


class Planner:
    def __init__(self, config: RobotConfig, controller: Controller):
        self.config = config
        self.controller = controller
        m = config.lidar.mount
        self.mount = np.array([m.x_m, m.y_m, m.yaw_rad])

    def local_map(self, ranges_m: np.ndarray, angles_rad: np.ndarray, at_scan: StampedPose, now_pose: StampedPose) -> LocalMap:
        """Local map in the robot frame at ``now_pose`` from a scan taken at pose ``at_scan``
        (the robot's pose at the scan's mid time, :meth:`PoseBuffer.at`)."""
        lid = self.config.lidar
        pts = scan_points(ranges_m, angles_rad, lid.min_range_m, lid.max_range_m)
        pts = transform_points(pts, self.mount)  # sensor -> robot at scan time
        rel = relative_pose(np.array([now_pose.x_m, now_pose.y_m, now_pose.yaw_rad]), np.array([at_scan.x_m, at_scan.y_m, at_scan.yaw_rad]))
        pts = transform_points(pts, rel)  # robot at scan time -> robot now
        spec = self.config.control.local_map
        return build_local_map(rasterise_points(pts, spec), spec)

    def compute(self, inputs) -> PlanResult:
        """Perception and the controller for one cycle's snapshot (:class:`onboard.core.CycleInputs`)."""
        t0 = time.perf_counter()
        scan = inputs.scan
        lm = self.local_map(scan.ranges_m, scan.angles_rad, inputs.at_scan, inputs.pose)
        t1 = time.perf_counter()
        nav = inputs.nav
        if nav is not None and nav.mode == "backup":
            result = self.backup(lm, inputs)
        else:
            cap = None if nav is None else nav.speed_cap_mps
            mpc = self.config.control.mpc
            p = inputs.pose
            moving = predict_local(getattr(inputs, "tracks", None), (p.x_m, p.y_m, p.yaw_rad), mpc.steps, mpc.dt_s, mpc.prediction)
            result = self.plan(lm, inputs.speed_mps, inputs.goal_xy, inputs.path_xy, inputs.budget, inputs.remaining_m, inputs.steer_rad, cap,
                               inputs.goal_yaw_rad, moving)
        # The planner's own time, by part (the cycle record's ``parts_ms``): what the compute cost,
        # against which the cycle's wall time (``compute_ms``) shows the waiting.
        result.seconds.update(local_map=t1 - t0, planner=time.perf_counter() - t0)
        return result

    def backup(self, local_map: LocalMap, inputs) -> PlanResult:
        """One cycle of a recovery's backup (:func:`cfu.navigator.backup_command`): reverse along
        the trail or on an arc, checked against the local map's footprint occupancy."""
        t0 = time.perf_counter()
        ctl = self.config.control
        table = FootprintTable(local_map.costmap, local_map.geometry, ctl.mpc.cost.footprint)
        p = inputs.pose
        nav_cfg = ctl.navigator
        speed, steer, blocked = backup_command(inputs.nav.backup, (p.x_m, p.y_m, p.yaw_rad), table.occupancy, ctl.mpc.vehicle, nav_cfg,
                                               ctl.mpc.dt_s)
        floor = self.config.drive_floor_mps
        if floor is not None and speed < 0.0:
            speed = min(speed, -DRIVE_FLOOR_MARGIN * floor)
        return PlanResult(steer, speed, 0.0, local_map, None, {"plan": time.perf_counter() - t0}, {}, backup_blocked=blocked)

    def reset(self) -> None:
        """Forget the previous plan (a new goal or route, a new budget)."""
        self.controller.reset()

    def close(self) -> None:
        """Release the controller's background threads (its prefetched random draws; a
        :class:`onboard.planproc.PlanProcess` stops its process instead)."""
        close = getattr(self.controller, "close", None)
        if close is not None:
            close()

    def cpu_time_s(self) -> float:
        """CPU time used outside this process: none (a :class:`onboard.planproc.PlanProcess` has its own)."""
        return 0.0

    def plan(self, local_map: LocalMap, speed_mps: float, goal_xy: np.ndarray, path_xy: np.ndarray | None = None,
             budget: int | None = None, remaining_m: float | None = None, steer_rad: float | None = None,
             speed_cap_mps: float | None = None, goal_yaw_rad: float | None = None, moving: MovingObstacles | None = None) -> PlanResult:
        """The controller's command for a goal (and route) in the robot frame.

        ``remaining_m``: the distance left to the mission's goal (along the route); near it the
        speed is capped at ``sqrt(2 a d)`` so the robot can stop there (the rollouts do not stop).
        If the executed plan's own rollout collides, the speed is capped so that the robot can still
        stop short of that collision (:func:`stopping_speed`; the core brakes if it is already faster).
        ``steer_rad``: the steering last sent, where a planned steering rate limit starts.
        ``speed_cap_mps``: the navigator's limit on |speed| this cycle (None: none).
        ``goal_yaw_rad``: the goal's heading in the robot frame (the ``goal_angle`` critic; None: any).
        ``moving``: the moving obstacles' predictions in the robot frame (the ``dynamic_obstacle`` critic).
        """
        t0 = time.perf_counter()
        res = self.controller.command(float(speed_mps), np.asarray(goal_xy, F32), local_map, path_xy, budget, steer_rad, goal_yaw_rad,
                                      moving, self.config.control.local_map)
        dt = self.config.period_s
        ctl = self.config.control
        vehicle = ctl.mpc.vehicle
        # Below 0 only where the controller's vehicle may reverse (the safety layer limits it again).
        target = float(np.clip(speed_mps + res.accel_mps2 * dt, min(vehicle.min_speed_mps, 0.0), vehicle.max_speed_mps))
        # The actuator brakes below its slowest speed: from a standstill v + a dt is a few cm/s (a
        # robot stopped facing a wall never moved again), and near the floor v + a dt dithers with
        # MPPI's noise in a (at a 0.5 m/s cap it alternated 0 and 0.23 m/s). Which plans want to go
        # on slowly and which to stop depends on what the rollouts can show:
        floor = self.config.drive_floor_mps
        drive = None if floor is None else DRIVE_FLOOR_MARGIN * floor
        n = max(1, int(round(FLOOR_LOOKAHEAD_S / dt)))
        if vehicle.min_speed_mps >= vehicle.max_speed_mps and target >= 0.0:
            # Planning floor = cap (the default 0.5 m/s floor under a 0.5 m/s cap): every rollout
            # drives the cap, a is noise, and the speed planned is the cap.
            target = vehicle.max_speed_mps
        elif drive is not None and vehicle.min_speed_mps < drive:
            # Rollouts that may slow below the floor (min_speed_mps <= 0): the rollout over the next
            # second tells going on (at the floor) from stopping (0), with hysteresis.
            assert floor is not None  # drive is
            target = floor_command(target, speed_mps, res.best_states[1 : n + 1, 3], floor, drive)
        elif drive is not None and float(np.mean(res.nominal[:n, 0])) > 0.0:
            # A planning floor above the actuator's: the rollouts never slow below it, so only the
            # accelerations say "slower". A plan that speeds up over the next second gets at least
            # the floor (its first a alone flipped sign at drive-off: 0.23 m/s, brake, 0.23); one
            # that slows down keeps v + a dt, braked below the floor (MPPI's way to say "stop").
            target = max(target, drive)
        # The goal and collision caps below may still command slower (braked).
        left = float(np.hypot(*goal_xy)) if remaining_m is None else remaining_m
        cap = approach_speed(left, ctl.goal_tolerance_m, ctl.goal_approach_decel_mps2)
        if speed_cap_mps is not None:
            cap = min(cap, speed_cap_mps)
        target = min(max(target, -cap), cap)
        ahead = stop_speed = None
        if res.collision_step is not None:
            ahead = res.collision_ahead_m
            assert ahead is not None  # a collision step
            if ctl.collision_approach_decel_mps2 > 0.0:
                stop_speed = stopping_speed(ahead - ctl.collision_margin_m, ctl.collision_approach_decel_mps2, ctl.collision_reaction_s)
                target = min(target, stop_speed)
        blocked = False
        if path_xy is not None:
            assert res.cost is not None  # Controller.command always returns its cycle's critics
            blocked = route_blocked(path_xy, res.cost.footprint.occupancy, ctl.mission)
        seconds = {**res.seconds, "plan": time.perf_counter() - t0}
        if not math.isfinite(res.steer_rad) or not math.isfinite(target):
            log.error("controller returned a non-finite command (%s, %s)", res.steer_rad, target)
        thinned = res.thinned(ROLLOUTS_SHOWN)
        return PlanResult(res.steer_rad, target, res.accel_mps2, local_map, res, seconds, res.critics, blocked, ahead, stop_speed,
                          res.collision_free_fraction, rollouts_xy=None if thinned is None else thinned[0],
                          rollout_costs=None if thinned is None else thinned[1], plan_states=np.ascontiguousarray(res.best_states, F32))
