"""People around the robot, in lockstep: the runtime with the fakes meets scripted people (a track
file replayed through ``sim.crowd``, seen by the fake S2, checked against the footprint at the plant
rate) and must never touch anyone while it moves, yet still arrive.

Each run is simulated time with a fixed seed (plain MPPI, budget 512 instead of sim.yaml's 2048 so
that a run costs about 2 s of CPU, max speed 1.0 m/s, goal only: ``control.map`` empty). Every test
fails with the people parts off (``control.tracker.enabled: false``, ``safety.separation.enabled:
false``): the robot drives on at 1 m/s into the person (measured numbers in each test's comment).
"""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from lockstep_helpers import box_world, run_lockstep

from cfu.crowd import CrowdConfig, cast_discs
from cfu.perception import LidarSpec, compose_pose, simulate_scan
from onboard.config import load_config
from onboard.sim import load_world, sim_config

ROOT = Path(__file__).resolve().parents[1]
RADIUS_M = 0.25
CRUISE_MPS = 1.0

pytestmark = pytest.mark.slow


def _track_file(tmp_path: Path, samples: list[tuple[float, float, float]]) -> Path:
    """One person's track file (docs/crowds.md): ``(t_s, x_m, y_m)`` samples, linear between them."""
    path = tmp_path / "people.csv"
    rows = "".join(f"{t:.4f},0,{x:.4f},{y:.4f},{RADIUS_M}\n" for t, x, y in samples)
    path.write_text("# scripted person\nt_s,id,x_m,y_m,radius_m\n" + rows)
    return path


def _config(world: Path, start, goal, tracks: Path, people_parts: bool = True):
    cfg = load_config(ROOT / "config" / "sim.yaml")
    ctl, safety = cfg.control, cfg.safety
    mpc = replace(ctl.mpc, budget=512, vehicle=replace(ctl.mpc.vehicle, max_speed_mps=CRUISE_MPS))
    cfg = replace(cfg, sim=replace(cfg.sim, world=str(world), start_pose=tuple(start), goal_xy_m=tuple(goal),
                                   crowd=CrowdConfig(tracks=str(tracks))),
                  control=replace(ctl, controller="mppi", seed=0, map="", mpc=mpc,
                                  tracker=replace(ctl.tracker, enabled=people_parts)),
                  safety=replace(safety, separation=replace(safety.separation, enabled=people_parts)))
    return sim_config(cfg)


def _run(cfg, time_limit_s: float = 40.0):
    return run_lockstep(cfg, time_limit_s)[1]


def _speeds(res, t0_s: float, t1_s: float) -> np.ndarray:
    """The plant's speeds [m/s] over ``[t0_s, t1_s]`` (simulated time)."""
    tr = res.trajectory
    return tr[(tr[:, 0] >= t0_s) & (tr[:, 0] <= t1_s), 4]


def _moving_contacts(res) -> list[dict]:
    return [c for c in res.people["contacts"] if c["robot_moving"]]


def test_a_person_crossing_at_1_5_mps_2_m_ahead_makes_the_robot_yield_untouched_then_arrive(tmp_path):
    # A 12 x 8 m hall; the robot from (1.5, 4) to (9.5, 4). Without people it cruises at 1.0 m/s and
    # its footprint's centre reaches x = 6 at t = 5.13 s; the person crosses x = 6 from the bottom
    # wall to the top at 1.5 m/s, timed to be on the robot's line then. When the person enters
    # (t = 2.80 s) the robot's nose is at x = 3.9: the meeting point is ~2 m ahead of it.
    # People parts off: contact at t = 4.86 s, robot at 1.00 m/s. On: no contact, min gap 0.36 m,
    # min speed 0 (it stops, 2.8 s at rest), arrives at 14.2 s (8.9 s without the person).
    meet_s = 5.13
    enter_s = meet_s - 3.5 / 1.5
    world = box_world(tmp_path, (12.0, 8.0))
    tracks = _track_file(tmp_path, [(enter_s, 6.0, 0.5), (enter_s + 7.0 / 1.5, 6.0, 7.5)])
    res = _run(_config(world, (1.5, 4.0, 0.0), (9.5, 4.0), tracks))
    assert res.people["contact_count"] == 0, res.people["contacts"]
    assert res.people["min_gap_m"] > 0.0
    # It yields: near standstill while the person is in front of it, well below the 1 m/s cruise.
    assert np.abs(_speeds(res, enter_s, meet_s + 1.5)).min() < 0.3 * CRUISE_MPS
    assert res.success and res.summary.outcome == "arrived", (res.summary.outcome, res.final_distance_m)


def test_head_on_in_a_2_m_corridor_the_robot_is_at_rest_at_any_contact_or_passes_0_3_m_clear(tmp_path):
    # A 12 m corridor 2.0 m wide (walls at y = 0.15 and 2.15); a non-reactive person walks its centre
    # line from x = 11.5 to 0.5 at 1.2 m/s, head-on to the robot going from x = 1 to 9. There is no
    # room to pass 0.3 m clear (2.0 m less the 0.5 m person and the 0.3 m robot): the robot has to
    # back off and wait; the person walks through it at rest.
    # People parts off: contact at t = 4.83 s, robot at 0.98 m/s. On: it backs up (-0.28 m/s) and
    # stops; one contact at t = 5.47 s with the robot at 0.00 m/s; arrives at 12.2 s.
    world = box_world(tmp_path, (12.0, 2.3))
    tracks = _track_file(tmp_path, [(0.0, 11.5, 1.15), (11.0 / 1.2, 0.5, 1.15)])
    res = _run(_config(world, (1.0, 1.15, 0.0), (9.0, 1.15), tracks))
    assert not _moving_contacts(res), res.people["contacts"]
    assert res.summary.outcome != "contact"
    if res.people["contact_count"]:
        assert all(abs(c["robot_speed_mps"]) <= 0.1 for c in res.people["contacts"])
    else:
        assert res.people["min_gap_m"] >= 0.3
    assert res.success, (res.summary.outcome, res.final_distance_m)


def test_a_person_stepping_out_from_behind_a_corner_1_m_ahead_is_not_touched_by_a_moving_robot(tmp_path):
    # A 12 x 6 m hall; a wall block x in [0, 5], y in [2.6, 6] beside the robot's lane (y = 2, from
    # x = 1 to 9.5). The person stands behind its corner at (5.4, 3.2), out of the LiDAR's sight;
    # at t = 3.5 s, with the robot's nose 1.0 m from the person's path, they step down into the
    # lane at 1.2 m/s, stand in it 1.5 s, then walk on out of it.
    # People parts off: contact at t = 4.51 s, robot at 1.00 m/s (the robot closed the gap). On: no
    # contact, min gap 0.05 m (it brakes, then backs off at -0.3 m/s), arrives at 16.1 s.
    step_out_s = 3.5
    world = box_world(tmp_path, (12.0, 6.0), [(0.0, 2.6, 5.0, 6.0)])
    person = (5.4, 3.2)
    tracks = _track_file(tmp_path, [(0.0, *person), (step_out_s, *person), (step_out_s + 1.0, 5.4, 2.0),
                                    (step_out_s + 2.5, 5.4, 2.0), (step_out_s + 2.5 + 1.4 / 1.2, 5.4, 0.6)])
    cfg = _config(world, (1.0, 2.0, 0.0), (9.5, 2.0), tracks)
    res = _run(cfg)

    # The premise: until they step out, the LiDAR (at the robot's pose then) does not see them.
    tr = res.trajectory
    at = tr[np.searchsorted(tr[:, 0], step_out_s)]
    spec = LidarSpec(n_beams=cfg.sim.lidar_points_per_rev, max_range_m=cfg.sim.lidar_max_range_m)
    mount = cfg.lidar.mount
    sensor = compose_pose(at[1:4], np.array([mount.x_m, mount.y_m, mount.yaw_rad]))
    walls = simulate_scan(load_world(cfg).grid, sensor, spec).ranges_m
    seen = cast_discs(sensor[:2], sensor[2] + spec.angles_rad, [person], [RADIUS_M], walls, spec.max_range_m)
    np.testing.assert_array_equal(seen, walls)
    front_m = at[1] + math.cos(at[3]) * (cfg.control.mpc.cost.footprint.length_m - cfg.control.mpc.cost.footprint.rear_offset_m)
    assert person[0] - RADIUS_M - front_m == pytest.approx(1.0, abs=0.15)

    assert not _moving_contacts(res), res.people["contacts"]
    assert res.summary.outcome != "contact"
    assert res.success, (res.summary.outcome, res.final_distance_m)
