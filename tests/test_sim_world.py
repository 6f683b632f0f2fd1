"""The real-time simulator's world runs in its own process (onboard.sim_world) and the robot sees it
only through the interfaces it has on the robot: the LiDAR's pseudo-terminal, Vicon's UDP, and a CAN
cable (onboard.sim_can) that carries the VESC's frames byte for byte. No test asserts a duration."""

import asyncio
import os
import signal
import socket
import threading
from dataclasses import replace
from pathlib import Path

import can
import pytest

from drivers.can import FakeEcu, make_actuator
from onboard.config import load_config
from onboard.replay import read_log
from onboard.sim import run_sim, sim_config
from onboard.sim_can import FRAME, SimCanBus
from onboard.sim_world import WorldProcess, WorldSpec, actuator_config

ROOT = Path(__file__).resolve().parents[1]


def _cable(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    return SimCanBus(a, b), SimCanBus(b, a)


def test_the_cable_carries_socketcan_frames_byte_for_byte(tmp_path):
    left, right = _cable(tmp_path)
    try:
        sent = [can.Message(arbitration_id=0x1234567, is_extended_id=True, data=bytes(range(8))),
                can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"),
                can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=4, data=b"")]
        for msg in sent:
            left.send(msg)
        got = [right.recv(timeout=1.0) for _ in sent]
        for s, g in zip(sent, got):
            assert g is not None
            assert (g.arbitration_id, g.is_extended_id, g.is_remote_frame, g.dlc, bytes(g.data)) == \
                   (s.arbitration_id, s.is_extended_id, s.is_remote_frame, s.dlc, bytes(s.data))
        assert right.recv(timeout=0.0) is None  # non-blocking, as the actuator polls
        # On the wire: Linux SocketCAN's struct can_frame (the EFF flag in the identifier).
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        raw.bind(str(tmp_path / "raw"))
        probe = SimCanBus(str(tmp_path / "p"), str(tmp_path / "raw"))
        probe.send(sent[0])
        assert raw.recv(64) == FRAME.pack(0x80000000 | 0x1234567, 8, bytes(range(8)))
        probe.shutdown()
        raw.close()
    finally:
        left.shutdown()
        right.shutdown()


def test_the_real_actuator_drives_the_fake_vesc_across_the_cable(tmp_path):
    """The VESC's frames as the actuator encodes them (extended identifiers) arrive unchanged and the
    fake ECU decodes them; a send to a peer that is gone is a CAN error, as on a dead bus."""
    cfg = actuator_config(load_config(ROOT / "config" / "sim.yaml"))
    robot, world = _cable(tmp_path)
    sent = []
    send = robot.send
    robot.send = lambda msg, timeout=None: (sent.append(msg), send(msg, timeout))[1]  # type: ignore[method-assign]
    try:
        actuator = make_actuator(cfg, robot)
        ecu = FakeEcu(world, cfg)
        actuator.command(0.2, 1.0)
        frames = []
        while (msg := world.recv(timeout=1.0 if not frames else 0.05)) is not None:
            frames.append(msg)
            ecu.handle_message(msg, 0.0)
        assert sent and [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in frames] == \
               [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent]
        assert all(m.is_extended_id for m in frames)
        assert ecu.state.speed_mps == pytest.approx(1.0, abs=1e-3) and ecu.state.steer_rad == pytest.approx(0.2, abs=1e-3)
    finally:
        world.shutdown()
    with pytest.raises(can.CanOperationError):
        send(can.Message(arbitration_id=1, data=b""))
    robot.shutdown()


def _config():
    """Plain MPPI at 1 m/s towards an open goal: these tests exercise the world's process, not the sampler."""
    cfg = load_config(ROOT / "config" / "sim.yaml")
    cfg = replace(cfg, sim=replace(cfg.sim, world=str(ROOT / "config" / "worlds" / "s_turn.yaml"), goal_xy_m=(3.0, 5.4)))
    mpc = replace(cfg.control.mpc, budget=512, vehicle=replace(cfg.control.mpc.vehicle, max_speed_mps=1.0))
    return replace(cfg, control=replace(cfg.control, controller="mppi", mpc=mpc))


@pytest.mark.slow
def test_the_world_runs_in_its_own_process_and_the_robot_sees_it_through_its_interfaces(tmp_path):
    seen = {}

    def hooks(runtime, world):
        process = world["process"]

        def after_a_while(rt, record):
            n = seen["cycles"] = seen.get("cycles", 0) + 1
            if n == 20:
                seen["snapshot"] = process.snapshot()
                seen["threads"] = {t.name for t in threading.enumerate()}
                rt.request_stop()

        seen["pid"] = process.pid
        runtime.on_cycle = after_a_while

    result = asyncio.run(run_sim(_config(), tmp_path, hooks=hooks))
    snap = seen["snapshot"]
    assert seen["pid"] != os.getpid() and snap["pid"] == seen["pid"]
    assert not {"sim-plant", "fake-s2"} & seen["threads"]  # none of the world's threads in the robot's process
    assert snap["ecu"].frames_ok > 0 and snap["pose"][0] != pytest.approx(1.0, abs=1e-3)  # commands arrived over CAN; the car moved
    rows = read_log(tmp_path / "run.mcap")
    assert [r["world_pid"] for r in rows if r["type"] == "sim"] == [seen["pid"]]
    assert sum(r["type"] == "scan" for r in rows) >= 10 and sum(r["type"] == "pose" for r in rows) >= 50  # the driver's and receiver's
    assert result.summary.outcome == "stopped" and len(result.summary.drivers) > 0
    assert len((tmp_path / "summary.json").read_text()) > 0 and result.path_length_m > 0  # the world's truth came back


@pytest.mark.slow
def test_a_world_that_dies_is_a_sensor_loss_the_robot_brakes_and_the_run_ends(tmp_path):
    seen = {}

    def hooks(runtime, world):
        process = world["process"]

        def kill_it(rt, record):
            seen.setdefault("records", []).append(record)
            if len(seen["records"]) == 15:
                os.kill(process.pid, signal.SIGKILL)

        runtime.on_cycle = kill_it

    result = asyncio.run(run_sim(replace(_config(), sim=replace(_config().sim, time_limit_s=30.0)), tmp_path, hooks=hooks))
    s = result.summary
    assert s.outcome == "error" and f"exited (code {-signal.SIGKILL})" in s.error, s.error  # the run ended on the loss, not at its limit
    after = seen["records"][15:]
    assert after and after[-1]["brake"] and after[-1]["stale"]  # the fault handling latched: stale sensors, brake
    assert s.faults.get("fault:stale", 0) >= 1


def test_the_world_stops_when_the_robots_process_is_gone(tmp_path):
    """End of file on its connection (the robot's process killed, say) ends the world's process."""
    cfg = load_config(ROOT / "config" / "sim.yaml")
    vicon = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vicon.bind(("127.0.0.1", 0))
    robot_end = SimCanBus(str(tmp_path / "can-robot"), str(tmp_path / "can-world"))
    spec = WorldSpec(sim_config(cfg), str(ROOT / cfg.sim.world), str(tmp_path / "rplidar"), vicon.getsockname()[1],
                     str(tmp_path / "can-world"), str(tmp_path / "can-robot"))
    process = WorldProcess(spec)
    try:
        assert process.pid != os.getpid() and process.alive
        process.start()
        assert os.path.islink(tmp_path / "rplidar")  # the fake S2's pseudo-terminal, where the driver opens it
        vicon.settimeout(10.0)
        assert len(vicon.recv(4096)) > 0  # the fake Vicon's datagrams
        assert robot_end.recv(timeout=10.0) is not None  # the fake VESC's STATUS frames
        process._conn.close()  # what the robot's death looks like from the world
        assert process.proc.wait(timeout=30.0) == 0
    finally:
        if process.alive:
            process.proc.kill()
        robot_end.shutdown()
        vicon.close()


@pytest.mark.slow
def test_the_world_in_the_robots_process_gives_the_hooks_its_fakes(tmp_path):
    """``world_process=False`` (benchmarks that inject faults into the fakes): the same world and
    interfaces, its objects handed to the hooks."""
    seen = {}

    def hooks(runtime, world):
        seen.update(world)

        def after_a_while(rt, record):
            seen["cycles"] = seen.get("cycles", 0) + 1
            if seen["cycles"] == 15:
                rt.request_stop()

        runtime.on_cycle = after_a_while

    result = asyncio.run(run_sim(_config(), tmp_path, hooks=hooks, world_process=False))
    assert seen["process"].pid == os.getpid() and {"plant", "ecu", "lidar", "vicon", "people"} <= set(seen)
    assert seen["ecu"].state.frames_ok > 0 and seen["plant"].distance_m == pytest.approx(result.path_length_m)
