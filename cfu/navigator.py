"""Arriving like a robot: a goal pose with tolerances, a stop at the goal, and recovery when stuck.

The local planner (CFU-MPPI and its peers) only chooses the next few metres. Around it a robot
needs what Nav2's behaviour tree gives a mobile base: a *goal checker* (the goal pose within an xy
and a yaw tolerance, and the robot stopped), a *progress checker* (the route's remaining length
must fall by ``min_progress_m`` within ``progress_window_s``), and *recoveries*: back up along
the recent path (or, with none, on a three-point-turn arc), re-plan the route from where the car
is, a bounded number of times, then give up with a named ``stuck`` outcome. It also asks for a
re-plan when the car has left its route's corridor (a missed door: the route's progress would
otherwise keep advancing past a parallel corridor).

:class:`Navigator` is clock-free and I/O-free, like :class:`onboard.core.ControlCore`: each cycle
:meth:`Navigator.begin` says what to do (``drive`` with the local planner, ``backup``, ``arrived``,
``stuck``) and whether the route should be re-planned; :func:`backup_command` turns a backup into a
command against the local map (every reverse step is checked against the footprint); and
:meth:`Navigator.finish` hears what the cycle found (was any sample collision-free, was the
backup blocked). The evaluation (:func:`cfu.navigation.run_episode`) and the robot runtime
(``onboard.core``) drive the same object.

The paper's setting (forward speed range, success when the path passes the goal point) does not
use any of this: ``EpisodeConfig.navigator = None``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .dynamics import BicycleParams
from .mission import LocalTargets, Mission

__all__ = ["stopping_speed", "plan_car_route", "NavigatorConfig", "NavStep", "Navigator", "BackupPlan", "backup_command", "approach_speed", "goal_reached"]

F32 = np.float32


@dataclass(frozen=True)
class NavigatorConfig:
    """Goal checking, progress checking and recovery (SI units; Nav2's defaults where it has them)."""

    goal_xy_tolerance_m: float = field(default=0.25, metadata={"range": (0.01, 10.0)})  # arrived within this distance of the goal (control.goal_tolerance_m sets it on the robot)
    goal_yaw_tolerance_rad: float = field(default=0.25, metadata={"range": (0.01, math.pi)})  # used when the goal has a yaw
    stopped_speed_mps: float = field(default=0.1, metadata={"range": (0.0, 10.0)})  # |v| below this is "stopped"
    # The final approach: the speed is capped at sqrt(2 a d) on the remaining distance d, so the car
    # can stop at the goal (the rollouts do not stop by themselves).
    approach_decel_mps2: float = field(default=0.8, metadata={"range": (0.01, 20.0)})
    # False: no progress checks, backups or re-plans (the goal checker and the approach stay).
    recovery: bool = True
    # Progress: the remaining route length must fall by min_progress_m within progress_window_s,
    # and the car must not stand still for stall_s (a car held by its collision checks).
    progress_window_s: float = field(default=5.0, metadata={"range": (0.5, 600.0)})
    min_progress_m: float = field(default=0.3, metadata={"range": (0.0, 100.0)})
    stall_s: float = field(default=2.0, metadata={"range": (0.1, 600.0)})
    # Blocked: this many cycles in a row in which no sample of the planner was collision-free.
    blocked_cycles: int = field(default=6, metadata={"range": (1, 1000)})
    # Backing up.
    backup_distance_m: float = field(default=0.8, metadata={"range": (0.05, 20.0)})
    backup_speed_mps: float = field(default=0.3, metadata={"range": (0.01, 5.0)})
    backup_timeout_s: float = field(default=6.0, metadata={"range": (0.1, 600.0)})
    backup_check_m: float = field(default=0.6, metadata={"range": (0.05, 5.0)})  # reverse path checked this far behind
    backup_max_occupancy: float = field(default=0.35, metadata={"range": (0.0, 1.0)})  # footprint occupancy = blocked
    # A backup after which no route can be planned (a dead end) goes on backing up, up to this in all.
    max_backup_m: float = field(default=4.0, metadata={"range": (0.0, 100.0)})
    # Recoveries in a row before the named `stuck` outcome; the count starts again after
    # recovery_reset_m of progress.
    max_recoveries: int = field(default=5, metadata={"range": (0, 100)})
    recovery_reset_m: float = field(default=1.5, metadata={"range": (0.0, 1000.0)})
    # Re-plan when the robot is farther than this from its route (0: never for that reason).
    off_route_m: float = field(default=0.7, metadata={"range": (0.0, 100.0)})
    replan_interval_s: float = field(default=2.0, metadata={"range": (0.0, 3600.0)})
    # When even the executed plan's rollout collides, the evaluation's robot setting caps the speed
    # so the car can stop short of it, as the robot does (control.collision_* there; 0: off).
    collision_decel_mps2: float = field(default=2.0, metadata={"range": (0.0, 20.0)})
    collision_reaction_s: float = field(default=0.25, metadata={"range": (0.0, 2.0)})
    collision_margin_m: float = field(default=0.05, metadata={"range": (0.0, 2.0)})
    # The recent path kept for backing up along it.
    trail_m: float = field(default=3.0, metadata={"range": (0.1, 100.0)})


def stopping_speed(distance_m: float, decel_mps2: float, reaction_s: float) -> float:
    """The highest speed ``v`` from which ``v * reaction_s + v^2 / (2 a)`` fits in ``distance_m``."""
    d = max(distance_m, 0.0)
    return decel_mps2 * (math.sqrt(reaction_s * reaction_s + 2.0 * d / decel_mps2) - reaction_s)


def plan_car_route(planner, start: tuple, goal: tuple, blocked_xy: np.ndarray | None = None) -> np.ndarray:
    """The route ``(N, 2)`` for the car from ``start`` ``(x, y[, yaw])`` to ``goal`` ``(x, y[, yaw])``
    with a :class:`cfu.planning.GlobalPlanner`: from the pose, heading included (the car's own
    search); where that search finds none in time, the grid route between the points (the local
    planner still keeps to the turning radius, and a route guides better than none). Raises
    :class:`cfu.planning.PlanningError` when there is neither."""
    from .planning import PlanningError

    try:
        return planner.plan(tuple(start), tuple(goal), blocked_xy).waypoints
    except PlanningError:
        if len(start) < 3:
            raise
        return planner.plan(tuple(start[:2]), tuple(goal[:2]), blocked_xy).waypoints


def goal_reached(targets: LocalTargets, speed_mps: float, config: NavigatorConfig, mission: Mission | None = None) -> tuple[bool, bool]:
    """``(at the goal pose within tolerance, and stopped)`` for this cycle's targets; a mission's
    own tolerances (a goal command's) win over the configured ones."""
    xy_tol = config.goal_xy_tolerance_m if mission is None or mission.xy_tolerance_m is None else mission.xy_tolerance_m
    yaw_tol = config.goal_yaw_tolerance_rad if mission is None or mission.yaw_tolerance_rad is None else mission.yaw_tolerance_rad
    at = targets.distance_to_goal_m <= xy_tol and (targets.goal_yaw_error_rad is None or abs(targets.goal_yaw_error_rad) <= yaw_tol)
    return at, at and abs(speed_mps) <= config.stopped_speed_mps


def approach_speed(remaining_m: float, tolerance_m: float, decel_mps2: float) -> float:
    """The highest speed from which the car still stops at the goal ``remaining_m`` ahead:
    ``sqrt(2 a d)``, aiming at the middle of the xy tolerance."""
    d = max(remaining_m - 0.5 * tolerance_m, 0.0)
    return math.sqrt(2.0 * decel_mps2 * d)


@dataclass
class BackupPlan:
    """A reverse manoeuvre: retrace ``trail_xy (N, 2)`` [m, mission frame, nearest first], or with
    no trail drive back on a full-lock arc whose nose swings toward ``turn_sign`` (+1 left)."""

    trail_xy: np.ndarray | None
    turn_sign: float
    start_xy: tuple[float, float]
    start_s: float
    distance_m: float


@dataclass
class NavStep:
    """What one cycle should do (from :meth:`Navigator.begin`).

    ``mode``: ``drive`` (run the local planner on ``targets``, speed at most ``speed_cap_mps``),
    ``backup`` (:func:`backup_command` with ``backup``), ``arrived`` (brake: at the goal pose and
    stopped), ``stopping`` (brake: at the goal pose, still moving), ``stuck`` (brake, give up) or
    ``held`` (the caller brakes anyway).
    ``replan``: the route should be planned again from the current pose (the caller does it and
    hands the route to :meth:`Navigator.replace_route`)."""

    mode: str
    targets: LocalTargets
    speed_cap_mps: float = math.inf
    backup: BackupPlan | None = None
    replan: str | None = None  # why: "recovery", "off route"
    reason: str = ""


class Navigator:
    """Goal checker, progress checker and recoveries around a :class:`cfu.mission.Mission`.

    Args:
        mission: the goal (pose) and route being followed.
        config: tolerances and recovery settings.
        vehicle: speed and steering limits (a backup never exceeds them).
    """

    def __init__(self, mission: Mission, config: NavigatorConfig = NavigatorConfig(), vehicle: BicycleParams = BicycleParams()):
        self.mission = mission
        self.config = config
        self.vehicle = vehicle
        self.recoveries = 0  # in a row (reset by progress)
        self._people_near = False
        self.recoveries_total = 0
        self.replans = 0
        self._progress: deque[tuple[float, float]] = deque()  # (t, remaining) within the window
        self._recovered_at_remaining = math.inf
        self._blocked = 0
        self._trail: deque[tuple[float, float]] = deque()
        self._trail_len = 0.0
        self._backup: BackupPlan | None = None
        self._last_replan_s = -math.inf
        self._pending: str | None = None
        self._asked: tuple[str, bool] | None = None  # a recovery to start next cycle: (why, backing up further)
        self._backed_m = 0.0  # backed up in the current recovery
        self._after_backup: BackupPlan | None = None
        self._last_backup_free = False
        self._still_since: float | None = None
        self.stuck = False
        self.events: list[tuple[float, str]] = []

    def ask_recovery(self, why: str) -> None:
        """Start a recovery at the next cycle (e.g. no route could be planned from the start pose)."""
        self._asked = (why, False)

    # -- route -------------------------------------------------------------------------------------

    def replace_route(self, route_xy, now_s: float) -> None:
        """A re-planned route (None: planning failed, :meth:`replan_failed`)."""
        if route_xy is None:
            self.replan_failed(now_s)
            return
        self.mission.replace_route(route_xy)
        self.replans += 1
        self._backed_m = 0.0
        self._reset_progress(now_s)

    def replan_failed(self, now_s: float) -> None:
        """No route from here: right after a backup that was not blocked (a dead end), back up
        further (up to ``max_backup_m`` in all, the same recovery); otherwise keep the route."""
        if self._last_backup_free and self._backed_m + 1e-9 < self.config.max_backup_m and self._after_backup is not None:
            self._asked = ("no route after backing up: backing up further", True)
        self._reset_progress(now_s)

    def _reset_progress(self, now_s: float) -> None:
        self._progress.clear()
        self._blocked = 0
        self._still_since = None

    # -- one cycle ---------------------------------------------------------------------------------

    def begin(self, now_s: float, pose, speed_mps: float, held: bool = False, waiting: bool = False, people_near: bool = False) -> NavStep:
        """This cycle's decision for the robot at ``pose = (x, y, yaw)`` moving at ``speed_mps``.

        ``held``: the safety layer brakes this cycle whatever is decided (not armed): only the goal
        checker runs (mode ``held``), and the car's progress is not judged meanwhile.
        ``waiting``: people are close (the safety layer slows or stops the car for them): it drives,
        but standing still or slow progress is waiting for them, no reason to back up.
        ``people_near``: people are around: no collision-free sample is waiting for them too, and
        recoveries go on past ``max_recoveries`` instead of latching ``stuck`` (among people, no
        progress is rarely for good)."""
        self._people_near = people_near
        cfg = self.config
        pose = np.asarray(pose, dtype=np.float64)
        targets = self.mission.local_targets(pose)
        if self.stuck:
            return NavStep("stuck", targets, 0.0, reason="stuck")
        at, stopped = goal_reached(targets, speed_mps, cfg, self.mission)
        if stopped:
            return NavStep("arrived", targets, 0.0, reason="arrived")
        if held:
            self._reset_progress(now_s)
            return NavStep("held", targets, 0.0, reason="held")
        if at:
            return NavStep("stopping", targets, 0.0, reason="at the goal: stopping")
        cap = approach_speed(max(targets.remaining_m, targets.distance_to_goal_m), cfg.goal_xy_tolerance_m, cfg.approach_decel_mps2)
        if not cfg.recovery:
            return NavStep("drive", targets, cap)
        self._remember_trail(pose, speed_mps)
        if self._backup is not None:
            b = self._backup
            moved = math.hypot(pose[0] - b.start_xy[0], pose[1] - b.start_xy[1])
            if moved < b.distance_m and now_s - b.start_s < cfg.backup_timeout_s:
                return NavStep("backup", targets, cfg.backup_speed_mps, backup=b, reason="recovery: backing up")
            self._end_backup(now_s, "backed up", pose)
        if self._asked is not None:
            (why, further), self._asked = self._asked, None
            return self._start_backup(now_s, pose, targets, why, further)
        replan, self._pending = self._pending, None
        if replan is None and cfg.off_route_m > 0 and targets.route_distance_m > cfg.off_route_m \
                and now_s - self._last_replan_s >= cfg.replan_interval_s:
            replan = "off route"
        if replan is not None:
            self._last_replan_s = now_s
        if waiting or (people_near and self._blocked >= cfg.blocked_cycles):
            # No collision-free sample with someone beside the car is a way blocked by people: a
            # backup (on reverse, into them) would not open it, waiting does (the crowd evaluation's
            # reactive crossings: a car backing up whenever a stream crossed in front of its goal
            # orbited the goal for 90 s).
            self._reset_progress(now_s)
            return NavStep("drive", targets, cap, replan=replan, reason="waiting for people")
        # Progress along the route (or towards the goal).
        remaining = targets.remaining_m
        if remaining < self._recovered_at_remaining - cfg.recovery_reset_m:
            self.recoveries = 0
            self._recovered_at_remaining = remaining
        self._progress.append((now_s, remaining))
        while self._progress and now_s - self._progress[0][0] > cfg.progress_window_s:
            self._progress.popleft()
        window_full = now_s - self._progress[0][0] >= cfg.progress_window_s - 1e-9
        no_progress = window_full and self._progress[0][1] - min(r for _, r in self._progress) < cfg.min_progress_m
        if abs(speed_mps) > cfg.stopped_speed_mps:
            self._still_since = None
        elif self._still_since is None:
            self._still_since = now_s
        stalled = self._still_since is not None and now_s - self._still_since >= cfg.stall_s - 1e-9
        if no_progress or stalled or self._blocked >= cfg.blocked_cycles:
            why = "no progress" if no_progress else ("standing still" if stalled else "no collision-free sample")
            return self._start_backup(now_s, pose, targets, why)
        return NavStep("drive", targets, cap, replan=replan, reason="")

    def finish(self, step: NavStep, collision_free_fraction: float | None = None, backup_blocked: bool = False,
               now_s: float = 0.0) -> None:
        """What the cycle found: the planner's collision-free share of samples (``drive``), or that
        the backup could not go on (``backup``)."""
        if step.mode == "drive" and collision_free_fraction is not None:
            free = collision_free_fraction if math.isfinite(collision_free_fraction) else 1.0
            self._blocked = self._blocked + 1 if free <= 0.0 else 0
        if step.mode == "backup" and backup_blocked:
            self._end_backup(now_s, "backup blocked")

    # -- recoveries --------------------------------------------------------------------------------

    def _start_backup(self, now_s: float, pose: np.ndarray, targets: LocalTargets, why: str, further: bool = False) -> NavStep:
        cfg = self.config
        if further:  # the same recovery, further back
            assert self._after_backup is not None  # a recovery to go on with
            left = cfg.max_backup_m - self._backed_m
            self._backup = BackupPlan(None, self._after_backup.turn_sign, (float(pose[0]), float(pose[1])), now_s,
                                      min(cfg.backup_distance_m, left))
            self.events.append((now_s, f"recovery {self.recoveries}: {why}"))
            return NavStep("backup", targets, cfg.backup_speed_mps, backup=self._backup, reason=f"recovery: {why}")
        self._backed_m = 0.0
        if self.recoveries >= cfg.max_recoveries and not self._people_near:
            self.stuck = True
            self.events.append((now_s, f"stuck: {why} after {self.recoveries} recoveries"))
            return NavStep("stuck", targets, 0.0, reason=f"stuck: {why}")
        self.recoveries += 1
        self.recoveries_total += 1
        if self.recoveries == 1:
            self._recovered_at_remaining = targets.remaining_m
        trail = self._trail_behind(pose)
        goal_dir = math.atan2(float(targets.goal_xy[1]), float(targets.goal_xy[0]))
        turn = 1.0 if goal_dir >= 0 else -1.0
        if self.recoveries % 2 == 0:  # a second try in a row: the other way (a trail that led here is no way out either)
            trail = None
        self._backup = BackupPlan(trail, turn, (float(pose[0]), float(pose[1])), now_s, cfg.backup_distance_m)
        self.events.append((now_s, f"recovery {self.recoveries}: {why}, backing up" + (" along the trail" if trail is not None else " on an arc")))
        return NavStep("backup", targets, cfg.backup_speed_mps, backup=self._backup, reason=f"recovery: {why}")

    def _end_backup(self, now_s: float, why: str, pose=None) -> None:
        b = self._backup
        if b is not None and pose is not None:
            self._backed_m += math.hypot(pose[0] - b.start_xy[0], pose[1] - b.start_xy[1])
        self._after_backup = b
        self._last_backup_free = why == "backed up"
        self._backup = None
        self._pending = "recovery"
        self._trail.clear()
        self._trail_len = 0.0
        self._reset_progress(now_s)
        self.events.append((now_s, why))

    def _remember_trail(self, pose: np.ndarray, speed_mps: float) -> None:
        """Keep where the car drove forward (points >= 5 cm apart, the last ``trail_m``)."""
        if speed_mps <= 0.0 or self._backup is not None:
            return
        xy = (float(pose[0]), float(pose[1]))
        if self._trail:
            d = math.hypot(xy[0] - self._trail[-1][0], xy[1] - self._trail[-1][1])
            if d < 0.05:
                return
            self._trail_len += d
        self._trail.append(xy)
        while len(self._trail) > 2 and self._trail_len > self.config.trail_m:
            a, b = self._trail[0], self._trail[1]
            self._trail_len -= math.hypot(b[0] - a[0], b[1] - a[1])
            self._trail.popleft()

    def _trail_behind(self, pose: np.ndarray) -> np.ndarray | None:
        """The trail from the car backwards (nearest first), or None if it is too short to follow."""
        if self._trail_len < 0.3 or len(self._trail) < 3:
            return None
        return np.array(self._trail, dtype=np.float64)[::-1].copy()


def backup_command(plan: BackupPlan, pose, local_occupancy, vehicle: BicycleParams, config: NavigatorConfig,
                   dt_s: float = 0.1) -> tuple[float, float, bool]:
    """``(speed_mps < 0, steer_rad, blocked)`` for one cycle of a backup.

    Along a trail: pure pursuit in reverse on it (lookahead 0.4 m); on an arc: full lock away from
    the turn so the nose swings toward ``plan.turn_sign``. The reverse motion is simulated over
    ``config.backup_check_m`` and its footprint occupancy checked with ``local_occupancy(poses (1, M, 3))
    -> (1, M)`` (robot frame); above ``config.backup_max_occupancy`` the backup is blocked (speed 0).
    """
    pose = np.asarray(pose, dtype=np.float64)
    lock = vehicle.max_steer_rad
    # Preferred first: full lock that swings the nose the right way, then gentler, straight, the other way.
    candidates = [-plan.turn_sign * f * lock for f in (1.0, 0.5)] + [0.0] + [plan.turn_sign * f * lock for f in (0.5, 1.0)]
    if plan.trail_xy is not None:
        c, s = math.cos(pose[2]), math.sin(pose[2])
        d = plan.trail_xy - pose[:2]
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)
        dist = np.hypot(local[:, 0], local[:, 1])
        far = np.flatnonzero((dist >= 0.4) & (local[:, 0] < 0.0))
        if far.size:
            x, y = local[far[0]]
            kappa = 2.0 * y / (x * x + y * y)
            candidates.insert(0, float(np.clip(math.atan(kappa * vehicle.wheelbase_m), -lock, lock)))
    speed = -config.backup_speed_mps
    # Check each reverse arc behind the car against the local map (robot frame: the car at the
    # origin), all in one call; the first free one is driven.
    n = max(2, int(math.ceil(config.backup_check_m / 0.05)) + 1)
    s_arc = -np.linspace(0.0, config.backup_check_m, n)
    kappa = np.tan(np.array(candidates))[:, None] / vehicle.wheelbase_m
    th = kappa * s_arc[None]
    safe_k = np.where(np.abs(kappa) > 1e-6, kappa, 1.0)
    xs = np.where(np.abs(kappa) > 1e-6, np.sin(th) / safe_k, s_arc[None])
    ys = np.where(np.abs(kappa) > 1e-6, (1.0 - np.cos(th)) / safe_k, 0.0)
    poses = np.stack([xs, ys, th], axis=-1).astype(F32)
    occ = np.asarray(local_occupancy(poses))[:, 1:]
    hit = occ > config.backup_max_occupancy
    free_steps = np.where(hit.any(axis=1), hit.argmax(axis=1), hit.shape[1])  # free samples before the first hit
    whole = free_steps == hit.shape[1]
    if whole.any():
        # Of the arcs free all the way, the one that keeps farthest from obstacles (least occupancy
        # along it: straight back down a corridor), the preferred turn where all are clear.
        score = np.where(whole, occ.sum(axis=1) + 1e-3 * np.arange(len(candidates)), np.inf)
        return speed, float(candidates[int(np.argmin(score))]), False
    best = int(np.argmax(free_steps))  # else the one free the longest, if at least 10 cm
    if free_steps[best] * config.backup_check_m / (n - 1) < 0.1 - 1e-9:
        return 0.0, float(candidates[0]), True
    return speed, float(candidates[best]), False
