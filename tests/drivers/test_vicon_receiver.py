"""Vicon UDP Object Stream: byte layout, parser, receiver over loopback UDP, fake sender."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import struct
import time

import pytest

from drivers.vicon import (
    FakeViconSender,
    Pose2D,
    PoseSource,
    ViconConfig,
    ViconObject,
    ViconPacketError,
    ViconReceiver,
    encode_object_stream,
    parse_object_stream,
    yaw_from_euler_xyz,
)

HANG_S = 10.0


def hand_packet(frame: int, objs) -> bytes:
    """Built from hardware.md's struct layout, independently of the encoder."""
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
            while rx.stats.packets < 8 and time.monotonic() < deadline:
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
    assert stats.out_of_order == 1  # frame 3 sent twice: the repeat is dropped
    assert stats.missing == 2  # two packets without the (occluded) object
    assert latest.frame_number == 3 and latest.stamp_s >= p2.stamp_s


def test_fake_sender_thread_streams_at_its_rate_and_pauses():
    async def main():
        async with ViconReceiver(ViconConfig(host="127.0.0.1", port=0)) as rx:
            host, port = rx.local_address
            with FakeViconSender(host, port, lambda: (0.5, 0.5, 0.0), rate_hz=200.0):
                deadline = time.monotonic() + HANG_S
                while rx.stats.accepted < 5 and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
            return rx.stats, rx.latest()

    stats, latest = asyncio.run(main())
    assert stats.accepted >= 5 and stats.malformed == 0 and latest.x_m == 0.5
    assert issubclass(ViconReceiver, PoseSource)


def test_config_fields_carry_ranges():
    for f in dataclasses.fields(ViconConfig):
        if f.type in ("int", "float"):
            assert "range" in f.metadata, f.name
