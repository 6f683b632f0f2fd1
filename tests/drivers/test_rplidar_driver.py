"""RPLidarS2 against the fake S2: over a real pseudo-terminal (pyserial on the slave side), and in
virtual time over an in-memory pipe (:class:`MemoryTransport` + :class:`VirtualClock`).

The pty tests assert nothing that depends on the machine's speed (no exact request or restart
counts); their real-time limits only stop a hung test. Everything that counts requests, restarts or
timeouts, or measures a duration, runs in virtual time: deterministic on any machine.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import time

import numpy as np
import pytest
import serial

from drivers._util import VirtualClock
from drivers.rplidar import (
    FakeS2,
    FakeS2Device,
    LidarScan,
    MemoryTransport,
    RPLidarConfig,
    RPLidarError,
    RPLidarS2,
)
from drivers.rplidar.protocol import (
    Command,
    ConfType,
    DeviceInfo,
    Request,
    encode_dense_capsules,
    encode_express_scan_request,
    encode_lidar_conf_request,
    encode_motor_speed_request,
    encode_request,
)
from drivers.rplidar.scan import angular_coverage_deg
from drivers.serial_pty import open_raw_pty

N = 3200
HANG_S = 20.0  # only to stop a hung test


def world(n: int = N) -> np.ndarray:
    """Ranges (m) at CCW angles 2*pi*i/n: a distinct value per angle, a few no-returns."""
    i = np.arange(n)
    r = 1.0 + 3.0 * i / n
    r[::97] = np.inf
    return r


def expected_ranges(n: int = N) -> np.ndarray:
    r = world(n)
    return np.where(np.isfinite(r), np.round(r * 1000.0) / 1000.0, np.inf)


def fast_config(port: str, **kw) -> RPLidarConfig:
    """Short waits for the pty tests; the stream timeouts stay generous, so that a slow machine does not
    restart the lidar (no pty test depends on it not restarting, though)."""
    base = dict(port=port, stop_settle_s=0.01, reconnect_delay_s=0.05, read_timeout_s=2.0,
                start_timeout_s=3.0, command_timeout_s=2.0, reset_wait_s=0.05)
    base.update(kw)
    return RPLidarConfig(**base)


async def collect(lidar: RPLidarS2, n: int, timeout_s: float = HANG_S) -> list[LidarScan]:
    async def run():
        out = []
        async for scan in lidar.scans():
            out.append(scan)
            if len(out) == n:
                return out
        return out

    return await asyncio.wait_for(run(), timeout_s)


async def wait_until(pred, timeout_s: float = HANG_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached before the hang guard")
        await asyncio.sleep(0.01)


def check_scan_against_world(scan: LidarScan, n: int = N, angle_tol_rad: float = 2e-6) -> None:
    """Every point of the scan is a point of the world: right angle, right range."""
    assert scan.angles_rad.dtype == np.float32 and scan.ranges_m.dtype == np.float32
    assert np.all(np.diff(scan.angles_rad) > 0)
    assert np.all((scan.angles_rad >= 0) & (scan.angles_rad < 2 * math.pi))
    idx = np.rint(scan.angles_rad.astype(np.float64) * n / (2 * math.pi)).astype(int) % n
    np.testing.assert_allclose(scan.angles_rad, (2 * math.pi * idx / n), atol=angle_tol_rad)
    exp = expected_ranges(n)[idx]
    assert np.array_equal(np.isinf(scan.ranges_m), np.isinf(exp))
    fin = np.isfinite(exp)
    np.testing.assert_allclose(scan.ranges_m[fin], exp[fin], atol=1e-6)


def test_startup_sequence_full_scans_and_clean_stop(tmp_path):
    link = str(tmp_path / "rplidar")

    async def main():
        with FakeS2(world, link_path=link) as fake:
            lidar = RPLidarS2(fast_config(link))
            await lidar.start()
            assert lidar.info is not None and lidar.info.is_s2 and lidar.info.model == 0x71
            assert lidar.health is not None and lidar.health.ok
            assert [m.name for m in lidar.modes] == ["Standard", "DenseBoost"]
            assert lidar.mode is not None and lidar.mode.name == "DenseBoost"
            assert lidar.mode.us_per_sample == pytest.approx(31.25)
            scans = await collect(lidar, 3)
            startup = fake.requests
            await lidar.stop()
            await lidar.stop()  # idempotent
            await wait_until(lambda: fake.motor_rpm == 0)  # the fake thread has read the last bytes
            return scans, startup, fake.requests, fake.motor_rpm, fake.scanning, lidar

    scans, startup, reqs, rpm, scanning, lidar = asyncio.run(main())
    cmds = [r.command for r in startup]
    assert cmds[:4] == [Command.STOP, Command.GET_INFO, Command.GET_HEALTH, Command.GET_SAMPLERATE]
    assert Request(Command.HQ_MOTOR_SPEED_CTRL, (600).to_bytes(2, "little")) in startup
    express = [r for r in startup if r.command == Command.EXPRESS_SCAN]
    assert express[0].encode() == encode_express_scan_request(1)  # DenseBoost's id
    assert cmds.index(Command.HQ_MOTOR_SPEED_CTRL) < cmds.index(Command.EXPRESS_SCAN)
    # clean stop: STOP, then motor idle
    assert reqs[-2:] == [Request(Command.STOP), Request(Command.HQ_MOTOR_SPEED_CTRL, b"\x00\x00")]
    assert rpm == 0 and scanning is None
    for s in scans:
        assert len(s) == N
        check_scan_against_world(s)
        assert 0 < s.duration_s < 1.0
    assert [s.sequence for s in scans] == [0, 1, 2]
    assert all(b.stamp_s > a.stamp_s for a, b in zip(scans, scans[1:]))
    st = lidar.stats
    assert st.scans >= 3 and st.checksum_errors == 0 and st.capsules >= 3 * 80
    assert st.revolutions_rejected == {}
    assert lidar.state == "stopped" and not lidar.connected


def test_async_with_stops_on_exception(tmp_path):
    link = str(tmp_path / "rplidar")

    async def main():
        with FakeS2(world, link_path=link) as fake:
            with pytest.raises(RuntimeError, match="consumer failed"):
                async with RPLidarS2(fast_config(link)) as lidar:
                    await collect(lidar, 1)
                    raise RuntimeError("consumer failed")
            await wait_until(lambda: fake.motor_rpm == 0)
            return fake.requests

    reqs = asyncio.run(main())
    assert reqs[-2:] == [Request(Command.STOP), Request(Command.HQ_MOTOR_SPEED_CTRL, b"\x00\x00")]


def test_consumer_cancellation_then_stop(tmp_path):
    link = str(tmp_path / "rplidar")

    async def main():
        with FakeS2(world, link_path=link) as fake:
            lidar = RPLidarS2(fast_config(link))
            await lidar.start()
            consumer = asyncio.ensure_future(collect(lidar, 1000))
            await wait_until(lambda: lidar.latest is not None)
            consumer.cancel()
            with pytest.raises(asyncio.CancelledError):
                await consumer
            assert lidar.state == "scanning"  # a consumer leaving does not stop the lidar
            ends = asyncio.ensure_future(collect(lidar, 1000))
            await asyncio.sleep(0)
            await lidar.stop()
            remaining = await asyncio.wait_for(ends, HANG_S)  # the iterator ends after stop()
            await wait_until(lambda: fake.motor_rpm == 0)
            return remaining

    assert isinstance(asyncio.run(main()), list)


def test_no_device_raises_a_clear_error(tmp_path):
    missing = str(tmp_path / "nothing-here")
    with pytest.raises(RPLidarError, match="nothing-here"):
        asyncio.run(RPLidarS2(fast_config(missing)).start())


def test_silent_device_raises(tmp_path):
    master, slave, path = open_raw_pty()  # a serial port where nothing answers
    try:
        with pytest.raises(RPLidarError, match="did not start"):
            asyncio.run(RPLidarS2(fast_config(path, command_timeout_s=0.2)).start())
    finally:
        os.close(master)
        os.close(slave)


def test_configured_standard_mode_uses_plain_scan(tmp_path):
    link = str(tmp_path / "rplidar")

    async def main():
        with FakeS2(world, link_path=link) as fake:
            async with RPLidarS2(fast_config(link, scan_mode="standard")) as lidar:
                scans = await collect(lidar, 2)
                return scans, fake.commands(), lidar.mode, lidar.stats

    scans, cmds, mode, stats = asyncio.run(main())
    assert mode.name == "Standard" and Command.SCAN in cmds and Command.EXPRESS_SCAN not in cmds
    for s in scans:
        assert len(s) == N // 2
        check_scan_against_world(s, angle_tol_rad=math.radians(1 / 128))  # nodes carry q6 angles
    assert stats.nodes > 0 and stats.capsules == 0


def test_unknown_mode_name_lists_the_device_modes(tmp_path):
    link = str(tmp_path / "rplidar")
    with FakeS2(world, link_path=link):
        with pytest.raises(RPLidarError, match="DenseBoost"):
            asyncio.run(RPLidarS2(fast_config(link, scan_mode="Nope")).start())


def test_not_an_s2_is_refused_when_required(tmp_path):
    link = str(tmp_path / "rplidar")
    info = DeviceInfo(0x61, 1, 29, 7, "00" * 16)
    with FakeS2(world, link_path=link, info=info):
        with pytest.raises(RPLidarError, match="not an RPLIDAR S2"):
            asyncio.run(RPLidarS2(fast_config(link, require_s2=True)).start())


def test_persistent_health_error_refuses_to_start(tmp_path):
    link = str(tmp_path / "rplidar")
    with FakeS2(world, link_path=link) as fake:
        fake.set_health(2, 0x1234, sticky=True)
        with pytest.raises(RPLidarError, match="0x1234"):
            asyncio.run(RPLidarS2(fast_config(link)).start())


def test_stalled_stream_times_out_and_restarts(tmp_path):
    link = str(tmp_path / "rplidar")

    async def main():
        with FakeS2(world, link_path=link) as fake:
            async with RPLidarS2(fast_config(link, read_timeout_s=0.3)) as lidar:  # the stall outlasts it
                await collect(lidar, 1)
                fake.stall(1.0)
                await wait_until(lambda: lidar.stats.timeouts >= 1)
                scans = await collect(lidar, 2)
                return scans, lidar.stats, fake.commands()

    scans, stats, cmds = asyncio.run(main())
    assert stats.timeouts >= 1 and stats.reconnects >= 1
    assert cmds.count(Command.GET_INFO) >= 2  # the start-up sequence ran again
    for s in scans:
        check_scan_against_world(s)


def test_disconnect_and_reconnect_at_the_same_path(tmp_path):
    link = str(tmp_path / "rplidar")

    async def main():
        with FakeS2(world, link_path=link) as fake:
            async with RPLidarS2(fast_config(link)) as lidar:
                first = await collect(lidar, 1)
                old_slave = fake.slave_path
                fake.disconnect()
                await wait_until(lambda: lidar.state == "reconnecting")
                assert not os.path.exists(link)  # noqa: ASYNC240 (one stat in a test)
                await wait_until(lambda: lidar.stats.start_failures >= 2)  # failed attempts while unplugged
                fake.reconnect()
                after = await collect(lidar, 2)
                return first, after, lidar.stats, fake.commands(), old_slave, fake.slave_path

    first, after, stats, cmds, old, new = asyncio.run(main())
    assert stats.disconnects >= 1 and stats.reconnects >= 1 and stats.start_failures >= 2  # exact: virtual time
    assert Command.EXPRESS_SCAN in cmds and cmds[0] == Command.STOP  # the new pty got a full start-up
    assert after[0].sequence > first[0].sequence and after[0].stamp_s > first[0].stamp_s
    for s in after:
        check_scan_against_world(s)


def test_fake_answers_raw_bytes_over_pyserial(tmp_path):
    """The fake on its own, driven by hand-written bytes: GET_INFO and a dense scan start."""
    with FakeS2(world) as fake:
        ser = serial.Serial(fake.port_name, 1_000_000, timeout=0)
        try:
            ser.write(bytes.fromhex("A550"))
            got = b""
            deadline = time.monotonic() + HANG_S
            while len(got) < 27 and time.monotonic() < deadline:
                got += ser.read(64)
                time.sleep(0.005)
            assert got[:7] == bytes.fromhex("A55A1400000004") and got[7] == 0x71
            ser.write(encode_express_scan_request(1))
            got = b""
            while len(got) < 7 + 84 and time.monotonic() < deadline:
                got += ser.read(4096)
                time.sleep(0.005)
            assert got[:7] == bytes.fromhex("A55A5400004085")
            assert got[7] & 0xF0 == 0xA0 and got[8] & 0xF0 == 0x50
            assert got[10] & 0x80  # S bit on the first capsule after the start
            ser.write(bytes.fromhex("A525"))
        finally:
            ser.close()


def test_config_fields_carry_ranges():
    for f in dataclasses.fields(RPLidarConfig):
        if f.type in ("int", "float"):
            assert "range" in f.metadata, f.name


def test_sync_close_sends_stop_and_motor_idle(tmp_path):
    link = str(tmp_path / "rplidar")

    async def main():
        with FakeS2(world, link_path=link) as fake:
            lidar = RPLidarS2(fast_config(link))
            await lidar.start()
            await collect(lidar, 1)
            lidar.close()  # e.g. from an atexit hook
            await wait_until(lambda: fake.motor_rpm == 0)
            await lidar.stop()  # ends the background task; nothing left to send
            return fake.requests, lidar.state

    reqs, state = asyncio.run(main())
    assert reqs[-2:] == [Request(Command.STOP), Request(Command.HQ_MOTOR_SPEED_CTRL, b"\x00\x00")]
    assert state == "stopped"


# ================================================================== virtual time
# FakeS2Device <- MemoryTransport -> RPLidarS2, all on one VirtualClock, with the production timeouts.


def virtual_lidar(config: RPLidarConfig | None = None, **device_kw) -> tuple[VirtualClock, FakeS2Device, RPLidarS2]:
    clock = VirtualClock()
    device = FakeS2Device(device_kw.pop("ranges_provider", world), clock=clock, **device_kw)
    lidar = RPLidarS2(config or RPLidarConfig(port="memory"),
                      transport_factory=lambda cfg: MemoryTransport.connect(device, clock.sleep),
                      clock=clock, sleep=clock.sleep)
    return clock, device, lidar


class ScanLog:
    """Every scan the lidar publishes, as it is published (a background consumer)."""

    def __init__(self, lidar: RPLidarS2):
        self.scans: list[LidarScan] = []
        self._task = asyncio.ensure_future(self._consume(lidar))

    async def _consume(self, lidar: RPLidarS2) -> None:
        async for scan in lidar.scans():
            self.scans.append(scan)

    def close(self) -> None:
        self._task.cancel()


def startup_requests(mode_count: int = 2, motor_rpm: int = 600, mode_id: int = 1) -> list[bytes]:
    """The request bytes of one clean start-up, per the module docstring of the driver."""
    per_mode = (ConfType.SCAN_MODE_NAME, ConfType.SCAN_MODE_US_PER_SAMPLE, ConfType.SCAN_MODE_MAX_DISTANCE,
                ConfType.SCAN_MODE_ANS_TYPE)
    return ([encode_request(Command.STOP), encode_request(Command.GET_INFO), encode_request(Command.GET_HEALTH),
             encode_request(Command.GET_SAMPLERATE), encode_lidar_conf_request(ConfType.SCAN_MODE_COUNT)]
            + [encode_lidar_conf_request(t, m) for m in range(mode_count) for t in per_mode]
            + [encode_lidar_conf_request(ConfType.SCAN_MODE_TYPICAL), encode_motor_speed_request(motor_rpm),
               encode_express_scan_request(mode_id)])


def test_virtual_time_startup_sends_exactly_the_documented_requests():
    async def main():
        clock, device, lidar = virtual_lidar()
        await clock.run(lidar.start())
        startup = [r.encode() for r in device.requests]
        scans = await clock.run(collect(lidar, 3))
        await lidar.stop()
        await lidar.stop()  # idempotent
        return startup, scans, device, lidar

    startup, scans, device, lidar = asyncio.run(main())
    assert startup == startup_requests()
    assert [r.encode() for r in device.requests[-2:]] == [encode_request(Command.STOP), encode_motor_speed_request(0)]
    assert device.motor_rpm == 0 and device.scanning is None
    assert [len(s) for s in scans] == [N] * 3 and [s.sequence for s in scans] == [0, 1, 2]
    for s in scans:
        check_scan_against_world(s)
    # 10 Hz in virtual time: each revolution lasts (N - 1) samples of 31.25 us, and they follow each other
    assert all(s.duration_s == pytest.approx((N - 1) * 31.25e-6, abs=1e-9) for s in scans)
    assert np.diff([s.stamp_s for s in scans]) == pytest.approx([0.1, 0.1], abs=1e-9)
    st = lidar.stats
    assert (st.timeouts, st.reconnects, st.start_failures, st.revolutions_rejected) == (0, 0, 0, {})


def test_virtual_time_health_error_sends_reset_and_recovers():
    async def main():
        clock, device, lidar = virtual_lidar()
        device.set_health(2, 0x1234)
        await clock.run(lidar.start())
        scans = await clock.run(collect(lidar, 1))
        await lidar.stop()
        return scans, device.commands(), lidar

    scans, cmds, lidar = asyncio.run(main())
    assert cmds.count(Command.RESET) == 1 and cmds.count(Command.GET_HEALTH) == 2
    assert cmds.index(Command.RESET) < cmds.index(Command.GET_SAMPLERATE)
    assert lidar.health.ok and len(scans[0]) == N and lidar.stats.start_failures == 0


def test_virtual_time_health_warning_is_reported_once_and_scanning_continues():
    async def main():
        clock, device, lidar = virtual_lidar()
        device.set_health(1, 7)
        await clock.run(lidar.start())
        await clock.run(collect(lidar, 5))
        await lidar.stop()
        return lidar.health, lidar.stats

    health, stats = asyncio.run(main())
    assert (health.status, health.error_code) == (1, 7)
    assert stats.health_warnings == 1 and stats.reconnects == 0


def test_virtual_time_corrupted_dropped_and_junk_bytes_never_yield_bad_points():
    async def main():
        clock, device, lidar = virtual_lidar(seed=3)
        await clock.run(lidar.start())
        await clock.run(collect(lidar, 1))
        scans = []
        for fault in range(6):
            if fault % 3 == 0:
                device.corrupt_next(3)
            elif fault % 3 == 1:
                device.drop_next(7)
            else:
                device.inject(bytes(range(0xA0, 0xB0)) + b"\x5a\x55" * 20)
            scans += await clock.run(collect(lidar, 2))
        await lidar.stop()
        return scans, lidar.stats, lidar.state

    scans, stats, state = asyncio.run(main())
    assert stats.reconnects == 0 and stats.timeouts == 0  # faults are absorbed, not a restart
    assert stats.checksum_errors + stats.sync_errors >= 6 and stats.resyncs >= 6
    assert min(len(s) for s in scans) < N  # damaged revolutions lost a few capsules...
    for s in scans:
        check_scan_against_world(s)  # ...but carry no wrong point
    assert np.all(np.diff([s.stamp_s for s in scans]) < 0.15)  # and none was lost


def test_virtual_time_unplugged_lidar_retries_every_reconnect_delay_then_recovers():
    async def main():
        clock, device, lidar = virtual_lidar()
        await clock.run(lidar.start())
        first = await clock.run(collect(lidar, 1))
        device.disconnect()
        await clock.run_until(lambda: lidar.state == "reconnecting", 1.0)
        await clock.advance(2.5)  # reconnect_delay_s = 1.0: two attempts, both failing
        failures = lidar.stats.start_failures
        device.reconnect()
        n_before = len(device.requests)
        after = await clock.run(collect(lidar, 2))
        await lidar.stop()
        return first, after, failures, lidar.stats, device.requests[n_before:]

    first, after, failures, stats, reqs = asyncio.run(main())
    assert failures == 2
    assert (stats.disconnects, stats.reconnects, stats.start_failures, stats.timeouts) == (1, 1, 2, 0)
    assert [r.encode() for r in reqs[: len(startup_requests())]] == startup_requests()  # a full start-up
    assert after[0].sequence == first[0].sequence + 1 and after[0].stamp_s > first[0].stamp_s
    for s in after:
        check_scan_against_world(s)


def test_virtual_time_stalled_stream_times_out_after_read_timeout_and_restarts():
    cfg = RPLidarConfig(port="memory", read_timeout_s=0.5)

    async def main():
        clock, device, lidar = virtual_lidar(cfg)
        await clock.run(lidar.start())
        await clock.run(collect(lidar, 2))
        device.stall(2.0)
        await clock.run_until(lambda: lidar.stats.timeouts >= 1, 5.0)
        silent_s = clock() - lidar.latest.stamp_s
        after = await clock.run(collect(lidar, 2))
        await lidar.stop()
        return silent_s, after, lidar.stats, device.commands()

    silent_s, after, stats, cmds = asyncio.run(main())
    # the timeout fires right after read_timeout_s without a complete revolution (the last one was
    # published at most one read interval and one capsule after its last point)
    assert 0.5 < silent_s <= 0.5 + 2 * RPLidarConfig().read_interval_s + 40 * 31.25e-6
    assert (stats.timeouts, stats.reconnects) == (1, 1) and cmds.count(Command.GET_INFO) == 2
    for s in after:
        check_scan_against_world(s)


def test_virtual_time_frozen_motor_never_publishes_and_trips_the_stream_timeout():
    """The motor stops, capsules keep flowing with start angles stuck in a 20 deg sector: nothing is
    published, the stream watchdog restarts the lidar after read_timeout_s, scans return with the motor."""

    async def main():
        clock, device, lidar = virtual_lidar()
        await clock.run(lidar.start())
        await clock.run(collect(lidar, 2))
        published = lidar.stats.scans
        log = ScanLog(lidar)
        device.freeze_motor(sector_deg=20.0)
        took_s = await clock.run_until(lambda: lidar.stats.timeouts >= 1, 5.0)
        frozen_stats = lidar.stats
        await clock.advance(3.0)  # restarted, still frozen: still nothing
        during = list(log.scans)
        device.freeze_motor(False)
        await clock.run_until(lambda: len(log.scans) >= 2, 10.0)
        log.close()
        await lidar.stop()
        return published, took_s, frozen_stats, during, log.scans

    published, took_s, st, during, after = asyncio.run(main())
    assert during == [] and st.scans == published
    assert took_s <= RPLidarConfig().read_timeout_s + RPLidarConfig().read_interval_s
    assert st.pairs_rejected_step + st.pairs_rejected_backward + st.pairs_discarded > 100  # counted, not silent
    for s in after:
        check_scan_against_world(s)


def test_virtual_time_one_backward_angle_step_does_not_split_a_revolution():
    async def main():
        clock, device, lidar = virtual_lidar()
        await clock.run(lidar.start())
        await clock.run(collect(lidar, 1))
        log = ScanLog(lidar)
        await clock.advance(0.05)  # mid-revolution
        device.step_back_next(9.0)
        await clock.advance(0.5)
        log.close()
        await lidar.stop()
        return log.scans, lidar.stats

    scans, st = asyncio.run(main())
    assert len(scans) == 5 and [s.sequence for s in scans] == list(range(scans[0].sequence, scans[0].sequence + 5))
    sizes = sorted(len(s) for s in scans)
    assert sizes == [N - 2 * 40] + [N] * 4  # the misread capsule and its predecessor lost, nothing split
    for s in scans:
        check_scan_against_world(s)
    assert st.revolutions_rejected == {} and st.pairs_discarded + st.pairs_rejected_step == 2


def _dense_capsule(start_q6: int, dist_mm: int = 1234) -> bytes:
    return encode_dense_capsules(np.array([start_q6]), np.full((1, 40), dist_mm), np.array([False]))


def test_virtual_time_capsule_with_start_angle_beyond_360_is_rejected_and_counted():
    async def main():
        clock, device, lidar = virtual_lidar()
        await clock.run(lidar.start())
        await clock.run(collect(lidar, 1))
        log = ScanLog(lidar)
        await clock.advance(0.05)
        device.inject(_dense_capsule(361 * 64))  # well framed, checksum right, angle impossible
        await clock.advance(0.3)
        log.close()
        await lidar.stop()
        return log.scans, lidar.stats

    scans, st = asyncio.run(main())
    assert st.capsules_rejected_start_angle == 1 and st.checksum_errors == 0
    assert len(scans) == 3 and min(len(s) for s in scans) >= N - 40
    for s in scans:
        check_scan_against_world(s)  # no point at 1 deg with 1.234 m


@pytest.mark.parametrize("byte_error_rate", [0.01, 0.03])
def test_virtual_time_corrupted_link_publishes_no_partial_scan_and_times_out(byte_error_rate):
    """At 1 % and 3 % corrupted bytes most capsules fail their checksum: no revolution is complete, so
    none is published (a missing sector must not read as free space) and the watchdog restarts."""

    async def main():
        clock, device, lidar = virtual_lidar(seed=11)
        await clock.run(lidar.start())
        await clock.run(collect(lidar, 1))
        log = ScanLog(lidar)
        device.set_byte_error_rate(byte_error_rate)
        await clock.advance(3.0)
        during = list(log.scans)
        stats = lidar.stats
        device.set_byte_error_rate(0.0)
        await clock.run_until(lambda: len(log.scans) > len(during), 15.0)
        log.close()
        await lidar.stop()
        return during, stats, log.scans[len(during):]

    during, st, after = asyncio.run(main())
    cfg = RPLidarConfig()
    for s in during:
        assert angular_coverage_deg(np.degrees(s.angles_rad.astype(np.float64)), 0.45) >= cfg.min_coverage_deg
    assert st.timeouts >= 1 and st.checksum_errors > 0
    for s in after:
        check_scan_against_world(s)
