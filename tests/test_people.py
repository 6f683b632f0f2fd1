"""Moving people in the plan and in the safety layer: the predictions (cfu.moving), the
dynamic_obstacle critic, and the speed and separation monitor (onboard.separation)."""

import math

import numpy as np
import pytest

from cfu.controllers import ControllerConfig, make_controller
from cfu.costs import CostConfig, FootprintSpec, FootprintTable, TrajectoryCost
from cfu.critics import DEFAULT_CRITICS, CriticConfig
from cfu.dynamics import BicycleParams, rollout
from cfu.moving import PredictionConfig, predict_local, swept_occupancy
from cfu.perception import LocalMapSpec, build_local_map
from onboard.separation import SeparationConfig, SeparationMonitor, footprint_gaps

SPEC = LocalMapSpec()
EMPTY = build_local_map(np.zeros(SPEC.geometry.shape, bool), SPEC)
DYNAMIC = CriticConfig("dynamic_obstacle", weight=200.0, params={"margin_m": 0.5, "penalty": 2000.0})
F32 = np.float32


def _track(x, y, vx, vy, pos_std=0.05, vel_std=0.1, radius=0.25):
    return np.array([[x, y, vx, vy, pos_std, vel_std, radius]], F32)


def _cost(moving, critics=DEFAULT_CRITICS + (DYNAMIC,)):
    cfg = CostConfig(critics=critics)
    table = FootprintTable(EMPTY.costmap, EMPTY.geometry, cfg.footprint)
    return TrajectoryCost(cfg, table, np.array([6.0, 0.0], F32), critics=None, dt_s=0.1, moving=moving)


def _straight(speeds):
    """Rollouts (len(speeds), 21, 4) straight ahead at constant speeds."""
    vehicle = BicycleParams(min_speed_mps=0.0, max_speed_mps=2.0)
    u = np.zeros((len(speeds), 20, 2), F32)
    states = np.concatenate([rollout(np.array([0, 0, 0, v], F32), u[i : i + 1], 0.1, vehicle) for i, v in enumerate(speeds)])
    return states


def test_predictions_are_in_the_robot_frame_and_grow_with_uncertainty():
    # The robot at (1, 1) facing +y (yaw 90 deg); a person 2 m further along +y walking in +x.
    mv = predict_local(_track(1.0, 3.0, 1.0, 0.0, pos_std=0.1, vel_std=0.2), (1.0, 1.0, math.pi / 2), steps=10, dt_s=0.1,
                       config=PredictionConfig(sigma=1.0))
    assert mv.centres.shape == (1, 11, 2)
    np.testing.assert_allclose(mv.centres[0, 0], [2.0, 0.0], atol=1e-5)  # straight ahead
    np.testing.assert_allclose(mv.centres[0, 10], [2.0, -1.0], atol=1e-5)  # +x in the map is the robot's right
    assert mv.radii[0, 0] == pytest.approx(0.25 + 0.1, abs=1e-6)
    assert mv.radii[0, 10] == pytest.approx(0.25 + math.hypot(0.1, 0.2 * 1.0), abs=1e-5)
    # Far and non-finite tracks are left out; the nearest max_tracks are kept.
    far = np.concatenate([_track(50.0, 0.0, 0, 0), _track(np.nan, 0, 0, 0), _track(1.0, 0.0, 0, 0), _track(2.0, 0.0, 0, 0)])
    mv = predict_local(far, (0, 0, 0), 5, 0.1, PredictionConfig(max_tracks=1))
    assert len(mv) == 1 and mv.centres[0, 0, 0] == pytest.approx(1.0)
    assert predict_local(np.zeros((0, 7)), (0, 0, 0), 5, 0.1) is None


def test_the_critic_checks_each_state_against_the_prediction_at_its_time():
    # A person 2 m ahead crossing from the left at 1.5 m/s reaches the robot's line after ~1.3 s.
    mv = predict_local(_track(2.0, 2.0, 0.0, -1.5), (0, 0, 0), 20, 0.1)
    states = _straight([1.5, 0.0, 0.3])
    terms = _cost(mv)(states)
    # At 1.5 m/s the robot is where the person crosses when it crosses: a collision there.
    assert terms.collided[0]
    assert 10 <= terms.first_collision[0] <= 16
    # Standing still, or creeping (0.6 m in 2 s), the person passes in front: no collision.
    assert not terms.collided[1] and not terms.collided[2]
    # The same rollouts against the same snapshot, people ignored: nothing collides (the failure mode).
    assert not _cost(None)(states).collided.any()
    # The person's position now (not its prediction) would not have seen it either.
    static_now = predict_local(_track(2.0, 2.0, 0.0, 0.0), (0, 0, 0), 20, 0.1)
    assert not _cost(static_now)(states).collided[0]


def test_a_person_already_close_does_not_make_every_rollout_collide():
    # A person close behind-beside the robot, inside its prediction margin: rollouts that keep or grow the gap are no collision.
    mv = predict_local(_track(-0.1, 0.42, 0.0, 0.0, vel_std=0.0, radius=0.25), (0, 0, 0), 20, 0.1)
    terms = _cost(mv)(_straight([0.0, 0.5]))
    assert not terms.collided.any()
    assert terms.parts["dynamic_obstacle"][0] > 0.0  # it still pays for the closeness


def test_a_controller_yields_to_a_crossing_person():
    crit = DEFAULT_CRITICS + (DYNAMIC,)
    cfg = ControllerConfig(budget=1024, horizon_s=2.0, cost=CostConfig(critics=crit), vehicle=BicycleParams(min_speed_mps=0.0, max_speed_mps=1.5))
    mv = predict_local(_track(2.0, 2.0, 0.0, -1.5), (0, 0, 0), cfg.steps, 0.1)
    accel: dict[str, list[float]] = {"ignored": [], "predicted": []}
    for seed in range(10):  # one MPPI cycle is one noisy weighted mean: paired over seeds
        for name, moving in (("ignored", None), ("predicted", mv)):
            ctl = make_controller("mppi", cfg, seed=seed)
            for _ in range(4):
                res = ctl.command(1.2, np.array([6.0, 0.0], F32), EMPTY, moving=moving)
            accel[name].append(res.accel_mps2)
            ctl.close()
    ignored, predicted = np.array(accel["ignored"]), np.array(accel["predicted"])
    assert (ignored > 0.0).all()  # towards the goal, through where the person will be
    assert (predicted < ignored).all()  # with the prediction, slower on every seed
    assert predicted.mean() < -0.3 and (predicted < 0.0).mean() >= 0.6  # most slow down to let the person pass


def test_swept_occupancy_marks_where_people_walk_soon():
    mv = predict_local(_track(2.0, 1.0, 0.0, -1.0), (0, 0, 0), 20, 0.1)
    lm = swept_occupancy(EMPTY, mv, SPEC, horizon_s=1.0)
    def occ(x, y):
        return lm.occupancy[SPEC.geometry.world_to_index(np.array([[x, y]]))[:2]][0]
    assert occ(2.0, 1.0) and occ(2.0, 0.0)  # now and after 1 s
    assert not occ(2.0, -1.5)  # beyond the swept horizon
    assert lm.sdf[SPEC.geometry.world_to_index(np.array([[2.0, 0.5]]))[:2]][0] < 0.0
    assert swept_occupancy(EMPTY, None, SPEC, 1.0) is EMPTY


# -- speed and separation -------------------------------------------------------------------------

FOOT = FootprintSpec()


def test_footprint_gaps_are_distances_to_the_rectangle():
    pose = (0.0, 0.0, 0.0)  # rectangle x in [-0.10, 0.40], y in [-0.15, 0.15]
    d, n = footprint_gaps(pose, FOOT.length_m, FOOT.width_m, FOOT.rear_offset_m, np.array([[1.4, 0.0], [0.0, 1.15], [1.4, 1.15], [0.1, 0.0]]))
    np.testing.assert_allclose(d, [1.0, 1.0, math.hypot(1.0, 1.0), 0.0], atol=1e-9)
    np.testing.assert_allclose(n[0], [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(n[1], [0.0, 1.0], atol=1e-9)
    # Rotated: facing +y, a point 1 m ahead of the nose.
    d, n = footprint_gaps((0.0, 0.0, math.pi / 2), FOOT.length_m, FOOT.width_m, FOOT.rear_offset_m, np.array([[0.0, 1.4]]))
    assert d[0] == pytest.approx(1.0)
    np.testing.assert_allclose(n[0], [0.0, 1.0], atol=1e-9)


def test_the_limit_is_the_protective_separation_distance():
    cfg = SeparationConfig(reaction_s=0.3, brake_decel_mps2=2.0, margin_m=0.15, position_sigma=0.0, speed_sigma=0.0)
    mon = SeparationMonitor(cfg, FOOT)
    # A person 3 m ahead of the nose (gap 3 - radius) walking towards the robot at 1.0 m/s.
    lim = mon.limit(0.0, (0, 0, 0), _track(0.4 + 3.0 + 0.25, 0.0, -1.0, 0.0))
    d, a, tr, vh = 3.0, 2.0, 0.3, 1.0
    s = lim.forward_mps
    assert vh * (tr + s / a) + s * tr + s * s / (2 * a) + 0.15 == pytest.approx(d, abs=1e-6)
    # Backing away from it opens the gap faster than the person closes it while the robot stops: no limit.
    assert lim.reverse_mps == math.inf
    # From the side (c = 0) only the person's approach during the stop counts.
    side = mon.limit(0.0, (0, 0, 0), _track(0.15, 0.15 + 3.0 + 0.25, 0.0, -1.0))
    assert side.forward_mps == pytest.approx((d - 0.15 - vh * tr) * a / vh, abs=1e-6)
    assert not lim.stop
    # Walking away: no limit towards it beyond the robot's own braking distance.
    away = mon.limit(0.0, (0, 0, 0), _track(0.4 + 3.0 + 0.25, 0.0, 1.0, 0.0))
    assert away.forward_mps > s and away.reverse_mps == math.inf


def test_a_person_inside_the_separation_stops_the_robot_until_clear_for_a_while():
    cfg = SeparationConfig(reaction_s=0.3, margin_m=0.15, resume_margin_m=0.2, resume_after_s=0.5, position_sigma=0.0, speed_sigma=0.0)
    mon = SeparationMonitor(cfg, FOOT)
    near = _track(0.4 + 0.35 + 0.25, 0.0, -1.0, 0.0)  # gap 0.35 < v_h T_r + margin = 0.45
    assert mon.limit(0.0, (0, 0, 0), near).stop
    clear = _track(0.4 + 2.0 + 0.25, 0.0, 0.0, 0.0)  # the person stepped back: slack 1.85 m
    assert mon.limit(0.1, (0, 0, 0), clear).stop  # not yet: clear for 0 s
    assert mon.limit(0.4, (0, 0, 0), clear).stop
    assert not mon.limit(0.65, (0, 0, 0), clear).stop  # clear for 0.55 s >= 0.5 s
    assert mon.stops == 1
    assert not mon.limit(0.7, (0, 0, 0), None).stop


def _walk_into(person_speed: float, angle_deg: float, obey: bool = True) -> tuple[float | None, float]:
    """A person walks at the robot's nose from 6 m (re-aiming as it moves); the robot drives at
    1.5 m/s towards a goal 8 m ahead (stopping there) and, when ``obey``, follows the monitor each
    0.1 s cycle, its command acting 0.2 s later (a revolution and the actuator; with the cycle's
    0.1 s, T_r 0.3 s), braking at 2 m/s^2. Returns the robot's speed at contact (None: none in
    30 s) and where it was."""
    cfg = SeparationConfig(reaction_s=0.3, brake_decel_mps2=2.0, margin_m=0.15, position_sigma=0.0, speed_sigma=0.0)
    mon = SeparationMonitor(cfg, FOOT)
    dt, a, lag = 0.01, 2.0, 0.2
    x_r, v = 0.0, 1.5
    ang = math.radians(angle_deg)
    p = np.array([0.4, 0.0]) + 6.0 * np.array([math.cos(ang), math.sin(ang)])
    vel = np.zeros(2)
    commands = []  # (time it acts, speed target)
    target, t = v, 0.0
    while t < 30.0:
        aim = np.array([x_r + 0.4, 0.0]) - p
        vel = person_speed * aim / np.linalg.norm(aim)
        if round(t / dt) % 10 == 0:  # a cycle: the command that acts lag later
            lim = mon.limit(t, (x_r, 0.0, 0.0), np.array([[*p, *vel, 0.0, 0.0, 0.25]]))
            to_goal = math.sqrt(2.0 * a * max(8.0 - x_r, 0.0))
            safe = (0.0 if lim.stop else lim.forward_mps) if obey else math.inf
            commands.append((t + lag, min(1.5, safe, to_goal)))
        while commands and commands[0][0] <= t + 1e-9:
            target = commands.pop(0)[1]
        v = max(target, v - a * dt) if target < v else min(target, v + 3.0 * dt)
        x_r += v * dt
        p = p + vel * dt
        gap = footprint_gaps((x_r, 0.0, 0.0), FOOT.length_m, FOOT.width_m, FOOT.rear_offset_m, p[None])[0][0] - 0.25
        if gap <= 0.0:
            return v, x_r
        t += dt
    return None, x_r


@pytest.mark.parametrize("person_speed", [0.8, 1.2, 1.6])
@pytest.mark.parametrize("angle_deg", [0, 45, 90, 150])  # where the person starts, from the robot's heading
def test_passive_safety_the_robot_is_at_rest_when_a_walking_person_reaches_it(person_speed, angle_deg):
    speed, x = _walk_into(person_speed, angle_deg)
    assert speed is not None  # the person keeps walking: a contact happens
    assert speed == pytest.approx(0.0, abs=1e-9)
    if angle_deg == 0:
        assert x < 4.0  # head-on: met on the way (stopped early), not at the goal
        blind_speed, _ = _walk_into(person_speed, angle_deg, obey=False)
        assert blind_speed == pytest.approx(1.5)  # without the monitor: at full speed


def test_a_person_just_seen_is_taken_to_walk_at_the_robot():
    """A track whose velocity is still unknown (just out of an occlusion) counts as approaching at
    1.6 m/s: 0.5 m away it stops the robot; the same track with a settled velocity does not."""
    cfg = SeparationConfig(position_sigma=0.0)
    new = _track(0.4 + 0.5 + 0.25, 0.0, 0.0, 0.0, vel_std=1.5)
    settled = _track(0.4 + 0.5 + 0.25, 0.0, 0.0, 0.0, vel_std=0.3)
    assert SeparationMonitor(cfg, FOOT).limit(0.0, (0, 0, 0), new).stop
    assert not SeparationMonitor(cfg, FOOT).limit(0.0, (0, 0, 0), settled).stop


def test_late_overlaps_are_no_collision_when_the_critic_says_so():
    mv = predict_local(_track(2.0, 2.0, 0.0, -1.5), (0, 0, 0), 20, 0.1)  # crosses the line after ~1.3 s
    states = _straight([1.5])
    hard = _cost(mv)(states)
    soft_cfg = CriticConfig("dynamic_obstacle", weight=200.0, params={"margin_m": 0.5, "penalty": 2000.0, "collision_horizon_s": 1.0})
    soft = _cost(mv, DEFAULT_CRITICS + (soft_cfg,))(states)
    assert hard.collided[0] and not soft.collided[0]
    assert soft.parts["dynamic_obstacle"][0] > 0.0  # still costly


def test_the_core_keeps_a_separation_stop_for_its_resume_time_when_the_person_is_no_longer_tracked():
    """The person walked through the robot and its track is gone: the robot stays braked until
    the monitor's resume time has passed, as when the track is still there."""
    from dataclasses import replace
    from pathlib import Path

    from onboard.config import load_config
    from onboard.core import ControlCore
    from onboard.planner import build_controller

    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "sim.yaml")
    cfg = replace(cfg, control=replace(cfg.control, controller="mppi", map=""))
    controller, _ = build_controller(cfg)
    core = ControlCore(cfg, controller)
    core.on_pose(0.0, 0.0, 0.0, 0.0)
    tracks = {"now": _track(0.4 + 0.2 + 0.25, 0.0, -1.0, 0.0)}
    core.tracker.every = lambda now_s: tracks["now"]
    resume = cfg.safety.separation.resume_after_s
    assert core._separate(0.0, 1.0, 0.0, {})[1]  # inside the protective separation: braked
    tracks["now"] = np.zeros((0, 7), F32)  # gone
    assert core._separate(0.1, 1.0, 0.0, {})[1]
    assert core._separate(0.1 + 0.5 * resume, 1.0, 0.0, {})[1]
    speed, stop = core._separate(0.1 + resume + 0.01, 1.0, 0.0, {})
    assert not stop and speed == 1.0
    controller.close()


def test_a_standing_robot_starts_only_where_a_stop_would_still_fit_once_it_is_going():
    """A person walking at the robot at 1 m/s, 0.55 m away: a moving robot may still brake in time
    (v_h T_r + margin = 0.4 m), a standing one must not set off (it would be moving when reached)."""
    cfg = SeparationConfig(reaction_s=0.3, margin_m=0.1, start_s=0.3, position_sigma=0.0, speed_sigma=0.0)
    person = _track(-0.1 - 0.55 - 0.25, 0.0, 1.0, 0.0)  # behind the robot, walking at it
    assert not SeparationMonitor(cfg, FOOT).limit(0.0, (0, 0, 0), person).stop
    assert SeparationMonitor(cfg, FOOT).limit(0.0, (0, 0, 0), person, at_rest=True).stop
    far = _track(-0.1 - 0.8 - 0.25, 0.0, 1.0, 0.0)  # 0.8 m > 1.0 (0.3 + 0.3) + 0.1
    assert not SeparationMonitor(cfg, FOOT).limit(0.0, (0, 0, 0), far, at_rest=True).stop


def test_the_robot_waits_for_people_only_for_a_while_after_a_stop():
    """Waiting (no recovery for standing still) lasts waiting_hold_s after a separation stop; a robot
    that only drives among people is judged by its progress as anywhere else."""
    cfg = SeparationConfig(position_sigma=0.0, waiting_hold_s=2.0)
    mon = SeparationMonitor(cfg, FOOT)
    beside = _track(0.15, 0.15 + 1.0 + 0.25, 1.0, 0.0)  # 1 m to the side, walking past: no stop
    mon.limit(0.0, (0, 0, 0), beside)
    assert not mon.waiting(0.0)
    mon.limit(1.0, (0, 0, 0), _track(0.4 + 0.2 + 0.25, 0.0, -1.0, 0.0))  # walking at the robot, 0.2 m away
    assert mon.waiting(1.0) and mon.waiting(2.9) and not mon.waiting(3.1)
