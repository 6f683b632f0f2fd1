"""RPLIDAR S2: protocol codec, asyncio driver and a protocol-exact fake on a pseudo-terminal.

* :mod:`.protocol` - pure codec of the conversation (requests, descriptors, info/health/sample
  rate, scan modes).
* :mod:`.capsules` - pure codec of the measurement stream (standard nodes, dense capsules with
  checksum, resync and one-capsule-late interpolation).
* :mod:`.scan` - revolution assembly with plausibility limits, and :class:`LidarScan` (CCW, REP-103,
  sensor frame).
* :mod:`.transport` - the byte pipe under the session: pyserial, or an in-memory pipe to the fake.
* :mod:`.driver` - :class:`RPLidarS2`, the asyncio driver.
* :mod:`.fake` - :class:`FakeS2Device` (the fake device, time-driven, no I/O) and :class:`FakeS2`
  (the same on a pty speaking the real bytes).
"""

from .driver import RPLidarConfig, RPLidarError, RPLidarS2, RPLidarStats
from .fake import FakeS2, FakeS2Device, FakeS2Stats
from .protocol import DeviceHealth, DeviceInfo, SampleRate, ScanMode
from .scan import LidarScan, RevolutionLimits
from .transport import MemoryTransport, SerialTransport

__all__ = [
    "LidarScan",
    "RPLidarConfig",
    "RPLidarS2",
    "RPLidarError",
    "RPLidarStats",
    "FakeS2",
    "FakeS2Device",
    "FakeS2Stats",
    "RevolutionLimits",
    "MemoryTransport",
    "SerialTransport",
    "DeviceInfo",
    "DeviceHealth",
    "SampleRate",
    "ScanMode",
]
