"""The re-arm policy (docs/safety.md, rows "re-arm flood" and "re-arm while the bus is off"): a re-arm
clears latched faults only once every fault's cause has been gone for ``safety.rearm_hold_s``, at most
once per hold, and never on a cycle whose actuator health is unknown; a client that sends ``rearm``
every 0.2 s cannot clear a fault whose cause persists.

In virtual time: the supervisor alone (10 Hz cycles in the order of the runtime: actuator health,
then the source check that decides the arming, then the guard), and the attack suite's lockstep
set-up (``tests/attack_helpers.py``) with a hook that floods ``request_rearm`` every 0.2 s.
"""

import logging
from itertools import pairwise

import pytest
from attack_helpers import T_FAULT_S, attack_config, run_attack

from onboard.safety import SafetySupervisor

HOLD_S = 1.0
PERIOD_S = 0.1


def _supervisor(**kw):
    args = dict(max_steer_rad=0.5, max_speed_mps=2.0, max_steer_rate_radps=2.0, max_speed_step_mps=0.3, period_s=PERIOD_S,
                stale_after_s={"lidar": 0.25, "pose": 0.3}, arm_on_start=True, rearm_hold_s=HOLD_S)
    args.update(kw)
    return SafetySupervisor(**args)


def _cycles(s, until_s, lidar_stale=lambda t: False, bus_off=lambda t: False, flood=lambda t: True, health=lambda t: True, from_s=0.0):
    """10 Hz cycles from ``from_s`` to ``until_s``; a re-arm request every 0.2 s while ``flood(t)``.
    Returns ``[(t, armed, moved)]`` per cycle (moved: the guard let a speed command through)."""
    out = []
    for k in range(round(from_s / PERIOD_S), round(until_s / PERIOD_S) + 1):
        t = round(k * PERIOD_S, 6)
        if k % 2 == 0 and flood(t) and not s.armed:
            s.request_rearm(t - 0.05, "uid 1000 pid 42")  # between two cycles, as a client's request arrives
        if health(t):
            if bus_off(t):
                s.latch("actuator: bus-off")  # CycleIO.before: the health check ...
            s.note_health(t)
        s.update_sources(t, {"lidar": 0.0 if lidar_stale(t) else t - 0.05, "pose": t - 0.01})  # ... then the arming decision
        cmd = s.guard(0.0, 0.3)
        out.append((t, s.armed, not cmd.brake))
    return out


def _first(cycles, after_s, what=lambda c: c[2]):
    return next((c[0] for c in cycles if c[0] > after_s and what(c)), None)


def test_a_flood_never_clears_a_fault_whose_cause_persists_and_arms_once_after_the_hold():
    s = _supervisor()
    cycles = _cycles(s, 8.0, lidar_stale=lambda t: 1.0 <= t < 3.0)
    assert cycles[0][1]  # armed at start
    assert not any(moved for t, _, moved in cycles if 1.0 <= t < 3.0 + HOLD_S)  # the flood changes nothing while stale and for the hold
    armed_at = _first(cycles, 1.0, lambda c: c[1])
    last_stale = 2.9  # the last cycle that saw the stale scan
    assert last_stale + HOLD_S < armed_at <= last_stale + HOLD_S + PERIOD_S + 1e-9
    grants = sum(1 for a, b in pairwise(cycles) if b[1] and not a[1])
    assert grants == 1 and all(armed for t, armed, _ in cycles if t >= armed_at)


def test_an_intermittent_cause_is_a_persisting_one():
    """A fault that comes back every 0.3 s (a flaky bus) is never cleared by a flood: its cause is
    never gone for the hold; the re-arm comes a hold after the last time it was seen."""
    s = _supervisor()
    def flaky(t):
        return 1.0 <= t < 5.0 and round(t * 10) % 3 == 0
    cycles = _cycles(s, 8.0, bus_off=flaky)
    first, last = min(t for t, _, _ in cycles if flaky(t)), max(t for t, _, _ in cycles if flaky(t))
    assert not any(moved for t, _, moved in cycles if first <= t <= last + HOLD_S)
    assert last + HOLD_S < _first(cycles, last) <= last + HOLD_S + PERIOD_S + 1e-9


def test_a_rearm_while_the_bus_is_still_off_never_gives_a_motion_cycle():
    """The issue's case: the re-arm was granted before the cycle's health check re-latched the
    fault, and the car had one motion cycle. Now the health check runs first and its fault is seen
    on that very cycle: no motion while the bus is off, none for the hold after it healed."""
    s = _supervisor()
    cycles = _cycles(s, 6.0, bus_off=lambda t: 1.0 <= t < 3.0)
    assert any(moved for t, _, moved in cycles if t < 1.0)
    assert not any(moved for t, _, moved in cycles if 1.0 <= t <= 2.9 + HOLD_S)
    assert _first(cycles, 1.0) == pytest.approx(2.9 + HOLD_S + PERIOD_S)


def test_never_armed_on_a_cycle_whose_health_is_unknown():
    """Once the actuator reports health, a cycle without a health check (a held tick) never arms."""
    s = _supervisor()
    cycles = _cycles(s, 6.0, lidar_stale=lambda t: 1.0 <= t < 2.0, health=lambda t: t < 1.0 or t >= 4.0)
    assert not any(armed for t, armed, _ in cycles if 1.0 <= t < 4.0)  # the cause went at 2.0, but no health check since
    assert _first(cycles, 1.0, lambda c: c[1]) == pytest.approx(4.0)


def test_a_request_does_not_linger_to_clear_a_later_fault():
    s = _supervisor()
    _cycles(s, 1.0, lidar_stale=lambda t: t >= 0.5, flood=lambda t: False)
    assert not s.armed
    s.request_rearm(1.05, "uid 1000")
    cycles = _cycles(s, 6.0, bus_off=lambda t: 1.5 <= t < 1.6, flood=lambda t: False, from_s=1.1)  # a fault after the request
    assert not any(armed for _, armed, _ in cycles)  # dropped: a later fault needs its own request
    s.request_rearm(6.05, "uid 1000")
    assert _first(_cycles(s, 7.0, flood=lambda t: False, from_s=6.1), 6.05, lambda c: c[1]) == pytest.approx(6.1)


def test_one_request_waits_for_the_hold_and_then_expires():
    s = _supervisor()
    _cycles(s, 1.0, lidar_stale=lambda t: t >= 0.5, flood=lambda t: False)
    s.request_rearm(1.05, "uid 1000")
    later = _cycles(s, 5.0, flood=lambda t: False, from_s=1.1)
    assert _first(later, 0.0, lambda c: c[1]) == pytest.approx(1.0 + HOLD_S + PERIOD_S)  # the last stale cycle + the hold
    s2 = _supervisor(rearm_window_s=0.5)
    _cycles(s2, 1.0, lidar_stale=lambda t: t >= 0.5, flood=lambda t: False)
    s2.request_rearm(1.05, "uid 1000")
    still = _cycles(s2, 5.0, lidar_stale=lambda t: t < 2.0, flood=lambda t: False, from_s=1.1)
    assert not any(armed for _, armed, _ in still)  # expired at 1.05 + hold + window = 2.55, before the cause had been gone a hold


def test_the_grant_is_logged_with_who_asked_and_the_reply_says_why_not_yet(caplog):
    s = _supervisor()
    _cycles(s, 1.0, lidar_stale=lambda t: t >= 0.5, flood=lambda t: False)
    reply = s.request_rearm(1.05, "uid 1000 pid 42")
    assert "not yet: stale:lidar: cause seen" in reply
    caplog.set_level(logging.INFO, logger="onboard.safety")
    _cycles(s, 3.0, flood=lambda t: False, from_s=1.1)
    assert s.armed
    assert any("safety armed" in r.getMessage() and "uid 1000 pid 42" in r.getMessage() and "stale:lidar" in r.getMessage()
               for r in caplog.records)


# -- the attack suite's set-up in lockstep: a client floods rearm every 0.2 s -----------------------------


def _flood(fault_hook):
    def hooks(sim, t):
        fault_hook(sim, t)
        if round(t * 100) % 20 == 0:
            sim.core.safety.request_rearm(t, "flood")
    return hooks


def _moving_after(out, t_s):
    return [c["t"] for c in out.sim.records if c["t"] > t_s and not c["brake"]]


@pytest.mark.parametrize("fault, name", [
    ("can_send_error", "actuator"),
    ("vicon_paused", "stale"),
    ("lidar_blind", "lidar blind"),
])
def test_lockstep_a_rearm_flood_never_moves_the_car_while_the_cause_persists(tmp_path, fault, name):
    def inject(sim, t):
        setattr(sim.faults, fault, t >= T_FAULT_S)

    out = run_attack(attack_config(tmp_path), _flood(inject), name)
    assert out.detect_s is not None and not out.collided
    assert _moving_after(out, out.brake["t"]) == []  # not one motion cycle after the brake, flood or not


def test_lockstep_a_rearm_flood_after_a_bus_off_that_healed_waits_the_hold(tmp_path):
    def inject(sim, t):
        sim.faults.can_send_error = T_FAULT_S <= t < T_FAULT_S + 1.0

    out = run_attack(attack_config(tmp_path), _flood(inject), "actuator", time_limit_s=6.0)
    moving = _moving_after(out, out.brake["t"])
    assert moving and T_FAULT_S + 1.0 + HOLD_S <= moving[0] <= T_FAULT_S + 1.0 + HOLD_S + 0.4


def test_lockstep_a_rearm_flood_after_a_deadman_waits_the_hold(tmp_path):
    """The loop hangs 1 s (no ticks, no held commands): the deadman brakes, the next tick latches
    `deadman`; the flood re-arms no sooner than a hold after the loop ticks again."""
    def inject(sim, t):
        if abs(t - T_FAULT_S) < 1e-6:
            sim.faults.hang_s = 1.0

    out = run_attack(attack_config(tmp_path), _flood(inject), "deadman", time_limit_s=6.0)
    resumed = out.brake["t"]
    assert resumed >= T_FAULT_S + 1.0 - 1e-9
    moving = _moving_after(out, resumed)
    assert moving and resumed + HOLD_S <= moving[0] <= resumed + HOLD_S + 0.4


def test_lockstep_a_rearm_flood_after_a_2_m_pose_jump_waits_the_hold_after_the_relock(tmp_path):
    """A +2 m jump for good: every rejected pose re-latches `pose jump` until the 10 consistent
    poses re-lock at the new place (0.1 s at 100 Hz); the flood re-arms a hold after that, not at
    once (the issue's case). A re-locked lie is what the pose/wheel cross-check is for."""
    def inject(sim, t):
        sim.faults.vicon_offset_m = (2.0, 0.0) if t >= T_FAULT_S else (0.0, 0.0)

    out = run_attack(attack_config(tmp_path), _flood(inject), "pose jump", time_limit_s=6.0)
    assert out.detect_s is not None and out.detect_s <= 0.1 + 1e-9
    moving = _moving_after(out, out.brake["t"])
    assert not moving or moving[0] >= T_FAULT_S + 0.1 + HOLD_S
