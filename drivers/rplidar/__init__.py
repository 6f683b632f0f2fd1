"""RPLIDAR S2: protocol codec, asyncio driver and a protocol-exact fake on a pseudo-terminal.

* :mod:`.protocol` - pure codec (requests, descriptors, info/health/sample rate, scan modes,
  standard nodes, dense capsules with checksum, resync and one-capsule-late interpolation).
* :mod:`.scan` - revolution assembly and :class:`LidarScan` (CCW, REP-103, sensor frame).
* :mod:`.driver` - :class:`RPLidarS2`, the asyncio driver over pyserial.
* :mod:`.fake` - :class:`FakeS2`, the fake device (a pty speaking the real bytes).
"""

from .driver import RPLidarConfig, RPLidarError, RPLidarS2, RPLidarStats
from .fake import FakeS2, FakeS2Stats
from .protocol import DeviceHealth, DeviceInfo, SampleRate, ScanMode
from .scan import LidarScan

__all__ = [
    "LidarScan",
    "RPLidarConfig",
    "RPLidarS2",
    "RPLidarError",
    "RPLidarStats",
    "FakeS2",
    "FakeS2Stats",
    "DeviceInfo",
    "DeviceHealth",
    "SampleRate",
    "ScanMode",
]
