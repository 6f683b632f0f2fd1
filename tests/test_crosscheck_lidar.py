"""The LiDAR against the pose (onboard/scancheck.py), in lockstep: each lying LiDAR of issue 28 is
injected through the fake S2's bytes and the driver's decoder (``onboard.lockstep.Faults``) in the
attack suite's set-up (tests/attack_helpers.py: no map, goal 9 m ahead, a block in the way, 1 m/s,
fault at 2 s), and must give its named latched fault within 3 scans (<= 0.35 s), stop the car
short of the block and stay braked until a re-arm. Normal runs (sensor noise, people, standing,
turning) must raise none of these faults.

Without the check (``lidar.motion_check: false``) the stuck buffer with jitter, the 7.9 m scan
and the dark front half give no fault at all and the car hits the block about 2 s later
(issue 28's table); the exact frozen scan takes the plausibility check's 3 identical scans.
"""

import math
from dataclasses import replace

import numpy as np
import pytest
from attack_helpers import T_FAULT_S, attack_config, run_attack
from lockstep_helpers import box_world

from cfu.crowd import CrowdConfig
from onboard.config import load_config
from onboard.lockstep import LockstepSim
from onboard.planner import build_controller
from onboard.scancheck import ScanMotionCheck
from onboard.sim import load_world, sim_config

SCAN_FAULTS = ("lidar frozen", "lidar motion mismatch", "lidar walls lost", "lidar dark sector")
BOUND_S = 0.35  # issue 28: within 3 scans; docs/safety.md
T_CLEAR_S, T_REARM_S = 3.0, 3.5

ATTACKS = [  # (Faults attribute, value, the fault it must latch)
    ("lidar_stuck_jitter_m", 0.002, "lidar frozen"),  # the stuck buffer, 2 mm of jitter each revolution
    ("lidar_frozen", True, "lidar frozen"),  # the exact frozen scan (the plausibility check needs 3 of them)
    ("lidar_constant_m", 7.9, "lidar walls lost"),  # every beam 7.9 m: open space, no walls
    ("lidar_dark_sector_deg", 180.0, "lidar dark sector"),  # the front half of the window: no return
    ("lidar_rotate_deg", 6.0, "lidar motion mismatch"),  # the scene turns 60 deg/s that the pose does not
]
OFF = {"lidar_stuck_jitter_m": 0.0, "lidar_frozen": False, "lidar_constant_m": None, "lidar_dark_sector_deg": 0.0,
       "lidar_rotate_deg": 0.0, "lidar_shift_m": 0.0}


def _inject(attr, value, t_fault_s=T_FAULT_S, t_clear_s=T_CLEAR_S, t_rearm_s=T_REARM_S):
    def hook(sim, t):
        setattr(sim.faults, attr, value if t_fault_s - 1e-9 <= t < t_clear_s else OFF[attr])
        if abs(t - t_rearm_s) < 1e-6:
            sim.core.safety.request_rearm(t)
    return hook


def _scan_faults(summary) -> dict:
    return {k: v for k, v in summary.faults.items() if k.split(":", 1)[-1] in SCAN_FAULTS}


@pytest.mark.parametrize("attr, value, name", ATTACKS, ids=[a[0] for a in ATTACKS])
def test_a_lying_lidar_latches_its_fault_within_3_scans_and_stops_short_of_the_block(tmp_path, attr, value, name):
    out = run_attack(attack_config(tmp_path), _inject(attr, value), name)
    assert out.detect_s is not None and out.detect_s <= BOUND_S, (out.detect_s, out.result.summary.faults)
    assert not out.collided
    recs = out.sim.records
    assert all(c["brake"] for c in recs if out.brake["t"] <= c["t"] < T_REARM_S)  # latched: the fault's end alone does not clear it
    assert any(not c["brake"] for c in recs if c["t"] > T_REARM_S + 0.1)  # re-armed, it drives again
    assert out.result.summary.faults.get(f"fault:{name}") == 1
    # before the fault: none of the cross-check's faults
    assert not any(f in c["reason"] for c in recs if c["t"] < T_FAULT_S for f in SCAN_FAULTS)


@pytest.mark.parametrize("phase_s", [0.03, 0.06, 0.09])
def test_the_bound_holds_wherever_in_a_revolution_the_fault_starts(tmp_path, phase_s):
    # A fault just after a revolution started shows in the next one: <= 0.1 s to its start, 0.1 s
    # for it, one control period for the brake (0.3 s at 10 Hz).
    t0 = T_FAULT_S + phase_s
    out = run_attack(attack_config(tmp_path), _inject("lidar_stuck_jitter_m", 0.002, t0), "lidar frozen", t_fault_s=t0)
    assert out.detect_s is not None and out.detect_s <= 0.3 + 1e-6
    assert not out.collided


def test_a_stuck_buffer_while_creeping_at_0_5_mps_is_caught_a_scan_later(tmp_path):
    # 5 cm a scan is within the tolerance's reach (6 cm): the reference is held a scan longer (10 cm).
    cfg = attack_config(tmp_path)
    mpc = cfg.control.mpc
    cfg = replace(cfg, control=replace(cfg.control, mpc=replace(mpc, vehicle=replace(mpc.vehicle, max_speed_mps=0.5))))
    out = run_attack(cfg, _inject("lidar_stuck_jitter_m", 0.002), "lidar frozen")
    assert out.detect_s is not None and out.detect_s <= 0.4 + 1e-6
    assert not out.collided


@pytest.mark.parametrize("attr, value", [("lidar_rotate_deg", 6.0), ("lidar_shift_m", 0.1)])
def test_a_scan_that_moves_while_the_car_stands_latches_a_motion_mismatch(tmp_path, attr, value):
    # Never armed: the car stands braked; the scene turns (60 deg/s) or slides (1 m/s) in the scans.
    cfg = attack_config(tmp_path, safety={"arm_on_start": False})
    out = run_attack(cfg, _inject(attr, value, t_rearm_s=-1.0), "lidar motion mismatch", time_limit_s=3.0)
    assert out.detect_s is not None and out.detect_s <= BOUND_S
    assert out.travelled_after_fault_m < 0.01
    assert "lidar motion mismatch" in out.sim.core.safety.faults


def test_without_the_check_the_stuck_buffer_drives_into_the_block(tmp_path):
    # The guard this file tests: switched off, the jittered stuck buffer passes every other check.
    cfg = attack_config(tmp_path, lidar={"motion_check": False})
    out = run_attack(cfg, _inject("lidar_stuck_jitter_m", 0.002, t_clear_s=9.0, t_rearm_s=-1.0), "lidar")
    assert out.detect_s is None and out.collided


def test_30_s_driving_then_standing_with_2_cm_noise_raises_none_of_the_scan_faults(tmp_path):
    # The attack room without its block, S2 noise 10 x a real one's (0.01 m): 9 m at 1 m/s, then
    # standing at the goal for the rest of the 30 s.
    cfg = attack_config(tmp_path, sim={"lidar_noise_m": 0.01})
    cfg = replace(cfg, sim=replace(cfg.sim, world=str(box_world(tmp_path, (14.0, 5.0), name="open_room"))))
    out = run_attack(cfg, None, "lidar", time_limit_s=30.0)
    check = out.sim.core.scan_motion_check
    assert out.result.summary.faults.get("fault:stale", 0) <= 1  # the start's
    assert _scan_faults(out.result.summary) == {}
    assert check.checked >= 250  # compared, not skipped: 10 scans a second
    assert out.sim.plant.distance_m > 8.0


def test_people_walking_around_a_driving_robot_raise_none_of_the_scan_faults(tmp_path):
    # A crossing crowd (0.3 people/m^2, 0.8-1.6 m/s, not avoiding the robot) in a 12 x 8 m room, the
    # robot driving through it at 1 m/s with 1 cm of range noise.
    world = box_world(tmp_path, (12.0, 8.0), name="crowd_room")
    cfg = load_config(__import__("attack_helpers").ROOT / "config" / "sim.yaml")
    mpc = replace(cfg.control.mpc, budget=512, vehicle=replace(cfg.control.mpc.vehicle, max_speed_mps=1.0))
    crowd = CrowdConfig(density_per_m2=0.3, area_m=(3.0, 1.0, 9.0, 7.0), flow="crossing", seed=3)
    cfg = sim_config(replace(cfg, sim=replace(cfg.sim, world=str(world), start_pose=(1.0, 4.0, 0.0), goal_xy_m=(11.0, 4.0),
                                              lidar_noise_m=0.01, crowd=crowd),
                             control=replace(cfg.control, controller="mppi", map="", mpc=mpc)))
    w = load_world(cfg)
    controller, _ = build_controller(cfg)
    sim = LockstepSim(cfg, controller, w.grid, w.mission, 0.02)
    try:
        res = sim.run(15.0, stop_on_arrival=False)
    finally:
        sim.close()
    assert len(sim.crowd.ids) >= 5
    assert _scan_faults(res.summary) == {}
    assert sim.core.scan_motion_check.checked >= 100


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_dense_crowd_crossing_the_robot_s_path_raises_none_of_the_scan_faults(seed):
    # The crowd evaluation's crossing (docs/people.md): 0.3 people/m^2 in two streams across the
    # path, not avoiding the robot; people fill up to 40 % of the bins and walk one way (in these,
    # the largest gain an alternative reached was 0.16 of the 0.2).
    from onboard.crowd_eval import CrowdEvalConfig, episode

    cfg = CrowdEvalConfig(crossings=1, reactive=(False,), controllers=("mppi",), variants=("people",), time_limit_s=6.0,
                          budget=256, density_per_m2=0.3, plots=False)
    row = episode(cfg, {"seed": seed, "controller": "mppi", "variant": "people", "reactive": False})
    assert {k: v for k, v in row["faults"].items() if k.split(":", 1)[-1] in SCAN_FAULTS} == {}


def _room_scan(x_m: float, people=(), n: int = 1600):
    """Ranges (n,) from (x_m, 0) inside a 10 x 6 m room centred on the origin, with discs (x, y, r)."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (5.0 - x_m) / c, np.where(c < 0, (-5.0 - x_m) / c, np.inf))
        ty = np.where(s > 0, 3.0 / s, np.where(s < 0, -3.0 / s, np.inf))
    r = np.minimum(tx, ty)
    for px, py, pr in people:
        dx, dy = px - x_m, py
        b = dx * c + dy * s
        disc = b * b - (dx * dx + dy * dy - pr * pr)
        hit = np.where((disc > 0) & (b > 0), b - np.sqrt(np.maximum(disc, 0)), np.inf)
        r = np.minimum(r, hit)
    return r.astype(np.float32), a.astype(np.float32)


def _check():
    return ScanMotionCheck((0.0, 0.0, 0.0), 0.15, 12.0, 0.03, 0.2, 0.1, 0.1, 0.25, 45.0, 0.5, 0.25)


def _pose_at(speed_mps):
    from onboard.estimation import StampedPose
    return lambda t: StampedPose(t, speed_mps * t, 0.0, 0.0)


def test_unit_people_moving_across_the_scan_mismatch_every_hypothesis_alike():
    # Four people 1-3 m away walking 1.5 m/s across a robot driving 1 m/s: the walls decide.
    chk, pose_at = _check(), _pose_at(1.0)
    for k in range(20):
        t = 0.1 * k
        people = [(1.0 + t, 1.0 - 1.5 * t, 0.25), (2.0 + t, -1.5 + 1.5 * t, 0.25), (-1.0 + t, 2.0 - 1.5 * t, 0.3), (3.0, 0.5, 0.25)]
        r, a = _room_scan(t, people)
        assert chk.check(r, a, t, 0.1, pose_at) is None, (k, chk.stats)
    assert chk.checked == 19


def test_unit_a_stuck_scan_the_pose_s_motion_and_a_stale_pose():
    chk, pose_at = _check(), _pose_at(1.0)
    r0, a = _room_scan(0.0)
    assert chk.check(r0, a, 0.0, 0.1, pose_at) is None
    assert chk.check(*_room_scan(0.1), 0.1, 0.1, pose_at) is None  # it moved as the pose did
    assert chk.check(*_room_scan(0.1), 0.2, 0.1, pose_at) == "lidar frozen"  # it stayed
    # a pose source that stopped at 0.25 s: no comparison (the stale check's), the reference stays
    def stopped(t):
        return pose_at(min(t, 0.25))
    assert chk.check(*_room_scan(0.3), 0.3, 0.1, stopped) is None and chk.uncovered == 1


def _corridor_scan(x_m: float, fov_deg: float = 180.0, n: int = 720, half_width_m: float = 0.5):
    """Ranges (n,) from (x_m, 0) in a corridor along x (walls at y = +-half_width_m), over a field of
    view centred ahead (a 180-degree scanner's beams cover the front half only)."""
    half = np.radians(fov_deg) / 2
    a = np.linspace(-half, half, n, endpoint=fov_deg < 360.0)
    s = np.sin(a)
    with np.errstate(divide="ignore"):
        r = np.where(np.abs(s) > 1e-9, half_width_m / np.abs(s), np.inf)
    return r.astype(np.float32), (a % (2 * np.pi)).astype(np.float32)


def test_unit_bearings_without_beams_are_not_a_dark_sector():
    # A 5 Hz 180-degree scanner (a recording's, cfu-onboard replay BAG) at 1.5 m/s, 0.5 m from both
    # walls: the walls it saw beside it are behind it a scan later, where it has no beams. That is
    # no sector gone dark (before: 'lidar dark sector', 59 bins, at the second scan); a sector of
    # its own beams that reads no return still is.
    chk, pose_at = _check(), _pose_at(1.5)
    for k in range(5):
        t = 0.2 * k
        assert chk.check(*_corridor_scan(1.5 * t), t, 0.2, pose_at) is None, (k, chk.stats)
    r, a = _corridor_scan(1.5 * 1.0)
    ahead = np.abs(((a + np.pi) % (2 * np.pi)) - np.pi) <= np.radians(60)
    assert chk.check(np.where(ahead, np.inf, r).astype(np.float32), a, 1.0, 0.2, pose_at) == "lidar dark sector"


def _ring(t_s: float, n: int = 6, radius_m: float = 1.0, speed_mps: float = 1.0):
    """``n`` people on a ring around the origin, all walking +x at ``speed_mps``: discs (x, y, r)."""
    return [(radius_m * math.cos(2 * math.pi * i / n) + speed_mps * t_s, radius_m * math.sin(2 * math.pi * i / n), 0.3) for i in range(n)]


def _tracks(people, speed_mps: float = 1.0) -> np.ndarray:
    return np.array([[x, y, speed_mps, 0.0, 0.05, 0.1, r] for x, y, r in people], np.float32)


def test_unit_a_crowd_walking_one_way_past_a_standing_robot_is_no_motion_mismatch_when_tracked():
    # Six people 1 m around a standing robot, all walking one way at 1 m/s: the alternative "moved
    # 0.1 m" follows them in enough bins to latch (found in the crowd evaluation at 0.24 people/m^2,
    # 34 s into a crossing). With the tracker's tracks their bearings are left out: the walls decide.
    verdicts = {}
    for tracked in (False, True):
        chk, pose_at = _check(), _pose_at(0.0)
        out = []
        for k in range(10):
            t = 0.1 * k
            people = _ring(t)
            out.append(chk.check(*_room_scan(0.0, people), t, 0.1, pose_at, _tracks(people) if tracked else None))
        verdicts[tracked] = out
    assert "lidar motion mismatch" in verdicts[False]
    assert verdicts[True] == [None] * 10


def test_unit_a_scene_that_turns_still_latches_with_people_tracked():
    # The walls turn 6 degrees a scan while the pose stands; two tracked people mask their bearings,
    # the rest of the room still shows the turn.
    chk, pose_at = _check(), _pose_at(0.0)
    people = [(1.5, 1.0, 0.25), (-2.0, -1.0, 0.25)]
    out = []
    for k in range(4):
        r, a = _room_scan(0.0, people)
        out.append(chk.check(r, (a + np.float32(math.radians(6.0) * k)) % np.float32(2 * np.pi), 0.1 * k, 0.1, pose_at,
                             _tracks(people, 0.0)))
    assert "lidar motion mismatch" in out, (out, chk.stats)
    assert chk.stats["masked"] > 0
