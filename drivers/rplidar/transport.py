"""The byte pipe under the RPLIDAR session: a pyserial port, or an in-memory pipe to a fake device.

:class:`LidarTransport` is all the driver needs from a link: non-blocking :meth:`~LidarTransport.read`,
:meth:`~LidarTransport.write`, :attr:`~LidarTransport.in_waiting`,
:meth:`~LidarTransport.reset_input_buffer`, :meth:`~LidarTransport.close` and an awaitable
:meth:`~LidarTransport.wait_readable`. Failures are ``OSError`` (the device is gone: the driver
reconnects) or ``TimeoutError`` (a write did not complete).

* :class:`SerialTransport` - pyserial (the real device, or :class:`~drivers.rplidar.fake.FakeS2` on a pty).
* :class:`MemoryTransport` - an in-memory pipe to a :class:`~drivers.rplidar.fake.FakeS2Device`; with a
  :class:`drivers._util.VirtualClock` the driver's start-up and timeout state machine runs in virtual
  time (no pty, no thread, no dependence on the machine's speed).
"""

from __future__ import annotations

import asyncio
import errno
from collections.abc import Awaitable, Callable
from typing import Optional, Protocol

import serial

__all__ = ["LidarTransport", "SerialTransport", "MemoryTransport", "FakeDeviceEnd"]

_READ_CHUNK = 65536


class LidarTransport(Protocol):
    """A byte link to the device (see the module docstring)."""

    def read(self, max_bytes: int = _READ_CHUNK) -> bytes:
        """What has arrived, up to ``max_bytes``; ``b""`` if nothing (never blocks)."""

    def write(self, data: bytes) -> None: ...

    @property
    def in_waiting(self) -> int:
        """Bytes that :meth:`read` would return now."""

    def reset_input_buffer(self) -> None:
        """Discard what has arrived and not been read."""

    async def wait_readable(self, timeout_s: float) -> bool:
        """Until bytes can be read (True) or ``timeout_s`` passed (False)."""

    def close(self) -> None: ...


class SerialTransport:
    """pyserial port (``exclusive=True``: a second process gets a clear error), read non-blocking."""

    def __init__(self, ser: serial.Serial):
        self._ser = ser

    @classmethod
    def open(cls, port: str, baudrate: int, write_timeout_s: float) -> SerialTransport:
        """Open ``port``. Raises ``OSError`` (pyserial's ``SerialException``) or ``ValueError``."""
        return cls(serial.Serial(port=port, baudrate=baudrate, timeout=0, write_timeout=write_timeout_s,
                                 exclusive=True))

    def read(self, max_bytes: int = _READ_CHUNK) -> bytes:
        return self._ser.read(max_bytes)

    def write(self, data: bytes) -> None:
        try:
            self._ser.write(data)
        except serial.SerialTimeoutException as exc:
            raise TimeoutError(f"write timed out: {exc}") from exc

    @property
    def in_waiting(self) -> int:
        return int(self._ser.in_waiting)

    def reset_input_buffer(self) -> None:
        self._ser.reset_input_buffer()

    async def wait_readable(self, timeout_s: float) -> bool:
        loop = asyncio.get_running_loop()
        try:
            fd = self._ser.fileno()
        except (serial.SerialException, ValueError) as exc:
            raise OSError(errno.EBADF, f"port closed: {exc}") from exc
        fut = loop.create_future()

        def ready() -> None:
            if not fut.done():
                fut.set_result(None)

        loop.add_reader(fd, ready)
        try:
            await asyncio.wait_for(fut, max(0.0, timeout_s))
            return True
        except asyncio.TimeoutError:
            return False
        finally:
            loop.remove_reader(fd)

    def close(self) -> None:
        self._ser.close()


class FakeDeviceEnd(Protocol):
    """What :class:`MemoryTransport` needs from the device end (:class:`~drivers.rplidar.fake.FakeS2Device`)."""

    clock: Callable[[], float]

    @property
    def connected(self) -> bool: ...

    def receive(self, data: bytes) -> None: ...

    def transmit(self) -> bytes: ...

    def next_event_s(self, include_stream: bool = True) -> Optional[float]: ...


class MemoryTransport:
    """In-memory pipe to a fake device: :meth:`write` hands bytes to it, :meth:`read` takes what it has
    sent by its clock's now, :meth:`wait_readable` sleeps (with ``sleep``) until its next byte is due.

    ``min_wait_s`` bounds each wait from below so that virtual time always moves on.
    """

    def __init__(self, device: FakeDeviceEnd, sleep: Callable[[float], Awaitable[None]], min_wait_s: float = 1e-4):
        self._device = device
        self._sleep = sleep
        self._min_wait_s = float(min_wait_s)
        self._rx = bytearray()
        self._closed = False

    @classmethod
    def connect(cls, device: FakeDeviceEnd, sleep: Callable[[float], Awaitable[None]]) -> MemoryTransport:
        """Open the pipe like a port: ``FileNotFoundError`` while the device is unplugged."""
        if not device.connected:
            raise FileNotFoundError(errno.ENOENT, "fake device unplugged")
        return cls(device, sleep)

    def _check(self) -> None:
        if self._closed:
            raise OSError(errno.EBADF, "transport closed")
        if not self._device.connected:
            raise OSError(errno.EIO, "fake device unplugged")

    def _pull(self) -> None:
        self._check()
        self._rx += self._device.transmit()

    def read(self, max_bytes: int = _READ_CHUNK) -> bytes:
        self._pull()
        out = bytes(self._rx[:max_bytes])
        del self._rx[:max_bytes]
        return out

    def write(self, data: bytes) -> None:
        self._check()
        self._device.receive(bytes(data))

    @property
    def in_waiting(self) -> int:
        self._pull()
        return len(self._rx)

    def reset_input_buffer(self) -> None:
        self._pull()
        self._rx.clear()

    async def wait_readable(self, timeout_s: float) -> bool:
        if self.in_waiting:
            return True
        due = self._device.next_event_s()
        wait = timeout_s if due is None else min(timeout_s, due - self._device.clock())
        await self._sleep(max(wait, self._min_wait_s))
        return self.in_waiting > 0

    def close(self) -> None:
        self._closed = True
        self._rx.clear()
