"""A configurable "custom MCU" CAN frame: steering and throttle int16, alive counter, CRC8.

Raw layout (``dbc_path`` unset), ``dlc`` bytes (6..8, padding zero)::

    byte 0-1  steer     int16, counts = steer_rad * steer_scale        (byte_order)
    byte 2-3  throttle  int16, counts = value * throttle_scale         (byte_order)
              value = speed (m/s) or acceleration (m/s^2), per ``throttle_quantity``
    byte 4    alive counter, 0 .. 2**counter_bits - 1, +1 per frame
    byte 5    CRC8 over every other byte of the frame (0-4 and the padding), MSB-first,
              polynomial ``crc_polynomial``, initial value ``crc_init``, final XOR ``crc_xor_out``
              (defaults: SAE J1850, 0x1D / 0xFF / 0xFF)

Every choice here is a property of the MCU firmware [unverified]: all of it is configuration.

DBC (``dbc_path`` set; needs ``cantools``: ``pip install cfu-onboard[dbc]``): the message
(``dbc_message`` name, else the one with ``arbitration_id``) and its steer / throttle / counter / CRC
signals (names configurable) come from the DBC; the physical signal values are
``steer_rad * dbc_steer_per_rad`` and ``throttle * dbc_throttle_per_unit`` (so 1.0 when the DBC signals
are already in rad and m/s). The CRC signal must be 8 bits and byte-aligned; the CRC8 covers all other
bytes of the frame, as in the raw layout.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Optional

import can

__all__ = [
    "GenericFrameConfig",
    "GenericFrameError",
    "GenericCommand",
    "crc8",
    "GenericFrameCodec",
    "RawFrameCodec",
    "DbcFrameCodec",
    "make_generic_codec",
]


@dataclass(frozen=True)
class GenericFrameConfig:
    """The generic frame (see the module docstring for the layout).

    Attributes:
        arbitration_id / is_extended: CAN id (11-bit unless ``is_extended``).
        byte_order: of the int16 fields (raw layout).
        dlc: frame length, 6..8.
        steer_scale: int16 counts per rad.
        throttle_quantity: "speed" (m/s) or "accel" (m/s^2) in the throttle field.
        throttle_scale: int16 counts per m/s or per m/s^2.
        brake_throttle: throttle value (SI, per ``throttle_quantity``) sent by ``brake()``.
        counter_bits: alive counter width (raw layout).
        crc_polynomial / crc_init / crc_xor_out: CRC8 parameters (MSB-first).
        require_counter_change: the fake ECU rejects a frame whose counter did not advance.
        timeout_s: the MCU's throttle timeout (used by the fake ECU; MCUs use 0.1-0.2 s).
        dbc_*: DBC description instead of the raw layout (optional; needs cantools).
    """

    arbitration_id: int = field(default=0x100, metadata={"range": (0, 0x1FFFFFFF)})
    is_extended: bool = False
    byte_order: Literal["little", "big"] = "little"
    dlc: int = field(default=6, metadata={"range": (6, 8)})
    steer_scale: float = field(default=10000.0, metadata={"range": (1e-6, None)})
    throttle_quantity: Literal["speed", "accel"] = "speed"
    throttle_scale: float = field(default=1000.0, metadata={"range": (1e-6, None)})
    brake_throttle: float = field(default=0.0, metadata={"range": (None, None)})
    counter_bits: int = field(default=8, metadata={"range": (1, 8)})
    crc_polynomial: int = field(default=0x1D, metadata={"range": (1, 0xFF)})
    crc_init: int = field(default=0xFF, metadata={"range": (0, 0xFF)})
    crc_xor_out: int = field(default=0xFF, metadata={"range": (0, 0xFF)})
    require_counter_change: bool = True
    timeout_s: float = field(default=0.2, metadata={"range": (0.001, 60.0)})
    dbc_path: Optional[str] = None
    dbc_message: Optional[str] = None
    dbc_steer_signal: str = "steer"
    dbc_throttle_signal: str = "throttle"
    dbc_counter_signal: str = "alive_counter"
    dbc_crc_signal: str = "crc"
    dbc_steer_per_rad: float = field(default=1.0, metadata={"range": (None, None)})
    dbc_throttle_per_unit: float = field(default=1.0, metadata={"range": (None, None)})

    def __post_init__(self) -> None:
        if self.dbc_steer_per_rad == 0 or self.dbc_throttle_per_unit == 0:
            raise ValueError("generic.dbc_steer_per_rad and generic.dbc_throttle_per_unit must not be 0")
        if not self.is_extended and self.arbitration_id > 0x7FF:
            raise ValueError(f"arbitration_id 0x{self.arbitration_id:X} needs is_extended: true")


class GenericFrameError(ValueError):
    """A frame with the generic id that fails its checks (length, CRC, counter)."""


@dataclass(frozen=True)
class GenericCommand:
    """A decoded generic frame: SI values and the raw counter."""

    steer_rad: float
    throttle: float  # m/s or m/s^2 per throttle_quantity
    counter: int


@functools.lru_cache(maxsize=16)
def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


def crc8(data: bytes, poly: int = 0x1D, init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """CRC8, MSB-first, not reflected. Defaults: SAE J1850 (``crc8(b"123456789") == 0x4B``)."""
    table = _crc8_table(poly & 0xFF)
    crc = init & 0xFF
    for b in data:
        crc = table[crc ^ b]
    return crc ^ (xor_out & 0xFF)


def _clip_int16(v: float) -> int:
    return int(min(max(round(v), -32768), 32767))


class GenericFrameCodec:
    """Common interface of the raw and DBC codecs."""

    config: GenericFrameConfig
    counter_modulo: int
    crc_byte: int  # the payload byte that holds the CRC8 of all the others

    def matches(self, msg: can.Message) -> bool:
        cfg = self.config
        return (msg.arbitration_id == cfg.arbitration_id and bool(msg.is_extended_id) == cfg.is_extended
                and not msg.is_remote_frame and not msg.is_error_frame)

    def encode(self, steer_rad: float, throttle: float, counter: int) -> can.Message:  # pragma: no cover
        raise NotImplementedError

    def decode(self, msg: can.Message) -> GenericCommand:  # pragma: no cover
        raise NotImplementedError

    def _crc(self, data: bytes | bytearray) -> int:
        """CRC8 of every payload byte but the CRC byte."""
        cfg = self.config
        i = self.crc_byte
        return crc8(bytes(data[:i]) + bytes(data[i + 1 :]), cfg.crc_polynomial, cfg.crc_init, cfg.crc_xor_out)

    def _seal(self, data: bytearray) -> can.Message:
        """Write the CRC into ``data`` and wrap it as this codec's frame."""
        data[self.crc_byte] = self._crc(data)
        cfg = self.config
        return can.Message(arbitration_id=cfg.arbitration_id, is_extended_id=cfg.is_extended, data=bytes(data))

    def _check_crc(self, data: bytes) -> None:
        want = self._crc(data)
        if data[self.crc_byte] != want:
            raise GenericFrameError(f"CRC8 0x{data[self.crc_byte]:02X} != 0x{want:02X}")


class RawFrameCodec(GenericFrameCodec):
    """The fixed layout of the module docstring."""

    def __init__(self, config: GenericFrameConfig):
        self.config = config
        self.crc_byte = 5
        self.counter_modulo = 1 << config.counter_bits
        self._fmt = ("<" if config.byte_order == "little" else ">") + "hh"

    def encode(self, steer_rad: float, throttle: float, counter: int) -> can.Message:
        cfg = self.config
        data = bytearray(cfg.dlc)
        struct.pack_into(self._fmt, data, 0, _clip_int16(steer_rad * cfg.steer_scale),
                         _clip_int16(throttle * cfg.throttle_scale))
        data[4] = counter % self.counter_modulo
        return self._seal(data)

    def decode(self, msg: can.Message) -> GenericCommand:
        cfg = self.config
        data = bytes(msg.data)
        if len(data) != cfg.dlc:
            raise GenericFrameError(f"generic frame has {len(data)} bytes, expected {cfg.dlc}")
        self._check_crc(data)
        if data[4] >= self.counter_modulo:
            raise GenericFrameError(f"alive counter {data[4]} exceeds {self.counter_modulo - 1}")
        steer, thr = struct.unpack_from(self._fmt, data, 0)
        return GenericCommand(steer / cfg.steer_scale, thr / cfg.throttle_scale, data[4])


def _import_cantools() -> Any:
    try:
        import cantools
    except ImportError as exc:
        raise ImportError(
            "a DBC-described CAN frame (generic.dbc_path) needs cantools: pip install cfu-onboard[dbc]"
        ) from exc
    return cantools


class DbcFrameCodec(GenericFrameCodec):
    """The generic frame described by a DBC file (cantools)."""

    def __init__(self, config: GenericFrameConfig):
        if config.dbc_path is None:
            raise ValueError("DbcFrameCodec needs generic.dbc_path")
        cantools = _import_cantools()
        db = cantools.database.load_file(config.dbc_path)
        if config.dbc_message is not None:
            self._message = db.get_message_by_name(config.dbc_message)
        else:
            self._message = db.get_message_by_frame_id(config.arbitration_id)
        self._signals = {s.name: s for s in self._message.signals}
        for role, name in (("steer", config.dbc_steer_signal), ("throttle", config.dbc_throttle_signal),
                           ("counter", config.dbc_counter_signal), ("crc", config.dbc_crc_signal)):
            if name not in self._signals:
                raise ValueError(f"DBC message {self._message.name!r} has no {role} signal {name!r} "
                                 f"(signals: {sorted(self._signals)})")
        crc_sig = self._signals[config.dbc_crc_signal]
        aligned = crc_sig.start % 8 == (0 if crc_sig.byte_order == "little_endian" else 7)
        if crc_sig.length != 8 or not aligned:
            raise ValueError(f"DBC CRC signal {crc_sig.name!r} must be 8 bits and byte-aligned")
        self.crc_byte = crc_sig.start // 8
        # frame id and length come from the DBC; keep the config's view consistent for matches()
        self.config = replace(config, arbitration_id=self._message.frame_id,
                              is_extended=bool(self._message.is_extended_frame))
        self.counter_modulo = 1 << self._signals[config.dbc_counter_signal].length
        self._length = self._message.length

    def _physical_limits(self, name: str, value: float) -> float:
        sig = self._signals[name]
        if sig.minimum is not None:
            value = max(value, float(sig.minimum))
        if sig.maximum is not None:
            value = min(value, float(sig.maximum))
        return value

    def encode(self, steer_rad: float, throttle: float, counter: int) -> can.Message:
        cfg = self.config
        # signals other than ours: 0 within their physical range
        values: dict[str, float] = {sig.name: self._physical_limits(sig.name, 0.0) for sig in self._message.signals}
        values[cfg.dbc_steer_signal] = self._physical_limits(cfg.dbc_steer_signal, steer_rad * cfg.dbc_steer_per_rad)
        values[cfg.dbc_throttle_signal] = self._physical_limits(cfg.dbc_throttle_signal,
                                                                throttle * cfg.dbc_throttle_per_unit)
        values[cfg.dbc_counter_signal] = counter % self.counter_modulo
        values[cfg.dbc_crc_signal] = 0
        data = bytearray(self._message.encode(values, scaling=True, strict=False))
        return self._seal(data)

    def decode(self, msg: can.Message) -> GenericCommand:
        cfg = self.config
        data = bytes(msg.data)
        if len(data) != self._length:
            raise GenericFrameError(f"frame has {len(data)} bytes, DBC says {self._length}")
        self._check_crc(data)
        try:
            values = self._message.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:  # cantools raises several types on odd payloads
            raise GenericFrameError(f"DBC decode failed: {exc}") from exc
        return GenericCommand(
            float(values[cfg.dbc_steer_signal]) / cfg.dbc_steer_per_rad,
            float(values[cfg.dbc_throttle_signal]) / cfg.dbc_throttle_per_unit,
            int(values[cfg.dbc_counter_signal]),
        )


def make_generic_codec(config: GenericFrameConfig) -> GenericFrameCodec:
    """The raw codec, or the DBC codec when ``config.dbc_path`` is set."""
    return DbcFrameCodec(config) if config.dbc_path else RawFrameCodec(config)
