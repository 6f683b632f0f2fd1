"""State estimation for the controller: pose interpolation in time and the speed estimate."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

__all__ = ["StampedPose", "PoseBuffer", "SpeedEstimator"]


@dataclass(frozen=True)
class StampedPose:
    stamp_s: float  # monotonic
    x_m: float
    y_m: float
    yaw_rad: float


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class PoseBuffer:
    """Recent poses; :meth:`at` interpolates (heading on the circle) to any time inside them."""

    def __init__(self, horizon_s: float = 1.0):
        self.horizon_s = horizon_s
        self._poses: deque[StampedPose] = deque()

    def add(self, pose: StampedPose) -> None:
        if self._poses and pose.stamp_s <= self._poses[-1].stamp_s:
            return  # out of order or duplicate
        self._poses.append(pose)
        while self._poses and self._poses[0].stamp_s < pose.stamp_s - self.horizon_s:
            self._poses.popleft()

    @property
    def latest(self) -> StampedPose | None:
        return self._poses[-1] if self._poses else None

    def at(self, stamp_s: float) -> StampedPose | None:
        """The pose at ``stamp_s``: interpolated between samples, the nearest end outside them."""
        if not self._poses:
            return None
        if stamp_s <= self._poses[0].stamp_s:
            return self._poses[0]
        if stamp_s >= self._poses[-1].stamp_s:
            return self._poses[-1]
        lo, hi = 0, len(self._poses) - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self._poses[mid].stamp_s <= stamp_s:
                lo = mid
            else:
                hi = mid
        a, b = self._poses[lo], self._poses[hi]
        f = (stamp_s - a.stamp_s) / (b.stamp_s - a.stamp_s)
        return StampedPose(
            stamp_s,
            a.x_m + f * (b.x_m - a.x_m),
            a.y_m + f * (b.y_m - a.y_m),
            _wrap(a.yaw_rad + f * _wrap(b.yaw_rad - a.yaw_rad)),
        )


class SpeedEstimator:
    """Forward speed from pose differences (projected on the heading, so sideways jitter does
    not count), low-pass filtered with time constant ``tau_s``; motor-controller telemetry, when
    the protocol gives it, is blended in with weight ``telemetry_weight``."""

    def __init__(self, tau_s: float = 0.08, telemetry_weight: float = 0.5, min_dt_s: float = 0.004):
        self.tau_s = tau_s
        self.telemetry_weight = telemetry_weight
        self.min_dt_s = min_dt_s
        self._last: StampedPose | None = None
        self.speed_mps = 0.0
        self.telemetry_mps: float | None = None
        self.telemetry_stamp_s: float | None = None

    def update_pose(self, pose: StampedPose) -> float:
        last = self._last
        if last is None:
            self._last = pose
            return self.speed_mps
        dt = pose.stamp_s - last.stamp_s
        if dt < self.min_dt_s:
            return self.speed_mps
        dx, dy = pose.x_m - last.x_m, pose.y_m - last.y_m
        heading = last.yaw_rad + 0.5 * _wrap(pose.yaw_rad - last.yaw_rad)
        raw = (dx * math.cos(heading) + dy * math.sin(heading)) / dt
        alpha = 1.0 if self.tau_s <= 0 else 1.0 - math.exp(-dt / self.tau_s)
        self.speed_mps += alpha * (raw - self.speed_mps)
        self._last = pose
        return self.speed_mps

    def update_telemetry(self, speed_mps: float, stamp_s: float) -> None:
        self.telemetry_mps, self.telemetry_stamp_s = speed_mps, stamp_s

    def estimate(self, now_s: float, telemetry_max_age_s: float = 0.2) -> float:
        fresh = self.telemetry_stamp_s is not None and now_s - self.telemetry_stamp_s <= telemetry_max_age_s
        if fresh and self.telemetry_mps is not None and math.isfinite(self.telemetry_mps):
            w = self.telemetry_weight
            return (1 - w) * self.speed_mps + w * self.telemetry_mps
        return self.speed_mps
