"""RPLIDAR S2 codec: byte-exact requests, descriptors, payloads, nodes, capsules, revolutions."""

from __future__ import annotations

import math
import struct
from functools import reduce

import numpy as np
import pytest

from drivers.rplidar.protocol import (
    Command,
    DenseCapsuleDecoder,
    DeviceHealth,
    DeviceInfo,
    ProtocolError,
    PointBatch,
    Request,
    RequestParser,
    ResponseDescriptor,
    SampleRate,
    StandardNodeDecoder,
    decode_lidar_conf_payload,
    encode_dense_capsules,
    encode_express_scan_request,
    encode_lidar_conf_request,
    encode_motor_speed_request,
    encode_request,
    encode_standard_nodes,
    max_capsule_pair_diff_deg,
)
from drivers.rplidar.scan import RevolutionAssembler, Revolution, cw_deg_to_ccw_rad, scan_from_revolution


def xor(bs) -> int:
    return reduce(lambda a, b: a ^ b, bs, 0)


def hand_capsule(start_deg: float, dists, s_flag: bool = False) -> bytes:
    """A dense capsule built field by field from hardware.md (independent of the encoder)."""
    word = int(round(start_deg * 64)) | (0x8000 if s_flag else 0)
    body = struct.pack("<H", word) + struct.pack("<40H", *dists)
    cs = xor(body)
    return bytes((0xA0 | (cs & 0xF), 0x50 | (cs >> 4))) + body


# ---------------------------------------------------------------- requests


def test_requests_match_the_documented_bytes():
    assert encode_request(Command.STOP) == bytes.fromhex("A525")
    assert encode_request(Command.GET_INFO) == bytes.fromhex("A550")
    assert encode_request(Command.GET_HEALTH) == bytes.fromhex("A552")
    assert encode_request(Command.GET_SAMPLERATE) == bytes.fromhex("A559")
    assert encode_motor_speed_request(600) == bytes.fromhex("A5A802580255")
    assert encode_motor_speed_request(0) == bytes((0xA5, 0xA8, 0x02, 0, 0, 0xA5 ^ 0xA8 ^ 0x02))
    req = encode_express_scan_request(3)
    assert req[:8] == bytes.fromhex("A582050300000000")
    assert req[8] == xor(req[:8])
    conf = encode_lidar_conf_request(0x7F, 2)
    assert conf[:3] == bytes((0xA5, 0x84, 6))
    assert conf[3:9] == bytes((0x7F, 0, 0, 0, 2, 0))
    assert conf[9] == xor(conf[:9])
    assert encode_lidar_conf_request(0x70)[2] == 4


def test_payload_on_payloadless_command_is_refused():
    with pytest.raises(ValueError):
        encode_request(Command.STOP, b"\x01")


def test_request_parser_skips_junk_and_bad_checksums():
    good = [encode_request(Command.STOP), encode_motor_speed_request(600), encode_express_scan_request(1)]
    bad = bytearray(encode_lidar_conf_request(0x70))
    bad[-1] ^= 0xFF
    stream = b"\x00\x13" + good[0] + bytes(bad) + good[1] + b"zz" + good[2]
    parser = RequestParser()
    reqs = []
    for i in range(0, len(stream), 3):  # arbitrary chunking
        reqs += parser.feed(stream[i : i + 3])
    assert reqs == [Request(0x25), Request(0xA8, b"\x58\x02"), Request(0x82, bytes((1, 0, 0, 0, 0)))]
    assert parser.bad_checksums == 1
    assert parser.junk_bytes >= 4


# ---------------------------------------------------------------- responses


@pytest.mark.parametrize(
    "raw, size, mode, dtype",
    [
        ("A55A1400000004", 20, 0, 0x04),
        ("A55A0300000006", 3, 0, 0x06),
        ("A55A0400000015", 4, 0, 0x15),
        ("A55A0500004081", 5, 1, 0x81),
        ("A55A5400004085", 84, 1, 0x85),
    ],
)
def test_descriptors_from_the_spec_table(raw, size, mode, dtype):
    d = ResponseDescriptor.decode(bytes.fromhex(raw))
    assert (d.size, d.send_mode, d.data_type) == (size, mode, dtype)
    assert d.encode() == bytes.fromhex(raw)


def test_descriptor_rejects_wrong_sync_and_length():
    with pytest.raises(ProtocolError):
        ResponseDescriptor.decode(bytes.fromhex("A55B1400000004"))
    with pytest.raises(ProtocolError):
        ResponseDescriptor.decode(bytes.fromhex("A55A14000000"))


def test_info_health_samplerate_payloads():
    serial = bytes(range(16))
    info = DeviceInfo.decode(bytes((0x71, 0x02, 0x01, 0x12)) + serial)
    assert (info.model, info.firmware_major, info.firmware_minor, info.hardware) == (0x71, 1, 2, 18)
    assert info.is_s2 and info.firmware == "1.02"
    assert info.serial_number == serial.hex().upper()
    assert info.encode() == bytes((0x71, 0x02, 0x01, 0x12)) + serial
    assert not DeviceInfo.decode(bytes((0x61, 0, 1, 0)) + serial).is_s2
    h = DeviceHealth.decode(bytes((2, 0x34, 0x12)))
    assert (h.status, h.error_code, h.ok, h.status_name) == (2, 0x1234, False, "ERROR")
    assert SampleRate.decode(bytes((0x3E, 0, 0x20, 0))) == SampleRate(62, 32)
    for cls, n in ((DeviceInfo, 19), (DeviceHealth, 2), (SampleRate, 5)):
        with pytest.raises(ProtocolError):
            cls.decode(bytes(n))


def test_lidar_conf_payload_checks_the_echoed_type():
    assert decode_lidar_conf_payload(bytes((0x70, 0, 0, 0, 3, 0)), 0x70) == b"\x03\x00"
    with pytest.raises(ProtocolError):
        decode_lidar_conf_payload(bytes((0x71, 0, 0, 0, 3, 0)), 0x70)
    with pytest.raises(ProtocolError):
        decode_lidar_conf_payload(b"\x70\x00", 0x70)


# ---------------------------------------------------------------- dense capsules


def test_dense_encoder_matches_hand_built_capsule():
    dists = list(range(1000, 1040))
    assert encode_dense_capsules(np.array([640]), np.array([dists]), np.array([False])) == hand_capsule(10.0, dists)
    flagged = encode_dense_capsules(np.array([640]), np.array([dists]), np.array([True]))
    assert flagged == hand_capsule(10.0, dists, True)


def test_max_pair_diff_is_45_deg_at_densboost_rate():
    assert max_capsule_pair_diff_deg(31.25e-6) == pytest.approx(45.0)


def test_dense_points_are_one_capsule_late_and_interpolated():
    c0 = hand_capsule(10.0, [100 + i for i in range(40)])
    c1 = hand_capsule(14.5, [200 + i for i in range(40)])
    c2 = hand_capsule(19.0, [300 + i for i in range(40)])
    dec = DenseCapsuleDecoder()
    assert len(dec.feed(c0, 1.0)) == 0  # the first capsule yields nothing
    b = dec.feed(c1, 2.0)
    np.testing.assert_allclose(b.angle_deg, 10.0 + 4.5 * np.arange(40) / 40)
    np.testing.assert_array_equal(b.distance_mm, 100 + np.arange(40))
    b2 = dec.feed(c2, 3.0)
    np.testing.assert_allclose(b2.angle_deg, 14.5 + 4.5 * np.arange(40) / 40)
    np.testing.assert_array_equal(b2.distance_mm, 200 + np.arange(40))
    assert dec.capsules == 3 and dec.checksum_errors == 0
    # stamps: sample i of a capsule is 39 - i sample periods before its arrival
    assert b.stamp_s[-1] == pytest.approx(1.0)
    assert b.stamp_s[0] == pytest.approx(1.0 - 39 * 31.25e-6)


def test_dense_wrap_marks_a_new_revolution():
    dec = DenseCapsuleDecoder()
    data = hand_capsule(355.5, [1] * 40) + hand_capsule(0.0, [2] * 40) + hand_capsule(4.5, [3] * 40)
    b = dec.feed(data, 0.0)
    assert len(b) == 80
    # capsule 355.5 spans 355.5..359.8875; then 0.0.. -> wrap at index 40
    np.testing.assert_allclose(b.angle_deg[:40], 355.5 + 4.5 * np.arange(40) / 40)
    assert b.angle_deg[40] == 0.0
    assert np.flatnonzero(b.new_revolution).tolist() == [40]


def test_dense_wrap_inside_a_capsule():
    dec = DenseCapsuleDecoder()
    b = dec.feed(hand_capsule(358.0, [1] * 40) + hand_capsule(2.5, [2] * 40), 0.0)
    expected = np.mod(358.0 + 4.5 * np.arange(40) / 40, 360.0)
    np.testing.assert_allclose(b.angle_deg, expected)
    first_wrap = int(np.argmax(expected < 1.0))
    assert np.flatnonzero(b.new_revolution).tolist() == [first_wrap]


def test_dense_pair_too_far_apart_is_discarded():
    dec = DenseCapsuleDecoder()
    b = dec.feed(hand_capsule(10.0, [1] * 40) + hand_capsule(100.0, [2] * 40) + hand_capsule(104.5, [3] * 40), 0.0)
    assert dec.pairs_discarded == 1
    np.testing.assert_array_equal(b.distance_mm, [2] * 40)


def test_dense_start_flag_breaks_the_chain():
    dec = DenseCapsuleDecoder()
    b = dec.feed(hand_capsule(10.0, [1] * 40) + hand_capsule(14.5, [2] * 40, s_flag=True)
                 + hand_capsule(19.0, [3] * 40), 0.0)
    np.testing.assert_array_equal(b.distance_mm, [2] * 40)  # capsule 1's pair (1, 2) only


def _stream(n: int, start_deg: float = 0.0):
    caps = [hand_capsule((start_deg + 4.5 * k) % 360.0, [40 * k + i + 1 for i in range(40)]) for k in range(n)]
    return caps


def test_dense_checksum_error_drops_that_capsule_and_its_predecessor():
    caps = _stream(6)
    bad = bytearray(caps[2])
    bad[30] ^= 0x55
    caps[2] = bytes(bad)
    dec = DenseCapsuleDecoder()
    b = dec.feed(b"".join(caps), 0.0)
    assert dec.checksum_errors == 1
    got = sorted(set(((b.distance_mm - 1) // 40).astype(int).tolist()))
    # capsule 0 (pair 0-1) emitted; capsule 1 lost its successor; 2 is bad; 3 is the first after the error
    assert got == [0, 3, 4]
    assert dec.capsules == 5


def test_dense_resyncs_after_dropped_bytes():
    caps = _stream(8)
    data = b"".join(caps)
    cut = 2 * 84 + 20
    data = data[:cut] + data[cut + 7 :]  # 7 bytes lost inside capsule 2
    dec = DenseCapsuleDecoder()
    b = dec.feed(data, 0.0)
    got = sorted(set(((b.distance_mm - 1) // 40).astype(int).tolist()))
    assert got == [0, 3, 4, 5, 6]  # capsule 3 is found again right after the damaged one
    assert dec.resyncs == 1
    assert dec.sync_errors + dec.checksum_errors >= 1


def test_dense_chunking_does_not_change_the_output():
    data = b"\x11\x22\x33" + b"".join(_stream(20, 300.0))
    whole = DenseCapsuleDecoder().feed(data, 0.0)
    dec = DenseCapsuleDecoder()
    parts = [dec.feed(data[i : i + 13], 0.0) for i in range(0, len(data), 13)]
    joined = PointBatch.concat(parts)
    np.testing.assert_array_equal(joined.angle_deg, whole.angle_deg)
    np.testing.assert_array_equal(joined.distance_mm, whole.distance_mm)
    np.testing.assert_array_equal(joined.new_revolution, whole.new_revolution)


# ---------------------------------------------------------------- standard nodes


def test_standard_node_bytes_and_decoding():
    # quality 47, S=1, angle 90.5 deg (q6 5792), distance 1234.25 mm (q2 4937)
    raw = encode_standard_nodes(np.array([5792]), np.array([4937]), np.array([47]), np.array([True]))
    a = (5792 << 1) | 1
    assert raw == bytes(((47 << 2) | 0b01, a & 0xFF, a >> 8, 4937 & 0xFF, 4937 >> 8))
    b = StandardNodeDecoder().feed(raw, 0.0)
    assert b.angle_deg.tolist() == [90.5]
    assert b.distance_mm.tolist() == [1234.25]
    assert b.new_revolution.tolist() == [True]


def test_standard_decoder_drops_invalid_nodes_and_relocks():
    ang = np.arange(10) * 64
    good = encode_standard_nodes(ang, np.full(10, 4000), np.full(10, 47), np.zeros(10, bool))
    bad_s = bytes(((47 << 2) | 0b11,)) + good[1:5]  # S == !S
    bad_c = good[:1] + bytes((good[1] & 0xFE,)) + good[2:5]  # C bit cleared
    dec = StandardNodeDecoder(lock_nodes=3)
    b = dec.feed(good[:25] + bad_s + bad_c + good[25:], 0.0)
    assert dec.invalid_nodes >= 1
    np.testing.assert_array_equal(b.angle_deg, np.concatenate((np.arange(5), np.arange(5, 10))).astype(float))


# ---------------------------------------------------------------- revolutions and scans


def _batch(angles, stamps=None, dist=None, new_rev=None):
    angles = np.asarray(angles, float)
    if stamps is None:
        stamps = np.arange(len(angles)) * 1e-4
    if dist is None:
        dist = np.full(len(angles), 1000.0, np.float32)
    if new_rev is None:
        prev = np.concatenate(([np.inf], angles[:-1]))
        new_rev = angles < prev
        new_rev[0] = False
    return PointBatch(angles, np.asarray(dist, np.float32), np.asarray(stamps, float), np.asarray(new_rev))


def test_assembler_discards_the_first_partial_revolution():
    ang = np.concatenate((np.arange(200, 360, 1.0), np.arange(0, 360, 1.0), np.arange(0, 360, 1.0), [0.0, 1.0]))
    asm = RevolutionAssembler(max_gap_s=1.0)
    revs = []
    for i in range(0, len(ang), 97):
        chunk = ang[i : i + 97]
        b = _batch(chunk, stamps=(i + np.arange(len(chunk))) * 1e-4)
        prev = ang[i - 1] if i else -np.inf  # no history: no wrap at the first point
        nr = chunk < np.concatenate(([prev], chunk[:-1]))
        revs += asm.push(PointBatch(b.angle_deg, b.distance_mm, b.stamp_s, nr))
    assert [len(r.angle_deg) for r in revs] == [360, 360]
    np.testing.assert_array_equal(revs[0].angle_deg, np.arange(0, 360, 1.0))
    assert revs[0].first_stamp_s == pytest.approx(160e-4)
    assert revs[0].last_stamp_s == pytest.approx(519e-4)


def test_assembler_drops_a_revolution_with_a_gap():
    ang = np.concatenate((np.arange(0, 360, 1.0), np.arange(0, 360, 1.0), [0.0]))
    stamps = np.arange(len(ang)) * 1e-4
    stamps[400:] += 1.0  # a stall inside the second revolution
    asm = RevolutionAssembler(max_gap_s=0.05)
    revs = asm.push(_batch(np.concatenate(([359.0], ang)), np.concatenate(([-1e-4], stamps))))
    assert len(revs) == 1 and len(revs[0].angle_deg) == 360
    assert asm.discarded == 1


def test_ccw_conversion_and_scan_from_revolution():
    np.testing.assert_allclose(cw_deg_to_ccw_rad(np.array([0.0, 90.0, 180.0, 270.0, 359.9999999])),
                               [0.0, 1.5 * math.pi, math.pi, 0.5 * math.pi, 0.0], atol=1e-6)
    rev = Revolution(np.array([0.0, 90.0, 180.0, 270.0]), np.array([1000.0, 0.0, 2500.0, 40000.0], np.float32),
                     10.0, 10.1)
    scan = scan_from_revolution(rev, sequence=7, max_range_m=30.0)
    assert scan.angles_rad.dtype == np.float32 and scan.ranges_m.dtype == np.float32
    np.testing.assert_allclose(scan.angles_rad, [0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi], atol=1e-6)
    # cw 270 (40 m, beyond max_range) -> ccw 90; cw 180 -> ccw 180; cw 90 (no return) -> ccw 270
    assert scan.ranges_m.tolist() == [1.0, math.inf, 2.5, math.inf]
    assert (scan.stamp_s, scan.sequence) == (10.1, 7)
    assert scan.duration_s == pytest.approx(0.1)
