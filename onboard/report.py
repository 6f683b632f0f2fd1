"""``cfu-onboard report RUN``: the figure people look at after a run, drawn from its run log.

RUN is a run folder or its ``run.*`` link (the run being written there, every part of it the
folder still holds), or one log file (that part alone). The records come through :func:`onboard.replay.read_log` and nothing
else, so a report reads every log that replay reads (JSON lines, MCAP) and any field a log lacks
(an old log, the robot's against the simulator's) leaves its curve out rather than failing.

One multi-panel figure (``report.png``) rather than a PNG per plot: every time panel shares one
time axis (seconds since the first control cycle), so a brake lines up with the speed drop, the
budget step and the critic that rose before it, and one file answers "what happened" at a glance.

* the trajectory over the map (the world map the log names, else the scan returns accumulated in
  the world frame, thinned to 5 cm cells), the route, start, goal, and where brakes began and
  faults latched;
* speed: measured (the core's estimate), commanded and the speed cap; steering: commanded and planned;
* cycle time: compute and plan [ms] against the period and the late-plan limit, and the budget K;
* the fault timeline: latched faults as spans, brakes as ticks, one row per reason;
* the per-critic cost of the chosen rollout (symmetric log scale: the terms differ by decades);
* under the map, a summary: the counts of ``report.json``.

Beside it, ``report.csv`` holds the plotted series (one row per logged cycle, for pandas or
PlotJuggler) and ``report.json`` the numbers a reader would otherwise count off the figure: fault
spans, brakes by reason, cycle time percentiles, which critic was the largest how often, and what
the log lacked. Exit status 2 with one line naming the problem for anything that is no run log.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cfu.maps import OccupancyGrid

__all__ = ["ReportError", "RunSeries", "SimTruth", "build_figure", "find_log", "load_run", "main", "numbers", "reason_kind", "run_parts",
           "summary_text", "write_report"]

REPO = Path(__file__).resolve().parents[1]

FIGURE, TABLE, NUMBERS = "report.png", "report.csv", "report.json"
_SCAN_CELL_M = 0.05  # accumulated scan returns are thinned to one point per cell of this size
_MAX_SCANS = 300  # scans accumulated for a map drawn from the scans (evenly over the run)
_MAX_ROWS = 12  # fault and brake rows on the timeline; rarer reasons share one "other" row


class ReportError(Exception):
    """The input is no run log (or holds nothing to report); the message names the problem."""


@dataclass
class FaultSpan:
    """A latched fault, from the first cycle that showed it to the first cycle that no longer did
    (or one period past the last cycle) [s since the first cycle]."""

    name: str
    start_s: float
    end_s: float


@dataclass
class SimTruth:
    """What only the simulator knows, drawn over the log's own record (``onboard.sim``).

    Attributes:
        grid: the world map, instead of the one the log names.
        trajectory: the plant's ``(t, x, y, theta, v)`` rows [s, m, m, rad, m/s], ground truth.
        people_paths: each person's ``(n, 2)`` path [m, world frame].
        contacts: :meth:`cfu.crowd.ContactMonitor.to_dict` contacts (``person_xy_m``, ``robot_moving``).
        headline: the first title line (e.g. success, time, path length).
    """

    grid: OccupancyGrid | None = None
    trajectory: np.ndarray | None = None
    people_paths: list = field(default_factory=list)
    contacts: list = field(default_factory=list)
    headline: str = ""


@dataclass
class RunSeries:
    """A run log's cycles as arrays, one entry per logged cycle (``cycle`` and ``held`` records);
    NaN where a cycle lacks the value (a brake before planning has no compute time)."""

    log: Path
    t0_s: float  # the first cycle's ``t`` on the log's clock [s]
    t_s: np.ndarray  # (N,) since t0 [s]
    held: np.ndarray  # (N,) bool: a held tick (the last plan's step, no new plan)
    brake: np.ndarray  # (N,) bool
    reason: list[str]  # (N,) the command's reason ("" when it drove)
    cmd_steer_rad: np.ndarray
    cmd_speed_mps: np.ndarray
    planned_steer_rad: np.ndarray
    planned_speed_mps: np.ndarray
    measured_speed_mps: np.ndarray
    speed_cap_mps: np.ndarray
    compute_ms: np.ndarray
    plan_ms: np.ndarray
    budget: np.ndarray
    pose_xy_m: np.ndarray  # (N, 2) the pose at each cycle (logged, else interpolated from the pose records)
    critics: dict[str, np.ndarray]  # critic -> (N,) its cost of the chosen rollout
    poses: np.ndarray  # (P, 3) pose records: t since t0 [s], x, y [m]
    faults: list[FaultSpan]
    operator: list[tuple[float, str]]  # (t [s], command) from the command socket
    period_s: float = 0.1
    late_limit_ms: float | None = None  # a plan later than this is dropped (the robot brakes)
    max_budget: int | None = None
    route_xy_m: np.ndarray | None = None  # (R, 2)
    goal_xy_m: tuple[float, float] | None = None
    start_xy_m: tuple[float, float] | None = None
    grid: OccupancyGrid | None = None  # the map the log names, loaded
    map_source: str = ""  # what the figure's background is
    scan_points_m: np.ndarray | None = None  # (M, 2) world frame, thinned
    summary: dict | None = None
    notes: list[str] = field(default_factory=list)  # what the log lacked or what could not be read

    @property
    def brake_onsets(self) -> np.ndarray:
        """Indices of the cycles where a brake began (the first cycle braked after one that was not)."""
        b = self.brake
        return np.flatnonzero(b & ~np.r_[False, b[:-1]])


def find_log(run: str | Path) -> Path:
    """The log file of ``run``: a file (or the link to one) as given; a folder's ``run.*`` link,
    else its newest ``run-*`` file (by name: start, then part)."""
    path = Path(run)
    if path.is_dir():
        links = sorted(p for p in path.glob("run.*") if p.is_file() and not p.name.startswith("."))
        if links:
            return max(links, key=lambda p: p.stat().st_mtime)
        parts = sorted(p for p in path.glob("run-*") if p.is_file())
        if parts:
            return parts[-1]
        raise ReportError(f"{path}: no run log in this folder (no run.* link, no run-* file)")
    if path.is_symlink() and not path.exists():
        raise ReportError(f"{path}: a link to {path.readlink()}, which does not exist")
    if not path.exists():
        raise ReportError(f"{path}: no such file or folder")
    return path


def _records(path: Path) -> list[dict]:
    from .replay import read_log

    try:
        size = path.stat().st_size
    except OSError as exc:
        raise ReportError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
    if size == 0:
        raise ReportError(f"{path}: empty file (a run that wrote nothing, or a log cut at 0 bytes)")
    try:
        rows = read_log(path)
    except Exception as exc:  # noqa: BLE001 - whatever a reader raises on bytes that are no log, one line
        raise ReportError(f"{path}: not a run log ({type(exc).__name__}: {exc})") from exc
    rows = [r for r in rows if isinstance(r, dict) and isinstance(r.get("type"), str)]
    if not rows:
        raise ReportError(f"{path}: not a run log, or torn before its first record (no record with a type)")
    return rows


def _num(value, default: float = math.nan) -> float:
    """A record's number as a float (``None``, text or a list: ``default``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return default
    return float(value)


def _pair(value) -> tuple[float, float]:
    if isinstance(value, (list, tuple)) and len(value) >= 2:
        return _num(value[0]), _num(value[1])
    return math.nan, math.nan


def _get(mapping, *keys, default=None):
    """``mapping[k0][k1]...``, or ``default`` where a level is missing (an old log's config)."""
    for k in keys:
        if not isinstance(mapping, dict) or k not in mapping:
            return default
        mapping = mapping[k]
    return mapping


_NUMBER = re.compile(r"\s*\([^)]*\)|-?\d+(\.\d+)?")


def reason_kind(reason: str) -> str:
    """A brake reason without its figures, so the same cause counts once: "late plan (240 ms)" ->
    "late plan", "person 0.81 m away: ..." -> "person # m away: ..."."""
    return re.sub(r"\s+", " ", _NUMBER.sub(lambda m: "" if m.group(0).lstrip().startswith("(") else "#", reason)).strip() or "brake"


def _latched(record: dict) -> list[str]:
    """The faults a cycle shows latched: those named by a "not armed: a, b" brake, and the stale
    sources (each latches ``stale:<source>``)."""
    out = [f"stale:{s}" for s in record.get("stale") or [] if isinstance(s, str)]
    reason = record.get("reason")
    if isinstance(reason, str) and reason.startswith("not armed: "):
        out += [f for f in reason[len("not armed: "):].split(", ") if f and f not in out]
    return out


def _spans(t: np.ndarray, active: list[list[str]], period_s: float) -> list[FaultSpan]:
    spans: list[FaultSpan] = []
    open_since: dict[str, float] = {}
    for i, names in enumerate(active):
        for name in list(open_since):
            if name not in names:
                spans.append(FaultSpan(name, open_since.pop(name), float(t[i])))
        for name in names:
            open_since.setdefault(name, float(t[i]))
    end = float(t[-1]) + period_s if len(t) else 0.0
    spans += [FaultSpan(name, start, end) for name, start in open_since.items()]
    return sorted(spans, key=lambda s: (s.start_s, s.name))


def _resolve_map(name: str, log_path: Path) -> Path | None:
    """A map the log names: as written, beside the log, or in this repository (a relative name)."""
    p = Path(name)
    for candidate in (p, log_path.parent / p.name, REPO / p):
        if candidate.exists():
            return candidate
    return None


def _load_map(header: dict, sim: dict | None, log_path: Path, notes: list[str]):
    """The world map (a sim log's ``sim.world``), else the robot's ``control.map``; None if the log
    names none or it cannot be loaded (noted)."""
    config = header.get("config") or {}
    candidates = []
    world = (sim or {}).get("world") or _get(config, "sim", "world")
    if world:
        candidates.append((str(world), _num(_get(config, "sim", "world_cell_size_m"), 0.0)))
    if _get(config, "control", "map"):
        candidates.append((str(config["control"]["map"]), _num(_get(config, "control", "map_cell_size_m"), 0.0)))
    for name, cell in candidates:
        path = _resolve_map(name, log_path)
        if path is None:
            notes.append(f"map {name} not found: the background is the scans")
            continue
        try:
            from cfu.maps import load_map

            grid, _ = load_map(path, cell or None)
            return grid, str(path)
        except Exception as exc:  # noqa: BLE001 - a map that does not load is a note, not the end of the report
            notes.append(f"map {path} cannot be loaded ({type(exc).__name__}: {exc})")
    return None, ""


def _scan_cloud(rows: list[dict], config: dict, notes: list[str]) -> np.ndarray | None:
    """The returns of the scans the cycles planned from, in the world frame (from each cycle's pose
    at the scan's mid time and the LiDAR mount), thinned to one point per 5 cm cell."""
    from cfu.perception import compose_pose, scan_points, transform_points

    from .runlog import scan_arrays

    at_scan: dict[int, list] = {}
    for r in rows:
        if r["type"] == "cycle" and isinstance(r.get("scan_sequence"), int) and isinstance(r.get("pose_at_scan"), list):
            at_scan.setdefault(r["scan_sequence"], r["pose_at_scan"])
    scans = [r for r in rows if r["type"] == "scan" and r.get("sequence") in at_scan]
    if not scans:
        notes.append("no scans in the log (log.log_scans off?): no map background from the scans")
        return None
    mount = np.array([_num(_get(config, "lidar", "mount", k), 0.0) for k in ("x_m", "y_m", "yaw_rad")])
    lo = _num(_get(config, "lidar", "min_range_m"), 0.0)
    hi = _num(_get(config, "lidar", "max_range_m"), np.inf)
    step = max(1, math.ceil(len(scans) / _MAX_SCANS))
    clouds = []
    for r in scans[::step]:
        try:
            ranges, angles = scan_arrays(r)
            sensor = compose_pose(np.asarray(at_scan[r["sequence"]][:3], np.float64), mount)
            clouds.append(transform_points(scan_points(ranges, angles, lo, hi), sensor))
        except (KeyError, ValueError, TypeError) as exc:
            notes.append(f"scan {r.get('sequence')} unreadable ({type(exc).__name__}): skipped")
    if not clouds:
        return None
    pts = np.concatenate(clouds).astype(np.float64)
    cells = np.unique(np.floor(pts / _SCAN_CELL_M).astype(np.int64), axis=0)
    return (cells + 0.5) * _SCAN_CELL_M


_PART = re.compile(r"^(run-\d+-[^-]+-)(\d+)(\.[\w.]+)$")


def run_parts(log_path: Path) -> list[Path]:
    """The files of the run ``log_path`` belongs to, first part first (``onboard.runlog``'s names:
    ``run-<start>-<stamp>-<part>.<ext>``); ``[log_path]`` for a file of another name."""
    target = log_path.resolve() if log_path.is_symlink() else log_path
    m = _PART.match(target.name)
    if m is None:
        return [log_path]
    prefix, _, ext = m.groups()
    parts = []
    for p in target.parent.glob(f"{prefix}*{ext}"):
        pm = _PART.match(p.name)
        if pm is not None and pm.group(1) == prefix and pm.group(3) == ext:
            parts.append((int(pm.group(2)), p))
    return [p for _, p in sorted(parts)] or [log_path]


def load_run(path: str | Path, load_map: bool = True) -> RunSeries:
    """The cycles of a run log as arrays; :class:`ReportError` if it holds no cycle or is no run log.

    ``path``: a log file (that file alone), or a run folder or its ``run.*`` link (the whole run
    being written there: every part of it the folder still holds). ``load_map``: find the map the
    log names (False: the caller has one)."""
    path = Path(path)
    log_path = find_log(path)
    files = run_parts(log_path) if path.is_dir() or path.is_symlink() else [log_path]
    rows: list[dict] = []
    notes: list[str] = []
    for f in files:
        try:
            rows += _records(f)
        except ReportError as exc:  # one part of several: the others still tell the run
            if len(files) == 1:
                raise
            notes.append(f"skipped {exc}")
    if not rows:
        raise ReportError(f"{log_path}: no part of this run holds a record ({'; '.join(notes)})")
    if len(files) > 1:
        notes.append(f"{len(files)} parts: {files[0].name} .. {files[-1].name}")
    header: dict = next((r for r in rows if r["type"] == "config"), {})
    if not header:
        notes.append("no config record (not the start of a run): period and limits at their defaults")
    config: dict = header["config"] if isinstance(header.get("config"), dict) else {}
    sim = next((r for r in rows if r["type"] == "sim"), None)
    cycles = [r for r in rows if r["type"] in ("cycle", "held") and math.isfinite(_num(r.get("t")))]
    if not cycles:
        kinds = ", ".join(sorted(Counter(r["type"] for r in rows)))
        raise ReportError(f"{log_path}: no control cycle in the log (records: {kinds}): the run ended before its first cycle")
    cycles.sort(key=lambda r: r["t"])
    t_abs = np.array([float(r["t"]) for r in cycles])
    t0 = float(t_abs[0])
    t = t_abs - t0
    rate = _num(_get(config, "control", "rate_hz"), 10.0)
    period = 1.0 / rate if rate > 0 else 0.1
    late_periods = _num(_get(config, "control", "overload", "max_latency_periods"))

    def col(key: str) -> np.ndarray:
        return np.array([_num(r.get(key)) for r in cycles])

    cmd = np.array([_pair(r.get("cmd")) for r in cycles]).reshape(-1, 2)
    planned = np.array([_pair(r.get("planned")) for r in cycles]).reshape(-1, 2)
    critic_names = sorted({k for r in cycles for k in (_get(r, "critics", "chosen") or {})})
    critics = {k: np.array([_num((_get(r, "critics", "chosen") or {}).get(k)) for r in cycles]) for k in critic_names}
    if not critic_names:
        notes.append("no per-critic costs in the cycles (an older log): no critic panel")

    poses = [r for r in rows if r["type"] == "pose"]
    pose_arr = np.array([(_num(p.get("stamp_s")) - t0, _num(p.get("x_m")), _num(p.get("y_m"))) for p in poses]).reshape(-1, 3)
    pose_arr = pose_arr[np.isfinite(pose_arr).all(axis=1)]
    pose_arr = pose_arr[np.argsort(pose_arr[:, 0], kind="stable")]
    logged = np.array([_pair(r.get("pose")) for r in cycles]).reshape(-1, 2)
    pose_xy = logged.copy()
    missing = ~np.isfinite(pose_xy).all(axis=1)
    if missing.any() and len(pose_arr):
        pose_xy[missing, 0] = np.interp(t[missing], pose_arr[:, 0], pose_arr[:, 1])
        pose_xy[missing, 1] = np.interp(t[missing], pose_arr[:, 0], pose_arr[:, 2])
    if not len(pose_arr):
        notes.append("no pose records: the trajectory is the planned cycles' poses")
        ok = np.isfinite(logged).all(axis=1)
        pose_arr = np.column_stack([t[ok], logged[ok]]) if ok.any() else np.zeros((0, 3))

    operator = []
    commanded_goal = (math.nan, math.nan)
    last_t = 0.0
    for r in rows:  # the command socket's records carry no time: placed at the cycle before them
        if r["type"] in ("cycle", "held") and isinstance(r.get("t"), (int, float)):
            last_t = float(r["t"]) - t0
        elif r["type"] == "command":
            req: dict = r["request"] if isinstance(r.get("request"), dict) else {}
            ok = r.get("ok", True)
            operator.append((last_t, f"{req.get('cmd', '?')}{'' if ok else ' (refused)'}"))
            if req.get("cmd") == "goal" and ok:
                commanded_goal = (_num(req.get("x")), _num(req.get("y")))

    route = header.get("route_xy_m")
    route_arr = None
    if isinstance(route, list) and route:
        try:
            route_arr = np.asarray(route, np.float64).reshape(-1, 2)
        except ValueError:
            notes.append("the config record's route_xy_m is not a list of (x, y): not drawn")
    goal = _pair(header.get("goal_xy_m"))
    if not math.isfinite(goal[0]):  # the robot started without a goal: the last one commanded
        goal = commanded_goal
    start = _pair((sim or {}).get("start_pose"))
    if not math.isfinite(start[0]) and len(pose_arr):
        start = (float(pose_arr[0, 1]), float(pose_arr[0, 2]))
    summary = next((r for r in reversed(rows) if r["type"] == "summary"), None)
    if summary is None:
        notes.append("no summary record: the run did not end cleanly (a crash, a kill, or a torn log)")
    active = [_latched(r) for r in cycles]
    series = RunSeries(
        log=log_path, t0_s=t0, t_s=t, held=np.array([bool(r.get("held")) or r["type"] == "held" for r in cycles]),
        brake=np.array([bool(r.get("brake")) for r in cycles]), reason=[str(r.get("reason") or "") for r in cycles],
        cmd_steer_rad=cmd[:, 0], cmd_speed_mps=cmd[:, 1], planned_steer_rad=planned[:, 0], planned_speed_mps=planned[:, 1],
        measured_speed_mps=col("speed"), speed_cap_mps=col("speed_cap"), compute_ms=col("compute_ms"), plan_ms=col("plan_ms"),
        budget=col("budget"), pose_xy_m=pose_xy, critics=critics, poses=pose_arr, faults=_spans(t, active, period),
        operator=operator, period_s=period, late_limit_ms=1000 * late_periods * period if math.isfinite(late_periods) else None,
        max_budget=int(b) if math.isfinite(b := _num(_get(config, "control", "mpc", "budget"))) else None,
        route_xy_m=route_arr, goal_xy_m=goal if math.isfinite(goal[0]) else None, start_xy_m=start if math.isfinite(start[0]) else None,
        summary=summary, notes=notes)
    if not np.isfinite(series.compute_ms).any():
        notes.append("no compute times (no cycle planned): the cycle time panel is empty")
    if load_map:
        series.grid, series.map_source = _load_map(header, sim, log_path, notes)
        if series.grid is None:
            series.scan_points_m = _scan_cloud(rows, config, notes)
            series.map_source = "scan returns" if series.scan_points_m is not None else "none"
    return series


def _headline(s: RunSeries) -> str:
    sm = s.summary or {}
    parts = [f"outcome {sm.get('outcome', 'unknown (no summary)')}", f"{s.t_s[-1]:.1f} s", f"{len(s.t_s)} cycles"]
    if isinstance(sm.get("path_length_m"), (int, float)):
        parts.append(f"{sm['path_length_m']:.1f} m")
    if isinstance(sm.get("latency_ms_p50"), (int, float)) and isinstance(sm.get("latency_ms_p99"), (int, float)):
        parts.append(f"loop p50 {sm['latency_ms_p50']:.1f} / p99 {sm['latency_ms_p99']:.1f} ms")
    if isinstance(sm.get("deadline_misses"), int):
        parts.append(f"misses {sm['deadline_misses']}")
    return ", ".join(parts)


def _timeline_rows(s: RunSeries) -> list[tuple[str, str, list]]:
    """``(label, kind, items)`` rows: ``"fault"`` rows hold spans, ``"brake"`` and ``"operator"``
    rows hold times; at most ``_MAX_ROWS``, the rarest brake reasons merged into "other brakes"."""
    rows: list[tuple[str, str, list]] = []
    by_fault: dict[str, list[FaultSpan]] = {}
    for span in s.faults:
        by_fault.setdefault(span.name, []).append(span)
    rows += [(f"fault: {name}", "fault", spans) for name, spans in by_fault.items()]
    brakes: dict[str, list[float]] = {}
    for i in np.flatnonzero(s.brake):
        reason = s.reason[i]
        if reason.startswith("not armed: "):
            continue  # the fault rows show these
        brakes.setdefault(reason_kind(reason), []).append(float(s.t_s[i]))
    room = max(1, _MAX_ROWS - len(rows) - (1 if s.operator else 0))
    ordered = sorted(brakes.items(), key=lambda kv: -len(kv[1]))
    if len(ordered) > room:
        other = [t for _, ts in ordered[room - 1:] for t in ts]
        ordered = ordered[: room - 1] + [("other brakes", sorted(other))]
    rows += [(f"brake: {k}", "brake", ts) for k, ts in ordered]
    if s.operator:
        rows.append(("operator commands", "operator", [t for t, _ in s.operator]))
    return rows


def _map_extent(s: RunSeries, truth: SimTruth, grid: OccupancyGrid | None) -> tuple[float, float, float, float]:
    """``(x0, x1, y0, y1)`` [m] of what the map panel shows: the map, else the scans and the path."""
    if grid is not None:
        return grid.geometry.extent_m
    pts = [s.poses[:, 1:3]] + ([s.scan_points_m] if s.scan_points_m is not None else [])
    xy = np.concatenate([p for p in pts if len(p)] or [np.zeros((1, 2))])
    (x0, y0), (x1, y1) = xy.min(axis=0), xy.max(axis=0)
    return float(x0) - 0.5, float(x1) + 0.5, float(y0) - 0.5, float(y1) + 0.5


def summary_text(n: dict, width: int = 88) -> str:
    """The figure's summary panel: :func:`numbers` as lines a reader scans."""
    def short(text: str) -> str:
        return text if len(text) <= width else text[: width - 1] + "…"

    c, b = n["compute_ms"], n["budget"]
    lines = [f"outcome   {n['outcome'] or 'unknown (no summary record)'}",
             f"cycles    {n['cycles']} in {n['duration_s']:.1f} s, held ticks {n['held_ticks']}",
             f"compute   p50 {c['p50']} / p99 {c['p99']} / max {c['max']} ms (period {n['period_ms']:g} ms)",
             f"budget K  {b['min']} .. {b['max']} (configured {b['configured']})",
             f"brakes    {n['brakes']}"]
    lines += [short(f"  {count:>4}x {reason}") for reason, count in list(n["brakes_by_reason"].items())[:6]]
    lines.append(f"faults    {len(n['faults'])}")
    lines += [short(f"  {f['start_s']:7.2f} .. {f['end_s']:7.2f} s  {f['name']}") for f in n["faults"][:6]]
    if n["largest_critic_of_chosen"]:
        lines.append(short("largest critic: " + ", ".join(f"{k} {v}x" for k, v in n["largest_critic_of_chosen"].items())))
    lines += [short(f"note: {note}") for note in n["notes"][:4]]
    return "\n".join(lines)


def build_figure(s: RunSeries, truth: SimTruth | None = None):
    """The report's figure (a :class:`matplotlib.figure.Figure`, no pyplot state): the map on the
    left, the time panels on the right. Axes titles: "trajectory", "speed", "steering", "cycle time",
    "faults and brakes", "critics of the chosen rollout"."""
    from matplotlib.figure import Figure

    truth = truth or SimTruth()
    rows = _timeline_rows(s)
    fig = Figure(figsize=(18, 11), layout="constrained")
    outer = fig.add_gridspec(1, 2, width_ratios=(1.0, 1.35))
    # The map keeps its aspect: a wide one leaves room below it, where the counts go.
    grid = truth.grid if truth.grid is not None else s.grid
    x0, x1, y0, y1 = _map_extent(s, truth, grid)
    map_share = min(0.85, max(0.4, 7.0 * (y1 - y0) / max(x1 - x0, 1e-6) / 11.0 + 0.12))
    left = outer[0].subgridspec(2, 1, height_ratios=(map_share, 1.0 - map_share))
    ax_map = fig.add_subplot(left[0])
    ax_text = fig.add_subplot(left[1])
    heights = (1.0, 0.8, 1.0, max(0.6, 0.14 * len(rows) + 0.3), 1.0)
    right = outer[1].subgridspec(5, 1, height_ratios=heights)
    ax_speed = fig.add_subplot(right[0])
    axes = [ax_speed] + [fig.add_subplot(right[i], sharex=ax_speed) for i in range(1, 5)]
    _, ax_steer, ax_cycle, ax_faults, ax_critics = axes

    # -- the map --
    if grid is not None:
        ax_map.imshow(grid.occupied, cmap="Greys", extent=grid.geometry.extent_m, origin="upper", interpolation="nearest")
    elif s.scan_points_m is not None and len(s.scan_points_m):
        ax_map.scatter(s.scan_points_m[:, 0], s.scan_points_m[:, 1], s=3, color="0.35", marker=".", linewidths=0, label="scan returns")
    if s.route_xy_m is not None:
        ax_map.plot(s.route_xy_m[:, 0], s.route_xy_m[:, 1], "--", color="tab:orange", lw=1, label="route")
    if truth.trajectory is not None and len(truth.trajectory):
        tr = np.asarray(truth.trajectory)
        sc = ax_map.scatter(tr[:, 1], tr[:, 2], c=tr[:, 4], s=2, cmap="viridis", vmin=0)
        fig.colorbar(sc, ax=ax_map, location="bottom", shrink=0.6, label="plant speed [m/s]")
    if len(s.poses):
        ax_map.plot(s.poses[:, 1], s.poses[:, 2], "-", color="tab:blue", lw=0.8, alpha=0.7, label="pose (logged)")
    for i, xy in enumerate(truth.people_paths):
        xy = np.asarray(xy)
        ax_map.plot(xy[:, 0], xy[:, 1], "-", color="tab:red", lw=0.8, alpha=0.6, label="people" if i == 0 else None)
        ax_map.plot(xy[-1, 0], xy[-1, 1], "o", color="tab:red", markersize=3, alpha=0.6)
    for c in truth.contacts:
        ax_map.plot(*c["person_xy_m"], "x", color="red" if c["robot_moving"] else "tab:purple", markersize=10, mew=2)
    onsets = s.brake_onsets
    if len(onsets):
        xy = s.pose_xy_m[onsets]
        ax_map.plot(xy[:, 0], xy[:, 1], "v", color="tab:orange", markersize=6, markeredgecolor="k", mew=0.5, linestyle="none",
                    label="brake began")
    latched = [f for f in s.faults if not f.name.startswith("stale:") or f.start_s > 0.0]
    for j, f in enumerate(latched[:20]):
        x, y = (np.interp(f.start_s, s.t_s, s.pose_xy_m[:, k]) for k in (0, 1))
        ax_map.plot(x, y, "X", color="red", markersize=10, markeredgecolor="k", label="fault latched" if j == 0 else None)
        ax_map.annotate(f.name, (x, y), xytext=(4, 4), textcoords="offset points", fontsize=7, color="darkred")
    if s.start_xy_m is not None:
        ax_map.plot(*s.start_xy_m, "o", color="tab:blue", label="start")
    if s.goal_xy_m is not None:
        ax_map.plot(*s.goal_xy_m, "*", color="gold", markeredgecolor="k", markersize=16, label="goal")
    ax_map.set_xlim(x0, x1)
    ax_map.set_ylim(y0, y1)
    ax_map.set_aspect("equal", adjustable="box")  # the axes fit the map: no empty band around it
    ax_map.set_xlabel("x [m]")
    ax_map.set_ylabel("y [m]")
    ax_map.legend(loc="best", fontsize=8)
    ax_map.set_title("trajectory")

    ax_text.axis("off")
    ax_text.set_title("summary", loc="left")
    ax_text.text(0.0, 1.0, summary_text(numbers(s)), va="top", ha="left", family="monospace", fontsize=8, transform=ax_text.transAxes)

    # -- time panels --
    t = s.t_s
    for ax in axes:
        for f in s.faults:
            ax.axvspan(f.start_s, f.end_s, color="red", alpha=0.06, lw=0)
        ax.grid(True, alpha=0.3)
    ax_speed.plot(t, s.cmd_speed_mps, drawstyle="steps-post", color="tab:orange", lw=1, label="commanded")
    ax_speed.plot(t, s.measured_speed_mps, ".", color="tab:blue", markersize=2, label="measured")
    if np.isfinite(s.speed_cap_mps).any():
        ax_speed.plot(t, s.speed_cap_mps, ":", color="0.4", lw=1, label="speed cap")
    driven = np.abs(np.concatenate([s.cmd_speed_mps, s.measured_speed_mps]))
    top = float(np.nanmax(driven)) if np.isfinite(driven).any() else 0.0
    bottom = float(np.nanmin(np.concatenate([s.cmd_speed_mps, s.measured_speed_mps, [0.0]])))
    ax_speed.set_ylim(1.3 * bottom - 0.05, 1.3 * top + 0.1)  # the cap shows where it bites, not at the vehicle's maximum
    ax_speed.set_ylabel("speed [m/s]")
    ax_speed.set_title("speed")
    ax_speed.legend(loc="upper right", fontsize=8)

    ax_steer.plot(t, s.cmd_steer_rad, drawstyle="steps-post", color="tab:orange", lw=1, label="commanded")
    ax_steer.plot(t, s.planned_steer_rad, ".", color="tab:green", markersize=2, label="planned")
    ax_steer.set_ylabel("steering [rad]")
    ax_steer.set_title("steering")
    ax_steer.legend(loc="upper right", fontsize=8)

    ax_cycle.plot(t, s.compute_ms, ".", color="tab:purple", markersize=3, label="compute")
    ax_cycle.plot(t, s.plan_ms, ".", color="tab:cyan", markersize=2, label="plan")
    ax_cycle.axhline(1000 * s.period_s, color="k", lw=0.8, label=f"period {1000 * s.period_s:.0f} ms")
    if s.late_limit_ms is not None:
        ax_cycle.axhline(s.late_limit_ms, color="red", lw=0.8, ls="--", label=f"late limit {s.late_limit_ms:.0f} ms")
    ax_cycle.set_ylabel("[ms]")
    ms = np.concatenate([s.compute_ms, s.plan_ms, [1000 * s.period_s, s.late_limit_ms or 0.0]])
    ax_cycle.set_ylim(0, 1.15 * float(np.nanmax(ms)))
    ax_cycle.set_title("cycle time")
    ax_budget = ax_cycle.twinx()
    ax_budget.plot(t, s.budget, drawstyle="steps-post", color="tab:brown", lw=1, label="budget K")
    if s.max_budget:
        ax_budget.axhline(s.max_budget, color="tab:brown", lw=0.6, ls=":")
    ax_budget.set_ylabel("budget K [samples]", color="tab:brown")
    k_top = max(float(np.nanmax(s.budget)) if np.isfinite(s.budget).any() else 0.0, s.max_budget or 0, 1.0)
    ax_budget.set_ylim(0, 1.6 * k_top)  # K sits below the late-plan line, not on it
    lines = ax_cycle.get_legend_handles_labels()
    more = ax_budget.get_legend_handles_labels()
    ax_cycle.legend(lines[0] + more[0], lines[1] + more[1], loc="upper right", fontsize=8)

    colors = {"fault": "tab:red", "brake": "tab:orange", "operator": "tab:green"}
    for y, (_, kind, items) in enumerate(rows):
        if kind == "fault":
            ax_faults.broken_barh([(f.start_s, max(f.end_s - f.start_s, s.period_s)) for f in items], (y - 0.35, 0.7),
                                  color=colors[kind], alpha=0.8)
        else:
            ax_faults.eventplot([items], lineoffsets=y, linelengths=0.7, colors=colors[kind], linewidths=0.8)
    ax_faults.set_yticks(range(len(rows)), [label if len(label) <= 40 else label[:39] + "…" for label, _, _ in rows], fontsize=7)
    ax_faults.set_ylim(-0.6, max(len(rows), 1) - 0.4)
    ax_faults.invert_yaxis()
    ax_faults.set_title("faults and brakes" + ("" if rows else ": none"))

    for name, values in s.critics.items():
        ax_critics.plot(t, values, lw=1, label=name)
    if s.critics:
        ax_critics.set_yscale("symlog", linthresh=1e-2)
        ax_critics.legend(loc="upper right", fontsize=7, ncols=min(4, len(s.critics)))
    ax_critics.set_ylabel("cost")
    ax_critics.set_xlabel(f"time since the first cycle [s] (log clock {s.t0_s:.2f} s)")
    ax_critics.set_title("critics of the chosen rollout" + ("" if s.critics else ": none in this log"))
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)

    title = truth.headline or _headline(s)
    fig.suptitle(f"{title}\n{s.log.resolve().name}; map: {s.map_source}", fontsize=11)
    return fig


def _percentile(values: np.ndarray, q: float) -> float | None:
    v = values[np.isfinite(values)]
    return round(float(np.percentile(v, q)), 3) if len(v) else None


def _int(value: float | None) -> int | None:
    return None if value is None else int(value)


def numbers(s: RunSeries) -> dict:
    """``report.json``: what the figure shows, counted."""
    brakes = Counter(reason_kind(s.reason[i]) for i in np.flatnonzero(s.brake))
    largest: Counter[str] = Counter()
    if s.critics:
        stack = np.column_stack(list(s.critics.values()))
        ok = np.isfinite(stack).all(axis=1)
        names = list(s.critics)
        largest.update(names[j] for j in np.argmax(stack[ok], axis=1))
    return {
        "log": str(s.log), "cycles": int(len(s.t_s)), "held_ticks": int(s.held.sum()), "duration_s": round(float(s.t_s[-1]), 3),
        "outcome": (s.summary or {}).get("outcome"), "map": s.map_source,
        "compute_ms": {"p50": _percentile(s.compute_ms, 50), "p99": _percentile(s.compute_ms, 99), "max": _percentile(s.compute_ms, 100)},
        "plan_ms": {"p50": _percentile(s.plan_ms, 50), "p99": _percentile(s.plan_ms, 99)},
        "period_ms": round(1000 * s.period_s, 3),
        "budget": {"min": _int(_percentile(s.budget, 0)), "max": _int(_percentile(s.budget, 100)), "configured": s.max_budget},
        "brakes": int(s.brake.sum()), "brakes_by_reason": dict(brakes.most_common()),
        "faults": [{"name": f.name, "start_s": round(f.start_s, 3), "end_s": round(f.end_s, 3)} for f in s.faults],
        "operator_commands": [{"t_s": round(t, 3), "command": c} for t, c in s.operator],
        "largest_critic_of_chosen": dict(largest.most_common()),
        "notes": s.notes,
    }


def _write_table(s: RunSeries, path: Path) -> None:
    names = list(s.critics)
    head = ["t_s", "held", "brake", "reason", "cmd_steer_rad", "cmd_speed_mps", "planned_steer_rad", "planned_speed_mps",
            "measured_speed_mps", "speed_cap_mps", "compute_ms", "plan_ms", "budget", "x_m", "y_m"] + [f"critic_{n}" for n in names]

    def cell(v) -> str:
        return "" if isinstance(v, float) and not math.isfinite(v) else repr(v)  # floats round-trip: the log's values

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for i in range(len(s.t_s)):
            row = [float(s.t_s[i]), int(s.held[i]), int(s.brake[i]), s.reason[i], float(s.cmd_steer_rad[i]), float(s.cmd_speed_mps[i]),
                   float(s.planned_steer_rad[i]), float(s.planned_speed_mps[i]), float(s.measured_speed_mps[i]), float(s.speed_cap_mps[i]),
                   float(s.compute_ms[i]), float(s.plan_ms[i]), float(s.budget[i]), float(s.pose_xy_m[i, 0]), float(s.pose_xy_m[i, 1])]
            w.writerow([cell(v) for v in row + [float(s.critics[n][i]) for n in names]])


def write_report(run: str | Path, out: str | Path | None = None, truth: SimTruth | None = None) -> dict:
    """Read the run log of ``run`` and write ``report.png``, ``report.csv`` and ``report.json`` into
    ``out`` (default: the run folder for a folder or its link, ``<folder>/report-<log stem>`` for a
    log file). Returns ``report.json``'s content with the paths written (``files``) and, without
    matplotlib, why there is no figure (``figure_missing``). :class:`ReportError` on bad input."""
    run = Path(run)
    s = load_run(run, load_map=truth is None or truth.grid is None)
    if truth is not None and truth.grid is not None:
        s.map_source = "the simulated world"
    if out is None:
        out = run if run.is_dir() else (run.parent if run.is_symlink() else run.parent / f"report-{s.log.stem}")
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        result = numbers(s)
        (out / NUMBERS).write_text(json.dumps(result, indent=1))
        _write_table(s, out / TABLE)
    except OSError as exc:
        raise ReportError(f"{out}: cannot write the report ({exc.strerror or exc})") from exc
    result["files"] = [str(out / NUMBERS), str(out / TABLE)]
    try:
        fig = build_figure(s, truth)
    except ImportError:
        result["figure_missing"] = "matplotlib is not installed (pip install 'cfu-onboard[viz]')"
        return result
    try:
        fig.savefig(out / FIGURE, dpi=100)
    except OSError as exc:
        raise ReportError(f"{out / FIGURE}: cannot write the figure ({exc.strerror or exc})") from exc
    result["files"].insert(0, str(out / FIGURE))
    return result


def main(run: Path, out: Path | None) -> int:
    """``cfu-onboard report``: 0 written, 2 bad input or no matplotlib (a line on stderr names it)."""
    import sys

    try:
        result = write_report(run, out)
    except ReportError as exc:
        print(f"cfu-onboard report: {exc}", file=sys.stderr)
        return 2
    for note in result["notes"]:
        print(f"cfu-onboard report: note: {note}", file=sys.stderr)
    if "figure_missing" in result:
        print(f"cfu-onboard report: no figure: {result['figure_missing']}", file=sys.stderr)
    print("\n".join(result["files"]))
    return 2 if "figure_missing" in result else 0
