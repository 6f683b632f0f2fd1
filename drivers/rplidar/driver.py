"""Asyncio driver for the RPLIDAR S2 over pyserial (1,000,000 baud, 8N1).

Start-up (:meth:`RPLidarS2.start`): open the port, STOP (a running scan would mix bytes into the
replies) and flush, GET_INFO, GET_HEALTH (on ERROR: RESET, wait, check again), GET_SAMPLERATE,
GET_LIDAR_CONF scan-mode enumeration (count, then name / us per sample / max distance / answer type
per mode, and the typical mode), HQ_MOTOR_SPEED_CTRL ``motor_rpm``, then the scan: EXPRESS_SCAN with
the mode id for dense modes (answer 0x85), plain SCAN for standard modes (0x81). Mode ids are never
hard-coded; ``RPLidarConfig.scan_mode`` names a mode, ``None`` takes the device's typical mode.

Streaming: a background task reads what the port has every ``read_interval_s`` (woken early when the
stream was idle), decodes it (:mod:`drivers.rplidar.capsules`), cuts revolutions
(:mod:`drivers.rplidar.scan`) and publishes :class:`LidarScan` objects: CCW (REP-103) angles in the
sensor frame, ``angle_ccw = (2*pi - angle_cw) mod 2*pi``. Only complete, plausible revolutions are
published: a revolution starts where the angle wraps near 0 deg (a backward step elsewhere is a misread
capsule, dropped and counted), and it must cover ``min_coverage_deg`` with a point count within
``[min_points_fraction, max_points_fraction]`` of the expected ``sample rate / (motor_rpm / 60)``, with
at most ``max_implausible_steps`` implausible angle steps. Rejections are counted per reason in
:attr:`RPLidarStats.revolutions_rejected` and logged (rate-limited).

Health: the S2 cannot answer GET_HEALTH while it scans, so health is read at every (re)start; while
scanning, the stream itself is watched: no complete revolution published for ``read_timeout_s``
(``start_timeout_s`` right after a scan starts) counts a timeout and restarts the device. Data that
keeps flowing without forming a revolution (a stopped motor, a garbled link) therefore times out too.

I/O and time go through two seams: a :class:`~drivers.rplidar.transport.LidarTransport` made by
``transport_factory(config)`` at each (re)connection (default: pyserial on ``config.port``), and
``clock()`` / ``await sleep(s)`` (default ``time.monotonic`` / ``asyncio.sleep``). With a
:class:`~drivers.rplidar.transport.MemoryTransport` to a :class:`~drivers.rplidar.fake.FakeS2Device`
and a :class:`drivers._util.VirtualClock`, the whole state machine runs in virtual time.

Failures: a read error / EOF (device unplugged), a timeout or a failed start-up closes the port
(sending STOP and motor idle, best effort) and reconnects to ``port`` every ``reconnect_delay_s``
until it answers again, forever, until :meth:`RPLidarS2.stop`. With a udev rule the stable name
(``/dev/rplidar``) re-appears when the adapter is plugged back in. Only the *first* start raises
(:class:`RPLidarError`) when there is no device.

Stop (:meth:`RPLidarS2.stop`, ``async with`` exit, task cancellation, any crash of the task): STOP,
HQ_MOTOR_SPEED_CTRL 0 (motor idle), close. Idempotent.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from typing import Optional, Union

from .._util import Fanout, RateLimitedLogger
from .capsules import DENSE_POINTS_PER_CAPSULE, DenseCapsuleDecoder, StandardNodeDecoder
from .protocol import (
    AnswerType,
    Command,
    ConfType,
    DeviceHealth,
    DeviceInfo,
    HealthStatus,
    ProtocolError,
    ResponseDescriptor,
    SampleRate,
    ScanMode,
    SendMode,
    decode_lidar_conf_payload,
    encode_express_scan_request,
    encode_lidar_conf_request,
    encode_motor_speed_request,
    encode_request,
)
from .scan import LidarScan, Revolution, RevolutionAssembler, RevolutionLimits, scan_from_revolution
from .transport import LidarTransport, SerialTransport

__all__ = ["RPLidarConfig", "RPLidarS2", "RPLidarError", "RPLidarStats", "make_decoder"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RPLidarConfig:
    """RPLIDAR S2 driver configuration (SI units; times in seconds).

    Attributes:
        port: serial device; a udev rule for the CP2102 bridge (10c4:ea60) gives ``/dev/rplidar``.
        baudrate: 1,000,000 for the S2.
        scan_mode: a mode *name* as the device enumerates it (case-insensitive, e.g. "DenseBoost");
            ``None`` = the device's typical mode.
        motor_rpm: HQ_MOTOR_SPEED_CTRL value; 600 rpm = 10 Hz revolutions.
        max_range_m / min_range_m: ranges outside become ``inf`` (no return) in a :class:`LidarScan`.
        reconnect_delay_s: wait between reconnection attempts.
        read_timeout_s: no complete revolution published for this long while scanning -> restart
            (stream health).
        start_timeout_s: the same right after a scan starts (the motor spins up).
        command_timeout_s: wait for each start-up reply.
        stop_settle_s: after STOP, wait this long, then flush the input.
        reset_wait_s: after RESET (health ERROR), wait this long (libraries wait ~0.5 s).
        read_interval_s: pacing of reads while streaming: wake-ups (CPU) against latency. Each read
            takes what arrived meanwhile (~670 bytes per 10 ms at 32 kHz); keep it well below the 60 ms
            that fill the kernel's 4 KiB tty buffer, past which a USB adapter drops bytes.
        max_gap_s: a revolution with a gap this long between two points is dropped.
        scan_queue_size: scans buffered per :meth:`RPLidarS2.scans` consumer (oldest dropped).
        write_timeout_s: pyserial write timeout (a stuck port must not block the event loop).
        require_s2: refuse a device whose GET_INFO model is not an S2 (``model >> 4 == 7``); else warn.
        reset_on_health_error: send RESET once when GET_HEALTH reports ERROR.
        min_coverage_deg: a revolution must cover this much of the circle (missing sectors never read
            as free space).
        min_points_fraction / max_points_fraction: bounds on a revolution's point count as fractions
            of the expected count, ``1 / (sample period * motor_rpm / 60)`` (3200 at 32 kHz, 600 rpm).
        max_implausible_steps: a revolution with more capsule pairs dropped for implausible angle
            steps is rejected.
        max_step_deviation: a dense capsule pair whose start-angle step differs from the nominal
            ``360 * 40 * sample period * motor_rpm / 60`` deg (4.5 deg) by more than this fraction is
            dropped [unverified on hardware: raise it if ``pairs_rejected_step`` grows on a healthy S2].
        wrap_window_deg: a new revolution starts only where the angle wraps from at least
            ``360 - wrap_window_deg`` to at most ``wrap_window_deg``.
    """

    port: str = "/dev/rplidar"
    baudrate: int = field(default=1_000_000, metadata={"range": (9600, 4_000_000)})
    scan_mode: Optional[str] = None
    motor_rpm: int = field(default=600, metadata={"range": (1, 65535)})
    max_range_m: float = field(default=30.0, metadata={"range": (0.01, None)})
    min_range_m: float = field(default=0.0, metadata={"range": (0.0, None)})
    reconnect_delay_s: float = field(default=1.0, metadata={"range": (0.0, 60.0)})
    read_timeout_s: float = field(default=1.0, metadata={"range": (0.01, 60.0)})
    start_timeout_s: float = field(default=3.0, metadata={"range": (0.01, 60.0)})
    command_timeout_s: float = field(default=1.0, metadata={"range": (0.01, 60.0)})
    stop_settle_s: float = field(default=0.05, metadata={"range": (0.0, 5.0)})
    reset_wait_s: float = field(default=0.6, metadata={"range": (0.0, 10.0)})
    read_interval_s: float = field(default=0.01, metadata={"range": (0.0, 0.05)})
    max_gap_s: float = field(default=0.05, metadata={"range": (0.001, 10.0)})
    scan_queue_size: int = field(default=2, metadata={"range": (1, 1000)})
    write_timeout_s: float = field(default=0.1, metadata={"range": (0.001, 10.0)})
    require_s2: bool = False
    reset_on_health_error: bool = True
    min_coverage_deg: float = field(default=330.0, metadata={"range": (0.0, 360.0)})
    min_points_fraction: float = field(default=0.8, metadata={"range": (0.0, 1.0)})
    max_points_fraction: float = field(default=1.25, metadata={"range": (1.0, 10.0)})
    max_implausible_steps: int = field(default=4, metadata={"range": (0, 100000)})
    max_step_deviation: float = field(default=0.5, metadata={"range": (0.01, 10.0)})
    wrap_window_deg: float = field(default=90.0, metadata={"range": (1.0, 179.0)})

    @property
    def rotation_hz(self) -> float:
        """Nominal revolutions per second (``motor_rpm / 60``)."""
        return self.motor_rpm / 60.0

    def revolution_limits(self, mode: ScanMode) -> RevolutionLimits:
        """The plausibility bounds of a revolution in ``mode`` at the configured motor speed."""
        return RevolutionLimits.from_rates(
            mode.sample_period_s, self.rotation_hz, min_coverage_deg=self.min_coverage_deg,
            min_points_fraction=self.min_points_fraction, max_points_fraction=self.max_points_fraction,
            max_implausible_steps=self.max_implausible_steps)

    def expected_capsule_step_deg(self, mode: ScanMode) -> float:
        """Start-angle step between consecutive dense capsules in ``mode`` at the nominal rotation rate."""
        return 360.0 * DENSE_POINTS_PER_CAPSULE * mode.sample_period_s * self.rotation_hz


class RPLidarError(RuntimeError):
    """The device is absent, does not answer as an RPLIDAR, or refuses to start."""


class _Disconnected(Exception):
    pass


class _Timeout(Exception):
    pass


@dataclass
class RPLidarStats:
    """Counters since the driver was created (a snapshot; see :attr:`RPLidarS2.stats`).

    For a run summary: ``revolutions_published``, ``revolutions_rejected`` (reason -> count, reasons
    :data:`drivers.rplidar.scan.REJECT_REASONS`), ``revolutions_discarded`` (partial: start-up, stall),
    the capsule-level rejections ``capsules_rejected_start_angle``, ``pairs_discarded`` (step beyond the
    vendor limit), ``pairs_rejected_step`` (step off the nominal rotation), ``pairs_rejected_backward``
    (backward step not at the wrap), and ``timeouts`` / ``reconnects``.
    """

    bytes_read: int = 0
    capsules: int = 0  # dense capsules accepted
    nodes: int = 0  # standard nodes accepted
    points: int = 0
    checksum_errors: int = 0
    sync_errors: int = 0
    invalid_nodes: int = 0
    resyncs: int = 0
    bytes_skipped: int = 0
    capsules_rejected_start_angle: int = 0  # checksum right, start angle >= 360 deg
    pairs_discarded: int = 0
    pairs_rejected_step: int = 0
    pairs_rejected_backward: int = 0
    revolutions_published: int = 0
    revolutions_rejected: dict[str, int] = field(default_factory=dict)
    revolutions_discarded: int = 0  # partial (start-up, stall gap)
    scans_dropped: int = 0  # a consumer's queue was full
    junk_bytes: int = 0  # skipped before a response descriptor
    timeouts: int = 0
    disconnects: int = 0
    reconnects: int = 0
    start_failures: int = 0
    health_warnings: int = 0

    @property
    def scans(self) -> int:
        """Scans published (= ``revolutions_published``)."""
        return self.revolutions_published

    def copy(self) -> RPLidarStats:
        snap = RPLidarStats(**vars(self))
        snap.revolutions_rejected = dict(self.revolutions_rejected)
        return snap


_DECODER_COUNTERS = {
    "bytes_read": "bytes_in",
    "capsules": "capsules",
    "nodes": "nodes",
    "points": "points",
    "checksum_errors": "checksum_errors",
    "sync_errors": "sync_errors",
    "invalid_nodes": "invalid_nodes",
    "resyncs": "resyncs",
    "bytes_skipped": "bytes_skipped",
    "capsules_rejected_start_angle": "start_angle_errors",
    "pairs_discarded": "pairs_discarded",
    "pairs_rejected_step": "pairs_off_step",
    "pairs_rejected_backward": "pairs_backward",
}

# decoder counters of capsules that passed the checksum but carry an implausible angle
_MISREAD_COUNTERS = ("start_angle_errors", "pairs_discarded", "pairs_off_step", "pairs_backward")

TransportFactory = Callable[[RPLidarConfig], LidarTransport]
StreamDecoder = Union[DenseCapsuleDecoder, StandardNodeDecoder]


def make_decoder(config: RPLidarConfig, mode: ScanMode) -> StreamDecoder:
    """The stream decoder the driver uses for ``mode``, with the configured plausibility checks
    (its revolutions go through a :class:`RevolutionAssembler` with ``config.revolution_limits(mode)``)."""
    if mode.answer_type == AnswerType.MEASUREMENT:
        return StandardNodeDecoder(mode.sample_period_s)
    return DenseCapsuleDecoder(mode.sample_period_s, config.expected_capsule_step_deg(mode),
                               config.max_step_deviation, config.wrap_window_deg)


def _serial_transport(config: RPLidarConfig) -> LidarTransport:
    return SerialTransport.open(config.port, config.baudrate, config.write_timeout_s)


class RPLidarS2:
    """RPLIDAR S2 driver (see the module docstring). ``async with RPLidarS2(cfg) as lidar: ...``.

    Public state: :attr:`latest` (most recent :class:`LidarScan` or None), :attr:`info`
    (:class:`DeviceInfo`), :attr:`health` (:class:`DeviceHealth`, read at each start),
    :attr:`sample_rate`, :attr:`modes` (enumerated :class:`ScanMode` tuple), :attr:`mode` (the
    running one), :attr:`stats` (:class:`RPLidarStats`), :attr:`state`.

    Args:
        config: the configuration.
        transport_factory: opens the link at each (re)connection; default pyserial on ``config.port``.
            Raising ``OSError`` or ``ValueError`` = the device is not there.
        clock: monotonic time in seconds (stamps, deadlines).
        sleep: ``await sleep(seconds)``; must advance ``clock`` (``asyncio.sleep`` with
            ``time.monotonic``, or a :class:`drivers._util.VirtualClock` for both).
    """

    def __init__(self, config: Optional[RPLidarConfig] = None, *,
                 transport_factory: Optional[TransportFactory] = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Awaitable[None]] = asyncio.sleep):
        self.config = config or RPLidarConfig()
        self._transport_factory = transport_factory or _serial_transport
        self._clock = clock
        self._sleep = sleep
        self.latest: Optional[LidarScan] = None
        self.info: Optional[DeviceInfo] = None
        self.health: Optional[DeviceHealth] = None
        self.sample_rate: Optional[SampleRate] = None
        self.modes: tuple[ScanMode, ...] = ()
        self.typical_mode_id: Optional[int] = None
        self.mode: Optional[ScanMode] = None
        self.state = "idle"  # idle | starting | scanning | reconnecting | stopped
        self._stats = RPLidarStats()
        self._decoder: Optional[StreamDecoder] = None
        self._assembler = RevolutionAssembler(self.config.max_gap_s, on_reject=self._log_rejection)
        self._port: Optional[LidarTransport] = None
        self._rx = bytearray()
        self._task: Optional[asyncio.Task] = None
        self._scans: Fanout[LidarScan] = Fanout(self.config.scan_queue_size)
        self._stopping = False
        self._sequence = 0
        self._last_stamp = -math.inf
        self._misread_seen: tuple[Optional[StreamDecoder], tuple[int, ...]] = (None, ())
        self._rlog = RateLimitedLogger(log)

    # ------------------------------------------------------------------ public API

    @property
    def stats(self) -> RPLidarStats:
        """A snapshot of the counters (decoder and assembler counters included)."""
        snap = self._stats.copy()
        if self._decoder is not None:
            for ours, theirs in _DECODER_COUNTERS.items():
                setattr(snap, ours, getattr(snap, ours) + getattr(self._decoder, theirs, 0))
        snap.revolutions_discarded += self._assembler.discarded
        snap.revolutions_rejected = dict(self._assembler.rejected)
        return snap

    @property
    def connected(self) -> bool:
        return self._port is not None

    async def start(self) -> None:
        """Open the port, run the start-up sequence and begin streaming in the background.

        Raises:
            RPLidarError: the port cannot be opened or the device does not answer / start.
        """
        if self._task is not None and not self._task.done():
            return
        self._stopping = False
        self.state = "starting"
        try:
            await self._connect()
        except BaseException:
            self.state = "stopped"
            raise
        self._task = asyncio.get_running_loop().create_task(self._run(), name="RPLidarS2")

    async def stop(self) -> None:
        """STOP, motor idle, close; end every :meth:`scans` iterator. Idempotent, safe on every path."""
        self._stopping = True
        task, self._task = self._task, None
        if task is not None and not task.done():
            task.cancel()
            try:
                await task
            except BaseException:  # cancelled or crashed: the port is closed below either way
                pass
        self._close_port(graceful=True)
        self.state = "stopped"
        self._scans.close()

    def close(self) -> None:
        """Synchronous emergency stop (e.g. from an atexit hook): STOP, motor idle, close the port.

        Prefer ``await stop()``, which also ends the background task.
        """
        self._stopping = True
        self._close_port(graceful=True)
        self.state = "stopped"

    async def __aenter__(self) -> RPLidarS2:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def scans(self) -> AsyncIterator[LidarScan]:
        """Full revolutions as they complete; survives disconnects; ends after :meth:`stop`.

        Each iterator has its own queue of ``scan_queue_size`` (a slow consumer loses the oldest scans,
        counted in ``stats.scans_dropped``).
        """
        if self._stopping or self.state == "stopped":
            return
        async for scan in self._scans.subscribe():
            yield scan

    # ------------------------------------------------------------------ connection

    async def _connect(self) -> None:
        cfg = self.config
        try:
            self._port = self._transport_factory(cfg)
        except (OSError, ValueError) as exc:
            self._port = None
            self._stats.start_failures += 1
            raise RPLidarError(f"cannot open RPLIDAR port {cfg.port}: {exc}") from exc
        try:
            await self._start_device()
        except (_Timeout, _Disconnected, ProtocolError, RPLidarError) as exc:
            self._close_port(graceful=True)
            self._stats.start_failures += 1
            if isinstance(exc, RPLidarError):
                raise
            raise RPLidarError(f"RPLIDAR at {cfg.port} did not start: {exc}") from exc
        except BaseException:
            self._close_port(graceful=True)
            raise

    async def _start_device(self) -> None:
        cfg = self.config
        await self._stop_and_flush()
        self.info = DeviceInfo.decode(await self._command(encode_request(Command.GET_INFO), AnswerType.DEVINFO, 20))
        if not self.info.is_s2:
            msg = f"device model 0x{self.info.model:02X} is not an RPLIDAR S2 (model >> 4 != 7)"
            if cfg.require_s2:
                raise RPLidarError(msg)
            self._rlog.log(logging.WARNING, "model", "%s; continuing", msg)
        health = await self._get_health()
        if health.status == HealthStatus.ERROR and cfg.reset_on_health_error:
            log.warning("RPLIDAR health ERROR (code 0x%04X): sending RESET", health.error_code)
            self._write(encode_request(Command.RESET))
            await self._sleep(cfg.reset_wait_s)
            await self._stop_and_flush()
            health = await self._get_health()
        if health.status == HealthStatus.ERROR:
            raise RPLidarError(f"RPLIDAR health ERROR (error code 0x{health.error_code:04X})")
        if health.status != HealthStatus.OK:
            self._stats.health_warnings += 1
            self._rlog.log(logging.WARNING, "health", "RPLIDAR health %s (error code 0x%04X)",
                           health.status_name, health.error_code)
        self.sample_rate = SampleRate.decode(
            await self._command(encode_request(Command.GET_SAMPLERATE), AnswerType.SAMPLE_RATE, 4))
        self.modes, self.typical_mode_id = await self._enumerate_modes()
        mode = self._select_mode()
        self._write(encode_motor_speed_request(cfg.motor_rpm))
        if mode.answer_type == AnswerType.MEASUREMENT:
            self._write(encode_request(Command.SCAN))
            want = ResponseDescriptor(5, SendMode.MULTIPLE, AnswerType.MEASUREMENT)
        else:
            self._write(encode_express_scan_request(mode.mode_id))
            want = ResponseDescriptor(84, SendMode.MULTIPLE, AnswerType.MEASUREMENT_DENSE_CAPSULED)
        desc = await self._read_descriptor(cfg.command_timeout_s)
        if desc != want:
            raise RPLidarError(f"scan start answered {desc}, expected {want}")
        self.mode = mode
        self._swap_decoder(make_decoder(cfg, mode))
        self._assembler.reset()
        self._assembler.limits = cfg.revolution_limits(mode)
        log.info("RPLIDAR %s (model 0x%02X, firmware %s, hardware %d, serial %s) scanning in %s (id %d, %.0f Hz)",
                 self.config.port, self.info.model, self.info.firmware, self.info.hardware,
                 self.info.serial_number, mode.name, mode.mode_id, mode.sample_rate_hz)

    def _swap_decoder(self, decoder: StreamDecoder) -> None:
        old = self._decoder
        if old is not None:
            for ours, theirs in _DECODER_COUNTERS.items():
                setattr(self._stats, ours, getattr(self._stats, ours) + getattr(old, theirs, 0))
        self._decoder = decoder

    async def _get_health(self) -> DeviceHealth:
        payload = await self._command(encode_request(Command.GET_HEALTH), AnswerType.DEVHEALTH, 3)
        self.health = DeviceHealth.decode(payload)
        return self.health

    async def _conf(self, conf_type: int, mode: Optional[int] = None) -> bytes:
        payload = await self._command(encode_lidar_conf_request(conf_type, mode), AnswerType.GET_LIDAR_CONF, None)
        return decode_lidar_conf_payload(payload, conf_type)

    async def _enumerate_modes(self) -> tuple[tuple[ScanMode, ...], int]:
        def u(data: bytes, size: int, what: str) -> int:
            if len(data) < size:
                raise ProtocolError(f"GET_LIDAR_CONF {what}: {len(data)} bytes, expected {size}")
            return int.from_bytes(data[:size], "little")

        count = u(await self._conf(ConfType.SCAN_MODE_COUNT), 2, "mode count")
        if not 0 < count <= 64:
            raise ProtocolError(f"implausible scan-mode count {count}")
        modes = []
        for mode_id in range(count):
            name = (await self._conf(ConfType.SCAN_MODE_NAME, mode_id)).split(b"\x00", 1)[0]
            us_q8 = u(await self._conf(ConfType.SCAN_MODE_US_PER_SAMPLE, mode_id), 4, "us per sample")
            dist_q8 = u(await self._conf(ConfType.SCAN_MODE_MAX_DISTANCE, mode_id), 4, "max distance")
            ans = u(await self._conf(ConfType.SCAN_MODE_ANS_TYPE, mode_id), 1, "answer type")
            modes.append(ScanMode(mode_id, name.decode("ascii", "replace"), us_q8 / 256.0, dist_q8 / 256.0, ans))
        typical = u(await self._conf(ConfType.SCAN_MODE_TYPICAL), 2, "typical mode")
        return tuple(modes), typical

    def _select_mode(self) -> ScanMode:
        names = ", ".join(f"{m.name} (id {m.mode_id}, answer 0x{m.answer_type:02X})" for m in self.modes)
        wanted = self.config.scan_mode
        if wanted is not None:
            for m in self.modes:
                if m.name.strip().lower() == wanted.strip().lower():
                    if not m.supported:
                        raise RPLidarError(f"scan mode {m.name!r} has answer type 0x{m.answer_type:02X}, which this "
                                           f"driver does not decode (0x81 and 0x85 only); device modes: {names}")
                    return m
            raise RPLidarError(f"scan mode {wanted!r} not offered by the device; device modes: {names}")
        for m in self.modes:
            if m.mode_id == self.typical_mode_id and m.supported:
                return m
        fallback = sorted((m for m in self.modes if m.supported),
                          key=lambda m: m.answer_type != AnswerType.MEASUREMENT_DENSE_CAPSULED)
        if not fallback:
            raise RPLidarError(f"no scan mode this driver decodes; device modes: {names}")
        log.warning("typical mode %s is not decodable; using %s", self.typical_mode_id, fallback[0].name)
        return fallback[0]

    # ------------------------------------------------------------------ I/O primitives

    def _write(self, data: bytes) -> None:
        if self._port is None:
            raise _Disconnected("port closed")
        try:
            self._port.write(data)
        except TimeoutError as exc:
            raise _Timeout(str(exc)) from exc
        except OSError as exc:
            raise _Disconnected(f"write failed: {exc}") from exc

    def _read_now(self) -> bytes:
        if self._port is None:
            raise _Disconnected("port closed")
        try:
            return self._port.read()
        except OSError as exc:
            raise _Disconnected(f"read failed: {exc}") from exc

    async def _wait_readable(self, timeout_s: float) -> bool:
        """Until the port is readable (True) or ``timeout_s`` passed (False)."""
        if self._port is None:
            raise _Disconnected("port closed")
        try:
            return await self._port.wait_readable(timeout_s)
        except OSError as exc:
            raise _Disconnected(str(exc)) from exc

    async def _read_some(self, deadline: float) -> bytes:
        data = self._read_now()
        if data:
            return data
        remaining = deadline - self._clock()
        if remaining <= 0:
            return b""
        await self._wait_readable(remaining)
        return self._read_now()

    async def _fill(self, n: int, deadline: float, what: str) -> None:
        while len(self._rx) < n:
            data = await self._read_some(deadline)
            if data:
                self._rx += data
            elif self._clock() >= deadline:
                raise _Timeout(f"no answer to {what} within {self.config.command_timeout_s} s")

    async def _read_descriptor(self, timeout_s: float, what: str = "request") -> ResponseDescriptor:
        deadline = self._clock() + timeout_s
        while True:
            idx = self._rx.find(b"\xa5\x5a")
            if idx >= 0:
                if idx:
                    self._stats.junk_bytes += idx
                    del self._rx[:idx]
                if len(self._rx) >= 7:
                    raw = bytes(self._rx[:7])
                    del self._rx[:7]
                    return ResponseDescriptor.decode(raw)
            else:
                keep = 1 if self._rx.endswith(b"\xa5") else 0
                self._stats.junk_bytes += len(self._rx) - keep
                del self._rx[: len(self._rx) - keep]
            await self._fill(len(self._rx) + 1, deadline, what)

    async def _command(self, request: bytes, data_type: int, size: Optional[int]) -> bytes:
        what = f"command 0x{request[1]:02X}"
        self._write(request)
        desc = await self._read_descriptor(self.config.command_timeout_s, what)
        if desc.data_type != data_type or desc.send_mode != SendMode.SINGLE:
            raise ProtocolError(f"{what} answered type 0x{desc.data_type:02X} mode {desc.send_mode}, "
                                f"expected type 0x{data_type:02X} single")
        if (size is not None and desc.size != size) or desc.size > 1024:
            raise ProtocolError(f"{what} answered {desc.size} bytes, expected {size}")
        await self._fill(desc.size, self._clock() + self.config.command_timeout_s, what)
        payload = bytes(self._rx[: desc.size])
        del self._rx[: desc.size]
        return payload

    async def _stop_and_flush(self) -> None:
        self._write(encode_request(Command.STOP))
        await self._sleep(self.config.stop_settle_s)
        self._rx.clear()
        try:
            assert self._port is not None
            self._port.reset_input_buffer()
        except OSError as exc:
            raise _Disconnected(f"flush failed: {exc}") from exc
        data = self._read_now()  # anything still in flight
        self._stats.junk_bytes += len(data)

    def _close_port(self, graceful: bool) -> None:
        port, self._port = self._port, None
        self._rx.clear()
        if port is None:
            return
        if graceful:
            try:
                port.write(encode_request(Command.STOP) + encode_motor_speed_request(0))
            except Exception:  # the device may be gone; closing matters more
                pass
        try:
            port.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ streaming task

    async def _run(self) -> None:
        cfg = self.config
        try:
            while not self._stopping:
                self.state = "scanning"
                try:
                    await self._stream()
                except _Disconnected as exc:
                    self._stats.disconnects += 1
                    log.warning("RPLIDAR %s disconnected (%s); reconnecting", cfg.port, exc)
                except _Timeout as exc:
                    self._stats.timeouts += 1
                    log.warning("RPLIDAR %s: %s; restarting", cfg.port, exc)
                except asyncio.CancelledError:
                    raise
                except Exception:  # a bug must not end the lidar for good: log it and restart
                    log.exception("RPLIDAR stream failed unexpectedly; restarting")
                self._close_port(graceful=True)
                self.state = "reconnecting"
                while not self._stopping:
                    await self._sleep(cfg.reconnect_delay_s)
                    try:
                        await self._connect()
                    except Exception as exc:  # RPLidarError, or anything odd: keep trying until stop()
                        self._rlog.log(logging.WARNING, "reconnect", "RPLIDAR reconnect failed: %s", exc)
                        continue
                    self._stats.reconnects += 1
                    log.info("RPLIDAR %s reconnected", cfg.port)
                    break
        finally:
            self._close_port(graceful=True)

    async def _stream(self) -> None:
        cfg = self.config
        decoder = self._decoder
        assert decoder is not None
        last_revolution = self._clock()
        published = False
        pending = bytes(self._rx)  # bytes read together with the scan descriptor
        self._rx.clear()
        while True:
            data = pending + self._read_now()
            pending = b""
            now = self._clock()
            if data:
                for rev in self._assembler.push(decoder.feed(data, now)):
                    self._publish(rev)
                    last_revolution = now
                    published = True
                self._log_capsule_rejections(decoder)
            limit = cfg.read_timeout_s if published else cfg.start_timeout_s
            if now - last_revolution > limit:
                raise _Timeout(f"no complete revolution for {limit} s ({self._rejection_summary()})")
            if data and cfg.read_interval_s > 0:
                await self._sleep(cfg.read_interval_s)
            else:
                await self._wait_readable(limit - (now - last_revolution) + 1e-3)

    def _rejection_summary(self) -> str:
        st = self.stats
        rejected = ", ".join(f"{k} {v}" for k, v in sorted(st.revolutions_rejected.items())) or "none"
        return (f"revolutions rejected: {rejected}; capsule pairs dropped for angle steps: "
                f"{st.pairs_discarded + st.pairs_rejected_step + st.pairs_rejected_backward}; "
                f"checksum errors: {st.checksum_errors}")

    def _log_capsule_rejections(self, decoder: StreamDecoder) -> None:
        """Warn (rate-limited) when the decoder dropped misread capsules since the last call."""
        counts = tuple(getattr(decoder, name, 0) for name in _MISREAD_COUNTERS)
        seen_decoder, seen = self._misread_seen
        self._misread_seen = (decoder, counts)
        if counts != (seen if seen_decoder is decoder else (0,) * len(counts)):  # they only grow
            self._rlog.log(logging.WARNING, "misread", "RPLIDAR dropped misread capsules (this scan so far: %s)",
                           ", ".join(f"{name} {n}" for name, n in zip(_MISREAD_COUNTERS, counts)))

    def _log_rejection(self, reason: str, detail: str) -> None:
        self._rlog.log(logging.WARNING, f"rejected:{reason}", "RPLIDAR revolution rejected (%s): %s", reason, detail)

    def _publish(self, rev: Revolution) -> None:
        scan = scan_from_revolution(rev, self._sequence, self.config.max_range_m, self.config.min_range_m)
        if scan.stamp_s < self._last_stamp:  # estimates never go backwards across restarts
            scan = LidarScan(scan.ranges_m, scan.angles_rad, self._last_stamp, scan.duration_s, scan.sequence)
        self._last_stamp = scan.stamp_s
        self._sequence += 1
        self._stats.revolutions_published += 1
        self.latest = scan
        self._stats.scans_dropped += self._scans.publish(scan)
