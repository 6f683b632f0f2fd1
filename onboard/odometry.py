"""Wheel odometry from the motor controller's telemetry and the steering sent, and the check of the
pose source against it: two independent sources of the robot's motion (docs/safety.md, "pose
against the wheels").

The VESC's STATUS gives the rear wheels' speed (ERPM / ``erpm_per_mps``, signed; the actuator
driver converts it); the steering is what the safety layer sent last (the servo follows it within
its rate). Integrated with the kinematic single-track model of the controller and the plant
(:func:`cfu.dynamics.step`: heading first, rear axle), they give the robot's motion over a short
window without the pose source. :class:`PoseWheelCheck` compares the pose source's displacement
over that window with the odometry's, in the robot frame at the window's start, so the heading
each source believes does not enter: a pose that steps, drifts, moves while the wheels stand
still, or stands still while they turn, disagrees by more than the bound and is refused.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from .estimation import StampedPose

__all__ = ["OdometryState", "PoseWheelCheck", "WheelOdometry"]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class OdometryState:
    """Dead-reckoned state at ``stamp_s`` in the odometry's own frame (its origin is where the
    integration started; only differences mean anything). ``distance_m``: wheel path length so far."""

    stamp_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    steer_rad: float
    distance_m: float


class WheelOdometry:
    """Dead reckoning from ``(stamp, speed, steering sent)`` samples.

    Between two samples the speed is interpolated linearly and the steering of the earlier sample
    is held (it was sent at that sample's time); after the last one both are held, for at most
    ``max_gap_s``. A gap between samples longer than ``max_gap_s`` (STATUS lost, a hung loop)
    starts the integration again: no window across it is checked.

    Args:
        wheelbase_m: the single-track model's wheelbase (``control.mpc.vehicle.wheelbase_m``).
        horizon_s: how long states are kept (at least the check's window).
        max_gap_s: the longest gap between samples integrated across, and the longest hold after
            the last one.
        step_s: integration step.
    """

    def __init__(self, wheelbase_m: float, horizon_s: float = 1.0, max_gap_s: float = 0.25, step_s: float = 0.01):
        self.wheelbase_m = float(wheelbase_m)
        self.horizon_s = float(horizon_s)
        self.max_gap_s = float(max_gap_s)
        self.step_s = float(step_s)
        self._states: deque[OdometryState] = deque()
        self.restarts = 0  # integrations started again after a gap

    @property
    def latest(self) -> OdometryState | None:
        return self._states[-1] if self._states else None

    def add(self, stamp_s: float, speed_mps: float, steer_rad: float) -> None:
        """One telemetry sample: the wheels' signed speed at ``stamp_s`` and the steering sent then."""
        if not (math.isfinite(stamp_s) and math.isfinite(speed_mps) and math.isfinite(steer_rad)):
            return
        last = self.latest
        if last is not None and stamp_s <= last.stamp_s:
            return  # the same STATUS again (the core is fed every cycle), or out of order
        if last is None or stamp_s - last.stamp_s > self.max_gap_s:
            if last is not None:
                self.restarts += 1
            self._states.clear()
            self._states.append(OdometryState(stamp_s, 0.0, 0.0, 0.0, float(speed_mps), float(steer_rad), 0.0))
            return
        s = self._integrate(last, stamp_s, float(speed_mps))
        self._states.append(OdometryState(stamp_s, s.x_m, s.y_m, s.yaw_rad, float(speed_mps), float(steer_rad), s.distance_m))
        while self._states and self._states[0].stamp_s < stamp_s - self.horizon_s:
            self._states.popleft()

    def _integrate(self, a: OdometryState, t_s: float, speed_at_t_mps: float) -> OdometryState:
        """From ``a`` to ``t_s`` with the speed going linearly to ``speed_at_t_mps``, ``a``'s steering."""
        span = t_s - a.stamp_s
        n = max(1, math.ceil(span / self.step_s - 1e-9))
        dt = span / n
        x, y, th, d = a.x_m, a.y_m, a.yaw_rad, a.distance_m
        turn = math.tan(a.steer_rad) / self.wheelbase_m
        for i in range(n):
            v = a.speed_mps + (speed_at_t_mps - a.speed_mps) * (i + 0.5) / n
            th = _wrap(th + v * turn * dt)
            x += v * math.cos(th) * dt
            y += v * math.sin(th) * dt
            d += abs(v) * dt
        return OdometryState(t_s, x, y, th, speed_at_t_mps, a.steer_rad, d)

    def at(self, stamp_s: float) -> OdometryState | None:
        """The state at ``stamp_s``; None outside what the samples cover (before the first state
        kept, or more than ``max_gap_s`` after the last)."""
        if not self._states or stamp_s < self._states[0].stamp_s or stamp_s > self._states[-1].stamp_s + self.max_gap_s:
            return None
        lo, hi = 0, len(self._states) - 1
        if stamp_s >= self._states[hi].stamp_s:
            a = self._states[hi]
            return a if stamp_s == a.stamp_s else self._integrate(a, stamp_s, a.speed_mps)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self._states[mid].stamp_s <= stamp_s:
                lo = mid
            else:
                hi = mid
        a, b = self._states[lo], self._states[hi]
        if stamp_s == a.stamp_s:
            return a
        f = (stamp_s - a.stamp_s) / (b.stamp_s - a.stamp_s)
        return self._integrate(a, stamp_s, a.speed_mps + f * (b.speed_mps - a.speed_mps))


class PoseWheelCheck:
    """The pose source's motion against the wheels' over the last ``window_s``.

    For each pose at ``t`` the reference is the last pose given at or before ``t - window_s``; both
    displacements are taken in the robot frame at the reference (the pose's own heading there, the
    odometry's heading there), and the pose is refused when they differ by more than
    ``abs_m + fraction * d + accel_mps2 * h**2 / 2``: ``d`` the wheels' path length over the
    window, ``h`` how long the odometry held the last STATUS speed to reach the pose's time (the
    speed may change by up to ``accel_mps2`` meanwhile; docs/safety.md states and justifies the bound). Every pose given is kept as a reference, refused or not, so a stream
    that agrees with the wheels again for a whole window is accepted again (the fault stays
    latched until someone re-arms). Without odometry over the whole window (no telemetry yet, a
    gap, STATUS lost: the actuator's ``stale STATUS`` fault) the pose is not judged (``unchecked``).
    """

    def __init__(self, window_s: float, abs_m: float, fraction: float, accel_mps2: float = 0.0):
        self.window_s = float(window_s)
        self.abs_m = float(abs_m)
        self.fraction = float(fraction)
        self.accel_mps2 = float(accel_mps2)
        self._poses: deque[StampedPose] = deque()
        self.rejected = 0
        self.checked = 0
        self.unchecked = 0
        self.last_error_m = math.nan  # the last checked pose's disagreement
        self.last_bound_m = math.nan
        self.worst_ratio = 0.0  # largest error / bound seen (a margin report for the bound)

    def check(self, pose: StampedPose, odometry: WheelOdometry) -> tuple[bool, str | None]:
        """``(accept, fault)`` for ``pose``: fault ``pose vs wheels`` when the two disagree."""
        ref = None
        for p in self._poses:
            if p.stamp_s <= pose.stamp_s - self.window_s:
                ref = p
            else:
                break
        if self._poses and pose.stamp_s <= self._poses[-1].stamp_s:
            return True, None  # out of order: the pose buffer drops it anyway
        self._poses.append(pose)
        while len(self._poses) > 1 and self._poses[1].stamp_s <= pose.stamp_s - self.window_s:
            self._poses.popleft()
        o0 = None if ref is None else odometry.at(ref.stamp_s)
        o1 = odometry.at(pose.stamp_s)
        if ref is None or o0 is None or o1 is None or pose.stamp_s - ref.stamp_s > 2.0 * self.window_s:
            self.unchecked += 1
            return True, None
        c, s = math.cos(ref.yaw_rad), math.sin(ref.yaw_rad)
        dx, dy = pose.x_m - ref.x_m, pose.y_m - ref.y_m
        px, py = c * dx + s * dy, -s * dx + c * dy
        c, s = math.cos(o0.yaw_rad), math.sin(o0.yaw_rad)
        dx, dy = o1.x_m - o0.x_m, o1.y_m - o0.y_m
        ox, oy = c * dx + s * dy, -s * dx + c * dy
        error = math.hypot(px - ox, py - oy)
        latest = odometry.latest
        assert latest is not None  # o1 came from it
        held = max(0.0, pose.stamp_s - latest.stamp_s)
        bound = self.abs_m + self.fraction * (o1.distance_m - o0.distance_m) + 0.5 * self.accel_mps2 * held * held
        self.checked += 1
        self.last_error_m, self.last_bound_m = error, bound
        self.worst_ratio = max(self.worst_ratio, error / bound if bound > 0 else math.inf)
        if error > bound:
            self.rejected += 1
            return False, "pose vs wheels"
        return True, None
