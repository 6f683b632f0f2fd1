"""People in the simulator and the evaluation: crowds that move, are seen by the LiDAR and touch the robot.

A :class:`Crowd` is stepped in simulated time (the lockstep simulator steps it at the plant rate)
and says who is present now: ``ids (P,)``, ``positions (P, 2)`` [m], ``velocities (P, 2)`` [m/s]
and ``radii (P,)`` [m], all in the map frame (REP-103: x, y in metres, yaw counter-clockwise).
People are discs. Two crowds implement it:

* :class:`ReplayCrowd` replays a track file (``docs/crowds.md``: CSV ``t_s,id,x_m,y_m[,radius_m]``),
  linear between samples, each person present from its first sample to its last; an offset in
  time and a rigid transform place a recorded file in a world. It ignores the robot.
* :class:`SocialForceCrowd` generates people by the social force model (Helbing & Molnar 1995;
  radii and body forces of Helbing, Farkas & Vicsek 2000): each person relaxes toward its
  desired velocity within ``relaxation_time_s`` and is pushed by exponential forces away from
  the other people and from the walls of the grid (its edge clearance); reactive people also
  avoid the robot's rectangle at where it will be when they come closest (the anticipation of
  Zanlungo, Ikeda & Kanda 2011), with a sidestep so that they walk around it rather than stand
  in front of it. Two opposing streams cross the area (``flow="crossing"``) or everyone walks to
  random goals (``flow="random"``); a person at the end of its stream re-enters at its start,
  so the density stays. Vectorised over people; deterministic for a seed.

:func:`cast_discs` puts the people into a scan (exact ray-disc intersections), :func:`footprint_gap`
measures the robot's rectangle against them (exact signed distance) and :class:`ContactMonitor`
turns the gaps of a run into contact onsets and minimum separations. :func:`crossing_task`
generates the evaluation's crossing: a hall, a start and a goal through two opposing streams.
"""

from __future__ import annotations

import abc
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, cast

import numpy as np

from .costs import FootprintSpec
from .grid import GridGeometry, MapTask, OccupancyGrid, bilinear

log = logging.getLogger(__name__)

__all__ = [
    "TrackFormatError",
    "CrowdConfig",
    "RobotState",
    "Crowd",
    "Tracks",
    "read_tracks",
    "ReplayCrowd",
    "SocialForceCrowd",
    "make_crowd",
    "cast_discs",
    "footprint_gap",
    "Contact",
    "ContactMonitor",
    "CrossingTask",
    "crossing_task",
]

F32 = np.float32
MOVING_SPEED_MPS = 0.1
#: Nobody re-enters the area this close to the robot [m] (reactive or not).
REENTRY_CLEAR_M = 1.5


class TrackFormatError(ValueError):
    """A track file is malformed; the message names the file and the line."""


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CrowdConfig:
    """Who walks where: a track file to replay (``tracks``), else the social force generator.

    The generator's defaults are Helbing & Molnar's (1995) where they apply (``relaxation_time_s``
    0.5 s, person repulsion 2.1 m/s^2 over 0.3 m, wall repulsion 10 m/s^2 over 0.2 m, a weaker
    push from behind), the body stiffness of Helbing, Farkas & Vicsek (2000) per kilogram.
    """

    tracks: str = ""  # a track file (docs/crowds.md); when set, the generator's keys are unused
    tracks_time_offset_s: float = 0.0  # world time = file time + this
    tracks_offset_xy_m: tuple[float, float] = (0.0, 0.0)  # world xy = R(rotation) file xy + this
    tracks_rotation_deg: float = 0.0  # rotation of the replayed tracks about the map origin (after the offset)
    density_per_m2: float = field(default=0.0, metadata={"range": (0.0, 3.0)})  # 0: nobody
    speed_mps: tuple[float, float] = field(default=(0.8, 1.6), metadata={"range": (0.0, 5.0)})  # desired, uniform
    radius_m: tuple[float, float] = field(default=(0.2, 0.3), metadata={"range": (0.05, 1.0)})  # uniform
    reactive: bool = False  # whether people see and avoid the robot
    area_m: tuple[float, float, float, float] = (-5.0, -5.0, 5.0, 5.0)  # (x_min, y_min, x_max, y_max) where people walk
    flow: str = field(default="crossing", metadata={"choices": ("crossing", "random")})  # crossing: people walk across flow_axis_deg; random: between random goals
    flow_axis_deg: float = 90.0  # crossing: the streams run along this axis, one each way
    seed: int = field(default=0, metadata={"range": (0, None)})  # the generated crowd's random seed
    relaxation_time_s: float = field(default=0.5, metadata={"range": (0.05, 10.0)})  # social force: how fast a person returns to its desired velocity
    max_speed_factor: float = field(default=1.3, metadata={"range": (1.0, 5.0)})  # |v| <= this x desired speed
    person_strength_mps2: float = field(default=2.1, metadata={"range": (0.0, 1000.0)})  # A
    person_range_m: float = field(default=0.3, metadata={"range": (0.01, 10.0)})  # B
    anisotropy: float = field(default=0.5, metadata={"range": (0.0, 1.0)})  # weight of a push from behind
    # look-ahead cap of the push between people (0: Helbing & Molnar's push from where they are)
    person_anticipation_s: float = field(default=1.0, metadata={"range": (0.0, 10.0)})
    wall_strength_mps2: float = field(default=10.0, metadata={"range": (0.0, 1000.0)})
    wall_range_m: float = field(default=0.2, metadata={"range": (0.01, 10.0)})
    # per metre of overlap: 1.2e5 kg/s^2 / 80 kg (Helbing, Farkas & Vicsek 2000)
    body_stiffness_ps2: float = field(default=1500.0, metadata={"range": (0.0, 1.0e5)})
    robot_strength_mps2: float = field(default=10.0, metadata={"range": (0.0, 1000.0)})
    robot_range_m: float = field(default=0.3, metadata={"range": (0.01, 10.0)})
    robot_anticipation_s: float = field(default=1.5, metadata={"range": (0.0, 10.0)})  # look-ahead cap
    robot_sidestep: float = field(default=0.5, metadata={"range": (0.0, 10.0)})  # tangential share of the robot's push
    max_substep_s: float = field(default=0.02, metadata={"range": (1e-4, 1.0)})  # explicit integration stays stable
    spawn_exclusions: tuple[tuple[float, float, float], ...] = ()  # (x, y, radius) [m] nobody spawns in at t = 0

    @property
    def active(self) -> bool:
        """Somebody is there: a track file, or a generator density above 0."""
        return bool(self.tracks) or self.density_per_m2 > 0

    def __post_init__(self) -> None:
        for name in ("speed_mps", "radius_m"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"CrowdConfig.{name}: expected (min, max) with min <= max, got ({lo}, {hi})")
        x0, y0, x1, y1 = self.area_m
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"CrowdConfig.area_m: expected (x_min, y_min, x_max, y_max) with min < max, "
                             f"got {self.area_m}")
        for i, (_, _, r) in enumerate(self.spawn_exclusions):
            if r < 0:
                raise ValueError(f"CrowdConfig.spawn_exclusions[{i}]: radius must be >= 0, got {r}")


@dataclass(frozen=True)
class RobotState:
    """What the crowd may know of the robot: its pose ``(x, y, yaw)`` [m, rad] (the reference point,
    the rear axle), its signed speed [m/s] along its heading, and its footprint."""

    pose: tuple[float, float, float]
    speed_mps: float = 0.0
    footprint: FootprintSpec = FootprintSpec()

    @property
    def velocity_xy(self) -> np.ndarray:
        return self.speed_mps * np.array([math.cos(self.pose[2]), math.sin(self.pose[2])])


# ----------------------------------------------------------------------------------------------
# Geometry: the robot's rectangle and the LiDAR against discs
# ----------------------------------------------------------------------------------------------


def _box_distance(x, y, yaw, length_m: float, width_m: float, rear_offset_m: float, px, py):
    """Signed distance [m] from the rectangle at ``(x, y, yaw)`` to points ``(px, py)`` (> 0 outside)
    and its gradient in the world frame (the unit normal from the rectangle toward each point);
    all arguments broadcast."""
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = px - x, py - y
    lx = c * dx + s * dy - (0.5 * length_m - rear_offset_m)  # from the rectangle's centre
    ly = -s * dx + c * dy
    sx = np.where(lx >= 0, 1.0, -1.0)
    sy = np.where(ly >= 0, 1.0, -1.0)
    qx = np.abs(lx) - 0.5 * length_m
    qy = np.abs(ly) - 0.5 * width_m
    ox, oy = np.maximum(qx, 0.0), np.maximum(qy, 0.0)
    out = np.hypot(ox, oy)
    outside = out > 0
    sd = np.where(outside, out, np.maximum(qx, qy))
    safe = np.where(outside, out, 1.0)
    x_face = qx >= qy  # inside: the nearer face
    gx = np.where(outside, sx * ox / safe, np.where(x_face, sx, 0.0))
    gy = np.where(outside, sy * oy / safe, np.where(x_face, 0.0, sy))
    return sd, c * gx - s * gy, s * gx + c * gy


def footprint_gap(pose, length_m: float, width_m: float, rear_offset_m: float, centres, radii) -> np.ndarray:
    """Exact signed distance [m] ``(P,)`` between the robot's rectangle and each disc (< 0: overlap).

    Args:
        pose: ``(x, y, yaw)`` of the body frame (origin at the rear axle, x forward).
        length_m, width_m, rear_offset_m: the rectangle ``x in [-rear_offset, length - rear_offset]``,
            ``y in [-width/2, width/2]`` (:class:`cfu.costs.FootprintSpec`).
        centres: ``(P, 2)`` disc centres, world frame.
        radii: ``(P,)`` disc radii.
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    sd, _, _ = _box_distance(float(pose[0]), float(pose[1]), float(pose[2]), length_m, width_m, rear_offset_m,
                             centres[:, 0], centres[:, 1])
    return sd - np.asarray(radii, dtype=np.float64)


def cast_discs(origin_xy, angles_rad, centres, radii, ranges, max_range_m: float = math.inf) -> np.ndarray:
    """Ranges ``(N,)`` with discs in the way: each beam's nearer of its existing range and its first
    disc hit (exact ray-circle intersection).

    Args:
        origin_xy: ``(2,)`` the sensor, world frame.
        angles_rad: ``(N,)`` beam directions in the WORLD frame (sensor yaw + beam angle).
        centres: ``(P, 2)`` disc centres; radii: ``(P,)``.
        ranges: ``(N,)`` the scan without people (``inf`` = no return; 0, negative and NaN read as
            no return too, the RPLIDAR's convention); its dtype is kept.
        max_range_m: hits beyond it are not seen.

    A disc containing the sensor is not seen (the contact monitor reports that case, not the LiDAR).
    """
    ranges = np.asarray(ranges)
    centres = np.asarray(centres, dtype=F32).reshape(-1, 2)
    if len(centres) == 0:
        return ranges.copy()
    a = np.asarray(angles_rad, dtype=F32)
    mx = centres[:, 0] - F32(origin_xy[0])
    my = centres[:, 1] - F32(origin_xy[1])
    r = np.asarray(radii, dtype=F32)
    c2 = mx * mx + my * my - r * r  # > 0: the sensor is outside the disc
    seen = (c2 > 0) & (np.sqrt(np.maximum(c2, 0)) < max_range_m)  # tangent length; a disc beyond range is skipped
    if not seen.any():
        return ranges.copy()
    mx, my, c2 = mx[seen], my[seen], c2[seen]
    b = np.cos(a)[:, None] * mx + np.sin(a)[:, None] * my  # (N, P) distance along the beam to the closest approach
    disc = b * b
    disc -= c2
    hit = (disc >= 0) & (b > 0)
    np.maximum(disc, 0, out=disc)
    t = b - np.sqrt(disc)
    t = np.where(hit, t, F32(np.inf)).min(axis=1)
    t = np.where(t <= max_range_m, t, F32(np.inf))
    empty = ~(ranges > 0) | ~np.isfinite(ranges)
    base = np.where(empty, np.inf, ranges)
    out = np.minimum(base, t)
    return np.where(empty & ~np.isfinite(out), ranges, out).astype(ranges.dtype)


# ----------------------------------------------------------------------------------------------
# Crowds
# ----------------------------------------------------------------------------------------------


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


class Crowd(abc.ABC):
    """People present now; :meth:`step` advances them in simulated time.

    Attributes (read-only arrays, map frame): ``ids (P,)`` int, ``positions (P, 2)`` [m],
    ``velocities (P, 2)`` [m/s], ``radii (P,)`` [m]; ``time_s`` the time they describe.
    """

    time_s: float = 0.0
    _ids: np.ndarray
    _pos: np.ndarray
    _vel: np.ndarray
    _rad: np.ndarray

    @abc.abstractmethod
    def step(self, t_s: float, dt_s: float, robot: RobotState | None = None) -> None:
        """Advance from ``t_s`` to ``t_s + dt_s``. ``robot`` is seen by reactive people only."""

    @property
    def ids(self) -> np.ndarray:
        return _readonly(self._ids)

    @property
    def positions(self) -> np.ndarray:
        return _readonly(self._pos)

    @property
    def velocities(self) -> np.ndarray:
        return _readonly(self._vel)

    @property
    def radii(self) -> np.ndarray:
        return _readonly(self._rad)


class Tracks(NamedTuple):
    """A track file's samples, sorted by person then time: ``t_s (M,)``, ``ids (M,)``, ``xy_m (M, 2)``,
    and one radius per person (``radius_m (M,)``; NaN where the file has no radius column)."""

    t_s: np.ndarray
    ids: np.ndarray
    xy_m: np.ndarray
    radius_m: np.ndarray


_TRACK_COLUMNS = ("t_s", "id", "x_m", "y_m")


def read_tracks(path: str | Path) -> Tracks:
    """Read a track file (``docs/crowds.md``): a header ``t_s,id,x_m,y_m`` (``,radius_m`` optional),
    then one sample a line; ``#`` comments and blank lines are skipped. Each person's times must
    increase through the file and its radius stay the same. Errors name the file and the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TrackFormatError(f"{path}: cannot read track file ({exc})") from exc
    header: tuple[str, ...] | None = None
    rows: list[tuple[float, int, float, float, float]] = []
    last: dict[int, tuple[float, int, float]] = {}  # id -> (time, line, radius)
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        where = f"{path}:{lineno}"
        if header is None:
            header = tuple(cells)
            if header not in (_TRACK_COLUMNS, _TRACK_COLUMNS + ("radius_m",)):
                raise TrackFormatError(f"{where}: header must be 't_s,id,x_m,y_m' or 't_s,id,x_m,y_m,radius_m', "
                                       f"got {line!r}")
            continue
        if len(cells) != len(header):
            raise TrackFormatError(f"{where}: expected {len(header)} values ({','.join(header)}), "
                                   f"got {len(cells)}: {line!r}")
        try:
            pid = int(cells[1])
        except ValueError:
            raise TrackFormatError(f"{where}: id must be an integer, got {cells[1]!r}") from None
        values = []
        for name, cell in zip(header, cells):
            if name == "id":
                continue
            try:
                v = float(cell)
            except ValueError:
                raise TrackFormatError(f"{where}: {name} must be a number, got {cell!r}") from None
            if not math.isfinite(v):
                raise TrackFormatError(f"{where}: {name} must be finite, got {cell!r}")
            values.append(v)
        t, x, y = values[:3]
        radius = values[3] if len(values) > 3 else math.nan
        if len(values) > 3 and radius <= 0:
            raise TrackFormatError(f"{where}: radius_m must be > 0, got {cells[4]!r}")
        if pid in last:
            t_prev, line_prev, r_prev = last[pid]
            if t <= t_prev:
                raise TrackFormatError(f"{where}: time {t} of id {pid} is not after its previous sample "
                                       f"(line {line_prev}, t_s {t_prev}); each person's times must increase")
            if not (radius == r_prev or (math.isnan(radius) and math.isnan(r_prev))):
                raise TrackFormatError(f"{where}: radius_m {radius} of id {pid} differs from its earlier {r_prev} "
                                       f"(line {line_prev})")
        last[pid] = (t, lineno, radius)
        rows.append((t, pid, x, y, radius))
    if header is None:
        raise TrackFormatError(f"{path}: empty track file (no header 't_s,id,x_m,y_m')")
    if not rows:
        raise TrackFormatError(f"{path}: no samples after the header")
    arr = np.array(rows, dtype=np.float64)
    ids = arr[:, 1].astype(np.int64)
    order = np.lexsort((arr[:, 0], ids))
    return Tracks(arr[order, 0], ids[order], arr[order, 2:4], arr[order, 4])


class ReplayCrowd(Crowd):
    """People from recorded (or hand-written) tracks, linear between samples.

    A person is present from its first sample to its last (inclusive); its velocity is the slope
    of the segment it is on. World time = file time + ``time_offset_s``; world xy = the file's xy
    rotated by ``rotation_rad`` (counter-clockwise, about the file's origin) + ``offset_xy_m``.
    People without a radius in the file get ``default_radius_m``. The robot is ignored.
    """

    def __init__(self, tracks: Tracks, time_offset_s: float = 0.0, offset_xy_m=(0.0, 0.0), rotation_rad: float = 0.0,
                 default_radius_m: float = 0.25, start_s: float = 0.0):
        c, s = math.cos(rotation_rad), math.sin(rotation_rad)
        rot = np.array([[c, -s], [s, c]])
        self._t = np.asarray(tracks.t_s, dtype=np.float64) + time_offset_s
        self._xy = np.asarray(tracks.xy_m, dtype=np.float64) @ rot.T + np.asarray(offset_xy_m, dtype=np.float64)
        ids = np.asarray(tracks.ids, dtype=np.int64)
        self._people, self._first = np.unique(ids, return_index=True)
        self._last = np.append(self._first[1:], len(ids)) - 1
        radius = np.asarray(tracks.radius_m, dtype=np.float64)[self._first]
        self._person_radius = np.where(np.isnan(radius), default_radius_m, radius)
        self._t0, self._t1 = self._t[self._first], self._t[self._last]
        # One sorted key over all samples (person index * span + time): a single searchsorted finds
        # every present person's segment.
        self._span = float(self._t.max() - self._t.min()) + 1.0
        self._tmin = float(self._t.min())
        person_of_sample = np.repeat(np.arange(len(self._people)), self._last - self._first + 1)
        self._keys = person_of_sample * self._span + (self._t - self._tmin)
        self._evaluate(start_s)

    @classmethod
    def from_file(cls, path: str | Path, **kwargs) -> ReplayCrowd:
        return cls(read_tracks(path), **kwargs)

    @property
    def time_range_s(self) -> tuple[float, float]:
        """The first and last sample's world time."""
        return float(self._t0.min()), float(self._t1.max())

    def _evaluate(self, t_s: float) -> None:
        self.time_s = float(t_s)
        k = np.flatnonzero((self._t0 <= t_s) & (t_s <= self._t1))
        first, last = self._first[k], self._last[k]
        idx = np.searchsorted(self._keys, k * self._span + (t_s - self._tmin), side="right") - 1
        idx = np.clip(idx, first, np.maximum(last - 1, first))
        nxt = np.minimum(idx + 1, last)
        t_a, t_b = self._t[idx], self._t[nxt]
        dt = np.where(nxt > idx, t_b - t_a, 1.0)
        alpha = np.clip((t_s - t_a) / dt, 0.0, 1.0)[:, None]
        a, b = self._xy[idx], self._xy[nxt]
        self._ids = self._people[k]
        self._pos = a + alpha * (b - a)
        self._vel = np.where((nxt > idx)[:, None], (b - a) / dt[:, None], 0.0)
        self._rad = self._person_radius[k]

    def step(self, t_s: float, dt_s: float, robot: RobotState | None = None) -> None:
        self._evaluate(t_s + dt_s)


class SocialForceCrowd(Crowd):
    """The social force model (module docstring; parameters in :class:`CrowdConfig`, ``docs/crowds.md``).

    Per person ``i`` with desired speed ``v0_i``, direction ``e_i`` and radius ``r_i``:

    ``dv_i/dt = (v0_i e_i - v_i) / tau
    + sum_j [A exp(-g_ij / B) w(phi_ij) + k max(-g_ij, 0)] n_ij          (people, gap g_ij = d_ij - r_i - r_j)
    + [A_w exp(-g_iw / B_w) + k max(-g_iw, 0)] n_iw                       (walls: the grid's edge clearance)
    + [A_r exp(-g_ir / B_r) (n_ir + s t_ir) + k max(-g_ir, 0) n_ir]      (the robot, reactive people only)``

    ``w(phi) = lambda + (1 - lambda) (1 + cos phi) / 2`` weights what is ahead of the person over
    what is behind; the robot's gap ``g_ir`` is taken where the person and the robot will be at
    their closest approach (at most ``robot_anticipation_s`` ahead), ``t_ir`` the tangent that
    passes it on the side the person already heads to. Semi-implicit Euler in substeps of at most
    ``max_substep_s``; speeds capped at ``max_speed_factor * v0_i``.
    """

    def __init__(self, config: CrowdConfig, grid: OccupancyGrid):
        self.config = config
        self.grid = grid
        self.time_s = 0.0
        self._rng = np.random.default_rng(config.seed)
        res = grid.geometry.resolution_m
        clearance = grid.clearance_m
        g_row, g_col = np.gradient(clearance.astype(np.float64))
        self._wall_grad = (np.asarray(g_col / res, F32), np.asarray(-g_row / res, F32))  # d/dx, d/dy
        x0, y0, x1, y1 = config.area_m
        self._area = np.array([x0, y0, x1, y1], dtype=np.float64)
        th = math.radians(config.flow_axis_deg)
        self._axis = np.array([math.cos(th), math.sin(th)])
        self.free_area_m2 = self._free_area_m2()
        n = int(round(config.density_per_m2 * self.free_area_m2))
        self._ids = np.arange(n, dtype=np.int64)
        self._rad = self._rng.uniform(*config.radius_m, size=n)
        self._v0 = self._rng.uniform(*config.speed_mps, size=n)
        self._stream = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # crossing: +axis or -axis
        self._pos = self._spawn(n)
        m = len(self._pos)
        self._ids, self._rad, self._v0, self._stream = self._ids[:m], self._rad[:m], self._v0[:m], self._stream[:m]
        self._goal = self._random_points(len(self._pos), self._rad) if config.flow == "random" else None
        self._vel = self._desired_direction() * self._v0[:, None]

    # -- set-up ---------------------------------------------------------------------------------

    def _free_area_m2(self) -> float:
        """Free area [m^2] of the walking area: its free cells (inside the grid) times the cell area."""
        geom = self.grid.geometry
        rr, cc = np.mgrid[0 : geom.shape[0], 0 : geom.shape[1]]
        xy = geom.pixel_to_world(rr, cc)
        x0, y0, x1, y1 = self._area
        inside = (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)
        return float((inside & ~self.grid.occupied).sum()) * geom.resolution_m ** 2

    def _wall_gap(self, xy: np.ndarray, radii: np.ndarray) -> np.ndarray:
        return self.grid.clearance_at(xy).astype(np.float64) - radii

    def _spawn(self, n: int) -> np.ndarray:
        """``n`` non-overlapping positions in the area's free space, clear of the exclusions; fewer
        (with a warning) if the area cannot hold them."""
        placed: list[np.ndarray] = []
        rad = self._rad
        excl = np.asarray(self.config.spawn_exclusions, dtype=np.float64).reshape(-1, 3)
        tries = 0
        while len(placed) < n and tries < 400 * max(n, 1):
            batch = self._rng.uniform(self._area[:2], self._area[2:], size=(64, 2))
            tries += len(batch)
            r = rad[len(placed)]
            ok = self._wall_gap(batch, np.full(len(batch), r)) > 0.1
            if len(excl):
                d = np.hypot(batch[:, None, 0] - excl[:, 0], batch[:, None, 1] - excl[:, 1])
                ok &= (d > excl[:, 2] + r).all(axis=1)
            if placed:
                p = np.array(placed)
                d = np.hypot(batch[:, None, 0] - p[:, 0], batch[:, None, 1] - p[:, 1]) - rad[: len(p)] - r
                ok &= (d > 0.1).all(axis=1)
            good = np.flatnonzero(ok)
            if len(good):
                placed.append(batch[good[0]])
        if len(placed) < n:
            log.warning("crowd: placed %d of %d people (%.2f /m^2 on %.1f m^2): the area is too full", len(placed), n,
                        self.config.density_per_m2, self.free_area_m2)
        return np.array(placed, dtype=np.float64).reshape(-1, 2)

    def _random_points(self, n: int, radii: np.ndarray) -> np.ndarray:
        """Goals for the random flow: points of the area with room for each person."""
        out = np.empty((n, 2))
        for i in range(n):
            for _ in range(200):
                p = self._rng.uniform(self._area[:2], self._area[2:])
                if self._wall_gap(p[None], radii[i : i + 1])[0] > 0.2:
                    break
            out[i] = p
        return out

    # -- the model ------------------------------------------------------------------------------

    def _desired_direction(self) -> np.ndarray:
        if self._goal is None:
            return self._stream[:, None] * self._axis
        d = self._goal - self._pos
        return d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]

    def _accelerations(self, e: np.ndarray, robot: RobotState | None) -> np.ndarray:
        cfg = self.config
        pos, vel, rad = self._pos, self._vel, self._rad
        acc = (self._v0[:, None] * e - vel) / cfg.relaxation_time_s
        k = cfg.body_stiffness_ps2
        n = len(pos)
        if n > 1:
            # Components as (P, P) arrays, [i, j] = from j to i.
            rsum = rad[:, None] + rad[None, :]
            dx = pos[:, 0, None] - pos[None, :, 0]
            dy = pos[:, 1, None] - pos[None, :, 1]
            dist = np.hypot(dx, dy)
            np.fill_diagonal(dist, np.inf)
            safe = np.maximum(dist, 1e-9)
            ux, uy = dx / safe, dy / safe
            body = k * np.maximum(rsum - dist, 0.0)
            if cfg.person_anticipation_s > 0:
                # The social push from where the two will be at their closest approach (collision
                # prediction), the body force from where they are.
                dvx = vel[:, 0, None] - vel[None, :, 0]
                dvy = vel[:, 1, None] - vel[None, :, 1]
                tau = -(dx * dvx + dy * dvy) / np.maximum(dvx * dvx + dvy * dvy, 1e-9)
                np.clip(tau, 0.0, cfg.person_anticipation_s, out=tau)
                px, py = dx + dvx * tau, dy + dvy * tau
                dist_p = np.hypot(px, py)
                np.fill_diagonal(dist_p, np.inf)
                upx, upy = px / np.maximum(dist_p, 1e-9), py / np.maximum(dist_p, 1e-9)
            else:
                dist_p, upx, upy = dist, ux, uy
            cos_phi = -(e[:, 0, None] * ux + e[:, 1, None] * uy)  # > 0: j is ahead of i
            lam = cfg.anisotropy
            mag = np.exp((rsum - dist_p) * (1.0 / cfg.person_range_m))
            mag *= cfg.person_strength_mps2 * (lam + (1.0 - lam) * 0.5 * (1.0 + cos_phi))
            acc[:, 0] += (mag * upx + body * ux).sum(axis=1)
            acc[:, 1] += (mag * upy + body * uy).sum(axis=1)
        if n:
            gx = bilinear(self._wall_grad[0], self.grid.geometry, pos).astype(np.float64)
            gy = bilinear(self._wall_grad[1], self.grid.geometry, pos).astype(np.float64)
            norm = np.maximum(np.hypot(gx, gy), 1e-9)
            wgap = self._wall_gap(pos, rad)
            mag = cfg.wall_strength_mps2 * np.exp(-wgap / cfg.wall_range_m) + k * np.maximum(-wgap, 0.0)
            acc[:, 0] += mag * gx / norm
            acc[:, 1] += mag * gy / norm
        if n and cfg.reactive and robot is not None:
            acc += self._robot_push(e, robot)
        return acc

    def _robot_push(self, e: np.ndarray, robot: RobotState) -> np.ndarray:
        cfg = self.config
        fp = robot.footprint
        x, y, yaw = (float(v) for v in robot.pose)
        v_r = robot.velocity_xy
        centre = np.array([x, y]) + (0.5 * fp.length_m - fp.rear_offset_m) * np.array([math.cos(yaw), math.sin(yaw)])
        dp = self._pos - centre
        dv = self._vel - v_r
        dv2 = (dv * dv).sum(axis=1)
        tau = np.clip(-(dp * dv).sum(axis=1) / np.maximum(dv2, 1e-9), 0.0, cfg.robot_anticipation_s)
        # Where both will be at the closest approach: the social push; where they are: the body force.
        px = self._pos[:, 0] + self._vel[:, 0] * tau
        py = self._pos[:, 1] + self._vel[:, 1] * tau
        box = (fp.length_m, fp.width_m, fp.rear_offset_m)
        sd, nx, ny = _box_distance(x + v_r[0] * tau, y + v_r[1] * tau, yaw, *box, px, py)
        g_pred = sd - self._rad
        sd_now, nx_now, ny_now = _box_distance(x, y, yaw, *box, self._pos[:, 0], self._pos[:, 1])
        g_now = sd_now - self._rad
        social = cfg.robot_strength_mps2 * np.exp(-g_pred / cfg.robot_range_m)
        # Sidestep: the tangent on the side the person heads to (right when straight at it), only when
        # the robot is ahead.
        tx, ty = -ny, nx
        along = e[:, 0] * tx + e[:, 1] * ty
        side = np.where(along >= 0, 1.0, -1.0)
        ahead = (e[:, 0] * nx + e[:, 1] * ny) < 0
        step = cfg.robot_sidestep * social * side * ahead
        body = cfg.body_stiffness_ps2 * np.maximum(-g_now, 0.0)
        return np.stack([social * nx + step * tx + body * nx_now, social * ny + step * ty + body * ny_now], axis=-1)

    def _substep(self, dt: float, robot: RobotState | None) -> None:
        e = self._desired_direction()
        acc = self._accelerations(e, robot)
        vel = self._vel + acc * dt
        speed = np.hypot(vel[:, 0], vel[:, 1])
        cap = self.config.max_speed_factor * self._v0
        vel *= np.minimum(1.0, cap / np.maximum(speed, 1e-9))[:, None]
        self._vel = vel
        self._pos = self._pos + vel * dt

    def _recycle(self, robot: RobotState | None) -> None:
        """Crossing: a person out of the area past its middle re-enters at its stream's start.
        Random: a person near its goal gets a new one."""
        if self._goal is not None:
            near = np.hypot(*(self._goal - self._pos).T) < 0.5
            for i in np.flatnonzero(near):
                self._goal[i] = self._random_points(1, self._rad[i : i + 1])[0]
            return
        x0, y0, x1, y1 = self._area
        p = self._pos
        outside = (p[:, 0] < x0) | (p[:, 0] > x1) | (p[:, 1] < y0) | (p[:, 1] > y1)
        centre = 0.5 * (self._area[:2] + self._area[2:])
        past_middle = ((p - centre) @ self._axis) * self._stream > 0
        for i in np.flatnonzero(outside & past_middle):
            self._reenter(int(i), robot)

    def _reenter(self, i: int, robot: RobotState | None) -> None:
        """Put person ``i`` at the start of its stream: the best of a few candidates on the area's
        entry edge (most room to the others and the walls), never within :data:`REENTRY_CLEAR_M`
        of the robot (a re-entry is bookkeeping, not walking: even a person who ignores the robot
        must not appear on it). With no room, the person waits outside and tries again next step."""
        u = self._axis * self._stream[i]
        pts = self._rng.uniform(self._area[:2], self._area[2:], size=(8, 2))
        # Slide each candidate back along -u to the area's boundary (its chord's entry point).
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = (self._area[:2] - pts) / u
            hi = (self._area[2:] - pts) / u
        back = np.nanmax(np.where(np.isfinite(lo), np.minimum(lo, hi), -np.inf), axis=1)
        r = self._rad[i]
        cand = pts + (back + r)[:, None] * u
        others = np.delete(np.arange(len(self._pos)), i)
        room = self._wall_gap(cand, np.full(len(cand), r))
        if len(others):
            d = np.hypot(cand[:, None, 0] - self._pos[others, 0], cand[:, None, 1] - self._pos[others, 1])
            room = np.minimum(room, (d - self._rad[others] - r).min(axis=1))
        if robot is not None:
            fp = robot.footprint
            gap = footprint_gap(robot.pose, fp.length_m, fp.width_m, fp.rear_offset_m, cand, np.full(len(cand), r))
            room = np.where(gap < REENTRY_CLEAR_M, -1.0, room)
        best = int(np.argmax(room))
        if room[best] <= 0.05:
            self._vel[i] = 0.0
            return
        self._pos[i] = cand[best]
        self._vel[i] = u * self._v0[i]

    def step(self, t_s: float, dt_s: float, robot: RobotState | None = None) -> None:
        if dt_s <= 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        if len(self._pos):
            n = max(1, int(math.ceil(dt_s / self.config.max_substep_s - 1e-6)))
            for _ in range(n):
                self._substep(dt_s / n, robot)
                self._recycle(robot)
        self.time_s = float(t_s + dt_s)

    def count_in_area(self) -> int:
        """People inside the walking area now."""
        x0, y0, x1, y1 = self._area
        p = self._pos
        return int(((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)).sum())


def make_crowd(config: CrowdConfig, grid: OccupancyGrid) -> Crowd:
    """The crowd ``config`` asks for: the track file's replay when ``tracks`` is set, else the social
    force generator on ``grid`` (nobody when ``density_per_m2`` is 0)."""
    if config.tracks:
        return ReplayCrowd.from_file(config.tracks, time_offset_s=config.tracks_time_offset_s,
                                     offset_xy_m=config.tracks_offset_xy_m,
                                     rotation_rad=math.radians(config.tracks_rotation_deg),
                                     default_radius_m=0.5 * (config.radius_m[0] + config.radius_m[1]))
    return SocialForceCrowd(config, grid)


# ----------------------------------------------------------------------------------------------
# Contacts
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Contact:
    """One contact onset: a person's gap to the robot's rectangle went from > 0 (or absent) to <= 0.

    ``closer`` says whose velocity component along the line between them (the rectangle's outward
    normal toward the person) closed the gap more at onset: ``"robot"`` or ``"person"``.
    """

    t_s: float
    person_id: int
    robot_speed_mps: float
    person_speed_mps: float
    robot_pose: tuple[float, float, float]
    person_xy_m: tuple[float, float]
    robot_moving: bool
    closer: str
    robot_closing_mps: float  # the robot's velocity along the normal toward the person
    person_closing_mps: float  # the person's velocity along the normal toward the robot

    def to_dict(self) -> dict:
        return {
            "t_s": self.t_s, "person_id": self.person_id, "robot_speed_mps": self.robot_speed_mps,
            "person_speed_mps": self.person_speed_mps, "robot_pose": list(self.robot_pose),
            "person_xy_m": list(self.person_xy_m), "robot_moving": self.robot_moving, "closer": self.closer,
            "robot_closing_mps": self.robot_closing_mps, "person_closing_mps": self.person_closing_mps,
        }


class ContactMonitor:
    """Contacts between the robot's rectangle and people over a run, and the separations.

    Call :meth:`update` at every plant step. A person present for the first time already touching
    counts as an onset too (a replayed person may appear there). ``min_gap_m`` is the smallest gap
    to anyone over the run (``inf`` before anyone was seen), ``min_gap_by_person`` the same per id.
    """

    def __init__(self, footprint: FootprintSpec = FootprintSpec(), moving_speed_mps: float = MOVING_SPEED_MPS):
        self.footprint = footprint
        self.moving_speed_mps = moving_speed_mps
        self.contacts: list[Contact] = []
        self.min_gap_m = math.inf
        self.min_gap_by_person: dict[int, float] = {}
        self._touching: set[int] = set()

    def update(self, t_s: float, pose, robot_velocity_xy, crowd: Crowd) -> list[Contact]:
        """Check the crowd against the robot at ``pose = (x, y, yaw)`` moving at ``robot_velocity_xy``
        (world frame); returns the onsets of this step (also kept in :attr:`contacts`)."""
        ids = crowd.ids
        if len(ids) == 0:
            self._touching = set()
            return []
        fp = self.footprint
        pos, vel, rad = crowd.positions, crowd.velocities, crowd.radii
        sd, nx, ny = _box_distance(float(pose[0]), float(pose[1]), float(pose[2]), fp.length_m, fp.width_m,
                                   fp.rear_offset_m, pos[:, 0].astype(np.float64), pos[:, 1].astype(np.float64))
        gap = sd - rad
        self.min_gap_m = min(self.min_gap_m, float(gap.min()))
        for pid, g in zip(ids.tolist(), gap.tolist()):
            if g < self.min_gap_by_person.get(pid, math.inf):
                self.min_gap_by_person[pid] = g
        vr = np.asarray(robot_velocity_xy, dtype=np.float64)
        robot_speed = float(math.hypot(vr[0], vr[1]))
        onsets = []
        touching = set()
        for j in np.flatnonzero(gap <= 0):
            pid = int(ids[j])
            touching.add(pid)
            if pid in self._touching:
                continue
            robot_closing = float(vr[0] * nx[j] + vr[1] * ny[j])
            person_closing = float(-(vel[j, 0] * nx[j] + vel[j, 1] * ny[j]))
            onsets.append(Contact(
                t_s=float(t_s), person_id=pid, robot_speed_mps=robot_speed,
                person_speed_mps=float(math.hypot(vel[j, 0], vel[j, 1])),
                robot_pose=(float(pose[0]), float(pose[1]), float(pose[2])),
                person_xy_m=(float(pos[j, 0]), float(pos[j, 1])),
                robot_moving=robot_speed > self.moving_speed_mps,
                closer="robot" if robot_closing >= person_closing else "person",
                robot_closing_mps=robot_closing, person_closing_mps=person_closing,
            ))
        self._touching = touching
        self.contacts.extend(onsets)
        return onsets

    def to_dict(self) -> dict:
        """JSON-ready: the contacts, their count, and the minimum gaps (None before anyone was seen)."""
        def finite(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "contacts": [c.to_dict() for c in self.contacts],
            "contact_count": len(self.contacts),
            "contacts_robot_moving": sum(c.robot_moving for c in self.contacts),
            "min_gap_m": finite(self.min_gap_m),
            "min_gap_by_person": {str(k): v for k, v in sorted(self.min_gap_by_person.items())},
        }


# ----------------------------------------------------------------------------------------------
# The evaluation's crossing
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CrossingTask:
    """A hall, the robot's start ``(x, y, yaw)`` and goal ``(x, y)`` [m], and the crowd that crosses."""

    grid: OccupancyGrid
    start: tuple[float, float, float]
    goal: tuple[float, float]
    crowd: CrowdConfig
    name: str = ""

    @property
    def map_task(self) -> MapTask:
        return MapTask(self.start, self.goal, self.name)

    @property
    def distance_m(self) -> float:
        return math.hypot(self.goal[0] - self.start[0], self.goal[1] - self.start[1])


def crossing_task(seed: int, density_per_m2: float | None = None, reactive: bool = False, hall_m: float = 16.0,
                  resolution_m: float = 0.05, wall_m: float = 0.1, distance_m: tuple[float, float] = (10.0, 12.0),
                  density_range_per_m2: tuple[float, float] = (0.05, 0.3), speed_mps: tuple[float, float] = (0.8, 1.6),
                  keep_clear_m: float = 1.5, max_flow_skew_deg: float = 20.0) -> CrossingTask:
    """A generated crossing, deterministic for ``seed``.

    An open square hall of ``hall_m`` (centred on the origin, walls ``wall_m`` thick); the robot
    crosses it in a random direction, start and goal ``distance_m`` apart (their midpoint within
    1 m of the centre); two opposing streams run across the robot's line (the flow axis at 90 deg
    to it, skewed by up to ``max_flow_skew_deg``) over the hall less 1 m at each wall. The
    density is drawn in ``density_range_per_m2`` unless given; nobody spawns within
    ``keep_clear_m`` of the start or the goal.
    """
    rng = np.random.default_rng(seed)
    cells = int(round(hall_m / resolution_m))
    wall = max(1, int(round(wall_m / resolution_m)))
    occ = np.zeros((cells, cells), dtype=bool)
    occ[:wall, :] = occ[-wall:, :] = occ[:, :wall] = occ[:, -wall:] = True
    half = 0.5 * cells * resolution_m
    grid = OccupancyGrid(occ, GridGeometry((cells, cells), resolution_m, (-half, -half)))
    heading = float(rng.uniform(-math.pi, math.pi))
    d = float(rng.uniform(*distance_m))
    along = np.array([math.cos(heading), math.sin(heading)])
    side = np.array([-along[1], along[0]])
    mid = side * float(rng.uniform(-1.0, 1.0))
    start = mid - 0.5 * d * along
    goal = mid + 0.5 * d * along
    axis_deg = math.degrees(heading) + 90.0 + float(rng.uniform(-max_flow_skew_deg, max_flow_skew_deg))
    density = float(rng.uniform(*density_range_per_m2)) if density_per_m2 is None else float(density_per_m2)
    inner = half - 1.0
    crowd = CrowdConfig(
        density_per_m2=density, speed_mps=cast("tuple[float, float]", tuple(speed_mps)), reactive=reactive, area_m=(-inner, -inner, inner, inner),
        flow="crossing", flow_axis_deg=(axis_deg + 180.0) % 360.0 - 180.0, seed=int(rng.integers(0, 2**31 - 1)),
        spawn_exclusions=((float(start[0]), float(start[1]), keep_clear_m),
                          (float(goal[0]), float(goal[1]), keep_clear_m)),
    )
    return CrossingTask(grid, (float(start[0]), float(start[1]), heading), (float(goal[0]), float(goal[1])), crowd,
                        name=f"crossing-{seed}")
