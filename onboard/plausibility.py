"""Content checks of the sensors' data, before the core uses it: a blind or frozen LiDAR, a pose
that jumps farther than the robot can drive."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .estimation import StampedPose

__all__ = ["LidarPlausibility", "PosePlausibility"]


class LidarPlausibility:
    """Content checks of each scan: enough returns (a blind or covered LiDAR), and not the same scan
    again while the robot moved (a frozen stream with fresh stamps).

    A return counts as seen at any range from ``min_range_m`` (the robot's body, the window) to
    whatever the driver passes on (its ``max_range_m``, the S2's 30 m): a working S2 in an open hall
    reports walls 10-30 m away, beyond ``max_range_m`` (the local map's range, which it does not
    map), and no return where nothing is within its reach. A covered one reports none at all, or
    its cover a few centimetres away, below ``min_range_m``: both read as no return here."""

    def __init__(self, min_valid_fraction: float, frozen_after_scans: int, frozen_motion_m: float, min_range_m: float, max_range_m: float):
        self.min_valid_fraction = min_valid_fraction
        self.frozen_after_scans = frozen_after_scans
        self.frozen_motion_m = frozen_motion_m
        self.min_range_m, self.max_range_m = min_range_m, max_range_m
        self._last_ranges: np.ndarray | None = None
        self._last_pose: StampedPose | None = None
        self._same = 0
        self.valid_fraction = math.nan  # beams with a return at min_range_m or farther
        self.in_range_fraction = math.nan  # of those, within max_range_m (what the local map uses)
        self.near_fraction = math.nan  # beams with a return nearer than min_range_m (the body, a cover)

    def check(self, ranges_m: np.ndarray, pose: StampedPose | None) -> str | None:
        """The fault name (``lidar blind``, ``lidar frozen``) or None."""
        r = np.asarray(ranges_m, dtype=np.float32)
        finite = np.isfinite(r)
        valid = finite & (r >= self.min_range_m)
        self.valid_fraction = float(valid.mean()) if r.size else 0.0
        self.in_range_fraction = float((valid & (r <= self.max_range_m)).mean()) if r.size else 0.0
        self.near_fraction = float((finite & (r > 0.0) & (r < self.min_range_m)).mean()) if r.size else 0.0
        fault = None
        if self.valid_fraction < self.min_valid_fraction:
            fault = "lidar blind"
        last = self._last_ranges
        if last is not None and last.shape == r.shape and pose is not None and self._last_pose is not None:
            moved = math.hypot(pose.x_m - self._last_pose.x_m, pose.y_m - self._last_pose.y_m) > self.frozen_motion_m
            same = np.array_equal(np.nan_to_num(last, posinf=0.0), np.nan_to_num(r, posinf=0.0))
            if same and moved:
                self._same += 1
            elif not same:
                self._same = 0
            if self._same >= self.frozen_after_scans:
                fault = fault or "lidar frozen"
        if last is None or not np.array_equal(np.nan_to_num(last, posinf=0.0), np.nan_to_num(r, posinf=0.0)) or self._last_pose is None:
            self._last_pose = pose
        self._last_ranges = r
        return fault


class PosePlausibility:
    """Pose jumps: a pose farther from the last accepted one than the robot can drive in the time
    between them (``max_speed_mps * dt * (1 + margin) + jump_margin_m``) is rejected, and so is one
    farther than that from the last accepted pose at least ``window_s`` old: the additive
    ``jump_margin_m`` is allowed once per window, not once per frame, so steps just under the
    per-frame limit cannot add up (0.14 m steps at 100 Hz walked 5 m in 0.36 s with the per-frame
    check alone). The fault latches; after ``relock_after_poses`` mutually consistent poses at the
    new place they become the reference (the robot stays braked until someone re-arms)."""

    def __init__(self, max_speed_mps: float, speed_margin: float, jump_margin_m: float, relock_after_poses: int,
                 window_s: float = 0.0):
        self.max_speed_mps = max_speed_mps
        self.speed_margin = speed_margin
        self.jump_margin_m = jump_margin_m
        self.relock_after_poses = relock_after_poses
        self.window_s = window_s
        self._ref: StampedPose | None = None
        self._accepted: deque[StampedPose] = deque()  # accepted poses of the last window (and the one before it)
        self._candidate: list[StampedPose] = []
        self.rejected = 0

    def _plausible(self, a: StampedPose, b: StampedPose) -> bool:
        dt = max(b.stamp_s - a.stamp_s, 0.0)
        limit = self.max_speed_mps * (1.0 + self.speed_margin) * dt + self.jump_margin_m
        return math.hypot(b.x_m - a.x_m, b.y_m - a.y_m) <= limit

    def _window_ref(self, stamp_s: float) -> StampedPose | None:
        """The last accepted pose at least ``window_s`` before ``stamp_s`` (None: none, or off)."""
        if self.window_s <= 0:
            return None
        ref = None
        for p in self._accepted:
            if p.stamp_s <= stamp_s - self.window_s:
                ref = p
            else:
                break
        return ref

    def _accept(self, pose: StampedPose, relock: bool = False) -> None:
        self._ref = pose
        self._candidate = []
        if relock:
            self._accepted.clear()
        self._accepted.append(pose)
        while len(self._accepted) > 1 and self._accepted[1].stamp_s <= pose.stamp_s - self.window_s:
            self._accepted.popleft()

    def check(self, pose: StampedPose) -> tuple[bool, str | None]:
        """``(accept, fault)``: whether the pose may be used, and the fault to latch."""
        far = self._window_ref(pose.stamp_s)
        if self._ref is None or (self._plausible(self._ref, pose) and (far is None or self._plausible(far, pose))):
            self._accept(pose)
            return True, None
        self.rejected += 1
        if self._candidate and self._plausible(self._candidate[-1], pose):
            self._candidate.append(pose)
        else:
            self._candidate = [pose]
        if len(self._candidate) >= self.relock_after_poses:
            self._accept(pose, relock=True)
            return True, "pose jump"
        return False, "pose jump"
