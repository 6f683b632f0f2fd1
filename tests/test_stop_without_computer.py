"""The car stops without its computer (issue 28): the ECU's own timeout brakes, soon.

In virtual time: the attack suite's room at ~1 m/s (tests/attack_helpers.py) with the robot
configuration's ECU settings (``config/robot.yaml``: the VESC's timeout, its timeout brake current,
the deadman and its refresh), and the three ways the computer can vanish at t = 2 s: a dead bus
(every send fails), the process killed (no frame ever again, the deadman gone with it), the process
frozen 1.5 s (the deadman frozen too). Two distances per case: from the moment the computer
vanished (the bar: <= 0.25 m) and from the ECU's release (its timeout firing).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from pathlib import Path

import can
import pytest
from attack_helpers import T_FAULT_S, attack_config, run_attack

from drivers.can import ActuatorConfig, FakeEcu, VescConfig, make_actuator
from onboard.config import ConfigError, load_config
from onboard.safety import Deadman

ROOT = Path(__file__).resolve().parents[1]
ROBOT = load_config(ROOT / "config" / "robot.yaml")
COAST_BAR_M = 0.25


def _robot_ecu(cfg, robot=ROBOT):
    """``cfg`` with the robot's actuator, deadman and refresh, and its VESC timeout as the fake ECU's."""
    act = robot.actuator.actuator
    return replace(cfg, actuator=replace(cfg.actuator, actuator=act),
                   safety=replace(cfg.safety, deadman_timeout_s=robot.safety.deadman_timeout_s,
                                  deadman_refresh_s=robot.safety.deadman_refresh_s),
                   sim=replace(cfg.sim, ecu_timeout_s=act.vesc.timeout_s))


def _before_issue_28(cfg):
    """The ECU settings the issue measured: a 0.25 s timeout that releases the motor, no refresh."""
    act = cfg.actuator.actuator
    act = replace(act, vesc=replace(act.vesc, timeout_s=0.25, timeout_brake_current_a=0.0))
    return replace(cfg, actuator=replace(cfg.actuator, actuator=act), safety=replace(cfg.safety, deadman_refresh_s=0.0),
                   sim=replace(cfg.sim, ecu_timeout_s=0.25))


VANISH = {
    "dead bus": lambda sim: setattr(sim.faults, "can_send_error", True),
    "killed": lambda sim: setattr(sim.faults, "process_frozen_s", math.inf),
    "frozen 1.5 s": lambda sim: setattr(sim.faults, "process_frozen_s", 1.5),
}


def coast(cfg, how: str) -> dict:
    """Run the attack set-up, make the computer vanish at ``T_FAULT_S`` or just after (``how``, a key
    of VANISH), in the worst phase: the step right after a throttle frame reached the ECU, so the
    ECU's whole timeout passes at speed; returns the speed then, the distance to the stop from then
    and from the ECU's release, the release's delay, and the ECU's state at the end."""
    seen: dict = {}
    dt = 1.0 / cfg.sim.plant_rate_hz

    def hooks(sim, t):
        last = sim.ecu.state.last_frame_s
        if "v0" not in seen and t >= T_FAULT_S - 1e-9 and last is not None and last >= t - dt - 1e-9:
            seen.update(v0=sim.plant.v, d0=sim.plant.distance_m, t0=t)
            VANISH[how](sim)
        elif "v0" in seen and "d_release" not in seen and sim.ecu.state.throttle_released:
            seen.update(d_release=sim.plant.distance_m, t_release=t)
        if "v0" in seen and "t_stop" not in seen and abs(sim.plant.v) < 1e-3:
            seen.update(t_stop=t, d_stop=sim.plant.distance_m)

    out = run_attack(cfg, hooks, fault="-", time_limit_s=T_FAULT_S + 3.0)
    return dict(v0=seen["v0"], from_vanish_m=seen["d_stop"] - seen["d0"], from_release_m=seen["d_stop"] - seen["d_release"],
                release_after_s=seen["t_release"] - seen["t0"], stop_after_s=seen["t_stop"] - seen["t0"],
                ecu=out.sim.ecu.state, collided=out.collided, moved_after_stop_m=out.sim.plant.distance_m - seen["d_stop"])


@pytest.mark.parametrize("how", list(VANISH))
def test_the_car_stops_within_a_quarter_metre_when_its_computer_vanishes(tmp_path, how):
    r = coast(_robot_ecu(attack_config(tmp_path)), how)
    assert r["v0"] > 0.9  # at speed when it happens
    assert r["from_vanish_m"] <= COAST_BAR_M, r
    vesc = ROBOT.actuator.actuator.vesc
    assert r["release_after_s"] <= vesc.timeout_s + 0.03  # the last frame was at most a refresh (20 ms) old, plus a plant step
    assert r["ecu"].braking and r["ecu"].brake_current_a == vesc.timeout_brake_current_a or how == "frozen 1.5 s"
    assert not r["collided"] and r["moved_after_stop_m"] < 1e-6  # and it stays stopped (after a freeze: latched)


def test_a_healthy_loop_keeps_the_short_vesc_timeout_fed_also_through_slow_plans(tmp_path):
    """The refresh is what lets the VESC's timeout be 0.1 s: the loop alone sends every 0.1-0.18 s
    (a period, plus a plan up to the overload policy's threshold), more than the timeout."""
    cfg = _robot_ecu(attack_config(tmp_path))
    frames, releases = [], []

    def hooks(sim, t):
        last = sim.ecu.state.last_frame_s
        if last is not None and (not frames or last != frames[-1]):
            frames.append(last)
        if t > 0.5:
            releases.append(sim.ecu.state.throttle_released)

    run_attack(cfg, hooks, fault="-", time_limit_s=4.0, compute_time_s=0.075)  # 0.75 of a period: no shrinking
    gaps = [b - a for a, b in itertools.pairwise(frames)]
    assert max(gaps) <= ROBOT.safety.deadman_refresh_s + 1e-6  # at the plant's 10 ms steps
    assert not any(releases)


def test_before_issue_28_the_same_car_coasted_past_half_a_metre(tmp_path):
    """The guarded settings matter: with the firmware's defaults the same run is the issue's figure."""
    r = coast(_before_issue_28(_robot_ecu(attack_config(tmp_path))), "killed")
    assert r["from_vanish_m"] > 0.5 and not r["ecu"].braking


def test_after_a_freeze_the_car_stays_braked_with_a_latched_fault(tmp_path):
    """The process wakes after 1.5 s to data 1.5 s old: a latched fault (stale sources, or the deadman,
    whichever looks first), so it brakes, and waits for a person."""
    cfg = _robot_ecu(attack_config(tmp_path))
    seen = {}

    def hooks(sim, t):
        if abs(t - T_FAULT_S) < 1e-6:
            sim.faults.process_frozen_s = 1.5
        if abs(t - T_FAULT_S - 2.0) < 1e-6:
            seen.update(trips=sim.deadman.trips, faults=set(sim.core.safety.faults), ecu=sim.ecu.state)

    run_attack(cfg, hooks, fault="-", time_limit_s=T_FAULT_S + 2.5)
    assert seen["faults"] & {"stale:lidar", "stale:pose", "deadman"}, seen
    assert seen["ecu"].braking and not seen["ecu"].throttle_released  # the process's own brake took over from the ECU's


# -- the fake ECU's timeout, as the VESC firmware's (timeout.c) ------------------------------------------


def _ecu_pair(**vesc):
    cfg = ActuatorConfig(max_speed_mps=2.0, vesc=VescConfig(timeout_s=0.1, **vesc))
    ch = f"stop-without-computer-{id(vesc)}"
    ebus, abus = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    t = [0.0]
    return FakeEcu(ebus, cfg, clock=lambda: t[0]), make_actuator(cfg, abus, clock=lambda: t[0]), t, (ebus, abus)


def test_the_timeout_brake_is_applied_while_silent_against_the_rotation_and_released_by_the_next_frame():
    ecu, act, _t, buses = _ecu_pair(timeout_brake_current_a=20.0)
    try:
        assert ecu.poll(0.0).braking  # timed out from boot, as the firmware counts
        act.command(0.0, speed_mps=1.0)
        st = ecu.poll(0.0)
        assert st.speed_mps == 1.0 and not st.braking and not st.throttle_released
        ecu.send_status(1.0)
        assert not ecu.poll(0.1).throttle_released  # not yet: silence > timeout_s
        st = ecu.poll(0.101)
        assert st.throttle_released and st.braking and st.brake_current_a == 20.0 and st.accel_mps2 == pytest.approx(-4.0)
        ecu.send_status(-0.3)  # the car rolls backwards now: the brake follows the rotation
        assert ecu.poll(0.2).accel_mps2 == pytest.approx(4.0) and ecu.state.releases == 1
        act.brake()  # a SET_CURRENT_BRAKE is a throttle frame: the process's own brake takes over
        st = ecu.poll(0.25)
        assert not st.throttle_released and st.brake_current_a == act.config.vesc.brake_current_a
        act.command(0.0, speed_mps=1.0)
        assert ecu.poll(0.3).speed_mps == 1.0 and not ecu.state.braking
    finally:
        for b in buses:
            b.shutdown()


def test_at_zero_timeout_brake_current_the_vesc_releases_the_motor():
    ecu, act, _t, buses = _ecu_pair()
    try:
        act.command(0.0, speed_mps=1.0)
        ecu.poll(0.0)
        st = ecu.poll(0.2)
        assert st.throttle_released and not st.braking and st.speed_mps is None and st.accel_mps2 is None
    finally:
        for b in buses:
            b.shutdown()


def test_a_servo_frame_alone_does_not_reset_the_timeout():
    ecu, act, _t, buses = _ecu_pair(timeout_brake_current_a=20.0)
    try:
        act.command(0.0, speed_mps=1.0)
        ecu.poll(0.0)
        act.bus.send(act.last_frames[1])  # PROCESS_SHORT_BUFFER + COMM_SET_SERVO_POS
        assert ecu.poll(0.15).throttle_released and ecu.state.braking
    finally:
        for b in buses:
            b.shutdown()


# -- the deadman on an injected clock ---------------------------------------------------------------------


def test_the_deadman_thread_sleeps_until_the_deadline_not_a_poll_period():
    """The next wake-up is the deadline itself (+0.1 ms), whatever the timeout: no 50 ms poll."""
    now = [10.0]
    dm = Deadman(0.2, lambda: None, clock=lambda: now[0])
    dm.feed()
    assert dm.next_due(10.0) == pytest.approx(10.2 + Deadman.WAKE_AFTER_S)
    assert not dm.poll(10.2) and dm.poll(10.2 + Deadman.WAKE_AFTER_S)
    assert dm.trip_silence_s == [pytest.approx(0.2 + Deadman.WAKE_AFTER_S)]
    assert dm.next_due(10.21) == pytest.approx(10.2 + Deadman.WAKE_AFTER_S + dm.repeat_s)  # then the brake repeats


def test_the_deadman_refreshes_while_the_loop_lives_and_brakes_when_it_falls_silent():
    now = [0.0]
    calls = []
    dm = Deadman.for_config(ROBOT.safety, lambda: calls.append(("brake", now[0])), lambda: calls.append(("refresh", now[0])),
                            clock=lambda: now[0])
    dm.feed()
    for i in range(1, 40):  # 10 ms steps; the loop feeds until 0.1 s, then falls silent
        now[0] = i * 0.01
        if now[0] <= 0.1 + 1e-9:
            dm.feed()
        dm.poll(now[0])
    refreshes = [t for k, t in calls if k == "refresh"]
    brakes = [t for k, t in calls if k == "brake"]
    assert all(t <= 0.1 + ROBOT.safety.deadman_timeout_s + 1e-9 for t in refreshes)  # never for a silent loop
    assert brakes[0] == pytest.approx(0.1 + ROBOT.safety.deadman_timeout_s + 0.01)  # the first check after the timeout
    times = [t for _, t in calls]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert max(gaps) <= ROBOT.safety.deadman_refresh_s + 0.01 + 1e-9  # a frame at least every refresh (at this poll step)


def test_the_deadman_margin_is_checked_at_load():
    act = ROBOT.actuator.actuator
    with pytest.raises(ConfigError) as err:  # without the refresh, the deadman must fire 50 ms before the 0.1 s timeout
        replace(ROBOT, safety=replace(ROBOT.safety, deadman_refresh_s=0.0))
    assert err.value.key == "safety.deadman_timeout_s"
    with pytest.raises(ConfigError) as err:  # a refresh that leaves less than 50 ms
        replace(ROBOT, safety=replace(ROBOT.safety, deadman_refresh_s=act.vesc.timeout_s - 0.049))
    assert err.value.key == "safety.deadman_refresh_s"
    replace(ROBOT, safety=replace(ROBOT.safety, deadman_refresh_s=act.vesc.timeout_s - 0.05))  # exactly the margin: accepted


# -- the exit after a stop signal does not wait for a hung route plan ---------------------------------------


def test_the_runtimes_default_executor_never_holds_the_exit():
    """asyncio's own executor is joined at the end of asyncio.run (and at interpreter exit): one hung
    route plan held the exit after SIGINT as long as it hung. The runtime's runs jobs beside a hung
    one and returns at once from the shutdown (tests/test_sim.py has the real signal)."""
    import asyncio
    import threading

    from onboard.runtime import _DaemonExecutor

    ex = _DaemonExecutor(max_workers=2)
    hung = threading.Event()
    ex.submit(hung.wait)
    assert ex.submit(lambda: 42).result(timeout=10) == 42  # a second worker, the first one hangs
    with pytest.raises(ZeroDivisionError):
        ex.submit(lambda: 1 / 0).result(timeout=10)
    done = threading.Event()

    async def main():
        loop = asyncio.get_running_loop()
        loop.set_default_executor(ex)
        assert await loop.run_in_executor(None, sum, [1, 2]) == 3
        loop.run_in_executor(None, hung.wait)

    runner = threading.Thread(target=lambda: (asyncio.run(main()), done.set()), daemon=True)
    runner.start()
    assert done.wait(timeout=10)  # asyncio.run's shutdown_default_executor did not wait for the hung jobs
    hung.set()
    assert all(t.daemon for t in threading.enumerate() if t.name == "executor")
