"""The steppable control core: the runtime's per-cycle logic, free of I/O and of the clock.

Every input arrives with its time: :meth:`ControlCore.on_scan`, :meth:`ControlCore.on_pose`,
:meth:`ControlCore.on_telemetry` (from the drivers) and a cycle is three calls with the time
passed in:

1. :meth:`ControlCore.begin` ``(now_s)``: the inputs' content and age are checked by the safety
   layer (stale, implausible or missing data -> brake, hold the steering, latch a named fault);
   if a plan can be made, a snapshot of its inputs is returned;
2. :meth:`ControlCore.compute` ``(inputs)``: perception (motion-compensated scan -> local map) and
   the controller at this cycle's budget K. Pure with respect to the core's state (it may run in
   a worker thread while the drivers keep delivering data, and in a planner process of its own:
   :mod:`onboard.planproc`);
3. :meth:`ControlCore.finish` ``(inputs, result, done_s)``: the overload policy sees how long the
   compute took (``done_s - now_s``), the command is guarded (range, rate, NaN) and returned with
   the cycle's record for the run log.

:meth:`ControlCore.step` runs the three in one go for a caller that owns time: the lockstep
simulation (``onboard.lockstep``) and the tests, which pass simulated times and a modelled
compute duration. The asyncio runtime (``onboard.runtime``) passes the monotonic clock. Both
drive the same core, so what the tests check in virtual time is what runs on the robot.

**Overload policy** (:class:`BudgetGovernor`): the core measures its own compute time. Above
``shrink_above`` of the period it shrinks the budget K towards ``min_budget`` (in proportion to
the excess); after ``grow_after_cycles`` calm cycles below ``grow_below`` it grows K back to the
configured budget. It logs each change and reports it in the STATUS line and the run summary. A
plan that took longer than ``max_latency_periods`` is not executed (the cycle brakes). At the
floor, ``overload_after_cycles`` overruns (plans longer than the period) among the last twice as
many cycles are a compute overload (a throttled computer alternates late and on-time plans, and a
strict run of overruns would never come). An overload brakes while it lasts (:class:`OverloadEpisodes`):
the plans go on at the floor, and once ``recover_after_cycles`` of them in a row fit the period the
robot drives on by itself. It latches the ``compute overload`` fault, for a person to re-arm, when
one episode lasts ``latch_after_s`` or ``latch_after_episodes`` begin within ``episode_window_s``:
a burst of another process costs a stop, a computer that cannot keep up costs the mission. Sensor
staleness is judged when the plan starts, on the data the plan uses, against the sensors'
``stale_after_s``: a slow computer is reported as a slow computer, never as a dead LiDAR.

**Held ticks** (``hold_late_plans``): a tick that comes while the plan is still computing gets
:meth:`ControlCore.hold`, the last executed plan's steering where that plan has it at that time,
at no more than the speed last commanded (or a brake), so the actuator hears from the loop every
period while a plan runs late. Without it one plan of 1.5 periods after an on-time one left the
actuator silent for 0.23 s, past the deadman's limit.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from cfu.mission import Mission
from cfu.navigator import Navigator, NavStep
from cfu.perception import LocalMap, compose_pose, scan_points, transform_points

from .config import RobotConfig
from .estimation import PoseBuffer, SpeedEstimator, StampedPose
from .odometry import PoseWheelCheck, WheelOdometry
from .planner import Planner, PlanResult
from .plausibility import LidarPlausibility, PosePlausibility
from .safety import Command, SafetySupervisor
from .scancheck import ScanMotionCheck
from .separation import SeparationLimit, SeparationMonitor

if TYPE_CHECKING:
    from cfu.tracking import Tracker
    from drivers.rplidar.scan import LidarScan

__all__ = ["BudgetGovernor", "OverloadEpisodes", "CycleInputs", "CycleOutput", "ControlCore", "LidarPlausibility", "PosePlausibility"]

log = logging.getLogger(__name__)

#: A measured speed this much above the speed that can still stop short of the plan's collision brakes
#: (below it the plan's capped speed command is enough; the margin keeps speed noise from braking).
STOP_SPEED_TOLERANCE_MPS = 0.05
#: Below this measured |speed| the robot counts as at rest (the separation monitor's start rule;
#: the crowd evaluation's "robot moving" is above it too).
AT_REST_MPS = 0.1


class BudgetGovernor:
    """The anytime budget: K follows the compute time (see the module docstring)."""

    def __init__(self, config, max_budget: int, quantum: int = 2):
        self.config = config
        self.max_budget = int(max_budget)
        self.min_budget = int(min(config.min_budget, max_budget))
        self.quantum = quantum
        self.budget = self.max_budget
        self._calm = 0
        # The last 2 * overload_after_cycles cycles: overran the period at the floor, or not.
        self._floor_overruns: deque[bool] = deque(maxlen=2 * config.overload_after_cycles)
        self.changes = 0
        self.lowest = self.max_budget
        self.cycles_degraded = 0

    @property
    def degraded(self) -> bool:
        return self.budget < self.max_budget

    def _set(self, k: float) -> str | None:
        k = int(min(max(k, self.min_budget), self.max_budget))
        k -= k % self.quantum
        k = max(k, self.min_budget)
        if k == self.budget:
            return None
        old, self.budget = self.budget, k
        self.changes += 1
        self.lowest = min(self.lowest, k)
        return f"budget {old} -> {k}"

    def calibrate(self, compute_s_at_max: float, period_s: float) -> str:
        """The starting budget from a measured plan at the full budget (start-up warm-up): as
        large as fits ``target_utilisation`` of the period, so the first real cycles are on time."""
        u = compute_s_at_max / period_s
        self.budget = self.max_budget
        if u > self.config.shrink_above:
            self._set(self.max_budget * self.config.target_utilisation / u)
        self.lowest = self.budget
        return f"warm-up plan at K = {self.max_budget} took {1000 * compute_s_at_max:.0f} ms: starting at K = {self.budget}"

    def observe(self, compute_s: float, period_s: float) -> tuple[str | None, bool]:
        """Account one cycle's compute time; returns (a message if K changed, whether the compute
        overran the period at the floor in ``overload_after_cycles`` of the last twice as many cycles)."""
        c = self.config
        u = compute_s / period_s
        if self.degraded:
            self.cycles_degraded += 1
        msg = None
        if u > c.shrink_above:
            self._calm = 0
            msg = self._set(self.budget * max(0.25, c.target_utilisation / u))
        elif u < c.grow_below:
            self._calm += 1
            if self._calm >= c.grow_after_cycles:
                self._calm = 0
                msg = self._set(self.budget * c.grow_factor)
        else:
            self._calm = 0
        overrun = self.budget <= self.min_budget and u > 1.0
        self._floor_overruns.append(overrun)
        # Only an overrunning cycle reports: once the compute keeps up, nothing re-latches.
        return msg, overrun and sum(self._floor_overruns) >= c.overload_after_cycles

    def summary(self) -> dict:
        return {"budget": self.budget, "max_budget": self.max_budget, "min_budget": self.min_budget, "lowest": self.lowest,
                "changes": self.changes, "cycles_degraded": self.cycles_degraded}


class OverloadEpisodes:
    """When a compute overload only brakes while it lasts, and when it latches for a person (see
    the module docstring). :meth:`observe` takes each plan's verdict from :class:`BudgetGovernor`."""

    def __init__(self, config) -> None:
        self.config = config
        self.since_s: float | None = None  # the current episode's start (None: no overload now)
        self._calm = 0
        self._starts: deque[float] = deque()
        self.episodes = 0
        self.braked_s = 0.0  # total time in episodes that ended

    @property
    def active(self) -> bool:
        return self.since_s is not None

    def observe(self, now_s: float, overloaded: bool, fits_period: bool) -> bool:
        """Account one plan at ``now_s``; returns whether the overload must latch for a person."""
        c = self.config
        if overloaded:
            self._calm = 0
            if self.since_s is None:
                self.since_s = now_s
                self.episodes += 1
                self._starts.append(now_s)
                log.warning("compute overload: braking while it lasts (episode %d)", self.episodes)
        elif self.since_s is not None:
            self._calm = self._calm + 1 if fits_period else 0
            if self._calm >= c.recover_after_cycles:
                log.warning("compute overload over after %.1f s: %d plans in a row fit the period", now_s - self.since_s, self._calm)
                self.braked_s += now_s - self.since_s
                self.since_s, self._calm = None, 0
        while self._starts and now_s - self._starts[0] > c.episode_window_s:
            self._starts.popleft()
        if self.since_s is None:
            return False
        return now_s - self.since_s >= c.latch_after_s or len(self._starts) >= c.latch_after_episodes

    def summary(self) -> dict:
        return {"episodes": self.episodes, "braked_s": round(self.braked_s, 3), "active": self.active}


@dataclass
class CycleInputs:
    """A snapshot of what one plan uses (taken by :meth:`ControlCore.begin`)."""

    now_s: float
    scan: LidarScan
    pose: StampedPose
    at_scan: StampedPose
    speed_mps: float
    goal_xy: np.ndarray
    path_xy: np.ndarray | None
    remaining_m: float
    budget: int
    record: dict
    steer_rad: float = 0.0  # the steering last sent, where the plan's steering rate limit starts
    nav: NavStep | None = None  # the navigator's decision: drive (with a speed cap) or back up
    goal_yaw_rad: float | None = None  # the goal's heading in the robot frame (None: any heading)
    tracks: np.ndarray | None = None  # the moving tracks (M, 7) at now_s, map frame (cfu.moving.TRACK_COLUMNS)


@dataclass
class CycleOutput:
    command: Command
    record: dict
    result: PlanResult | None = None
    arrived: bool = False
    scan: object = None  # the scan the plan used (the run log keeps every one of them)


@dataclass
class _Counters:
    cycles: int = 0
    plans: int = 0
    late_plans: int = 0
    held_ticks: int = 0  # ticks that came while a plan was still computing (ControlCore.hold)
    collision_caps: int = 0  # plans whose own rollout collided: speed capped to stop short of it
    collision_brakes: int = 0  # ... and the robot was already too fast for that: braked
    separation_stops: int = 0  # cycles braked by the speed and separation monitor (a person too close)
    separation_caps: int = 0  # commands it slowed down
    overload_brakes: int = 0  # cycles braked by a compute overload while it lasted (OverloadEpisodes)
    failed_cycles: int = 0
    consecutive_failures: int = 0
    faults: dict = field(default_factory=dict)


def _obstacles_in_pose_frame(local_map, pose: StampedPose) -> np.ndarray:
    """The local map's obstacle cells as points in the pose (map) frame."""

    if local_map is None:
        return np.zeros((0, 2), np.float32)
    r, c = np.nonzero(local_map.occupancy)
    pts = local_map.geometry.pixel_to_world(r, c).astype(np.float32)
    return transform_points(pts, np.array([pose.x_m, pose.y_m, pose.yaw_rad]))


def _prior_map(name: str, cell_size_m: float):
    """The robot's map (``control.map``) for the tracker: returns on it are structure, never people."""
    if not name:
        return None
    from pathlib import Path

    from cfu.maps import load_map

    path = Path(name)
    if not path.is_absolute() and not path.exists():
        path = Path(__file__).resolve().parents[1] / name
    try:
        return load_map(path, cell_size_m or None)[0]
    except (OSError, ValueError) as exc:
        log.warning("control.map %s: %s; people are tracked without it", name, exc)
        return None


class ControlCore:
    """See the module docstring. ``controller`` is built by :func:`onboard.planner.build_controller`."""

    def __init__(self, config: RobotConfig, controller, mission: Mission | None = None, arm_on_start: bool | None = None,
                 planner=None):
        self.config = config
        # The computation (perception + controller): in-process, or a :class:`onboard.planproc.PlanProcess`
        # (``control.plan_process``; then ``controller`` is not used and may be None).
        self.planner = planner if planner is not None else Planner(config, controller)
        ctl = config.control
        mpc = ctl.mpc
        self.mission: Mission | None = None
        self.navigator: Navigator | None = None
        self._nav_config = dataclasses.replace(ctl.navigator, goal_xy_tolerance_m=ctl.goal_tolerance_m)
        self._set_navigator(mission)
        self.safety = SafetySupervisor(
            max_steer_rad=mpc.vehicle.max_steer_rad,
            max_speed_mps=mpc.vehicle.max_speed_mps,
            max_steer_rate_radps=config.safety.max_steer_rate_radps,
            max_speed_step_mps=config.safety.max_speed_step_mps,
            period_s=config.period_s,
            stale_after_s={"lidar": config.lidar.stale_after_s, "pose": config.pose.stale_after_s},
            auto_rearm=config.safety.auto_rearm,
            arm_on_start=config.safety.arm_on_start if arm_on_start is None else arm_on_start,
            max_reverse_speed_mps=config.safety.max_reverse_speed_mps,
            direction_change_below_mps=config.safety.direction_change_below_mps,
            rearm_hold_s=config.safety.rearm_hold_s,
        )
        self.governor = BudgetGovernor(ctl.overload, mpc.budget)
        self.overload = OverloadEpisodes(ctl.overload)
        self.poses = PoseBuffer(config.pose.buffer_s)
        self.speed = SpeedEstimator(config.pose.speed_filter_tau_s)
        lid = config.lidar
        self.lidar_check = LidarPlausibility(lid.min_valid_fraction, lid.frozen_after_scans, lid.frozen_motion_m, lid.min_range_m, lid.max_range_m)
        m = lid.mount
        self.scan_motion_check = ScanMotionCheck(
            (m.x_m, m.y_m, m.yaw_rad), lid.min_range_m, lid.max_range_m, lid.motion_tol_m, lid.motion_gain_fraction, lid.motion_alt_shift_m,
            lid.motion_alt_yaw_rad, lid.lost_fraction, lid.lost_min_deg, lid.wall_lost_margin_m, lid.stale_after_s,
            lid.motion_time_tol_s) if lid.motion_check else None
        ps = config.pose
        self.pose_check = PosePlausibility(mpc.vehicle.max_speed_mps, ps.jump_speed_margin, ps.jump_margin_m, ps.relock_after_poses,
                                           ps.jump_window_s)
        # The wheels (VESC STATUS) and the steering sent against the pose source (onboard.odometry).
        self.odometry = WheelOdometry(mpc.vehicle.wheelbase_m, 2.0 * ps.wheels_window_s + 0.5, ps.wheels_max_gap_s)
        self.wheel_check = PoseWheelCheck(ps.wheels_window_s, ps.wheels_abs_m, ps.wheels_fraction, ps.wheels_accel_mps2) if ps.wheels_check else None
        self._pose_resync = False  # poses were refused by the wheel check: the next accepted one starts the buffers again
        self.scan: LidarScan | None = None
        self.counters = _Counters()
        self.arrived = False
        self.path_length_m = 0.0
        self._last_xy: tuple[float, float] | None = None
        self._replan: tuple | None = None  # (pose (x, y, yaw), obstacle points (N, 2)) in the pose frame
        self._last_replan_s = -math.inf
        self.replans = 0
        self._executed: tuple[float, PlanResult, Command] | None = None  # the last plan sent: (its time, result, command)
        self._last_local_map: LocalMap | None = None  # the last plan's, for the obstacles of a navigator's re-plan
        self._now_s = 0.0  # the last cycle's time (re-plans arrive between cycles)
        # People: the tracker sees what moves in the scans; the separation monitor limits the
        # speed near them, whatever the planner does (onboard.separation).
        self.tracker: Tracker | None = None
        if ctl.tracker.enabled:
            from cfu.tracking import Tracker

            self.tracker = Tracker(ctl.tracker, prior=_prior_map(ctl.map, ctl.map_cell_size_m))
        sep = config.safety.separation
        self.separation = SeparationMonitor(sep, mpc.cost.footprint) if sep.enabled and self.tracker is not None else None
        m = config.lidar.mount
        self._mount = np.array([m.x_m, m.y_m, m.yaw_rad])

    # -- inputs --------------------------------------------------------------------------------------

    def on_scan(self, scan) -> None:
        """A complete revolution from the LiDAR driver (``stamp_s`` on the core's clock)."""
        fault = self.lidar_check.check(scan.ranges_m, self.poses.latest)
        if not fault and self.scan_motion_check is not None:
            mid_s = scan.stamp_s - 0.5 * scan.duration_s
            people = None if self.tracker is None else self.tracker.every(mid_s)
            fault = self.scan_motion_check.check(scan.ranges_m, scan.angles_rad, mid_s, scan.duration_s, self.poses.at, people)
            if fault and fault not in self.safety.faults:
                log.warning("%s: scan %d against the pose: %s", fault, scan.sequence, self.scan_motion_check.stats)
        if fault:
            self.safety.latch(fault)
            return  # an implausible scan is not used
        self.scan = scan
        if self.tracker is not None:
            self._track(scan)

    def _track(self, scan) -> None:
        """The scan's returns in the map frame (at the pose of its mid time) into the tracker."""
        at = self.poses.at(scan.stamp_s - 0.5 * scan.duration_s) or self.poses.latest
        if at is None:
            return
        lid = self.config.lidar
        sensor = compose_pose(np.array([at.x_m, at.y_m, at.yaw_rad]), self._mount)
        pts = transform_points(scan_points(scan.ranges_m, scan.angles_rad, lid.min_range_m, lid.max_range_m), sensor)
        assert self.tracker is not None  # called with a tracker only
        self.tracker.update(pts, scan.stamp_s, (float(sensor[0]), float(sensor[1])))

    def moving_tracks(self, now_s: float) -> np.ndarray | None:
        """The tracker's moving tracks predicted to ``now_s`` (None without a tracker)."""
        return None if self.tracker is None else self.tracker.moving(now_s)

    def on_pose(self, stamp_s: float, x_m: float, y_m: float, yaw_rad: float) -> bool:
        """A pose from the pose source; returns whether it was accepted."""
        if not all(map(math.isfinite, (stamp_s, x_m, y_m, yaw_rad))):
            self.safety.count("pose non-finite")
            return False
        pose = StampedPose(stamp_s, x_m, y_m, yaw_rad)
        accept, fault = self.pose_check.check(pose)
        if fault:
            self.safety.latch(fault)
        if not accept:
            return False
        if self.wheel_check is not None:
            agrees, mismatch = self.wheel_check.check(pose, self.odometry)
            if not agrees:
                assert mismatch is not None  # a refusal names its fault
                if mismatch not in self.safety.faults:
                    wc, last = self.wheel_check, self.odometry.latest
                    log.warning("%s: pose at %.3f s off the wheels by %.3f m (bound %.3f m; last STATUS %.3f s before it)", mismatch,
                                stamp_s, wc.last_error_m, wc.last_bound_m, math.nan if last is None else stamp_s - last.stamp_s)
                self.safety.latch(mismatch)
                self._pose_resync = True
                return False  # refused like a jump: the speed filter and the plans never see it
        if fault or self._pose_resync:  # re-locked at a new place, or used again after refusals: the speed filter and path length start again
            self._pose_resync = False
            self.poses = PoseBuffer(self.config.pose.buffer_s)
            self.speed = SpeedEstimator(self.config.pose.speed_filter_tau_s)
            self._last_xy = None
        self.poses.add(pose)
        self.speed.update_pose(pose)
        # Count displacement in steps of >= 2 cm so that pose noise does not add up.
        if self._last_xy is None:
            self._last_xy = (x_m, y_m)
        else:
            d = math.hypot(x_m - self._last_xy[0], y_m - self._last_xy[1])
            if d >= 0.02:
                self.path_length_m += d
                self._last_xy = (x_m, y_m)
        return True

    def on_telemetry(self, speed_mps: float, stamp_s: float) -> None:
        self.speed.update_telemetry(float(speed_mps), float(stamp_s))
        self.odometry.add(float(stamp_s), float(speed_mps), self.safety.last_steer_rad)  # the steering sent with it

    def warm_up_inputs(self, now_s: float) -> CycleInputs:
        """A plan's inputs on an empty scan at the full budget (for :meth:`calibrate`)."""
        from drivers.rplidar.scan import LidarScan

        n = 720
        scan = LidarScan(np.full(n, np.inf, np.float32), np.linspace(0, 2 * np.pi, n, endpoint=False, dtype=np.float32), now_s, 0.1, -1)
        pose = StampedPose(now_s, 0.0, 0.0, 0.0)
        return CycleInputs(now_s, scan, pose, pose, 1.0, np.array([3.0, 0.0], np.float32), None, 3.0, self.governor.max_budget, {})

    def calibrate(self, compute_s_at_max: float) -> str:
        """Set the starting budget from a warm-up plan's compute time (see :class:`BudgetGovernor`)."""
        msg = self.governor.calibrate(compute_s_at_max, self.config.period_s)
        self.planner.reset()
        log.info(msg)
        return msg

    def take_replan(self) -> tuple | None:
        """A pending re-plan request ``(pose, obstacle points (N, 2))`` (the route ahead is
        blocked), at most one per ``control.mission.replan_interval_s``; None if there is none."""
        req, self._replan = self._replan, None
        return req

    def replace_route(self, route_xy) -> None:
        """A re-planned route to the same goal (:meth:`take_replan`'s answer; None: nothing new
        blocks the route, keep it)."""
        if self.mission is not None and route_xy is not None:
            if self.navigator is not None:
                self.navigator.replace_route(route_xy, self._now_s)
            else:
                self.mission.replace_route(route_xy)
            self.replans += 1
            log.info("route re-planned (%d so far)", self.replans)

    def replan_failed(self, reason: str) -> None:
        """The re-plan found no route (the navigator backs up further after a backup into a dead end)."""
        log.warning("re-plan failed: %s", reason)
        if self.navigator is not None:
            self.navigator.replan_failed(self._now_s)

    def set_mission(self, mission: Mission | None) -> None:
        """A new goal or route (from the command socket); the controller forgets the old plan."""
        self._set_navigator(mission)
        self.arrived = False
        self.planner.reset()

    def _set_navigator(self, mission: Mission | None) -> None:
        self.mission = mission
        self.navigator = None if mission is None else Navigator(mission, self._nav_config, self.config.control.mpc.vehicle)

    def cancel(self) -> None:
        """No goal: brake and wait for one."""
        self._set_navigator(None)

    def on_fault(self, name: str) -> None:
        """A fault found outside the core (actuator health, deadman, ...)."""
        self.safety.latch(name)

    # -- one cycle -----------------------------------------------------------------------------------

    def begin(self, now_s: float) -> CycleInputs | CycleOutput:
        """Check the inputs at ``now_s``; a brake (:class:`CycleOutput`) or a plan's inputs."""
        self.counters.cycles += 1
        self._now_s = now_s
        scan, pose = self.scan, self.poses.latest
        stale = self._stale_sources(now_s)
        record = {"t": now_s, "stale": stale}
        if stale:
            return self._brake(record, "stale: " + ", ".join(stale))
        assert scan is not None and pose is not None  # neither is stale: both came in
        if self.mission is None or self.navigator is None:
            return self._brake(record, "no goal")
        speed = self.speed.estimate(now_s)
        # Not armed: the goal checker still runs, but a braked robot waiting for a person is not one making no progress.
        step = self.navigator.begin(now_s, (pose.x_m, pose.y_m, pose.yaw_rad), speed, held=not self.safety.armed,
                                    waiting=self.overload.active or (self.separation is not None and self.separation.waiting(now_s)),
                                    people_near=self.separation is not None and self.separation.last.gap_m <= self.config.safety.separation.people_near_m)
        if step.mode == "arrived":
            self.arrived = True
            return self._brake(record, "arrived", arrived=True)
        if step.mode == "held":
            return self._brake(record, self.safety.not_armed_reason())
        record.update(nav=step.mode)
        if step.mode == "stuck":
            self.safety.latch("stuck")
            return self._brake(record, step.reason)
        if step.mode == "stopping":
            return self._brake(record, step.reason)
        if step.replan is not None:
            record.update(replan=step.replan)
            if step.replan == "recovery":
                record.update(reset=True)  # after a backup the controller starts afresh (replay does the same)
                self.planner.reset()
            if self.mission.route is not None or self.config.control.map:
                self._replan = (pose, _obstacles_in_pose_frame(self._last_local_map, pose))
        at_scan = self.poses.at(scan.stamp_s - 0.5 * scan.duration_s) or pose
        tracks = self.moving_tracks(now_s)
        if tracks is not None and len(tracks):
            record.update(tracks=tracks.tolist())  # exact (float32 values): the replay predicts from them
        if self.separation is not None and step.mode == "drive":
            # The plan's rollouts drive no faster than the safety layer will let the command go
            # (the cap is checked again, with fresher tracks, when the command goes out).
            assert self.tracker is not None  # a separation monitor has one
            lim = self.separation.limit(now_s, (pose.x_m, pose.y_m, pose.yaw_rad), self.tracker.every(now_s), self.config.period_s,
                                        at_rest=abs(speed) <= AT_REST_MPS)
            if lim.forward_mps < step.speed_cap_mps:
                step = dataclasses.replace(step, speed_cap_mps=lim.forward_mps)
        record.update(budget=self.governor.budget, speed_cap=None if math.isinf(step.speed_cap_mps) else round(step.speed_cap_mps, 6))
        targets = step.targets
        if targets.goal_yaw_error_rad is not None:
            record.update(goal_yaw_local=round(targets.goal_yaw_error_rad, 6))
        return CycleInputs(now_s, scan, pose, at_scan, speed, targets.goal_xy, targets.path_xy,
                           targets.remaining_m, self.governor.budget, record, self.safety.last_steer_rad, step, targets.goal_yaw_error_rad,
                           tracks)

    def _stale_sources(self, now_s: float) -> list[str]:
        """The safety layer's age check of the latest scan and pose at ``now_s`` (latches the stale ones)."""
        scan, pose = self.scan, self.poses.latest
        return self.safety.update_sources(now_s, {"lidar": scan.stamp_s if scan else None, "pose": pose.stamp_s if pose else None})

    def compute(self, inputs: CycleInputs) -> PlanResult:
        """Perception and the controller for one snapshot (no core state is touched)."""
        return self.planner.compute(inputs)

    def finish(self, inputs: CycleInputs, result: PlanResult | BaseException, done_s: float) -> CycleOutput:
        """Judge the plan (overload policy, errors, guard) at ``done_s``; the command to send."""
        record = inputs.record
        period = self.config.period_s
        compute_s = done_s - inputs.now_s
        record["compute_ms"] = round(1000.0 * compute_s, 3)
        if isinstance(result, BaseException):
            c = self.counters
            c.failed_cycles += 1
            c.consecutive_failures += 1
            if c.consecutive_failures >= self.config.safety.max_failed_cycles:
                self.safety.latch("cycle errors")
            return self._brake(record, f"cycle error: {type(result).__name__}")
        self.counters.consecutive_failures = 0
        self._last_local_map = result.local_map
        if inputs.nav is not None and self.navigator is not None:
            self.navigator.finish(inputs.nav, result.collision_free_fraction, result.backup_blocked, done_s)
        msg, overloaded = self.governor.observe(compute_s, period)
        if msg:
            log.warning("compute took %.0f ms of a %.0f ms period: %s", 1000 * compute_s, 1000 * period, msg)
        overload_brake = ""
        if self.overload.observe(done_s, overloaded, compute_s <= period):
            self.safety.latch("compute overload")  # (again each cycle while it lasts: its cause is still there)
        elif self.overload.active:
            assert self.overload.since_s is not None  # active
            overload_brake = f"compute overload: braking while it lasts ({done_s - self.overload.since_s:.1f} s)"
        self.counters.plans += 1
        record.update(planned=[round(result.steer_rad, 6), round(result.speed_mps, 6)], speed=inputs.speed_mps,
                      plan_ms=round(1000 * result.seconds.get("plan", 0.0), 3),
                      parts_ms={name: round(1000 * v, 3) for name, v in result.seconds.items() if name != "plan"}, pose=[inputs.pose.x_m, inputs.pose.y_m, inputs.pose.yaw_rad],
                      pose_stamp_s=inputs.pose.stamp_s, pose_at_scan=[inputs.at_scan.x_m, inputs.at_scan.y_m, inputs.at_scan.yaw_rad],
                      scan_stamp_s=inputs.scan.stamp_s, scan_sequence=inputs.scan.sequence, goal_local=[float(v) for v in inputs.goal_xy],
                      path_local=None if inputs.path_xy is None else np.asarray(inputs.path_xy, np.float32).tolist(), remaining_m=inputs.remaining_m,
                      steer_last=inputs.steer_rad, critics=result.critics)
        if result.collision_ahead_m is not None:
            record["collision_ahead_m"] = round(result.collision_ahead_m, 3)
            self.counters.collision_caps += result.stop_speed_mps is not None
        if result.route_blocked:
            record["route_blocked"] = True
            if self.mission is not None and self.mission.route is not None and done_s - self._last_replan_s >= self.config.control.mission.replan_interval_s:
                self._last_replan_s = done_s
                self._replan = (inputs.pose, _obstacles_in_pose_frame(result.local_map, inputs.pose))
        if compute_s > self.config.control.overload.max_latency_periods * period:
            self.counters.late_plans += 1
            return self._brake(record, f"late plan ({1000 * compute_s:.0f} ms)", result=result)
        if overload_brake:
            self.counters.overload_brakes += 1
            return self._brake(record, overload_brake, result=result)
        if result.stop_speed_mps is not None and inputs.speed_mps > result.stop_speed_mps + STOP_SPEED_TOLERANCE_MPS:
            # Even the best plan hits something, and too close to slow down gently: brake now.
            self.counters.collision_brakes += 1
            return self._brake(record, f"collision ahead ({result.collision_ahead_m:.2f} m)", result=result)
        speed, stop = self._separate(done_s, result.speed_mps, inputs.speed_mps, record)
        if stop:
            return self._brake(record, stop, result=result)
        cmd = self.safety.guard(result.steer_rad, speed, inputs.speed_mps)
        self._executed = (inputs.now_s, result, cmd) if not cmd.brake else None
        return CycleOutput(cmd, self._finish_record(record, cmd), result, scan=inputs.scan)

    def _separate(self, now_s: float, speed_mps: float, measured_mps: float, record: dict) -> tuple[float, str]:
        """The speed and separation monitor on a command about to go out at ``now_s``: the speed
        capped to its limit, and a brake reason ("" for none) when a person is inside the
        protective separation distance, or the robot is already faster than the limit allows."""
        if self.separation is None:
            return speed_mps, ""
        pose = self.poses.latest
        assert pose is not None and self.tracker is not None  # a cycle has a pose; a monitor, a tracker
        lim: SeparationLimit = self.separation.limit(now_s, (pose.x_m, pose.y_m, pose.yaw_rad), self.tracker.every(now_s), self.config.period_s,
                                                     at_rest=abs(measured_mps) <= AT_REST_MPS)
        c = self.counters
        if lim.stop:  # (also while the stop holds after the person's track is gone: clear for resume_after_s first)
            c.separation_stops += 1
            record.update(separation={"gap_m": round(min(lim.gap_m, 99.0), 3), "stop": True})
            return 0.0, lim.reason
        if math.isinf(lim.gap_m):
            return speed_mps, ""
        record.update(separation={"gap_m": round(lim.gap_m, 3), "forward_mps": round(min(lim.forward_mps, 99.0), 3),
                                  "reverse_mps": round(min(lim.reverse_mps, 99.0), 3), "stop": False})
        if abs(measured_mps) > lim.for_speed(measured_mps) + STOP_SPEED_TOLERANCE_MPS:
            c.separation_stops += 1
            return 0.0, f"person {lim.gap_m:.2f} m away: {abs(measured_mps):.2f} m/s is too fast to stop short (protective separation)"
        cap = lim.for_speed(speed_mps)
        if abs(speed_mps) > cap:
            c.separation_caps += 1
            speed_mps = math.copysign(cap, speed_mps)
        return speed_mps, ""

    def hold(self, now_s: float, inputs: CycleInputs) -> CycleOutput:
        """The command for a tick at ``now_s`` that comes while the plan of ``inputs`` is still
        computing: the last executed plan's nominal steering at its step for ``now_s`` (one step
        per ``mpc.dt_s`` since that plan's inputs), at no more than the speed last commanded (the actuator would otherwise
        keep executing the last command until its own timeout, and then brake). A brake instead
        if the last cycle braked, a source is stale, the safety layer is not armed, or the running
        plan is already ``max_latency_periods`` late (it will be dropped when it comes)."""
        self.counters.held_ticks += 1
        stale = self._stale_sources(now_s)
        record = {"t": now_s, "held": True, "plan_t": inputs.now_s, "stale": stale}
        if stale:
            return self._brake(record, "stale: " + ", ".join(stale))
        if not self.safety.armed:
            return self._brake(record, self.safety.not_armed_reason())
        if self.overload.active:
            return self._brake(record, "compute overload: braking while it lasts")
        period = self.config.period_s
        if now_s - inputs.now_s >= self.config.control.overload.max_latency_periods * period - 1e-9:
            return self._brake(record, f"late plan ({1000 * (now_s - inputs.now_s):.0f} ms so far)")
        if self._executed is None or self._executed[1].control is None:
            return self._brake(record, "held: no plan to hold")
        planned_s, result, last = self._executed
        assert result.control is not None  # checked above
        nominal = result.control.nominal
        k = int(round((now_s - planned_s) / self.config.control.mpc.dt_s))
        if k >= nominal.shape[0]:
            return self._brake(record, "held: the last plan is used up")
        measured = self.speed.estimate(now_s)
        speed, stop = self._separate(now_s, last.speed_mps, measured, record)
        if stop:
            return self._brake(record, stop)
        cmd = self.safety.guard(float(nominal[k, 1]), speed, measured)
        record.update(held_step=k)
        return CycleOutput(cmd, self._finish_record(record, cmd), None)

    def step(self, now_s: float, compute_time_s: float | None = None) -> CycleOutput:
        """One whole cycle for a caller that owns time: begin, compute, finish at ``now_s +
        compute_time_s`` (None: the compute is instantaneous)."""
        inputs = self.begin(now_s)
        if isinstance(inputs, CycleOutput):
            return inputs
        try:
            result: PlanResult | BaseException = self.compute(inputs)
        except Exception as exc:  # noqa: BLE001 - a failing cycle brakes, it does not end the robot's safety
            result = exc
        return self.finish(inputs, result, now_s + (compute_time_s or 0.0))

    def _brake(self, record: dict, reason: str, arrived: bool = False, result: PlanResult | None = None) -> CycleOutput:
        self._executed = None
        cmd = self.safety.brake_command(reason)
        return CycleOutput(cmd, self._finish_record(record, cmd), result, arrived)

    def _finish_record(self, record: dict, cmd: Command) -> dict:
        record.update(cmd=[cmd.steer_rad, cmd.speed_mps], brake=cmd.brake, reason=cmd.reason, armed=self.safety.armed)
        return record

    # -- reporting -----------------------------------------------------------------------------------

    def status_text(self) -> str:
        s = self.safety
        state = "armed" if s.armed else ("fault: " + ",".join(sorted(s.faults)) if s.faults else "waiting for re-arm")
        g = self.governor
        budget = f"budget {g.budget}/{g.max_budget}" + (" (degraded: compute)" if g.degraded else "")
        return f"{state}; {budget}; cycles {self.counters.cycles}"

    def summary(self) -> dict:
        c = self.counters
        return {"plans": c.plans, "late_plans": c.late_plans, "held_ticks": c.held_ticks, "failed_cycles": c.failed_cycles, "collision_caps": c.collision_caps, "collision_brakes": c.collision_brakes,
                "separation_stops": c.separation_stops, "separation_caps": c.separation_caps, "overload_brakes": c.overload_brakes,
                "overload": self.overload.summary(), "governor": self.governor.summary(), "replans": self.replans,
                "faults": dict(self.safety.counters), "lidar_valid_fraction": self.lidar_check.valid_fraction,
                "poses_rejected": self.pose_check.rejected,
                **({} if self.wheel_check is None else {"poses_rejected_wheels": self.wheel_check.rejected,
                                                        "pose_wheels_worst_ratio": round(self.wheel_check.worst_ratio, 3)})}
