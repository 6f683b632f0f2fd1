"""The run's ROS 2 channels (onboard.channels): every record kind becomes messages that two
independent decoders read back (mcap-ros2-support's and rosbags'), with the frames of REP-103."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from cfu.configuration import to_mapping
from onboard import channels
from onboard.config import RobotConfig

_ROLLOUTS = np.random.default_rng(1).normal(size=(64, 13, 2)).astype(np.float32)


def _records():
    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.1, 12.0, 1600).astype(np.float32)
    ranges[::7] = np.inf
    angles = np.linspace(0.0, 2 * np.pi, 1600, endpoint=False, dtype=np.float32)
    lm = SimpleNamespace(costmap=rng.uniform(0, 1, (121, 121)).astype(np.float32), occupancy=np.zeros((121, 121), bool),
                         geometry=SimpleNamespace(origin_xy_m=(-3.025, -3.025), resolution_m=0.05))
    lm.occupancy[0, :] = True  # the top row (highest y)
    result = SimpleNamespace(rollouts_xy=_ROLLOUTS, rollout_costs=np.sort(rng.uniform(0, 9, 64)).astype(np.float32),
                             plan_states=rng.normal(size=(13, 4)).astype(np.float32), local_map=lm)
    cfg = to_mapping(RobotConfig())
    cfg["lidar"]["mount"] = {"x_m": 0.1, "y_m": 0.0, "yaw_rad": math.pi}
    cycle = {"t": 2.0, "stale": [], "nav": "drive", "budget": 2048, "compute_ms": 21.5, "planned": [0.1, 1.2], "speed": 1.1,
             "plan_ms": 20.0, "pose": [1.0, 2.0, 0.5], "pose_stamp_s": 1.99, "remaining_m": 4.0,
             "critics": {"chosen": {"goal": 1.5, "obstacle": 0.0}, "batch_mean": {"goal": 2.0, "obstacle": 30.0}},
             "cmd": [0.1, 1.2], "brake": False, "reason": "", "armed": True, channels.VIEW_KEY: channels.cycle_view(result)}
    return [
        ("config", {"config": cfg, "goal_xy_m": [9.0, 1.5], "route_xy_m": [[1.0, 1.0], [5.0, 1.0], [9.0, 1.5]]}),
        ("scan", {"stamp_s": 1.9, "duration_s": 0.1, "sequence": 3, "ranges_f32le": channels.b64_f32(ranges), "angles_f32le": channels.b64_f32(angles)}),
        ("pose", {"stamp_s": 1.99, "x_m": 1.0, "y_m": 2.0, "yaw_rad": 0.5, "frame": 7}),
        ("cycle", cycle),
        ("held", {"t": 2.05, "held": True, "plan_t": 2.0, "stale": [], "cmd": [0.0, 0.0], "brake": True,
                  "reason": "not armed: lidar blind, stuck", "armed": False}),
        ("summary", {"outcome": "error", "faults": {"fault:lidar blind": 1}, "error": "boom"}),
        ("warmup", {"plans": 1}),
    ]


def _all_messages():
    return [m for kind, r in _records() for m in channels.messages(kind, r, default_stamp_ns=5)]


def test_every_channel_has_messages_that_both_decoders_read_back():
    msgs = _all_messages()
    assert {t for t, _, _ in msgs} == {c.topic for c in channels.CHANNELS}
    store = get_typestore(Stores.EMPTY)
    for ch in channels.CHANNELS:
        store.register(get_types_from_msg(ch.schema_text, ch.schema_name))
    decoded = {}
    for topic, stamp, msg in msgs:
        ch = channels.by_topic(topic)
        data = channels.encode(topic, msg)
        ours = generate_dynamic(ch.schema_name, ch.schema_text)[ch.schema_name](data)
        theirs = store.deserialize_cdr(data, ch.schema_name)
        decoded.setdefault(topic, []).append((stamp, ours, theirs))
    (_, scan, scan_rb), = decoded["/scan"]
    ranges = np.asarray(scan.ranges, np.float32)
    assert len(ranges) == 1600 and np.isinf(ranges[::7]).all() and scan.header.frame_id == "laser"
    np.testing.assert_array_equal(np.asarray(scan_rb.ranges), ranges)
    assert scan.header.stamp.sec == 1 and scan.header.stamp.nanosec == 800_000_000  # the first beam: end - duration
    (_, grid, grid_rb), = decoded["/cfu/local_map"]
    cells = np.asarray(grid.data, np.int8).reshape(grid.info.height, grid.info.width)
    assert (cells[-1] == 100).all() and (cells[:-1] < 100).all()  # row 0 of the message is the lowest y
    assert grid.header.frame_id == "base_link" and grid.header.stamp.nanosec == 990_000_000  # the plan's pose
    np.testing.assert_array_equal(np.asarray(grid_rb.data, np.int8), np.asarray(grid.data, np.int8))
    (_, markers, _), = decoded["/cfu/rollouts"]
    clear, lines = markers.markers
    assert clear.action == 3 and lines.type == 5 and len(lines.points) == len(lines.colors) == 64 * 12 * 2  # 12 segments each
    assert lines.colors[0].g == 1.0 and lines.colors[-1].r == 1.0  # the cheapest green, the dearest red
    assert abs(lines.points[1].x - float(_ROLLOUTS[0, 1, 0])) <= 1 / 2048  # (to 1/1024 m)
    (_, tf_static, _), = decoded["/tf_static"]
    t = tf_static.transforms[0]
    assert (t.header.frame_id, t.child_frame_id) == ("base_link", "laser") and t.transform.rotation.z == pytest.approx(1.0)
    (_, tf, _), = decoded["/tf"]
    assert (tf.transforms[0].header.frame_id, tf.transforms[0].child_frame_id) == ("map", "base_link")
    assert tf.transforms[0].transform.rotation.z == pytest.approx(math.sin(0.25))
    (_, route, _), = decoded["/plan"]
    assert route.header.frame_id == "map" and len(route.poses) == 3
    levels = [(s.status[0].name, s.status[0].level) for _, s, _ in decoded["/diagnostics"]]
    assert levels == [("cfu/safety", 0), ("cfu/safety", 2), ("cfu/run", 2)]
    stats = [s for _, s, _ in decoded["/cfu/cycle"]]
    assert [(s.kind, s.planned, s.budget) for s in stats] == [("cycle", True, 2048), ("held", False, 0)]
    (_, critics, _), = decoded["/cfu/critics"]
    assert {c.name: c.batch_mean for c in critics.critics} == {"goal": 2.0, "obstacle": 30.0}
    (_, cmd, _), (_, braked, _) = decoded["/ackermann_cmd"]
    assert cmd.drive.speed == pytest.approx(1.2) and braked.drive.speed == 0.0
    assert [stamp for stamp, *_ in decoded["/diagnostics"]] == [2_000_000_000, 2_050_000_000, 5]  # the summary: the default stamp


def _as_lists(msg):
    """The message as the dynamic serializer takes it: arrays as lists, points and colours as dicts."""
    if isinstance(msg, dict):
        out = {k: _as_lists(v) for k, v in msg.items()}
        for key, names in (("points", "xyz"), ("colors", "rgba")):
            if isinstance(msg.get(key), np.ndarray):
                out[key] = [dict(zip(names, row)) for row in msg[key].tolist()]
        return out
    if isinstance(msg, list):
        return [_as_lists(v) for v in msg]
    return msg.tolist() if isinstance(msg, np.ndarray) else msg


def test_the_fast_paths_write_the_serializers_own_bytes():
    extra = {"markers": [  # what the rollouts do not use: colours per point, text, an orientation, a lifetime
        {"header": {"stamp": {"sec": 3, "nanosec": 7}, "frame_id": "map"}, "ns": "x", "id": 5, "type": 8, "action": 0,
         "pose": {"position": {"x": 1.0}, "orientation": {"z": 0.5, "w": 0.8}}, "scale": {"x": 0.1, "y": 0.2, "z": 0.3},
         "color": {"r": 1.0, "a": 1.0}, "lifetime": {"sec": 1}, "frame_locked": True,
         "points": np.arange(9, dtype=float).reshape(3, 3), "colors": np.full((3, 4), 0.5), "text": "hello",
         "texture_resource": "t", "mesh_resource": "m", "mesh_file": {"filename": "f"}, "mesh_use_embedded_materials": True},
        {"ns": "empty"}]}
    checked = set()
    for topic, _, msg in _all_messages() + [("/cfu/rollouts", 0, extra)]:
        ch = channels.by_topic(topic)
        full = serialize_dynamic(ch.schema_name, ch.schema_text)[ch.schema_name](_as_lists(msg))
        assert channels.encode(topic, msg) == bytes(full), topic
        checked.add(topic)
    assert checked == {c.topic for c in channels.CHANNELS}  # every channel: the fast paths and the serializer alike


def test_an_unknown_topic_names_the_channels():
    with pytest.raises(KeyError, match="/scan"):
        channels.by_topic("/nope")
