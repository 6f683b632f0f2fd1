"""CAN actuators and the fake ECU over python-can's virtual bus."""

from __future__ import annotations

import dataclasses
import itertools
import math
import struct
import sys
import threading

import can
import pytest

from drivers.can import ActuatorConfig, FakeEcu, FaultyBus, GenericFrameConfig, VescConfig, make_actuator
from drivers.can.actuator import GenericFrameActuator, VescActuator, servo_to_steer, steer_to_servo
from drivers.can.generic import GenericFrameError, RawFrameCodec, crc8
from drivers.can.vesc import (
    VescCommand,
    VescFrameError,
    decode_command,
    decode_status,
    encode_servo_pos,
    encode_set_current,
    encode_set_current_brake,
    encode_set_rpm,
    encode_status,
)

_channels = itertools.count()


@pytest.fixture
def buses():
    """Two virtual buses on a fresh channel: (the actuator's, the ECU's)."""
    ch = f"drivers-test-{next(_channels)}"
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch)
    yield a, b
    a.shutdown()
    b.shutdown()


# ---------------------------------------------------------------- VESC codec


def test_vesc_frames_are_byte_exact():
    m = encode_servo_pos(1, 0x42, 0.5)
    assert (m.arbitration_id, m.is_extended_id, bytes(m.data)) == (0x801, True, bytes.fromhex("42020C01F4"))
    m = encode_set_rpm(1, 6000)
    assert (m.arbitration_id, bytes(m.data)) == (0x301, struct.pack(">i", 6000))
    m = encode_set_current(7, -2.5)
    assert (m.arbitration_id, bytes(m.data)) == (0x107, struct.pack(">i", -2500))
    m = encode_set_current_brake(7, 10.0)
    assert (m.arbitration_id, bytes(m.data)) == (0x207, struct.pack(">i", 10000))
    st = decode_status(encode_status(3, -12345, 4.2, -0.25))
    assert (st.controller_id, st.erpm, st.current_a, st.duty) == (3, -12345, 4.2, -0.25)
    assert encode_status(3, 1, 0, 0).arbitration_id == 0x903


def test_vesc_decoding_rejects_bad_payloads():
    with pytest.raises(VescFrameError):
        decode_status(can.Message(arbitration_id=0x901, is_extended_id=True, data=b"\x00" * 7))
    with pytest.raises(VescFrameError):
        decode_command(can.Message(arbitration_id=0x301, is_extended_id=True, data=b"\x00" * 3))
    assert decode_command(can.Message(arbitration_id=0x301, is_extended_id=False, data=b"\x00" * 4)) is None
    f = decode_command(encode_set_rpm(1, -4000))
    assert (f.controller_id, f.command, f.value) == (1, VescCommand.SET_RPM, -4000.0)


def test_crc8_reference_values():
    assert crc8(b"123456789") == 0x4B  # CRC-8/SAE-J1850
    assert crc8(b"123456789", poly=0x07, init=0x00, xor_out=0x00) == 0xF4  # CRC-8/SMBUS
    assert crc8(b"123456789", poly=0x2F, init=0xFF, xor_out=0xFF) == 0xDF  # CRC-8/AUTOSAR


# ---------------------------------------------------------------- VESC actuator + ECU


def vesc_config(**kw) -> ActuatorConfig:
    return ActuatorConfig(protocol="vesc", max_steer_rad=0.4, max_speed_mps=2.0, max_reverse_speed_mps=1.0,
                          vesc=VescConfig(controller_id=5, erpm_per_mps=4000.0, servo_center=0.5,
                                          servo_gain_per_rad=-1.0, timeout_s=0.25, **kw))


def test_vesc_rpm_mode_round_trip_with_limits(buses):
    cfg = vesc_config()
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    assert isinstance(act, VescActuator) and ecu.timeout_s == 0.25
    act.command(0.1, speed_mps=1.5)
    assert [m.arbitration_id for m in act.last_frames] == [0x305, 0x805]
    st = ecu.poll(now_s=10.0)
    assert st.speed_mps == 1.5 and st.erpm == 6000 and st.steer_rad == pytest.approx(0.1)
    assert not st.throttle_released and st.last_frame_s == 10.0 and st.frames_ok == 2
    act.command(1.0, speed_mps=9.0)  # beyond both limits
    st = ecu.poll(now_s=10.05)
    assert st.speed_mps == 2.0 and st.steer_rad == pytest.approx(0.4)
    assert steer_to_servo(1.0, cfg) == pytest.approx(0.1)  # gain -1: left is a smaller servo value
    act.command(-0.2, speed_mps=-5.0)
    st = ecu.poll(now_s=10.1)
    assert st.speed_mps == -1.0 and st.steer_rad == pytest.approx(-0.2)
    act.command(0.0, speed_mps=0.0)  # below stop_below_mps: brake current, not SET_RPM 0
    st = ecu.poll(now_s=10.15)
    assert st.braking and st.speed_mps == 0.0 and st.brake_current_a == cfg.vesc.brake_current_a


def test_vesc_current_mode(buses):
    cfg = dataclasses.replace(vesc_config(throttle_mode="current", current_per_mps2=4.0, max_current_a=10.0),
                              max_accel_mps2=5.0, max_decel_mps2=2.0)
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.0, accel_mps2=1.5)
    st = ecu.poll(now_s=0.0)
    assert st.current_a == pytest.approx(6.0) and st.accel_mps2 == pytest.approx(1.5)
    act.command(0.0, accel_mps2=4.0)  # 16 A requested, capped at 10 A
    assert ecu.poll(now_s=0.01).current_a == pytest.approx(10.0)
    act.command(0.0, accel_mps2=-9.0)  # decel limit 2 m/s^2 -> 8 A brake (cap 10 A)
    st = ecu.poll(now_s=0.02)
    assert st.braking and st.brake_current_a == pytest.approx(8.0) and st.accel_mps2 == pytest.approx(-2.0)
    with pytest.raises(ValueError):
        act.command(0.0, speed_mps=1.0)  # current mode needs an acceleration


def test_ecu_releases_throttle_after_its_timeout_and_steering_holds(buses):
    cfg = vesc_config()
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    assert ecu.poll(now_s=0.0).throttle_released  # nothing commanded yet
    act.command(0.3, speed_mps=1.0)
    ecu.poll(now_s=1.0)
    assert not ecu.poll(now_s=1.25).throttle_released  # exactly at the timeout: still held
    st = ecu.poll(now_s=1.2501)
    assert st.throttle_released and st.speed_mps is None and st.releases == 1
    assert st.steer_rad == pytest.approx(0.3)
    act.command(0.3, speed_mps=1.0)  # a fresh command re-arms
    st = ecu.poll(now_s=2.0)
    assert not st.throttle_released and st.speed_mps == 1.0


def test_brake_holds_the_last_steering(buses):
    cfg = vesc_config()
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(-0.25, speed_mps=1.0)
    act.brake()
    st = ecu.poll(now_s=0.0)
    assert st.braking and st.steer_rad == pytest.approx(-0.25)
    act.close()
    act.close()  # idempotent
    with pytest.raises(RuntimeError):
        act.command(0.0, speed_mps=1.0)
    assert ecu.poll(now_s=0.01).braking  # close() braked once more


def test_non_finite_command_brakes(buses):
    cfg = vesc_config()
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.1, speed_mps=1.0)
    act.command(math.nan, speed_mps=1.0)
    act.command(0.1, speed_mps=math.inf)
    st = ecu.poll(now_s=0.0)
    assert st.braking and act.stats.rejected_commands == 2 and st.steer_rad == pytest.approx(0.1)


def test_status_telemetry_reaches_the_actuator(buses):
    cfg = vesc_config()
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    assert act.telemetry is None
    ecu.send_status(1.25, current_a=3.5, duty=0.2)
    ecu_bus.send(can.Message(arbitration_id=0x909, is_extended_id=True, data=bytes(8)))  # another VESC
    ecu_bus.send(can.Message(arbitration_id=0x905, is_extended_id=True, data=bytes(4)))  # too short
    act.command(0.0, speed_mps=1.0)  # command() drains the bus
    t = act.telemetry
    assert (t.controller_id, t.erpm, t.current_a, t.duty, t.speed_mps) == (5, 5000, 3.5, 0.2, 1.25)
    assert act.stats.telemetry_frames == 1 and act.stats.bad_telemetry_frames == 1


def test_ecu_ignores_other_controllers_and_counts_bad_frames(buses):
    cfg = vesc_config()
    act_bus, ecu_bus = buses
    ecu = FakeEcu(ecu_bus, cfg)
    act_bus.send(encode_set_rpm(6, 4000))  # another controller id
    act_bus.send(can.Message(arbitration_id=0x305, is_extended_id=True, data=b"\x01\x02"))  # bad length
    act_bus.send(encode_set_rpm(255, 4000))  # broadcast: accepted
    st = ecu.poll(now_s=0.0)
    assert (st.frames_ignored, st.frames_bad, st.frames_ok) == (1, 1, 1) and st.speed_mps == 1.0


class FakeClock:
    """A settable clock (s) for the actuator's stamps and health."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_vesc_speed_below_min_erpm_brakes_like_the_firmware(buses):
    cfg = vesc_config()  # erpm_per_mps 4000, min_erpm 900 (the firmware default)
    assert cfg.vesc.min_speed_mps == pytest.approx(0.225)
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.0, speed_mps=0.1)  # 400 ERPM: SET_RPM goes out, the VESC brakes
    st = ecu.poll(now_s=0.0)
    assert st.erpm == 400 and st.braking and st.low_erpm_brake and st.speed_mps == 0.0
    assert act.stats.low_erpm_commands == 1
    act.command(0.0, speed_mps=0.3)  # 1200 ERPM: driven
    st = ecu.poll(now_s=0.01)
    assert st.speed_mps == pytest.approx(0.3) and not st.braking and not st.low_erpm_brake
    assert act.stats.low_erpm_commands == 1
    # a VESC whose minimum ERPM was lowered in VESC Tool drives the slow command
    lowered = FakeEcu(ecu_bus, dataclasses.replace(cfg, vesc=dataclasses.replace(cfg.vesc, min_erpm=50.0)))
    act.command(0.0, speed_mps=0.1)
    assert lowered.poll(now_s=0.02).speed_mps == pytest.approx(0.1)


def test_vesc_reverse_speed_is_a_negative_erpm_frame(buses):
    cfg = vesc_config()  # controller 5, 4000 ERPM per m/s, reverse up to 1 m/s
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.0, speed_mps=-0.5)
    rpm = act.last_frames[0]
    assert (rpm.arbitration_id, rpm.is_extended_id, bytes(rpm.data)) == (0x305, True, bytes.fromhex("FFFFF830"))  # -2000
    st = ecu.poll(now_s=0.0)
    assert st.erpm == -2000 and st.speed_mps == pytest.approx(-0.5) and not st.braking
    act.command(0.0, speed_mps=-3.0)  # beyond max_reverse_speed_mps: -1 m/s = -4000 ERPM
    assert bytes(act.last_frames[0].data) == bytes.fromhex("FFFFF060")
    assert ecu.poll(now_s=0.01).speed_mps == pytest.approx(-1.0)
    assert act.stats.low_erpm_commands == 0


def test_vesc_reverse_below_the_erpm_floor_brakes(buses):
    cfg = vesc_config()  # min_erpm 900: 0.225 m/s, either way
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.0, speed_mps=-0.1)  # -400 ERPM: SET_RPM goes out, counted; the firmware brakes
    assert bytes(act.last_frames[0].data) == bytes.fromhex("FFFFFE70") and act.stats.low_erpm_commands == 1
    st = ecu.poll(now_s=0.0)
    assert st.erpm == -400 and st.braking and st.low_erpm_brake and st.speed_mps == 0.0
    act.command(0.0, speed_mps=-0.01)  # below stop_below_mps: SET_CURRENT_BRAKE 10 A, not SET_RPM
    brake = act.last_frames[0]
    assert (brake.arbitration_id, bytes(brake.data)) == (0x205, struct.pack(">i", 10000))
    st = ecu.poll(now_s=0.01)
    assert st.braking and not st.low_erpm_brake and st.brake_current_a == 10.0 and st.erpm is None
    act.command(0.0, speed_mps=-0.3)  # -1200 ERPM: driven backwards
    assert ecu.poll(now_s=0.02).speed_mps == pytest.approx(-0.3) and act.stats.low_erpm_commands == 1


def test_vesc_without_reverse_brakes_a_negative_speed_command(buses):
    cfg = dataclasses.replace(vesc_config(), max_reverse_speed_mps=0.0)  # the default: never backwards
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.0, speed_mps=-1.0)
    brake = act.last_frames[0]
    assert (brake.arbitration_id, bytes(brake.data)) == (0x205, struct.pack(">i", 10000))
    st = ecu.poll(now_s=0.0)
    assert st.braking and st.speed_mps == 0.0 and st.erpm is None


def test_reverse_telemetry_is_a_negative_speed(buses):
    cfg = vesc_config()
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    ecu.send_status(-0.75, current_a=-2.5, duty=-0.1)
    act.poll()
    t = act.telemetry
    assert (t.erpm, t.current_a, t.duty, t.speed_mps) == (-3000, -2.5, -0.1, -0.75)
    raw = encode_status(5, -3000, -2.5, -0.1)
    assert bytes(raw.data) == bytes.fromhex("FFFFF448" "FFE7" "FF9C")  # int32 -3000, int16 -25, int16 -100


def test_vesc_current_mode_drives_and_brakes_backwards(buses):
    cfg = dataclasses.replace(vesc_config(throttle_mode="current", current_per_mps2=4.0, max_current_a=10.0),
                              max_accel_mps2=5.0, max_decel_mps2=2.0)
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.0, speed_mps=-0.5, accel_mps2=-1.0)  # speeding up backwards: -4 A
    assert (act.last_frames[0].arbitration_id, bytes(act.last_frames[0].data)) == (0x105, struct.pack(">i", -4000))
    st = ecu.poll(now_s=0.0)
    assert st.current_a == pytest.approx(-4.0) and st.accel_mps2 == pytest.approx(-1.0) and not st.braking
    act.command(0.0, speed_mps=-0.5, accel_mps2=-4.0)  # capped at max_current_a, backwards
    assert ecu.poll(now_s=0.01).current_a == pytest.approx(-10.0)
    act.command(0.0, speed_mps=-0.5, accel_mps2=1.0)  # slowing the reverse motion: a brake current
    assert (act.last_frames[0].arbitration_id, bytes(act.last_frames[0].data)) == (0x205, struct.pack(">i", 4000))
    act.command(0.0, speed_mps=0.0, accel_mps2=3.0)  # a stop target: a brake, never a drive current through 0
    assert act.last_frames[0].arbitration_id == 0x205
    act.command(0.0, speed_mps=1.0, accel_mps2=1.0)  # forward as before
    assert bytes(act.last_frames[0].data) == struct.pack(">i", 4000) and act.last_frames[0].arbitration_id == 0x105
    fwd_only = make_actuator(dataclasses.replace(cfg, max_reverse_speed_mps=0.0), act_bus)
    fwd_only.command(0.0, speed_mps=-0.5, accel_mps2=-1.0)  # no reverse: the target is 0, a brake
    assert fwd_only.last_frames[0].arbitration_id == 0x205


@pytest.mark.parametrize("brake_a", [0.0, 6.0])
def test_vesc_brake_current_acts_against_a_backwards_rotation(buses, brake_a):
    cfg = vesc_config(timeout_brake_current_a=brake_a)
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.0, speed_mps=-0.5)
    ecu.poll(now_s=1.0)
    ecu.send_status(-0.5)  # the motor turns backwards
    act.brake()
    st = ecu.poll(now_s=1.01)
    assert st.braking and st.accel_mps2 == pytest.approx(cfg.vesc.brake_current_a / cfg.vesc.current_per_mps2)
    act.command(0.0, speed_mps=-0.5)
    ecu.poll(now_s=1.02)
    st = ecu.poll(now_s=1.3)  # the VESC's timeout, still turning backwards
    assert st.throttle_released and st.steer_rad == pytest.approx(0.0)
    if brake_a == 0.0:
        assert not st.braking and st.speed_mps is None and st.accel_mps2 is None  # released: coasting
    else:
        assert st.braking and st.accel_mps2 == pytest.approx(brake_a / cfg.vesc.current_per_mps2)  # toward 0


@pytest.mark.parametrize("brake_a", [0.0, 6.0])
def test_vesc_timeout_applies_the_timeout_brake_current(buses, brake_a):
    cfg = vesc_config(timeout_brake_current_a=brake_a)
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.2, speed_mps=1.0)
    ecu.poll(now_s=1.0)
    st = ecu.poll(now_s=1.26)  # timeout_s 0.25 passed
    assert st.throttle_released and st.releases == 1 and st.steer_rad == pytest.approx(0.2)
    if brake_a == 0.0:  # the firmware default: released, the robot coasts
        assert not st.braking and st.speed_mps is None
    else:
        assert st.braking and st.brake_current_a == brake_a and st.speed_mps == 0.0
        assert st.accel_mps2 == pytest.approx(-brake_a / cfg.vesc.current_per_mps2)


def test_send_errors_then_bus_off_are_reported_and_never_raised(buses):
    cfg = vesc_config()  # bus-off after 10 failed frames or 0.5 s of failures
    act_bus, ecu_bus = buses
    faulty = FaultyBus(act_bus)
    clock = FakeClock()
    act, ecu = make_actuator(cfg, faulty, clock), FakeEcu(ecu_bus, cfg)
    act.command(0.0, speed_mps=1.0)
    assert act.health() == act.health(clock.t) and act.health().ok and act.health().reason == "ok"
    faulty.fail_sends()  # the controller went bus-off: every send raises CanOperationError
    clock.t += 0.1
    act.command(0.0, speed_mps=1.0)  # must not raise
    h = act.health()
    assert (h.ok, h.reason, h.consecutive_send_failures) == (False, "send errors", 2)
    assert h.last_send_error_s == 100.1 and h.last_send_ok_s == 100.0 and "bus-off" in h.last_error
    for _ in range(3):
        clock.t += 0.1
        act.brake()  # the safety path: must not raise either
    assert act.health().reason == "send errors" and act.stats.bus_off_events == 0  # 8 frames in 0.3 s
    assert act.health(now_s=100.65).reason == "bus-off"  # failing for 0.55 s >= bus_off_after_s
    clock.t = 100.45
    act.brake()
    assert act.health().reason == "bus-off" and act.stats.bus_off_events == 1  # 10 failed frames
    faulty.heal()
    clock.t = 101.6  # 1.5 s of send errors, then the bus is back
    act.command(0.0, speed_mps=1.0)
    h = act.health()
    assert h.ok and h.consecutive_send_failures == 0 and h.last_send_ok_s == 101.6
    st = act.stats
    assert (st.send_errors, st.bus_off_events, st.last_send_error_s) == (10, 1, 100.45)
    assert ecu.poll(now_s=101.6).speed_mps == 1.0  # frames reach the controller again


@pytest.mark.parametrize("error", [OSError(105, "No buffer space available"), RuntimeError("driver bug"),
                                   can.CanError("generic")])
def test_a_failing_send_of_any_kind_never_raises_into_the_caller(buses, error):
    cfg = generic_config()
    faulty = FaultyBus(buses[0])
    act = make_actuator(cfg, faulty, FakeClock())
    faulty.fail_sends(error, count=1)  # one frame lost
    act.brake()
    assert act.health().reason == "send errors" and type(error).__name__ in act.health().last_error
    act.command(0.0, speed_mps=1.0)
    assert act.health().ok and act.stats.send_errors == 1 and faulty.failed_sends == 1


def test_bus_off_by_consecutive_failures_counts_frames():
    cfg = dataclasses.replace(generic_config(), bus_off_after_failures=3, bus_off_after_s=60.0)
    faulty = FaultyBus(ListBusStub())
    act = make_actuator(cfg, faulty, FakeClock())
    faulty.fail_sends()
    act.brake()
    act.brake()
    assert act.health().reason == "send errors"
    act.brake()
    assert act.health().reason == "bus-off" and act.stats.bus_off_events == 1


def test_stale_status_is_reported_when_telemetry_is_expected(buses):
    cfg = vesc_config(status_max_age_s=0.2)
    act_bus, ecu_bus = buses
    clock = FakeClock()
    act, ecu = make_actuator(cfg, act_bus, clock), FakeEcu(ecu_bus, cfg)
    assert act.health().ok  # just created
    clock.t += 0.25
    h = act.health()
    assert (h.ok, h.reason, h.telemetry_age_s) == (False, "stale STATUS", None)  # none arrived at all
    ecu.send_status(1.0)
    act.command(0.0, speed_mps=1.0)  # drains the STATUS, stamped with the actuator's clock
    assert act.health().ok and act.health().telemetry_age_s == 0.0 and act.telemetry.stamp_s == clock.t
    clock.t += 0.21
    assert act.health().reason == "stale STATUS" and act.health().telemetry_age_s == pytest.approx(0.21)
    assert make_actuator(vesc_config(), act_bus, clock).health(now_s=clock.t + 10.0).ok  # 0 = not expected


def test_command_and_brake_from_two_threads_keep_the_alive_counter_in_sequence(buses):
    """The runtime's control loop commands while its deadman thread brakes: every frame on the bus
    carries the previous counter + 1 (before the lock: repeats in ~1 of 6000 frames)."""
    cfg = generic_config(counter_bits=8)
    act_bus, ecu_bus = buses
    act = make_actuator(cfg, act_bus)
    n = 3000
    start = threading.Barrier(2)

    def control():
        start.wait()
        for i in range(n):
            act.command(0.01 * (i % 10), speed_mps=1.0)

    def deadman():
        start.wait()
        for _ in range(n):
            act.brake()

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: provoke the race
    try:
        threads = [threading.Thread(target=f) for f in (control, deadman)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    counters = []
    while (msg := ecu_bus.recv(timeout=0.0)) is not None:
        counters.append(msg.data[4])
    assert len(counters) == 2 * n
    steps = [(b - a) % 256 for a, b in zip(counters, counters[1:])]
    assert steps == [1] * (2 * n - 1)
    assert act.stats.frames_sent == 2 * n and act.stats.commands == n and act.stats.brakes == n


def test_faulty_bus_passes_frames_through_when_healthy(buses):
    act_bus, ecu_bus = buses
    faulty = FaultyBus(act_bus)
    faulty.send(encode_set_rpm(5, 1000))
    assert ecu_bus.recv(timeout=1.0).arbitration_id == 0x305
    ecu_bus.send(encode_status(5, 10))
    assert faulty.recv(timeout=1.0).arbitration_id == 0x905
    faulty.shutdown()  # leaves the wrapped bus alone
    act_bus.send(encode_set_rpm(5, 1))
    assert ecu_bus.recv(timeout=1.0) is not None


def test_servo_mapping_inverse():
    cfg = dataclasses.replace(vesc_config(), steer_trim_rad=0.02, invert_steering=True)
    for s in (-0.3, 0.0, 0.17):
        assert servo_to_steer(steer_to_servo(s, cfg), cfg) == pytest.approx(s)


# ---------------------------------------------------------------- generic frame


def generic_config(**kw) -> ActuatorConfig:
    g = GenericFrameConfig(arbitration_id=0x123, steer_scale=10000.0, throttle_scale=1000.0, **kw)
    return ActuatorConfig(protocol="generic", max_steer_rad=0.5, max_speed_mps=3.0, generic=g)


def test_generic_frame_layout():
    cfg = generic_config()
    codec = RawFrameCodec(cfg.generic)
    m = codec.encode(0.25, -1.5, 7)
    body = struct.pack("<hhB", 2500, -1500, 7)
    assert (m.arbitration_id, m.is_extended_id) == (0x123, False)
    assert bytes(m.data) == body + bytes((crc8(body),))
    be = RawFrameCodec(dataclasses.replace(cfg.generic, byte_order="big", dlc=8, counter_bits=4))
    m = be.encode(0.25, -1.5, 17)
    body = struct.pack(">hhB", 2500, -1500, 1)
    assert bytes(m.data) == body + bytes((crc8(body + b"\x00\x00"),)) + b"\x00\x00"
    bad = bytearray(m.data)
    bad[0] ^= 1
    with pytest.raises(GenericFrameError):
        be.decode(can.Message(arbitration_id=0x123, data=bytes(bad)))


def test_generic_actuator_and_ecu(buses):
    cfg = generic_config()
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    assert isinstance(act, GenericFrameActuator) and ecu.timeout_s == 0.2
    act.command(0.1, speed_mps=1.2)
    act.command(0.9, speed_mps=7.0)  # limited
    st = ecu.poll(now_s=5.0)
    assert st.frames_ok == 2 and st.steer_rad == pytest.approx(0.5) and st.speed_mps == pytest.approx(3.0)
    counters = [m.data[4] for m in (act.last_frames,)[0]]
    assert counters == [1]
    act.brake()
    st = ecu.poll(now_s=5.1)
    assert st.speed_mps == 0.0 and st.steer_rad == pytest.approx(0.5)
    st = ecu.poll(now_s=5.31)
    assert st.throttle_released and st.speed_mps is None


def test_generic_frame_carries_a_signed_reverse_speed(buses):
    cfg = dataclasses.replace(generic_config(), max_reverse_speed_mps=0.5)
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.0, speed_mps=-0.4)
    (msg,) = act.last_frames
    body = struct.pack("<hhB", 0, -400, 0)
    assert bytes(msg.data) == body + bytes((crc8(body),))
    assert ecu.poll(now_s=0.0).speed_mps == pytest.approx(-0.4)
    act.command(0.0, speed_mps=-2.0)  # clipped to max_reverse_speed_mps
    assert struct.unpack_from("<h", bytes(act.last_frames[0].data), 2) == (-500,)
    fwd_only = make_actuator(generic_config(), act_bus)  # max_reverse_speed_mps 0
    fwd_only.command(0.0, speed_mps=-0.4)
    assert struct.unpack_from("<h", bytes(fwd_only.last_frames[0].data), 2) == (0,)


def test_generic_ecu_rejects_bad_crc_and_repeated_counter(buses):
    cfg = generic_config()
    act_bus, ecu_bus = buses
    codec = RawFrameCodec(cfg.generic)
    ecu = FakeEcu(ecu_bus, cfg)
    good = codec.encode(0.1, 1.0, 3)
    bad = bytearray(good.data)
    bad[2] ^= 0x40
    act_bus.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(bad)))
    act_bus.send(good)
    act_bus.send(good)  # same alive counter: a stuck sender
    act_bus.send(codec.encode(0.2, 1.0, 4))
    st = ecu.poll(now_s=0.0)
    assert (st.frames_bad, st.frames_stale, st.frames_ok) == (1, 1, 2)
    assert st.steer_rad == pytest.approx(0.2)


def test_generic_accel_quantity(buses):
    cfg = generic_config(throttle_quantity="accel", brake_throttle=-3.0)
    cfg = dataclasses.replace(cfg, max_accel_mps2=2.0, max_decel_mps2=4.0)
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.0, accel_mps2=5.0)
    assert ecu.poll(now_s=0.0).accel_mps2 == pytest.approx(2.0)
    act.brake()
    assert ecu.poll(now_s=0.01).accel_mps2 == pytest.approx(-3.0)
    with pytest.raises(ValueError):
        act.command(0.0, speed_mps=1.0)


DBC = """VERSION ""

NS_ :

BS_:

BU_: HOST MCU

BO_ 291 DriveCmd: 8 HOST
 SG_ steer : 0|16@1- (0.001,0) [-0.6|0.6] "rad" MCU
 SG_ throttle : 16|16@1- (0.01,0) [-5|5] "m/s" MCU
 SG_ alive_counter : 32|4@1+ (1,0) [0|15] "" MCU
 SG_ mode : 36|4@1+ (1,0) [0|15] "" MCU
 SG_ crc : 56|8@1+ (1,0) [0|255] "" MCU
"""


def test_dbc_described_frame(buses, tmp_path):
    pytest.importorskip("cantools")
    path = tmp_path / "drive.dbc"
    path.write_text(DBC)
    g = GenericFrameConfig(dbc_path=str(path), dbc_message="DriveCmd")
    cfg = ActuatorConfig(protocol="generic", max_steer_rad=0.5, max_speed_mps=3.0, generic=g)
    act_bus, ecu_bus = buses
    act, ecu = make_actuator(cfg, act_bus), FakeEcu(ecu_bus, cfg)
    act.command(0.123, speed_mps=1.5)
    (msg,) = act.last_frames
    assert msg.arbitration_id == 291 and len(msg.data) == 8
    raw = bytes(msg.data)
    assert struct.unpack_from("<hh", raw, 0) == (123, 150) and raw[4] & 0x0F == 0
    assert raw[7] == crc8(raw[:7])
    st = ecu.poll(now_s=0.0)
    assert st.frames_ok == 1 and st.steer_rad == pytest.approx(0.123) and st.speed_mps == pytest.approx(1.5)
    for _ in range(16):
        act.command(0.0, speed_mps=0.5)
    st = ecu.poll(now_s=0.01)
    assert st.frames_ok == 17 and st.frames_stale == 0  # the 4-bit counter wrapped and kept advancing


def test_config_fields_carry_ranges():
    for cls in (ActuatorConfig, VescConfig, GenericFrameConfig):
        for f in dataclasses.fields(cls):
            if f.type in ("int", "float"):
                assert "range" in f.metadata, f"{cls.__name__}.{f.name}"


def test_missing_cantools_names_the_extra(monkeypatch, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "cantools", None)  # makes `import cantools` raise ImportError
    cfg = ActuatorConfig(protocol="generic", generic=GenericFrameConfig(dbc_path=str(tmp_path / "x.dbc")))
    with pytest.raises(ImportError, match=r"pip install cfu-onboard\[dbc\]"):
        make_actuator(cfg, ListBusStub())


class ListBusStub(can.BusABC):
    def __init__(self):
        super().__init__(channel="stub")
        self._is_shutdown = True  # nothing to release

    def _recv_internal(self, timeout):
        return None, False

    def send(self, msg, timeout=None):
        pass


# ---------------------------------------------------------------- resend (the deadman thread's refresh)


def _drain(bus) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout=0.0)) is not None:
        out.append(m)
    return out


def test_vesc_resend_sends_the_last_frame_set_again_command_or_brake(buses):
    act_bus, ecu_bus = buses
    act = make_actuator(vesc_config(), act_bus)
    act.resend()  # nothing sent yet: nothing to repeat
    assert _drain(ecu_bus) == [] and act.stats.resends == 0
    act.command(0.1, speed_mps=1.0)
    first = [(m.arbitration_id, bytes(m.data)) for m in _drain(ecu_bus)]
    act.resend()
    assert [(m.arbitration_id, bytes(m.data)) for m in _drain(ecu_bus)] == first and act.stats.resends == 1
    act.brake()
    brake = [(m.arbitration_id, bytes(m.data)) for m in _drain(ecu_bus)]
    act.resend()
    again = [(m.arbitration_id, bytes(m.data)) for m in _drain(ecu_bus)]
    assert again == brake and decode_command(ecu_bus_msg(again[0])).command == VescCommand.SET_CURRENT_BRAKE
    assert act.stats.commands == 1 and act.stats.brakes == 1  # a resend is neither
    act.close()
    _drain(ecu_bus)
    act.resend()  # closed: silent
    assert _drain(ecu_bus) == []


def ecu_bus_msg(frame) -> can.Message:
    return can.Message(arbitration_id=frame[0], is_extended_id=True, data=frame[1])


def test_generic_resend_repeats_the_values_with_the_next_alive_counter(buses):
    cfg = generic_config(require_counter_change=True)
    act_bus, ecu_bus = buses
    act = make_actuator(cfg, act_bus)
    codec = RawFrameCodec(cfg.generic)
    act.command(0.2, speed_mps=1.5)
    act.resend()
    act.resend()
    sent = [codec.decode(m) for m in _drain(ecu_bus)]
    assert [c.counter for c in sent] == [0, 1, 2]
    assert all(c.steer_rad == pytest.approx(0.2) and c.throttle == pytest.approx(1.5) for c in sent)


def test_resends_every_20_ms_keep_a_short_vesc_timeout_fed_and_it_brakes_once_they_stop(buses):
    """The robot's VESC settings: a 0.1 s timeout, 20 A timeout brake current; frames from the loop
    every 0.1 s and resends between them; then nothing (the process died)."""
    act_bus, ecu_bus = buses
    cfg = vesc_config(timeout_brake_current_a=20.0)
    t = [0.0]
    act = make_actuator(cfg, act_bus, clock=lambda: t[0])
    ecu = FakeEcu(ecu_bus, dataclasses.replace(cfg, vesc=dataclasses.replace(cfg.vesc, timeout_s=0.1)), clock=lambda: t[0])
    released = []
    for i in range(100):  # 10 ms steps for 1 s
        t[0] = i * 0.01
        if i % 10 == 0:
            act.command(0.0, speed_mps=1.0)
        elif i % 2 == 0:
            act.resend()
        released.append(ecu.poll(t[0]).throttle_released)
    assert not any(released) and ecu.state.speed_mps == pytest.approx(1.0)
    last = ecu.state.last_frame_s
    while not ecu.poll(t[0]).throttle_released:
        t[0] += 0.01
    assert 0.1 < t[0] - last <= 0.11 + 1e-9  # the first check strictly after the timeout from the last frame
    assert ecu.state.braking and ecu.state.brake_current_a == 20.0
