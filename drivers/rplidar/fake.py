"""A fake RPLIDAR S2 on a pseudo-terminal, speaking the real protocol bytes.

The fake owns the master side of a pty; a driver opens :attr:`FakeS2.port_name` with pyserial like the
real device. It answers STOP, RESET, GET_INFO, GET_HEALTH, GET_SAMPLERATE, GET_LIDAR_CONF (the scan-mode
entries), HQ_MOTOR_SPEED_CTRL, SCAN / FORCE_SCAN (standard nodes) and EXPRESS_SCAN (dense capsules,
answer type 0x85), and streams revolutions built from ``ranges_provider`` at ``rate_hz``.

World convention: ``ranges_provider()`` returns ``points_per_rev`` ranges in metres for equally
spaced CCW (REP-103) angles ``2*pi*i/points_per_rev``, starting at 0. The fake converts them to the
device convention (clockwise angles, millimetres); ``inf``, ``nan``, ``<= 0`` and ranges beyond
``max_distance_m`` become distance 0 (no return). It is called from the fake's thread, once per
revolution.

Faults: :meth:`corrupt_next` (XOR the next n sent bytes with non-zero values), :meth:`drop_next`
(the next n bytes are not sent), :meth:`stall` (no stream bytes for a while; commands are still
answered), :meth:`inject` (raw bytes), :meth:`set_health`, :meth:`disconnect` (the pty is closed: the
driver reads EIO/EOF, and the slave path and the ``link_path`` symlink vanish) and :meth:`reconnect`
(a new pty; ``link_path``, when given, is re-created to point at it - the way a udev rule re-creates
``/dev/rplidar`` when the USB adapter comes back). Without ``link_path`` the slave path after
:meth:`reconnect` is generally a new ``/dev/pts/N``, so reconnection tests should use ``link_path``.

The fake runs one background thread; :meth:`start` / :meth:`stop` (also ``with`` and ``async with``).
"""

from __future__ import annotations

import logging
import os
import select
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from ..serial_pty import atomic_symlink, open_raw_pty, remove_symlink
from .protocol import (
    DENSE_POINTS_PER_CAPSULE,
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
    encode_dense_capsules,
    encode_lidar_conf_payload,
    encode_standard_nodes,
)

__all__ = ["FakeS2", "FakeS2Stats", "default_fake_modes"]

log = logging.getLogger(__name__)

_RESET_BANNER = b"RP S2 LIDAR System.\r\nFirmware Ver 1.02 - rc0, HW Ver 18\r\nModel: 71\r\n"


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


class FakeS2:
    """Fake RPLIDAR S2 on a pty (see the module docstring).

    Args:
        ranges_provider: returns (points_per_rev,) ranges in metres at CCW angles 2*pi*i/points_per_rev;
            ``None`` = a circle of 4 m.
        points_per_rev: samples per revolution in the dense mode, a multiple of 40 (3200 = DenseBoost).
        rate_hz: revolutions per second.
        link_path: optional symlink to (re-)create to the pty slave (a udev-style stable name).
        modes: scan-mode table to report; default :func:`default_fake_modes`.
        typical_mode: id reported as typical; default the first dense mode.
        info: GET_INFO answer; default model 0x71 ("S2M1"), firmware 1.02, hardware 18.
        sample_rate: GET_SAMPLERATE answer.
        standard_decimation: the standard mode sends every k-th point of the provider's grid.
        start_capsule: capsule index (within a revolution) at which a scan starts, so that the first
            revolution the driver sees is partial, as on the real device.
        write_interval_s: the stream is written in chunks this far apart.
        seed: seed of the corruption values.
    """

    def __init__(
        self,
        ranges_provider: Optional[Callable[[], np.ndarray]] = None,
        points_per_rev: int = 3200,
        rate_hz: float = 10.0,
        *,
        link_path: Optional[str] = None,
        modes: Optional[Sequence[ScanMode]] = None,
        typical_mode: Optional[int] = None,
        info: Optional[DeviceInfo] = None,
        sample_rate: Optional[SampleRate] = None,
        max_distance_m: float = 30.0,
        standard_decimation: int = 2,
        start_capsule: int = 17,
        write_interval_s: float = 0.005,
        seed: int = 0,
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
        self.link_path = link_path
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
        self.write_interval_s = float(write_interval_s)
        self.stats = FakeS2Stats()
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._health = DeviceHealth(0, 0)
        self._health_sticky = False
        self._master: Optional[int] = None
        self._slave: Optional[int] = None
        self._slave_path: Optional[str] = None
        self._parser = RequestParser()
        self._requests: list[Request] = []
        self._motor_rpm: Optional[int] = None
        self._stream_kind: Optional[str] = None  # None | "dense" | "standard"
        self._stream_t0 = 0.0
        self._stream_units = 0  # capsules (dense) or nodes (standard) sent since the scan started
        self._stream_cache: dict[int, bytes] = {}
        self._stall_until = 0.0
        self._drop_left = 0
        self._corrupt_left = 0
        self._pending_banner_at: Optional[float] = None
        self._control: list[tuple[str, threading.Event]] = []
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._thread: Optional[threading.Thread] = None
        self._running = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> "FakeS2":
        if self._running:
            return self
        self._open_pty()
        self._running = True
        self._thread = threading.Thread(target=self._run, name="FakeS2", daemon=True)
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

    def __enter__(self) -> "FakeS2":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    async def __aenter__(self) -> "FakeS2":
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

    def drop_next(self, n_bytes: int) -> None:
        """Do not send the next ``n_bytes`` bytes (the stream shifts, as on a lossy link)."""
        with self._lock:
            self._drop_left += int(n_bytes)

    def stall(self, seconds: float) -> None:
        """Send no stream bytes for ``seconds`` (what was not sent is lost); commands are still answered."""
        with self._lock:
            self._stall_until = time.monotonic() + float(seconds)
        self._wake()

    def inject(self, data: bytes) -> None:
        """Send raw bytes now (subject to drop/corrupt)."""
        self._control_call(("inject", bytes(data)))

    def set_health(self, status: int, error_code: int = 0, sticky: bool = False) -> None:
        """Health reported by GET_HEALTH; RESET clears it back to OK unless ``sticky``."""
        with self._lock:
            self._health = DeviceHealth(int(status), int(error_code))
            self._health_sticky = bool(sticky)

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

    def _control_call(self, what: object) -> None:
        if not self._running:
            self._do_control(what)
            return
        done = threading.Event()
        with self._lock:
            self._control.append((what, done))  # type: ignore[arg-type]
        self._wake()
        if not done.wait(timeout=5.0):
            raise RuntimeError("FakeS2 thread did not answer")

    def _do_control(self, what: object) -> None:
        if what == "disconnect":
            self._close_pty()
        elif what == "reconnect":
            if self._master is None:
                self._open_pty()
        elif isinstance(what, tuple) and what[0] == "inject":
            self._send(what[1])

    def _open_pty(self) -> None:
        self._master, self._slave, self._slave_path = open_raw_pty()
        self._parser = RequestParser()
        self._stream_kind = None
        if self.link_path is not None:
            atomic_symlink(self._slave_path, self.link_path)

    def _close_pty(self) -> None:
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
        self._stream_kind = None

    def _run(self) -> None:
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
        now = time.monotonic()
        timeout = 0.05
        if self._stream_kind is not None:
            timeout = self.write_interval_s
        if self._pending_banner_at is not None:
            timeout = min(timeout, max(0.0, self._pending_banner_at - now))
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
            except BlockingIOError:
                data = b""
            except OSError:
                data = b""  # EIO: no slave open right now; harmless, the fake keeps its own slave fd
            if data:
                for req in self._parser.feed(data):
                    self._handle(req)
                self.stats.bad_requests = self._parser.bad_checksums
        now = time.monotonic()
        if self._pending_banner_at is not None and now >= self._pending_banner_at:
            self._pending_banner_at = None
            self._send(_RESET_BANNER)
        if self._stream_kind is not None and self._master is not None:
            self._stream(now)

    # requests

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
            with self._lock:
                if not self._health_sticky:
                    self._health = DeviceHealth(0, 0)
            self._pending_banner_at = time.monotonic() + 0.02
        elif cmd == Command.GET_INFO:
            self._respond(AnswerType.DEVINFO, self.info.encode())
        elif cmd == Command.GET_HEALTH:
            with self._lock:
                health = self._health
            self._respond(AnswerType.DEVHEALTH, health.encode())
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

    # streaming

    def _start_stream(self, kind: str) -> None:
        if kind == "dense":
            self._send(ResponseDescriptor(84, SendMode.MULTIPLE, AnswerType.MEASUREMENT_DENSE_CAPSULED).encode())
        else:
            self._send(ResponseDescriptor(5, SendMode.MULTIPLE, AnswerType.MEASUREMENT).encode())
        self._stream_kind = kind
        self._stream_t0 = time.monotonic()
        self._stream_units = 0
        self._stream_cache = {}

    def _units_per_rev(self) -> int:
        if self._stream_kind == "dense":
            return self.points_per_rev // DENSE_POINTS_PER_CAPSULE
        return self.points_per_rev // self.standard_decimation

    def _device_distances_mm(self) -> np.ndarray:
        """(points_per_rev,) mm in device (clockwise) order: index j <-> cw angle 360*j/N."""
        n = self.points_per_rev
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

    def _unit_bytes(self, unit: int) -> bytes:
        per_rev = self._units_per_rev()
        size = 84 if self._stream_kind == "dense" else 5
        if self._stream_kind == "dense":
            offset = self.start_capsule
        else:
            offset = self.start_capsule * DENSE_POINTS_PER_CAPSULE // self.standard_decimation
        rev, idx = divmod(unit + offset, per_rev)
        data = self._revolution_bytes(rev)
        return data[idx * size : (idx + 1) * size]

    def _stream(self, now: float) -> None:
        per_rev = self._units_per_rev()
        period = 1.0 / (self.rate_hz * per_rev)
        due = int((now - self._stream_t0) / period)
        with self._lock:
            stalled = now < self._stall_until
        if stalled or due - self._stream_units > int(0.2 / period):
            # a stalled or starved device does not buffer: skip what it would have sent
            self._stream_units = due
            return
        chunks = []
        while self._stream_units < due:
            unit = self._stream_units
            b = self._unit_bytes(unit)
            if self._stream_kind == "dense" and unit == 0:
                b = self._with_start_flag(b)
            chunks.append(b)
            self._stream_units += 1
        if chunks:
            if self._stream_kind == "dense":
                self.stats.capsules_sent += len(chunks)
            else:
                self.stats.nodes_sent += len(chunks)
            self._send(b"".join(chunks))

    @staticmethod
    def _with_start_flag(capsule: bytes) -> bytes:
        arr = np.frombuffer(capsule, np.uint8)
        start = int(arr[2]) | ((int(arr[3]) & 0x7F) << 8)
        dist = arr[4:].view("<u2").reshape(1, DENSE_POINTS_PER_CAPSULE)
        return encode_dense_capsules(np.array([start]), dist, np.array([True]))

    def _send(self, data: bytes) -> None:
        if self._master is None or not data:
            return
        with self._lock:
            drop = min(self._drop_left, len(data))
            self._drop_left -= drop
            data = data[drop:]
            self.stats.bytes_dropped += drop
            nc = min(self._corrupt_left, len(data))
            self._corrupt_left -= nc
        if nc:
            arr = bytearray(data)
            masks = self._rng.integers(1, 256, size=nc)
            for i in range(nc):
                arr[i] ^= int(masks[i])
            data = bytes(arr)
            self.stats.bytes_corrupted += nc
        if not data:
            return
        try:
            written = os.write(self._master, data)
        except BlockingIOError:
            written = 0
        except OSError:
            written = 0
        self.stats.bytes_sent += written
        self.stats.overrun_bytes += len(data) - written


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m drivers.rplidar --link /tmp/rplidar``: run a fake S2 until killed (or --seconds).

    Prints the port to open on the first line, and the fake's counters on exit.
    """
    import argparse
    import signal

    ap = argparse.ArgumentParser(description="Fake RPLIDAR S2 on a pseudo-terminal")
    ap.add_argument("--link", default=None, help="symlink to create to the pty slave (e.g. /tmp/rplidar)")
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

