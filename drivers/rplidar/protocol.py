"""RPLIDAR S2 serial protocol: requests, response descriptors and the answers to the query commands
(a pure codec over bytes, no I/O).

This module is the conversation: the command bytes and their payloads, the ``A5 5A`` response
descriptor and its answer types, and the small fixed answers (GET_INFO, GET_HEALTH, GET_SAMPLERATE,
GET_LIDAR_CONF and the scan modes it enumerates). The measurement stream that follows a scan
request, dense capsules and standard nodes, lives in :mod:`drivers.rplidar.capsules`; the seam is the
one of the vendor SDK, which keeps its commands and descriptors (``sl_lidar_cmd.h``) apart from the
node unpackers (``dataunpacker/``): the conversation is request/response and changes with the
firmware's command set, the unpackers are a streaming, vectorised hot path that changes with the
measurement formats. The unpackers' names are re-exported here, so imports from this module keep
working.

Everything here is deterministic and side-effect free, so the asyncio driver
(:mod:`drivers.rplidar.driver`), the fake device (:mod:`drivers.rplidar.fake`) and the tests share one
implementation of the wire format (``docs/wire-formats.md``, RPLIDAR section).

Conventions: all multi-byte fields are little-endian.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Optional

import numpy as np

from .capsules import (  # re-exported: the unpackers lived here before they had their own module
    DENSE_CAPSULE_LEN,
    DENSE_POINTS_PER_CAPSULE,
    STANDARD_NODE_LEN,
    DenseCapsuleDecoder,
    PointBatch,
    StandardNodeDecoder,
    SweepTracker,
    encode_dense_capsules,
    encode_standard_nodes,
    max_capsule_pair_diff_deg,
)

__all__ = [
    "SYNC_BYTE",
    "SYNC_BYTE2",
    "DESCRIPTOR_LEN",
    "Command",
    "AnswerType",
    "ConfType",
    "SendMode",
    "HealthStatus",
    "ProtocolError",
    "xor_checksum",
    "encode_request",
    "Request",
    "RequestParser",
    "ResponseDescriptor",
    "DeviceInfo",
    "DeviceHealth",
    "SampleRate",
    "ScanMode",
    "encode_lidar_conf_request",
    "encode_lidar_conf_payload",
    "decode_lidar_conf_payload",
    "encode_express_scan_request",
    "encode_motor_speed_request",
    # from .capsules
    "DENSE_CAPSULE_LEN",
    "DENSE_POINTS_PER_CAPSULE",
    "STANDARD_NODE_LEN",
    "encode_dense_capsules",
    "encode_standard_nodes",
    "PointBatch",
    "SweepTracker",
    "DenseCapsuleDecoder",
    "StandardNodeDecoder",
    "max_capsule_pair_diff_deg",
]

SYNC_BYTE = 0xA5
SYNC_BYTE2 = 0x5A
DESCRIPTOR_LEN = 7


class Command(IntEnum):
    """Request command bytes. ``cmd & 0x80`` means the request carries a payload."""

    STOP = 0x25
    RESET = 0x40
    SCAN = 0x20
    FORCE_SCAN = 0x21
    EXPRESS_SCAN = 0x82
    GET_INFO = 0x50
    GET_HEALTH = 0x52
    GET_SAMPLERATE = 0x59
    GET_LIDAR_CONF = 0x84
    HQ_MOTOR_SPEED_CTRL = 0xA8


class AnswerType(IntEnum):
    """The type byte of a response descriptor."""

    DEVINFO = 0x04
    DEVHEALTH = 0x06
    SAMPLE_RATE = 0x15
    GET_LIDAR_CONF = 0x20
    MEASUREMENT = 0x81  # standard 5-byte nodes
    MEASUREMENT_CAPSULED = 0x82  # legacy express capsules (not decoded here)
    MEASUREMENT_HQ = 0x83  # HQ nodes (not decoded here)
    MEASUREMENT_CAPSULED_ULTRA = 0x84  # ultra capsules (not decoded here)
    MEASUREMENT_DENSE_CAPSULED = 0x85  # dense capsules, the S2's DenseBoost


class ConfType(IntEnum):
    """GET_LIDAR_CONF configuration entry types."""

    SCAN_MODE_COUNT = 0x70  # u16
    SCAN_MODE_US_PER_SAMPLE = 0x71  # u32 Q8 microseconds, per mode
    SCAN_MODE_MAX_DISTANCE = 0x74  # u32 Q8 metres, per mode
    SCAN_MODE_ANS_TYPE = 0x75  # u8 answer type, per mode
    SCAN_MODE_TYPICAL = 0x7C  # u16 mode id
    SCAN_MODE_NAME = 0x7F  # NUL-terminated ASCII, per mode


class SendMode(IntEnum):
    SINGLE = 0
    MULTIPLE = 1  # packets of `size` bytes repeat until STOP


class HealthStatus(IntEnum):
    OK = 0
    WARNING = 1
    ERROR = 2


class ProtocolError(ValueError):
    """Bytes that do not form the expected protocol element."""


def xor_checksum(data: bytes) -> int:
    """XOR of every byte (the request checksum, and the dense-capsule checksum over b2..b83)."""
    if not data:
        return 0
    return int(np.bitwise_xor.reduce(np.frombuffer(bytes(data), np.uint8)))


# --------------------------------------------------------------------------------------------------
# Requests (host -> device)


def encode_request(command: int, payload: bytes = b"") -> bytes:
    """Bytes of one request.

    ``A5 cmd`` for commands without the 0x80 bit; otherwise ``A5 cmd size payload... checksum`` with
    checksum = XOR of every preceding byte.
    """
    command = int(command)
    if not 0 <= command <= 0xFF:
        raise ValueError(f"command must be a byte, got {command}")
    if command & 0x80 == 0:
        if payload:
            raise ValueError(f"command 0x{command:02X} carries no payload")
        return bytes((SYNC_BYTE, command))
    if len(payload) > 0xFF:
        raise ValueError(f"payload too long ({len(payload)} > 255 bytes)")
    head = bytes((SYNC_BYTE, command, len(payload))) + bytes(payload)
    return head + bytes((xor_checksum(head),))


@dataclass(frozen=True)
class Request:
    """One decoded request: ``command`` byte and ``payload`` (empty for payload-less commands)."""

    command: int
    payload: bytes = b""

    def encode(self) -> bytes:
        return encode_request(self.command, self.payload)


class RequestParser:
    """Incremental parser of the host -> device byte stream (used by the fake device).

    Bytes before a sync byte are skipped (counted in ``junk_bytes``); a request with a bad checksum is
    dropped (counted in ``bad_checksums``), as the device ignores it.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.junk_bytes = 0
        self.bad_checksums = 0

    def feed(self, data: bytes) -> list[Request]:
        self._buf += data
        out: list[Request] = []
        buf = self._buf
        while buf:
            if buf[0] != SYNC_BYTE:
                idx = buf.find(bytes((SYNC_BYTE,)))
                drop = len(buf) if idx < 0 else idx
                self.junk_bytes += drop
                del buf[:drop]
                continue
            if len(buf) < 2:
                break
            cmd = buf[1]
            if cmd & 0x80 == 0:
                out.append(Request(cmd))
                del buf[:2]
                continue
            if len(buf) < 3:
                break
            size = buf[2]
            total = 3 + size + 1
            if len(buf) < total:
                break
            frame = bytes(buf[:total])
            if xor_checksum(frame[:-1]) != frame[-1]:
                self.bad_checksums += 1
                del buf[:1]  # resync on the next sync byte
                continue
            out.append(Request(cmd, frame[3:-1]))
            del buf[:total]
        return out


def encode_lidar_conf_request(conf_type: int, mode: Optional[int] = None) -> bytes:
    """GET_LIDAR_CONF request: payload ``u32 type`` and, for per-mode entries, ``u16 mode``."""
    payload = struct.pack("<I", int(conf_type))
    if mode is not None:
        payload += struct.pack("<H", int(mode))
    return encode_request(Command.GET_LIDAR_CONF, payload)


def encode_express_scan_request(working_mode: int) -> bytes:
    """EXPRESS_SCAN request ``A5 82 05 mode 00 00 00 00 cs`` (mode = the enumerated mode id)."""
    return encode_request(Command.EXPRESS_SCAN, struct.pack("<BI", int(working_mode), 0))


def encode_motor_speed_request(rpm: int) -> bytes:
    """HQ_MOTOR_SPEED_CTRL ``{u16 rpm}`` (S-series; 0 = motor idle). 600 rpm -> ``A5 A8 02 58 02 55``."""
    return encode_request(Command.HQ_MOTOR_SPEED_CTRL, struct.pack("<H", int(rpm)))


# --------------------------------------------------------------------------------------------------
# Responses (device -> host)


@dataclass(frozen=True)
class ResponseDescriptor:
    """``A5 5A`` + u32 (size: 30 bits | send_mode: 2 bits << 30) + type byte."""

    size: int
    send_mode: int
    data_type: int

    def encode(self) -> bytes:
        if not 0 <= self.size < (1 << 30):
            raise ValueError(f"size out of range: {self.size}")
        word = self.size | ((self.send_mode & 0x3) << 30)
        return struct.pack("<BBIB", SYNC_BYTE, SYNC_BYTE2, word, self.data_type)

    @classmethod
    def decode(cls, data: bytes) -> ResponseDescriptor:
        if len(data) != DESCRIPTOR_LEN:
            raise ProtocolError(f"descriptor must be {DESCRIPTOR_LEN} bytes, got {len(data)}")
        s1, s2, word, dtype = struct.unpack("<BBIB", data)
        if s1 != SYNC_BYTE or s2 != SYNC_BYTE2:
            raise ProtocolError(f"descriptor sync bytes {s1:02X} {s2:02X} != A5 5A")
        return cls(size=word & 0x3FFFFFFF, send_mode=word >> 30, data_type=dtype)


@dataclass(frozen=True)
class DeviceInfo:
    """GET_INFO payload (20 bytes). ``model >> 4 == 7`` for an S2 (a real S2 reported 0x71)."""

    model: int
    firmware_major: int
    firmware_minor: int
    hardware: int
    serial_number: str  # 32 upper-case hex digits

    PAYLOAD_LEN = 20

    @property
    def is_s2(self) -> bool:
        return self.model >> 4 == 7

    @property
    def firmware(self) -> str:
        return f"{self.firmware_major}.{self.firmware_minor:02d}"

    def encode(self) -> bytes:
        serial = bytes.fromhex(self.serial_number)
        if len(serial) != 16:
            raise ValueError("serial_number must be 32 hex digits")
        return struct.pack("<BBBB", self.model, self.firmware_minor, self.firmware_major, self.hardware) + serial

    @classmethod
    def decode(cls, payload: bytes) -> DeviceInfo:
        if len(payload) != cls.PAYLOAD_LEN:
            raise ProtocolError(f"GET_INFO payload must be 20 bytes, got {len(payload)}")
        model, fw_minor, fw_major, hw = struct.unpack("<BBBB", payload[:4])
        return cls(model, fw_major, fw_minor, hw, payload[4:20].hex().upper())


@dataclass(frozen=True)
class DeviceHealth:
    """GET_HEALTH payload: status (0 OK, 1 warning, 2 error) and a u16 error code."""

    status: int
    error_code: int = 0

    PAYLOAD_LEN = 3

    @property
    def ok(self) -> bool:
        return self.status == HealthStatus.OK

    @property
    def status_name(self) -> str:
        try:
            return HealthStatus(self.status).name
        except ValueError:
            return f"UNKNOWN({self.status})"

    def encode(self) -> bytes:
        return struct.pack("<BH", self.status, self.error_code)

    @classmethod
    def decode(cls, payload: bytes) -> DeviceHealth:
        if len(payload) != cls.PAYLOAD_LEN:
            raise ProtocolError(f"GET_HEALTH payload must be 3 bytes, got {len(payload)}")
        status, code = struct.unpack("<BH", payload)
        return cls(status, code)


@dataclass(frozen=True)
class SampleRate:
    """GET_SAMPLERATE payload: microseconds per sample in standard and express scans."""

    standard_us: int
    express_us: int

    PAYLOAD_LEN = 4

    def encode(self) -> bytes:
        return struct.pack("<HH", self.standard_us, self.express_us)

    @classmethod
    def decode(cls, payload: bytes) -> SampleRate:
        if len(payload) != cls.PAYLOAD_LEN:
            raise ProtocolError(f"GET_SAMPLERATE payload must be 4 bytes, got {len(payload)}")
        return cls(*struct.unpack("<HH", payload))


@dataclass(frozen=True)
class ScanMode:
    """One scan mode as enumerated with GET_LIDAR_CONF (ids are never hard-coded)."""

    mode_id: int
    name: str
    us_per_sample: float
    max_distance_m: float
    answer_type: int

    @property
    def sample_rate_hz(self) -> float:
        return 1e6 / self.us_per_sample if self.us_per_sample > 0 else 0.0

    @property
    def sample_period_s(self) -> float:
        return self.us_per_sample * 1e-6

    @property
    def supported(self) -> bool:
        """Whether this codec decodes the mode's answer type (0x81 standard, 0x85 dense)."""
        return self.answer_type in (AnswerType.MEASUREMENT, AnswerType.MEASUREMENT_DENSE_CAPSULED)


def encode_lidar_conf_payload(conf_type: int, data: bytes) -> bytes:
    """GET_LIDAR_CONF response payload: the echoed u32 type, then the entry's data."""
    return struct.pack("<I", int(conf_type)) + bytes(data)


def decode_lidar_conf_payload(payload: bytes, expected_type: int) -> bytes:
    """The data part of a GET_LIDAR_CONF response, after checking the echoed type."""
    if len(payload) < 4:
        raise ProtocolError(f"GET_LIDAR_CONF payload shorter than 4 bytes ({len(payload)})")
    (echoed,) = struct.unpack("<I", payload[:4])
    if echoed != expected_type:
        raise ProtocolError(f"GET_LIDAR_CONF echoed type 0x{echoed:X}, expected 0x{expected_type:X}")
    return bytes(payload[4:])
