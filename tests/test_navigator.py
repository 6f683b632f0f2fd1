"""The navigator (cfu.navigator): goal checker, progress checker, backups and the stuck outcome."""

import math

import numpy as np
import pytest

from cfu.dynamics import BicycleParams
from cfu.mission import Mission
from cfu.navigator import BackupPlan, Navigator, NavigatorConfig, approach_speed, backup_command, goal_reached
from onboard.commands import CommandError, _optional_number

VEHICLE = BicycleParams(min_speed_mps=0.0)


def test_arrival_is_the_goal_pose_within_tolerance_and_stopped():
    cfg = NavigatorConfig(goal_xy_tolerance_m=0.25, goal_yaw_tolerance_rad=0.25, stopped_speed_mps=0.1)
    m = Mission((2.0, 0.0), goal_yaw=math.pi / 2)
    near_wrong_yaw = m.local_targets((1.9, 0.0, 0.0))
    assert goal_reached(near_wrong_yaw, 0.0, cfg, m) == (False, False)
    aligned = m.local_targets((1.9, 0.0, math.pi / 2 - 0.2))
    assert goal_reached(aligned, 0.5, cfg, m) == (True, False)  # there, but moving: not arrived
    assert goal_reached(aligned, 0.05, cfg, m) == (True, True)
    own = Mission((2.0, 0.0), goal_yaw=math.pi / 2, yaw_tolerance_rad=0.1)  # a goal's own tolerance wins
    assert goal_reached(own.local_targets((1.9, 0.0, math.pi / 2 - 0.2)), 0.0, cfg, own) == (False, False)


def test_the_approach_stops_at_the_goal():
    assert approach_speed(0.1, 0.25, 0.8) == 0.0
    v = approach_speed(2.0, 0.25, 0.8)
    assert math.isclose(v * v / (2 * 0.8), 2.0 - 0.125)


def _occupancy_free(poses):
    return np.zeros(poses.shape[:-1], np.float32)


def test_standing_still_starts_a_backup_and_recoveries_run_out_into_stuck():
    cfg = NavigatorConfig(stall_s=1.0, max_recoveries=2, backup_distance_m=0.5, backup_timeout_s=1.0)
    nav = Navigator(Mission((5.0, 0.0)), cfg, VEHICLE)
    modes = []
    t = 0.0
    for _ in range(200):  # a car that never moves
        step = nav.begin(t, (0.0, 0.0, 0.0), 0.0)
        modes.append(step.mode)
        if step.mode == "stuck":
            break
        nav.finish(step, 1.0, now_s=t)
        t += 0.1
    assert modes[:5] == ["drive"] * 5 and "backup" in modes
    assert modes[-1] == "stuck" and nav.recoveries_total == 2
    assert modes.index("backup") == pytest.approx(10, abs=1)  # after stall_s


def test_no_collision_free_sample_for_a_while_starts_a_backup():
    nav = Navigator(Mission((5.0, 0.0)), NavigatorConfig(blocked_cycles=3), VEHICLE)
    modes = []
    for i in range(5):
        step = nav.begin(0.1 * i, (0.1 * i, 0.0, 0.0), 1.0)  # moving, but every sample collides
        modes.append(step.mode)
        nav.finish(step, 0.0, now_s=0.1 * i)
    assert modes == ["drive", "drive", "drive", "backup", "backup"]


def test_no_collision_free_sample_with_people_beside_the_car_is_waiting_not_a_backup():
    # A stream of people crossing in front of the goal leaves no free sample: backing up into the
    # people behind would not open the way. Without them, the same cycles back up (the test above).
    nav = Navigator(Mission((5.0, 0.0)), NavigatorConfig(blocked_cycles=3, stall_s=1.0), VEHICLE)
    steps = []
    for i in range(60):
        step = nav.begin(0.1 * i, (0.0, 0.0, 0.0), 0.0, people_near=True)
        steps.append(step)
        nav.finish(step, 0.0, now_s=0.1 * i)
    assert {s.mode for s in steps} == {"drive"} and nav.recoveries_total == 0
    assert sum(s.reason == "waiting for people" for s in steps) >= 60 // 4


def test_leaving_the_route_asks_for_a_replan():
    route = np.array([[0.0, 0.0], [10.0, 0.0]])
    nav = Navigator(Mission((10.0, 0.0), route), NavigatorConfig(off_route_m=0.7), VEHICLE)
    assert nav.begin(0.0, (1.0, 0.3, 0.0), 1.0).replan is None
    assert nav.begin(0.1, (1.1, 1.5, 0.0), 1.0).replan == "off route"


def test_a_backup_drives_backwards_on_a_free_arc_and_stops_when_boxed_in():
    plan = BackupPlan(None, 1.0, (0.0, 0.0), 0.0, 0.8)
    cfg = NavigatorConfig()
    speed, steer, blocked = backup_command(plan, (0.0, 0.0, 0.0), _occupancy_free, VEHICLE, cfg)
    assert speed < 0 and not blocked and steer == pytest.approx(-VEHICLE.max_steer_rad)  # the nose swings left

    def wall_behind_left(poses):  # everything with y < -0.05 behind the car is occupied: the full-lock arc is not free
        return np.where((poses[..., 0] < -0.05) & (poses[..., 1] < -0.02), 1.0, 0.0).astype(np.float32)

    speed, steer, blocked = backup_command(plan, (0.0, 0.0, 0.0), wall_behind_left, VEHICLE, cfg)
    assert not blocked and steer >= 0.0  # straight back or the other way, not into the wall
    speed, _, blocked = backup_command(plan, (0.0, 0.0, 0.0), lambda p: np.ones(p.shape[:-1], np.float32), VEHICLE, cfg)
    assert blocked and speed == 0.0


def test_a_goal_command_checks_its_heading_and_tolerances():
    assert _optional_number({"yaw": 1.5}, "yaw", None) == 1.5
    assert _optional_number({}, "yaw", None) is None
    for bad in ({"yaw": "north"}, {"yaw": float("nan")}, {"yaw": True}):
        with pytest.raises(CommandError, match="yaw"):
            _optional_number(bad, "yaw", None)
    with pytest.raises(CommandError, match="outside"):
        _optional_number({"xy_tolerance": -0.1}, "xy_tolerance", (0.0, 100.0))


def test_the_goal_angle_critic_scores_the_heading_near_a_goal_that_has_one():
    from cfu.critics import CriticConfig, CriticContext, build_critic

    critic = build_critic(CriticConfig("goal_angle", params={"threshold_m": 1.0}))
    states = np.zeros((3, 2, 4), np.float32)
    states[:, 1, 0] = (1.9, 1.9, 0.5)  # two states near the goal at (2, 0), one far from it
    states[:, 1, 2] = (0.0, 1.0, 1.0)
    ctx = CriticContext(np.array([2.0, 0.0], np.float32), 0.15, lambda p: np.zeros(p.shape[:-1], np.float32), goal_yaw=0.0)
    per_state = critic.score(states, ctx).per_state
    assert per_state[0, 1] == 0.0 and per_state[1, 1] == pytest.approx(1.0) and per_state[2, 1] == 0.0
    ctx.goal_yaw = None
    assert critic.score(states, ctx).per_state is None  # a goal without a heading: nothing to say


def test_a_lead_out_runs_the_lookahead_on_through_a_goal_with_a_heading():
    from cfu.mission import MissionConfig

    route = np.array([[0.0, 0.0], [5.0, 0.0]])
    plain = Mission((5.0, 0.0), route, MissionConfig(lookahead_m=2.0), goal_yaw=0.0)
    lead = Mission((5.0, 0.0), route, MissionConfig(lookahead_m=2.0, lead_out_m=2.0), goal_yaw=0.0)
    assert plain.local_targets((4.0, 0.0, 0.0)).goal_xy[0] == pytest.approx(1.0)  # the goal itself
    t = lead.local_targets((4.0, 0.0, 0.0))
    assert t.goal_xy[0] == pytest.approx(2.0) and t.remaining_m == pytest.approx(1.0) and lead.length_m == pytest.approx(5.0)
    assert float(np.abs(t.path_xy[:, 0]).max()) <= 1.0 + 1e-6  # the path ahead (critics, blocked checks) ends at the goal


def test_among_people_recoveries_go_on_instead_of_latching_stuck():
    from cfu.dynamics import BicycleParams
    from cfu.mission import Mission
    from cfu.navigator import Navigator, NavigatorConfig

    cfg = NavigatorConfig(max_recoveries=1, stall_s=0.5)
    for near, expect in ((False, "stuck"), (True, "backup")):
        nav = Navigator(Mission((5.0, 0.0)), cfg, BicycleParams(min_speed_mps=0.0, max_speed_mps=1.0))
        t, modes = 0.0, []
        while t < 30.0 and "stuck" not in modes:
            step = nav.begin(t, (0.0, 0.0, 0.0), 0.0, people_near=near)  # standing still, never any closer
            modes.append(step.mode)
            nav.finish(step, 1.0, step.mode == "backup", t)  # a backup finds no room: it ends at once
            t += 0.1
        assert ("stuck" in modes) == (expect == "stuck")
        assert "backup" in modes
