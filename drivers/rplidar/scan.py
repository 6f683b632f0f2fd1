"""Revolution assembly and the driver's output type, :class:`LidarScan`.

Frames: the S2 reports clockwise angles (vendor convention). A :class:`LidarScan` is in the
counter-clockwise REP-103 sensor frame (x forward = device angle 0, y left):
``angle_ccw = (2*pi - angle_cw) mod 2*pi``. The mounting transform (sensor -> base_link, including an
upside-down mount, which mirrors the angles once more) belongs to the consumer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .protocol import PointBatch

__all__ = ["LidarScan", "Revolution", "RevolutionAssembler", "scan_from_revolution", "cw_deg_to_ccw_rad"]

_TWO_PI_F32 = np.float32(2.0 * math.pi)


@dataclass(frozen=True)
class LidarScan:
    """One full revolution.

    Attributes:
        ranges_m: (N,) float32, metres; ``np.inf`` where there was no return (device distance 0) or the
            range is outside ``[min_range_m, max_range_m]`` of the configuration.
        angles_rad: (N,) float32, CCW (REP-103) in the sensor frame, in [0, 2*pi), ascending.
        stamp_s: ``time.monotonic()`` estimate of when the revolution's last point arrived.
        duration_s: first to last point of the revolution; mid-scan time = ``stamp_s - duration_s / 2``.
        sequence: revolution counter of the driver (increments by one per emitted scan).
    """

    ranges_m: np.ndarray
    angles_rad: np.ndarray
    stamp_s: float
    duration_s: float
    sequence: int

    def __len__(self) -> int:
        return int(self.ranges_m.shape[0])


@dataclass(frozen=True)
class Revolution:
    """Raw points of one revolution in the device's convention (clockwise degrees, mm), arrival order."""

    angle_deg: np.ndarray  # (N,) float64, clockwise
    distance_mm: np.ndarray  # (N,) float32, 0 = no return
    first_stamp_s: float
    last_stamp_s: float


class RevolutionAssembler:
    """Cut a stream of :class:`PointBatch` into full revolutions.

    A revolution runs from one ``new_revolution`` point to the point before the next one. The first,
    partial, revolution after start-up (or after :meth:`reset`) is discarded. A revolution is also
    discarded when consecutive points are more than ``max_gap_s`` apart (a stall: the angles no longer
    describe one sweep) or when it grows past ``max_points`` without a wrap (the motor is not turning).
    Counters: ``revolutions``, ``discarded``.
    """

    def __init__(self, max_gap_s: float = 0.05, max_points: int = 20000):
        self.max_gap_s = float(max_gap_s)
        self.max_points = int(max_points)
        self._chunks: list[PointBatch] = []
        self._count = 0
        self._started = False
        self._last_stamp: Optional[float] = None
        self.revolutions = 0
        self.discarded = 0

    def reset(self) -> None:
        if self._started and self._count:
            self.discarded += 1
        self._chunks = []
        self._count = 0
        self._started = False
        self._last_stamp = None

    def push(self, batch: PointBatch) -> list[Revolution]:
        n = len(batch)
        if n == 0:
            return []
        cuts = batch.new_revolution.copy()
        # a gap also ends the current revolution, which is then dropped
        gaps = np.empty(n, bool)
        gaps[1:] = np.diff(batch.stamp_s) > self.max_gap_s
        gaps[0] = self._last_stamp is not None and batch.stamp_s[0] - self._last_stamp > self.max_gap_s
        self._last_stamp = float(batch.stamp_s[-1])
        boundaries = np.flatnonzero(cuts | gaps)
        out: list[Revolution] = []
        prev = 0
        for b in boundaries.tolist():
            if b > prev:
                self._append(batch, prev, b)
            if gaps[b]:
                self._drop()
                self._started = bool(cuts[b])
            else:
                rev = self._finish()
                if rev is not None:
                    out.append(rev)
                self._started = True
            prev = b
        self._append(batch, prev, n)
        return out

    def _append(self, batch: PointBatch, i0: int, i1: int) -> None:
        if not self._started or i1 <= i0:
            return
        self._chunks.append(
            PointBatch(batch.angle_deg[i0:i1], batch.distance_mm[i0:i1], batch.stamp_s[i0:i1],
                       batch.new_revolution[i0:i1])
        )
        self._count += i1 - i0
        if self._count > self.max_points:
            self._drop()
            self._started = False

    def _drop(self) -> None:
        if self._count:
            self.discarded += 1
        self._chunks = []
        self._count = 0

    def _finish(self) -> Optional[Revolution]:
        if not self._started or self._count == 0:
            self._chunks = []
            self._count = 0
            return None
        pts = PointBatch.concat(self._chunks)
        self._chunks = []
        self._count = 0
        self.revolutions += 1
        return Revolution(pts.angle_deg, pts.distance_mm, float(pts.stamp_s[0]), float(pts.stamp_s[-1]))


def cw_deg_to_ccw_rad(angle_cw_deg: np.ndarray) -> np.ndarray:
    """Device clockwise degrees -> REP-103 counter-clockwise radians in [0, 2*pi), float32."""
    ccw = np.mod(360.0 - np.asarray(angle_cw_deg, dtype=np.float64), 360.0) * (math.pi / 180.0)
    out = ccw.astype(np.float32)
    out[out >= _TWO_PI_F32] = 0.0  # float32 rounding of angles just below 2*pi
    return out


def scan_from_revolution(
    rev: Revolution, sequence: int, max_range_m: float = math.inf, min_range_m: float = 0.0
) -> LidarScan:
    """Convert a device-convention revolution into a :class:`LidarScan` (sorted by CCW angle)."""
    angles = cw_deg_to_ccw_rad(rev.angle_deg)
    ranges = rev.distance_mm.astype(np.float32) * np.float32(1e-3)
    ranges[(rev.distance_mm <= 0) | (ranges > max_range_m) | (ranges < min_range_m)] = np.inf
    order = np.argsort(angles, kind="stable")
    return LidarScan(
        ranges_m=np.ascontiguousarray(ranges[order]),
        angles_rad=np.ascontiguousarray(angles[order]),
        stamp_s=rev.last_stamp_s,
        duration_s=max(0.0, rev.last_stamp_s - rev.first_stamp_s),
        sequence=int(sequence),
    )
