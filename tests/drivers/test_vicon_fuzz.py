"""Property-based fuzzing of the Vicon UDP Object Stream parser and receiver (derandomized)."""

from __future__ import annotations

import math
import struct

# Subnormal floats are left out: an onnxruntime session earlier in the same test process
# (session.set_denormal_as_zero) sets flush-to-zero, under which hypothesis refuses to generate them.
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.vicon import (
    ViconConfig,
    ViconObject,
    ViconPacketError,
    ViconReceiver,
    encode_object_stream,
    parse_object_stream,
)

FUZZ = dict(derandomize=True, database=None, deadline=None, suppress_health_check=[HealthCheck.too_slow])

names = st.text(alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7E), min_size=1, max_size=24)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64, allow_subnormal=False)
objects = st.builds(ViconObject, names, st.tuples(finite, finite, finite), st.tuples(finite, finite, finite))


@settings(max_examples=500, **FUZZ)
@given(data=st.binary(max_size=600))
def test_random_datagrams_raise_only_packet_errors(data):
    try:
        frame = parse_object_stream(data)
    except ViconPacketError:
        return
    assert 0 <= frame.frame_number < 2**32


@settings(max_examples=300, **FUZZ)
@given(frame_number=st.integers(0, 2**32 - 1), objs=st.lists(objects, max_size=8))
def test_encode_parse_roundtrip(frame_number, objs):
    frame = parse_object_stream(encode_object_stream(frame_number, objs))
    assert frame.frame_number == frame_number
    assert list(frame.objects) == objs


@settings(max_examples=300, **FUZZ)
@given(objs=st.lists(objects, min_size=1, max_size=4), data=st.data())
def test_every_truncation_is_an_error(objs, data):
    packet = encode_object_stream(1, objs)
    cut = data.draw(st.integers(0, len(packet) - 1))
    try:
        parse_object_stream(packet[:cut])
    except ViconPacketError:
        return
    raise AssertionError(f"a packet cut at {cut} of {len(packet)} bytes parsed")


def _partition(s) -> int:
    return s.foreign_source + s.malformed + s.accepted + s.out_of_order + s.frame_jumps + s.missing + s.occluded


@settings(max_examples=400, **FUZZ)
@given(
    garbage=st.lists(st.binary(max_size=200), max_size=5),
    x_mm=st.floats(-1e5, 1e5, allow_subnormal=False).filter(lambda v: v != 0.0),
    flips=st.lists(st.tuples(st.integers(0, 79), st.integers(1, 255)), max_size=3),
    frame=st.integers(0, 2**32 - 1),
)
def test_receiver_never_raises_and_resynchronises_after_frame_reset_after_s(garbage, x_mm, flips, frame):
    rx = ViconReceiver(ViconConfig(object_name="robot"))
    t = 0.0
    good = encode_object_stream(100, [("robot", (x_mm, 1.0, 0.0), (0.0, 0.0, 0.3))])
    for g in garbage:
        t += 0.01
        rx.handle_datagram(g, t)
    corrupted = bytearray(good)
    for pos, mask in flips:
        corrupted[pos] ^= mask
    t += 0.01
    rx.handle_datagram(bytes(corrupted), t)
    # whatever came before, once frame_reset_after_s passed without an in-sequence packet, a good
    # packet is accepted whatever its frame number (a restarted Tracker; one packet re-synchronises)
    fresh = encode_object_stream(frame, [("robot", (x_mm, 1.0, 0.0), (0.0, 0.0, 0.3))])
    t += rx.config.frame_reset_after_s
    pose = rx.handle_datagram(fresh, t)
    assert pose is not None and pose.frame_number == frame
    assert pose.x_m == x_mm / 1000.0 and math.isclose(pose.yaw_rad, 0.3)
    s = rx.stats
    assert s.packets == len(garbage) + 2 and _partition(s) == s.packets


@settings(max_examples=300, **FUZZ)
@given(
    spoofs=st.lists(st.tuples(st.integers(1, 499), st.integers(10_000, 2**32 - 10_000)), max_size=40),
    steps=st.lists(st.integers(1, 3), min_size=500, max_size=500),
)
def test_spoofed_frames_beyond_the_jump_bound_never_cost_a_genuine_pose(spoofs, steps):
    """A genuine 100 Hz stream (frames advancing by 1..3) with spoofed packets injected anywhere after
    its first packet, their frame numbers at least 10,000 away (ahead or behind) from the genuine one.
    (Before any packet, the first one defines the sequence: only ``allowed_sources`` guards that.)"""
    rx = ViconReceiver(ViconConfig(object_name="robot"))
    at = {}
    for i, offset in spoofs:
        at.setdefault(i, []).append(offset)
    frame = 1000
    for i, step in enumerate(steps):
        t = i * 0.01
        for offset in at.get(i, []):
            spoof = encode_object_stream((frame + offset) % 2**32, [("robot", (7.0, 7.0, 0.0), (0.0, 0.0, 0.0))])
            assert rx.handle_datagram(spoof, t - 0.004) is None
        frame += step
        pose = rx.handle_datagram(encode_object_stream(frame, [("robot", (1.0, 2.0, 0.0), (0, 0, 0))]), t)
        assert pose is not None and pose.frame_number == frame
    s = rx.stats
    assert s.accepted == len(steps) and s.out_of_order + s.frame_jumps == len(spoofs) and s.restarts == 0
    assert _partition(s) == s.packets


@settings(max_examples=200, **FUZZ)
@given(items=st.lists(st.tuples(st.integers(1, 255), st.binary(max_size=100)), max_size=5),
       obj=objects)
def test_unknown_items_never_hide_the_object(items, obj):
    raw = struct.pack("<IB", 5, len(items) + 1)
    for item_id, payload in items:
        raw += struct.pack("<BH", item_id, len(payload)) + payload
    raw += struct.pack("<BH24s6d", 0, 72, obj.name.encode(), *obj.translation_mm, *obj.rotation_rad)
    assert parse_object_stream(raw).find(obj.name) == obj
