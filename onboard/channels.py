"""The run's channels: each run-log record as the ROS 2 messages the tools of the field read.

A sampling controller is debugged by looking at its samples: the run log (:mod:`onboard.runlog`,
MCAP) and the live view carry, next to the exact JSON records that ``cfu-onboard replay`` reads
(:data:`RECORD_CHANNEL`), the channels of :data:`CHANNELS` with the conventional ROS 2 types, so
Foxglove, PlotJuggler, ``ros2 bag`` and ``rosbags`` open a run without this project.

Frames (REP-103/105): x forward, y left, angles counter-clockwise. World quantities are in ``map``
(the pose source's frame: the pose, the route, the goal); what the controller sees and plans is
robot-local in ``base_link`` (the local map, the rollouts, the executed plan, the command); the
scan is in ``laser``, placed on ``base_link`` by ``lidar.mount`` (``/tf_static``). ``/tf`` carries
``map -> base_link`` at every pose, so a viewer draws the robot-local channels in the map.

Stamps: a message's log time is its record's time (``t``, a scan's or pose's ``stamp_s``; the
clock of the run: monotonic on the robot, simulated in lockstep). Robot-local messages of a cycle
carry the stamp of the pose the plan used in their header, so a viewer looks up exactly that
``/tf`` sample; a LaserScan's header stamp is its first beam's time, as the message defines it.

The per-cycle figures that have no conventional type (the critics' costs, the budget K and the
timings) are two small ``cfu_msgs`` types: numbers with names that plot as they are (Foxglove:
``/cfu/critics.critics[:]{name=="obstacle"}.chosen``), where ``diagnostic_msgs/KeyValue`` would
hold them as strings that no plot reads. Faults and brakes go to ``/diagnostics``
(``diagnostic_msgs/DiagnosticArray``), where the tools expect them.

Messages are plain dicts; :func:`encode` writes CDR with mcap-ros2-support's dynamic serializer,
except where it would loop in Python per element on the control thread: the long primitive arrays
at a message's end (a scan's 1600 ranges, a 121 x 121 grid's cells) are spliced in as bytes, and a
MarkerArray (64 rollouts), a Path, and the pose and TF written at the pose source's rate are laid
out with ``struct`` and numpy. Each gives the serializer's own bytes (``tests/test_channels.py``
compares them).
"""

from __future__ import annotations

import base64
import math
import struct
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

__all__ = ["BASE_FRAME", "CHANNELS", "Channel", "LASER_FRAME", "MAP_FRAME", "RECORD_CHANNEL", "ROLLOUTS_SHOWN", "VIEW_KEY",
           "b64_f32", "by_topic", "cycle_view", "encode", "messages", "scan_arrays"]

MAP_FRAME = "map"
BASE_FRAME = "base_link"
LASER_FRAME = "laser"
#: A cycle record's key for the arrays only the ROS 2 channels draw (:func:`cycle_view`); never in
#: the JSON record, which replay reads and which stays exact without them.
VIEW_KEY = "view"
#: Rollouts drawn per cycle (evenly spaced in cost rank: the best, the worst and the spread between).
ROLLOUTS_SHOWN = 64


@dataclass(frozen=True)
class Channel:
    """One channel: its topic, its ROS 2 type and the type's full definition (MCAP ``ros2msg``)."""

    topic: str  # e.g. "/scan"
    schema_name: str  # ROS 2 type, e.g. "sensor_msgs/msg/LaserScan"
    schema_text: str  # the ros2msg definition with its dependencies (MCAP "ros2msg" schema encoding)


# -- message definitions (the standard ROS 2 Humble ones; cfu_msgs are this project's) ---------------

_DEFS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "sensor_msgs/LaserScan": ("std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\n"
                              "float32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\n"
                              "float32[] ranges\nfloat32[] intensities"),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses",
    "nav_msgs/MapMetaData": ("builtin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\nuint32 height\n"
                             "geometry_msgs/Pose origin"),
    "nav_msgs/OccupancyGrid": "std_msgs/Header header\nnav_msgs/MapMetaData info\nint8[] data",
    "visualization_msgs/UVCoordinate": "float32 u\nfloat32 v",
    "visualization_msgs/MeshFile": "string filename\nuint8[] data",
    "visualization_msgs/Marker": (
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\n"
        "int32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\n"
        "int32 TRIANGLE_LIST=11\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n"
        "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\n"
        "geometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\n"
        "geometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\n"
        "sensor_msgs/CompressedImage texture\nvisualization_msgs/UVCoordinate[] uv_coordinates\nstring text\n"
        "string mesh_resource\nvisualization_msgs/MeshFile mesh_file\nbool mesh_use_embedded_materials"),
    "visualization_msgs/MarkerArray": "visualization_msgs/Marker[] markers",
    "ackermann_msgs/AckermannDrive": ("float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n"
                                      "float32 acceleration\nfloat32 jerk"),
    "ackermann_msgs/AckermannDriveStamped": "std_msgs/Header header\nackermann_msgs/AckermannDrive drive",
    "diagnostic_msgs/KeyValue": "string key\nstring value",
    "diagnostic_msgs/DiagnosticStatus": ("byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\n"
                                         "string message\nstring hardware_id\ndiagnostic_msgs/KeyValue[] values"),
    "diagnostic_msgs/DiagnosticArray": "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status",
    # One critic's cost in one cycle (Nav2's critics: cost_weight * term ** cost_power).
    "cfu_msgs/CriticCost": ("string name\n"
                            "float64 chosen  # its cost of the executed plan's rollout\n"
                            "float64 batch_mean  # its mean over the refinement's last batch (NaN: no refinement)"),
    "cfu_msgs/CriticCosts": "std_msgs/Header header\ncfu_msgs/CriticCost[] critics",
    # One control cycle's figures (onboard.core's cycle record).
    "cfu_msgs/CycleStats": (
        "std_msgs/Header header\n"
        "string kind  # cycle: a cycle that planned or braked; held: a tick while a plan was computing\n"
        "bool planned  # a plan was made this cycle\n"
        "uint32 budget  # samples K of the plan (0: no plan)\n"
        "float64 compute_ms  # the plan's compute, begin to finish, as the overload policy saw it (NaN: no plan)\n"
        "float64 plan_ms  # the planner's own time within it (NaN: no plan)\n"
        "float64 speed_mps  # the measured speed the plan started from (NaN: no plan)\n"
        "float64 remaining_m  # distance left to the goal along the route (NaN: no plan)\n"
        "float32 steering_angle  # the command sent [rad], CCW positive\n"
        "float32 speed  # the command sent [m/s] (0: a brake)\n"
        "bool brake\n"
        "bool armed\n"
        "string reason  # why the command is a brake, or the navigator's mode\n"
        "string nav  # the navigator's mode (drive, backup, ...; empty: none)"),
}


def _definition(name: str) -> str:
    """The concatenated ros2msg text of ``name`` ("pkg/Type") and what it uses, dependencies once each."""
    order: list[str] = []

    def visit(n: str) -> None:
        for line in _DEFS[n].splitlines():
            t = line.split("#", 1)[0].split()
            if not t or "=" in line.split("#", 1)[0]:
                continue
            typ = t[0].split("[", 1)[0]
            if "/" in typ and typ not in order:
                order.append(typ)
                visit(typ)

    visit(name)
    sep = "=" * 80
    return "\n".join([_DEFS[name]] + [f"{sep}\nMSG: {dep}\n{_DEFS[dep]}" for dep in order]) + "\n"


def _channel(topic: str, ros_type: str) -> Channel:
    pkg, typ = ros_type.split("/")
    return Channel(topic, f"{pkg}/msg/{typ}", _definition(ros_type))


#: The ROS 2 channels (CDR encoding). The exact records are :data:`RECORD_CHANNEL`'s.
CHANNELS: tuple[Channel, ...] = (
    _channel("/scan", "sensor_msgs/LaserScan"),  # laser
    _channel("/pose", "geometry_msgs/PoseStamped"),  # map: the pose source's robot pose
    _channel("/tf", "tf2_msgs/TFMessage"),  # map -> base_link at each pose
    _channel("/tf_static", "tf2_msgs/TFMessage"),  # base_link -> laser (lidar.mount)
    _channel("/goal_pose", "geometry_msgs/PoseStamped"),  # map: the mission's goal
    _channel("/plan", "nav_msgs/Path"),  # map: the route (the global plan)
    _channel("/local_plan", "nav_msgs/Path"),  # base_link: the executed (optimal) plan's states
    _channel("/cfu/local_map", "nav_msgs/OccupancyGrid"),  # base_link: the local costmap (occupied 100)
    _channel("/cfu/rollouts", "visualization_msgs/MarkerArray"),  # base_link: sampled rollouts (a LINE_LIST), green (cheap) to red
    _channel("/ackermann_cmd", "ackermann_msgs/AckermannDriveStamped"),  # base_link: the command sent
    _channel("/cfu/critics", "cfu_msgs/CriticCosts"),  # each critic's cost of the executed plan
    _channel("/cfu/cycle", "cfu_msgs/CycleStats"),  # budget K, compute and plan times, the command
    _channel("/diagnostics", "diagnostic_msgs/DiagnosticArray"),  # brakes, latched faults, the run's outcome
)
#: The exact run-log records (JSON, schemaless: MCAP's ``json`` message encoding needs no schema).
RECORD_CHANNEL = Channel("/cfu/record", "", "")

_BY_TOPIC = {c.topic: c for c in CHANNELS}


def by_topic(topic: str) -> Channel:
    """The channel of ``topic``; KeyError naming the topics there are."""
    try:
        return _BY_TOPIC[topic]
    except KeyError:
        raise KeyError(f"no channel {topic!r}; the channels are {', '.join(_BY_TOPIC)}") from None


# -- encoding -------------------------------------------------------------------------------------

#: Trailing primitive arrays written as bytes (field, little-endian dtype), in field order.
_TAIL_ARRAYS = {
    "sensor_msgs/msg/LaserScan": (("ranges", "<f4"), ("intensities", "<f4")),
    "nav_msgs/msg/OccupancyGrid": (("data", "<i1"),),
}


class _Cdr:
    """Little-endian CDR as mcap-ros2-support's ``CdrWriter`` writes it (the 4-byte encapsulation
    header, each primitive aligned to its size from the body's start), for a message laid out here."""

    def __init__(self) -> None:
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def align(self, n: int) -> None:
        self.buf += b"\0" * (-(len(self.buf) - 4) % n)

    def pack(self, fmt: str, size: int, *values) -> None:
        self.align(size)
        self.buf += struct.pack("<" + fmt, *values)

    def string(self, s: str) -> None:
        data = s.encode()
        self.pack("I", 4, len(data) + 1)
        self.buf += data + b"\0"

    def array(self, values: np.ndarray, size: int) -> None:
        self.pack("I", 4, len(values))
        if len(values):
            self.align(size)
            self.buf += values.tobytes()


def _xyz(d: dict | None) -> tuple[float, float, float]:
    d = d or {}
    return float(d.get("x") or 0.0), float(d.get("y") or 0.0), float(d.get("z") or 0.0)


def _rows(values, keys: str) -> np.ndarray:
    """Points or colours (a list of dicts, or an array ``(N, len(keys))``) as float rows."""
    if isinstance(values, np.ndarray):
        return values.reshape(-1, len(keys))
    return np.array([[float(v.get(k) or 0.0) for k in keys] for v in values or ()]).reshape(-1, len(keys))


def _marker_array(msg: dict) -> bytes | None:
    """``visualization_msgs/MarkerArray`` in CDR without a Python call per point (a cycle's 64
    rollouts through the dynamic serializer cost milliseconds); None for a marker this does not lay
    out (textures, UV coordinates, meshes with data: the dynamic serializer takes those)."""
    out = _Cdr()
    markers = msg.get("markers") or []
    out.pack("I", 4, len(markers))
    for m in markers:
        if m.get("uv_coordinates") or (m.get("texture") or {}).get("data") or (m.get("mesh_file") or {}).get("data"):
            return None
        _header_cdr(out, m.get("header"))
        out.string(str(m.get("ns") or ""))
        out.pack("iii", 4, int(m.get("id") or 0), int(m.get("type") or 0), int(m.get("action") or 0))
        _pose_cdr(out, m.get("pose"))
        out.pack("3d", 8, *_xyz(m.get("scale")))
        c = m.get("color") or {}
        out.pack("4f", 4, *(float(c.get(k) or 0.0) for k in "rgba"))
        life = m.get("lifetime") or {}
        out.pack("iI", 4, int(life.get("sec") or 0), int(life.get("nanosec") or 0))
        out.pack("?", 1, bool(m.get("frame_locked")))
        out.array(np.ascontiguousarray(_rows(m.get("points"), "xyz"), "<f8"), 8)
        out.array(np.ascontiguousarray(_rows(m.get("colors"), "rgba"), "<f4"), 4)
        out.string(str(m.get("texture_resource") or ""))
        tex = m.get("texture") or {}
        _header_cdr(out, tex.get("header"))
        out.string(str(tex.get("format") or ""))
        out.pack("I", 4, 0)  # texture data
        out.pack("I", 4, 0)  # uv_coordinates
        out.string(str(m.get("text") or ""))
        out.string(str(m.get("mesh_resource") or ""))
        out.string(str((m.get("mesh_file") or {}).get("filename") or ""))
        out.pack("I", 4, 0)  # mesh data
        out.pack("?", 1, bool(m.get("mesh_use_embedded_materials")))
    return bytes(out.buf)


def _header_cdr(out: _Cdr, head: dict | None) -> None:
    head = head or {}
    stamp = head.get("stamp") or {}
    out.pack("iI", 4, int(stamp.get("sec") or 0), int(stamp.get("nanosec") or 0))
    out.string(str(head.get("frame_id") or ""))


def _pose_cdr(out: _Cdr, pose: dict | None) -> None:
    pose = pose or {}
    q = pose.get("orientation") or {}
    out.pack("7d", 8, *_xyz(pose.get("position")), *_xyz(q), float(q.get("w", 1.0)))


def _path_cdr(msg: dict) -> bytes:
    """``nav_msgs/Path`` in CDR (a 21-state plan through the dynamic serializer cost ~2 ms)."""
    out = _Cdr()
    _header_cdr(out, msg.get("header"))
    poses = msg.get("poses") or []
    out.pack("I", 4, len(poses))
    for p in poses:
        _header_cdr(out, p.get("header"))
        _pose_cdr(out, p.get("pose"))
    return bytes(out.buf)


def _pose_stamped_cdr(msg: dict) -> bytes:
    """``geometry_msgs/PoseStamped`` in CDR (one per pose: 100-200 Hz)."""
    out = _Cdr()
    _header_cdr(out, msg.get("header"))
    _pose_cdr(out, msg.get("pose"))
    return bytes(out.buf)


def _tf_cdr(msg: dict) -> bytes:
    """``tf2_msgs/TFMessage`` in CDR (one per pose)."""
    out = _Cdr()
    transforms = msg.get("transforms") or []
    out.pack("I", 4, len(transforms))
    for t in transforms:
        _header_cdr(out, t.get("header"))
        out.string(str(t.get("child_frame_id") or ""))
        tr = t.get("transform") or {}
        q = tr.get("rotation") or {}
        out.pack("7d", 8, *_xyz(tr.get("translation")), *_xyz(q), float(q.get("w", 1.0)))
    return bytes(out.buf)


#: The types written without the dynamic serializer (each checked against it by tests/test_channels.py).
_LAID_OUT = {"nav_msgs/msg/Path": _path_cdr, "geometry_msgs/msg/PoseStamped": _pose_stamped_cdr, "tf2_msgs/msg/TFMessage": _tf_cdr}


@cache
def _encoder(topic: str):
    from mcap_ros2._dynamic import serialize_dynamic

    ch = by_topic(topic)
    return serialize_dynamic(ch.schema_name, ch.schema_text)[ch.schema_name]


def encode(topic: str, message: dict) -> bytes:
    """CDR bytes (little-endian) of ``message`` (a dict, as :func:`messages` makes) on ``topic``.

    The trailing arrays of :data:`_TAIL_ARRAYS` may be numpy arrays (or lists): they are appended
    as bytes after the serializer has written the rest with them empty."""
    schema = by_topic(topic).schema_name
    laid_out = _LAID_OUT.get(schema)
    if laid_out is not None:
        return laid_out(message)
    if schema == "visualization_msgs/msg/MarkerArray":
        fast = _marker_array(message)
        if fast is not None:
            return fast
        message = {"markers": [{**m, "points": [dict(zip("xyz", p)) for p in _rows(m.get("points"), "xyz").tolist()],
                                "colors": [dict(zip("rgba", c)) for c in _rows(m.get("colors"), "rgba").tolist()]}
                               for m in message.get("markers") or []]}
    enc = _encoder(topic)
    tail = _TAIL_ARRAYS.get(schema)
    if not tail:
        return bytes(enc(message))
    head = dict(message)
    arrays = [np.ascontiguousarray(head.pop(name, ()), dtype=dtype) for name, dtype in tail]
    for name, _ in tail:
        head[name] = []
    buf = bytearray(enc(head))
    del buf[len(buf) - 4 * len(tail):]  # the empty arrays' lengths (each a 4-aligned uint32 0)
    for arr in arrays:
        buf += b"\0" * (-(len(buf) - 4) % 4)  # CDR aligns the length to 4 from the body's start (after the 4-byte header)
        buf += struct.pack("<I", arr.size)
        buf += arr.tobytes()
    return bytes(buf)


# -- records -> messages ----------------------------------------------------------------------------

def _ns(t_s: float) -> int:
    return max(0, int(round(float(t_s) * 1e9)))


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _header(ns: int, frame: str) -> dict[str, Any]:
    return {"stamp": _stamp(ns), "frame_id": frame}


def _quat(yaw_rad: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * yaw_rad), "w": math.cos(0.5 * yaw_rad)}


def _pose(x: float, y: float, yaw: float) -> dict[str, Any]:
    return {"position": {"x": float(x), "y": float(y), "z": 0.0}, "orientation": _quat(float(yaw))}


def _path(ns: int, frame: str, xy_yaw) -> dict:
    head = _header(ns, frame)
    return {"header": head, "poses": [{"header": head, "pose": _pose(x, y, yaw)} for x, y, yaw in xy_yaw]}


def _headings(xy: np.ndarray) -> np.ndarray:
    """Each point's heading along a polyline ``(N, 2)`` (the last repeats the one before)."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.diff(xy, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.append(yaw, yaw[-1])


def _transform(ns: int, parent: str, child: str, x: float, y: float, yaw: float) -> dict:
    return {"header": _header(ns, parent), "child_frame_id": child,
            "transform": {"translation": {"x": float(x), "y": float(y), "z": 0.0}, "rotation": _quat(float(yaw))}}


def _kv(values: dict) -> list[dict]:
    return [{"key": str(k), "value": str(v)} for k, v in values.items()]


def _num(v) -> float:
    return math.nan if v is None else float(v)


def messages(kind: str, record: dict, default_stamp_ns: int = 0) -> list[tuple[str, int, dict]]:
    """The ROS 2 messages of one run-log record: ``(topic, log time [ns], message dict)``.

    ``kind``: the record's type ("scan", "pose", "cycle", "held", "config", "summary", ...; kinds
    without a channel give none). ``default_stamp_ns``: the log time of a record that has no time
    of its own (config, summary: the run log passes the latest time it wrote)."""
    fn = _BY_KIND.get(kind)
    return [] if fn is None else fn(record, default_stamp_ns)


def b64_f32(values) -> str:
    """A scan record's array: base64 of little-endian float32 (exact, and cheap to write)."""
    return base64.b64encode(np.ascontiguousarray(values, dtype="<f4").tobytes()).decode("ascii")


def scan_arrays(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(ranges_m, angles_rad)`` (float32) of a run log's scan record (base64 float32, or the
    JSON lists of older logs, ``None`` for no return)."""
    if "ranges_f32le" in record:
        return (np.frombuffer(base64.b64decode(record["ranges_f32le"]), "<f4").astype(np.float32),
                np.frombuffer(base64.b64decode(record["angles_f32le"]), "<f4").astype(np.float32))
    ranges = np.array([np.inf if v is None else v for v in record["ranges_m"]], np.float32)
    return ranges, np.array(record["angles_rad"], np.float32)


def _scan(r: dict, _default: int) -> list:
    ranges, angles = scan_arrays(r)
    end_ns = _ns(r["stamp_s"])
    n = len(ranges)
    duration = float(r.get("duration_s") or 0.0)
    lo = float(angles[0]) if n else 0.0
    hi = float(angles[-1]) if n else 0.0
    msg = {"header": _header(max(0, end_ns - _ns(duration)), LASER_FRAME),  # the first beam's time
           "angle_min": lo, "angle_max": hi, "angle_increment": (hi - lo) / (n - 1) if n > 1 else 0.0,
           "time_increment": duration / n if n else 0.0, "scan_time": duration, "range_min": 0.0, "range_max": math.inf,
           "ranges": ranges, "intensities": np.zeros(0, np.float32)}
    return [("/scan", end_ns, msg)]


def _pose_record(r: dict, _default: int) -> list:
    ns = _ns(r["stamp_s"])
    x, y, yaw = r["x_m"], r["y_m"], r["yaw_rad"]
    return [("/pose", ns, {"header": _header(ns, MAP_FRAME), "pose": _pose(x, y, yaw)}),
            ("/tf", ns, {"transforms": [_transform(ns, MAP_FRAME, BASE_FRAME, x, y, yaw)]})]


def _config(r: dict, default: int) -> list:
    ns = default
    out: list[tuple[str, int, dict[str, Any]]] = []
    mount = ((r.get("config") or {}).get("lidar") or {}).get("mount") or {}
    out.append(("/tf_static", ns, {"transforms": [_transform(ns, BASE_FRAME, LASER_FRAME, mount.get("x_m", 0.0), mount.get("y_m", 0.0),
                                                              mount.get("yaw_rad", 0.0))]}))
    route = r.get("route_xy_m")
    if route:
        xy = np.asarray(route, np.float64).reshape(-1, 2)
        out.append(("/plan", ns, _path(ns, MAP_FRAME, zip(xy[:, 0], xy[:, 1], _headings(xy)))))
    goal = r.get("goal_xy_m")
    if goal:
        yaw = float(_headings(np.asarray(route, np.float64).reshape(-1, 2))[-1]) if route and len(route) > 1 else 0.0
        out.append(("/goal_pose", ns, {"header": _header(ns, MAP_FRAME), "pose": _pose(goal[0], goal[1], yaw)}))
    return out


def _level(r: dict) -> int:
    if r.get("stale"):
        return 3  # STALE: a source's data is too old
    if not r.get("armed", True):
        return 2  # ERROR: not armed (a latched fault, or waiting for a person)
    return 1 if r.get("brake") else 0  # WARN: a brake for a reason that clears by itself; OK


def _cycle(r: dict, _default: int, kind: str = "cycle") -> list:
    ns = _ns(r["t"])
    cmd = r.get("cmd") or [0.0, 0.0]
    brake = bool(r.get("brake"))
    steer, speed = float(cmd[0]), 0.0 if brake else float(cmd[1])
    out: list = [("/ackermann_cmd", ns, {"header": _header(ns, BASE_FRAME),
                                         "drive": {"steering_angle": steer, "speed": speed}})]
    planned = "planned" in r
    out.append(("/cfu/cycle", ns, {
        "header": _header(ns, BASE_FRAME), "kind": kind, "planned": planned, "budget": int(r.get("budget") or 0) if planned else 0,
        "compute_ms": _num(r.get("compute_ms")) if planned else math.nan, "plan_ms": _num(r.get("plan_ms")) if planned else math.nan,
        "speed_mps": _num(r.get("speed")) if planned else math.nan, "remaining_m": _num(r.get("remaining_m")) if planned else math.nan,
        "steering_angle": steer, "speed": speed, "brake": brake, "armed": bool(r.get("armed", True)),
        "reason": str(r.get("reason") or ""), "nav": str(r.get("nav") or "")}))
    reason = str(r.get("reason") or "")
    faults = reason[len("not armed: "):].split(", ") if reason.startswith("not armed: ") else []
    values: dict[str, object] = {"armed": bool(r.get("armed", True)), "brake": brake}
    if r.get("stale"):
        values["stale"] = ", ".join(r["stale"])
    values.update({f"fault {i}": f for i, f in enumerate(faults)})
    out.append(("/diagnostics", ns, {"header": _header(ns, ""), "status": [
        {"level": _level(r), "name": "cfu/safety", "message": reason or ("armed" if values["armed"] else "not armed"),
         "hardware_id": "cfu-onboard", "values": _kv(values)}]}))
    critics = (r.get("critics") or {}).get("chosen")
    if critics:
        batch = (r.get("critics") or {}).get("batch_mean") or {}
        out.append(("/cfu/critics", ns, {"header": _header(ns, BASE_FRAME), "critics": [
            {"name": k, "chosen": float(v), "batch_mean": _num(batch.get(k))} for k, v in critics.items()]}))
    view = r.get(VIEW_KEY)
    if view:
        local_ns = _ns(r["pose_stamp_s"]) if "pose_stamp_s" in r else ns  # the pose the plan was made at: its /tf sample
        out.extend(_view_messages(view, ns, local_ns))
    return out


def _held(r: dict, default: int) -> list:
    return _cycle(r, default, "held")


def _view_messages(view: dict, ns: int, local_ns: int) -> list:
    out = []
    head = _header(local_ns, BASE_FRAME)
    states = view.get("plan_states")
    if states is not None:
        s = np.asarray(states, np.float64)
        out.append(("/local_plan", ns, _path(local_ns, BASE_FRAME, zip(s[:, 0], s[:, 1], s[:, 2]))))
    grid = view.get("local_map")
    if grid is not None:
        cells = np.asarray(grid["cells"], np.int8)
        h, w = cells.shape
        ox, oy = grid["origin_xy_m"]
        out.append(("/cfu/local_map", ns, {"header": head, "info": {
            "map_load_time": _stamp(local_ns), "resolution": float(grid["resolution_m"]), "width": w, "height": h,
            "origin": _pose(ox, oy, 0.0)}, "data": cells.reshape(-1)}))
    xy = view.get("rollouts_xy")
    if xy is not None:
        # To 1/1024 m (~1 mm, more than a viewer shows): a binary fraction leaves most of each
        # float64's mantissa zero, which halves the rollouts' share of the log after zstd.
        xy = np.round(np.asarray(xy, np.float64) * 1024.0) / 1024.0
        n, t = xy.shape[:2]
        # One LINE_LIST of every rollout's segments, each vertex coloured by its rollout's cost rank:
        # green the cheapest .. red the dearest (one marker: a per-rollout marker cost ~50 struct
        # calls each on the control thread). A DELETEALL first: a cycle without a plan shows none.
        seg = np.stack([xy[:, :-1], xy[:, 1:]], axis=2).reshape(-1, 2)  # (n * (t - 1) * 2, 2)
        q = np.repeat(np.arange(n) / max(n - 1, 1), 2 * (t - 1))
        colours = np.column_stack([q, 1.0 - q, np.zeros_like(q), np.full_like(q, 0.6)])
        markers: list[dict[str, Any]] = [
            {"header": head, "ns": "rollouts", "id": 0, "action": 3},
            {"header": head, "ns": "rollouts", "id": 0, "type": 5, "action": 0, "pose": _pose(0.0, 0.0, 0.0), "scale": {"x": 0.01},
             "color": {"r": 0.0, "g": 1.0, "b": 0.0, "a": 0.6}, "points": np.column_stack([seg, np.zeros(len(seg))]), "colors": colours}]
        out.append(("/cfu/rollouts", ns, {"markers": markers}))
    return out


def _summary(r: dict, default: int) -> list:
    outcome = str(r.get("outcome") or "")
    values = {"outcome": outcome, **{f"count {k}": v for k, v in (r.get("faults") or {}).items()}}
    if r.get("error"):
        values["error"] = r["error"]
    return [("/diagnostics", default, {"header": _header(default, ""), "status": [
        {"level": 2 if outcome == "error" else 0, "name": "cfu/run", "message": f"run ended: {outcome}", "hardware_id": "cfu-onboard",
         "values": _kv(values)}]})]


_BY_KIND = {"scan": _scan, "pose": _pose_record, "config": _config, "cycle": _cycle, "held": _held, "summary": _summary}


# -- what a cycle's plan adds for the view -------------------------------------------------------------

def cycle_view(result) -> dict | None:
    """The arrays a cycle's channels draw from its :class:`onboard.planner.PlanResult` (None
    without a plan): the thinned rollouts ``rollouts_xy (n, T + 1, 2)`` [m] with their costs
    ``(n,)``, cheapest first; the executed plan's states ``plan_states (T + 1, 4)`` (x, y, yaw, v);
    the local map as OccupancyGrid cells (``cells (H, W)`` int8 0..100, row 0 at the lowest y,
    ``origin_xy_m``, ``resolution_m``). All robot frame (``base_link``) at the plan's pose."""
    if result is None:
        return None
    view: dict[str, Any] = {}
    if getattr(result, "rollouts_xy", None) is not None:
        view["rollouts_xy"] = result.rollouts_xy
        view["rollout_costs"] = result.rollout_costs
    if getattr(result, "plan_states", None) is not None:
        view["plan_states"] = result.plan_states
    lm = result.local_map
    if lm is not None:
        cells = np.rint(np.clip(lm.costmap, 0.0, 1.0) * 99.0).astype(np.int8)
        cells[lm.occupancy] = 100
        g = lm.geometry
        view["local_map"] = {"cells": np.flipud(cells), "origin_xy_m": tuple(map(float, g.origin_xy_m)),
                             "resolution_m": float(g.resolution_m)}
    return view or None
