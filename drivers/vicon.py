"""Vicon Tracker "UDP Object Stream": codec, asyncio receiver behind :class:`PoseSource`, fake sender.

Wire format (``docs/wire-formats.md`` section 2; third-party parsers agree, no official spec):
``<IB`` = u32 frame_number, u8 item count; then per item ``<BH`` = u8 item_id (0 = object), u16
item_data_size, then item_data_size bytes. An object item (size 72) is ``<24s6d``: name (NUL padded),
tx, ty, tz in mm, rx, ry, rz in rad ("Euler XYZ"). One object = 80 bytes with its item header.
Unknown item ids are skipped by their size; bytes after the declared items are ignored.

Unverified, hence configurable (:class:`ViconConfig`):

* the Euler convention. ``"xyz_intrinsic"``: R = Rx(rx) Ry(ry) Rz(rz) (rotate about x, then the new
  y, then the new z); ``"xyz_extrinsic"``: R = Rz(rz) Ry(ry) Rx(rx) (about the fixed axes x, y, z);
  ``"z"``: yaw = rz. Heading is the direction of the body x axis in the world xy-plane,
  ``atan2(R[1,0], R[0,0])``; for a level robot (rx = ry = 0) all three give rz.
* how occlusion is reported: an object that is absent, non-finite or (``zero_pose_is_occluded``)
  exactly all-zero does not update the pose; staleness is left to the consumer via
  :attr:`Pose2D.stamp_s` (arrival time) and ``frame_number`` progress.

Trust (UDP has no authentication): the socket binds ``host`` (the interface facing the Tracker) without
``SO_REUSEADDR``/``SO_REUSEPORT``, so no other local process can bind the port while the receiver runs
and take the packets; packets whose source address is not in ``allowed_sources`` (when set) are
dropped and counted. :meth:`ViconConfig.check_exposure` refuses the wildcard host without an
allow-list.

Frame numbers (checked on every well-formed packet from an allowed source, with or without our
object): the stream is *in sequence* when the frame number advances by at least 1 and at most
``frame_jump_margin + max_frame_rate_hz * (time since the last in-sequence packet)`` (modulo 2**32).
A duplicate or older number is dropped (``out_of_order``), a larger jump too (``frame_jumps``): one
spoofed 0xFFFFFFFF cannot lock the genuine stream out. Rejected packets never refresh the sequence,
so while the genuine stream flows no packet can re-synchronise it. Re-synchronisation (a Tracker
restart, which starts again from a small number) happens only after ``frame_reset_after_s`` without
an in-sequence packet: the next well-formed packet is then taken whatever its number (``restarts``).

Conflicts (never a silent takeover; :attr:`ViconReceiver.conflict`, counted in ``conflicts``): a
second stream for the object is told from a restart, a duplicate or a lone spoofed packet by its
shape. While one stream is accepted, ``conflict_after_packets`` rejected packets (older, equal or
too far ahead, not byte-identical to the last accepted one) whose own frame numbers advance like a
stream, interleaved with accepted ones, are ``"two streams"`` (a forged Tracker address 50 frames
ahead takes the sequence and drops the genuine packets as out of order: here that is a conflict);
accepted packets that change their source address twice (back and forth between allowed
addresses) within ``frame_reset_after_s`` are ``"two sources"`` (one change is a Tracker that
moved); frame numbers that advance by more than
``frame_jump_margin + max_frame_rate_hz * elapsed`` between any two in-sequence packets since the
last re-synchronisation (each step within the per-packet bound) are
``"frame counter ahead of the clock"`` and are dropped (``frame_jumps``). While a conflict stands
no pose is published (``conflicted``: which stream is genuine cannot be told); it stands until
``frame_reset_after_s`` passes without new evidence. The consumer latches it (``pose conflict``).
"""

from __future__ import annotations

import abc
import asyncio
import ipaddress
import logging
import math
import socket
import struct
import threading
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Optional, Union

from ._util import Fanout, RateLimitedLogger, name_os_thread

__all__ = [
    "DEFAULT_PORT",
    "ViconPacketError",
    "ViconObject",
    "ObjectStreamFrame",
    "encode_object_stream",
    "parse_object_stream",
    "yaw_from_euler_xyz",
    "Pose2D",
    "PoseSource",
    "ViconConfig",
    "ViconExposureError",
    "ViconStats",
    "ViconReceiver",
    "FakeViconSender",
]

log = logging.getLogger(__name__)

DEFAULT_PORT = 51001
_HEADER = struct.Struct("<IB")
_ITEM_HEADER = struct.Struct("<BH")
_OBJECT = struct.Struct("<24s6d")
OBJECT_ITEM_ID = 0
OBJECT_ITEM_SIZE = _OBJECT.size  # 72

EulerConvention = Literal["xyz_intrinsic", "xyz_extrinsic", "z"]
_FRAME_MODULO = 1 << 32
_WILDCARD_HOSTS = ("0.0.0.0", "")


class ViconPacketError(ValueError):
    """A datagram that is not a well-formed UDP Object Stream packet."""


class ViconExposureError(ValueError):
    """The receiver would accept poses from any host on the network."""


@dataclass(frozen=True)
class ViconObject:
    """One object item: translation in mm and rotation in rad ("Euler XYZ"), as sent."""

    name: str
    translation_mm: tuple[float, float, float]
    rotation_rad: tuple[float, float, float]


@dataclass(frozen=True)
class ObjectStreamFrame:
    frame_number: int
    objects: tuple[ViconObject, ...]
    skipped_items: int = 0  # items with an unknown id

    def find(self, name: str) -> Optional[ViconObject]:
        for obj in self.objects:
            if obj.name == name:
                return obj
        return None


ObjectLike = Union[ViconObject, tuple]


def encode_object_stream(frame_number: int, objects: Sequence[ObjectLike],
                         extra_items: Sequence[tuple[int, bytes]] = ()) -> bytes:
    """One UDP Object Stream datagram.

    Args:
        frame_number: u32.
        objects: :class:`ViconObject` or ``(name, (tx, ty, tz) mm, (rx, ry, rz) rad)`` tuples.
        extra_items: ``(item_id, data)`` items appended after the objects (unknown types, for tests).
    """
    parts = []
    count = 0
    for obj in objects:
        if not isinstance(obj, ViconObject):
            name, t, r = obj
            obj = ViconObject(str(name), tuple(map(float, t)), tuple(map(float, r)))  # type: ignore[arg-type]
        raw = obj.name.encode("ascii")
        if len(raw) > 24:
            raise ValueError(f"object name longer than 24 bytes: {obj.name!r}")
        parts.append(_ITEM_HEADER.pack(OBJECT_ITEM_ID, OBJECT_ITEM_SIZE))
        parts.append(_OBJECT.pack(raw, *obj.translation_mm, *obj.rotation_rad))
        count += 1
    for item_id, data in extra_items:
        parts.append(_ITEM_HEADER.pack(item_id, len(data)) + bytes(data))
        count += 1
    if count > 255:
        raise ValueError("at most 255 items per packet")
    return _HEADER.pack(frame_number & 0xFFFFFFFF, count) + b"".join(parts)


def parse_object_stream(data: bytes) -> ObjectStreamFrame:
    """Parse one datagram. Raises :class:`ViconPacketError` on a truncated or inconsistent packet."""
    if len(data) < _HEADER.size:
        raise ViconPacketError(f"packet of {len(data)} bytes is shorter than the 5-byte header")
    frame_number, items = _HEADER.unpack_from(data, 0)
    pos = _HEADER.size
    objects = []
    skipped = 0
    for i in range(items):
        if pos + _ITEM_HEADER.size > len(data):
            raise ViconPacketError(f"item {i} of {items}: header truncated at byte {pos}")
        item_id, size = _ITEM_HEADER.unpack_from(data, pos)
        pos += _ITEM_HEADER.size
        if pos + size > len(data):
            raise ViconPacketError(f"item {i} of {items}: {size} data bytes declared, {len(data) - pos} left")
        if item_id == OBJECT_ITEM_ID:
            if size < OBJECT_ITEM_SIZE:
                raise ViconPacketError(f"object item {i} has {size} data bytes, expected {OBJECT_ITEM_SIZE}")
            raw_name, tx, ty, tz, rx, ry, rz = _OBJECT.unpack_from(data, pos)
            name = raw_name.split(b"\x00", 1)[0].decode("ascii", "replace")
            objects.append(ViconObject(name, (tx, ty, tz), (rx, ry, rz)))
        else:
            skipped += 1
        pos += size
    return ObjectStreamFrame(frame_number, tuple(objects), skipped)


def yaw_from_euler_xyz(rx: float, ry: float, rz: float, convention: EulerConvention = "xyz_intrinsic") -> float:
    """Heading (rad, CCW about world z, in (-pi, pi]) of the body x axis for the given Euler angles."""
    if convention == "z":
        return math.atan2(math.sin(rz), math.cos(rz))
    cx, sx = math.cos(rx), math.sin(rx)
    cy, sy = math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    if convention == "xyz_intrinsic":  # R = Rx Ry Rz
        r00 = cy * cz
        r10 = cx * sz + sx * sy * cz
    elif convention == "xyz_extrinsic":  # R = Rz Ry Rx
        r00 = cz * cy
        r10 = sz * cy
    else:
        raise ValueError(f"unknown Euler convention {convention!r}")
    return math.atan2(r10, r00)


def _wrap_pi(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True)
class Pose2D:
    """Planar pose in the Vicon world frame (REP-103: x, y in metres, yaw CCW in rad, (-pi, pi]).

    ``stamp_s`` is ``time.monotonic()`` at arrival; ``frame_number`` is the Tracker's.
    """

    x_m: float
    y_m: float
    yaw_rad: float
    stamp_s: float
    frame_number: int


class PoseSource(abc.ABC):
    """A source of :class:`Pose2D` (Vicon here; the DataStream SDK or a simulator elsewhere)."""

    @abc.abstractmethod
    async def start(self) -> None: ...

    @abc.abstractmethod
    async def stop(self) -> None: ...

    @abc.abstractmethod
    def latest(self) -> Optional[Pose2D]:
        """The most recent pose, or None before the first one. Check ``stamp_s`` for staleness."""

    async def poses(self) -> AsyncIterator[Pose2D]:
        """New poses as they arrive (optional; the default polls :meth:`latest` at 200 Hz)."""
        last: Optional[Pose2D] = None
        while True:
            p = self.latest()
            if p is not None and p is not last:
                last = p
                yield p
            await asyncio.sleep(0.005)

    async def __aenter__(self) -> PoseSource:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()


@dataclass(frozen=True)
class ViconConfig:
    """Vicon UDP Object Stream receiver.

    Attributes:
        host / port: bind address: the robot's IPv4 address on the interface facing the Tracker (the
            Tracker sends to it; default port 51001; port 0 = any free port, for tests). ``0.0.0.0``
            binds every interface; see :meth:`check_exposure`.
        allowed_sources: source addresses accepted (IPv4 addresses or CIDR networks, e.g.
            ``["192.168.10.5"]`` for the Tracker PC); empty = any source. Others are dropped and counted.
        object_name: the Tracker object to follow (exact, case-sensitive).
        euler_convention: see the module docstring [unverified].
        yaw_offset_rad: added to the heading (object model axis vs. robot x axis).
        frame_reset_after_s: re-synchronise on any frame number after this long without an
            in-sequence packet (a Tracker restart).
        max_frame_rate_hz: upper bound of the Tracker's frame rate (the camera rate, frames per
            second; the UDP stream may skip frames); bounds the frame-number jump per second.
        frame_jump_margin: frames a packet may jump beyond ``max_frame_rate_hz * elapsed``.
        conflict_after_packets: rejected packets of a second, interleaved stream that make a
            conflict (module docstring).
        zero_pose_is_occluded: an exactly all-zero pose does not update [unverified occlusion report].
        receive_buffer_bytes: SO_RCVBUF request (0 = system default).
    """

    host: str = "0.0.0.0"
    port: int = field(default=DEFAULT_PORT, metadata={"range": (0, 65535)})
    allowed_sources: tuple[str, ...] = ()
    object_name: str = "robot"
    euler_convention: EulerConvention = "xyz_intrinsic"
    yaw_offset_rad: float = field(default=0.0, metadata={"range": (-math.pi, math.pi)})
    frame_reset_after_s: float = field(default=0.5, metadata={"range": (0.0, 60.0)})
    max_frame_rate_hz: float = field(default=2000.0, metadata={"range": (1.0, 100000.0)})
    frame_jump_margin: int = field(default=100, metadata={"range": (1, 1 << 30)})
    conflict_after_packets: int = field(default=3, metadata={"range": (2, 1000)})
    zero_pose_is_occluded: bool = True
    receive_buffer_bytes: int = field(default=0, metadata={"range": (0, 1 << 26)})

    def __post_init__(self) -> None:
        try:
            ipaddress.IPv4Address(self.host or "0.0.0.0")
        except ValueError:
            raise ValueError(f"host: {self.host!r} is not an IPv4 address (bind an interface address)") from None
        object.__setattr__(self, "allowed_sources", tuple(self.allowed_sources))
        self.source_networks()  # validates every entry

    def source_networks(self) -> tuple[ipaddress.IPv4Network, ...]:
        """``allowed_sources`` parsed (a bare address is a /32 network)."""
        nets = []
        for i, entry in enumerate(self.allowed_sources):
            try:
                nets.append(ipaddress.IPv4Network(entry, strict=False))
            except ValueError:
                raise ValueError(f"allowed_sources[{i}]: {entry!r} is not an IPv4 address or network") from None
        return tuple(nets)

    def check_exposure(self) -> None:
        """Refuse a receiver that takes poses from anyone: ``host`` is the wildcard (every interface)
        and ``allowed_sources`` is empty. Raises :class:`ViconExposureError` with what to set."""
        if self.host in _WILDCARD_HOSTS and not self.allowed_sources:
            raise ViconExposureError(
                f"Vicon receiver binds {self.host or '0.0.0.0'}:{self.port} on every interface and accepts any "
                "source: any host that can reach this UDP port can send poses that the robot follows. Set "
                "host to the robot's address on the interface facing the Tracker and allowed_sources to the "
                "Tracker PC's address (e.g. allowed_sources: [192.168.10.5]).")


@dataclass
class ViconStats:
    """Counters since the receiver was created; every packet lands in exactly one of ``accepted``,
    ``foreign_source``, ``malformed``, ``out_of_order``, ``frame_jumps``, ``missing``, ``occluded``,
    ``conflicted``."""

    packets: int = 0
    foreign_source: int = 0  # source address not in allowed_sources
    malformed: int = 0
    accepted: int = 0  # poses published
    out_of_order: int = 0  # duplicate or older frame numbers
    frame_jumps: int = 0  # frame number too far ahead (spoofed, or a burst beyond the bound)
    restarts: int = 0  # re-synchronised after frame_reset_after_s (Tracker restarted)
    missing: int = 0  # in sequence, without our object
    occluded: int = 0  # our object, but a non-finite or all-zero pose
    conflicts: int = 0  # conflicts found (module docstring), each counted once when it starts
    conflicted: int = 0  # in sequence, but not published while a conflict stands


#: Linux's SO_TIMESTAMPNS (the kernel's receive time of each datagram, CLOCK_REALTIME, as a timespec).
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")


def _kernel_age_s(ancillary: list) -> Optional[float]:
    """How long ago the kernel received the datagram (from its SO_TIMESTAMPNS), or None."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return time.time() - (sec + nsec * 1e-9)
    return None


class ViconReceiver(PoseSource):
    """Asyncio receiver of the UDP Object Stream for one object.

    :meth:`handle_datagram` is the whole per-packet logic (also usable without a socket). It never
    raises: rejected packets are counted in :attr:`stats` and logged at most every few seconds.
    ``clock`` stamps arriving packets (seconds, default ``time.monotonic``): the clock's time when
    the socket is read, less how long ago the kernel received the datagram (``SO_TIMESTAMPNS``), so
    that a busy event loop does not shift the poses in time (in the real-time simulator at load 8
    the loop read packets up to 70 ms after they arrived, p99 45 ms: at 1 m/s that is 4.5 cm of
    disagreement with the wheels at each end of the check's window).
    """

    def __init__(self, config: Optional[ViconConfig] = None, clock: Callable[[], float] = time.monotonic):
        self.config = config or ViconConfig()
        self.clock = clock
        self.stats = ViconStats()
        self._sources = self.config.source_networks()
        self._latest: Optional[Pose2D] = None
        self._last_frame: Optional[int] = None
        self._last_in_sequence_s = -math.inf
        self._last_data = b""  # the last in-sequence packet (a byte-identical copy is a duplicate, not a stream)
        self._last_source: Optional[str] = None
        self._source_changes: list[float] = []  # when the accepted packets' source address changed
        self._shadow: Optional[tuple[int, float]] = None  # the rejected stream's last (frame, stamp)
        self._shadow_run = 0  # its packets so far
        self._interleaved = 0  # in-sequence packets since it began
        self._unwrapped = 0  # frames advanced since the last re-synchronisation
        self._rate_floor = math.inf  # the least (unwrapped frame - max_frame_rate_hz x stamp) since then
        self.conflict: Optional[str] = None  # the standing conflict (module docstring), None when there is none
        self._conflict_s = -math.inf
        self._sock: Optional[socket.socket] = None
        self._poses: Fanout[Pose2D] = Fanout(1)
        self._rlog = RateLimitedLogger(log)

    async def start(self) -> None:
        if self._sock is not None:
            return
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # no SO_REUSEADDR / SO_REUSEPORT: while we hold the port, no other process can bind it
            if self.config.receive_buffer_bytes:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.config.receive_buffer_bytes)
            sock.bind((self.config.host, self.config.port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        try:
            sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError:  # not Linux: stamped when read
            pass
        self._sock = sock
        loop.add_reader(sock.fileno(), self._readable)

    def _readable(self) -> None:
        """Every datagram waiting on the socket (called by the event loop)."""
        sock = self._sock
        for _ in range(256):  # bounded: the loop's other tasks go on under a flood
            if sock is None:
                return
            try:
                data, ancillary, _flags, addr = sock.recvmsg(65535, socket.CMSG_SPACE(_TIMESPEC.size))
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.debug("Vicon socket error: %s", exc)
                return
            now = self.clock()
            age = _kernel_age_s(ancillary)
            self.handle_datagram(data, now if age is None else now - min(max(age, 0.0), 1.0), addr)

    async def stop(self) -> None:
        if self._sock is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._sock.fileno())
            except RuntimeError:
                pass
            self._sock.close()
            self._sock = None
        self._poses.close()

    @property
    def local_address(self) -> Optional[tuple[str, int]]:
        """The bound (host, port), e.g. to learn the port when ``port`` is 0."""
        if self._sock is None:
            return None
        return self._sock.getsockname()[:2]

    def latest(self) -> Optional[Pose2D]:
        return self._latest

    async def poses(self) -> AsyncIterator[Pose2D]:
        """Each accepted pose (a slow consumer gets the newest one; ends after :meth:`stop`)."""
        async for pose in self._poses.subscribe():
            yield pose

    def handle_datagram(self, data: bytes, stamp_s: float,
                        source: Optional[tuple] = None) -> Optional[Pose2D]:
        """Process one datagram received at ``stamp_s`` (s) from ``source`` (``(host, port)``; None =
        unknown, refused when ``allowed_sources`` is set); returns the new pose if one was accepted."""
        self.stats.packets += 1
        if not self._source_allowed(source):
            self.stats.foreign_source += 1
            self._rlog.log(logging.WARNING, "source", "Vicon packet from %s dropped: not in allowed_sources",
                           source[0] if source else "an unknown source")
            return None
        try:
            frame = parse_object_stream(data)
        except ViconPacketError as exc:
            self.stats.malformed += 1
            self._rlog.log(logging.WARNING, "malformed", "malformed Vicon packet dropped: %s", exc)
            return None
        if not self._in_sequence(frame.frame_number, stamp_s):
            self._rejected(frame.frame_number, stamp_s, data)
            return None
        self._accepted_packet(stamp_s, data, source)
        if self.conflict is not None and stamp_s - self._conflict_s >= self.config.frame_reset_after_s:
            self._rlog.log(logging.WARNING, "conflict-end", "Vicon conflict (%s) over after %.2f s without evidence",
                           self.conflict, stamp_s - self._conflict_s)
            self.conflict = None
        if self.conflict is not None:
            self.stats.conflicted += 1
            return None
        obj = frame.find(self.config.object_name)
        if obj is None:
            self.stats.missing += 1
            return None
        cfg = self.config
        values = obj.translation_mm + obj.rotation_rad
        if not all(math.isfinite(v) for v in values) or (cfg.zero_pose_is_occluded and not any(values)):
            self.stats.occluded += 1
            return None
        tx, ty, _tz = obj.translation_mm
        yaw = yaw_from_euler_xyz(*obj.rotation_rad, convention=cfg.euler_convention)
        pose = Pose2D(tx / 1000.0, ty / 1000.0, _wrap_pi(yaw + cfg.yaw_offset_rad), stamp_s, frame.frame_number)
        self._latest = pose
        self.stats.accepted += 1
        self._poses.publish(pose)
        return pose

    def _source_allowed(self, source: Optional[tuple]) -> bool:
        if not self._sources:
            return True
        if not source:
            return False
        try:
            addr = ipaddress.IPv4Address(source[0])
        except ValueError:
            return False
        return any(addr in net for net in self._sources)

    def max_frame_jump(self, elapsed_s: float) -> int:
        """Largest frame-number step accepted ``elapsed_s`` after the last in-sequence packet."""
        return self.config.frame_jump_margin + int(math.ceil(self.config.max_frame_rate_hz * max(0.0, elapsed_s)))

    def _found_conflict(self, reason: str, stamp_s: float) -> None:
        if self.conflict is None:
            self.stats.conflicts += 1
            log.warning("Vicon conflict: %s (object %r): no pose is published while it stands", reason, self.config.object_name)
        self.conflict = self.conflict or reason
        self._conflict_s = stamp_s

    def _rejected(self, frame_number: int, stamp_s: float, data: bytes) -> None:
        """A well-formed packet that the sequence refused: evidence of a second stream when such
        packets advance like a stream, interleaved with accepted ones."""
        if data == self._last_data:
            return  # the network delivered the last packet twice
        sh = self._shadow
        if sh is not None:
            step = (frame_number - sh[0]) % _FRAME_MODULO
            elapsed = stamp_s - sh[1]
            advancing = 0 < step <= self.max_frame_jump(elapsed) and elapsed < self.config.frame_reset_after_s
        else:
            advancing = False
        if advancing:
            self._shadow_run += 1
        else:
            self._shadow_run, self._interleaved = 1, 0
        self._shadow = (frame_number, stamp_s)
        if self._shadow_run >= self.config.conflict_after_packets and self._interleaved >= self.config.conflict_after_packets - 1:
            self._found_conflict("two streams", stamp_s)

    def _accepted_packet(self, stamp_s: float, data: bytes, source: Optional[tuple]) -> None:
        """An in-sequence packet: sources that alternate are a conflict."""
        host = source[0] if source else None
        if self._last_source is not None and host != self._last_source:
            self._source_changes = [t for t in self._source_changes if stamp_s - t < self.config.frame_reset_after_s] + [stamp_s]
            if len(self._source_changes) >= 2:
                self._found_conflict("two sources", stamp_s)
        self._last_source = host
        self._last_data = data
        self._interleaved += 1

    def _in_sequence(self, frame_number: int, stamp_s: float) -> bool:
        """Frame-number check (module docstring); counts and logs a rejection, records an acceptance."""
        if self._last_frame is not None:
            elapsed = stamp_s - self._last_in_sequence_s
            step = (frame_number - self._last_frame) % _FRAME_MODULO
            plausible = 0 < step <= self.max_frame_jump(elapsed)
            if not plausible and elapsed >= self.config.frame_reset_after_s:
                self.stats.restarts += 1
                self._rlog.log(logging.WARNING, "resync", "Vicon frame numbers re-synchronised at %d (was %d) "
                               "after %.2f s without an in-sequence packet", frame_number, self._last_frame, elapsed)
            elif step == 0 or step >= _FRAME_MODULO // 2:
                self.stats.out_of_order += 1
                return False
            elif not plausible:
                self.stats.frame_jumps += 1
                self._rlog.log(logging.WARNING, "jump", "Vicon frame %d dropped: %d frames ahead of %d within "
                               "%.3f s", frame_number, step, self._last_frame, elapsed)
                return False
        step = 0 if self._last_frame is None else (frame_number - self._last_frame) % _FRAME_MODULO
        resync = self._last_frame is None or step >= _FRAME_MODULO // 2 or stamp_s - self._last_in_sequence_s >= self.config.frame_reset_after_s
        # Since the last re-synchronisation the frames may advance at most frame_jump_margin +
        # max_frame_rate_hz x elapsed between ANY two packets, not only successive ones: with
        # g = frame - rate x stamp that is g_now - min(g) <= margin.
        unwrapped = 0 if resync else self._unwrapped + step
        g = unwrapped - self.config.max_frame_rate_hz * stamp_s
        if not resync and g - self._rate_floor > self.config.frame_jump_margin:
            self.stats.frame_jumps += 1  # each step within the bound, the sum not: a counter running ahead of the clock
            self._found_conflict("frame counter ahead of the clock", stamp_s)
            return False
        self._unwrapped = unwrapped
        self._rate_floor = g if resync else min(self._rate_floor, g)
        self._last_frame = frame_number
        self._last_in_sequence_s = stamp_s
        return True


PoseProvider = Callable[[], Optional[tuple[float, float, float]]]


class FakeViconSender:
    """Sends real UDP Object Stream packets to ``(host, port)``.

    Args:
        host, port: destination (the receiver's bound address).
        pose_provider: returns ``(x_m, y_m, yaw_rad)`` or ``None`` (object absent: occluded).
        rate_hz: send rate of the background thread (:meth:`start`); :meth:`send_once` sends now.
        object_name: name in the packets; ``extra_objects`` are other objects included in each packet.
        z_m: height sent.
        start_frame: first frame number.
        source_host: bind the sending socket to this local address (e.g. ``127.0.0.2`` on loopback, to
            play a second, untrusted sender); None = the system's choice.

    Faults: :meth:`send_malformed` (a truncated packet), :meth:`send_raw`, :meth:`pause` /
    :meth:`resume`, ``repeat_frame_number`` (send the same frame number again: a frozen Tracker).
    The rotation is sent as ``(0, 0, yaw)``, identical in every Euler convention.
    """

    def __init__(
        self,
        host: str,
        port: int,
        pose_provider: PoseProvider,
        rate_hz: float = 100.0,
        object_name: str = "robot",
        extra_objects: Sequence[ObjectLike] = (),
        z_m: float = 0.0,
        start_frame: int = 1,
        source_host: Optional[str] = None,
    ):
        self.address = (host, int(port))
        self.pose_provider = pose_provider
        self.rate_hz = float(rate_hz)
        self.object_name = object_name
        self.extra_objects = tuple(extra_objects)
        self.z_m = float(z_m)
        self.frame_number = int(start_frame)
        self.repeat_frame_number = False
        self.packets_sent = 0
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if source_host is not None:
            self._sock.bind((source_host, 0))
        self._paused = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def packet(self, frame_number: Optional[int] = None) -> bytes:
        """The next packet's bytes (without sending it)."""
        pose = self.pose_provider()
        objects: list[ObjectLike] = []
        if pose is not None:
            x, y, yaw = pose
            objects.append((self.object_name, (x * 1e3, y * 1e3, self.z_m * 1e3), (0.0, 0.0, yaw)))
        objects.extend(self.extra_objects)
        return encode_object_stream(self.frame_number if frame_number is None else frame_number, objects)

    def send_once(self) -> int:
        """Send one packet now; returns its frame number."""
        fn = self.frame_number
        self.send_raw(self.packet(fn))
        if not self.repeat_frame_number:
            self.frame_number = (self.frame_number + 1) & 0xFFFFFFFF
        return fn

    def send_raw(self, data: bytes) -> None:
        self._sock.sendto(data, self.address)
        self.packets_sent += 1

    def send_malformed(self, kind: str = "truncated") -> None:
        """Send a broken packet: ``"truncated"`` (a cut object item), ``"short"`` (3 bytes) or
        ``"bad_size"`` (an object item declaring 10 data bytes)."""
        if kind == "truncated":
            data = self.packet()[:40]
        elif kind == "short":
            data = b"\x01\x00\x00"
        elif kind == "bad_size":
            data = _HEADER.pack(self.frame_number, 1) + _ITEM_HEADER.pack(OBJECT_ITEM_ID, 10) + bytes(10)
        else:
            raise ValueError(f"unknown malformed kind {kind!r}")
        self.send_raw(data)

    def pause(self) -> None:
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()

    def start(self) -> FakeViconSender:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="fake-vicon", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self._sock.close()

    def __enter__(self) -> FakeViconSender:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        name_os_thread()
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            if not self._paused.is_set():
                try:
                    self.send_once()
                except OSError as exc:
                    log.debug("FakeViconSender send failed: %s", exc)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind: do not burst
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))
