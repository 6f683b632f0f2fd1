"""Multi-target tracking of people (and other things that move) from one 2-D LiDAR.

The runtime calls :meth:`Tracker.update` once per revolution with the scan's returns in the
world (map) frame, in beam order, and reads :meth:`Tracker.moving`: the confirmed moving tracks
predicted to the planning time, for the dynamic-obstacle critic and the speed-and-separation
limit. One update is:

1. **Static returns.** A return within ``prior_clearance_m`` of an occupied cell of the prior
   map (its edge clearance, :attr:`cfu.maps.OccupancyGrid.clearance_m`, a distance transform) is
   explained by the map. A return in a cell (or one of its 8 neighbours) of the *recent-scans
   memory* that was hit in at least ``static_threshold`` of the recent scans is static too: the
   memory is a world-frame grid of exponentially decayed hit rates (time constant
   ``static_tau_s``) in a square window of ``static_window_m`` around the sensor, shifted by whole
   cells when the sensor drives away from its centre. A thing seen in every scan becomes static
   after ``static_tau_s * ln(1 / (1 - static_threshold))`` (1.4 s at the defaults). The returns of
   a track that has moved do not feed the memory, so a person who stops stays a track; a person
   standing still since before the robot saw them is structure until they move (then the cells
   ahead of them are fresh, and they are a moving track about 0.5 s after they start).
2. **Segments.** All finite returns, in beam order, are cut where two consecutive ones are more
   than ``segment_gap_m`` apart (the first and last beams are neighbours: the scan is a ring).
   Static returns are judged per segment, not taken out before cutting: a wall the memory has
   half absorbed would otherwise leave fragments that slide along it as the robot drives. A
   segment is dropped when at least half of its returns are static, when it has fewer than
   ``min_points`` returns, when its extent (bounding-box diagonal) is above
   ``max_object_size_m``, or when it does not bulge towards the sensor by ``min_bulge_ratio`` of
   its chord (a straight piece of wall, e.g. one seen between two people, does not). A person
   within ``segment_gap_m`` of a wall is one segment with it, and not seen.
3. **Detections.** A segment is the near side of a disc. Its radius comes from the chord between
   its end returns (corrected for the beams' spacing and the disc's nearness), clipped to
   ``[radius_m / 2, max_object_size_m / 2]``. Its centroid lies in front of the disc's centre:
   for beams uniform in angle, a disc of radius ``r`` at distance ``d`` seen from far has its
   returns uniform across its width, at depth ``sqrt(r^2 - y^2)`` in front of the centre, so the
   centroid is ``pi r / 4`` in front; nearer, the factor grows towards 1 (``_CENTRE_OFFSET``
   tabulates it from the exact ray-disc geometry). The centre is the centroid moved that far
   away from the sensor.
4. **Tracks.** A constant-velocity Kalman filter per track (state ``x, y, vx, vy``; the
   acceleration is white, constant over each interval, std ``accel_std_mps2``; isotropic
   measurement noise ``measurement_std_m``, so x and y share one 2 x 2 covariance). All tracks
   are predicted to the scan's stamp, those not seen for more than ``delete_after_s`` deleted,
   and the detections assigned to tracks by :func:`scipy.optimize.linear_sum_assignment`
   minimising the negative log-likelihood ``d^2 / S + 2 ln S`` over the pairs within the gate.
   **The gate is in metres and in standard deviations**: a detection farther than ``gate_m``
   from a track's predicted position, or more than ``gate_sigma`` of the innovation's standard
   deviations (``d^2 / S > gate_sigma^2``), is never that track's: a well-tracked person does
   not jump 0.8 m against its own velocity in a scan, however near another person's return is
   (in a crowd, the track of a person walking through a standing robot, unseen from inside,
   would otherwise take the next person's return and its velocity with it). A track not
   seen for a while has a wider gate (its covariance grew). A detection no track takes starts
   a track. A track is confirmed after ``confirm_hits`` detections; faster than
   ``max_speed_mps`` it is no person (a wrong association) and is re-initialised at its
   detection.
5. **Moving.** A confirmed track becomes moving at ``min_moving_speed_mps`` and stops being
   moving below ``stop_speed_mps`` (hysteresis: the speed estimate of a walking person wobbles).

Bad input never raises: non-finite returns are dropped, a scan whose stamp does not increase
(or whose sensor position is not finite) is skipped, an empty scan lets the tracks coast;
:attr:`Tracker.counters` counts each. Cost: O(N) numpy per update for N returns, plus
O(cells) for the memory's decay, plus a loop-free assignment over tracks x detections.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from .grid import OccupancyGrid, bilinear

__all__ = ["TRACK_FIELDS", "Track", "Tracker", "TrackerConfig", "disc_centre_offset"]

F32 = np.float32

#: Columns of :meth:`Tracker.moving`.
TRACK_FIELDS: tuple[str, ...] = ("x_m", "y_m", "vx_mps", "vy_mps", "pos_std_m", "vel_std_mps", "radius_m")

#: The scan period assumed for the first scan's (and a late scan's) weight in the memory (10 Hz).
NOMINAL_PERIOD_S = 0.1
#: How much of a new detection's radius a track's radius takes (exponential average).
RADIUS_SMOOTHING = 0.3
_INFEASIBLE = 1e9


@dataclass(frozen=True)
class TrackerConfig:
    """People tracking from the LiDAR (see the module docstring for how each key is used)."""

    enabled: bool = True  # track what moves in the scans (people)
    segment_gap_m: float = field(default=0.3, metadata={"range": (0.01, 5.0)})  # neighbouring returns farther apart start a new segment
    min_points: int = field(default=3, metadata={"range": (1, 10_000)})  # segments with fewer returns are noise
    max_object_size_m: float = field(default=1.2, metadata={"range": (0.05, 20.0)})  # segments larger than this are structure, not people
    #: How far a segment bulges towards the sensor from its chord, as a share of the chord: about
    #: 0.5 for the near side of a disc (0.2 for a quarter of it), 0 for a straight piece of wall.
    min_bulge_ratio: float = field(default=0.1, metadata={"range": (0.0, 1.0)})
    prior_clearance_m: float = field(default=0.25, metadata={"range": (0.0, 5.0)})
    #: Returns farther than this from the sensor are never detections (they still teach the memory):
    #: far returns carry the scan's motion-compensation error (a turn of 1 rad/s mis-stamped by
    #: 50 ms moves a return 6 m away by 0.3 m), which walls then show as motion; at 6 m a person
    #: closing at 2.6 m/s is still 2.3 s away.
    max_range_m: float = field(default=6.0, metadata={"range": (0.1, 100.0)})
    static_cell_m: float = field(default=0.1, metadata={"range": (0.01, 2.0)})
    #: Side of the memory's square window, centred near the sensor: at least twice the LiDAR's range
    #: (12 m) plus the re-centring slack (a quarter of the window).
    static_window_m: float = field(default=32.0, metadata={"range": (1.0, 500.0)})
    static_tau_s: float = field(default=2.0, metadata={"range": (0.01, 600.0)})
    static_threshold: float = field(default=0.5, metadata={"range": (0.01, 1.0)})
    gate_m: float = field(default=1.0, metadata={"range": (0.01, 20.0)})  # a detection farther from a track's prediction is never its
    #: and none farther than this many of the innovation's standard deviations (4: 99.97 % of a chi^2 with 2 degrees of freedom)
    gate_sigma: float = field(default=4.0, metadata={"range": (0.5, 100.0)})
    confirm_hits: int = field(default=3, metadata={"range": (1, 1000)})
    delete_after_s: float = field(default=0.6, metadata={"range": (0.0, 60.0)})
    accel_std_mps2: float = field(default=2.0, metadata={"range": (0.0, 100.0)})
    measurement_std_m: float = field(default=0.08, metadata={"range": (1e-4, 10.0)})
    radius_m: float = field(default=0.25, metadata={"range": (0.01, 5.0)})
    min_moving_speed_mps: float = field(default=0.25, metadata={"range": (0.0, 50.0)})
    stop_speed_mps: float = field(default=0.15, metadata={"range": (0.0, 50.0)})  # moving -> not below this
    max_speed_mps: float = field(default=3.0, metadata={"range": (0.01, 100.0)})

    def __post_init__(self) -> None:
        if self.stop_speed_mps > self.min_moving_speed_mps:
            raise ValueError(f"stop_speed_mps ({self.stop_speed_mps}) must not exceed min_moving_speed_mps ({self.min_moving_speed_mps})")
        if self.min_moving_speed_mps >= self.max_speed_mps:
            raise ValueError(f"min_moving_speed_mps ({self.min_moving_speed_mps}) must be below max_speed_mps ({self.max_speed_mps})")
        if self.static_window_m < 4 * self.static_cell_m:
            raise ValueError(f"static_window_m ({self.static_window_m}) must hold at least 4 cells of static_cell_m ({self.static_cell_m})")


@dataclass(frozen=True)
class Track:
    """One track at ``stamp_s`` (a snapshot; :attr:`Tracker.tracks` builds them)."""

    id: int
    state: np.ndarray  # (4,) x_m, y_m, vx_mps, vy_mps, world frame
    covariance: np.ndarray  # (4, 4) of ``state``
    radius_m: float
    hits: int  # detections since birth (or re-initialisation)
    age_s: float  # since birth
    missed_s: float  # since the last detection
    confirmed: bool
    moving: bool
    stamp_s: float


def _centre_offset_table(n_ratios: int = 96, n_beams: int = 4001) -> tuple[np.ndarray, np.ndarray]:
    """``(t, k)``: for a disc of radius ``r`` whose returns' centroid is at distance ``c`` from the
    sensor (``t = r / c``), the centre is ``k * r`` behind the centroid. Beams uniform in angle
    over the visible arc, exact ray-disc ranges (disc at distance 1, radius ``s``)."""
    s = np.linspace(1e-4, 0.98, n_ratios)[:, None]
    alpha = np.arcsin(s)
    phi = ((np.arange(n_beams) + 0.5) / n_beams * 2.0 - 1.0) * alpha
    rho = np.cos(phi) - np.sqrt(np.maximum(s * s - np.sin(phi) ** 2, 0.0))
    xbar = (rho * np.cos(phi)).mean(axis=1)
    s = s[:, 0]
    return s / xbar, (1.0 - xbar) / s


_T_TABLE, _K_TABLE = _centre_offset_table()


def disc_centre_offset(radius_m: np.ndarray, centroid_range_m: np.ndarray) -> np.ndarray:
    """How far behind the centroid of its returns a disc's centre lies [m], along the ray:
    ``pi r / 4`` far away, up to ``r`` close by (see the module docstring)."""
    r = np.asarray(radius_m, dtype=np.float64)
    t = r / np.maximum(np.asarray(centroid_range_m, dtype=np.float64), 1e-6)
    return r * np.interp(t, _T_TABLE, _K_TABLE)


class _StaticMemory:
    """The recent-scans memory: decayed hit rates in a world-frame window around the sensor.

    ``rate[i, j]`` is cell ``(ox + i, oy + j)`` (x along the first axis), cell ``(a, b)`` covering
    ``[a * cell, (a + 1) * cell) x [b * cell, (b + 1) * cell)`` in the world.
    """

    def __init__(self, cell_m: float, window_m: float, tau_s: float, threshold: float):
        self.cell_m = float(cell_m)
        self.size = math.ceil(window_m / cell_m)
        self.tau_s = float(tau_s)
        self.threshold = float(threshold)
        self.rate = np.zeros((self.size, self.size), F32)
        self.origin: tuple[int, int] | None = None
        self.shifts = 0

    def follow(self, sensor_xy: tuple[float, float]) -> None:
        """Re-centre on the sensor when it is more than an eighth of the window from the centre."""
        n, cell = self.size, self.cell_m
        want = (math.floor(sensor_xy[0] / cell) - n // 2, math.floor(sensor_xy[1] / cell) - n // 2)
        if self.origin is None:
            self.origin = want
            return
        dx, dy = want[0] - self.origin[0], want[1] - self.origin[1]
        if max(abs(dx), abs(dy)) * 8 <= n:
            return
        new = np.zeros_like(self.rate)
        if abs(dx) < n and abs(dy) < n:  # the overlap keeps its rates
            new[max(0, -dx) : n - max(0, dx), max(0, -dy) : n - max(0, dy)] = self.rate[max(0, dx) : n - max(0, -dx), max(0, dy) : n - max(0, -dy)]
        self.rate = new
        self.origin = want
        self.shifts += 1

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat cell index of each point ``(N, 2)`` and whether it lies inside, off the border ring."""
        n = self.size
        assert self.origin is not None, "follow() places the window first"
        ij = np.floor(xy * (1.0 / self.cell_m)).astype(np.int64)
        i = ij[:, 0] - self.origin[0]
        j = ij[:, 1] - self.origin[1]
        inside = (i >= 1) & (i < n - 1) & (j >= 1) & (j < n - 1)
        return i * n + j, inside

    def static(self, flat: np.ndarray, inside: np.ndarray) -> np.ndarray:
        """Whether a point's cell or one of its 8 neighbours was hit in ``threshold`` of recent scans."""
        n = self.size
        offsets = np.array([-n - 1, -n, -n + 1, -1, 0, 1, n - 1, n, n + 1], dtype=np.int64)
        idx = np.where(inside, flat, n + 1)  # a valid cell; masked below
        near = self.rate.reshape(-1)[idx[:, None] + offsets].max(axis=1)
        return inside & (near >= self.threshold)

    def decay(self, dt_s: float) -> None:
        self.rate *= F32(math.exp(-dt_s / self.tau_s))

    def hit(self, flat: np.ndarray, dt_s: float) -> None:
        """One scan's hits (a cell hit by several returns counts once), weighted for at most twice
        the nominal period: after a drop-out, one scan does not make everything static."""
        weight = F32(1.0 - math.exp(-min(dt_s, 2 * NOMINAL_PERIOD_S) / self.tau_s))
        flat_rate = self.rate.reshape(-1)
        flat_rate[flat] = flat_rate[flat] + weight  # duplicates write the same value
        np.minimum(self.rate, F32(1.0), out=self.rate)


class Tracker:
    """Tracks what moves in the LiDAR's world-frame returns (see the module docstring).

    ``prior``: the static map (``None``: only the recent-scans memory tells structure apart).
    """

    def __init__(self, config: TrackerConfig = TrackerConfig(), prior: OccupancyGrid | None = None):
        self.config = config
        self.prior = prior
        # The prior's edge clearance, computed once here (a large map takes a moment), not per scan.
        self._prior_clearance = prior.clearance_m if prior is not None else None
        self.reset()

    def reset(self) -> None:
        """Forget every track, the memory and the counters (a new run, or a relocalisation)."""
        c = self.config
        self._memory = _StaticMemory(c.static_cell_m, c.static_window_m, c.static_tau_s, c.static_threshold)
        self._ids = np.zeros(0, np.int64)
        self._x = np.zeros((0, 4))  # x, y, vx, vy
        self._p = np.zeros((0, 3))  # per-axis covariance: pos-pos, pos-vel, vel-vel (x and y alike)
        self._radius = np.zeros(0)
        self._hits = np.zeros(0, np.int64)
        self._born_s = np.zeros(0)
        self._seen_s = np.zeros(0)
        self._moving = np.zeros(0, bool)
        self._moved = np.zeros(0, bool)  # has been moving: its returns stay out of the memory
        self._next_id = 1
        self._stamp_s: float | None = None
        self.counters = {"scans": 0, "skipped_scans": 0, "empty_scans": 0, "nonfinite_points": 0, "births": 0, "deletions": 0,
                         "reinitialised": 0}
        #: The last update's detections ``(D, 3)``: x_m, y_m, radius_m (for logs and plots).
        self.detections = np.zeros((0, 3))

    # ------------------------------------------------------------------------------------------
    # The update
    # ------------------------------------------------------------------------------------------

    def update(self, points_xy: np.ndarray, stamp_s: float, sensor_xy: tuple[float, float]) -> None:
        """points_xy (N, 2) float, world frame, in beam order (no-return beams already dropped);
        ``stamp_s`` the scan's time [s] (increasing); ``sensor_xy`` the LiDAR's world position [m]."""
        c = self.config
        if not c.enabled:
            return
        pts = np.asarray(points_xy, dtype=np.float64)
        if pts.size == 0:
            pts = np.zeros((0, 2))
        try:
            stamp_s = float(stamp_s)
            sx, sy = (float(v) for v in sensor_xy)
        except (TypeError, ValueError):
            self.counters["skipped_scans"] += 1
            return
        if (pts.ndim != 2 or pts.shape[1] != 2 or not math.isfinite(stamp_s) or not (math.isfinite(sx) and math.isfinite(sy))
                or (self._stamp_s is not None and stamp_s <= self._stamp_s)):
            self.counters["skipped_scans"] += 1
            return
        dt = NOMINAL_PERIOD_S if self._stamp_s is None else stamp_s - self._stamp_s
        self.counters["scans"] += 1
        finite = np.isfinite(pts).all(axis=1)
        if not finite.all():
            self.counters["nonfinite_points"] += int((~finite).sum())
            pts = pts[finite]
        if len(pts) == 0:
            self.counters["empty_scans"] += 1

        # 1. Static returns.
        memory = self._memory
        memory.follow((sx, sy))
        memory.decay(dt)
        flat, inside = memory.cells(pts)
        static = memory.static(flat, inside)
        if self._prior_clearance is not None and len(pts):
            assert self.prior is not None  # the clearance is the prior's
            geometry = self.prior.geometry
            _, _, on_map = geometry.world_to_index(pts)
            static |= on_map & (bilinear(self._prior_clearance, geometry, pts) <= c.prior_clearance_m)
        if len(pts):
            static |= np.hypot(pts[:, 0] - sx, pts[:, 1] - sy) > c.max_range_m

        # 2.-3. Segments, and the detections among them.
        det_xy, det_r, labels, order = self._detect(pts, static, (sx, sy))
        self.detections = np.column_stack([det_xy, det_r]) if len(det_r) else np.zeros((0, 3))

        # 4.-5. Tracks.
        taken = self._track(det_xy, det_r, stamp_s, dt)

        # The memory learns every return but those of tracks that have moved.
        learn = inside.copy()
        if len(taken):
            protected = self._moved[taken[:, 0]]
            if protected.any():
                seg_protected = np.zeros(len(det_r) + 1, bool)
                seg_protected[taken[protected, 1]] = True
                learn[order] &= ~seg_protected[labels]
        memory.hit(flat[learn], dt)
        self._stamp_s = stamp_s

    def _detect(self, pts: np.ndarray, static: np.ndarray, sensor: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Segments of beam-ordered points ``(M, 2)`` (``static`` ``(M,)`` bool) -> detections: centres
        ``(D, 2)``, radii ``(D,)``; and per point (in ``order``, a rotation of ``arange(M)``) its
        detection's index, or ``D``."""
        c = self.config
        m = len(pts)
        order = np.arange(m)
        if m < c.min_points:
            return np.zeros((0, 2)), np.zeros(0), np.zeros(m, np.int64), order
        gap2 = c.segment_gap_m**2
        step = np.diff(pts, axis=0)
        cuts = np.flatnonzero(np.einsum("ij,ij->i", step, step) > gap2) + 1
        if len(cuts) and float(np.sum((pts[0] - pts[-1]) ** 2)) <= gap2:
            # The ring closes: the last segment continues into the first; start at the last cut.
            shift = int(cuts[-1])
            order = np.roll(order, -shift)
            pts = pts[order]
            static = static[order]
            cuts = cuts[:-1] + (m - shift)
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [m]])
        counts = ends - starts
        lo = np.minimum.reduceat(pts, starts, axis=0)
        hi = np.maximum.reduceat(pts, starts, axis=0)
        extent = np.hypot(*(hi - lo).T)
        n_static = np.add.reduceat(static.astype(np.int64), starts)
        # The bulge: the largest distance of a return from its segment's chord, towards the sensor.
        first, last = pts[starts], pts[ends - 1]
        normal = np.column_stack([first[:, 1] - last[:, 1], last[:, 0] - first[:, 0]])
        chord = np.hypot(*normal.T)
        normal *= np.where(((np.asarray(sensor) - first) * normal).sum(axis=1) < 0, -1.0, 1.0)[:, None] / np.maximum(chord, 1e-9)[:, None]
        towards = np.einsum("ij,ij->i", pts - np.repeat(first, counts, axis=0), np.repeat(normal, counts, axis=0))
        bulge = np.maximum.reduceat(towards, starts)
        good = ((counts >= c.min_points) & (extent <= c.max_object_size_m) & (2 * n_static < counts)
                & (bulge >= c.min_bulge_ratio * chord))
        seg_label = np.where(good, np.cumsum(good) - 1, int(good.sum()))
        labels = np.repeat(seg_label, counts)
        if not good.any():
            return np.zeros((0, 2)), np.zeros(0), labels, order
        centroid = np.add.reduceat(pts, starts, axis=0)[good] / counts[good, None]
        starts, ends, counts, chord = starts[good], ends[good], counts[good], chord[good]
        half = 0.5 * chord * counts / np.maximum(counts - 1, 1)  # the end beams fall short of the tangents
        ray = centroid - np.asarray(sensor)
        dist = np.maximum(np.hypot(*ray.T), 1e-6)
        # The tangent points of a disc at distance d are 2 r cos(asin(r / d)) apart.
        sin_a = np.minimum(half / (dist + (math.pi / 4) * half), 0.95)
        radius = np.clip(half / np.sqrt(1.0 - sin_a**2), 0.5 * c.radius_m, 0.5 * c.max_object_size_m)
        centre = centroid + ray * (disc_centre_offset(radius, dist) / dist)[:, None]
        return centre, radius, labels, order

    def _track(self, z: np.ndarray, radius: np.ndarray, stamp_s: float, dt: float) -> np.ndarray:
        """Predict, delete, associate, update, give birth, flag; returns ``(A, 2)`` the pairs
        (track row after this update, detection index) that were associated."""
        c = self.config
        r2 = c.measurement_std_m**2
        # Predict (discrete white acceleration, constant over the interval).
        if len(self._ids):
            q = c.accel_std_mps2**2
            pp, pv, vv = self._p.T
            self._x[:, :2] += dt * self._x[:, 2:]
            self._p = np.column_stack([pp + 2 * dt * pv + dt * dt * vv + q * dt**4 / 4, pv + dt * vv + q * dt**3 / 2, vv + q * dt * dt])
            alive = (stamp_s - self._seen_s) <= c.delete_after_s + 1e-9
            if not alive.all():
                self.counters["deletions"] += int((~alive).sum())
                self._keep(alive)
        # Associate.
        n_tracks, n_det = len(self._ids), len(z)
        pairs = np.zeros((0, 2), np.int64)
        if n_tracks and n_det:
            d2 = ((self._x[:, None, :2] - z[None, :, :]) ** 2).sum(axis=2)
            s = self._p[:, 0] + r2
            cost = d2 / s[:, None] + 2.0 * np.log(s)[:, None]
            gated = (d2 <= c.gate_m**2) & (d2 <= c.gate_sigma**2 * s[:, None])
            cost = np.where(gated, cost, _INFEASIBLE)
            rows, cols = linear_sum_assignment(cost)
            ok = gated[rows, cols]
            pairs = np.column_stack([rows[ok], cols[ok]])
        # Update.
        if len(pairs):
            t, d = pairs[:, 0], pairs[:, 1]
            pp, pv, vv = self._p[t].T
            s = pp + r2
            innovation = z[d] - self._x[t, :2]
            self._x[t, :2] += (pp / s)[:, None] * innovation
            self._x[t, 2:] += (pv / s)[:, None] * innovation
            self._p[t] = np.column_stack([pp - pp * pp / s, pv - pp * pv / s, vv - pv * pv / s])
            self._radius[t] += RADIUS_SMOOTHING * (radius[d] - self._radius[t])
            self._hits[t] += 1
            self._seen_s[t] = stamp_s
            # Faster than a person: a wrong association. Start again from the detection.
            fast = np.flatnonzero(np.hypot(*self._x[t, 2:].T) > c.max_speed_mps)
            if len(fast):
                tf, df = t[fast], d[fast]
                self.counters["reinitialised"] += len(fast)
                self._x[tf] = np.column_stack([z[df], np.zeros((len(fast), 2))])
                self._p[tf] = self._initial_p()
                self._radius[tf] = radius[df]
                self._hits[tf] = 1
                self._born_s[tf] = stamp_s
                self._moving[tf] = False
                self._moved[tf] = False
        # Birth.
        new = np.setdiff1d(np.arange(n_det), pairs[:, 1], assume_unique=True)
        if len(new):
            k = len(new)
            self.counters["births"] += k
            self._ids = np.concatenate([self._ids, np.arange(self._next_id, self._next_id + k)])
            self._next_id += k
            self._x = np.concatenate([self._x, np.column_stack([z[new], np.zeros((k, 2))])])
            self._p = np.concatenate([self._p, np.tile(self._initial_p(), (k, 1))])
            self._radius = np.concatenate([self._radius, radius[new]])
            self._hits = np.concatenate([self._hits, np.ones(k, np.int64)])
            self._born_s = np.concatenate([self._born_s, np.full(k, stamp_s)])
            self._seen_s = np.concatenate([self._seen_s, np.full(k, stamp_s)])
            self._moving = np.concatenate([self._moving, np.zeros(k, bool)])
            self._moved = np.concatenate([self._moved, np.zeros(k, bool)])
        # Moving, with hysteresis; only confirmed tracks.
        speed = np.hypot(self._x[:, 2], self._x[:, 3])
        confirmed = self._hits >= c.confirm_hits
        self._moving = confirmed & np.where(self._moving, speed >= c.stop_speed_mps, speed >= c.min_moving_speed_mps)
        self._moved |= self._moving
        return pairs

    def _initial_p(self) -> np.ndarray:
        """A new track's per-axis covariance: the measurement's position, any speed up to the
        maximum within two standard deviations."""
        return np.array([self.config.measurement_std_m**2, 0.0, (0.5 * self.config.max_speed_mps) ** 2])

    def _keep(self, mask: np.ndarray) -> None:
        for name in ("_ids", "_x", "_p", "_radius", "_hits", "_born_s", "_seen_s", "_moving", "_moved"):
            setattr(self, name, getattr(self, name)[mask])

    # ------------------------------------------------------------------------------------------
    # Outputs
    # ------------------------------------------------------------------------------------------

    @property
    def stamp_s(self) -> float | None:
        """The last scan's stamp (the tracks' time), ``None`` before the first."""
        return self._stamp_s

    @property
    def tracks(self) -> list[Track]:
        """Every track (tentative ones included) at :attr:`stamp_s`."""
        c = self.config
        stamp = self._stamp_s if self._stamp_s is not None else 0.0
        out = []
        eye = np.eye(2)
        for k in range(len(self._ids)):
            pp, pv, vv = self._p[k]
            cov = np.kron(np.array([[pp, pv], [pv, vv]]), eye)
            out.append(Track(id=int(self._ids[k]), state=self._x[k].copy(), covariance=cov, radius_m=float(self._radius[k]),
                             hits=int(self._hits[k]), age_s=stamp - float(self._born_s[k]), missed_s=stamp - float(self._seen_s[k]),
                             confirmed=bool(self._hits[k] >= c.confirm_hits), moving=bool(self._moving[k]), stamp_s=stamp))
        return out

    def moving(self, now_s: float) -> np.ndarray:
        """(M, 7) float32, the confirmed moving tracks predicted to now_s; columns TRACK_FIELDS =
        ("x_m", "y_m", "vx_mps", "vy_mps", "pos_std_m", "vel_std_mps", "radius_m").

        Positions are extrapolated at constant velocity; the uncertainty grows with ``|now_s -
        stamp|`` either way. ``pos_std_m`` and ``vel_std_mps`` are per-axis standard deviations."""
        return self._rows(np.flatnonzero(self._moving), now_s)

    def every(self, now_s: float) -> np.ndarray:
        """Every track, tentative and standing ones included, as :meth:`moving` gives them: the
        safety layer's view (a person who just stepped out of an occlusion is a tentative track
        with an uncertain velocity before it is a confirmed moving one)."""
        return self._rows(np.arange(len(self._radius)), now_s)

    def _rows(self, sel: np.ndarray, now_s: float) -> np.ndarray:
        out = np.zeros((len(sel), len(TRACK_FIELDS)), F32)
        if not len(sel):
            return out
        assert self._stamp_s is not None  # tracks come from an update
        dt = float(now_s) - self._stamp_s
        if not math.isfinite(dt):
            dt = 0.0
        a = abs(dt)
        q = self.config.accel_std_mps2**2
        pp, pv, vv = self._p[sel].T
        x = self._x[sel]
        out[:, 0:2] = x[:, :2] + dt * x[:, 2:]
        out[:, 2:4] = x[:, 2:]
        out[:, 4] = np.sqrt(pp + 2 * a * np.abs(pv) + a * a * vv + q * a**4 / 4)
        out[:, 5] = np.sqrt(vv + q * a * a)
        out[:, 6] = self._radius[sel]
        return out
