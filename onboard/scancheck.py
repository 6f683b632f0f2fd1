"""The LiDAR against the pose: each scan must agree with its predecessor moved by the pose change.

:class:`LidarPlausibility` looks at one scan at a time (enough returns, not the same ranges again),
so a LiDAR that lies *plausibly* passes it: a stuck buffer with a few millimetres of jitter, a scan
that reads 7.9 m everywhere (open space), a sector that goes dark, ranges that turn or shift while
the robot stands. Each of these is a scan that does not follow the robot's motion, and the pose
source (Vicon) is independent of the LiDAR. :class:`ScanMotionCheck` therefore predicts each scan
from the previous one and the pose change between the two scans' mid-times (the sensor poses:
the robot's pose at the mid-time composed with ``lidar.mount``) and compares per direction:

* **the prediction**: the previous scan's returns, transformed into the new sensor frame, binned
  by bearing into ``BINS`` (1 deg) bins, the nearest per bin (a z-buffer). O(N) for N beams, no
  search: each hypothesis is one vectorised transform and one ``np.minimum.at``;
* **matched bins**: a bin matches when the new scan's nearest return in it lies within
  ``tol_m + TOL_PER_M * range`` of the prediction in that bin or either neighbour (the neighbours
  absorb the 1 deg binning, the pose's timing error during a turn and the bins at an oblique wall,
  where the range changes fast with the bearing);
* **hypotheses**: the pose's motion ``D`` (within its timing error: the best of ``D``, ``D``
  turned by +-``POSE_YAW_TOL_RAD``, and ``D`` -+ half a scan times the change of velocity between
  the scans, which a sweep's beams see and the simulator's snapshot at the revolution's start
  sees fully), no motion at all, and ``D`` moved by +-``alt_shift_m`` along x
  and y and turned by +-``alt_yaw_rad``. A genuine scan matches ``D`` best: its matched bins are
  those of the world. If another hypothesis explains ``gain_fraction`` of the paired bins more
  than ``D`` does, the scan moved otherwise than the pose said: ``lidar frozen`` when the winner is
  "no motion" (the scan stays while the pose moves: a stuck buffer, with or without jitter; "no
  motion" is an alternative only once the pose moved 2 x ``tol_m`` or 2 x ``POSE_YAW_TOL_RAD``
  from the reference, nearer it is the pose's own hypothesis), else ``lidar motion mismatch`` (the
  scan moves while the pose does not, or otherwise than it). Comparing hypotheses, not an
  absolute residual, keeps people out of it: a person moving across the scan mismatches every
  hypothesis alike, and the walls decide; and the winner must explain ``EXPLAINED_FRACTION`` of
  what the pose's motion leaves unmatched (a dense crowd walking one way leaves most of it).
  Where the people tracker runs, the bearings of its tracks (each disc, at both scans' times, with
  ``PEOPLE_MARGIN_M``) are left out of every test: a dense crowd that walks one way could otherwise
  follow an alternative hypothesis in enough bins (the crowd evaluation's non-reactive crossings at
  0.2-0.3 people per m^2 latched ``lidar motion mismatch`` at a standing robot), and a person who
  steps aside uncovers the wall behind them (``lidar walls lost``). The tracker drops segments too
  big or flat to be a person, so a wall that moves with a lying sensor is never masked;
  The verdict waits (``steady`` false) while the velocity changes by more than 1 m/s or the yaw
  rate by more than 0.7 rad/s between the scans: the timing hypotheses are first-order;
* **lost structure**: bins where the prediction has a wall within ``max_range_m`` (every
  neighbour) and the new scan has beams there but no return at all (``lidar dark sector``; a
  scanner with less than 360 deg has no sector behind it to go dark), or its return lies
  more than ``wall_lost_margin_m`` beyond the prediction and both neighbours (``lidar walls lost``:
  the scan sees through walls that were there 0.1 s ago). Either trips at ``lost_fraction`` of the
  predicted bins and at least ``lost_min_deg`` of bins; people uncover a few bins at their edges
  as they move, far fewer than that.

One disagreeing pair latches (the fault names the pair's verdict): the next tick brakes, so a fault
that starts in a revolution is caught by the end of the next one and a tick later, <= 0.1 + 0.1 +
0.1 s at 10 Hz (docs/safety.md). A scan the check refuses does not become the reference: the next
one is compared with the last scan that passed, while that is at most ``max_gap_s`` old (older, the
new scan becomes the reference unchecked: after a gap or a fault the prediction is stale). While
the robot creeps, a reference it has not moved away from is kept a scan longer (``REF_HOLD_S``),
so that a stuck buffer meets a pose change it can be told from. A scan whose end the poses do
not reach (``POSE_LAG_S``: the pose source stopped) is not compared.

What it cannot see: motion along a featureless corridor (every hypothesis along it matches alike:
the gain test stays silent, as a scan matcher would), a stuck buffer while the robot moves less than
2 x ``tol_m`` in two scans (below 0.3 m/s: ``D`` and "no motion" predict the same; the exact repeat
is still :class:`LidarPlausibility`'s), a scene that drifts slower than the hypotheses' steps per
scan, and changes in a sector narrower than ``lost_min_deg``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from cfu.perception import compose_pose, relative_pose

from .estimation import StampedPose

__all__ = ["ScanMotionCheck"]

#: Bearing bins of the per-direction comparison (1 deg; an S2 gives ~4.4 beams per bin at 1600).
BINS = 360
#: The tolerance grows with the range (S2: accuracy ~1 % of the range; scan-to-scan changes less).
TOL_PER_M = 0.005
#: A gain or mismatch verdict needs this many bins with a return in both scans (10 % of the circle):
#: fewer (an open hall, returns beyond ``max_range_m``) constrain nothing.
MIN_PAIRED_BINS = 36
#: No comparison across a pose change larger than this between two scans (1 m, 0.5 rad in 0.1 s is
#: no driving: a pose jump or a re-lock, which the pose check owns; the prediction would be noise).
MAX_STEP_M, MAX_STEP_RAD = 1.0, 0.5
#: The pose's motion is taken as D turned by up to this much (the best of D, D +- it): the scan's and
#: the pose's clocks and the S2's sweep put the pose change 0.05 s apart in time at worst, 2 deg
#: at a yaw rate changing by 0.7 rad/s within a scan (the simulator's scan is a snapshot at the
#: revolution's start). A translation error of the same origin mismatches every hypothesis alike.
POSE_YAW_TOL_RAD = 0.035
#: A verdict needs the winning alternative to explain this share of the bins that the pose's motion
#: leaves unmatched, not only more bins: a scan that moved as a whole leaves little to either side
#: (lockstep: stuck 100 %, turning 6 deg a scan 63-98 %, sliding 0.1 m a scan 83-87 %), while a dense
#: crowd walking one way, which an alternative may follow in its bins, leaves the people's residual
#: to every hypothesis (the crowd evaluation's 0.3 people/m^2 crossing: 41 % at the largest gain,
#: 0.21; the largest share, 78 %, at a gain of 0.12).
EXPLAINED_FRACTION = 0.6
#: A scan is compared only while the poses reach its end but for this (Vicon at 100 Hz and its
#: latency of a few ms): a pose source that stopped is the stale check's, and the pose buffer's
#: last pose held still would read as a scan that moves while the robot does not.
POSE_LAG_S = 0.03
#: Turning faster than this (rad/s) at either scan of a pair, a late stamp's heading error looks
#: like a rotated scene, and the check gives no ``lidar motion mismatch`` verdict (the frozen and
#: lost-structure tests still run): in real time beside two busy loops, the S-turn latched it in 5
#: of 25 runs with the timing hypotheses alone (yaw rates up to 1.8 rad/s at 1.5 m/s), and in 2 of
#: 19 with the gate on the newer scan's yaw rate alone (a turn ending between the two scans).
#: Driving straight, standing, or turning slowly (the attack suite's rows), the first mismatch latches.
TURNING_RADPS = 0.5
#: A reference that the robot has not moved away from (2 x ``tol_m``, 2 x ``POSE_YAW_TOL_RAD``) is
#: kept until it is this old (two scans at 10 Hz), and compared with the next scan.
REF_HOLD_S = 0.15
#: Returns nearer than this are not compared, and a wall predicted nearer does not count for the
#: lost-structure tests: what is that near is a person at the robot (at a robot's speed beside it,
#: it matches "no motion"; at the window, nearer than the S2's 5 cm, it reads no return) or the
#: robot's own cover, not the structure that the pose's motion must explain.
STRUCTURE_MIN_M = 0.5
#: A tracked person's bearings are masked out to their disc's radius, their position's 2 sigma and
#: this (the disc's edge beams and the person's motion within a scan's timing error).
PEOPLE_MARGIN_M = 0.25


class ScanMotionCheck:
    """Successive scans against the pose change between them (see the module docstring).

    Args:
        mount: (3,) the LiDAR's pose in the robot frame (x_m, y_m, yaw_rad).
        min_range_m, max_range_m: the returns compared (nearer: the body; farther: unmapped, and a
            1 deg bin is wider than the tolerance there). Returns out to the driver's range still
            count as "a return" for the dark-sector test.
        tol_m: a bin matches within ``tol_m + TOL_PER_M * range``.
        gain_fraction: an alternative hypothesis that matches this share of the paired bins more
            than the pose's motion is a verdict.
        alt_shift_m, alt_yaw_rad: the alternative hypotheses' steps from the pose's motion.
        lost_fraction, lost_min_deg, wall_lost_margin_m: the lost-structure tests.
        max_gap_s: the oldest reference a scan is compared with.
        time_tol_s: how far a scan's stamp may be off its sensing time, relative to its reference's
            (the driver stamps a revolution when its bytes are read: a reader thread that a loaded
            CPU holds back stamps it late). While the robot turns at a yaw rate w the pose's
            hypotheses include the heading error +-w time_tol_s: a real S-turn at 1.5 rad/s read
            0.1 rad off its pose in real time beside two busy loops (2 of 3 runs latched
            ``lidar motion mismatch``). A rotation of the scene faster than that turn's error is
            still a mismatch; driving straight nothing changes.
    """

    def __init__(self, mount, min_range_m: float, max_range_m: float, tol_m: float, gain_fraction: float, alt_shift_m: float,
                 alt_yaw_rad: float, lost_fraction: float, lost_min_deg: float, wall_lost_margin_m: float, max_gap_s: float,
                 time_tol_s: float = 0.1):
        self.mount = np.asarray(mount, dtype=np.float64)
        self.min_range_m, self.max_range_m = float(min_range_m), float(max_range_m)
        self.tol_m, self.gain_fraction = float(tol_m), float(gain_fraction)
        s, a, e = float(alt_shift_m), float(alt_yaw_rad), POSE_YAW_TOL_RAD
        self.alt_shift_m, self.alt_yaw_rad = s, a
        # D (+) each of these: the pose's motion within its yaw error, and the alternatives
        self._pose_steps = np.array([[0, 0, 0], [0, 0, e], [0, 0, -e]], np.float64)
        self._alt_steps = np.array([[s, 0, 0], [-s, 0, 0], [0, s, 0], [0, -s, 0], [0, 0, a], [0, 0, -a]], np.float64)
        self.lost_fraction = float(lost_fraction)
        self.lost_min_bins = math.ceil(lost_min_deg * BINS / 360.0)
        self.wall_lost_margin_m = float(wall_lost_margin_m)
        self.max_gap_s = float(max_gap_s)
        self.time_tol_s = float(time_tol_s)
        # (mid time, sensor pose (3,), points (M, 2) sensor frame, velocity (vx, vy, yaw rate))
        self._ref: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.checked = 0  # scans compared with a reference
        self.uncovered = 0  # scans not compared: the poses did not reach their end (a stale pose source)
        self.unsteady = 0  # of those, compared without the motion verdict (the velocity changed too fast)
        self.stats: dict[str, float] = {}  # the last comparison's figures (diagnostics, the benchmark)
        self.turning_mismatches = 0  # mismatches read while turning, given no verdict (TURNING_RADPS)

    @staticmethod
    def _bin(angles_rad: np.ndarray) -> np.ndarray:
        """Bin indices of angles in [-pi, 3 pi) (float32: the hot path)."""
        return (((angles_rad + np.float32(np.pi)) * np.float32(BINS / (2 * np.pi))).astype(np.int32)) % BINS

    def check(self, ranges_m: np.ndarray, angles_rad: np.ndarray, mid_s: float, duration_s: float,
              pose_at: Callable[[float], StampedPose | None], people: np.ndarray | None = None) -> str | None:
        """The fault name (``lidar dark sector``, ``lidar walls lost``, ``lidar frozen``,
        ``lidar motion mismatch``) for a scan (``(N,)`` ranges and CCW angles, sensor frame) whose
        mid-time is ``mid_s``, or None. ``pose_at(t)``: the robot's pose at ``t`` (the pose buffer's
        interpolation), at the mid-time and half a scan either side (the velocity). ``people``: the
        tracker's tracks ``(M, 7)`` at ``mid_s`` (map frame, :data:`cfu.moving.TRACK_COLUMNS`),
        whose bearings no test uses (the module docstring)."""
        r = np.asarray(ranges_m, dtype=np.float32)
        a = np.asarray(angles_rad, dtype=np.float32)
        h = 0.5 * duration_s if duration_s > 0.0 else 0.05
        pose, before, after = pose_at(mid_s), pose_at(mid_s - h), pose_at(mid_s + h)
        if pose is None or before is None or after is None or r.shape != a.shape:
            self._ref = None
            return None
        if after.stamp_s < mid_s + h - POSE_LAG_S or after.stamp_s - before.stamp_s <= 0.0:
            self.uncovered += 1  # the pose there is not known (yet): no comparison, the reference stays
            return None
        sensor, s0, s1 = (compose_pose(np.array([p.x_m, p.y_m, p.yaw_rad]), self.mount) for p in (pose, before, after))
        # the sensor's velocity (world frame) and yaw rate at the mid-time
        vel = np.array([s1[0] - s0[0], s1[1] - s0[1], (s1[2] - s0[2] + math.pi) % (2 * math.pi) - math.pi]) / (after.stamp_s - before.stamp_s)
        returned = np.isfinite(r) & (r > 0.0)  # any return, the body's included: not dark
        near = returned & (r >= self.min_range_m) & (r <= self.max_range_m)
        pts = np.stack([r[near] * np.cos(a[near]), r[near] * np.sin(a[near])], axis=-1)  # (M, 2) float32
        ref, self.stats = self._ref, {}
        fault, keep = None, False
        if ref is not None and 0.0 < mid_s - ref[0] <= self.max_gap_s:
            d = relative_pose(ref[1], sensor)  # the new sensor pose in the reference's frame
            if math.hypot(d[0], d[1]) <= MAX_STEP_M and abs(d[2]) <= MAX_STEP_RAD:
                # The pose change's error from the scans' timing, half a scan times the change of
                # velocity (reference frame): a sweep's beams see D -+ it, a snapshot at the
                # revolution's start (the simulator's) D - it.
                dv = vel - ref[3]
                c0, s0_ = math.cos(ref[1][2]), math.sin(ref[1][2])
                corr = h * np.array([c0 * dv[0] + s0_ * dv[1], -s0_ * dv[0] + c0 * dv[1], dv[2]])
                steady = math.hypot(corr[0], corr[1]) <= 0.5 * self.alt_shift_m and abs(corr[2]) <= POSE_YAW_TOL_RAD
                # the stamps' error while turning: the heading off by the yaw rate times up to time_tol_s
                yaw_rate = max(abs(vel[2]), abs(ref[3][2]))  # at either scan: the turn may end between them
                turn = yaw_rate * self.time_tol_s
                late = np.array([[0, 0, turn], [0, 0, -turn], [0, 0, 0.5 * turn], [0, 0, -0.5 * turn]], np.float64)
                pose_hyp = np.concatenate([compose_pose(np.broadcast_to(d, self._pose_steps.shape), self._pose_steps),
                                           [d - corr, d - 0.5 * corr, d + 0.5 * corr],
                                           compose_pose(np.broadcast_to(d, late.shape), late)])
                # "no motion" is an alternative only when every hypothesis of the pose moved more than its noise
                moved = bool(np.all((np.hypot(pose_hyp[:, 0], pose_hyp[:, 1]) >= 2.0 * self.tol_m) | (np.abs(pose_hyp[:, 2]) >= 2.0 * POSE_YAW_TOL_RAD)))
                masked = self._people_bins(people, sensor, mid_s - ref[0])
                fault = self._compare(ref[2], d, pose_hyp, r, a, returned, near, steady, moved, masked)
                if fault == "lidar motion mismatch" and yaw_rate > TURNING_RADPS:
                    self.turning_mismatches += 1  # turning: no verdict (the stamps' timing, see TURNING_RADPS)
                    fault = None
                self.stats.update(yaw_rate_radps=round(float(vel[2]), 3), speed_mps=round(math.hypot(vel[0], vel[1]), 3),
                                  dt_s=round(mid_s - ref[0], 4), duration_s=round(float(duration_s), 4))
                self.checked += 1
                self.unsteady += not steady
                # creeping: keep the reference a scan longer, so that a stuck scan meets a pose change
                # it can be told from (2 x tol_m in two scans: >= 0.3 m/s)
                keep = not moved and mid_s - ref[0] < REF_HOLD_S
        if fault is None and not keep:
            self._ref = (mid_s, sensor, pts, vel)
        return fault

    @classmethod
    def _people_bins(cls, people: np.ndarray | None, sensor: np.ndarray, dt_s: float) -> np.ndarray | None:
        """``(BINS,)`` True at the bearings (from the new sensor pose) of each track's disc, where it
        is now and where it was ``dt_s`` earlier; None without tracks."""
        if people is None or len(people) == 0:
            return None
        tr = np.asarray(people, np.float64)
        tr = tr[np.all(np.isfinite(tr), axis=1)]
        if len(tr) == 0:
            return None
        centres = np.concatenate([tr[:, :2], tr[:, :2] - tr[:, 2:4] * dt_s])
        reach = np.tile(tr[:, 6] + 2.0 * tr[:, 4] + PEOPLE_MARGIN_M, 2)
        dx, dy = centres[:, 0] - sensor[0], centres[:, 1] - sensor[1]
        rho = np.hypot(dx, dy)
        bearing = np.arctan2(dy, dx) - sensor[2]
        half = np.arcsin(np.clip(reach / np.maximum(rho, 1e-9), 0.0, 1.0))  # a disc over the sensor: every bearing
        lo = np.floor((bearing - half + np.pi) * (BINS / (2 * np.pi))).astype(np.int64)
        hi = np.floor((bearing + half + np.pi) * (BINS / (2 * np.pi))).astype(np.int64)
        mask = np.zeros(BINS, bool)
        for first, last in zip(lo, hi):
            mask[np.arange(first, last + 1) % BINS] = True
        return mask

    def _compare(self, ref_pts: np.ndarray, d: np.ndarray, pose_hyp: np.ndarray, r, a, returned, near, steady: bool,
                 moved: bool, masked: np.ndarray | None = None) -> str | None:
        # The new scan per bin: its nearest compared return, and whether the bin has any return.
        b = self._bin(a)
        q = np.full(BINS, np.inf, np.float32)
        np.minimum.at(q, b[near], r[near])
        if masked is not None:
            q[masked] = np.inf  # people's bearings: neither matched nor paired
        q_any = np.full(BINS, np.inf, np.float32)
        np.minimum.at(q_any, b[returned], r[returned])
        beams = np.zeros(BINS, bool)  # bearings this scanner has beams at (an S2: all; a 180-degree one: half)
        beams[b] = True
        q[q < STRUCTURE_MIN_M] = np.inf
        # The prediction under each hypothesis h: the reference's points in the frame D_h.
        nc = len(pose_hyp)  # rows: the pose's hypotheses, "no motion", the alternatives
        hyp = np.concatenate([pose_hyp, np.zeros((1, 3)), compose_pose(np.broadcast_to(d, self._alt_steps.shape), self._alt_steps)])
        hyp = hyp.astype(np.float32)
        c, s = np.cos(hyp[:, 2:3]), np.sin(hyp[:, 2:3])
        dx, dy = ref_pts[None, :, 0] - hyp[:, 0:1], ref_pts[None, :, 1] - hyp[:, 1:2]
        x, y = c * dx + s * dy, -s * dx + c * dy
        pr = np.hypot(x, y)
        pb = self._bin(np.arctan2(y, x)) + BINS * np.arange(len(hyp))[:, None]
        pred: np.ndarray = np.full(len(hyp) * BINS, np.inf, np.float32)
        np.minimum.at(pred, pb.ravel(), pr.ravel())
        pred = pred.reshape(len(hyp), BINS)
        neigh = np.stack([np.roll(pred, 1, axis=1), pred, np.roll(pred, -1, axis=1)])  # (3, H, BINS)
        with np.errstate(invalid="ignore"):
            err = np.min(np.abs(neigh - q[None, None, :]), axis=0)  # (H, BINS); inf where either side is empty
        ok = err <= self.tol_m + TOL_PER_M * q
        if masked is not None:
            ok[:, masked] = False  # (a bin with no return "matches" any prediction: not these)
        matched = ok.sum(axis=1)
        paired = int((np.isfinite(q) & np.isfinite(pred[0])).sum())
        # "No motion" is an alternative only when the pose moved more than its noise: nearer, it is the
        # pose's own hypothesis (and it would win on sampling alone: the same beams in the same bins).
        consistent = int(matched[:nc + (not moved)].max())
        # Lost structure under D: a wall predicted in the bin and both neighbours.
        walls = np.all((neigh[:, 0] <= self.max_range_m) & (neigh[:, 0] >= STRUCTURE_MIN_M), axis=0)
        if masked is not None:
            walls &= ~masked  # what a person hid or uncovers is no lost structure
        n_walls = int(walls.sum())
        dark = int((walls & beams & ~np.isfinite(q_any)).sum())  # no beams there is no sector gone dark
        beyond = int((walls & np.isfinite(q_any) & (q_any > neigh[:, 0].max(axis=0) + self.wall_lost_margin_m)).sum())
        gain = (matched[nc:] - consistent) / max(paired, 1)
        best = int(np.argmax(gain))
        self.stats = {"paired": paired, "matched_D": consistent, "matched_still": int(matched[nc]), "gain": float(gain[best]),
                      "best": best, "walls": n_walls, "dark": dark, "beyond": beyond, "steady": steady,
                      "masked": 0 if masked is None else int(masked.sum())}
        lost = max(self.lost_min_bins, self.lost_fraction * n_walls)
        if dark >= lost:
            return "lidar dark sector"
        if beyond >= lost:
            return "lidar walls lost"
        residual_pose, residual_best = paired - consistent, paired - int(matched[nc + best])
        self.stats["explained"] = 1.0 - residual_best / max(residual_pose, 1)
        if (steady and paired >= MIN_PAIRED_BINS and gain[best] >= self.gain_fraction
                and residual_best <= (1.0 - EXPLAINED_FRACTION) * residual_pose):
            return "lidar frozen" if best == 0 else "lidar motion mismatch"
        return None
