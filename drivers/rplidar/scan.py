"""Revolution assembly and the driver's output type, :class:`LidarScan`.

Frames: the S2 reports clockwise angles (vendor convention). A :class:`LidarScan` is in the
counter-clockwise REP-103 sensor frame (x forward = device angle 0, y left):
``angle_ccw = (2*pi - angle_cw) mod 2*pi``. The mounting transform (sensor -> base_link, including an
upside-down mount, which mirrors the angles once more) belongs to the consumer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from .capsules import PointBatch

__all__ = [
    "LidarScan",
    "Revolution",
    "RevolutionLimits",
    "RevolutionAssembler",
    "REJECT_REASONS",
    "angular_coverage_deg",
    "check_revolution",
    "scan_from_revolution",
    "cw_deg_to_ccw_rad",
]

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
    """Raw points of one revolution in the device's convention (clockwise degrees, mm), arrival order.

    ``stamp_s`` (N,) is each point's estimated measurement time; ``implausible_steps`` counts the units
    the decoder dropped for implausible angle steps inside this revolution.
    """

    angle_deg: np.ndarray  # (N,) float64, clockwise
    distance_mm: np.ndarray  # (N,) float32, 0 = no return
    first_stamp_s: float
    last_stamp_s: float
    stamp_s: Optional[np.ndarray] = None
    implausible_steps: int = 0


#: Neighbouring points further apart than this many nominal sample spacings leave the sector between
#: them uncovered (a lost capsule at DenseBoost leaves a 4.5 deg hole, 40 spacings).
COVERAGE_GAP_SAMPLES = 4.0

REJECT_REASONS = ("too_few_points", "too_many_points", "angle_steps", "coverage")


@dataclass(frozen=True)
class RevolutionLimits:
    """What a complete, plausible revolution looks like.

    Attributes:
        expected_points: samples per revolution = sample rate / rotation rate (3200 at 32 kHz and 10 Hz).
        min_coverage_deg: the points must cover at least this much of the circle; the sector between
            angular neighbours more than :data:`COVERAGE_GAP_SAMPLES` nominal spacings apart is not
            covered (a missing sector must never read as free space).
        min_points_fraction / max_points_fraction: the point count must lie within these fractions of
            ``expected_points``. A sweep that grows past the upper bound without a wrap (motor stopped,
            data still flowing) is dropped as soon as it does.
        max_implausible_steps: more units dropped for implausible angle steps than this rejects the
            revolution.
    """

    expected_points: float
    min_coverage_deg: float = 330.0
    min_points_fraction: float = 0.8
    max_points_fraction: float = 1.25
    max_implausible_steps: int = 4

    def __post_init__(self) -> None:
        if not self.expected_points > 0:
            raise ValueError(f"expected_points must be > 0, got {self.expected_points}")
        if not 0.0 <= self.min_points_fraction <= 1.0 <= self.max_points_fraction:
            raise ValueError("need 0 <= min_points_fraction <= 1 <= max_points_fraction, got "
                             f"{self.min_points_fraction}, {self.max_points_fraction}")

    @classmethod
    def from_rates(cls, sample_period_s: float, rotation_hz: float, **bounds: Any) -> RevolutionLimits:
        """Limits for a scan mode's sample period (s) and the motor's rotation rate (Hz); ``bounds`` are
        the other fields."""
        return cls(expected_points=1.0 / (sample_period_s * rotation_hz), **bounds)

    @property
    def min_points(self) -> int:
        return int(math.ceil(self.min_points_fraction * self.expected_points))

    @property
    def max_points(self) -> int:
        return int(math.floor(self.max_points_fraction * self.expected_points))

    @property
    def coverage_gap_deg(self) -> float:
        return COVERAGE_GAP_SAMPLES * 360.0 / self.expected_points


def angular_coverage_deg(angle_deg: np.ndarray, gap_deg: float) -> float:
    """Degrees of the circle covered by points at ``angle_deg`` (any order, [0, 360)): 360 minus every
    gap between angular neighbours (the wrap-around gap included) that is wider than ``gap_deg``."""
    if angle_deg.shape[0] == 0:
        return 0.0
    a = np.sort(np.asarray(angle_deg, np.float64))
    gaps = np.diff(a, append=a[0] + 360.0)
    return float(360.0 - gaps[gaps > gap_deg].sum())


def check_revolution(rev: Revolution, limits: RevolutionLimits) -> Optional[tuple[str, str]]:
    """``None`` if ``rev`` is plausible, else ``(reason, detail)``; reason is one of :data:`REJECT_REASONS`."""
    n = rev.angle_deg.shape[0]
    if n < limits.min_points:
        return "too_few_points", f"{n} points < {limits.min_points} (expected {limits.expected_points:.0f})"
    if n > limits.max_points:
        return "too_many_points", f"{n} points > {limits.max_points} (expected {limits.expected_points:.0f})"
    if rev.implausible_steps > limits.max_implausible_steps:
        return "angle_steps", f"{rev.implausible_steps} implausible angle steps > {limits.max_implausible_steps}"
    coverage = angular_coverage_deg(rev.angle_deg, limits.coverage_gap_deg)
    if coverage < limits.min_coverage_deg:
        return "coverage", f"covers {coverage:.1f} deg < {limits.min_coverage_deg:.1f} deg"
    return None


RejectCallback = Callable[[str, str], None]


class RevolutionAssembler:
    """Cut a stream of :class:`PointBatch` into full revolutions, and publish only plausible ones.

    A revolution runs from one ``new_revolution`` point to the point before the next one. The first,
    partial, revolution after start-up (or after :meth:`reset`) is discarded, and so is a revolution
    whose consecutive points are more than ``max_gap_s`` apart (a stall: the angles no longer describe
    one sweep); both count in ``discarded``. With ``limits``, every finished revolution must pass
    :func:`check_revolution`, and a sweep growing past ``limits.max_points`` without a wrap is dropped
    at once; each rejection counts in ``rejected[reason]`` and is reported to ``on_reject(reason,
    detail)``. Without ``limits`` only ``max_points`` bounds a revolution. Counter: ``revolutions``.
    """

    def __init__(self, max_gap_s: float = 0.05, max_points: int = 20000,
                 limits: Optional[RevolutionLimits] = None, on_reject: Optional[RejectCallback] = None):
        self.max_gap_s = float(max_gap_s)
        self._max_points = int(max_points)
        self.limits = limits
        self.on_reject = on_reject
        self._chunks: list[PointBatch] = []
        self._count = 0
        self._implausible = 0
        self._started = False
        self._last_stamp: Optional[float] = None
        self.revolutions = 0
        self.discarded = 0
        self.rejected: dict[str, int] = {}

    @property
    def max_points(self) -> int:
        return self.limits.max_points if self.limits is not None else self._max_points

    def reset(self) -> None:
        if self._started and self._count:
            self.discarded += 1
        self._clear()
        self._started = False
        self._last_stamp = None

    def push(self, batch: PointBatch) -> list[Revolution]:
        n = len(batch)
        if n == 0:
            return []
        cuts = batch.new_revolution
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
        part = batch.slice(i0, i1)
        self._chunks.append(part)
        self._count += i1 - i0
        self._implausible += int(part.implausible_before.sum())
        if self._count > self.max_points:
            if self.limits is not None:
                self._reject("too_many_points", f"more than {self.max_points} points without a wrap near 0 deg")
            else:
                self.discarded += 1
            self._clear()
            self._started = False

    def _clear(self) -> None:
        self._chunks = []
        self._count = 0
        self._implausible = 0

    def _drop(self) -> None:
        if self._count:
            self.discarded += 1
        self._clear()

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        if self.on_reject is not None:
            self.on_reject(reason, detail)

    def _finish(self) -> Optional[Revolution]:
        if not self._started or self._count == 0:
            self._clear()
            return None
        pts = PointBatch.concat(self._chunks)
        rev = Revolution(pts.angle_deg, pts.distance_mm, float(pts.stamp_s[0]), float(pts.stamp_s[-1]),
                         pts.stamp_s, self._implausible)
        self._clear()
        problem = None if self.limits is None else check_revolution(rev, self.limits)
        if problem is not None:
            self._reject(*problem)
            return None
        self.revolutions += 1
        return rev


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
