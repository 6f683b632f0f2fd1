"""The OS names of the runtime's and the fakes' threads: ``top -H`` shows them, and
``scripts/slowdown.sh robot-quota`` keeps the simulated world (fake-*, sim-*) out of the robot's
CPU quota by these names."""

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.rplidar import FakeS2
from drivers.vicon import FakeViconSender
from onboard.safety import Deadman

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="OS thread names are read from /proc")


def os_thread_names() -> set[str]:
    return {p.read_text().strip() for p in Path("/proc/self/task").glob("*/comm")}


def wait_for_name(name: str, timeout_s: float = 5.0) -> set[str]:
    deadline = time.monotonic() + timeout_s  # a generous bound on a thread's start, not a timing assertion
    names = os_thread_names()
    while name not in names and time.monotonic() < deadline:
        time.sleep(0.01)
        names = os_thread_names()
    return names


def test_the_fakes_and_the_deadman_name_their_os_threads(tmp_path):
    assert threading.current_thread().name not in {"fake-s2", "fake-vicon", "deadman"}
    with FakeS2(lambda: np.full(1600, 2.0, np.float32), link_path=str(tmp_path / "rplidar")):
        assert "fake-s2" in wait_for_name("fake-s2")
    with FakeViconSender("127.0.0.1", 9, lambda: (0.0, 0.0, 0.0), rate_hz=10.0):
        assert "fake-vicon" in wait_for_name("fake-vicon")
    deadman = Deadman(1.0, lambda: None).start()
    try:
        assert "deadman" in wait_for_name("deadman")
    finally:
        deadman.stop()
