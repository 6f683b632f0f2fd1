"""The real runtime over real transports: a pseudo-terminal LiDAR, loopback UDP, the simulator's CAN cable.

These tests exercise what only the real shell has (signals, sockets, threads, the systemd
protocol) and assert no durations but one, the exit within 2 s of a stop signal (the requirement
itself; ~1 s measured on a loaded machine): a slow or loaded machine passes them as a fast one does. The
control logic's timing behaviour is tested in simulated time (tests/test_lockstep.py).
"""

import asyncio
import os
import socket
import time
from dataclasses import replace
from pathlib import Path

import pytest

from onboard.config import load_config
from onboard.replay import read_log
from onboard.runtime import Watchdog
from onboard.sdnotify import Notifier
from onboard.sim import run_sim

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow
STOP, MOTOR = 0x25, 0xA8


def _fault_config(**sim):
    """Plain MPPI at 1 m/s towards an open goal: these tests exercise the runtime, not the sampler."""
    cfg = load_config(ROOT / "config" / "sim.yaml")
    cfg = replace(cfg, sim=replace(cfg.sim, world=str(ROOT / "config" / "worlds" / "s_turn.yaml"), goal_xy_m=(3.0, 5.4), **sim))
    mpc = cfg.control.mpc
    mpc = replace(mpc, budget=1024, vehicle=replace(mpc.vehicle, max_speed_mps=1.0))
    # The plan in this process (the plan thread these tests hang and signal), not sim.yaml's plan process.
    return replace(cfg, control=replace(cfg.control, controller="mppi", mpc=mpc, plan_process=False, plan_busy_wait=False))


class _Collector:
    def __init__(self, path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))

    def drain(self) -> list[str]:
        self.sock.settimeout(0.5)
        msgs = []
        try:
            while True:
                msgs.append(self.sock.recv(512).decode())
        except TimeoutError:
            pass
        self.sock.close()
        return msgs


def test_watchdog_pings_only_from_healthy_ticks_at_half_the_timeout(tmp_path):
    """In simulated time: the pinging rule the runtime applies after each tick."""
    col = _Collector(tmp_path / "notify")
    wd = Watchdog(Notifier({"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "300000"}))
    pinged = [t for t in (i / 10 for i in range(1, 21)) if wd.tick(t, healthy=not (0.8 <= t <= 1.4))]
    assert pinged == pytest.approx([0.1, 0.3, 0.5, 0.7, 1.5, 1.7, 1.9])  # 150 ms apart at least; none while unhealthy
    assert col.drain() == ["WATCHDOG=1"] * 7


@pytest.mark.parametrize("how", ["sigterm", "sigint", "exception", "hung-sigint", "sigint-plan-process"])
def test_every_shutdown_path_brakes_stops_the_lidar_and_tells_systemd(tmp_path, monkeypatch, how):
    import signal

    col = _Collector(tmp_path / "notify")
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify"))
    seen = {}

    def hooks(runtime, world):
        loop = asyncio.get_running_loop()
        seen["world"] = world
        seen["planner"] = runtime.core.planner
        if how == "exception":
            poses = runtime.pose_source.poses

            async def failing():
                n = 0
                async for p in poses():
                    n += 1
                    if n > 150:  # after ~1.5 s of poses
                        raise RuntimeError("pose source broke")
                    yield p

            runtime.pose_source.poses = failing
            return
        sig = signal.SIGTERM if how == "sigterm" else signal.SIGINT

        def later():
            if how == "sigint-plan-process":  # systemd's stop and re-arm signals reach every process of the unit
                pid = runtime.core.planner.pid
                os.kill(pid, signal.SIGUSR1)
                loop.call_later(0.5, os.kill, pid, signal.SIGINT)
            if how == "hung-sigint":  # the compute thread hangs for good, then the operator stops the service
                compute = runtime.core.compute
                runtime.core.compute = lambda inputs: (time.sleep(3600), compute(inputs))[1]
            loop.call_later(1.0, os.kill, os.getpid(), sig)

        def when_planning(rt, record):
            if "planned" in record and "armed" not in seen:
                seen["armed"] = True
                later()

        runtime.on_cycle = when_planning

    cfg = _fault_config(time_limit_s=120.0)
    if how == "sigint-plan-process":
        cfg = replace(cfg, control=replace(cfg.control, plan_process=True))
    result = asyncio.run(run_sim(cfg, tmp_path, hooks=hooks))
    msgs = col.drain()
    s = result.summary
    assert s.outcome == ("error" if how == "exception" else "stopped")
    truth = seen["world"]["process"].truth  # what the world's process saw, sent back at its end
    assert truth.ecu.braking or truth.ecu.speed_mps == 0.0
    cmds = truth.lidar_commands
    assert STOP in cmds[len(cmds) // 2 :] and truth.motor_rpm == 0
    assert any(m.startswith("READY=1") for m in msgs) and "STOPPING=1" in msgs
    rows = read_log(tmp_path / "run.mcap")
    assert rows[-1]["type"] == "summary" and rows[-1]["outcome"] == s.outcome
    if how == "sigint-plan-process":
        assert s.failed_cycles == 0 and not seen["planner"].alive  # no plan lost to the signal; closed at the end


_HUNG_CHILD = r'''
import asyncio, os, sys, tempfile, time
sys.path.insert(0, os.getcwd())
sys.path.insert(0, os.path.join(os.getcwd(), "tests"))
from test_sim import _fault_config
import onboard.sim as sim

sim._plot = lambda *a, **k: None  # the simulator's figure is not the robot's exit

def hooks(runtime, world):
    seen = {}

    def when_planning(rt, record):
        if "planned" in record and "hung" not in seen:
            seen["hung"] = True
            compute = rt.core.compute
            rt.core.compute = lambda inputs: (time.sleep(3600), compute(inputs))[1]  # the plan hangs for good
            asyncio.get_running_loop().run_in_executor(None, time.sleep, 3600)  # and a route plan too
            print("HUNG", flush=True)

    runtime.on_cycle = when_planning
    seen["world"] = world

    def braked():
        st = world["process"].snapshot()["ecu"]
        print("BRAKED", st.braking or st.speed_mps == 0.0, flush=True)
    runtime.request_stop = (lambda stop: lambda: (stop(), braked()))(runtime.request_stop)

result = asyncio.run(sim.run_sim(_fault_config(time_limit_s=120.0), tempfile.mkdtemp(), hooks=hooks))
print("OUTCOME", result.summary.outcome, flush=True)
'''


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_real_stop_signal_with_a_hung_plan_brakes_and_exits_within_2_s(tmp_path, sig):
    """A subprocess and a real signal: the plan thread and a route plan in the default executor hang
    for good; the process brakes and exits within 2 s of the signal (systemd kills at its stop
    timeout; it used to take 10 s and more: asyncio.run and the interpreter joined the executor)."""
    import signal
    import subprocess
    import sys

    script = tmp_path / "hung.py"
    script.write_text(_HUNG_CHILD)
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line.strip())
            if line.startswith("HUNG"):
                break
        assert lines and lines[-1] == "HUNG", lines
        time.sleep(0.5)  # the hung cycle: the deadman brakes meanwhile
        t0 = time.monotonic()
        proc.send_signal(getattr(signal, sig))
        rest, _ = proc.communicate(timeout=60)
        exit_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "OUTCOME stopped" in rest, rest
    assert "BRAKED True" in rest or "BRAKED" not in rest  # braked when the stop came (a deadman brake by then)
    assert exit_s <= 2.0, f"exit {exit_s:.2f} s after {sig}"
