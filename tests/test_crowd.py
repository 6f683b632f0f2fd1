"""People in the simulator: replayed tracks, the social force crowd, the LiDAR and the contact monitor."""

import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cfu.configuration import ConfigError, from_mapping
from cfu.costs import FootprintSpec
from cfu.crowd import (
    REENTRY_CLEAR_M,
    ContactMonitor,
    CrowdConfig,
    ReplayCrowd,
    RobotState,
    SocialForceCrowd,
    TrackFormatError,
    cast_discs,
    crossing_task,
    footprint_gap,
    make_crowd,
    read_tracks,
)
from cfu.maps import GridGeometry, OccupancyGrid

TRACKS = Path(__file__).parent / "fixtures" / "crowd_tracks.csv"
FP = FootprintSpec(length_m=0.5, width_m=0.3, rear_offset_m=0.1)


def _hall(size_m: float = 12.0, res: float = 0.05) -> OccupancyGrid:
    n = int(round(size_m / res))
    occ = np.zeros((n, n), bool)
    occ[:2] = occ[-2:] = occ[:, :2] = occ[:, -2:] = True
    return OccupancyGrid(occ, GridGeometry((n, n), res, (-size_m / 2, -size_m / 2)))


def _pairwise_min_gap(crowd) -> float:
    p, r = crowd.positions, crowd.radii
    d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    np.fill_diagonal(d, np.inf)
    return float((d - r[:, None] - r[None, :]).min())


# ----------------------------------------------------------------------------------------------
# Replay
# ----------------------------------------------------------------------------------------------


def test_replay_interpolates_and_people_exist_between_first_and_last_sample():
    crowd = ReplayCrowd.from_file(TRACKS)
    assert crowd.ids.tolist() == [1, 2]  # person 3 starts at 1.5 s
    crowd.step(0.0, 0.5)
    assert crowd.time_s == 0.5
    pos = dict(zip(crowd.ids.tolist(), crowd.positions.tolist()))
    vel = dict(zip(crowd.ids.tolist(), crowd.velocities.tolist()))
    assert sorted(pos) == [1, 2]
    assert pos[1] == pytest.approx([0.5, 0.0])
    assert vel[1] == pytest.approx([1.0, 0.0])
    assert pos[2] == pytest.approx([5.0, 0.5])
    assert vel[2] == pytest.approx([0.0, -1.0])
    crowd.step(0.5, 1.5)  # t = 2.0: person 1's last sample, person 3 halfway
    pos = dict(zip(crowd.ids.tolist(), crowd.positions.tolist()))
    assert sorted(pos) == [1, 2, 3]
    assert pos[1] == pytest.approx([1.0, 2.0])
    assert pos[2] == pytest.approx([5.0, -1.5])  # 1 s into the 2 s segment to y = -3
    assert pos[3] == pytest.approx([-1.5, -2.0])
    assert dict(zip(crowd.ids.tolist(), crowd.radii.tolist())) == {1: 0.25, 2: 0.2, 3: 0.3}
    crowd.step(2.0, 0.01)
    assert sorted(crowd.ids.tolist()) == [2, 3]  # person 1 gone after its last sample
    crowd.step(2.01, 1.0)
    assert crowd.ids.tolist() == [] and crowd.positions.shape == (0, 2)
    with pytest.raises(ValueError):
        crowd.positions[:] = 0.0  # read-only


def test_replay_time_offset_and_rigid_transform():
    crowd = ReplayCrowd(read_tracks(TRACKS), time_offset_s=10.0, offset_xy_m=(2.0, -1.0), rotation_rad=math.pi / 2)
    assert crowd.ids.tolist() == []
    assert crowd.time_range_s == (10.0, 13.0)
    crowd.step(10.0, 0.5)
    pos = dict(zip(crowd.ids.tolist(), crowd.positions.tolist()))
    vel = dict(zip(crowd.ids.tolist(), crowd.velocities.tolist()))
    # file (0.5, 0) rotated a quarter turn counter-clockwise is (0, 0.5), then shifted
    assert pos[1] == pytest.approx([2.0, -0.5])
    assert vel[1] == pytest.approx([0.0, 1.0])


def test_replay_without_radius_column_takes_the_default(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("t_s,id,x_m,y_m\n0,7,0,0\n1,7,2,0\n")
    crowd = make_crowd(CrowdConfig(tracks=str(f), radius_m=(0.2, 0.4)), _hall())
    assert crowd.radii.tolist() == [pytest.approx(0.3)]
    crowd.step(0.0, 0.25)
    assert crowd.positions.tolist() == [pytest.approx([0.5, 0.0])]


@pytest.mark.parametrize("text, line, words", [
    ("t,id,x,y\n0,1,0,0\n", 1, "header"),
    ("t_s,id,x_m,y_m\n0,1,0,0\n1,1,0\n", 3, "expected 4 values"),
    ("t_s,id,x_m,y_m\n# comment\n\n0,1,0,0\n1,one,0,0\n", 5, "id must be an integer"),
    ("t_s,id,x_m,y_m\n0,1,0,0\n1,1,zero,0\n", 3, "x_m must be a number"),
    ("t_s,id,x_m,y_m\n0,1,0,0\n1,2,0,0\n0.5,1,0,0\n0,1,1,1\n", 5, "not after its previous sample (line 4"),
    ("t_s,id,x_m,y_m,radius_m\n0,1,0,0,0.2\n1,1,0,0,0.3\n", 3, "differs"),
    ("t_s,id,x_m,y_m,radius_m\n0,1,0,0,-0.2\n", 2, "radius_m must be > 0"),
    ("t_s,id,x_m,y_m\n0,1,nan,0\n", 2, "must be finite"),
])
def test_malformed_track_files_name_the_line(tmp_path, text, line, words):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(TrackFormatError) as err:
        read_tracks(f)
    assert f"{f}:{line}:" in str(err.value)
    assert words in str(err.value)


def test_empty_track_files_are_refused(tmp_path):
    f = tmp_path / "empty.csv"
    f.write_text("# nothing\n")
    with pytest.raises(TrackFormatError, match="empty track file"):
        read_tracks(f)
    f.write_text("t_s,id,x_m,y_m\n")
    with pytest.raises(TrackFormatError, match="no samples"):
        read_tracks(f)


# ----------------------------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------------------------


def _march(origin, angles, centres, radii, ranges, step=1e-4, max_range=10.0):
    """Brute force: walk each beam in tiny steps until it enters a disc."""
    t = np.arange(0.0, max_range, step)
    out = np.array(ranges, dtype=np.float64)
    for i, a in enumerate(angles):
        px = origin[0] + t * math.cos(a)
        py = origin[1] + t * math.sin(a)
        inside = ((px[:, None] - centres[:, 0]) ** 2 + (py[:, None] - centres[:, 1]) ** 2 <= radii ** 2).any(axis=1)
        if inside.any():
            out[i] = min(out[i], t[np.argmax(inside)])
    return out


def test_cast_discs_matches_a_brute_force_march():
    rng = np.random.default_rng(4)
    origin = np.array([0.3, -0.2])
    centres = rng.uniform(-4, 4, size=(12, 2))
    radii = rng.uniform(0.2, 0.3, size=12)
    centres = centres[np.hypot(*(centres - origin).T) > 0.5]
    radii = radii[: len(centres)]
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    walls = np.where(np.arange(360) % 3 == 0, 2.0, np.inf).astype(np.float32)  # some beams already hit at 2 m
    got = cast_discs(origin, angles, centres, radii, walls)
    want = _march(origin, angles, centres, radii, walls)
    assert got.dtype == np.float32
    assert np.isfinite(got).sum() > 150  # many beams see someone
    np.testing.assert_allclose(np.where(np.isinf(got), -1, got), np.where(np.isinf(want), -1, want), atol=2e-3)


def test_cast_discs_hand_cases():
    ranges = np.full(4, np.inf)
    angles = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2])
    got = cast_discs((0.0, 0.0), angles, np.array([[2.0, 0.0], [0.0, 0.0 + 3.0]]), np.array([0.5, 0.25]), ranges)
    assert got.tolist() == pytest.approx([1.5, 2.75, np.inf, np.inf])
    # an existing nearer return stays; 0 = no return takes the disc; beyond max range is not seen
    got = cast_discs((0.0, 0.0), angles[:2], np.array([[2.0, 0.0], [0.0, 3.0]]), np.array([0.5, 0.25]),
                     np.array([1.0, 0.0]), max_range_m=2.0)
    assert got.tolist() == [1.0, 0.0]
    # tangent beam: the disc at y = 1 with r = 1 grazes the +x beam at x = 3
    assert cast_discs((0.0, 0.0), [0.0], np.array([[3.0, 1.0]]), [1.0], [np.inf])[0] == pytest.approx(3.0, abs=1e-3)
    # a disc around the sensor is not seen
    assert cast_discs((0.0, 0.0), [0.0], np.array([[0.1, 0.0]]), [0.3], [5.0])[0] == 5.0


def test_footprint_gap_hand_cases():
    # Rectangle x in [-0.1, 0.4], y in [-0.15, 0.15] at the origin facing +x.
    centres = np.array([
        [1.4, 0.0],  # front: 1.0 ahead of the front face
        [0.0, 0.65],  # side: 0.5 beside the left face
        [0.4 + 0.3, 0.15 + 0.4],  # corner: (0.3, 0.4) from the front-left corner = 0.5
        [0.2, 0.05],  # inside: 0.1 from the left face (nearest)
        [-0.35, 0.0],  # behind: 0.25 behind the rear face
    ])
    radii = np.array([0.25, 0.2, 0.1, 0.2, 0.25])
    gap = footprint_gap((0.0, 0.0, 0.0), 0.5, 0.3, 0.1, centres, radii)
    np.testing.assert_allclose(gap, [0.75, 0.3, 0.4, -0.3, 0.0], atol=1e-12)
    # the same, the robot moved to (2, 1) and turned a quarter: rotate and shift the discs too
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])
    moved = footprint_gap((2.0, 1.0, math.pi / 2), 0.5, 0.3, 0.1, centres @ rot.T + [2.0, 1.0], radii)
    np.testing.assert_allclose(moved, gap, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# Contacts
# ----------------------------------------------------------------------------------------------


def _track_file(tmp_path, rows: str) -> Path:
    f = tmp_path / "tracks.csv"
    f.write_text("t_s,id,x_m,y_m,radius_m\n" + rows)
    return f


def test_a_robot_driving_into_a_standing_person_is_the_robot_moving_closer(tmp_path):
    crowd = ReplayCrowd.from_file(_track_file(tmp_path, "0,5,3.0,0.0,0.25\n100,5,3.0,0.0,0.25\n"))
    monitor = ContactMonitor(FP)
    dt, speed = 0.01, 1.0
    x = 0.0
    onsets_at = []
    for k in range(400):
        t = k * dt
        onsets_at += [c.t_s for c in monitor.update(t, (x, 0.0, 0.0), (speed, 0.0), crowd)]
        x += speed * dt
        crowd.step(t, dt)
    # the front face (x + 0.4) reaches the disc's edge (2.75) at x = 2.35, t = 2.35 s; one onset only
    assert onsets_at == [pytest.approx(2.35, abs=dt + 1e-9)]
    c = monitor.contacts[0]
    assert (c.person_id, c.closer, c.robot_moving) == (5, "robot", True)
    assert c.robot_speed_mps == pytest.approx(1.0) and c.person_speed_mps == 0.0
    assert c.robot_closing_mps == pytest.approx(1.0)
    assert monitor.min_gap_m == pytest.approx(-0.15 - 0.25)  # it drove on through the person: half its width deep
    report = json.loads(json.dumps(monitor.to_dict()))
    assert report["contact_count"] == 1 and report["contacts_robot_moving"] == 1
    assert report["contacts"][0]["closer"] == "robot"
    assert report["min_gap_by_person"]["5"] == pytest.approx(monitor.min_gap_m)


def test_a_person_walking_into_a_stopped_robot_is_the_person_closing(tmp_path):
    # Walks down from y = 3 toward the robot's left side at 1.2 m/s, then on.
    crowd = ReplayCrowd.from_file(_track_file(tmp_path, "0,9,0.2,3.0,0.25\n5,9,0.2,-3.0,0.25\n"))
    monitor = ContactMonitor(FP)
    min_before = []
    for k in range(300):
        monitor.update(k * 0.01, (0.0, 0.0, 0.0), (0.0, 0.0), crowd)
        if not monitor.contacts:
            min_before.append(monitor.min_gap_m)
        crowd.step(k * 0.01, 0.01)
    assert len(monitor.contacts) == 1
    c = monitor.contacts[0]
    assert (c.person_id, c.closer, c.robot_moving) == (9, "person", False)
    assert c.person_speed_mps == pytest.approx(1.2) and c.person_closing_mps == pytest.approx(1.2)
    # contact when the disc's edge reaches the left face y = 0.15: y = 0.4, t = 2.6/1.2 s
    assert c.t_s == pytest.approx(2.6 / 1.2, abs=0.011)
    assert c.person_xy_m[1] == pytest.approx(0.4, abs=0.013)
    assert min_before[-1] > 0
    assert monitor.min_gap_by_person[9] == pytest.approx(-0.15 - 0.25, abs=1e-9)  # right through: half the width deep


def test_no_people_no_gap():
    monitor = ContactMonitor(FP)
    crowd = SocialForceCrowd(CrowdConfig(density_per_m2=0.0), _hall())
    crowd.step(0.0, 0.01)
    assert monitor.update(0.01, (0, 0, 0), (0, 0), crowd) == []
    assert monitor.to_dict()["min_gap_m"] is None and crowd.positions.shape == (0, 2)


# ----------------------------------------------------------------------------------------------
# The social force crowd
# ----------------------------------------------------------------------------------------------


def test_config_is_validated_with_the_key_named():
    cfg = from_mapping(CrowdConfig, {"density_per_m2": 0.2, "flow": "random", "area_m": [-3, -3, 3, 3]})
    assert cfg.area_m == (-3.0, -3.0, 3.0, 3.0) and cfg.flow == "random"
    with pytest.raises(ConfigError, match="^flow: must be one of"):
        from_mapping(CrowdConfig, {"flow": "swirl"})
    with pytest.raises(ConfigError, match="^density_per_m2: must be >= 0"):
        from_mapping(CrowdConfig, {"density_per_m2": -1.0})
    with pytest.raises(ConfigError, match="CrowdConfig.speed_mps"):
        from_mapping(CrowdConfig, {"speed_mps": [1.6, 0.8]})


def test_a_person_in_free_space_reaches_its_desired_speed():
    cfg = CrowdConfig(density_per_m2=1 / 100.0, area_m=(-5.0, -5.0, 5.0, 5.0), flow_axis_deg=30.0, seed=3)
    crowd = SocialForceCrowd(cfg, _hall(40.0, 0.1))
    assert len(crowd.ids) == 1
    v0 = float(crowd._v0[0])
    assert 0.8 <= v0 <= 1.6
    crowd._vel[:] = 0.0  # start from standing
    for k in range(50):  # 0.5 s = one relaxation time: 1 - 1/e of the way
        crowd.step(k * 0.01, 0.01)
    assert np.hypot(*crowd.velocities[0]) == pytest.approx(v0 * (1 - math.exp(-1)), rel=0.03)
    for k in range(50, 300):
        crowd.step(k * 0.01, 0.01)
    v = crowd.velocities[0]
    assert np.hypot(*v) == pytest.approx(v0, rel=1e-3)
    heading = math.degrees(math.atan2(v[1], v[0]))
    assert heading == pytest.approx(30.0, abs=0.1) or heading == pytest.approx(-150.0, abs=0.1)


def test_social_force_people_keep_apart_stay_out_of_walls_and_keep_the_density():
    task = crossing_task(7, density_per_m2=0.3)
    crowd = make_crowd(task.crowd, task.grid)
    assert isinstance(crowd, SocialForceCrowd)
    n0 = crowd.count_in_area()
    assert n0 == round(0.3 * crowd.free_area_m2) == 59
    min_gap, min_wall, counts = np.inf, np.inf, []
    for k in range(3000):  # 30 s at 100 Hz
        crowd.step(k * 0.01, 0.01)
        if k < 2000:
            min_gap = min(min_gap, _pairwise_min_gap(crowd))
        if k % 10 == 0:
            min_wall = min(min_wall, float((task.grid.clearance_at(crowd.positions) - crowd.radii).min()))
            counts.append(crowd.count_in_area())
    assert min_gap > -0.05
    assert min_wall > 0.0
    assert 0.8 * n0 <= min(counts) and max(counts) <= 1.2 * n0
    speeds = np.hypot(*crowd.velocities.T)
    assert 0.6 < speeds.mean() < 1.6  # walking, not jammed


def test_people_avoid_walls_in_the_way():
    """A wall across the stream: the crowd piles up before it, never into it."""
    grid = _hall(12.0)
    occ = grid.occupied.copy()
    occ[:, 150:154] = True  # a wall at x = 1.5..1.7 from the bottom wall nearly to the top
    occ[:20, 150:154] = False
    grid = OccupancyGrid(occ, grid.geometry)
    cfg = CrowdConfig(density_per_m2=0.2, area_m=(-5.0, -5.0, 5.0, 5.0), flow_axis_deg=0.0, seed=1)
    crowd = SocialForceCrowd(cfg, grid)
    worst = np.inf
    for k in range(1000):
        crowd.step(k * 0.01, 0.01)
        worst = min(worst, float((grid.clearance_at(crowd.positions) - crowd.radii).min()))
    assert worst > 0.0


def test_body_forces_keep_a_crowd_pressed_against_a_dead_end_from_overlapping():
    """A wall across the whole hall at x = 1.5: one stream presses into it (and the other re-enters
    beside it); the body force (Helbing, Farkas & Vicsek 2000) keeps the overlaps small (without
    it they reach 0.15 m)."""
    grid = _hall(12.0)
    occ = grid.occupied.copy()
    occ[:, 150:154] = True
    grid = OccupancyGrid(occ, grid.geometry)
    cfg = CrowdConfig(density_per_m2=0.5, area_m=(-5.0, -5.0, 1.3, 5.0), flow_axis_deg=0.0, seed=2)
    crowd = SocialForceCrowd(cfg, grid)
    assert len(crowd.ids) == 32
    worst, worst_wall = np.inf, np.inf
    for k in range(1000):
        crowd.step(k * 0.01, 0.01)
        worst = min(worst, _pairwise_min_gap(crowd))
        worst_wall = min(worst_wall, float((grid.clearance_at(crowd.positions) - crowd.radii).min()))
    assert worst > -0.04
    assert worst_wall > 0.0


def _stationary_robot_run(reactive: bool, seed: int) -> ContactMonitor:
    cfg = CrowdConfig(density_per_m2=0.3, reactive=reactive, area_m=(-5.0, -5.0, 5.0, 5.0), flow_axis_deg=0.0,
                      seed=seed, spawn_exclusions=((0.0, 0.0, 1.5),))
    crowd = SocialForceCrowd(cfg, _hall())
    robot = RobotState((-0.1, 0.0, 0.3), 0.0, FP)
    monitor = ContactMonitor(FP)
    for k in range(2000):
        crowd.step(k * 0.01, 0.01, robot)
        monitor.update((k + 1) * 0.01, robot.pose, (0.0, 0.0), crowd)
    return monitor


@pytest.mark.parametrize("seed", [0, 1])
def test_reactive_people_keep_clear_of_a_stationary_robot_and_others_walk_through_it(seed):
    reactive = _stationary_robot_run(True, seed)
    assert reactive.min_gap_m > 0.0 and reactive.contacts == []
    blind = _stationary_robot_run(False, seed)
    assert blind.min_gap_m < -0.1
    assert len(blind.contacts) >= 3
    assert all(c.closer == "person" and not c.robot_moving for c in blind.contacts)


def test_non_reactive_crowds_ignore_the_robot_entirely():
    task = crossing_task(2, density_per_m2=0.2)
    a, b = make_crowd(task.crowd, task.grid), make_crowd(task.crowd, task.grid)
    robot = RobotState(task.start, 1.0, FP)
    for k in range(300):
        a.step(k * 0.01, 0.01, robot)
        b.step(k * 0.01, 0.01, None)
    np.testing.assert_array_equal(a.positions, b.positions)


@pytest.mark.parametrize("reactive", [False, True])
def test_nobody_re_enters_on_the_robot(reactive):
    """A robot parked on a stream's entry edge: re-entries keep 1.5 m away from it (a non-reactive
    person still walks into it, but never appears on it)."""
    cfg = CrowdConfig(density_per_m2=0.3, reactive=reactive, area_m=(-5.0, -5.0, 5.0, 5.0), flow_axis_deg=0.0, seed=3)
    crowd = SocialForceCrowd(cfg, _hall())
    robot = RobotState((-5.2, 0.0, 0.0), 0.0, FP)  # just outside the area, where the +x stream enters
    seen: set[int] = set(crowd.ids.tolist())
    near_entries = 0
    for k in range(3000):
        before = crowd.positions.copy()
        crowd.step(k * 0.01, 0.01, robot)
        jumped = np.hypot(*(crowd.positions - before).T) > 1.0  # re-entered this step
        if jumped.any():
            gaps = footprint_gap(robot.pose, FP.length_m, FP.width_m, FP.rear_offset_m, crowd.positions[jumped], crowd.radii[jumped])
            near_entries += int((gaps < REENTRY_CLEAR_M - 1e-6).sum())
        seen |= set(crowd.ids.tolist())
    assert near_entries == 0


def test_random_flow_walks_to_goals_and_is_deterministic():
    cfg = CrowdConfig(density_per_m2=0.15, flow="random", area_m=(-4.0, -4.0, 4.0, 4.0), seed=5)
    runs = []
    for _ in range(2):
        crowd = SocialForceCrowd(cfg, _hall())
        for k in range(1000):
            crowd.step(k * 0.01, 0.01)
        runs.append(crowd.positions.copy())
    np.testing.assert_array_equal(runs[0], runs[1])
    assert crowd.count_in_area() >= 0.8 * len(crowd.ids)
    other = SocialForceCrowd(replace(cfg, seed=6), _hall())
    assert not np.array_equal(other.positions, SocialForceCrowd(cfg, _hall()).positions)


def test_larger_steps_are_substepped():
    task = crossing_task(1, density_per_m2=0.2)
    fine, coarse = make_crowd(task.crowd, task.grid), make_crowd(task.crowd, task.grid)
    for k in range(100):
        fine.step(k * 0.02, 0.02)
    for k in range(20):
        coarse.step(k * 0.1, 0.1)  # five substeps of 0.02 s each: the same integration
    assert coarse.time_s == pytest.approx(2.0)
    np.testing.assert_allclose(coarse.positions, fine.positions, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# The evaluation's crossing
# ----------------------------------------------------------------------------------------------


def test_crossing_task_is_deterministic_and_crosses_the_flow():
    for seed in range(8):
        task = crossing_task(seed)
        again = crossing_task(seed)
        assert (task.start, task.goal, task.crowd) == (again.start, again.goal, again.crowd)
        np.testing.assert_array_equal(task.grid.occupied, again.grid.occupied)
        assert 10.0 <= task.distance_m <= 12.0
        assert 0.05 <= task.crowd.density_per_m2 <= 0.3
        assert task.crowd.speed_mps == (0.8, 1.6)
        assert task.grid.geometry.shape == (320, 320) and task.grid.resolution_m == 0.05
        # the streams run across the robot's line (within 20 degrees of square to it)
        line = math.degrees(math.atan2(task.goal[1] - task.start[1], task.goal[0] - task.start[0]))
        assert task.start[2] == pytest.approx(math.radians(line))
        skew = (task.crowd.flow_axis_deg - line) % 180.0
        assert 70.0 <= skew <= 110.0
        assert task.grid.clearance_at(np.array([task.start[:2], task.goal])).min() > 1.0
        crowd = make_crowd(task.crowd, task.grid)
        for xy in (task.start[:2], task.goal):
            assert np.hypot(*(crowd.positions - xy).T).min() > 1.5
    assert crossing_task(0).start != crossing_task(1).start
    assert crossing_task(3, density_per_m2=0.12, reactive=True).crowd.density_per_m2 == 0.12
    assert crossing_task(3, reactive=True).crowd.reactive


def test_step_cost_at_forty_people_is_bounded():
    """Not a benchmark (docs/crowds.md has the measured numbers): a generous bound that catches a
    per-person Python loop or a quadratic blow-up."""
    task = crossing_task(4, density_per_m2=40 / 196.0, reactive=True)
    crowd = make_crowd(task.crowd, task.grid)
    assert len(crowd.ids) == 40
    robot = RobotState(task.start, 0.5, FP)
    t0 = time.perf_counter()
    for k in range(200):
        crowd.step(k * 0.01, 0.01, robot)
    assert (time.perf_counter() - t0) / 200 < 0.02
