"""Speed and separation monitoring: a speed limit from the distance to the nearest person and how
fast the gap can close, independent of the planner (ISO/TS 15066's protective separation distance,
for a mobile base).

For each moving track (:mod:`cfu.tracking`), at the time the command takes effect:

* ``d``: the gap between the robot's footprint rectangle and the person's disc, less
  ``position_sigma`` standard deviations of the track's position;
* ``v_h``: the person's speed towards the robot (the component along the line between them) plus
  ``speed_sigma`` standard deviations of its velocity, at least 0; a track whose velocity is not
  known yet (a person just seen) approaches at ``new_track_speed_mps``;
* ``c``: the cosine between the robot's direction of travel (forward or backward) and that line.

The robot at speed ``s`` may go on while the protective separation distance fits in the gap:

    S_p(s) = v_h (T_r + s / a)  +  c s T_r  +  c s^2 / (2 a)  +  margin  <=  d

(the person's approach during the reaction time ``T_r`` and the robot's stop ``s / a``, the
robot's own approach during the reaction and its braking distance, and a margin; driving away,
``c < 0``, the robot's own motion opens the gap while it stops). The highest such
``s`` is the limit, for each direction; where even ``s = 0`` does not fit (``v_h T_r + margin > d``)
the robot stops, and it stays stopped until every track is ``resume_margin_m`` clear of that for
``resume_after_s``. A robot that obeys the limit is at rest, or moving away, when a person who
keeps walking reaches it: *passive safety*, whatever the person does within the speed the
tracker measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SeparationConfig", "SeparationLimit", "SeparationMonitor", "footprint_gaps"]


@dataclass(frozen=True)
class SeparationConfig:
    enabled: bool = True
    #: T_r: from a person's move to the brake acting: a LiDAR revolution, a control cycle, the actuator.
    reaction_s: float = field(default=0.3, metadata={"range": (0.0, 5.0)})
    #: The deceleration the robot surely brakes at (below the plant's and the VESC's best).
    brake_decel_mps2: float = field(default=2.0, metadata={"range": (0.1, 20.0)})
    margin_m: float = field(default=0.1, metadata={"range": (0.0, 5.0)})
    position_sigma: float = field(default=1.0, metadata={"range": (0.0, 5.0)})
    speed_sigma: float = field(default=0.5, metadata={"range": (0.0, 5.0)})
    #: A track whose velocity is this uncertain (a person just seen, e.g. out of an occlusion) is
    #: taken to approach at ``new_track_speed_mps`` (ISO/TS 15066's 1.6 m/s walking speed).
    unsettled_vel_std_mps: float = field(default=0.6, metadata={"range": (0.0, 10.0)})
    new_track_speed_mps: float = field(default=1.6, metadata={"range": (0.0, 10.0)})
    resume_margin_m: float = field(default=0.1, metadata={"range": (0.0, 5.0)})
    resume_after_s: float = field(default=0.3, metadata={"range": (0.0, 30.0)})
    #: A robot at rest starts only where a stop would still fit this much later (accelerating to
    #: the actuator's slowest speed and braking again): a person walking at a standing robot finds it
    #: standing, not just setting off.
    start_s: float = field(default=0.3, metadata={"range": (0.0, 5.0)})
    #: For this long after the monitor stopped the robot it is "waiting" for people: the navigator
    #: does not take standing still or slow progress for being stuck (no backups into a crowd). A
    #: robot that drives among people but gets nowhere (orbiting its goal) is still stuck.
    waiting_hold_s: float = field(default=2.0, metadata={"range": (0.0, 60.0)})
    #: Someone within this gap: the navigator's recoveries do not end in ``stuck`` (among people,
    #: no progress is rarely for good; a latched stuck waits for a person to re-arm).
    people_near_m: float = field(default=1.5, metadata={"range": (0.0, 20.0)})


@dataclass(frozen=True)
class SeparationLimit:
    """The monitor's verdict: the highest |speed| forward and backward (``inf``: no limit),
    whether the robot must stop, and the nearest person's gap."""

    forward_mps: float = math.inf
    reverse_mps: float = math.inf
    stop: bool = False
    gap_m: float = math.inf
    reason: str = ""

    def for_speed(self, speed_mps: float) -> float:
        """The limit in the direction of ``speed_mps`` (forward for 0)."""
        return self.reverse_mps if speed_mps < 0.0 else self.forward_mps


def footprint_gaps(pose, length_m: float, width_m: float, rear_offset_m: float, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance [m] from the footprint rectangle at ``pose`` to each centre ``(M, 2)`` (0 inside),
    and the unit direction ``(M, 2)`` from the rectangle's nearest point to the centre (map frame;
    inside: from the rear axle)."""
    x, y, yaw = (float(v) for v in pose[:3])
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = centres[:, 0] - x, centres[:, 1] - y
    bx, by = c * dx + s * dy, -s * dx + c * dy
    qx = np.clip(bx, -rear_offset_m, length_m - rear_offset_m)
    qy = np.clip(by, -0.5 * width_m, 0.5 * width_m)
    ex, ey = bx - qx, by - qy
    dist = np.hypot(ex, ey)
    inside = dist < 1e-9
    ex = np.where(inside, bx, ex)
    ey = np.where(inside, by, ey)
    norm = np.maximum(np.hypot(ex, ey), 1e-9)
    ux, uy = ex / norm, ey / norm
    return dist, np.stack([c * ux - s * uy, s * ux + c * uy], axis=-1)


def _max_speed(c: np.ndarray, v_h: np.ndarray, d: np.ndarray, cfg: SeparationConfig) -> np.ndarray:
    """The highest s >= 0 with S_p(s) <= d, per track (0 where even a stop does not fit)."""
    a, tr = cfg.brake_decel_mps2, cfg.reaction_s
    qa = c / (2.0 * a)
    qb = v_h / a + c * tr
    qc = v_h * tr + cfg.margin_m - d
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = qb * qb - 4.0 * qa * qc
        # c > 0: the positive root of qa s^2 + qb s + qc = 0. c < 0 (driving away): S_p - d is a
        # downward parabola; it is <= 0 for every s when it never reaches 0 (disc < 0) or when
        # its maximum lies at s < 0 (qb <= 0); else below the smaller root.
        up = (-qb + np.sqrt(np.maximum(disc, 0.0))) / (2.0 * np.where(np.abs(qa) > 1e-12, qa, 1.0))
        linear = np.where(qb > 1e-12, -qc / np.maximum(qb, 1e-12), np.inf)
        away = np.where((disc < 0.0) | (qb <= 0.0), np.inf, up)
        root = np.where(qa > 1e-12, up, np.where(qa < -1e-12, away, linear))
    return np.where(qc > 0.0, 0.0, np.maximum(root, 0.0))


class SeparationMonitor:
    """See the module docstring. ``footprint``: a :class:`cfu.costs.FootprintSpec`."""

    def __init__(self, config: SeparationConfig, footprint):
        self.config = config
        self.footprint = footprint
        self._stopped = False
        self._clear_since: float | None = None
        self.stops = 0
        self.limited = 0
        self.last = SeparationLimit()
        self._last_stop_s = -math.inf

    def waiting(self, now_s: float) -> bool:
        """The monitor stopped the robot within the last ``waiting_hold_s``."""
        return now_s - self._last_stop_s <= self.config.waiting_hold_s

    def reset(self) -> None:
        self._stopped, self._clear_since = False, None

    def limit(self, now_s: float, pose, tracks: np.ndarray | None, lead_s: float = 0.0, at_rest: bool = False) -> SeparationLimit:
        """The limit at ``now_s`` for the robot at ``pose`` among ``tracks (M, 7)`` (map frame, see
        :data:`cfu.moving.TRACK_COLUMNS`) predicted ``lead_s`` ahead (when the command acts).
        ``at_rest``: the robot stands; it may only start where a stop still fits after
        ``start_s`` more (it needs that long to get going, and would be moving when reached)."""
        cfg = self.config
        if not cfg.enabled or tracks is None or len(tracks) == 0:
            return self._verdict(now_s, None)
        tr = np.asarray(tracks, np.float64)
        tr = tr[np.all(np.isfinite(tr), axis=1)]
        if tr.size == 0:
            return self._verdict(now_s, None)
        centres = tr[:, :2] + tr[:, 2:4] * lead_s
        fp = self.footprint
        dist, n = footprint_gaps(pose, fp.length_m, fp.width_m, fp.rear_offset_m, centres)
        d = dist - tr[:, 6] - cfg.position_sigma * tr[:, 4]
        v_h = np.maximum(-(tr[:, 2] * n[:, 0] + tr[:, 3] * n[:, 1]) + cfg.speed_sigma * tr[:, 5], 0.0)
        v_h = np.where(tr[:, 5] > cfg.unsettled_vel_std_mps, np.maximum(v_h, cfg.new_track_speed_mps), v_h)
        yaw = float(pose[2])
        c = math.cos(yaw) * n[:, 0] + math.sin(yaw) * n[:, 1]  # forward travel towards each person
        fwd, rev = _max_speed(c, v_h, d, cfg), _max_speed(-c, v_h, d, cfg)
        slack = d - (v_h * (cfg.reaction_s + (cfg.start_s if at_rest else 0.0)) + cfg.margin_m)  # > 0: a stop fits
        return self._verdict(now_s, (fwd, rev, d, slack))

    def _verdict(self, now_s: float, per_track) -> SeparationLimit:
        cfg = self.config
        if per_track is None:
            fwd = rev = np.inf
            gap, slack, nearest = math.inf, math.inf, -1
        else:
            f, r, d, s = per_track
            fwd, rev = float(f.min()), float(r.min())
            nearest = int(np.argmin(d))
            gap, slack = float(d[nearest]), float(s.min())
        inside = slack <= 0.0
        if inside:
            if not self._stopped:
                self.stops += 1
            self._stopped, self._clear_since = True, None
        elif self._stopped:
            if slack > cfg.resume_margin_m:
                if self._clear_since is None:
                    self._clear_since = now_s
                if now_s - self._clear_since >= cfg.resume_after_s - 1e-9:
                    self._stopped, self._clear_since = False, None
            else:
                self._clear_since = None
        if self._stopped:
            self._last_stop_s = now_s
            self.last = SeparationLimit(0.0, 0.0, True, gap, f"person {gap:.2f} m away: stopped (protective separation)")
        else:
            if math.isfinite(min(fwd, rev)):
                self.limited += 1
            self.last = SeparationLimit(fwd, rev, False, gap, "")
        return self.last
