"""A fake RPLIDAR S2 speaking the real protocol bytes: a time-driven device model and a pty shell.

:class:`FakeS2Device` is the device without any I/O: :meth:`~FakeS2Device.receive` takes host bytes,
:meth:`~FakeS2Device.transmit` returns every byte the device has sent by ``clock()``. It answers STOP,
RESET, GET_INFO, GET_HEALTH, GET_SAMPLERATE, GET_LIDAR_CONF (the scan-mode entries),
HQ_MOTOR_SPEED_CTRL, SCAN / FORCE_SCAN (standard nodes) and EXPRESS_SCAN (dense capsules, answer type
0x85), and streams revolutions built from ``ranges_provider`` at ``rate_hz``. Driven by a
:class:`drivers._util.VirtualClock` through :class:`drivers.rplidar.transport.MemoryTransport`, a whole
driver session runs in virtual time.

:class:`FakeS2` puts the same device on a pseudo-terminal: it owns the master side; a driver opens
:attr:`FakeS2.port_name` with pyserial like the real device. It runs one background thread;
:meth:`~FakeS2.start` / :meth:`~FakeS2.stop` (also ``with`` and ``async with``).

World convention: ``ranges_provider()`` returns ``points_per_rev`` ranges in metres for equally
spaced CCW (REP-103) angles ``2*pi*i/points_per_rev``, starting at 0. The fake converts them to the
device convention (clockwise angles, millimetres); ``inf``, ``nan``, ``<= 0`` and ranges beyond
``max_distance_m`` become distance 0 (no return). It is called once per revolution (from the fake's
thread for :class:`FakeS2`).

Faults: :meth:`~FakeS2Device.corrupt_next` (XOR the next n sent bytes with non-zero values),
:meth:`~FakeS2Device.set_byte_error_rate` (corrupt each byte with a probability),
:meth:`~FakeS2Device.drop_next` (the next n bytes are not sent), :meth:`~FakeS2Device.stall` (no stream
bytes for a while; commands are still answered), :meth:`~FakeS2Device.inject` (raw bytes),
:meth:`~FakeS2Device.set_health`, :meth:`~FakeS2Device.cover` (a covered window: every beam returns
from a few centimetres, or none returns), :meth:`~FakeS2Device.freeze_motor` (dense: the start angles stay in
a small sector while data keeps flowing), :meth:`~FakeS2Device.step_back_next` (dense: the next
capsule reports a start angle a few degrees back, a misread), :meth:`~FakeS2Device.disconnect`
(unplugged: for :class:`FakeS2` the pty is closed, the driver reads EIO/EOF, and the slave path and the
``link_path`` symlink vanish) and :meth:`~FakeS2Device.reconnect` (plugged back in, idle; for
:class:`FakeS2` a new pty, ``link_path`` re-created to point at it - the way a udev rule re-creates
``/dev/rplidar`` when the USB adapter comes back). Without ``link_path`` the slave path after
:meth:`reconnect` is generally a new ``/dev/pts/N``, so reconnection tests should use ``link_path``.
"""

from __future__ import annotations

import logging
import math
import os
import select
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .._util import name_os_thread
from ..serial_pty import atomic_symlink, open_raw_pty, remove_symlink
from .capsules import (
    DENSE_CAPSULE_LEN,
    DENSE_POINTS_PER_CAPSULE,
    STANDARD_NODE_LEN,
    encode_dense_capsules,
    encode_standard_nodes,
)
from .protocol import (
    AnswerType,
    Command,
    ConfType,
    DeviceHealth,
    DeviceInfo,
    Request,
    RequestParser,
    ResponseDescriptor,
    SampleRate,
    ScanMode,
    SendMode,
    encode_lidar_conf_payload,
)

__all__ = ["FakeS2Device", "FakeS2", "FakeS2Stats", "default_fake_modes"]

log = logging.getLogger(__name__)

_RESET_BANNER = b"RP S2 LIDAR System.\r\nFirmware Ver 1.02 - rc0, HW Ver 18\r\nModel: 71\r\n"
_RESET_BANNER_DELAY_S = 0.02
_MAX_BACKLOG_S = 0.2  # a device that could not send for longer does not buffer: it skips ahead
_Q6_FULL_TURN = 360 * 64


def default_fake_modes(points_per_rev: int, rate_hz: float, standard_decimation: int = 2,
                       max_distance_m: float = 30.0) -> tuple[ScanMode, ...]:
    """The fake's mode table: 0 "Standard" (answer 0x81) and 1 "DenseBoost" (0x85, the typical mode).

    Real S2 mode ids and names are enumerated at run time and never hard-coded by the driver; these are
    only what the fake reports.
    """
    dense_us = 1e6 / (points_per_rev * rate_hz)
    return (
        ScanMode(0, "Standard", dense_us * standard_decimation, max_distance_m, AnswerType.MEASUREMENT),
        ScanMode(1, "DenseBoost", dense_us, max_distance_m, AnswerType.MEASUREMENT_DENSE_CAPSULED),
    )


@dataclass
class FakeS2Stats:
    bytes_sent: int = 0
    bytes_dropped: int = 0  # by drop_next
    bytes_corrupted: int = 0  # by corrupt_next
    overrun_bytes: int = 0  # not written because the pty buffer was full (driver not reading)
    capsules_sent: int = 0
    nodes_sent: int = 0
    revolutions_started: int = 0
    requests: int = 0
    bad_requests: int = 0


def _recode_capsule(capsule: bytes, start_q6: int, s_flag: bool) -> bytes:
    """``capsule`` with another start angle (1/64 deg) and S bit, its checksum recomputed."""
    dist = np.frombuffer(capsule, np.uint8)[4:].view("<u2").reshape(1, DENSE_POINTS_PER_CAPSULE)
    return encode_dense_capsules(np.array([start_q6]), dist, np.array([s_flag]))


class FakeS2Device:
    """The fake S2 without I/O, driven by ``clock`` (see the module docstring).

    Args:
        ranges_provider: returns (points_per_rev,) ranges in metres at CCW angles 2*pi*i/points_per_rev;
            ``None`` = a circle of 4 m.
        points_per_rev: samples per revolution in the dense mode, a multiple of 40 (3200 = DenseBoost).
        rate_hz: revolutions per second.
        modes: scan-mode table to report; default :func:`default_fake_modes`.
        typical_mode: id reported as typical; default the first dense mode.
        info: GET_INFO answer; default model 0x71 ("S2M1"), firmware 1.02, hardware 18.
        sample_rate: GET_SAMPLERATE answer.
        max_distance_m: ranges beyond are sent as no return.
        standard_decimation: the standard mode sends every k-th point of the provider's grid.
        start_capsule: capsule index (within a revolution) at which a scan starts, so that the first
            revolution the driver sees is partial, as on the real device.
        seed: seed of the corruption values.
        clock: time source in seconds (``time.monotonic``, or a virtual clock).
    """

    def __init__(
        self,
        ranges_provider: Optional[Callable[[], np.ndarray]] = None,
        points_per_rev: int = 3200,
        rate_hz: float = 10.0,
        *,
        modes: Optional[Sequence[ScanMode]] = None,
        typical_mode: Optional[int] = None,
        info: Optional[DeviceInfo] = None,
        sample_rate: Optional[SampleRate] = None,
        max_distance_m: float = 30.0,
        standard_decimation: int = 2,
        start_capsule: int = 17,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ):
        if points_per_rev <= 0 or points_per_rev % DENSE_POINTS_PER_CAPSULE:
            raise ValueError(f"points_per_rev must be a positive multiple of 40, got {points_per_rev}")
        if points_per_rev % standard_decimation:
            raise ValueError("points_per_rev must be a multiple of standard_decimation")
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self.ranges_provider = ranges_provider or (lambda: np.full(points_per_rev, 4.0))
        self.points_per_rev = int(points_per_rev)
        self.rate_hz = float(rate_hz)
        self.max_distance_m = float(max_distance_m)
        self.standard_decimation = int(standard_decimation)
        self.modes = tuple(modes) if modes is not None else default_fake_modes(
            points_per_rev, rate_hz, standard_decimation, max_distance_m)
        if typical_mode is None:
            dense = [m.mode_id for m in self.modes if m.answer_type == AnswerType.MEASUREMENT_DENSE_CAPSULED]
            typical_mode = dense[0] if dense else self.modes[0].mode_id
        self.typical_mode = int(typical_mode)
        self.info = info or DeviceInfo(0x71, 1, 2, 18, "0123456789ABCDEF0123456789ABCDEF")
        dense_us = 1e6 / (points_per_rev * rate_hz)
        self.sample_rate = sample_rate or SampleRate(int(round(dense_us * standard_decimation)),
                                                     int(round(dense_us)))
        self.start_capsule = int(start_capsule) % (points_per_rev // DENSE_POINTS_PER_CAPSULE)
        self.clock = clock
        self.stats = FakeS2Stats()
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self._health = DeviceHealth(0, 0)
        self._health_sticky = False
        self._connected = True
        self._parser = RequestParser()
        self._requests: list[Request] = []
        self._out = bytearray()  # sent, not yet transmitted
        self._motor_rpm: Optional[int] = None
        self._stream_kind: Optional[str] = None  # None | "dense" | "standard"
        self._stream_t0 = 0.0
        self._stream_units = 0  # capsules (dense) or nodes (standard) sent since the scan started
        self._stream_cache: dict[int, bytes] = {}
        #: the time (``clock``) of the revolution being cast: when its first unit is due
        self.revolution_t_s: Optional[float] = None
        self._stall_until = -math.inf
        self._drop_left = 0
        self._corrupt_left = 0
        self._byte_error_rate = 0.0
        self._frozen_sector_q6: Optional[int] = None
        self._frozen_at_q6: Optional[int] = None
        self._step_back_q6 = 0
        self._last_start_q6 = 0
        self._pending_banner_at: Optional[float] = None
        self._cover_mm: Optional[int] = None  # covered window: every beam this far (0: no return)

    # ------------------------------------------------------------------ the wire

    def receive(self, data: bytes) -> None:
        """Bytes from the host (requests; junk and bad checksums are ignored, as by the device)."""
        if not self._connected:
            return
        for req in self._parser.feed(data):
            self._handle(req)
        self.stats.bad_requests = self._parser.bad_checksums

    def transmit(self) -> bytes:
        """Every byte the device has sent by ``clock()`` and not yet handed out."""
        now = self.clock()
        with self._lock:
            if self._pending_banner_at is not None and now >= self._pending_banner_at:
                self._pending_banner_at = None
                self._send(_RESET_BANNER)
            if self._stream_kind is not None and self._connected:
                self._stream(now)
            out, self._out = bytes(self._out), bytearray()
        return out

    def next_event_s(self, include_stream: bool = True) -> Optional[float]:
        """When :meth:`transmit` will next have bytes (``clock()`` if it has some now); None = never
        on its own (an idle device waits for requests). ``include_stream=False``: responses only."""
        now = self.clock()
        with self._lock:
            if self._out:
                return now
            times = [] if self._pending_banner_at is None else [self._pending_banner_at]
            if include_stream and self._stream_kind is not None and self._connected:
                due = self._stream_t0 + (self._stream_units + 1) * self._unit_period_s()
                times.append(max(due, self._stall_until))
        return min(times) if times else None

    @property
    def connected(self) -> bool:
        return self._connected

    # ------------------------------------------------------------------ observation

    @property
    def requests(self) -> list[Request]:
        """Every request received so far, in order (a copy)."""
        with self._lock:
            return list(self._requests)

    def commands(self) -> list[int]:
        return [r.command for r in self.requests]

    @property
    def motor_rpm(self) -> Optional[int]:
        """Last HQ_MOTOR_SPEED_CTRL value (None if never commanded)."""
        return self._motor_rpm

    @property
    def scanning(self) -> Optional[str]:
        """``"dense"``, ``"standard"`` or ``None``."""
        return self._stream_kind

    # ------------------------------------------------------------------ faults

    def corrupt_next(self, n_bytes: int) -> None:
        """XOR the next ``n_bytes`` bytes sent with random non-zero values."""
        with self._lock:
            self._corrupt_left += int(n_bytes)

    def set_byte_error_rate(self, rate: float) -> None:
        """From now on, corrupt each sent byte with probability ``rate`` (seeded: reproducible)."""
        with self._lock:
            self._byte_error_rate = float(rate)

    def drop_next(self, n_bytes: int) -> None:
        """Do not send the next ``n_bytes`` bytes (the stream shifts, as on a lossy link)."""
        with self._lock:
            self._drop_left += int(n_bytes)

    def stall(self, seconds: float) -> None:
        """Send no stream bytes for ``seconds`` (what was not sent is lost); commands are still answered."""
        with self._lock:
            self._stall_until = self.clock() + float(seconds)

    def inject(self, data: bytes) -> None:
        """Send raw bytes now (subject to drop/corrupt)."""
        with self._lock:
            self._send(bytes(data))

    def set_health(self, status: int, error_code: int = 0, sticky: bool = False) -> None:
        """Health reported by GET_HEALTH; RESET clears it back to OK unless ``sticky``."""
        with self._lock:
            self._health = DeviceHealth(int(status), int(error_code))
            self._health_sticky = bool(sticky)

    def freeze_motor(self, frozen: bool = True, sector_deg: float = 20.0) -> None:
        """Dense stream: the motor stops but data keeps flowing; the capsules' start angles wander
        back and forth inside ``sector_deg`` from where the sweep was (never wrapping past 0)."""
        with self._lock:
            self._frozen_sector_q6 = int(round(sector_deg * 64)) if frozen else None
            self._frozen_at_q6 = None

    def cover(self, distance_m: Optional[float] = 0.03) -> None:
        """Cover the window (a hand, a bag, tape) from the next revolution on: every beam returns
        from the cover ``distance_m`` away (a few centimetres, below any usable range), or, with
        ``None``, no beam returns at all (distance 0). The motor and the stream go on as before."""
        with self._lock:
            self._cover_mm = 0 if distance_m is None else int(np.clip(round(distance_m * 1000.0), 0, 0xFFFF))

    def uncover(self) -> None:
        """The window is clear again (from the next revolution on)."""
        with self._lock:
            self._cover_mm = None

    def step_back_next(self, step_deg: float) -> None:
        """Dense stream: the next capsule reports a start angle ``step_deg`` lower (one misread capsule)."""
        with self._lock:
            self._step_back_q6 = int(round(step_deg * 64))

    def disconnect(self) -> None:
        """Unplug: nothing is sent or received until :meth:`reconnect`."""
        with self._lock:
            self._connected = False
            self._power_off()

    def reconnect(self) -> None:
        """Plug back in: the device is idle (not scanning), with a fresh request parser."""
        with self._lock:
            self._power_off()
            self._connected = True

    def _power_off(self) -> None:
        self._parser = RequestParser()
        self._stream_kind = None
        self._out = bytearray()
        self._pending_banner_at = None

    # ------------------------------------------------------------------ requests

    def _respond(self, data_type: int, payload: bytes) -> None:
        self._send(ResponseDescriptor(len(payload), SendMode.SINGLE, data_type).encode() + payload)

    def _handle(self, req: Request) -> None:
        with self._lock:
            self._requests.append(req)
            self.stats.requests += 1
            cmd = req.command
            if cmd == Command.STOP:
                self._stream_kind = None
            elif cmd == Command.RESET:
                self._stream_kind = None
                if not self._health_sticky:
                    self._health = DeviceHealth(0, 0)
                self._pending_banner_at = self.clock() + _RESET_BANNER_DELAY_S
            elif cmd == Command.GET_INFO:
                self._respond(AnswerType.DEVINFO, self.info.encode())
            elif cmd == Command.GET_HEALTH:
                self._respond(AnswerType.DEVHEALTH, self._health.encode())
            elif cmd == Command.GET_SAMPLERATE:
                self._respond(AnswerType.SAMPLE_RATE, self.sample_rate.encode())
            elif cmd == Command.GET_LIDAR_CONF:
                self._handle_conf(req.payload)
            elif cmd == Command.HQ_MOTOR_SPEED_CTRL:
                if len(req.payload) == 2:
                    (self._motor_rpm,) = struct.unpack("<H", req.payload)
            elif cmd in (Command.SCAN, Command.FORCE_SCAN):
                self._start_stream("standard")
            elif cmd == Command.EXPRESS_SCAN:
                mode_id = req.payload[0] if req.payload else 0
                mode = self._mode(mode_id)
                if mode is not None and mode.answer_type == AnswerType.MEASUREMENT_DENSE_CAPSULED:
                    self._start_stream("dense")
                elif mode is not None and mode.answer_type == AnswerType.MEASUREMENT:
                    self._start_stream("standard")
                # an unknown or undecodable mode: the device stays silent (the driver times out)

    def _mode(self, mode_id: int) -> Optional[ScanMode]:
        for m in self.modes:
            if m.mode_id == mode_id:
                return m
        return None

    def _handle_conf(self, payload: bytes) -> None:
        if len(payload) < 4:
            return
        (conf_type,) = struct.unpack("<I", payload[:4])
        mode_id = struct.unpack("<H", payload[4:6])[0] if len(payload) >= 6 else 0
        mode = self._mode(mode_id)
        data: Optional[bytes] = None
        if conf_type == ConfType.SCAN_MODE_COUNT:
            data = struct.pack("<H", len(self.modes))
        elif conf_type == ConfType.SCAN_MODE_TYPICAL:
            data = struct.pack("<H", self.typical_mode)
        elif mode is not None:
            if conf_type == ConfType.SCAN_MODE_US_PER_SAMPLE:
                data = struct.pack("<I", int(round(mode.us_per_sample * 256)))
            elif conf_type == ConfType.SCAN_MODE_MAX_DISTANCE:
                data = struct.pack("<I", int(round(mode.max_distance_m * 256)))
            elif conf_type == ConfType.SCAN_MODE_ANS_TYPE:
                data = struct.pack("<B", mode.answer_type)
            elif conf_type == ConfType.SCAN_MODE_NAME:
                data = mode.name.encode("ascii") + b"\x00"
        if data is None:
            data = b""  # unknown entry: echo the type with no data
        self._respond(AnswerType.GET_LIDAR_CONF, encode_lidar_conf_payload(conf_type, data))

    # ------------------------------------------------------------------ streaming

    def _start_stream(self, kind: str) -> None:
        if kind == "dense":
            self._send(ResponseDescriptor(84, SendMode.MULTIPLE, AnswerType.MEASUREMENT_DENSE_CAPSULED).encode())
        else:
            self._send(ResponseDescriptor(5, SendMode.MULTIPLE, AnswerType.MEASUREMENT).encode())
        self._stream_kind = kind
        self._stream_t0 = self.clock()
        self._stream_units = 0
        self._stream_cache = {}

    def _units_per_rev(self) -> int:
        if self._stream_kind == "dense":
            return self.points_per_rev // DENSE_POINTS_PER_CAPSULE
        return self.points_per_rev // self.standard_decimation

    def _unit_period_s(self) -> float:
        return 1.0 / (self.rate_hz * self._units_per_rev())

    def _device_distances_mm(self) -> np.ndarray:
        """(points_per_rev,) mm in device (clockwise) order: index j <-> cw angle 360*j/N."""
        n = self.points_per_rev
        if self._cover_mm is not None:
            return np.full(n, self._cover_mm, np.int64)
        try:
            ranges = np.asarray(self.ranges_provider(), dtype=np.float64).reshape(-1)
        except Exception:
            log.exception("FakeS2 ranges_provider failed; sending no returns")
            ranges = np.zeros(n)
        if ranges.shape[0] != n:
            log.error("ranges_provider returned %d ranges, expected %d", ranges.shape[0], n)
            ranges = np.resize(ranges, n) if ranges.size else np.zeros(n)
        # cw angle 360*j/N is ccw angle 360*(N-j)/N -> provider index (N - j) % N
        idx = (n - np.arange(n)) % n
        r = ranges[idx]
        good = np.isfinite(r) & (r > 0) & (r <= self.max_distance_m)
        mm = np.where(good, np.round(np.where(good, r, 0.0) * 1000.0), 0.0)
        return np.clip(mm, 0, 0xFFFF).astype(np.int64)

    def _revolution_bytes(self, rev_index: int) -> bytes:
        """Bytes of one whole revolution (units in order), the S flag unset."""
        cached = self._stream_cache.get(rev_index)
        if cached is not None:
            return cached
        self.stats.revolutions_started += 1
        # the revolution's own time: a provider that samples a moving world casts it from then, also
        # when the device's thread runs late (a real sensor measures in real time)
        self.revolution_t_s = self._stream_t0 + (rev_index * self._units_per_rev() - self._unit_offset() + 1) * self._unit_period_s()
        mm = self._device_distances_mm()
        n = self.points_per_rev
        if self._stream_kind == "dense":
            k = n // DENSE_POINTS_PER_CAPSULE
            starts = np.round(np.arange(k) * (360.0 * 64.0 * DENSE_POINTS_PER_CAPSULE / n)).astype(np.int64)
            data = encode_dense_capsules(starts, mm.reshape(k, DENSE_POINTS_PER_CAPSULE), np.zeros(k, bool))
        else:
            d = self.standard_decimation
            j = np.arange(0, n, d)
            ang = np.round(j * (360.0 * 64.0 / n)).astype(np.int64)
            first = np.zeros(j.shape[0], bool)
            first[0] = True
            data = encode_standard_nodes(ang, mm[j] * 4, np.where(mm[j] > 0, 47, 0), first)
        self._stream_cache = {rev_index: data}  # keep only the current revolution
        return data

    def _unit_offset(self) -> int:
        """The units of a revolution before the scan's first one (``start_capsule``)."""
        if self._stream_kind == "dense":
            return self.start_capsule
        return self.start_capsule * DENSE_POINTS_PER_CAPSULE // self.standard_decimation

    def _unit_bytes(self, unit: int) -> bytes:
        per_rev = self._units_per_rev()
        size = DENSE_CAPSULE_LEN if self._stream_kind == "dense" else STANDARD_NODE_LEN
        rev, idx = divmod(unit + self._unit_offset(), per_rev)
        data = self._revolution_bytes(rev)
        return data[idx * size : (idx + 1) * size]

    def _dense_capsule(self, unit: int) -> bytes:
        """Capsule ``unit`` of the scan with the S bit on the first one and the angle faults applied."""
        b = self._unit_bytes(unit)
        true_start = int(b[2]) | ((int(b[3]) & 0x7F) << 8)
        start = true_start
        if self._frozen_sector_q6 is not None:
            if self._frozen_at_q6 is None:  # the sector starts where the sweep stopped, below 360 deg
                self._frozen_at_q6 = min(self._last_start_q6, _Q6_FULL_TURN - 1 - self._frozen_sector_q6)
            wobble = 0.5 - 0.5 * math.cos(0.7 * unit)  # back and forth, deterministic
            start = self._frozen_at_q6 + int(round(wobble * self._frozen_sector_q6))
        else:
            self._last_start_q6 = true_start
            if self._step_back_q6:
                start = (true_start - self._step_back_q6) % _Q6_FULL_TURN
                self._step_back_q6 = 0
        if start != true_start or unit == 0:
            b = _recode_capsule(b, start, unit == 0)
        return b

    def _stream(self, now: float) -> None:
        period = self._unit_period_s()
        due = int((now - self._stream_t0) / period)
        if now < self._stall_until or due - self._stream_units > int(_MAX_BACKLOG_S / period):
            # a stalled or starved device does not buffer: skip what it would have sent
            self._stream_units = max(self._stream_units, due)
            return
        chunks = []
        while self._stream_units < due:
            unit = self._stream_units
            chunks.append(self._dense_capsule(unit) if self._stream_kind == "dense" else self._unit_bytes(unit))
            self._stream_units += 1
        if chunks:
            if self._stream_kind == "dense":
                self.stats.capsules_sent += len(chunks)
            else:
                self.stats.nodes_sent += len(chunks)
            self._send(b"".join(chunks))

    def _send(self, data: bytes) -> None:
        """Queue ``data`` for :meth:`transmit`, after the drop and corrupt faults."""
        if not self._connected or not data:
            return
        with self._lock:
            drop = min(self._drop_left, len(data))
            self._drop_left -= drop
            data = data[drop:]
            self.stats.bytes_dropped += drop
            nc = min(self._corrupt_left, len(data))
            self._corrupt_left -= nc
            hit = np.zeros(len(data), bool)
            hit[:nc] = True
            if self._byte_error_rate > 0:
                hit |= self._rng.random(len(data)) < self._byte_error_rate
            n_hit = int(np.count_nonzero(hit))
            if n_hit:
                arr = np.frombuffer(data, np.uint8).copy()
                arr[hit] ^= self._rng.integers(1, 256, size=n_hit).astype(np.uint8)
                data = arr.tobytes()
                self.stats.bytes_corrupted += n_hit
            self._out += data


class FakeS2(FakeS2Device):
    """Fake RPLIDAR S2 on a pty (see the module docstring).

    Args:
        ranges_provider, points_per_rev, rate_hz: as :class:`FakeS2Device`.
        link_path: optional symlink to (re-)create to the pty slave (a udev-style stable name).
        write_interval_s: the stream is written in chunks this far apart.
        device_kw: the other :class:`FakeS2Device` arguments (modes, info, seed, ...); the clock is
            ``time.monotonic``.
    """

    def __init__(
        self,
        ranges_provider: Optional[Callable[[], np.ndarray]] = None,
        points_per_rev: int = 3200,
        rate_hz: float = 10.0,
        *,
        link_path: Optional[str] = None,
        write_interval_s: float = 0.005,
        **device_kw: object,
    ):
        super().__init__(ranges_provider, points_per_rev, rate_hz, **device_kw)  # type: ignore[arg-type]
        self.link_path = link_path
        self.write_interval_s = float(write_interval_s)
        self._master: Optional[int] = None
        self._slave: Optional[int] = None
        self._slave_path: Optional[str] = None
        self._control: list[tuple[str, threading.Event]] = []
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._thread: Optional[threading.Thread] = None
        self._running = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> FakeS2:
        if self._running:
            return self
        self._open_pty()
        self._running = True
        self._thread = threading.Thread(target=self._run, name="fake-s2", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if not self._running:
            self._close_pty()
            return
        self._running = False
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._thread = None
        self._close_pty()

    def close(self) -> None:
        """Stop and release the wake-up pipe (the object cannot be restarted afterwards)."""
        self.stop()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> FakeS2:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    async def __aenter__(self) -> FakeS2:
        return self.start()

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ observation

    @property
    def port_name(self) -> str:
        """Path to open with pyserial: ``link_path`` if given, else the pty slave (``/dev/pts/N``)."""
        if self.link_path is not None:
            return self.link_path
        if self._slave_path is None:
            raise RuntimeError("FakeS2 is not started")
        return self._slave_path

    @property
    def slave_path(self) -> Optional[str]:
        return self._slave_path

    @property
    def connected(self) -> bool:
        return self._master is not None

    # ------------------------------------------------------------------ faults touching the pty

    def stall(self, seconds: float) -> None:
        super().stall(seconds)
        self._wake()

    def inject(self, data: bytes) -> None:
        super().inject(data)
        self._wake()

    def disconnect(self) -> None:
        """Unplug: close the pty (the driver sees EIO/EOF) and remove ``link_path``."""
        self._control_call("disconnect")

    def reconnect(self) -> None:
        """Plug back in: a new pty, ``link_path`` re-created; the device is idle (not scanning)."""
        self._control_call("reconnect")

    # ------------------------------------------------------------------ internals

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _control_call(self, what: str) -> None:
        if not self._running:
            self._do_control(what)
            return
        done = threading.Event()
        with self._lock:
            self._control.append((what, done))
        self._wake()
        if not done.wait(timeout=5.0):
            raise RuntimeError("FakeS2 thread did not answer")

    def _do_control(self, what: str) -> None:
        if what == "disconnect":
            self._close_pty()
        elif what == "reconnect" and self._master is None:
            self._open_pty()

    def _open_pty(self) -> None:
        self._master, self._slave, self._slave_path = open_raw_pty()
        FakeS2Device.reconnect(self)
        if self.link_path is not None:
            atomic_symlink(self._slave_path, self.link_path)

    def _close_pty(self) -> None:
        FakeS2Device.disconnect(self)
        if self.link_path is not None:
            remove_symlink(self.link_path)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        self._slave_path = None

    def _run(self) -> None:
        name_os_thread()
        try:
            while self._running:
                self._loop_once()
        except Exception:  # the fake must not die silently in a test
            log.exception("FakeS2 thread crashed")
            raise

    def _loop_once(self) -> None:
        with self._lock:
            controls, self._control = self._control, []
        for what, done in controls:
            try:
                self._do_control(what)
            finally:
                done.set()
        timeout = self.write_interval_s if self.scanning is not None else 0.05
        reply_at = self.next_event_s(include_stream=False)
        if reply_at is not None:
            timeout = min(timeout, max(0.0, reply_at - time.monotonic()))
        fds = [self._wake_r] + ([self._master] if self._master is not None else [])
        try:
            ready, _, _ = select.select(fds, [], [], timeout)
        except (OSError, ValueError):
            ready = []
        if self._wake_r in ready:
            try:
                os.read(self._wake_r, 4096)
            except OSError:
                pass
        if self._master is not None and self._master in ready:
            try:
                data = os.read(self._master, 4096)
            except OSError:
                data = b""  # EIO: no slave open right now; harmless, the fake keeps its own slave fd
            if data:
                self.receive(data)
        if self._master is not None:
            self._write(self.transmit())

    def _write(self, data: bytes) -> None:
        if not data or self._master is None:
            return
        try:
            written = os.write(self._master, data)
        except OSError:  # BlockingIOError (pty buffer full) or the slave side gone
            written = 0
        self.stats.bytes_sent += written
        self.stats.overrun_bytes += len(data) - written


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m drivers.rplidar --link fake-rplidar``: run a fake S2 until killed (or --seconds).

    Prints the port to open on the first line, and the fake's counters on exit.
    """
    import argparse
    import signal

    ap = argparse.ArgumentParser(description="Fake RPLIDAR S2 on a pseudo-terminal")
    ap.add_argument("--link", default=None, help="symlink to create to the pty slave (e.g. fake-rplidar, in the current folder)")
    ap.add_argument("--points-per-rev", type=int, default=3200)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--range-m", type=float, default=4.0, help="radius of the circular world")
    ap.add_argument("--seconds", type=float, default=None, help="exit after this long")
    args = ap.parse_args(argv)
    n = args.points_per_rev
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with FakeS2(lambda: np.full(n, args.range_m), n, args.rate_hz, link_path=args.link) as fake:
        print(fake.port_name, flush=True)
        stop.wait(args.seconds)
        print(fake.stats, flush=True)
    return 0

