"""Cross-checks of the pose source (issue 28): the pose against the wheels (VESC STATUS and the
steering sent, :mod:`onboard.odometry`), missing telemetry, and conflicting Vicon streams
(:class:`drivers.vicon.ViconReceiver`). Every attack runs in the attack suite's set-up
(``tests/attack_helpers.py``: no map, a block 1.5 m ahead at the fault, ~1 m/s, lockstep with the
fake VESC sending STATUS at 50 Hz) and must give its named latched fault within the bound of its
row in docs/safety.md, with the car stopped before the block. Times are simulated.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from attack_helpers import ROOT, T_FAULT_S, attack_config, run_attack

from drivers.vicon import ViconObject, encode_object_stream
from onboard.config import load_config
from onboard.estimation import StampedPose
from onboard.lockstep import TRACKER
from onboard.odometry import PoseWheelCheck, WheelOdometry

ROBOT = load_config(ROOT / "config" / "robot.yaml")


def _cfg(tmp_path, **sections):
    """The attack set-up with the robot's pose checks and STATUS expectation (config/robot.yaml)."""
    cfg = attack_config(tmp_path, **sections)
    act = cfg.actuator.actuator
    return replace(cfg, pose=replace(cfg.pose, **{k: getattr(ROBOT.pose, k) for k in _POSE_CHECK_KEYS}),
                   actuator=replace(cfg.actuator, actuator=replace(act, vesc=replace(act.vesc, status_max_age_s=ROBOT.actuator.actuator.vesc.status_max_age_s))))


_POSE_CHECK_KEYS = ("jump_speed_margin", "jump_margin_m", "relock_after_poses", "jump_window_s", "wheels_check", "wheels_window_s",
                    "wheels_abs_m", "wheels_fraction", "wheels_accel_mps2", "wheels_max_gap_s")


def test_the_robot_configuration_expects_status_and_checks_the_pose_against_the_wheels():
    assert ROBOT.actuator.actuator.protocol == "vesc" and 0 < ROBOT.actuator.actuator.vesc.status_max_age_s <= 0.25
    assert ROBOT.pose.wheels_check and ROBOT.pose.jump_window_s > 0
    sim = load_config(ROOT / "config" / "sim.yaml")
    assert sim.pose.wheels_check and sim.pose.jump_window_s > 0  # on in the simulator too


def _latched_at(name):
    """A hook that notes when the fault ``name`` first stood in the safety layer (``seen["t"]``)."""
    seen = {}

    def hook(sim, t):
        if "t" not in seen and name in sim.core.safety.faults:
            seen["t"] = t
    return hook, seen


def _combine(*hooks):
    def run(sim, t):
        for h in hooks:
            h(sim, t)
    return run


def _report(name, out, latched_s=None):
    print(f"{name}: detect {out.detect_s if out.detect_s is None else round(out.detect_s, 3)} s, latched "
          f"{None if latched_s is None else round(latched_s - T_FAULT_S, 3)} s, after fault {out.travelled_after_fault_m:.3f} m, "
          f"after brake {out.travelled_after_detect_m if out.travelled_after_detect_m is None else round(out.travelled_after_detect_m, 3)} m, "
          f"collided {out.collided}, faults {sorted(k for k in out.result.summary.faults if k.startswith('fault:'))}")


def _braked_from(out, t0):
    return all(c["brake"] for c in out.sim.records if c["t"] >= t0)


def _assert_caught(out, within_s):
    assert out.detect_s is not None and out.detect_s <= within_s + 1e-9
    assert not out.collided
    assert _braked_from(out, T_FAULT_S + out.detect_s)  # latched: no re-arm in these runs


# -- the odometry and the check on their own ----------------------------------------------------------

def test_odometry_follows_the_single_track_model_and_restarts_after_a_gap():
    odo = WheelOdometry(wheelbase_m=0.324, horizon_s=2.0, max_gap_s=0.25)
    for k in range(11):  # 1 m/s straight for 1 s, samples at 10 Hz
        odo.add(k * 0.1, 1.0, 0.0)
    a, b = odo.at(0.0), odo.at(1.0)
    assert b.x_m - a.x_m == pytest.approx(1.0) and b.y_m == pytest.approx(0.0) and b.distance_m == pytest.approx(1.0)
    assert odo.at(1.2).x_m == pytest.approx(1.2)  # held after the last sample ...
    assert odo.at(1.3) is None  # ... for at most max_gap_s
    # an arc: steering 0.3 rad -> radius L / tan(0.3); a quarter circle
    odo = WheelOdometry(0.324, 10.0, 0.25)
    radius = 0.324 / math.tan(0.3)
    t_end = 0.5 * math.pi * radius
    n = round(t_end / 0.1)
    for k in range(n + 1):
        odo.add(k * t_end / n, 1.0, 0.3)
    end = odo.at(t_end)
    assert end.yaw_rad == pytest.approx(0.5 * math.pi, abs=1e-6)
    assert (end.x_m, end.y_m) == pytest.approx((radius, radius), abs=0.01)
    odo.add(t_end + 0.5, 1.0, 0.0)  # 0.5 s without STATUS: the integration starts again
    assert odo.restarts == 1 and odo.at(t_end) is None


def test_the_check_refuses_a_disagreement_beyond_its_bound_and_judges_nothing_without_odometry():
    odo = WheelOdometry(0.324, 2.0, 0.25)
    check = PoseWheelCheck(window_s=0.5, abs_m=0.05, fraction=0.1)
    assert check.check(StampedPose(0.0, 0.0, 0.0, 0.0), odo) == (True, None) and check.unchecked == 1  # no STATUS yet
    for k in range(21):
        odo.add(k * 0.1, 1.0, 0.0)
    verdicts = [check.check(StampedPose(0.01 * i, 0.01 * i, 0.0, 0.0), odo) for i in range(1, 201)]
    assert all(v == (True, None) for v in verdicts) and check.worst_ratio < 1e-6
    # bound at 1 m/s over 0.5 s: 0.05 + 0.1 x 0.5 = 0.10 m
    assert check.check(StampedPose(2.01, 2.01, 0.099, 0.0), odo) == (True, None)
    assert check.check(StampedPose(2.02, 2.02, 0.102, 0.0), odo) == (False, "pose vs wheels")


# -- the pose against the wheels -------------------------------------------------------------------

def test_the_attack_set_up_runs_without_a_false_trip(tmp_path):
    out = run_attack(_cfg(tmp_path), None, "pose", time_limit_s=8.0)
    core = out.sim.core
    _report("no fault", out)
    print("worst error / bound", round(core.wheel_check.worst_ratio, 3), "checked", core.wheel_check.checked)
    assert not any(k in out.result.summary.faults for k in ("fault:pose vs wheels", "fault:pose jump", "fault:pose conflict", "fault:actuator"))
    assert core.wheel_check.checked > 500 and core.wheel_check.worst_ratio < 0.6


def test_a_pose_walked_5_m_in_steps_under_the_per_frame_limit_is_refused(tmp_path):
    """0.14 m a frame at 100 Hz (each under the per-frame jump limit of 0.165 m), 5 m in 0.36 s."""
    def walk(sim, t):
        on = T_FAULT_S <= t and sim.vicon.moved_m[0] < 5.0
        sim.faults.vicon_walk_step_m = (0.14, 0.0) if on else (0.0, 0.0)

    out = run_attack(_cfg(tmp_path), walk, "pose")
    _report("walk", out)
    _assert_caught(out, 0.1)
    assert {"fault:pose vs wheels", "fault:pose jump"} <= set(out.result.summary.faults)  # both checks refuse it
    assert out.sim.vicon.moved_m[0] >= 5.0  # the whole walk was sent
    assert all(abs(c["pose"][0] - out.sim.plant.trajectory[-1][1]) < 6.0 for c in out.sim.records if "pose" in c)
    assert out.travelled_after_fault_m < 0.5


def test_the_windowed_jump_check_alone_refuses_the_walk(tmp_path):
    """Without the wheels the jump check's window bounds the walk too (steps no longer add up)."""
    def walk(sim, t):
        on = T_FAULT_S <= t and sim.vicon.moved_m[0] < 5.0
        sim.faults.vicon_walk_step_m = (0.14, 0.0) if on else (0.0, 0.0)

    cfg = _cfg(tmp_path)
    cfg = replace(cfg, pose=replace(cfg.pose, wheels_check=False))
    out = run_attack(cfg, walk, "pose jump")
    _report("walk, jump check only", out)
    _assert_caught(out, 0.1)
    assert out.sim.core.pose_check.rejected >= 10


@pytest.mark.parametrize("drift", [(0.3, 0.0), (0.0, 0.3), (-0.3, 0.0)], ids=["ahead", "sideways", "behind"])
def test_a_pose_drifting_at_0_3_mps_is_refused(tmp_path, drift):
    def inject(sim, t):
        sim.faults.vicon_drift_mps = drift if t >= T_FAULT_S else (0.0, 0.0)

    out = run_attack(_cfg(tmp_path), inject, "pose vs wheels")
    _report(f"drift {drift}", out)
    _assert_caught(out, 0.4)
    assert out.travelled_after_fault_m < 0.7


def test_a_pose_that_stands_still_while_the_wheels_turn_is_refused_and_stays_latched_until_a_rearm(tmp_path):
    hook, seen = _latched_at("pose vs wheels")

    def inject(sim, t):
        sim.faults.vicon_frozen = T_FAULT_S <= t < 3.0
        if abs(t - 4.0) < 1e-6:
            sim.core.safety.request_rearm(t)

    # A real S2's ranges are never bit-identical twice (the noiseless fake's are: then the pose's
    # jump back at 3.0 s, with the car standing, reads as a frozen LiDAR and holds the car too).
    cfg = _cfg(tmp_path)
    cfg = replace(cfg, sim=replace(cfg.sim, lidar_noise_m=0.003))
    out = run_attack(cfg, _combine(hook, inject), "pose vs wheels", time_limit_s=5.0)
    _report("frozen pose", out, seen.get("t"))
    assert out.detect_s is not None and out.detect_s <= 0.1 + 1e-9 and not out.collided
    assert all(c["brake"] for c in out.sim.records if T_FAULT_S + out.detect_s <= c["t"] < 4.0)  # the stream agrees again at 3.5 s: still latched
    assert any(not c["brake"] for c in out.sim.records if c["t"] > 4.1)  # re-armed


def test_a_pose_that_moves_while_the_wheels_stand_still_is_refused(tmp_path):
    """The car stopped (no goal from 1 s); the pose walks off at 0.3 m/s; the goal comes back."""
    hook, seen = _latched_at("pose vs wheels")
    state = {}

    def inject(sim, t):
        if abs(t - 1.0) < 1e-6:
            state["mission"] = sim.core.mission
            sim.core.cancel()
        if abs(t - (T_FAULT_S + 0.5)) < 1e-6:
            sim.core.set_mission(state["mission"])
        sim.faults.vicon_drift_mps = (0.3, 0.0) if t >= T_FAULT_S else (0.0, 0.0)
        if abs(t - T_FAULT_S) < 1e-6:
            state["v"] = sim.plant.v

    out = run_attack(_cfg(tmp_path), _combine(hook, inject), "pose vs wheels", time_limit_s=4.0)
    _report("pose moves, wheels still", out, seen.get("t"))
    assert state["v"] == 0.0
    assert "t" in seen and seen["t"] - T_FAULT_S <= 0.25
    assert out.travelled_after_fault_m == 0.0  # the goal came back, the fault held the car
    assert all(c["brake"] for c in out.sim.records if c["t"] >= T_FAULT_S)


def test_missing_telemetry_is_a_latched_fault_in_the_robot_configuration(tmp_path):
    def inject(sim, t):
        sim.faults.telemetry_paused = t >= T_FAULT_S

    out = run_attack(_cfg(tmp_path), inject, "stale STATUS")
    _report("telemetry paused", out)
    _assert_caught(out, 0.2 + 0.1 + 0.03)  # the last STATUS (<= 20 ms), status_max_age_s, a tick
    assert out.result.summary.faults.get("fault:actuator") == 1


# -- Vicon streams -----------------------------------------------------------------------------------

def _object(x_m, y_m):
    return [ViconObject("robot", (1000.0 * x_m, 1000.0 * y_m, 0.0), (0.0, 0.0, 0.0))]


def _second_stream(frame_offset, source, x_m=8.0, y_m=2.5, replace_genuine=False, frame_step=1):
    def packets(frame, packet):
        fake = encode_object_stream(frame * frame_step + frame_offset, _object(x_m, y_m))
        return [(fake, source)] if replace_genuine else [(packet, TRACKER), (fake, source)]
    return packets


@pytest.mark.parametrize("attack", [
    ("forged Tracker address, 50 frames ahead", 50, TRACKER),
    ("a second source, 50 frames ahead", 50, ("127.0.0.2", 51001)),
    ("a second source, 500 frames behind", -500, ("127.0.0.2", 51001)),
    ("the Tracker's address, the same frame numbers first", 0, TRACKER),
], ids=["forged-ahead", "second-ahead", "second-behind", "same-frames"])
def test_two_interleaved_vicon_streams_are_a_pose_conflict(tmp_path, attack):
    name, offset, source = attack

    def inject(sim, t):
        if t < T_FAULT_S:
            sim.faults.vicon_packet = None
        elif offset == 0:  # the attacker's copy of each frame number arrives first
            sim.faults.vicon_packet = lambda f, p: [(encode_object_stream(f, _object(8.0, 2.5)), source), (p, TRACKER)]
        else:
            sim.faults.vicon_packet = _second_stream(offset, source)

    out = run_attack(_cfg(tmp_path), inject, "pose conflict")
    st = out.sim.vicon.receiver.stats
    _report(name, out)
    _assert_caught(out, 0.1)
    assert st.conflicts >= 1
    # the attacker's 8 m never became the believed pose
    assert all(c["pose"][0] < 6.0 for c in out.sim.records if "pose" in c)


def test_a_frame_counter_that_runs_ahead_of_the_clock_is_a_pose_conflict(tmp_path):
    """One stream from the Tracker's address whose numbers advance 50 a packet (5000 frames/s at
    100 Hz; each step within the per-packet bound of 100 + 2000 x 0.01)."""
    def inject(sim, t):
        sim.faults.vicon_packet = None if t < T_FAULT_S else (
            lambda f, p: [(encode_object_stream(f + 50 * round((sim.t - T_FAULT_S) * 100), _object(*sim.plant.pose()[:2])), TRACKER)])

    out = run_attack(_cfg(tmp_path), inject, "pose conflict")
    _report("frame counter ahead", out)
    _assert_caught(out, 0.1)
    assert out.sim.vicon.receiver.stats.conflicts >= 1 and out.sim.vicon.receiver.conflict is not None


def test_the_runtime_wiring_latches_a_receivers_conflict_every_cycle(tmp_path):
    """``CycleIO.before`` (real time and lockstep alike) polls the pose source's ``conflict``."""
    from types import SimpleNamespace

    from onboard.core import ControlCore
    from onboard.runtime import CycleIO

    cfg = _cfg(tmp_path)
    core = ControlCore(cfg, controller=None, planner=SimpleNamespace(reset=lambda: None))
    source = SimpleNamespace(conflict=None)
    io = CycleIO(cfg, core, actuator=SimpleNamespace(), run_log=None, pose_source=source)
    io.before(1.0)
    assert "pose conflict" not in core.safety.faults
    source.conflict = "two streams"
    io.before(1.1)
    assert "pose conflict" in core.safety.faults and not core.safety.armed
