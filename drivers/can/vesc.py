"""VESC CAN codec (pure: values <-> :class:`can.Message`).

Per ``docs/wire-formats.md`` section 3 [vendor]: 29-bit extended id ``controller_id | (command << 8)``
(255 = broadcast); payloads big-endian. SET_DUTY 0 (duty x 1e5), SET_CURRENT 1 (A x 1e3, the 4-byte
form only), SET_CURRENT_BRAKE 2 (A x 1e3), SET_RPM 3 (ERPM), SET_POS 4 (deg x 1e6), STATUS 9 (int32 ERPM,
int16 current x 10, int16 duty x 1000), PING 17 / PONG 18. The steering servo has no CAN packet of its
own: PROCESS_SHORT_BUFFER (8) carries ``[sender_id, send_mode = 2, COMM_SET_SERVO_POS (12), int16 BE
pos x 1000]`` with pos in 0..1 (servo output must be enabled in the VESC configuration).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Optional

import can

__all__ = [
    "VescCommand",
    "COMM_SET_SERVO_POS",
    "BROADCAST_ID",
    "SHORT_BUFFER_NO_REPLY",
    "VescFrameError",
    "vesc_arbitration_id",
    "split_arbitration_id",
    "encode_set_duty",
    "encode_set_current",
    "encode_set_current_brake",
    "encode_set_rpm",
    "encode_servo_pos",
    "encode_status",
    "VescStatus",
    "decode_status",
    "VescFrame",
    "decode_command",
]

COMM_SET_SERVO_POS = 12
BROADCAST_ID = 255
SHORT_BUFFER_NO_REPLY = 2  # PROCESS_SHORT_BUFFER send mode: process, do not answer
_INT32 = (-(1 << 31), (1 << 31) - 1)
_INT16 = (-(1 << 15), (1 << 15) - 1)


class VescCommand(IntEnum):
    SET_DUTY = 0
    SET_CURRENT = 1
    SET_CURRENT_BRAKE = 2
    SET_RPM = 3
    SET_POS = 4
    PROCESS_SHORT_BUFFER = 8
    STATUS = 9
    PING = 17
    PONG = 18


class VescFrameError(ValueError):
    """A frame with a VESC id whose payload is not what the command needs."""


def _clip(v: float, lo_hi: tuple[int, int]) -> int:
    lo, hi = lo_hi
    return int(min(max(round(v), lo), hi))


def vesc_arbitration_id(controller_id: int, command: int) -> int:
    if not 0 <= controller_id <= 255:
        raise ValueError(f"controller_id must be 0..255, got {controller_id}")
    return (int(command) << 8) | int(controller_id)


def split_arbitration_id(arbitration_id: int) -> tuple[int, int]:
    """``(controller_id, command)`` of an extended VESC id."""
    return arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF


def _msg(controller_id: int, command: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=vesc_arbitration_id(controller_id, command), is_extended_id=True, data=data)


def encode_set_duty(controller_id: int, duty: float) -> can.Message:
    """SET_DUTY, ``duty`` in -1..1."""
    return _msg(controller_id, VescCommand.SET_DUTY, struct.pack(">i", _clip(duty * 1e5, _INT32)))


def encode_set_current(controller_id: int, current_a: float) -> can.Message:
    """SET_CURRENT (4-byte form), ``current_a`` in A (negative = reverse torque)."""
    return _msg(controller_id, VescCommand.SET_CURRENT, struct.pack(">i", _clip(current_a * 1e3, _INT32)))


def encode_set_current_brake(controller_id: int, current_a: float) -> can.Message:
    """SET_CURRENT_BRAKE, ``current_a`` in A (>= 0)."""
    return _msg(controller_id, VescCommand.SET_CURRENT_BRAKE, struct.pack(">i", _clip(abs(current_a) * 1e3, _INT32)))


def encode_set_rpm(controller_id: int, erpm: float) -> can.Message:
    """SET_RPM, electrical rpm (= mechanical rpm x pole pairs)."""
    return _msg(controller_id, VescCommand.SET_RPM, struct.pack(">i", _clip(erpm, _INT32)))


def encode_servo_pos(controller_id: int, sender_id: int, pos: float) -> can.Message:
    """PROCESS_SHORT_BUFFER + COMM_SET_SERVO_POS; ``pos`` in 0..1 (clipped).

    VESC id 1, sender 0x42, pos 0.5 -> id 0x801, data ``42 02 0C 01 F4``.
    """
    value = _clip(min(max(pos, 0.0), 1.0) * 1000.0, _INT16)
    data = bytes((sender_id & 0xFF, SHORT_BUFFER_NO_REPLY, COMM_SET_SERVO_POS)) + struct.pack(">h", value)
    return _msg(controller_id, VescCommand.PROCESS_SHORT_BUFFER, data)


@dataclass(frozen=True)
class VescStatus:
    """STATUS (9): electrical rpm, motor current (A), duty cycle (-1..1)."""

    controller_id: int
    erpm: int
    current_a: float
    duty: float


def encode_status(controller_id: int, erpm: float, current_a: float = 0.0, duty: float = 0.0) -> can.Message:
    data = struct.pack(">ihh", _clip(erpm, _INT32), _clip(current_a * 10.0, _INT16), _clip(duty * 1000.0, _INT16))
    return _msg(controller_id, VescCommand.STATUS, data)


def decode_status(msg: can.Message) -> VescStatus:
    """Decode a STATUS frame. Raises :class:`VescFrameError` if ``msg`` is not one."""
    if not msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
        raise VescFrameError("STATUS must be an extended data frame")
    cid, cmd = split_arbitration_id(msg.arbitration_id)
    if cmd != VescCommand.STATUS or msg.arbitration_id >> 16:
        raise VescFrameError(f"id 0x{msg.arbitration_id:X} is not a VESC STATUS")
    if len(msg.data) < 8:
        raise VescFrameError(f"STATUS needs 8 bytes, got {len(msg.data)}")
    erpm, cur, duty = struct.unpack(">ihh", bytes(msg.data[:8]))
    return VescStatus(cid, erpm, cur / 10.0, duty / 1000.0)


@dataclass(frozen=True)
class VescFrame:
    """A decoded VESC command frame (what the motor controller would act on).

    ``value`` is in SI-ish units of the command: duty (-1..1), current (A), brake current (A), ERPM,
    position (deg), or servo position (0..1) for ``command == PROCESS_SHORT_BUFFER``.
    """

    controller_id: int
    command: int
    value: float


def decode_command(msg: can.Message) -> Optional[VescFrame]:
    """Decode a VESC command frame as the motor controller does.

    Returns None for frames that are not VESC commands this codec knows (standard ids, STATUS, other
    short-buffer commands, ...). Raises :class:`VescFrameError` for a known command with a bad payload.
    """
    if not msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.arbitration_id >> 16:
        return None
    cid, cmd = split_arbitration_id(msg.arbitration_id)
    data = bytes(msg.data)
    if cmd in (VescCommand.SET_DUTY, VescCommand.SET_CURRENT, VescCommand.SET_CURRENT_BRAKE,
               VescCommand.SET_RPM, VescCommand.SET_POS):
        if len(data) != 4:
            # the firmware also accepts longer SET_CURRENT forms; this project sends the 4-byte form only
            raise VescFrameError(f"command {cmd} needs 4 bytes, got {len(data)}")
        (raw,) = struct.unpack(">i", data)
        scale = {VescCommand.SET_DUTY: 1e-5, VescCommand.SET_CURRENT: 1e-3, VescCommand.SET_CURRENT_BRAKE: 1e-3,
                 VescCommand.SET_RPM: 1.0, VescCommand.SET_POS: 1e-6}[VescCommand(cmd)]
        return VescFrame(cid, cmd, raw * scale)
    if cmd == VescCommand.PROCESS_SHORT_BUFFER:
        if len(data) < 3:
            raise VescFrameError(f"PROCESS_SHORT_BUFFER needs >= 3 bytes, got {len(data)}")
        if data[2] != COMM_SET_SERVO_POS:
            return None
        if len(data) != 5:
            raise VescFrameError(f"COMM_SET_SERVO_POS needs 5 bytes, got {len(data)}")
        (raw,) = struct.unpack(">h", data[3:5])
        return VescFrame(cid, cmd, raw / 1000.0)
    return None
