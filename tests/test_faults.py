"""The fault model in simulated time: each fault of docs/safety.md is injected into the lockstep
simulation (the runtime's core, the drivers' codecs and fakes) and its detection, reaction time
and recovery are asserted. Times are the simulation's; nothing depends on the machine's speed.

The configuration is the robot's safety behaviour: a latched fault needs fresh data AND a re-arm
(a person: here a hook calls ``request_rearm``), except that the run starts armed.
"""

from dataclasses import replace
from pathlib import Path

import pytest

from drivers.vicon import ViconObject, encode_object_stream
from onboard.config import load_config
from onboard.lockstep import TRACKER, LockstepSim
from onboard.planner import build_controller
from onboard.sim import load_world

ROOT = Path(__file__).resolve().parents[1]
T_FAULT = 2.0


def _config(**vicon):
    cfg = load_config(ROOT / "config" / "sim.yaml")
    cfg = replace(cfg, sim=replace(cfg.sim, world=str(ROOT / "config" / "worlds" / "s_turn.yaml"), goal_xy_m=(3.0, 5.4)),
                  safety=replace(cfg.safety, auto_rearm=False, arm_on_start=True))
    if vicon:
        cfg = replace(cfg, pose=replace(cfg.pose, vicon=replace(cfg.pose.vicon, **vicon)))
    mpc = replace(cfg.control.mpc, budget=512, vehicle=replace(cfg.control.mpc.vehicle, max_speed_mps=1.0))
    return replace(cfg, control=replace(cfg.control, controller="mppi", mpc=mpc))


def _run(hooks, time_limit_s=5.0, **vicon):
    cfg = _config(**vicon)
    world = load_world(cfg)
    controller, _ = build_controller(cfg)
    sim = LockstepSim(cfg, controller, world.grid, world.mission, 0.02, hooks=hooks)
    try:
        res = sim.run(time_limit_s, stop_on_arrival=False)
    finally:
        sim.close()
    return sim, res


def _first_brake_after(sim, t0):
    return next(c for c in sim.records if c["t"] >= t0 and c["brake"])


def _rearm_at(t_rearm):
    def hook(sim, t):
        if abs(t - t_rearm) < 1e-6:
            sim.core.safety.request_rearm(t)
    return hook


def _combine(*hooks):
    def run(sim, t):
        for h in hooks:
            h(sim, t)
    return run


def _drives_before_and_after(sim, t_after):
    assert any(not c["brake"] for c in sim.records if 1.0 < c["t"] < T_FAULT)
    return any(not c["brake"] for c in sim.records if c["t"] > t_after)


@pytest.mark.parametrize("fault, name, within_s", [
    ("lidar_blind", "lidar blind", 0.25),  # the next scan (<= 0.1 s + its own 0.1 s) and the next tick
    ("lidar_frozen", "lidar frozen", 0.35),  # the scan against the pose (onboard/scancheck.py): the next scan that repeats
])
def test_lidar_content_faults_latch_brake_and_need_a_rearm(fault, name, within_s):
    def inject(sim, t):
        setattr(sim.faults, fault, T_FAULT <= t < 3.0)

    sim, res = _run(_combine(inject, _rearm_at(3.5)), 5.0)
    first = _first_brake_after(sim, T_FAULT)
    assert name in first["reason"] and first["t"] - T_FAULT <= within_s
    assert res.summary.faults.get(f"fault:{name}") == 1
    assert all(c["brake"] for c in sim.records if first["t"] <= c["t"] < 3.5)  # latched: fresh data alone does not clear it
    assert _drives_before_and_after(sim, 3.6)  # re-armed


@pytest.mark.parametrize("device_fault", ["freeze_motor", "byte_errors"])
def test_a_garbled_or_frozen_lidar_stream_publishes_nothing_and_brakes_as_stale(device_fault):
    published = {}

    def inject(sim, t):
        for mark in (T_FAULT + 0.2, 3.0):
            if abs(t - mark) < 1e-6:
                published[mark] = sim.lidar.sequence
        if abs(t - T_FAULT) < 1e-6:
            if device_fault == "freeze_motor":
                sim.lidar.device.freeze_motor(True)
            else:
                sim.lidar.device.set_byte_error_rate(0.01)
        if abs(t - 3.0) < 1e-6:
            sim.lidar.device.freeze_motor(False)
            sim.lidar.device.set_byte_error_rate(0.0)

    sim, res = _run(_combine(inject, _rearm_at(3.6)), 5.0)
    first = _first_brake_after(sim, T_FAULT)
    assert "stale" in first["reason"] and "lidar" in first["stale"]
    assert first["t"] - T_FAULT <= 0.1 + 0.25 + 0.1  # the last good revolution's end, its limit, a tick
    assert published[3.0] == published[T_FAULT + 0.2]  # nothing partial was published while it lasted
    assert _drives_before_and_after(sim, 3.8)


def test_one_backward_angle_step_does_not_split_a_scan_or_stop_the_robot():
    def inject(sim, t):
        if abs(t - T_FAULT) < 1e-6:
            sim.lidar.device.step_back_next(9.0)

    sim, res = _run(inject, 3.5)
    assert not any(c["brake"] for c in sim.records if T_FAULT <= c["t"] <= 3.5 and "arrived" not in c["reason"])
    assert res.summary.faults == {k: v for k, v in res.summary.faults.items() if not k.startswith("fault:") or k == "fault:stale"}


def _spoof(frame, packet, x_mm=9000.0, frame_number=None, source=("127.0.0.2", 51001)):
    fake = encode_object_stream(frame + 1000 if frame_number is None else frame_number, [ViconObject("robot", (x_mm, 0.0, 0.0), (0.0, 0.0, 0.0))])
    return [(packet, TRACKER), (fake, source)]


def test_a_second_vicon_sender_is_not_an_open_door():
    """Another host sends higher frame numbers: the allow-list drops it, the genuine stream goes on."""
    def inject(sim, t):
        sim.faults.vicon_packet = _spoof if t >= T_FAULT else None

    sim, res = _run(inject, 4.0, allowed_sources=("127.0.0.1",))
    assert sim.vicon.receiver.stats.foreign_source > 100
    assert not any(c["brake"] for c in sim.records if T_FAULT <= c["t"] <= 4.0)
    assert all(abs(c["pose"][0]) < 6.0 for c in sim.records if "pose" in c)  # never the attacker's 9 m


def test_a_spoofed_huge_frame_number_cannot_lock_out_the_tracker():
    """One packet with frame 0xFFFFFFFF every 0.45 s, from the Tracker's own address."""
    def inject(sim, t):
        burst = T_FAULT <= t and int(round(t * 100)) % 45 == 0
        sim.faults.vicon_packet = (lambda f, p: _spoof(f, p, x_mm=1000.0, frame_number=0xFFFFFFFF, source=TRACKER)) if burst else None

    sim, res = _run(inject, 5.0)
    st = sim.vicon.receiver.stats
    assert st.frame_jumps + st.out_of_order >= 5  # rejected (0xFFFFFFFF is just behind 0 modulo 2^32)
    assert not any("stale" in c["reason"] for c in sim.records if c["t"] > 1.0)
    assert not any(c["brake"] for c in sim.records if T_FAULT <= c["t"] <= 5.0)


@pytest.mark.parametrize("how", ["one frame", "for good"])
def test_a_pose_jump_latches_and_brakes(how):
    def inject(sim, t):
        on = T_FAULT <= t < T_FAULT + 0.011 if how == "one frame" else t >= T_FAULT
        sim.faults.vicon_offset_m = (5.0, 0.0) if on else (0.0, 0.0)

    sim, res = _run(_combine(inject, _rearm_at(3.5) if how == "one frame" else (lambda s, t: None)), 5.0)
    first = _first_brake_after(sim, T_FAULT)
    assert "pose jump" in first["reason"] and first["t"] - T_FAULT <= 0.1 + 1e-9
    assert res.summary.faults.get("fault:pose jump") == 1
    assert all(c["speed"] < 3.0 for c in sim.records if "speed" in c)  # the speed estimate never saw the jump
    if how == "one frame":
        assert _drives_before_and_after(sim, 3.6)
    else:
        assert all(c["brake"] for c in sim.records if c["t"] > first["t"])


def test_can_send_errors_latch_and_motion_needs_a_rearm_after_recovery():
    def inject(sim, t):
        sim.faults.can_send_error = T_FAULT <= t < T_FAULT + 1.5

    sim, res = _run(_combine(inject, _rearm_at(4.5)), 6.0)
    first = next(c for c in sim.records if c["t"] >= T_FAULT and "actuator" in c["reason"])
    assert first["t"] - T_FAULT <= 0.5 + 0.1 + 1e-9  # bus-off after 0.5 s of failures (or 10 frames), then a tick
    assert any(k.startswith("fault:actuator") for k in res.summary.faults)
    assert all(c["brake"] for c in sim.records if T_FAULT + 1.5 < c["t"] < 4.5)  # healed, but no motion without a person
    assert _drives_before_and_after(sim, 4.6)


def test_failing_cycles_latch_a_fault_after_max_failed_cycles():
    def inject(sim, t):
        if abs(t - T_FAULT) < 1e-6:
            sim.core.compute = lambda inputs: (_ for _ in ()).throw(RuntimeError("a broken plan"))

    sim, res = _run(inject, 3.5)
    errors = [c for c in sim.records if c["t"] >= T_FAULT and "cycle error" in c["reason"]]
    assert errors and errors[0]["t"] - T_FAULT <= 0.1 + 1e-9
    assert res.summary.faults.get("fault:cycle errors") == 1 and res.summary.failed_cycles >= 5


def test_the_actuator_hears_a_brake_from_the_first_tick():
    seen = {}

    def probe(sim, t):
        if abs(t - 0.05) < 1e-6:
            seen["state"] = sim.ecu.state

    sim, res = _run(probe, 0.3)
    assert seen["state"].braking and seen["state"].frames_ok >= 1  # before the first scan arrived
