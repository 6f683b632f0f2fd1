"""``cfu-onboard replay BAG``: what would CFU-MPPI have commanded on a user's own recording?

A recording with a LaserScan topic and a pose topic (a rosbag2 folder with sqlite3 or MCAP
storage, a bare ``.db3`` or ``.mcap`` file, a ROS 1 ``.bag``) is read through ``rosbags`` (no ROS
install: the ``bags`` extra) and fed to :class:`onboard.core.ControlCore`, the runtime's own cycle,
as the robot's drivers would feed it. Every record goes through :class:`onboard.runlog.RunLog` in
the shapes the runtime writes, so the output is a run log like a robot's (an MCAP with the run's
ROS 2 channels: the would-be commands, the sampled rollouts, the local map, the critics' costs),
and ``cfu-onboard replay`` on it gives the same commands again.

How the recording becomes the robot's inputs:

* **Time**: the messages' header stamps (a LaserScan's is its first ray's acquisition time, REP-117's
  sensor_msgs convention), relative to the whole second before the first of them (``time_origin_s``
  in the summary: the controller's clocks are float seconds from a start, as on the robot). A topic
  whose header stamps are all zero (a simulator's clock may start at 0: one zero is a time) falls back, for both topics, to the bag's receive times (one
  clock for both), and the summary says so. Stamps that go back in one topic by less than
  :data:`REORDER_TOLERANCE_S` are sorted (a transport's reordering); further back the replay
  refuses, naming the first message that does: a clock jump or two recordings in one bag would
  otherwise be interleaved into one drive that never happened.
* **Pose**: ``geometry_msgs/msg/PoseStamped``, ``PoseWithCovarianceStamped`` or
  ``nav_msgs/msg/Odometry`` (x, y and the yaw of the quaternion, in the pose topic's frame), through
  the core's pose checks (jumps, non-finite), its pose buffer (the pose at the scan's mid time is
  interpolated from the stream) and its speed estimate (pose differences, as on the robot without
  wheel telemetry).
* **LiDAR**: each LaserScan's own geometry replaces the RPLIDAR's 360-degree model: beam ``i`` at
  ``angle_min + i * angle_increment`` (CCW, REP-103), a field of view of any width (a 180-degree
  scanner's missing rear half is no sector gone dark: it has no beams). Per REP-117, NaN (no valid
  measurement), +inf (nothing within ``range_max``), -inf (too close to measure) and ranges
  outside ``[range_min, range_max]`` are "no return", as the S2 driver reports its own. The
  robot's ``lidar.max_range_m`` is lowered to the scanner's ``range_max`` where that is shorter,
  and ``lidar.min_range_m`` raised to its ``range_min``; the mount is ``lidar.mount`` of the
  configuration (``--mount`` overrides it).
* **Cycles**: a tick every control period (``control.rate_hz``), from the first scan that has a pose
  at or before it to the end of the recording; each tick plans from the latest scan and pose, as the
  robot's loop does (a faster scanner's extra scans are seen by the checks and the tracker, not
  planned from; a slower one's scan is planned from again until it is stale). The compute is
  instantaneous in the recording's time: the budget stays at ``control.mpc.budget``, and the
  output is the same on any computer.
* **Safety**: the checks that the recording can feed stay on (stale scan or pose, pose jumps, a
  blind or frozen LiDAR, the scan against the pose's motion); those that need hardware a bag does
  not have are off, and the summary lists them: the pose against the wheels (``pose.wheels_check``:
  no VESC telemetry), the actuator's health and the deadman (no CAN). The safety layer arms at the
  first fresh cycle (a person armed the robot when the recording began); a latched fault stays
  until the end as on the robot, unless ``--auto-rearm`` (the simulator's rule: fresh data clears it).
* **Goal**: ``--goal X Y`` in the pose frame, else the recording's last pose: "what would CFU-MPPI
  command to get where the recording went".

Bad recordings are :class:`BagError` with the problem named (exit status 2), never a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .estimation import StampedPose

if TYPE_CHECKING:
    from drivers.rplidar.scan import LidarScan

    from .config import RobotConfig
    from .runlog import RunLog

__all__ = ["BagError", "Recording", "ScanBeams", "REORDER_TOLERANCE_S", "POSE_TYPES", "SCAN_TYPE", "add_bag_arguments", "bag_config",
           "is_bag", "laserscan_to_scan", "read_recording", "replay_recording", "main_bag"]

log = logging.getLogger(__name__)

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
#: The pose types accepted, and where their pose is inside the message.
POSE_TYPES = {"geometry_msgs/msg/PoseStamped": ("pose",), "geometry_msgs/msg/PoseWithCovarianceStamped": ("pose", "pose"),
              "nav_msgs/msg/Odometry": ("pose", "pose")}
#: A stamp this much (s) behind the latest one before it in its topic is a transport's reordering
#: (sorted); further behind, the recording holds a clock jump or two recordings (refused).
REORDER_TOLERANCE_S = 0.5
#: A progress line every this many cycles (a plan takes tens of milliseconds: a long recording, minutes).
PROGRESS_CYCLES = 600
#: Ticks this close after the recording's end still run (float sums of the period).
TICK_TOL_S = 1e-6
#: The longest sweep (s) taken from a LaserScan's ``scan_time`` when it has no ``time_increment``.
MAX_SWEEP_S = 0.5
#: The checks that a recording cannot feed, off for a bag replay (printed in the summary).
CHECKS_OFF = ("pose.wheels_check: the pose against the wheels (no VESC telemetry in a recording)",
              "actuator health, CAN and the deadman (no actuator: the commands are recorded, not sent)")
CHECKS_ON = ("stale scan and pose", "pose jumps and non-finite poses", "LiDAR blind or frozen",
             "the scan against the pose's motion (lidar.motion_check)")
#: What marks an MCAP file as this project's own run log rather than a foreign recording.
OWN_MCAP_MARKER = "cfu"


class BagError(Exception):
    """A recording that cannot be replayed, with what is wrong (the CLI's exit status 2)."""


@dataclass
class ScanBeams:
    """Counts of a recording's beams by what REP-117 calls them (all scans together)."""

    beams: int = 0
    nan: int = 0
    pos_inf: int = 0
    neg_inf: int = 0
    out_of_range: int = 0

    def to_dict(self) -> dict:
        return {"beams": self.beams, "nan_no_measurement": self.nan, "inf_nothing_in_range": self.pos_inf,
                "neg_inf_too_close": self.neg_inf, "outside_range_min_max": self.out_of_range}


@dataclass
class Recording:
    """What a replay needs from a recording, on one clock (s from ``time_origin_s``).

    Attributes:
        scans: the LaserScans as the driver's :class:`drivers.rplidar.scan.LidarScan` (stamped at
            the last ray, CCW angles in [0, 2 pi) ascending, "no return" as inf), by stamp.
        poses: by stamp; ``frames``: the scan's and the pose's ``frame_id``.
        time_base: ``"header"`` or ``"receive"`` (header stamps missing); ``sorted_messages``: per
            topic, how many messages came out of order and were sorted.
        lidar: the first scan's geometry (``fov_deg``, ``beams``, ``range_min_m``, ``range_max_m``).
    """

    path: Path
    scan_topic: str
    pose_topic: str
    pose_type: str
    scans: list = field(repr=False)
    poses: list[StampedPose] = field(repr=False)
    time_origin_s: float
    time_base: str
    frames: dict
    lidar: dict
    beams: ScanBeams
    sorted_messages: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def _rosbags():
    """The rosbags modules (the ``bags`` extra), or a BagError that says how to install them."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise BagError(f"reading a recording needs the rosbags package ({exc}): pip install 'cfu-onboard[bags]'") from None
    return AnyReader, AnyReaderError, Stores, get_typestore


def is_bag(path: Path, scan_topic: str | None = None) -> bool:
    """Whether ``cfu-onboard replay PATH`` is given a recording (for :func:`main_bag`) rather than
    this project's run log (for :mod:`onboard.replay`): ``--scan-topic`` given, a folder with
    ``metadata.yaml``, a ``.bag`` or ``.db3``, or an ``.mcap`` that is not a run log of ours."""
    path = Path(path)
    if scan_topic is not None or (path.is_dir() and (path / "metadata.yaml").exists()):
        return True
    suffix = path.suffix.lower()
    if suffix in (".bag", ".db3"):
        return True
    return suffix == ".mcap" and not _own_mcap(path)


def _own_mcap(path: Path) -> bool:
    """An MCAP written by this project's run log: a metadata record, channel or schema named cfu*."""
    try:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - unreadable here: the bag reader names the problem
        return False
    if summary is None:
        return False
    names = [m.name for m in summary.metadata_indexes] + [c.topic for c in summary.channels.values()]
    names += [s.name for s in summary.schemas.values()]
    return any(n.lower().lstrip("/").startswith(OWN_MCAP_MARKER) for n in names)


def _stamp_ns(header) -> int:
    """A header's stamp in integer nanoseconds (exact: seconds since 1970 as a float64 resolve 0.24 us)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _yaw(q) -> float:
    """The heading (rad, CCW about z) of a quaternion."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def laserscan_to_scan(msg, stamp_s: float, sequence: int, beams: ScanBeams | None = None) -> LidarScan:
    """One ``sensor_msgs/LaserScan`` as the driver's :class:`LidarScan` (see the module docstring).

    ``stamp_s``: the first ray's time on the replay's clock (the header's, or the receive time);
    the scan is stamped at its last ray, ``time_increment x (N - 1)`` later, or ``scan_time``
    later where the driver gives no ``time_increment`` (a sweep lasts about the time between
    scans; the checks of the scan against the pose need the poses to its end). Raises
    :class:`BagError` for a scan without beams, beam directions or a range interval."""
    from drivers.rplidar.scan import LidarScan

    r = np.asarray(msg.ranges, dtype=np.float32).reshape(-1)
    n = int(r.size)
    inc, a0 = float(msg.angle_increment), float(msg.angle_min)
    lo, hi = float(msg.range_min), float(msg.range_max)
    if n == 0:
        raise BagError(f"scan {sequence}: a LaserScan without ranges")
    if not (math.isfinite(inc) and inc != 0.0 and math.isfinite(a0)):
        raise BagError(f"scan {sequence}: angle_min {a0:.6g} / angle_increment {inc:.6g}: the beams' directions are unknown")
    if not (math.isfinite(lo) and lo >= 0.0 and hi > lo):
        raise BagError(f"scan {sequence}: range_min {lo} / range_max {hi}: not a range interval")
    finite = np.isfinite(r)
    outside = finite & ((r < lo) | (r > hi))
    if beams is not None:
        beams.beams += n
        beams.nan += int(np.isnan(r).sum())
        beams.pos_inf += int(np.isposinf(r).sum())
        beams.neg_inf += int(np.isneginf(r).sum())
        beams.out_of_range += int(outside.sum())
    ranges = np.where(finite & ~outside, r, np.float32(np.inf)).astype(np.float32)
    angles = np.mod(a0 + inc * np.arange(n, dtype=np.float64), 2.0 * math.pi).astype(np.float32)
    angles[angles >= np.float32(2.0 * math.pi)] = 0.0  # (a float32 rounding up to 2 pi)
    order = np.argsort(angles, kind="stable")
    t_inc, period = float(msg.time_increment), float(msg.scan_time)
    if math.isfinite(t_inc) and t_inc != 0.0:
        duration = abs(t_inc) * (n - 1)
    else:  # the driver does not say when each ray was taken: a sweep of scan_time (the time between scans)
        duration = period if math.isfinite(period) and 0.0 < period <= MAX_SWEEP_S else 0.0
    return LidarScan(np.ascontiguousarray(ranges[order]), np.ascontiguousarray(angles[order]), stamp_s + duration, duration, sequence)


def _order(topic: str, stamps: np.ndarray) -> tuple[np.ndarray, int]:
    """The stable sort of one topic's stamps and how many were out of order; a BagError for a stamp
    more than :data:`REORDER_TOLERANCE_S` behind the latest before it."""
    if stamps.size == 0:
        return np.zeros(0, np.int64), 0
    latest = np.maximum.accumulate(stamps)
    behind = latest - stamps
    bad = np.nonzero(behind > REORDER_TOLERANCE_S)[0]
    if bad.size:
        i = int(bad[0])
        j = int(np.argmax(stamps[:i]))
        raise BagError(f"{topic}: message {i} is stamped {behind[i]:.3f} s before message {j} (counted from 0 in the recording's "
                       "order): a clock jump or two recordings in one bag, which sorting would interleave into one drive; "
                       "replay each part on its own (`ros2 bag convert` or rosbags-convert can split it)")
    return np.argsort(stamps, kind="stable"), int((behind > 0.0).sum())


def read_recording(path: str | Path, scan_topic: str = "/scan", pose_topic: str = "/pose") -> Recording:
    """Read the scans and poses of a recording (see the module docstring); a :class:`BagError`
    names what is missing or wrong."""
    AnyReader, AnyReaderError, Stores, get_typestore = _rosbags()
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such file or folder")
    if path.is_dir() and not (path / "metadata.yaml").exists():
        raise BagError(f"{path}: a folder without metadata.yaml is no rosbag2 recording (give the folder ros2 bag wrote, "
                       "or its .db3 / .mcap file)")
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            return _read(reader, path, scan_topic, pose_topic)
    except BagError:
        raise
    except (AnyReaderError, OSError) as exc:
        raise BagError(f"{path}: cannot read the recording ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - a damaged file may fail anywhere in the readers: named, never a traceback
        raise BagError(f"{path}: cannot read the recording ({type(exc).__name__}: {exc})") from None


def _read(reader, path: Path, scan_topic: str, pose_topic: str) -> Recording:
    topics = reader.topics
    if not topics or reader.message_count == 0:
        raise BagError(f"{path}: the recording holds no messages")
    listing = ", ".join(f"{name} ({info.msgtype})" for name, info in sorted(topics.items()))
    for option, topic, wanted in (("--scan-topic", scan_topic, (SCAN_TYPE,)), ("--pose-topic", pose_topic, tuple(POSE_TYPES))):
        if topic not in topics:
            raise BagError(f"{path}: no topic {topic!r} ({option}); the recording has: {listing}")
        if topics[topic].msgtype not in wanted:
            raise BagError(f"{path}: topic {topic} is {topics[topic].msgtype}, not {' or '.join(wanted)} ({option})")
        if not topics[topic].msgcount:
            raise BagError(f"{path}: topic {topic} ({option}) has no messages")
    pose_type = topics[pose_topic].msgtype
    conns = [c for c in reader.connections if c.topic in (scan_topic, pose_topic)]
    raw_scans: list[tuple[int, int, Any]] = []  # (header stamp ns, receive ns, message)
    raw_poses: list[tuple[int, int, float, float, float]] = []  # (header stamp ns, receive ns, x, y, yaw)
    frames = {"scan": "", "pose": ""}
    for i, (conn, t_ns, data) in enumerate(reader.messages(connections=conns)):
        try:
            msg = reader.deserialize(data, conn.msgtype)
        except Exception as exc:  # noqa: BLE001 - a damaged message: named with its topic and place
            raise BagError(f"{path}: message {i} on {conn.topic} cannot be decoded ({exc})") from None
        if conn.topic == scan_topic:
            frames["scan"] = frames["scan"] or msg.header.frame_id
            raw_scans.append((_stamp_ns(msg.header), t_ns, msg))
        else:
            frames["pose"] = frames["pose"] or msg.header.frame_id
            p = msg
            for attr in POSE_TYPES[pose_type]:
                p = getattr(p, attr)
            raw_poses.append((_stamp_ns(msg.header), t_ns, float(p.position.x), float(p.position.y), _yaw(p.orientation)))
    notes = []
    # (a simulator's clock starts at 0: one zero stamp is a time, all of them are no stamps)
    header_ok = any(s > 0 for s, *_ in raw_scans) and any(s > 0 for s, *_ in raw_poses)
    if header_ok:
        scan_ns = np.array([s for s, *_ in raw_scans], np.int64)
        pose_ns = np.array([s for s, *_ in raw_poses], np.int64)
        time_base = "header"
    else:
        scan_ns = np.array([t for _, t, _ in raw_scans], np.int64)
        pose_ns = np.array([t for _, t, *_ in raw_poses], np.int64)
        time_base = "receive"
        notes.append("header stamps missing (all zero) on the scan or pose topic: the bag's receive times are the time base")
        log.warning("%s: %s", path, notes[-1])
    origin_ns = min(int(scan_ns.min()), int(pose_ns.min())) // 1_000_000_000 * 1_000_000_000
    origin = origin_ns // 1_000_000_000
    scan_t, pose_t = 1e-9 * (scan_ns - origin_ns), 1e-9 * (pose_ns - origin_ns)  # exact to well under a microsecond
    scan_order, scans_sorted = _order(scan_topic, scan_t)
    pose_order, poses_sorted = _order(pose_topic, pose_t)
    beams = ScanBeams()
    try:
        scans = [laserscan_to_scan(raw_scans[j][2], float(scan_t[j]), seq, beams) for seq, j in enumerate(scan_order)]
    except BagError as exc:
        raise BagError(f"{path}: {scan_topic} {exc} (scans counted from 0 by stamp)") from None
    poses = [StampedPose(float(pose_t[j]), *raw_poses[j][2:]) for j in pose_order]
    if poses[0].stamp_s > scans[-1].stamp_s:
        raise BagError(f"{path}: no pose at or before any scan: the poses ({pose_topic}) begin {poses[0].stamp_s:.3f} s and the "
                       f"last scan ends {scans[-1].stamp_s:.3f} s after {origin} s ({time_base} stamps): different clocks?")
    first = raw_scans[int(scan_order[0])][2]
    n = len(first.ranges)
    lidar = {"beams": n, "fov_deg": round(math.degrees(abs(float(first.angle_increment)) * n), 2),
             "angle_min_rad": round(float(first.angle_min), 6), "angle_increment_rad": float(first.angle_increment),
             "range_min_m": float(first.range_min), "range_max_m": float(first.range_max)}
    return Recording(path, scan_topic, pose_topic, pose_type, scans, poses, float(origin), time_base, frames, lidar, beams,
                     {scan_topic: scans_sorted, pose_topic: poses_sorted}, notes)


def bag_config(config: RobotConfig, rec: Recording, mount: tuple[float, float, float] | None = None, auto_rearm: bool = False) -> RobotConfig:
    """The robot's configuration as a replay of ``rec`` runs it: the checks a recording cannot feed
    off, armed at the first fresh cycle, the LiDAR's range within the scanner's, the plan in-process."""
    lid = config.lidar
    lo, hi = rec.lidar["range_min_m"], rec.lidar["range_max_m"]
    lidar = dataclasses.replace(lid, min_range_m=min(max(lid.min_range_m, lo), 10.0), max_range_m=max(min(lid.max_range_m, hi), 0.1))
    if mount is not None:
        lidar = dataclasses.replace(lidar, mount=dataclasses.replace(lid.mount, x_m=mount[0], y_m=mount[1], yaw_rad=mount[2]))
    return dataclasses.replace(
        config, lidar=lidar, pose=dataclasses.replace(config.pose, wheels_check=False),
        safety=dataclasses.replace(config.safety, arm_on_start=True, auto_rearm=auto_rearm),
        control=dataclasses.replace(config.control, plan_process=False))


def replay_recording(rec: Recording, config: RobotConfig, goal_xy: tuple[float, float] | None = None, run_log: RunLog | None = None,
                     controller=None) -> dict:
    """Run the control core over ``rec`` (``config`` from :func:`bag_config`); returns the summary.

    ``goal_xy``: the goal in the pose frame [m] (None: the recording's last pose). ``run_log``:
    where the records go (the runtime's shapes: config, scan, pose, cycle, summary)."""
    from cfu.mission import Mission

    from .channels import VIEW_KEY, cycle_view
    from .core import ControlCore
    from .planner import build_controller

    last = rec.poses[-1]
    goal = (float(last.x_m), float(last.y_m)) if goal_xy is None else (float(goal_xy[0]), float(goal_xy[1]))
    mission = Mission(goal, None, config.control.mission)
    if controller is None:
        controller, _ = build_controller(config)
    core = ControlCore(config, controller, mission)
    if run_log is not None:
        run_log.header(config, mission)
        run_log.write("recording", path=str(rec.path), scan_topic=rec.scan_topic, pose_topic=rec.pose_topic, pose_type=rec.pose_type,
                      time_origin_s=rec.time_origin_s, time_base=rec.time_base, frames=rec.frames, lidar=rec.lidar,
                      checks_off=list(CHECKS_OFF))
    scans, poses = rec.scans, rec.poses
    start = next((s.stamp_s for s in scans if s.stamp_s >= poses[0].stamp_s), None)
    assert start is not None  # read_recording refuses a recording whose poses begin after its last scan
    end = max(scans[-1].stamp_s, poses[-1].stamp_s)
    period = config.period_s
    i_scan = i_pose = 0
    reasons: Counter[str] = Counter()
    cycles = planned = commands = 0
    steer = [math.inf, -math.inf]
    speed = [math.inf, -math.inf]
    planned_from: set[int] = set()
    arrived_s = None
    k = 0
    while (now := start + k * period) <= end + TICK_TOL_S:
        k += 1
        while i_pose < len(poses) and poses[i_pose].stamp_s <= now:
            p = poses[i_pose]
            if core.on_pose(p.stamp_s, p.x_m, p.y_m, p.yaw_rad) and run_log is not None:
                run_log.write("pose", stamp_s=p.stamp_s, x_m=p.x_m, y_m=p.y_m, yaw_rad=p.yaw_rad, frame=i_pose)
            i_pose += 1
        while i_scan < len(scans) and scans[i_scan].stamp_s <= now:
            core.on_scan(scans[i_scan])
            if run_log is not None:
                run_log.scan(scans[i_scan])
            i_scan += 1
        out = core.step(now)
        if k % PROGRESS_CYCLES == 0:
            log.info("%s: %.0f of %.0f s planned", rec.path.name, now - start, end - start)
        core.take_replan()  # (no route planner here: a blocked route is in the record, not re-planned)
        cycles += 1
        rec_ = out.record
        if "planned" in rec_:
            planned += 1
            planned_from.add(rec_["scan_sequence"])
        cmd = out.command
        if cmd.brake:
            reasons[cmd.reason.split(" (")[0]] += 1
        else:
            commands += 1
            steer = [min(steer[0], cmd.steer_rad), max(steer[1], cmd.steer_rad)]
            speed = [min(speed[0], cmd.speed_mps), max(speed[1], cmd.speed_mps)]
        if out.arrived and arrived_s is None:
            arrived_s = now
        if run_log is not None:  # as the runtime's CycleIO.apply logs a cycle
            if out.scan is not None and run_log.log_scans:
                run_log.scan(out.scan, force=True)  # the replay needs every scan a plan used
            view = cycle_view(out.result)  # the rollouts, plan and local map for the ROS 2 channels
            run_log.write("cycle", **rec_, **({} if view is None else {VIEW_KEY: view}))
    core_summary = core.summary()
    notes = list(rec.notes)
    rates = {"scan": _rate_hz([x.stamp_s for x in scans]), "pose": _rate_hz([p.stamp_s for p in poses])}
    for src, limit in (("scan", config.lidar.stale_after_s), ("pose", config.pose.stale_after_s)):
        if rates[src] * limit < 1.0:
            notes.append(f"the {src} topic comes at {rates[src]:.1f} Hz: slower than one per {src.replace('scan', 'lidar')}.stale_after_s "
                         f"({limit} s), so most cycles brake on stale data as the robot's would")
    summary = {
        "recording": str(rec.path), "scan_topic": rec.scan_topic, "pose_topic": rec.pose_topic, "pose_type": rec.pose_type,
        "frames": rec.frames, "time_base": rec.time_base, "time_origin_s": rec.time_origin_s, "notes": notes,
        "lidar": rec.lidar, "beams": rec.beams.to_dict(), "sorted_messages": rec.sorted_messages,
        "lidar_as_configured": {"min_range_m": config.lidar.min_range_m, "max_range_m": config.lidar.max_range_m,
                                "mount": [config.lidar.mount.x_m, config.lidar.mount.y_m, config.lidar.mount.yaw_rad]},
        "scans": len(scans), "poses": len(poses), "rates_hz": {k: round(v, 2) for k, v in rates.items()}, "scans_before_first_pose": sum(s.stamp_s < poses[0].stamp_s for s in scans),
        "scans_planned_from": len(planned_from), "duration_s": round(end - start, 3),
        "cycles": cycles, "cycles_planned": planned, "commands": commands, "brakes": cycles - commands,
        "brake_reasons": dict(reasons.most_common()), "faults": core_summary["faults"],
        "steer_rad_range": [round(v, 4) for v in steer] if commands else None,
        "speed_mps_range": [round(v, 4) for v in speed] if commands else None,
        "goal_xy_m": list(goal), "goal_from": "--goal" if goal_xy is not None else "the recording's last pose",
        "arrived_s": None if arrived_s is None else round(arrived_s, 3),
        "checks_off": list(CHECKS_OFF), "checks_on": list(CHECKS_ON),
        # how many scans the scan-against-pose check compared, and could not (the poses did not reach the scan's end)
        "scan_motion_check": None if core.scan_motion_check is None else {"compared": core.scan_motion_check.checked,
                                                                           "not_covered_by_poses": core.scan_motion_check.uncovered},
        "auto_rearm": config.safety.auto_rearm,
    }
    if run_log is not None:
        outcome = "arrived" if arrived_s is not None else "end of recording"
        run_log.write("summary", outcome=outcome, cycles=cycles, plans=core_summary["plans"], faults=core_summary["faults"],
                      duration_s=round(end - start, 3), recording=str(rec.path))
        run_log.close()
        summary["out"] = str(run_log.current)
    return summary


def _rate_hz(stamps: list[float]) -> float:
    """A topic's median rate (Hz) from its stamps (0 for fewer than two)."""
    d = np.diff(np.asarray(stamps, np.float64))
    d = d[d > 0]
    return float(1.0 / np.median(d)) if d.size else 0.0


def add_bag_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``cfu-onboard replay`` for a recording (the run log replay takes none)."""
    g = parser.add_argument_group(
        "a recording (rosbag2 folder, .db3, .mcap, ROS 1 .bag)",
        "What would CFU-MPPI command to get where the recording went? Each control period the robot's own cycle plans from the "
        "recording's latest scan and pose (header stamps; the LaserScan's angles and ranges replace the S2's model, NaN and inf "
        "are no return) and the commands, their inputs and costs go to a run log in --out. The checks that need hardware a "
        "recording lacks (the wheels, CAN, the deadman) are off; stale data, pose jumps and the LiDAR checks stay. "
        "Needs the bags extra (pip install 'cfu-onboard[bags]').")
    g.add_argument("--scan-topic", default=None, metavar="TOPIC", help="the sensor_msgs/msg/LaserScan topic (default /scan; given, LOG is "
                   "read as a recording)")
    g.add_argument("--pose-topic", default="/pose", metavar="TOPIC", help="the pose: geometry_msgs/msg/PoseStamped, "
                   "PoseWithCovarianceStamped or nav_msgs/msg/Odometry (default /pose)")
    g.add_argument("--out", type=Path, default=None, metavar="DIR", help="the run log's folder (default runs/bag-<name>-<UTC time>)")
    g.add_argument("--config", dest="bag_config", type=Path, default=None, metavar="FILE",
                   help="the robot's configuration (default config/robot.yaml)")
    g.add_argument("--goal", dest="bag_goal", type=float, nargs=2, metavar=("X", "Y"),
                   help="the goal in the pose frame [m] (default: the recording's last pose, where the recording went)")
    g.add_argument("--mount", type=float, nargs=3, metavar=("X", "Y", "YAW"),
                   help="the scanner's pose in the robot frame [m, m, rad] (default: lidar.mount of the configuration)")
    g.add_argument("--auto-rearm", action="store_true", help="a latched fault clears once the data is fresh again (the "
                   "simulator's rule; default: it stays until the end, as on the robot without a person)")


def main_bag(args: argparse.Namespace, default_config: Path | None = None) -> int:
    """``cfu-onboard replay BAG ...`` (``args`` from :func:`add_bag_arguments`; ``default_config``:
    the robot's, where neither ``replay --config`` nor ``cfu-onboard --config`` names one): prints
    the JSON summary and writes it to ``summary.json`` beside the run log; 0 done, 2 a bad
    recording, configuration or command line."""
    from .config import ConfigError, load_config
    from .runlog import RunLog

    path = Path(args.log)
    scan_topic = args.scan_topic or "/scan"
    cfg_path = args.bag_config or getattr(args, "config", None) or default_config
    try:
        config = load_config(cfg_path)
    except (ConfigError, OSError) as exc:
        print(f"cfu-onboard replay: configuration error: {exc}", file=sys.stderr)
        return 2
    try:
        rec = read_recording(path, scan_topic, args.pose_topic)
        config = bag_config(config, rec, tuple(args.mount) if args.mount else None, args.auto_rearm)
        out = args.out or Path("runs") / time.strftime(f"bag-{path.stem or 'recording'}-%Y%m%dT%H%M%SZ", time.gmtime())
        try:
            run_log = RunLog.for_config(out, config.log)
        except OSError as exc:
            raise BagError(f"--out {out}: {exc.strerror or exc}") from None
        summary = replay_recording(rec, config, tuple(args.bag_goal) if args.bag_goal else None, run_log)
    except (BagError, ValueError, FileNotFoundError) as exc:  # a bad recording, goal or model: named
        print(f"cfu-onboard replay: {exc}", file=sys.stderr)
        return 2
    (Path(out) / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return 0
