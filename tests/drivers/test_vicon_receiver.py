"""Vicon UDP Object Stream: byte layout, parser, receiver over loopback UDP, fake sender."""

from __future__ import annotations

import asyncio
import dataclasses
import errno
import math
import socket
import struct
import sys
import time

import pytest

from drivers.vicon import (
    FakeViconSender,
    Pose2D,
    PoseSource,
    ViconConfig,
    ViconExposureError,
    ViconObject,
    ViconPacketError,
    ViconReceiver,
    encode_object_stream,
    parse_object_stream,
    yaw_from_euler_xyz,
)

HANG_S = 10.0


def hand_packet(frame: int, objs) -> bytes:
    """Built from the struct layout of docs/wire-formats.md section 2, independently of the encoder."""
    out = struct.pack("<IB", frame, len(objs))
    for name, t, r in objs:
        out += struct.pack("<BH24s6d", 0, 72, name.encode(), *t, *r)
    return out


def test_packet_layout_matches_the_spec():
    objs = [("robot", (1500.0, -250.0, 80.0), (0.0, 0.0, 0.5)), ("box", (1.0, 2.0, 3.0), (0.1, 0.2, 0.3))]
    data = encode_object_stream(42, objs)
    assert data == hand_packet(42, objs)
    assert len(data) == 5 + 2 * 75  # 3-byte item header + 72 bytes per object
    frame = parse_object_stream(data)
    assert frame.frame_number == 42
    assert frame.objects[0] == ViconObject("robot", (1500.0, -250.0, 80.0), (0.0, 0.0, 0.5))
    assert frame.find("box").rotation_rad == (0.1, 0.2, 0.3)
    assert frame.find("nope") is None


def test_unknown_items_are_skipped_by_size_and_trailing_bytes_ignored():
    data = encode_object_stream(7, [("robot", (1.0, 2.0, 3.0), (0, 0, 0))], extra_items=[(5, b"\x01" * 11)])
    frame = parse_object_stream(data + b"\x00" * 20)
    assert [o.name for o in frame.objects] == ["robot"] and frame.skipped_items == 1
    # unknown item first: the object after it is still found
    raw = (struct.pack("<IB", 8, 2) + struct.pack("<BH", 9, 4) + b"abcd"
           + struct.pack("<BH24s6d", 0, 72, b"robot", *[0.0] * 6))
    assert parse_object_stream(raw).find("robot") is not None


@pytest.mark.parametrize("cut", [0, 4, 6, 8, 40, 79])
def test_truncated_packets_are_errors(cut):
    data = encode_object_stream(1, [("robot", (1.0, 2.0, 3.0), (0, 0, 0))])
    with pytest.raises(ViconPacketError):
        parse_object_stream(data[:cut])


def test_object_item_too_small_is_an_error():
    with pytest.raises(ViconPacketError):
        parse_object_stream(struct.pack("<IBBH", 1, 1, 0, 10) + bytes(10))


def test_yaw_conventions():
    for conv in ("xyz_intrinsic", "xyz_extrinsic", "z"):
        assert yaw_from_euler_xyz(0.0, 0.0, 1.0, conv) == pytest.approx(1.0)
        assert yaw_from_euler_xyz(0.0, 0.0, 3.5, conv) == pytest.approx(3.5 - 2 * math.pi)
    # pitched 90 deg about y, then yawed: the conventions differ, by construction of R
    rx, ry, rz = 0.3, 0.4, 0.5
    r_intr = yaw_from_euler_xyz(rx, ry, rz, "xyz_intrinsic")
    r_extr = yaw_from_euler_xyz(rx, ry, rz, "xyz_extrinsic")
    assert r_extr == pytest.approx(0.5)
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    assert r_intr == pytest.approx(math.atan2(cx * sz + sx * sy * cz, cy * cz))
    with pytest.raises(ValueError):
        yaw_from_euler_xyz(0, 0, 0, "zyx")  # type: ignore[arg-type]


def test_handle_datagram_units_staleness_and_malformed():
    rx = ViconReceiver(ViconConfig(object_name="robot", yaw_offset_rad=0.1, frame_reset_after_s=0.5))
    def good(fn: int, x: float = 1500.0) -> bytes:
        return encode_object_stream(fn, [("robot", (x, -250.0, 80.0), (0.0, 0.0, 0.5))])

    p = rx.handle_datagram(good(10), 100.0)
    assert p == Pose2D(1.5, -0.25, pytest.approx(0.6), 100.0, 10)
    assert rx.handle_datagram(good(10, 9999.0), 100.01) is None  # duplicate frame number
    assert rx.handle_datagram(good(9, 9999.0), 100.02) is None  # out of order
    assert rx.stats.out_of_order == 2 and rx.latest().x_m == 1.5
    assert rx.handle_datagram(b"\x00\x01", 100.03) is None  # malformed ...
    assert rx.handle_datagram(good(11, 2000.0), 100.04).x_m == 2.0  # ... the next packet is taken
    assert rx.stats.malformed == 1
    # other objects only, then occluded (NaN / zeros): no update
    assert rx.handle_datagram(encode_object_stream(12, [("other", (1.0, 1.0, 1.0), (0, 0, 0))]), 100.05) is None
    nan = encode_object_stream(13, [("robot", (math.nan, 0.0, 0.0), (0, 0, 0))])
    zero = encode_object_stream(14, [("robot", (0.0, 0.0, 0.0), (0, 0, 0))])
    assert rx.handle_datagram(nan, 100.06) is None and rx.handle_datagram(zero, 100.07) is None
    assert (rx.stats.missing, rx.stats.occluded) == (1, 2)
    assert rx.latest().frame_number == 11
    # a Tracker restart: a small frame number is accepted once nothing came for frame_reset_after_s
    assert rx.handle_datagram(good(3, 500.0), 100.3) is None
    assert rx.handle_datagram(good(3, 500.0), 100.6).frame_number == 3 and rx.stats.restarts == 1


def test_receiver_over_loopback_udp_with_the_fake_sender():
    async def main():
        rx = ViconReceiver(ViconConfig(host="127.0.0.1", port=0, object_name="robot"))
        await rx.start()
        host, port = rx.local_address
        assert port != 0
        state = {"pose": (1.0, 2.0, 0.25)}
        sender = FakeViconSender(host, port, lambda: state["pose"], object_name="robot",
                                 extra_objects=[("wand", (5.0, 5.0, 5.0), (0, 0, 0))])
        try:
            poses = rx.poses()
            sender.send_once()
            p1 = await asyncio.wait_for(poses.__anext__(), HANG_S)
            sender.send_malformed("truncated")
            sender.send_malformed("bad_size")
            state["pose"] = (-3.0, 0.5, -2.0)
            sender.send_once()
            p2 = await asyncio.wait_for(poses.__anext__(), HANG_S)
            sender.repeat_frame_number = True  # a frozen Tracker: same frame number forever
            sender.send_once()
            sender.send_once()
            state["pose"] = None  # occluded: object absent from the packets
            sender.repeat_frame_number = False
            sender.send_once()
            sender.send_once()
            deadline = time.monotonic() + HANG_S
            while rx.stats.packets < 8 and time.monotonic() < deadline:  # noqa: ASYNC110 (polls the receiver's counters, bounded)
                await asyncio.sleep(0.005)
            await poses.aclose()
            return p1, p2, rx.stats, rx.latest()
        finally:
            sender.close()
            await rx.stop()

    p1, p2, stats, latest = asyncio.run(main())
    assert (p1.x_m, p1.y_m, p1.yaw_rad, p1.frame_number) == (1.0, 2.0, pytest.approx(0.25), 1)
    assert (p2.x_m, p2.y_m, p2.yaw_rad, p2.frame_number) == (-3.0, 0.5, pytest.approx(-2.0), 2)
    assert stats.malformed == 2 and stats.packets == 8
    assert stats.out_of_order == 2  # frame 3 sent three times (the last without the object): repeats dropped
    assert stats.missing == 1  # frame 4, without the (occluded) object
    assert latest.frame_number == 3 and latest.stamp_s >= p2.stamp_s


def test_fake_sender_thread_delivers_poses_and_pause_stops_them():
    """Over loopback: the sender's thread delivers poses, pause() stops them (at most one packet
    already in flight), resume() starts them again. (Its rate is the simulator's business and
    is not timed here: no test asserts wall-clock durations.)"""

    async def wait_for(rx, n):
        deadline = time.monotonic() + HANG_S
        while rx.stats.accepted < n and time.monotonic() < deadline:  # noqa: ASYNC110 (polls the receiver's counters, bounded)
            await asyncio.sleep(0.01)

    async def main():
        async with ViconReceiver(ViconConfig(host="127.0.0.1", port=0)) as rx:
            host, port = rx.local_address
            with FakeViconSender(host, port, lambda: (0.5, 0.5, 0.0), rate_hz=200.0) as sender:
                await wait_for(rx, 5)
                sender.pause()
                await asyncio.sleep(0.05)
                paused_at = rx.stats.accepted
                await asyncio.sleep(0.2)
                during_pause = rx.stats.accepted - paused_at
                sender.resume()
                await wait_for(rx, paused_at + 5)
            return rx.stats, rx.latest(), paused_at, during_pause

    stats, latest, paused_at, during_pause = asyncio.run(main())
    assert paused_at >= 5 and stats.malformed == 0 and latest.x_m == 0.5
    assert during_pause <= 1
    assert stats.accepted >= paused_at + 5  # resumed
    assert issubclass(ViconReceiver, PoseSource)


def test_config_fields_carry_ranges():
    for f in dataclasses.fields(ViconConfig):
        if f.type in ("int", "float"):
            assert "range" in f.metadata, f.name


# ---------------------------------------------------------------- trust: sources, port, frame numbers


def robot_packet(frame: int, x_mm: float = 1000.0) -> bytes:
    return encode_object_stream(frame, [("robot", (x_mm, 0.0, 0.0), (0.0, 0.0, 0.0))])


def test_packets_from_sources_outside_the_allow_list_are_dropped_over_loopback():
    """A second sender (another host: 127.0.0.2) with higher frame numbers is ignored entirely."""

    async def main():
        cfg = ViconConfig(host="127.0.0.1", port=0, allowed_sources=("127.0.0.1",))
        async with ViconReceiver(cfg) as rx:
            host, port = rx.local_address
            genuine = FakeViconSender(host, port, lambda: (1.0, 1.0, 0.0), start_frame=10, source_host="127.0.0.1")
            attacker = FakeViconSender(host, port, lambda: (9.0, 9.0, 3.0), start_frame=5000, source_host="127.0.0.2")
            try:
                for _ in range(20):
                    attacker.send_once()
                    genuine.send_once()
                deadline = time.monotonic() + HANG_S
                while rx.stats.packets < 40 and time.monotonic() < deadline:  # noqa: ASYNC110 (polls the receiver's counters, bounded)
                    await asyncio.sleep(0.005)
            finally:
                genuine.close()
                attacker.close()
            return rx.stats, rx.latest()

    stats, latest = asyncio.run(main())
    assert (stats.packets, stats.foreign_source, stats.accepted) == (40, 20, 20)
    assert (latest.x_m, latest.frame_number) == (1.0, 29)


def test_allow_list_takes_networks_and_refuses_unknown_sources():
    rx = ViconReceiver(ViconConfig(allowed_sources=("10.1.0.0/16", "192.168.10.5")))
    assert rx.handle_datagram(robot_packet(1), 0.00, ("10.1.42.7", 51001)) is not None
    assert rx.handle_datagram(robot_packet(2), 0.01, ("192.168.10.5", 40000)) is not None
    assert rx.handle_datagram(robot_packet(3), 0.02, ("192.168.10.6", 40000)) is None
    assert rx.handle_datagram(robot_packet(3), 0.03, None) is None  # no source known: not trusted
    assert (rx.stats.accepted, rx.stats.foreign_source) == (2, 2)
    assert ViconReceiver(ViconConfig()).handle_datagram(robot_packet(1), 0.0, None) is not None  # no list


@pytest.mark.parametrize("option", ["SO_REUSEADDR", "SO_REUSEPORT"])
@pytest.mark.parametrize("bind_host", ["127.0.0.1", "0.0.0.0"])
def test_another_process_cannot_bind_the_port_while_the_receiver_runs(option, bind_host):
    async def main():
        async with ViconReceiver(ViconConfig(host="127.0.0.1", port=0)) as rx:
            port = rx.local_address[1]
            thief = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                thief.setsockopt(socket.SOL_SOCKET, getattr(socket, option), 1)
                with pytest.raises(OSError) as err:
                    thief.bind((bind_host, port))
                assert err.value.errno == errno.EADDRINUSE
            finally:
                thief.close()
        return port

    port = asyncio.run(main())
    after = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        after.bind(("127.0.0.1", port))  # free again once the receiver stopped (the bind above was real)
    finally:
        after.close()


def test_spoofed_frame_numbers_never_lock_out_the_genuine_stream():
    """100 Hz genuine stream for 7 s; every 0.45 s a spoofed packet with frame 0xFFFFFFFF or with a
    frame far ahead. Every genuine pose is accepted (before: 8 stale-pose brakes in 7 s)."""
    rx = ViconReceiver(ViconConfig(frame_reset_after_s=0.5))
    spoofs = 0
    next_spoof = 0.2
    accepted_at = []
    for i in range(700):
        t = 100.0 + i * 0.01
        if t >= next_spoof + 100.0:
            frame = 0xFFFFFFFF if spoofs % 2 == 0 else 1000 + i + 50_000
            assert rx.handle_datagram(robot_packet(frame, 9999.0), t - 0.005) is None
            spoofs += 1
            next_spoof += 0.45
        pose = rx.handle_datagram(robot_packet(1000 + i), t)
        assert pose is not None and pose.x_m == 1.0
        accepted_at.append(t)
    assert spoofs == 16 and rx.stats.out_of_order + rx.stats.frame_jumps == spoofs
    assert rx.stats.frame_jumps == 8 and rx.stats.restarts == 0 and rx.stats.accepted == 700


def test_frame_jump_bound_grows_with_the_time_since_the_last_packet():
    rx = ViconReceiver(ViconConfig(max_frame_rate_hz=500.0, frame_jump_margin=10, frame_reset_after_s=1.0))
    assert rx.max_frame_jump(0.0) == 10 and rx.max_frame_jump(0.1) == 60
    assert rx.handle_datagram(robot_packet(100), 0.0) is not None
    assert rx.handle_datagram(robot_packet(100 + 16), 0.01) is None  # 16 > 10 + 5
    assert rx.handle_datagram(robot_packet(100 + 15), 0.01) is not None  # 15 <= 10 + 5
    # a 0.8 s outage: the Tracker counted on; a jump of 300 frames is plausible after it
    assert rx.handle_datagram(robot_packet(115 + 300), 0.81) is not None
    assert (rx.stats.frame_jumps, rx.stats.restarts) == (1, 0)


def test_tracker_restart_resynchronises_after_frame_reset_after_s_without_an_in_sequence_packet():
    rx = ViconReceiver(ViconConfig(frame_reset_after_s=0.5))
    for i in range(100):
        assert rx.handle_datagram(robot_packet(5000 + i), 10.0 + i * 0.01) is not None
    last_s = 10.0 + 99 * 0.01
    # the Tracker restarts at once and counts from 1: refused until 0.5 s passed since frame 5099
    first_accepted = None
    for k in range(1, 100):
        t = last_s + k * 0.01
        if rx.handle_datagram(robot_packet(k), t) is not None and first_accepted is None:
            first_accepted = (k, t)
    assert first_accepted is not None and first_accepted[1] - last_s == pytest.approx(0.5)
    assert rx.stats.restarts == 1 and rx.latest().frame_number == 99


def test_check_exposure_refuses_the_wildcard_host_without_an_allow_list():
    with pytest.raises(ViconExposureError, match="allowed_sources"):
        ViconConfig().check_exposure()
    with pytest.raises(ViconExposureError, match="0.0.0.0:51001"):
        ViconConfig(host="0.0.0.0").check_exposure()
    ViconConfig(host="192.168.10.2").check_exposure()  # bound to the interface facing the Tracker
    ViconConfig(allowed_sources=("192.168.10.5",)).check_exposure()
    with pytest.raises(ValueError, match=r"allowed_sources\[1\]"):
        ViconConfig(allowed_sources=("192.168.10.5", "tracker.local"))
    with pytest.raises(ValueError, match="host"):
        ViconConfig(host="localhost")
    assert ViconConfig(allowed_sources=["10.0.0.1"]).allowed_sources == ("10.0.0.1",)  # a YAML list


# -- conflicts: a second stream is never a silent takeover (issue 28) ------------------------------

TRACKER_PC = ("192.168.10.5", 51001)


def test_a_forged_tracker_stream_50_frames_ahead_is_a_conflict_and_publishes_nothing():
    """Before: the forged packets took the sequence and every genuine one was dropped as out of order."""
    rx = ViconReceiver(ViconConfig(allowed_sources=("192.168.10.5",)))
    for i in range(50):
        assert rx.handle_datagram(robot_packet(1000 + i), 10.0 + i * 0.01, TRACKER_PC) is not None
    published = []
    for i in range(50, 60):
        t = 10.0 + i * 0.01
        published.append(rx.handle_datagram(robot_packet(1000 + i + 50, 9000.0), t - 0.002, TRACKER_PC))  # forged, same address
        published.append(rx.handle_datagram(robot_packet(1000 + i), t, TRACKER_PC))
    assert rx.conflict == "two streams" and rx.stats.conflicts == 1
    # the forged stream took the sequence for 3 packets; the third genuine one dropped between
    # them is the conflict, and nothing is published after it
    assert [p is not None for p in published[:6]] == [True, False] * 3
    assert all(p is None for p in published[6:])
    assert rx.stats.out_of_order == 10


@pytest.mark.parametrize("offset", [-500, 0, 50], ids=["behind", "same-numbers-first", "ahead"])
def test_two_interleaved_streams_from_allowed_sources_are_a_conflict(offset):
    rx = ViconReceiver(ViconConfig(allowed_sources=("192.168.10.0/24",)))
    for i in range(100):
        t = 10.0 + i * 0.01
        rx.handle_datagram(robot_packet(1000 + i + offset, 5000.0), t - 0.003, ("192.168.10.66", 51001))
        rx.handle_datagram(robot_packet(1000 + i), t, TRACKER_PC)
    assert rx.conflict is not None and rx.stats.conflicts == 1


def test_a_duplicated_packet_a_restart_and_lone_spoofs_are_no_conflict():
    rx = ViconReceiver(ViconConfig(frame_reset_after_s=0.5))
    for i in range(100):  # the network delivers every packet twice
        pkt = robot_packet(1000 + i)
        rx.handle_datagram(pkt, 10.0 + i * 0.01)
        rx.handle_datagram(pkt, 10.0 + i * 0.01 + 0.001)
    assert rx.stats.out_of_order == 100 and rx.conflict is None
    for k in range(1, 80):  # the Tracker restarts and counts from 1
        rx.handle_datagram(robot_packet(k), 11.0 + k * 0.01)
    assert rx.stats.restarts == 1 and rx.conflict is None and rx.latest().frame_number == 79
    assert rx.stats.conflicts == 0


def test_a_frame_counter_that_runs_ahead_of_the_clock_is_a_conflict():
    """15 frames a packet at 100 Hz: each step within the per-packet bound (10 + 1000 x 0.01), but
    1500 frames/s against a 1000 Hz bound."""
    rx = ViconReceiver(ViconConfig(max_frame_rate_hz=1000.0, frame_jump_margin=10))
    for i in range(50):
        assert rx.handle_datagram(robot_packet(100 + i), i * 0.01) is not None  # 100 Hz: fine
    accepted = 0
    for k in range(1, 20):
        accepted += rx.handle_datagram(robot_packet(149 + 15 * k), 0.49 + k * 0.01) is not None
    assert rx.conflict == "frame counter ahead of the clock" and rx.stats.conflicts == 1
    # 5 frames a packet too many: the 10-frame margin is used up after 2 packets
    assert accepted == 2


def test_a_conflict_ends_after_frame_reset_after_s_without_evidence():
    rx = ViconReceiver(ViconConfig(frame_reset_after_s=0.5))
    for i in range(20):
        rx.handle_datagram(robot_packet(1000 + i + 50, 9000.0), 10.0 + i * 0.01 - 0.002)
        rx.handle_datagram(robot_packet(1000 + i), 10.0 + i * 0.01)
    assert rx.conflict is not None
    # only the forged stream goes on: still no pose until 0.5 s after the last evidence
    got = [rx.handle_datagram(robot_packet(1070 + i, 9000.0), 10.2 + i * 0.01) for i in range(80)]
    first = next(k for k, p in enumerate(got) if p is not None)
    assert 0.5 - 0.011 <= 10.2 + first * 0.01 - (10.0 + 19 * 0.01 - 0.002) - 0.01 <= 0.5 + 0.011
    assert rx.conflict is None and rx.stats.conflicted >= 40


@pytest.mark.skipif(not hasattr(socket, "CMSG_SPACE"), reason="recvmsg ancillary data")
def test_a_busy_event_loop_does_not_shift_the_poses_stamps():
    """The kernel's receive time, not the time the loop came round to read the socket."""
    async def main():
        rx = ViconReceiver(ViconConfig(host="127.0.0.1", port=0))
        await rx.start()
        try:
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sent_s = time.monotonic()
            tx.sendto(robot_packet(1), rx.local_address)
            tx.close()
            time.sleep(0.2)  # noqa: ASYNC251 - the loop is busy elsewhere, on purpose
            for _ in range(100):
                await asyncio.sleep(0.01)
                if rx.latest() is not None:
                    break
            return sent_s, rx.latest()
        finally:
            await rx.stop()

    sent_s, pose = asyncio.run(main())
    assert pose is not None
    if sys.platform.startswith("linux"):
        assert pose.stamp_s - sent_s < 0.05  # read >= 0.2 s later
