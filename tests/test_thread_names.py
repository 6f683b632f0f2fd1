"""The OS names of the runtime's and the fakes' threads: ``top -H`` shows them, and
``scripts/slowdown.sh robot-quota`` keeps the simulated world (fake-*, sim-*) out of the robot's
CPU quota by these names."""

import sys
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


def wait_for_name(name: str, timeout_s: float = 60.0) -> set[str]:
    deadline = time.monotonic() + timeout_s  # a generous bound on a thread's start, not a timing assertion
    names = os_thread_names()
    while name not in names and time.monotonic() < deadline:
        time.sleep(0.01)
        names = os_thread_names()
    return names


def test_the_fakes_and_the_deadman_name_their_os_threads(tmp_path):
    with FakeS2(lambda: np.full(1600, 2.0, np.float32), link_path=str(tmp_path / "rplidar")):
        assert "fake-s2" in wait_for_name("fake-s2")
    with FakeViconSender("127.0.0.1", 9, lambda: (0.0, 0.0, 0.0), rate_hz=10.0):
        assert "fake-vicon" in wait_for_name("fake-vicon")
    deadman = Deadman(1.0, lambda: None).start()
    try:
        assert "deadman" in wait_for_name("deadman")
    finally:
        deadman.stop()


def test_the_simulated_plant_and_the_plan_worker_name_their_os_threads():
    from types import SimpleNamespace

    from onboard.runtime import _Worker
    from onboard.sim import _PlantThread

    idle = SimpleNamespace(steer_rad=0.0, speed_mps=0.0, accel_mps2=0.0, braking=True, throttle_released=False)
    ecu = SimpleNamespace(poll=lambda now: idle, send_status=lambda v: None)
    plant = SimpleNamespace(step=lambda dt, cmd: None, v=0.0, pose=lambda: (0.0, 0.0, 0.0))
    thread = _PlantThread(plant, ecu, 100.0).start()
    try:
        assert "sim-plant" in wait_for_name("sim-plant")  # the world: out of robot-quota
    finally:
        thread.stop()
    worker = _Worker()
    try:
        assert "plan" in wait_for_name("plan")  # the robot's compute: inside it
    finally:
        worker.close()
