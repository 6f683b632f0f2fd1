import math
import os
import socket

import pytest

from onboard.config import ConfigError, RobotConfig, config_from_dict, load_config
from onboard.estimation import PoseBuffer, SpeedEstimator, StampedPose
from onboard.safety import Deadman, SafetySupervisor
from onboard.sdnotify import Notifier


def _supervisor(**kw):
    args = dict(max_steer_rad=0.5, max_speed_mps=2.0, max_steer_rate_radps=2.0, max_speed_step_mps=0.3, period_s=0.1, stale_after_s={"lidar": 0.25, "pose": 0.3})
    args.update(kw)
    return SafetySupervisor(**args)


def test_sd_notify_datagrams(tmp_path):
    path = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    server.settimeout(1.0)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
    assert n.ping_interval_s == pytest.approx(1.0)
    assert n.ready("starting")
    assert server.recv(256) == b"READY=1\nSTATUS=starting"
    n.watchdog()
    assert server.recv(256) == b"WATCHDOG=1"
    n.stopping()
    assert server.recv(256) == b"STOPPING=1"
    server.close()
    assert not Notifier({}).watchdog()  # outside systemd: a no-op


def test_sd_notify_abstract_namespace():
    name = f"cfu-test-{os.getpid()}"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind("\0" + name)
    server.settimeout(1.0)
    Notifier({"NOTIFY_SOCKET": "@" + name}).status("hello")
    assert server.recv(64) == b"STATUS=hello"
    server.close()


def test_on_the_robot_even_the_first_arming_needs_a_person():
    s = _supervisor()
    now = 10.0
    s.update_sources(now, {"lidar": now - 0.05, "pose": now - 0.01})
    assert not s.armed and s.guard(0.1, 1.0).brake  # a restart does not clear what caused it
    s.request_rearm(now)
    s.update_sources(now + 0.1, {"lidar": now + 0.05, "pose": now + 0.09})
    assert s.armed and not s.guard(0.1, 1.0).brake


def test_staleness_brakes_and_latches_until_rearm():
    s = _supervisor(arm_on_start=True)  # the simulator's setting
    now = 10.0
    assert s.update_sources(now, {"lidar": now - 0.05, "pose": now - 0.01}) == []
    assert s.armed
    assert not s.guard(0.1, 1.0).brake
    stale = s.update_sources(now + 0.1, {"lidar": now - 0.3, "pose": now + 0.09})
    assert stale == ["lidar"]
    cmd = s.guard(0.2, 1.0)
    assert cmd.brake and cmd.speed_mps == 0.0 and cmd.steer_rad == pytest.approx(0.1)  # steering held
    # Fresh data alone does not clear the fault ...
    s.update_sources(now + 0.2, {"lidar": now + 0.19, "pose": now + 0.19})
    assert not s.armed and s.guard(0.0, 1.0).brake
    # ... an explicit re-arm does, once the cause has been gone for safety.rearm_hold_s (1 s).
    s.request_rearm(now + 0.25)
    s.update_sources(now + 0.3, {"lidar": now + 0.29, "pose": now + 0.29})
    assert not s.armed  # stale 0.2 s ago
    s.update_sources(now + 1.2, {"lidar": now + 1.19, "pose": now + 1.19})
    assert s.armed and not s.guard(0.0, 0.2).brake
    assert s.update_sources(now, {"lidar": None, "pose": now}) == ["lidar"]


def test_guard_limits_rate_slew_range_and_nan():
    s = _supervisor(arm_on_start=True)
    s.update_sources(0.0, {"lidar": 0.0, "pose": 0.0})
    c = s.guard(5.0, 9.0)
    assert c.steer_rad == pytest.approx(0.2)  # 2 rad/s x 0.1 s
    assert c.speed_mps == pytest.approx(0.3)  # one speed step
    for _ in range(10):
        c = s.guard(5.0, 9.0)
    assert c.steer_rad == pytest.approx(0.5) and c.speed_mps == pytest.approx(2.0)
    c = s.guard(math.nan, 1.0)
    assert c.brake and not s.armed
    c = s.guard(0.0, math.inf)
    assert c.brake


def test_auto_rearm_in_simulation():
    s = _supervisor(auto_rearm=True)
    s.update_sources(0.0, {"lidar": 0.0, "pose": 0.0})
    s.update_sources(1.0, {"lidar": 0.0, "pose": 1.0})
    assert not s.armed
    s.update_sources(1.1, {"lidar": 1.05, "pose": 1.05})
    assert s.armed


def test_deadman_trips_once_per_stall_and_repeats_its_brake():
    """In simulated time: the deadman is polled with given times (the robot's thread polls it on
    the monotonic clock every min(timeout / 4, repeat) seconds)."""
    trips = []
    d = Deadman(0.05, lambda: trips.append(t), repeat_s=0.05)
    t = 0.0
    d.feed_at(t)
    for _ in range(10):  # fed every 10 ms: silent
        t += 0.01
        d.feed_at(t)
        assert not d.poll(t)
    fed = t
    while t < fed + 0.3:  # a 300 ms stall, polled every 12.5 ms
        t += 0.0125
        d.poll(t)
    assert d.trips == 1  # one stall ...
    assert trips[0] == pytest.approx(fed + 0.0625) and len(trips) == 5  # ... the first brake after the timeout, then every 50 ms
    d.feed_at(t)
    assert not d.poll(t + 0.04) and d.trips == 1
    assert d.poll(t + 0.06) and d.trips == 2  # the next stall counts again


def test_pose_interpolation_and_speed():
    buf = PoseBuffer(1.0)
    for i in range(11):
        t = i * 0.01
        buf.add(StampedPose(t, 2.0 * t, 0.0, math.pi - 0.05 + 0.01 * i))  # heading wraps through +-pi
    p = buf.at(0.055)
    assert p.x_m == pytest.approx(0.11)
    assert abs(((p.yaw_rad - (math.pi - 0.05 + 0.055)) + math.pi) % (2 * math.pi) - math.pi) < 1e-9
    assert buf.at(-1.0).stamp_s == 0.0 and buf.at(5.0).stamp_s == pytest.approx(0.1)
    est = SpeedEstimator(tau_s=0.0)
    for i in range(20):
        t = i * 0.01
        est.update_pose(StampedPose(t, 1.5 * t * math.cos(0.3), 1.5 * t * math.sin(0.3), 0.3))
    assert est.speed_mps == pytest.approx(1.5, rel=1e-6)
    est.update_telemetry(2.5, 0.19)
    assert est.estimate(0.2) == pytest.approx(2.0)
    assert est.estimate(5.0) == pytest.approx(1.5)  # stale telemetry is ignored


def test_config_files_load_and_errors_name_the_key(tmp_path):
    root = os.path.dirname(os.path.dirname(__file__))
    for name in ("robot.yaml", "sim.yaml"):
        assert isinstance(load_config(os.path.join(root, "config", name)), RobotConfig)
    cases = [
        ({"control": {"rate_hz": 0}}, "control.rate_hz"),
        ({"control": {"ratehz": 5}}, "control.ratehz: unknown key"),
        ({"lidar": {"driver": {"baudrate": "fast"}}}, "lidar.driver.baudrate"),
        ({"control": {"controller": "pid"}}, "control.controller"),
        ({"control": {"mpc": {"dt_s": 0.2}}}, "control.mpc.dt_s"),
        ({"actuator": {"actuator": {"max_steer_rad": 0.3}}}, "control.mpc.vehicle.max_steer_rad"),
        ({"pose": {"vicon": {"port": 70000}}}, "pose.vicon.port"),
        ({"safety": {"max_speed_step_mps": 0.2}}, "safety.max_speed_step_mps: 0.2 m/s a period cannot reach the VESC's slowest speed 0.225"),
    ]
    for data, key in cases:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            config_from_dict(data)
    bad = tmp_path / "bad.yaml"
    bad.write_text("control: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)


def test_bad_config_exits_2_and_never_touches_the_bus(tmp_path, capsys):
    import can

    from onboard.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("actuator:\n  bus: {interface: virtual, channel: cfu-test-bad}\ncontrol:\n  rate_hz: -3\n")
    listener = can.Bus(interface="virtual", channel="cfu-test-bad")
    try:
        assert main(["--config", str(bad)]) == 2
        assert main(["--sim", "--config", str(bad)]) == 2
        assert listener.recv(timeout=0.2) is None  # no frame was ever sent
    finally:
        listener.shutdown()
    assert "control.rate_hz" in capsys.readouterr().err


def test_model_mismatch_is_refused_before_any_motion(tmp_path, capsys):
    import can

    from cfu.inference import default_model_dir
    from onboard.cli import main

    listener = can.Bus(interface="virtual", channel="cfu-test-mm")
    try:
        cfg = tmp_path / "c.yaml"
        # The 12-step sampler graph with a 2.0 s (20-step) horizon: the metadata does not match.
        # (The rest: a robot configuration the safety limits accept, onboard/limits.py.)
        robot = ("actuator:\n  bus: {interface: virtual, channel: cfu-test-mm}\n  actuator: {vesc: {timeout_brake_current_a: 20.0, status_max_age_s: 0.2}}\n"
                 "pose:\n  vicon: {host: 127.0.0.1, allowed_sources: [127.0.0.1]}\n")
        cfg.write_text(f"model: {{path: {default_model_dir() / 'sampler_T12.onnx'}}}\ncontrol:\n  mpc: {{horizon_s: 2.0}}\n" + robot)
        assert main(["--config", str(cfg)]) == 2
        assert "sampler_steps" in capsys.readouterr().err
        # No shipped graph for a 1.5 s horizon.
        cfg.write_text("control:\n  mpc: {horizon_s: 1.5}\n" + robot)
        assert main(["--config", str(cfg)]) == 2
        err = capsys.readouterr().err
        assert "sampler_T15.onnx" in err and "sampler_T12.onnx (12 steps)" in err and "sampler_T20.onnx (20 steps)" in err  # what is shipped
        assert listener.recv(timeout=0.2) is None
    finally:
        listener.shutdown()


def test_the_runtime_sends_a_held_command_each_period_while_the_plan_still_computes():
    """The real-time shell's side of ``hold_late_plans`` (the lockstep tests cover the core's): a
    plan blocked in its worker thread gets held commands to the actuator until it returns, and
    its result is then the cycle's. The plan is released by the holds themselves (after the
    second), not by a timer, so the test waits on events, never on a duration."""
    import asyncio
    import threading
    from pathlib import Path
    from types import SimpleNamespace

    from onboard.core import CycleOutput
    from onboard.runtime import Runtime
    from onboard.safety import Command

    config = load_config(Path(__file__).resolve().parents[1] / "config" / "sim.yaml")
    release = threading.Event()
    sent = []

    class Core:
        speed = SimpleNamespace(speed_mps=0.0)
        holds = []

        def compute(self, inputs):
            assert release.wait(30.0), "the plan was never released: no held command came"
            return "the plan"

        def hold(self, now_s, inputs):
            self.holds.append(now_s)
            if len(self.holds) == 2:
                release.set()
            return CycleOutput(Command(0.0, 0.0, brake=True, reason="held"), {"t": now_s, "held": True})

    class Actuator:
        def brake(self):
            sent.append("brake")

    core = Core()
    rt = Runtime(config, None, None, Actuator(), core)
    try:
        result = asyncio.run(rt._await_plan(SimpleNamespace(now_s=rt.clock()), rt.clock()))
    finally:
        release.set()
        rt._worker.close()
    assert result == "the plan"
    assert len(core.holds) >= 2 and len(sent) == len(core.holds)
    assert all(b > a for a, b in zip(core.holds, core.holds[1:]))
