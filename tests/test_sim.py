"""The simulated robot end to end: the real runtime over a pty, loopback UDP and the virtual CAN bus."""

import asyncio
import json
import os
import socket
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from onboard.config import load_config
from onboard.replay import read_log, replay
from onboard.sim import run_sim

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _config(**sim):
    cfg = load_config(ROOT / "config" / "sim.yaml")
    return replace(cfg, sim=replace(cfg.sim, world=str(ROOT / "config" / "worlds" / "s_turn.yaml"), **sim))


def _fault_config(**sim):
    """Plain MPPI at 1 m/s towards an open goal: the fault tests exercise the runtime, not the sampler."""
    cfg = _config(goal_xy_m=(3.0, 5.4), **sim)
    mpc = cfg.control.mpc
    mpc = replace(mpc, budget=1024, vehicle=replace(mpc.vehicle, max_speed_mps=1.0))
    return replace(cfg, control=replace(cfg.control, controller="mppi", mpc=mpc))


def test_simulated_run_reaches_the_goal_and_replays(tmp_path):
    result = asyncio.run(run_sim(_config(), tmp_path))
    assert result.success, result.to_dict()
    assert not result.collided and result.final_distance_m <= 0.35
    s = result.summary
    assert s.outcome == "arrived" and s.cycles > 20
    assert s.deadline_misses <= max(1, s.cycles // 100)
    rows = read_log(tmp_path / "run.jsonl")
    kinds = {r["type"] for r in rows}
    assert {"config", "scan", "pose", "cycle", "summary"} <= kinds
    assert (tmp_path / "trajectory.png").stat().st_size > 10_000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["success"] and summary["runtime_cycles"] == s.cycles
    report = replay(tmp_path / "run.jsonl")
    assert report["cycles_compared"] > 20 and report["agreement"] >= 0.99


def _first_brake_after(cycles, t_stale):
    after = [c for c in cycles if c["t"] > t_stale]
    return after[0] if after else None


@pytest.mark.parametrize("source", ["pose", "lidar"])
def test_stale_source_brakes_within_one_control_period(tmp_path, source):
    cfg = _fault_config(time_limit_s=6.0)
    cycles = []
    marks = {}

    def hooks(runtime, world):
        loop = asyncio.get_running_loop()

        def go_stale():
            if source == "pose":
                world["vicon"].pause()
                marks["last"] = runtime.poses.latest.stamp_s
            else:
                world["lidar"].stall(1.5)
                marks["last"] = runtime.scan.stamp_s + 0.0
            loop.call_later(1.2, lambda: marks.setdefault("ecu", world["ecu"].state))

        def resume():
            if source == "pose":
                world["vicon"].resume()

        loop.call_later(2.5, go_stale)
        loop.call_later(4.0, resume)
        previous = runtime.on_cycle
        runtime.on_cycle = lambda rt, rec: (cycles.append(dict(rec)), previous and previous(rt, rec))

    asyncio.run(run_sim(cfg, tmp_path, hooks=hooks))
    limit = cfg.pose.stale_after_s if source == "pose" else cfg.lidar.stale_after_s
    if source == "lidar":
        # The last scan that arrived before the stall (the stall starts mid-revolution).
        before = [c for c in cycles if c.get("scan_stamp_s") is not None and c["t"] < marks["last"] + 0.5]
        marks["last"] = max(c["scan_stamp_s"] for c in before)
    t_stale = marks["last"] + limit
    first = _first_brake_after(cycles, t_stale)
    assert first is not None and first["brake"] and source in first["stale"]
    assert first["t"] - t_stale <= cfg.period_s + 0.05
    assert marks["ecu"].braking or marks["ecu"].speed_mps == 0.0
    # It drove before the fault, and (for the pose) re-armed after fresh data.
    assert any(not c["brake"] for c in cycles if c["t"] < t_stale - limit)
    if source == "pose":
        assert any(not c["brake"] for c in cycles if c["t"] > t_stale + 1.5)


def _hang_planner(runtime, seconds):
    plan = runtime.planner.plan
    state = {"hang": False}

    def slow(*a, **kw):
        if state["hang"]:
            state["hang"] = False
            time.sleep(seconds)
        return plan(*a, **kw)

    runtime.planner.plan = slow
    return state


def test_hung_control_loop_is_stopped_by_the_ecu_timeout(tmp_path):
    cfg = _fault_config(time_limit_s=7.0)
    seen = {}

    def hooks(runtime, world):
        loop = asyncio.get_running_loop()
        state = _hang_planner(runtime, 4.0)
        runtime._deadman.on_trip = lambda: None  # only the ECU's own timeout is left

        def hang():
            state["hang"] = True
            seen["v0"] = world["plant"].v

        def check():
            seen["ecu"] = world["ecu"].state
            seen["v"] = world["plant"].v

        loop.call_later(2.0, hang)
        loop.call_later(2.0 + 0.1 + 3.2, check)  # timeout 0.25 s, then coasting at 1 m/s^2

    asyncio.run(run_sim(cfg, tmp_path, hooks=hooks))
    assert seen["v0"] > 0.5
    assert seen["ecu"].throttle_released and seen["ecu"].releases >= 1
    assert seen["v"] < 0.05


def test_deadman_brakes_a_hung_loop(tmp_path):
    cfg = _fault_config(time_limit_s=5.0)
    seen = {}

    def hooks(runtime, world):
        loop = asyncio.get_running_loop()
        state = _hang_planner(runtime, 2.0)
        loop.call_later(2.0, lambda: state.update(hang=True))
        loop.call_later(2.0 + 0.1 + cfg.safety.deadman_timeout_s + 0.3, lambda: seen.update(ecu=world["ecu"].state, trips=runtime._deadman.trips))

    asyncio.run(run_sim(cfg, tmp_path, hooks=hooks))
    assert seen["trips"] >= 1
    assert seen["ecu"].braking and not seen["ecu"].throttle_released


def test_watchdog_pings_stop_when_the_loop_stops(tmp_path, monkeypatch):
    sock_path = str(tmp_path / "notify")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(sock_path)
    server.settimeout(0.1)
    got = []
    stop = threading.Event()

    def collect():
        while not stop.is_set():
            try:
                got.append((time.monotonic(), server.recv(512).decode()))
            except socket.timeout:
                pass

    t = threading.Thread(target=collect, daemon=True)
    t.start()
    monkeypatch.setenv("NOTIFY_SOCKET", sock_path)
    monkeypatch.setenv("WATCHDOG_USEC", "300000")
    marks = {}

    def hooks(runtime, world):
        loop = asyncio.get_running_loop()
        state = _hang_planner(runtime, 2.0)

        def hang():
            marks["t"] = time.monotonic()
            state["hang"] = True

        loop.call_later(2.0, hang)

    try:
        asyncio.run(run_sim(_fault_config(time_limit_s=5.5), tmp_path, hooks=hooks))
    finally:
        stop.set()
        t.join()
        server.close()
    msgs = [m for _, m in got]
    assert any(m.startswith("READY=1") for m in msgs) and "STOPPING=1" in msgs
    pings = [ts for ts, m in got if m == "WATCHDOG=1"]
    hang = marks["t"]
    assert sum(1 for ts in pings if ts < hang) >= 4
    assert not [ts for ts in pings if hang + 0.25 < ts < hang + 1.9]
    assert any(ts > hang + 2.1 for ts in pings)  # and they resume with healthy ticks


STOP, MOTOR = 0x25, 0xA8


@pytest.mark.parametrize("how", ["sigterm", "sigint", "exception"])
def test_every_shutdown_path_brakes_stops_the_lidar_and_tells_systemd(tmp_path, monkeypatch, how):
    import signal

    sock_path = str(tmp_path / "notify")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(sock_path)
    monkeypatch.setenv("NOTIFY_SOCKET", sock_path)
    seen = {}

    def hooks(runtime, world):
        loop = asyncio.get_running_loop()
        seen["world"] = world
        if how == "exception":
            poses = runtime.pose_source.poses

            async def failing():
                async for p in poses():
                    if time.monotonic() - t0 > 2.0:
                        raise RuntimeError("pose source broke")
                    yield p

            t0 = time.monotonic()
            runtime.pose_source.poses = failing
        else:
            sig = signal.SIGTERM if how == "sigterm" else signal.SIGINT
            loop.call_later(2.0, os.kill, os.getpid(), sig)

    result = asyncio.run(run_sim(_fault_config(time_limit_s=10.0), tmp_path, hooks=hooks))
    server.settimeout(0.5)
    msgs = []
    try:
        while True:
            msgs.append(server.recv(512).decode())
    except socket.timeout:
        pass
    server.close()
    s = result.summary
    assert s.outcome == ("error" if how == "exception" else "stopped")
    assert s.duration_s < 6.0
    world = seen["world"]
    assert world["ecu"].state.braking or world["ecu"].state.speed_mps == 0.0
    cmds = world["lidar"].commands()
    assert STOP in cmds[len(cmds) // 2 :] and world["lidar"].motor_rpm == 0
    assert "STOPPING=1" in msgs
