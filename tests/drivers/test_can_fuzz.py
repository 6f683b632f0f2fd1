"""Property-based fuzzing of the CAN parsers (VESC, generic frame, fake ECU; derandomized)."""

from __future__ import annotations

import itertools
import math

import can

# Subnormal floats are left out: an onnxruntime session earlier in the same test process
# (session.set_denormal_as_zero) sets flush-to-zero, under which hypothesis refuses to generate them.
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.can import ActuatorConfig, FakeEcu, GenericFrameConfig, VescConfig, make_actuator
from drivers.can.generic import GenericFrameError, RawFrameCodec
from drivers.can.vesc import VescFrameError, decode_command, decode_status

FUZZ = dict(derandomize=True, database=None, deadline=None, suppress_health_check=[HealthCheck.too_slow])

frames = st.builds(
    lambda ext, ident, data: can.Message(arbitration_id=ident & (0x1FFFFFFF if ext else 0x7FF),
                                         is_extended_id=ext, data=data),
    st.booleans(),
    st.one_of(st.integers(0, 0x1FFFFFFF), st.sampled_from([0x105, 0x205, 0x305, 0x805, 0x905, 0x123, 0x3FF])),
    st.binary(max_size=8),
)


def bitwise_crc8(data: bytes, poly: int, init: int, xor_out: int) -> int:
    """Reference CRC8 (bit by bit, independent of the table implementation)."""
    crc = init
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ xor_out


class ListBus(can.BusABC):
    """A bus that replays a list of frames (no threads, no sockets) for fast fuzzing."""

    def __init__(self, msgs):
        super().__init__(channel="list")
        self._is_shutdown = True  # nothing to release (keeps BusABC.__del__ quiet)
        self._msgs = list(msgs)
        self.sent: list[can.Message] = []

    def _recv_internal(self, timeout):
        return (self._msgs.pop(0), False) if self._msgs else (None, False)

    def send(self, msg, timeout=None):
        self.sent.append(msg)


@settings(max_examples=500, **FUZZ)
@given(msg=frames)
def test_vesc_decoders_raise_only_frame_errors(msg):
    for decode in (decode_status, decode_command):
        try:
            decode(msg)
        except VescFrameError:
            pass


@settings(max_examples=300, **FUZZ)
@given(msgs=st.lists(frames, max_size=20), protocol=st.sampled_from(["vesc", "generic"]))
def test_fake_ecu_never_raises_and_counts_every_frame(msgs, protocol):
    cfg = ActuatorConfig(protocol=protocol, vesc=VescConfig(controller_id=5),
                         generic=GenericFrameConfig(arbitration_id=0x123))
    ecu = FakeEcu(ListBus(msgs), cfg)
    st_ = ecu.poll(now_s=1.0)
    assert st_.frames_ok + st_.frames_bad + st_.frames_ignored + st_.frames_stale == len(msgs)
    assert math.isfinite(st_.steer_rad)


@settings(max_examples=500, **FUZZ)
@given(
    data=st.binary(min_size=6, max_size=6),
    poly=st.integers(1, 255),
    init=st.integers(0, 255),
    xor_out=st.integers(0, 255),
)
def test_generic_decoder_accepts_exactly_the_frames_with_a_valid_crc(data, poly, init, xor_out):
    cfg = GenericFrameConfig(arbitration_id=0x123, crc_polynomial=poly, crc_init=init, crc_xor_out=xor_out)
    codec = RawFrameCodec(cfg)
    msg = can.Message(arbitration_id=0x123, is_extended_id=False, data=data)
    crc_ok = data[5] == bitwise_crc8(data[:5], poly, init, xor_out)
    try:
        cmd = codec.decode(msg)
    except GenericFrameError:
        assert not crc_ok
        return
    assert crc_ok
    assert cmd.counter == data[4]


@settings(max_examples=300, **FUZZ)
@given(
    steer=st.floats(-2.0, 2.0, allow_subnormal=False),
    speed=st.floats(-5.0, 5.0, allow_subnormal=False),
    flips=st.lists(st.tuples(st.integers(0, 5), st.integers(1, 255)), min_size=1, max_size=2),
)
def test_generic_corrupted_frame_is_dropped_and_the_next_one_taken(steer, speed, flips):
    cfg = ActuatorConfig(protocol="generic", max_steer_rad=0.5, max_speed_mps=3.0, max_reverse_speed_mps=3.0)
    bus = ListBus([])
    act = make_actuator(cfg, bus)
    act.command(steer, speed_mps=speed)
    act.command(steer, speed_mps=speed)
    first, second = bus.sent
    bad = bytearray(first.data)
    for pos, mask in flips:
        bad[pos] ^= mask
    corrupted = can.Message(arbitration_id=first.arbitration_id, is_extended_id=False, data=bytes(bad))
    ecu = FakeEcu(ListBus([corrupted, second]), cfg)
    st_ = ecu.poll(now_s=0.0)
    crc_still_ok = bad[5] == bitwise_crc8(bytes(bad[:5]), 0x1D, 0xFF, 0xFF)
    assert st_.frames_bad == (0 if crc_still_ok else 1)
    assert st_.frames_ok >= 1  # resynchronised on the very next frame
    assert abs(st_.steer_rad - max(-0.5, min(0.5, steer))) <= 0.5 / 10000 + 1e-12
    assert abs(st_.speed_mps - max(-3.0, min(3.0, speed))) <= 0.5 / 1000 + 1e-12


@settings(max_examples=300, **FUZZ)
@given(steer=st.floats(-1.0, 1.0, allow_subnormal=False), speed=st.floats(-4.0, 4.0, allow_subnormal=False), mode=st.sampled_from(["rpm", "current"]),
       accel=st.floats(-10.0, 10.0, allow_subnormal=False))
def test_vesc_round_trip_within_quantisation(steer, speed, mode, accel):
    cfg = ActuatorConfig(protocol="vesc", max_steer_rad=0.4, max_speed_mps=2.0, max_reverse_speed_mps=1.0,
                         max_accel_mps2=3.0, max_decel_mps2=4.0,
                         vesc=VescConfig(controller_id=5, throttle_mode=mode, erpm_per_mps=4000.0))
    bus = ListBus([])
    make_actuator(cfg, bus).command(steer, speed_mps=speed, accel_mps2=accel)
    st_ = FakeEcu(ListBus(bus.sent), cfg).poll(now_s=0.0)
    assert st_.frames_ok == 2
    assert abs(st_.steer_rad - max(-0.4, min(0.4, steer))) <= 0.0005 + 1e-12  # servo pos in 1/1000
    if mode == "rpm":
        want = max(-1.0, min(2.0, speed))
        if abs(want) < cfg.vesc.stop_below_mps:
            assert st_.braking and st_.speed_mps == 0.0 and not st_.low_erpm_brake
        elif abs(st_.erpm) < cfg.vesc.min_erpm:  # the VESC firmware brakes below its minimum ERPM
            assert st_.braking and st_.low_erpm_brake and st_.speed_mps == 0.0
            assert abs(want) < cfg.vesc.min_speed_mps + 0.5 / 4000
        else:
            assert abs(st_.speed_mps - want) <= 0.5 / 4000 + 1e-12
    else:  # the acceleration acts along the target speed's direction (reverse: negative current)
        target = max(-1.0, min(2.0, speed))
        direction = -1.0 if target < 0 else 1.0
        along = max(-4.0, min(3.0, accel * direction))
        if abs(target) < cfg.vesc.stop_below_mps:  # a stop: a brake whatever the sign
            assert st_.braking and abs(st_.brake_current_a - min(abs(along) * 5.0, 10.0)) <= 5e-4
        elif along >= 0:
            assert abs(st_.current_a - direction * min(along * 5.0, 20.0)) <= 5e-4
        else:
            assert st_.braking and abs(st_.brake_current_a - min(-along * 5.0, 10.0)) <= 5e-4


def test_actuator_handle_message_never_raises_on_fuzzed_status():
    cfg = ActuatorConfig(protocol="vesc", vesc=VescConfig(controller_id=5))
    act = make_actuator(cfg, ListBus([]))
    for n, ext in itertools.product(range(9), (True, False)):
        act.handle_message(can.Message(arbitration_id=0x905, is_extended_id=ext, data=bytes(range(n))))
    assert act.stats.bad_telemetry_frames == 8 and act.stats.telemetry_frames == 1
