"""``cfu-onboard replay BAG`` (onboard/bags.py): a user's recording in, what CFU-MPPI would have
commanded out. The recordings are made here with rosbags' own writers (rosbag2 with sqlite3 and
MCAP storage, ROS 1), from a car driving at a wall in a corridor: LaserScans ray-cast from the
car's pose, PoseStamped at 100 Hz. The output is the project's run log, read back by the run log
replay, which must give the same commands."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags.highlevel")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from onboard import bags  # noqa: E402
from onboard.cli import main  # noqa: E402
from onboard.config import load_config  # noqa: E402
from onboard.replay import read_log, replay, replay_ok  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ROBOT = load_config(ROOT / "config" / "robot.yaml")
EPOCH_S = 1_766_000_000  # the recording's clock: ROS time since 1970, as a real bag's
MOUNT_X_M = ROBOT.lidar.mount.x_m
#: The corridor: a wall across the way at x = 4.5 m, side walls at y = +-1.5 m (segments x0 y0 x1 y1).
WALL_AHEAD_X_M = 4.5
WALLS = np.array([[WALL_AHEAD_X_M, -1.5, WALL_AHEAD_X_M, 1.5], [-3.0, 1.5, 9.0, 1.5], [-3.0, -1.5, 9.0, -1.5]])
SPEED_MPS = 1.0
DRIVE_S = 3.9  # the car ends 0.6 m before the wall (the scanner 0.4 m)
NEAR_M = 0.55  # the scanner this near the wall: too near to turn away at the recorded speed (at 0.6 m a full-lock turn can still be free)


def _ray_cast(origin, angles, walls, max_m=30.0):
    """Ranges (N,) from ``origin`` (x, y) along world ``angles`` (N,) to the nearest segment (inf: none)."""
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)[:, None, :]  # (N, 1, 2)
    a, b = walls[None, :, :2], walls[None, :, 2:]
    e = b - a
    w = a - np.asarray(origin)[None, None, :]
    den = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / den
        u = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1) & (t <= max_m)
    return np.where(hit, t, np.inf).min(axis=1)


def _pose_at(t_s):
    return (SPEED_MPS * t_s, 0.0, 0.0)


def _stamp(ts, t_s):
    ns = int(round((EPOCH_S + t_s) * 1e9))
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(ts, t_s, frame, ros1=False):
    Header = ts.types["std_msgs/msg/Header"]
    stamp = _stamp(ts, t_s) if t_s is not None else ts.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0)
    return Header(seq=0, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)


def _scan_msg(ts, t_s, fov_deg=360.0, beams=360, range_max=8.0, walls=WALLS, ros1=False, header_t_s=...):
    """A LaserScan from the car's pose at ``t_s``: CCW beams over ``fov_deg`` centred ahead, 5 mm of
    noise (a perfect corridor reads the same ranges at every step: a frozen LiDAR), and REP-117's
    special values sprinkled in (NaN, -inf) beside the +inf of the open rear."""
    x, y, yaw = _pose_at(t_s)
    fov = math.radians(fov_deg)
    inc = fov / beams if fov_deg >= 360.0 else fov / (beams - 1)
    a0 = -math.pi if fov_deg >= 360.0 else -0.5 * fov
    local = a0 + inc * np.arange(beams)
    r = _ray_cast((x + MOUNT_X_M, y), yaw + local, walls)
    r = (r + np.random.default_rng(int(round(1000 * t_s))).normal(0.0, 0.005, r.shape)).astype(np.float32)  # a real scanner's noise
    r[r > range_max] = np.inf  # nothing within range_max: +inf (REP-117)
    r[7::29] = np.nan  # no valid measurement
    r[11::53] = -np.inf  # too close to measure
    r[13::61] = 0.01  # below range_min: dropped
    r[17::67] = range_max + 1.0  # above range_max: dropped
    return ts.types["sensor_msgs/msg/LaserScan"](
        header=_header(ts, t_s if header_t_s is ... else header_t_s, "laser", ros1), angle_min=a0, angle_max=a0 + inc * (beams - 1),
        angle_increment=inc, time_increment=0.0, scan_time=0.1, range_min=0.05, range_max=range_max, ranges=r,
        intensities=np.zeros(0, np.float32))


def _pose_msg(ts, t_s, ros1=False, header_t_s=..., offset=(0.0, 0.0)):
    x, y, yaw = _pose_at(t_s)
    T = ts.types
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x + offset[0], y=y + offset[1], z=0.0),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
    return T["geometry_msgs/msg/PoseStamped"](header=_header(ts, t_s if header_t_s is ... else header_t_s, "map", ros1), pose=pose)


def _messages(ts, drive_s=DRIVE_S, ros1=False, scan_kw=None, scan_t=None, pose_t=None, scan_stamp=None, pose_stamp=None):
    """(topic, receive time s, message) of a drive: scans at 10 Hz, poses at 100 Hz, by receive time."""
    scan_t = np.arange(0.0, drive_s + 1e-9, 0.1) if scan_t is None else scan_t
    pose_t = np.arange(0.0, drive_s + 1e-9, 0.01) if pose_t is None else pose_t
    out = [("/scan", t + 0.003, _scan_msg(ts, t, ros1=ros1, header_t_s=(scan_stamp or (lambda s: s))(t), **(scan_kw or {})))
           for t in scan_t]
    out += [("/pose", t + 0.001, _pose_msg(ts, t, ros1=ros1, header_t_s=(pose_stamp or (lambda s: s))(t))) for t in pose_t]
    return sorted(out, key=lambda m: m[1])


def write_bag2(path, messages, storage="sqlite3", types=None):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    types = types or {"/scan": "sensor_msgs/msg/LaserScan", "/pose": "geometry_msgs/msg/PoseStamped"}
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {topic: w.add_connection(topic, msgtype, typestore=ts) for topic, msgtype in types.items()}
        for topic, t_s, msg in messages:
            w.write(conns[topic], int(round((EPOCH_S + t_s) * 1e9)), ts.serialize_cdr(msg, msg.__msgtype__))
    return path


def _records(summary, kind="cycle"):
    """The records of ``kind`` in a replay's run log."""
    return [r for r in read_log(summary["out"]) if r["type"] == kind]


def _cycles(summary):
    """The planned cycles of a replay's run log."""
    return [r for r in _records(summary) if "pose" in r]


def _replay(capsys, bag, out, *extra):
    rc = main(["replay", str(bag), "--scan-topic", "/scan", "--pose-topic", "/pose", "--out", str(out), *extra])
    captured = capsys.readouterr()
    return rc, (json.loads(captured.out) if rc == 0 else None), captured.err


@pytest.fixture(scope="module")
def ts2():
    return get_typestore(Stores.ROS2_HUMBLE)


# -- the REP-117 beams and the LiDAR model ------------------------------------------------------


def test_a_laserscan_becomes_the_drivers_scan_with_rep117_no_returns(ts2):
    msg = _scan_msg(ts2, 1.5, fov_deg=180.0, beams=181, range_max=3.0)
    msg.time_increment = 1e-4
    counts = bags.ScanBeams()
    scan = bags.laserscan_to_scan(msg, 2.0, 5, counts)
    r = np.asarray(msg.ranges)
    assert counts.nan == np.isnan(r).sum() > 0 and counts.neg_inf == np.isneginf(r).sum() > 0 and counts.pos_inf == np.isposinf(r).sum() > 0
    assert counts.out_of_range == ((r == np.float32(0.01)) | (r == np.float32(4.0))).sum() >= 4
    # every special value and every range outside [range_min, range_max] is "no return" (inf), the rest is kept
    valid = np.isfinite(r) & (r >= 0.05) & (r <= 3.0)
    assert np.isinf(scan.ranges_m).sum() == (~valid).sum() and not np.isnan(scan.ranges_m).any()
    assert np.allclose(np.sort(scan.ranges_m[np.isfinite(scan.ranges_m)]), np.sort(r[valid]))
    # CCW angles in [0, 2 pi), ascending; the front half only (no beam behind)
    a = scan.angles_rad
    assert np.all(np.diff(a) > 0) and a.min() >= 0 and a.max() < 2 * np.pi
    behind = np.abs((a + np.pi) % (2 * np.pi) - np.pi) > np.pi / 2 + 1e-5
    assert not behind.any() and scan.ranges_m.dtype == np.float32
    # stamped at the last ray: the header is the first ray's time
    assert scan.stamp_s == pytest.approx(2.0 + 1e-4 * 180) and scan.duration_s == pytest.approx(0.018) and scan.sequence == 5
    # the beam straight ahead sees the wall at 4.5 m from the scanner at x = 1.7 m
    ahead = int(np.argmin(np.abs((a + np.pi) % (2 * np.pi) - np.pi)))
    assert scan.ranges_m[ahead] == pytest.approx(WALL_AHEAD_X_M - 1.5 - MOUNT_X_M, abs=0.03)  # (5 mm noise)


def test_a_clockwise_scanner_gives_the_same_scan(ts2):
    """A scanner mounted upside down reports its beams clockwise (a negative angle_increment): the
    same directions, the same scan."""
    ccw = _scan_msg(ts2, 1.0)
    cw = _scan_msg(ts2, 1.0)
    cw.ranges = ccw.ranges[::-1].copy()
    cw.angle_min, cw.angle_increment = ccw.angle_max, -ccw.angle_increment
    a, b = bags.laserscan_to_scan(ccw, 0.0, 0), bags.laserscan_to_scan(cw, 0.0, 0)
    assert np.allclose(a.angles_rad, b.angles_rad, atol=1e-5) and np.array_equal(a.ranges_m, b.ranges_m)


# -- recordings that replay -----------------------------------------------------------------------


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_rosbag2_drive_at_a_wall_replays_into_sane_commands_that_the_run_log_replay_repeats(tmp_path, capsys, ts2, storage):
    bag = write_bag2(tmp_path / "drive", _messages(ts2), storage)
    rc, s, err = _replay(capsys, bag, tmp_path / "out", "--goal", "8.0", "0.0")
    assert rc == 0, err
    assert s["scans"] == 40 and s["poses"] == 391 and s["time_base"] == "header" and s["frames"] == {"scan": "laser", "pose": "map"}
    assert s["lidar"]["fov_deg"] == pytest.approx(360.0) and s["beams"]["nan_no_measurement"] > 0
    assert s["cycles"] == 40 and s["cycles_planned"] == 40 and s["commands"] >= 30 and s["notes"] == []
    assert s["rates_hz"]["scan"] == pytest.approx(10.0, rel=1e-3) and s["rates_hz"]["pose"] == pytest.approx(100.0, rel=1e-3)
    assert not any(k.startswith(("fault:lidar", "fault:pose")) for k in s["faults"]), s["faults"]
    assert any("wheels" in c for c in s["checks_off"]) and s["scan_motion_check"]["compared"] >= 35
    lim = ROBOT.control.mpc.vehicle.max_steer_rad
    cycles = _cycles(s)
    for r in cycles:
        assert abs(r["cmd"][0]) <= lim + 1e-6 and 0.0 <= r["cmd"][1] <= ROBOT.control.mpc.vehicle.max_speed_mps + 1e-6
    # Within NEAR_M of the wall, at the recorded 1 m/s, every command brakes: the best plan collides.
    near = [r for r in cycles if WALL_AHEAD_X_M - (r["pose"][0] + MOUNT_X_M) <= NEAR_M + 1e-6]
    assert len(near) >= 3
    assert all(r["brake"] and r["reason"].startswith("collision ahead") for r in near), [r["reason"] for r in near]
    # The run log replays (`cfu-onboard replay` sends it to the run log replay): the same commands from the logged inputs.
    assert main(["replay", s["out"]]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["cycles_compared"] == s["cycles_planned"] and replay_ok(report) and report["agreement"] == 1.0
    assert replay(s["out"])["max_abs_diff"] <= 1e-6  # the record rounds the planned command to 6 decimals


def test_the_output_opens_in_rosbags_with_the_runs_channels(tmp_path, capsys, ts2):
    """What the replay writes is a run log like a robot's: an MCAP that an independent reader opens,
    with the would-be commands on the command channel beside the scans, rollouts and local maps."""
    from rosbags.highlevel import AnyReader

    bag = write_bag2(tmp_path / "drive", _messages(ts2, drive_s=1.0))
    rc, s, err = _replay(capsys, bag, tmp_path / "out", "--goal", "8.0", "0.0")
    assert rc == 0, err
    out = Path(s["out"])
    assert out.suffix == ".mcap"
    with AnyReader([out]) as reader:
        counts = {name: info.msgcount for name, info in reader.topics.items()}
        for topic in ("/scan", "/pose", "/ackermann_cmd", "/cfu/rollouts", "/cfu/local_map", "/cfu/critics", "/cfu/cycle", "/diagnostics"):
            assert counts.get(topic, 0) > 0, (topic, counts)
        cmds = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages([c for c in reader.connections if c.topic == "/ackermann_cmd"])]
    cycles = _records(s)
    assert len(cmds) == len(cycles) == s["cycles"]
    for msg, r in zip(cmds, cycles):
        assert msg.drive.steering_angle == pytest.approx(r["cmd"][0], abs=1e-6) and msg.drive.speed == pytest.approx(r["cmd"][1], abs=1e-6)


def test_a_run_log_of_ours_is_a_recording_too(tmp_path, capsys, ts2):
    """Its MCAP's /scan and /pose (a simulator's clock: stamps from 0) replay as a user's bag would."""
    bag = write_bag2(tmp_path / "drive", _messages(ts2, drive_s=1.0))
    rc, first, err = _replay(capsys, bag, tmp_path / "o1", "--goal", "8.0", "0.0")
    assert rc == 0, err
    assert not bags.is_bag(Path(first["out"])) and not bags.is_bag(tmp_path / "o1" / "run.mcap") and not bags.is_bag(tmp_path / "o1")
    rc, again, err = _replay(capsys, first["out"], tmp_path / "o2", "--goal", "8.0", "0.0")
    assert rc == 0, err
    assert again["time_base"] == "header" and again["time_origin_s"] == 0.0 and again["scans"] == first["scans"]
    assert again["poses"] == first["poses"] and again["commands"] >= 8


def test_without_the_wall_the_same_drive_gets_commands_to_go_on(tmp_path, capsys, ts2):
    """The control for the test above: its brakes near x = 3.7 m come from the wall."""
    bag = write_bag2(tmp_path / "open", _messages(ts2, scan_kw={"walls": WALLS[1:]}))
    rc, s, err = _replay(capsys, bag, tmp_path / "out", "--goal", "8.0", "0.0")
    assert rc == 0, err
    late = [r for r in _cycles(s) if WALL_AHEAD_X_M - (r["pose"][0] + MOUNT_X_M) <= NEAR_M + 1e-6]
    assert len(late) >= 3 and all(not r["brake"] and r["cmd"][1] > 0.5 * SPEED_MPS for r in late), late


def test_a_180_degree_scanner_drives_without_a_fault_for_its_missing_rear_half(tmp_path, capsys, ts2):
    bag = write_bag2(tmp_path / "front", _messages(ts2, scan_kw={"fov_deg": 180.0, "beams": 181}), "mcap")
    rc, s, err = _replay(capsys, bag, tmp_path / "out")
    assert rc == 0, err
    assert s["lidar"]["fov_deg"] == pytest.approx(181.0) and s["lidar"]["beams"] == 181
    assert not any("lidar" in k for k in s["faults"]), s["faults"]
    assert s["commands"] >= 20 and s["goal_from"] == "the recording's last pose" and s["goal_xy_m"] == pytest.approx([DRIVE_S, 0.0])


def test_a_ros1_bag_replays(tmp_path, capsys):
    ts1 = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "drive.bag"
    with Writer1(path) as w:
        conns = {"/scan": w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts1),
                 "/pose": w.add_connection("/pose", "geometry_msgs/msg/PoseStamped", typestore=ts1)}
        for topic, t_s, msg in _messages(ts1, drive_s=1.5, ros1=True):
            w.write(conns[topic], int(round((EPOCH_S + t_s) * 1e9)), ts1.serialize_ros1(msg, msg.__msgtype__))
    rc, s, err = _replay(capsys, path, tmp_path / "out", "--goal", "8.0", "0.0")
    assert rc == 0, err
    assert s["scans"] == 16 and s["commands"] >= 10 and s["time_base"] == "header"


def test_odometry_is_a_pose_topic_too(tmp_path, capsys, ts2):
    T = ts2.types
    msgs = []
    for topic, t_s, msg in _messages(ts2, drive_s=1.0):
        if topic == "/pose":  # the same pose as nav_msgs/Odometry on /odom
            cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=msg.pose, covariance=np.zeros(36))
            twist = T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                linear=T["geometry_msgs/msg/Vector3"](x=SPEED_MPS, y=0.0, z=0.0), angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
                covariance=np.zeros(36))
            topic, msg = "/odom", T["nav_msgs/msg/Odometry"](header=msg.header, child_frame_id="base_link", pose=cov, twist=twist)
        msgs.append((topic, t_s, msg))
    bag = write_bag2(tmp_path / "odom", msgs, types={"/scan": "sensor_msgs/msg/LaserScan", "/odom": "nav_msgs/msg/Odometry"})
    rc = main(["replay", str(bag), "--scan-topic", "/scan", "--pose-topic", "/odom", "--out", str(tmp_path / "out"), "--goal", "8", "0",
               "--mount", "0.21", "0.01", "0.02"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    s = json.loads(out.out)
    # the scanner's mount from --mount, its range within the LaserScan's [0.05, 8] m (the robot's own body: 0.15 m)
    assert s["lidar_as_configured"] == {"min_range_m": ROBOT.lidar.min_range_m, "max_range_m": 8.0, "mount": [0.21, 0.01, 0.02]}
    lidar = _records(s, "config")[0]["config"]["lidar"]
    assert lidar["mount"] == {"x_m": 0.21, "y_m": 0.01, "yaw_rad": 0.02} and lidar["max_range_m"] == 8.0
    assert s["pose_type"] == "nav_msgs/msg/Odometry" and s["poses"] == 101 and s["commands"] >= 8
    assert [r["pose"][0] for r in _cycles(s)][-1] == pytest.approx(1.0)


def test_a_gap_in_the_scans_is_stale_data_latched_to_the_end_unless_auto_rearm(tmp_path, capsys, ts2):
    scan_t = np.array([t for t in np.arange(0.0, 2.0 + 1e-9, 0.1) if not 0.55 < t < 1.05])  # 0.5 s without a scan
    bag = write_bag2(tmp_path / "gap", _messages(ts2, drive_s=2.0, scan_t=scan_t))
    rc, held, err = _replay(capsys, bag, tmp_path / "o1", "--goal", "8", "0")
    assert rc == 0, err
    assert held["faults"].get("fault:stale") == 1 and held["brake_reasons"].get("not armed: stale:lidar", 0) >= 9
    after = [r for r in _records(held) if r["t"] > 1.3]
    assert after and all(r["brake"] for r in after)
    rc, rearmed, err = _replay(capsys, bag, tmp_path / "o2", "--goal", "8", "0", "--auto-rearm")
    assert rc == 0, err
    after = [r for r in _records(rearmed) if r["t"] > 1.3]
    assert after and not any(r["brake"] for r in after) and rearmed["auto_rearm"]


def test_a_slow_pose_topic_brakes_on_stale_poses_and_says_why(tmp_path, capsys, ts2):
    bag = write_bag2(tmp_path / "slow", _messages(ts2, drive_s=2.0, pose_t=np.arange(0.0, 2.0 + 1e-9, 0.5)))  # 2 Hz (an AMCL pose)
    rc, s, err = _replay(capsys, bag, tmp_path / "out", "--goal", "8", "0")
    assert rc == 0, err
    stale = sum(n for reason, n in s["brake_reasons"].items() if "stale" in reason)  # stale, then latched: not armed
    assert s["rates_hz"]["pose"] == pytest.approx(2.0) and stale >= s["cycles"] - 3
    assert any("pose topic comes at 2.0 Hz" in n and "pose.stale_after_s (0.3 s)" in n for n in s["notes"]), s["notes"]


def test_scans_before_the_first_pose_wait_for_it_as_the_robot_would(tmp_path, capsys, ts2):
    bag = write_bag2(tmp_path / "late-pose", _messages(ts2, drive_s=1.5, pose_t=np.arange(0.5, 1.5 + 1e-9, 0.01)))
    rc, s, err = _replay(capsys, bag, tmp_path / "out", "--goal", "8", "0")
    assert rc == 0, err
    assert s["scans_before_first_pose"] == 4 and s["cycles"] == 12 and s["commands"] >= 8
    assert _cycles(s)[0]["t"] == pytest.approx(0.5, abs=1e-6)  # the first tick: the first scan that ends at or after the first pose


def test_stamps_a_transport_reordered_are_sorted_and_zero_header_stamps_fall_back_to_receive_time(tmp_path, capsys, ts2):
    swap = {0.5: 0.51, 0.51: 0.5}  # two poses swapped (10 ms): sorted
    msgs = _messages(ts2, drive_s=1.0, pose_stamp=lambda t: swap.get(round(t, 2), t))
    rc, s, err = _replay(capsys, write_bag2(tmp_path / "swapped", msgs), tmp_path / "o1", "--goal", "8.0", "0.0")
    assert rc == 0, err
    assert s["sorted_messages"] == {"/scan": 0, "/pose": 1} and s["time_base"] == "header"
    msgs = _messages(ts2, drive_s=1.0, scan_stamp=lambda t: None)  # a driver that never stamps
    rc, s, err = _replay(capsys, write_bag2(tmp_path / "unstamped", msgs), tmp_path / "o2", "--goal", "8.0", "0.0")
    assert rc == 0, err
    assert s["time_base"] == "receive" and "receive times" in s["notes"][0] and s["commands"] >= 5


# -- recordings that do not ------------------------------------------------------------------------


def _bad(capsys, tmp_path, bag, *extra):
    rc = main(["replay", str(bag), "--scan-topic", extra[0] if extra else "/scan", "--pose-topic",
               extra[1] if len(extra) > 1 else "/pose", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    return err


def test_a_missing_topic_lists_the_topics_there_are_and_a_wrong_type_is_named(tmp_path, capsys, ts2):
    bag = write_bag2(tmp_path / "b", _messages(ts2, drive_s=0.3))
    err = _bad(capsys, tmp_path, bag, "/laser")
    assert "no topic '/laser' (--scan-topic)" in err and "/pose (geometry_msgs/msg/PoseStamped), /scan (sensor_msgs/msg/LaserScan)" in err
    err = _bad(capsys, tmp_path, bag, "/scan", "/scan")
    assert "topic /scan is sensor_msgs/msg/LaserScan, not geometry_msgs/msg/PoseStamped" in err and "--pose-topic" in err
    err = _bad(capsys, tmp_path, bag, "/pose", "/pose")
    assert "topic /pose is geometry_msgs/msg/PoseStamped, not sensor_msgs/msg/LaserScan (--scan-topic)" in err


def test_stamps_that_go_back_are_refused_at_the_first_message_that_does(tmp_path, capsys, ts2):
    # the scans' clock jumps back 2 s after the 8th scan (two recordings in one bag)
    msgs = _messages(ts2, drive_s=1.5, scan_stamp=lambda t: t - 2.0 if t > 0.75 else t)
    err = _bad(capsys, tmp_path, write_bag2(tmp_path / "jump", msgs))
    assert "/scan: message 8 is stamped 1.900 s before message 7" in err and "clock jump or two recordings" in err


def test_an_empty_bag_no_pose_before_a_scan_and_unreadable_files_are_named(tmp_path, capsys, ts2):
    assert "holds no messages" in _bad(capsys, tmp_path, write_bag2(tmp_path / "empty", []))
    late_poses = _messages(ts2, drive_s=1.0, pose_t=np.arange(2.0, 3.0, 0.01))
    assert "no pose at or before any scan" in _bad(capsys, tmp_path, write_bag2(tmp_path / "late", late_poses))
    no_poses = write_bag2(tmp_path / "scans-only", _messages(ts2, drive_s=0.3, pose_t=np.zeros(0)))
    assert "topic /pose (--pose-topic) has no messages" in _bad(capsys, tmp_path, no_poses)
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    assert f"{junk}: cannot read the recording" in _bad(capsys, tmp_path, junk)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    assert f"{junk}: cannot read the recording" in _bad(capsys, tmp_path, junk)
    assert "no such file or folder" in _bad(capsys, tmp_path, tmp_path / "nowhere.db3")
    (tmp_path / "folder").mkdir()
    assert "without metadata.yaml" in _bad(capsys, tmp_path, tmp_path / "folder")


def test_a_scan_without_beam_directions_is_named(tmp_path, capsys, ts2):
    msgs = _messages(ts2, drive_s=0.3)
    for topic, _, msg in msgs:
        if topic == "/scan":
            msg.angle_increment = 0.0
    assert "/scan scan 0: angle_min -3.14159 / angle_increment 0: the beams' directions are unknown" in _bad(capsys, tmp_path, write_bag2(tmp_path / "flat", msgs))


def test_what_replay_dispatches_to_the_bag_reader(tmp_path, ts2):
    bag = write_bag2(tmp_path / "b", _messages(ts2, drive_s=0.2))
    assert bags.is_bag(bag) and bags.is_bag(next(bag.glob("*.db3"))) and bags.is_bag(tmp_path / "x.bag")
    mcap = write_bag2(tmp_path / "m", _messages(ts2, drive_s=0.2), "mcap")
    assert bags.is_bag(next(mcap.glob("*.mcap")))  # a foreign MCAP (rosbag2's)
    assert not bags.is_bag(tmp_path / "run.jsonl") and bags.is_bag(tmp_path / "run.jsonl", "/scan")


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_bare_storage_file_replays_without_its_folder(tmp_path, capsys, ts2, storage):
    bag = write_bag2(tmp_path / "b", _messages(ts2, drive_s=0.5), storage)
    (bag / "metadata.yaml").unlink()  # the file alone, as it is often passed around
    rc, s, err = _replay(capsys, next(bag.glob("*.mcap" if storage == "mcap" else "*.db3")), tmp_path / "out", "--goal", "8.0", "0.0")
    assert rc == 0, err
    assert s["scans"] == 6


def test_without_rosbags_the_message_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    with pytest.raises(bags.BagError, match=r"pip install 'cfu-onboard\[bags\]'"):
        bags.read_recording(tmp_path / "x.bag")
