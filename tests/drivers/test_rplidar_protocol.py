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
    PointBatch,
    ProtocolError,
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
from drivers.rplidar.scan import (
    Revolution,
    RevolutionAssembler,
    RevolutionLimits,
    angular_coverage_deg,
    check_revolution,
    cw_deg_to_ccw_rad,
    scan_from_revolution,
)


def xor(bs) -> int:
    return reduce(lambda a, b: a ^ b, bs, 0)


def hand_capsule(start_deg: float, dists, s_flag: bool = False) -> bytes:
    """A dense capsule built field by field from docs/wire-formats.md section 1.6, not by the encoder."""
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


def _chain(starts_deg, dist0: int = 1) -> bytes:
    """Hand capsules at the given start angles; capsule k's distances are 40k+dist0 .. 40k+dist0+39."""
    return b"".join(hand_capsule(a, [40 * k + dist0 + i for i in range(40)]) for k, a in enumerate(starts_deg))


def _capsule_of(batch: PointBatch) -> np.ndarray:
    """Index of the capsule each point came from (see :func:`_chain`)."""
    return ((batch.distance_mm - 1) // 40).astype(int)


def test_dense_capsule_with_start_angle_beyond_360_is_dropped_and_breaks_the_chain():
    starts = [100.0 + 4.5 * k for k in range(6)]
    caps = [hand_capsule(a, [40 * k + 1 + i for i in range(40)]) for k, a in enumerate(starts)]
    caps[2] = hand_capsule(361.0, [40 * 2 + 1 + i for i in range(40)])  # checksum right, angle impossible
    dec = DenseCapsuleDecoder()
    b = dec.feed(b"".join(caps), 0.0)
    assert dec.start_angle_errors == 1 and dec.checksum_errors == dec.resyncs == 0
    # capsule 1 lost its successor, 2 is dropped, 3 starts a new chain: only 0, 3, 4 are emitted
    assert sorted(set(_capsule_of(b).tolist())) == [0, 3, 4]
    assert np.all(b.angle_deg < 130.0)


def test_dense_backward_step_is_dropped_and_never_a_revolution_boundary():
    starts = [100.0 + 4.5 * k for k in range(8)]
    starts[4] -= 9.0  # one misread capsule, 9 deg back
    dec = DenseCapsuleDecoder()  # no nominal step: only the vendor rule and the sweep tracker
    b = dec.feed(_chain(starts), 0.0)
    assert not b.new_revolution.any()
    assert dec.pairs_discarded == 1 and dec.pairs_backward == 1  # pair 3-4 (vendor), pair 4-5 (backward)
    assert sorted(set(_capsule_of(b).tolist())) == [0, 1, 2, 5, 6]
    assert np.all(np.diff(b.angle_deg) > 0)
    assert b.implausible_before[b.distance_mm == 5 * 40 + 1].tolist() == [2]  # both, before capsule 5


def test_dense_wrap_starts_a_revolution_only_near_zero():
    bad = bytearray(hand_capsule(0.0, [0] * 40))
    bad[40] ^= 0x01  # a checksum error breaks the chain
    dec = DenseCapsuleDecoder()
    near = dec.feed(_chain([340.0, 344.5, 349.0, 353.5]) + bytes(bad) + _chain([0.0, 4.5, 9.0], dist0=1001), 0.0)
    assert np.flatnonzero(near.new_revolution).tolist() == [3 * 40]  # the first point after the gap across 0
    dec = DenseCapsuleDecoder()
    far = dec.feed(_chain([200.0, 204.5, 209.0, 213.5]) + bytes(bad) + _chain([5.0, 9.5, 14.0], dist0=1001), 0.0)
    assert not far.new_revolution.any() and dec.pairs_backward == 2  # 213 -> 5 deg is no wrap
    assert len(far) == 3 * 40


@pytest.mark.parametrize("error_deg, dropped", [(3.0, 2), (-3.0, 2), (1.0, 0)])
def test_dense_pairs_off_the_nominal_step_are_dropped(error_deg, dropped):
    starts = [100.0 + 4.5 * k for k in range(8)]
    starts[4] += error_deg
    dec = DenseCapsuleDecoder(expected_step_deg=4.5, max_step_deviation=0.5)  # tolerance 2.25 deg
    b = dec.feed(_chain(starts), 0.0)
    assert dec.pairs_off_step == dropped
    true_angle = 100.0 + (b.distance_mm - 1) * (4.5 / 40)  # where each distance belongs
    assert np.max(np.abs(b.angle_deg - true_angle)) <= min(abs(error_deg), 2.25) + 1e-9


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


def test_angular_coverage_counts_only_gaps_wider_than_the_threshold():
    full = np.arange(0, 360, 0.1125)
    assert angular_coverage_deg(full, 0.45) == pytest.approx(360.0)
    holes = full[(full < 100) | (full >= 104.5)]  # one lost capsule
    assert angular_coverage_deg(holes, 0.45) == pytest.approx(360.0 - 4.5 - 0.1125)
    part = full[full < 220]
    assert angular_coverage_deg(part, 0.45) == pytest.approx(part[-1] - part[0])
    assert angular_coverage_deg(np.array([5.0]), 0.45) == 0.0 and angular_coverage_deg(np.array([]), 1.0) == 0.0


def _rev(angles, implausible: int = 0) -> Revolution:
    angles = np.asarray(angles, float)
    return Revolution(angles, np.full(angles.shape, 1000.0, np.float32), 0.0, 0.1, None, implausible)


def test_revolution_checks_name_the_reason():
    lim = RevolutionLimits(expected_points=3200)
    full = np.arange(3200) * 0.1125
    assert check_revolution(_rev(full), lim) is None
    assert check_revolution(_rev(full[:2000]), lim)[0] == "too_few_points"
    assert check_revolution(_rev(np.concatenate((full, full[:900]))), lim)[0] == "too_many_points"
    assert check_revolution(_rev(full, implausible=5), lim)[0] == "angle_steps"
    sparse = full[(full < 100) | (full >= 135)]  # 2889 points, but a 35 deg hole
    assert check_revolution(_rev(sparse), lim)[0] == "coverage"
    assert check_revolution(_rev(sparse), RevolutionLimits(3200, min_coverage_deg=320.0)) is None
    with pytest.raises(ValueError):
        RevolutionLimits(3200, min_points_fraction=1.2)


def test_assembler_publishes_only_plausible_revolutions_and_counts_rejections():
    rejected = []
    lim = RevolutionLimits(expected_points=360)
    asm = RevolutionAssembler(max_gap_s=1.0, limits=lim, on_reject=lambda r, d: rejected.append(r))
    one = np.arange(0, 360, 1.0)
    holed = one[(one < 50) | (one >= 100)]
    ang = np.concatenate(([359.0], one, holed, one, [0.0]))
    revs = asm.push(_batch(ang, stamps=np.arange(len(ang)) * 1e-4))
    assert [len(r.angle_deg) for r in revs] == [360, 360] and asm.revolutions == 2
    assert asm.rejected == {"coverage": 1} and rejected == ["coverage"]
    assert revs[0].stamp_s.shape == (360,)


def test_assembler_drops_a_sweep_that_never_wraps_at_its_point_limit():
    lim = RevolutionLimits(expected_points=360, max_points_fraction=1.25)  # at most 450 points
    asm = RevolutionAssembler(max_gap_s=1.0, limits=lim)
    stuck = 100.0 + 10.0 * np.abs(np.sin(np.arange(2000) * 0.05))  # the motor stopped, data flows
    ang = np.concatenate(([359.0, 0.0], stuck))
    nr = np.zeros(len(ang), bool)
    nr[1] = True
    assert asm.push(_batch(ang, new_rev=nr)) == []
    assert asm.rejected == {"too_many_points": 1} and asm.revolutions == 0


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
